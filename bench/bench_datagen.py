"""Benchmark: labelled 640x480 frames/s per core with 15 rods, and a naive reference.

Ours: the dataset pipeline in one process (one core): all rods dropped at once from
collision-free starts, settled, then ``views_per_pile`` views and ``picking_steps``
picking steps per pile, embree label rendering, PNG + COCO writing; shares of physics,
rendering and writing; worker RSS per scene (flat = shapes freed by resetSimulation).

Naive (as SD Mask R-CNN's generator does): one view per pile, the rods dropped one at a
time with a settle after each, pybullet's TinyRenderer ``getCameraImage`` for depth and
segmentation, the same PNG writing. Same rods, bin, camera and physics settings.

    .venv/bin/python bench/bench_datagen.py [--scenes 6] [--naive-scenes 3] [--parts 15]
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def ours(cfg, n_scenes: int, out: Path) -> dict:
    from funcbin.datagen.generator import Generator, write_scene

    gen = Generator(cfg)
    times = {"physics": 0.0, "render": 0.0, "write": 0.0}
    frames, rss = 0, []
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n_scenes):
        scene_json, records, files, res = gen.scene(i)
        t = time.perf_counter()
        write_scene(out, i, scene_json, records, files)
        res.times["write"] = res.times.get("write", 0.0) + time.perf_counter() - t
        for k in times:
            times[k] += res.times.get(k, 0.0)
        frames += res.frames
        rss.append(rss_mb())
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    gen.close()
    return {"frames": frames, "seconds": total, "cpu": cpu, "times": times, "rss": rss}


def naive(cfg, n_scenes: int, out: Path) -> dict:
    import cv2
    import pybullet as pb

    from funcbin.datagen import physics
    from funcbin.datagen.config import load_checked_part
    from funcbin.datagen.generator import Generator
    from funcbin.depth import m_to_mm

    gen = Generator(cfg)  # for the part assets, the bin and the drop sampler
    cam = cfg.camera
    W, H = cam.width, cam.height
    K = cam.K()
    near, far = 0.1, 2.0
    # OpenGL projection from K (pybullet's column-major 4x4)
    proj = [2 * K[0, 0] / W, 0, 0, 0, 0, 2 * K[1, 1] / H, 0, 0,
            1 - 2 * K[0, 2] / W, 2 * K[1, 2] / H - 1, -(far + near) / (far - near), -1,
            0, 0, -2 * far * near / (far - near), 0]
    visual_objs = {}
    frames = 0
    t_phys = t_render = t_write = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n_scenes):
        name = cfg.parts[i % len(cfg.parts)]
        a = gen.assets[name]
        if name not in visual_objs:
            p = out / f"{name}.visual.obj"
            load_checked_part(name).mesh.export(p)
            visual_objs[name] = p
        rng = np.random.default_rng([cfg.seed, i, 0])
        n = int(rng.integers(cfg.parts_per_scene[0], cfg.parts_per_scene[1] + 1))
        t = time.perf_counter()
        sim = gen.sim
        sim.reset()
        sim.add_boxes(gen.boxes)
        vis = pb.createVisualShape(pb.GEOM_MESH, fileName=str(visual_objs[name]), physicsClientId=sim.client)
        bodies = []
        half = np.asarray(cfg.bin.inner_size_m) / 2 - 0.02
        for _ in range(n):
            R = gen._orientation(rng)
            xy = rng.uniform(-half * 0.5, half * 0.5)
            body = pb.createMultiBody(
                baseMass=a.mass["mass_kg"], baseCollisionShapeIndex=sim.shape(a.obj), baseVisualShapeIndex=vis,
                basePosition=[float(xy[0]), float(xy[1]), 0.25],
                baseOrientation=list(map(float, decompose_quat(R))), physicsClientId=sim.client)
            pb.changeDynamics(body, -1, collisionMargin=cfg.physics.sim.collision_margin_m,
                              lateralFriction=cfg.physics.sim.lateral_friction, physicsClientId=sim.client)
            bodies.append(body)
            physics.settle_or_reason(sim, bodies, cfg.physics.settle)
        t_phys += time.perf_counter() - t
        t = time.perf_counter()
        T_wc = gen.camera_pose(rng)
        eye = T_wc[:3, 3]
        view = np.eye(4)
        view[:3, :3] = T_wc[:3, :3].T
        view[:3, 3] = -T_wc[:3, :3].T @ eye
        view = np.diag([1, -1, -1, 1]) @ view  # OpenCV camera -> OpenGL camera
        _w, _h, _rgb, depth_buf, seg = pb.getCameraImage(
            W, H, viewMatrix=view.T.reshape(-1).tolist(), projectionMatrix=proj,
            renderer=pb.ER_TINY_RENDERER, physicsClientId=sim.client)
        zbuf = np.asarray(depth_buf, dtype=np.float64).reshape(H, W)
        depth = far * near / (far - (far - near) * zbuf)
        seg = np.asarray(seg, dtype=np.int64).reshape(H, W)
        inst = np.zeros((H, W), np.uint16)
        for k, b in enumerate(bodies, start=1):
            inst[(seg & ((1 << 24) - 1)) == b] = k
        t_render += time.perf_counter() - t
        t = time.perf_counter()
        d = out / "naive" / f"{i:06d}"
        d.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(d / "f00.depth.png"), m_to_mm(depth))
        cv2.imwrite(str(d / "f00.instance.png"), inst)
        t_write += time.perf_counter() - t
        frames += 1
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    gen.close()
    return {"frames": frames, "seconds": total, "cpu": cpu,
            "times": {"physics": t_phys, "render": t_render, "write": t_write}}


def decompose_quat(R):
    from funcbin.datagen.scene import matrix_to_quat

    return matrix_to_quat(R)


def memory(cfg, n_scenes: int) -> list[float]:
    """Physics only (drop, settle, reset) for many piles: RSS every 10 % of the run."""
    from funcbin.datagen.generator import Generator

    gen = Generator(cfg)
    out = []
    for i in range(n_scenes):
        a = gen.assets[cfg.parts[i % len(cfg.parts)]]
        gen.drop(a, cfg.parts_per_scene[1], np.random.default_rng([cfg.seed, i, 0]))
        if i % max(n_scenes // 10, 1) == 0 or i == n_scenes - 1:
            out.append(rss_mb())
    gen.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6, help="piles for our pipeline")
    ap.add_argument("--naive-scenes", type=int, default=3, help="piles for the naive pipeline")
    ap.add_argument("--parts", type=int, default=15)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--picking-steps", type=int, default=1)
    ap.add_argument("--config", default=None, help="dataset YAML to start from (default: built-in)")
    ap.add_argument("--memory-scenes", type=int, default=0,
                    help="also drop this many piles (physics only) and print the RSS along the way")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from funcbin.datagen.config import load_config

    cache = Path(".cache/funcbin/collision")
    cfg = load_config(args.config, {"parts_per_scene": [args.parts, args.parts], "views_per_pile": args.views,
                                    "picking_steps": args.picking_steps, "physics": {"cache_dir": str(cache)}})
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "ours" / "scenes").mkdir(parents=True)
        a = ours(cfg, args.scenes, tmp / "ours")
        b = naive(cfg, args.naive_scenes, tmp)
    fa, fb = a["frames"] / a["seconds"], b["frames"] / b["seconds"]
    ca, cb = a["frames"] / a["cpu"], b["frames"] / b["cpu"]
    print(f"bench_datagen: {cfg.camera.width}x{cfg.camera.height}, {args.parts} rods a pile, rods "
          f"{', '.join(cfg.parts)}, one process (one core)")
    print(f"ours : {a['frames']} frames from {args.scenes} piles ({args.views} views x {args.picking_steps + 1} "
          f"picking states) in {a['seconds']:.1f} s = {fa:.2f} labelled frames/s per core "
          f"(wall clock); {a['cpu']:.1f} CPU s = {ca:.2f} frames per CPU second")
    tot = sum(a["times"].values())
    print("       shares: " + ", ".join(f"{k} {100 * v / tot:.0f} % ({1000 * v / max(a['frames'], 1):.0f} ms/frame)"
                                       for k, v in a["times"].items()))
    print(f"       worker RSS: {a['rss'][0]:.0f} MB after pile 1, {a['rss'][-1]:.0f} MB after pile {args.scenes}")
    print(f"naive: {b['frames']} frames from {args.naive_scenes} piles (1 view, rods dropped one at a time, "
          f"TinyRenderer) in {b['seconds']:.1f} s = {fb:.3f} frames/s per core; "
          f"{cb:.3f} frames per CPU second")
    totb = sum(b["times"].values())
    print("       shares: " + ", ".join(f"{k} {100 * v / totb:.0f} %" for k, v in b["times"].items()))
    print(f"ratio ours / naive: {fa / fb:.1f}x wall clock, {ca / cb:.1f}x CPU time   "
          "(targets: >= 4 frames/s per core, >= 5x)")
    if args.memory_scenes:
        r = memory(cfg, args.memory_scenes)
        print(f"memory: {args.memory_scenes} piles of {args.parts} rods (physics only), worker RSS MB along the "
              f"run: {' '.join(f'{x:.0f}' for x in r)}")


if __name__ == "__main__":
    main()
