"""Benchmarks of the estimator; they print figures, they are not tests.

Speed (issue 6 target: < 100 ms on one core): one 640x480 analytic scene of 15 flat
rods (``estimator.synthetic``; ``grid``: all seen, 15 candidates; ``pile``: stacked),
8 jaw orientations, both methods, median of several runs after a warm-up call; wall
and CPU time (the CPU figure holds when other processes share the cores):

    .venv/bin/python bench/bench_estimator.py [--parts 15] [--repeat 7]

Accuracy on physics piles (``--piles N``): N piles per rod dropped and settled with
datagen's physics and rendered with its label renderer (through ``assembly.piles``,
as the trials do), optionally with the sensor model (``--sensor``); oracle masks
(``assembly.oracle``); ground truth from the poses. Prints the estimate-eval table:

    .venv/bin/python bench/bench_estimator.py --piles 10 --sensor
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def scene(n_parts: int, seed: int = 0, layout: str = "pile"):
    """Depth, K, function masks and object masks of ``n_parts`` flat rods: ``pile``
    (four layers, random positions and yaws: many rings hidden) or ``grid`` (side by
    side, every part fully seen: one candidate and one Graspability run per part)."""
    from funcbin.estimator import synthetic as S

    rng = np.random.default_rng([seed, n_parts])
    K = S.camera_K()
    rods = []
    for k in range(n_parts):
        if layout == "grid":
            row, col = divmod(k, 5)
            centre = (-0.36 + 0.15 * col + float(rng.uniform(-0.01, 0.01)), -0.2 + 0.17 * row)
            yaw = float(rng.uniform(-0.3, 0.3))
        else:
            centre = (float(rng.uniform(-0.22, 0.12)), float(rng.uniform(-0.16, 0.14)))
            yaw = float(rng.uniform(0, 2 * np.pi))
        rods.append(S.FlatRod(centre_xy=centre, yaw_rad=yaw, z_top_m=0.785 - 0.016 * (k % 4)))
    depth, *maps = S.render_rods(rods, K)
    masks, objects = S.rod_masks(rods, *maps)
    return depth, K, masks, objects


def speed(n_parts: int, repeat: int, layout: str) -> None:
    from funcbin.estimator.config import EstimatorConfig
    from funcbin.estimator.estimate import estimate

    depth, K, masks, objects = scene(n_parts, layout=layout)
    for method in ("function", "baseline"):
        cfg = EstimatorConfig(method=method)
        estimate(depth, K, masks, cfg, objects=objects)  # warm-up: imports
        times, cpu = [], []
        for _ in range(repeat):
            t, c = time.perf_counter(), time.process_time()
            est = estimate(depth, K, masks, cfg, objects=objects)
            times.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.process_time() - c) * 1e3)
        print(
            f"{layout} {method:8s}: {np.median(times):6.1f} ms wall, {np.median(cpu):6.1f} ms CPU, median of "
            f"{repeat} (min wall {min(times):.1f}) for 640x480, {n_parts} parts, {len(masks)} masks, "
            f"{cfg.graspability.orientations} orientations, {len(est['candidates'])} candidates; "
            f"load average {os.getloadavg()[0]:.1f}"
        )


def piles(n: int, rods: list[str], sensor: bool, seed: int, config: str | None) -> None:
    from funcbin.assembly import piles as ap
    from funcbin.assembly.config import CameraConfig, PileConfig
    from funcbin.assembly.oracle import oracle_masks
    from funcbin.datagen.decompose import collision_obj
    from funcbin.datagen.render import Renderer
    from funcbin.datagen.scene import bin_boxes
    from funcbin.datagen.sensor import SensorConfig, apply
    from funcbin.errors import UserError
    from funcbin.estimator import evaluate as ev
    from funcbin.estimator.config import load_config
    from funcbin.estimator.estimate import estimate
    from funcbin.labels import load_part, taxonomy

    cfgs = {m: load_config(config, method=m) for m in ("function", "baseline")}

    pile_cfg, cam = PileConfig(), CameraConfig()
    rows: dict[str, list] = {"function": [], "baseline": []}
    ms: dict[str, list] = {"function": [], "baseline": []}
    for ri, rod in enumerate(rods):
        part = load_part(f"labels/parts/{rod}.ply")
        obj = str(collision_obj(part, ".cache/funcbin/hulls"))
        renderer = Renderer(
            part, bin_boxes(pile_cfg.inner_size_m, pile_cfg.wall_height_m, pile_cfg.wall_thickness_m)
        )
        hole = next(r for r in part.regions if r.name == part.meta.get("assembly_region"))
        cat = {r.id: taxonomy.category_id(part.family, r.function, r.region_class) for r in part.regions}
        for t in range(n):
            poses = ap.settle_pile(part, obj, pile_cfg, np.random.default_rng([seed, ri, t]))
            maps = ap.render(renderer, poses, cam)
            masks, objects = oracle_masks(maps, part)
            K, T = maps["K"], maps["T_world_cam"]
            depth = maps["depth_m"]
            if sensor:
                rng = np.random.default_rng([seed + 1, ri, t])
                depth = apply(depth, maps["normal_cam"], SensorConfig(enabled=True), rng, K)
            inst, region = np.asarray(maps["instance"]), np.asarray(maps["region"])
            function = np.zeros(region.shape, np.uint8)
            for rid, c in cat.items():
                function[(region == rid + 1) & (inst > 0)] = c
            Tcw = np.linalg.inv(T)
            holes = []
            for k, P in poses.items():
                Tcp = Tcw @ P
                c = Tcp[:3, :3] @ hole.hole.centre + Tcp[:3, 3]
                a = Tcp[:3, :3] @ hole.hole.axis
                away = a if a[2] > 0 else -a
                holes.append({"part": k, "top": c - away * hole.hole.depth_m / 2, "axis": a,
                              "radius": hole.hole.diameter_m / 2})
            truth = {"holes": holes, "grasp_ids": {taxonomy.category_id(part.family, "grasping", None)},
                     "instance": inst, "function": function, "K": K}
            for method in rows:
                t0 = time.perf_counter()
                try:
                    est = estimate(depth, K, masks, cfgs[method], T, objects=objects)
                except UserError as e:
                    rows[method].append({"metrics": None, "error": str(e)})
                    continue
                ms[method].append((time.perf_counter() - t0) * 1e3)
                m = ev.score_candidate(est["candidates"][0], truth) if est["candidates"] else None
                rows[method].append({"metrics": m, "error": None if m else "no candidate"})
    print(f"{n} piles per rod of {', '.join(rods)}; sensor model {'on' if sensor else 'off'}; "
          f"config {config or 'defaults'}; "
          f"median ms per estimate: " + ", ".join(f"{k} {np.median(v):.1f}" for k, v in ms.items()))
    print(ev.markdown_table({m: ev.summarise(r) for m, r in rows.items()}, "oracle"), end="")


def main() -> None:
    import cv2

    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", type=int, default=15)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--layout", choices=("grid", "pile", "both"), default="both")
    ap.add_argument("--piles", type=int, default=0, help="physics piles per rod (accuracy)")
    ap.add_argument("--rods", default="rod_A,rod_B,rod_C,rod_D")
    ap.add_argument("--sensor", action="store_true", help="apply datagen's sensor model")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--config", help="estimator YAML for --piles (its method is replaced)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.piles:
        piles(args.piles, args.rods.split(","), args.sensor, args.seed, args.config)
    else:
        for layout in ("grid", "pile") if args.layout == "both" else (args.layout,):
            speed(args.parts, args.repeat, layout)


if __name__ == "__main__":
    main()
