"""One scene of a dataset: the pile settled (physics), the frames rendered, the COCO records
made; ``write_scene`` puts it on disk whole or not at all (see datagen/pipeline.py)."""

from __future__ import annotations

import logging
import os
import shutil
import socket
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from funcbin.datagen.config import (
    DatasetConfig,
    load_checked_part,
    part_file_label,
    resolve_part_path,
)
from funcbin.datagen.integrity import CHECKSUMS, checksum_text
from funcbin.datagen.layout import (
    SCENE_RECORDS,
    compact_json,
    image_id,
    scene_dir_name,
)
from funcbin.errors import UserError
from funcbin.io import dumps_json

log = logging.getLogger(__name__)


@dataclass
class PartAssets:
    part: object
    path: Path
    label: str
    obj: Path
    mass: dict
    hull_vertices: np.ndarray
    renderer: object = None


@dataclass
class SceneResult:
    scene: int
    frames: int
    attempts: int
    redraws: dict
    pick_stops: dict
    times: dict = field(default_factory=dict)
    pid: int = 0
    rss_mb: float = 0.0  # the worker's resident memory after this scene


class Generator:
    """Builds scenes of one config; holds the simulator, the parts and their renderers."""

    def __init__(self, cfg: DatasetConfig, source: str = "config"):
        from funcbin.datagen import decompose, physics, scene

        self.cfg = cfg
        self.source = source
        self.boxes = scene.bin_boxes(cfg.bin.inner_size_m, cfg.bin.wall_height_m,
                                     cfg.bin.wall_thickness_m, cfg.bin.floor_thickness_m)
        self.assets: dict[str, PartAssets] = {}
        for name in cfg.parts:
            if name in self.assets:
                continue
            part = load_checked_part(name, source)
            path = resolve_part_path(name, source)
            obj = decompose.collision_obj(part, cfg.physics.cache_dir, method=cfg.physics.decomposition,
                                          sectors=cfg.physics.sectors)
            self.assets[name] = PartAssets(
                part=part, path=path, label=part_file_label(path), obj=obj,
                mass=physics.mass_properties(part, cfg.physics.density_kg_m3),
                hull_vertices=np.asarray(part.mesh.convex_hull.vertices, dtype=np.float64),
            )
        self.sim = physics.Sim(cfg.physics.sim)

    def close(self):
        self.sim.close()

    def renderer(self, a: PartAssets):
        if a.renderer is None:
            from funcbin.datagen.render import Renderer

            a.renderer = Renderer(a.part, self.boxes)
        return a.renderer

    # -- physics -------------------------------------------------------------------
    def _orientation(self, rng: np.random.Generator) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        from funcbin.datagen.scene import random_rotation

        d = self.cfg.drop
        if d.orientation == "uniform":
            return random_rotation(rng)
        axis = rng.normal(size=3)
        axis[2] = 0.0
        axis /= max(np.linalg.norm(axis), 1e-12)
        tilt = rng.uniform(0.0, np.radians(d.max_tilt_deg))
        flip = np.pi if rng.random() < 0.5 else 0.0
        R = Rotation.from_rotvec(axis * tilt) * Rotation.from_euler("zx", [rng.uniform(0, 2 * np.pi), flip])
        return R.as_matrix()

    def drop(self, a: PartAssets, n: int, rng: np.random.Generator) -> tuple[list[int], int, str | None]:
        """Drop ``n`` parts; returns (body ids in part-id order, steps, fault or None)."""
        from funcbin.datagen import physics

        cfg, sim = self.cfg, self.sim
        sim.reset()
        sim.add_boxes(self.boxes)
        half = np.asarray(cfg.bin.inner_size_m, dtype=np.float64) / 2 - cfg.drop.margin_m
        bodies: list[int] = []
        steps = 0
        waves = np.array_split(np.arange(n), min(cfg.drop.waves, max(n, 1)))
        for wave in waves:
            for _ in wave:
                for _try in range(100):
                    R = self._orientation(rng)
                    pts = a.hull_vertices @ R.T
                    lo, hi = pts.min(0), pts.max(0)
                    if np.all(hi[:2] - lo[:2] < 2 * half):
                        break
                else:
                    raise UserError(f"{self.source}: bin.inner_size_m: part {a.part.name} "
                                    f"({np.round(a.part.mesh.extents, 3).tolist()} m) does not fit the bin")
                xy = rng.uniform(-half - lo[:2], half - hi[:2])
                body = sim.add_part(a.obj, a.mass, np.eye(4))
                physics.spawn_clear(sim, body, bodies, R, xy, z0_m=cfg.drop.gap_m - lo[2],
                                    gap_m=cfg.drop.gap_m)
                bodies.append(body)
            s, why = physics.settle_or_reason(sim, bodies, cfg.physics.settle)
            steps += s
            if why:
                return bodies, steps, why
        return bodies, steps, None

    def faults(self, a: PartAssets, bodies) -> tuple[str | None, dict]:
        from funcbin.datagen import physics

        c = self.cfg
        return physics.pile_faults(self.sim, bodies, a.hull_vertices, c.bin.inner_size_m, c.bin.wall_height_m,
                                   floor_tol_m=c.physics.floor_tol_m, wall_tol_m=c.physics.wall_tol_m,
                                   penetration_tol_m=c.physics.penetration_tol_m)

    def camera_pose(self, rng: np.random.Generator) -> np.ndarray:
        from funcbin.datagen.scene import look_at

        c = self.cfg.camera
        target = np.asarray(c.target_m, dtype=np.float64).copy()
        target[:2] += rng.uniform(-c.target_jitter_m, c.target_jitter_m, 2)
        eye = np.asarray(c.target_m, dtype=np.float64) + (0.0, 0.0, c.height_m)
        eye = eye + rng.uniform(-c.jitter_m, c.jitter_m, 3)
        return look_at(eye, target)

    # -- one scene -----------------------------------------------------------------
    def scene(self, i: int) -> tuple[dict, dict, dict[str, bytes], SceneResult]:
        """Generate scene ``i``: (scene.json dict, COCO records, {file name: bytes}, result)."""


        cfg = self.cfg
        name = cfg.parts[i % len(cfg.parts)]
        a = self.assets[name]
        times = Counter()
        bodies, attempt, rng, redraws = self._pile(a, i, times)
        ids = {b: k + 1 for k, b in enumerate(bodies)}  # part id k >= 1 in drop order
        initial = {ids[b]: self.sim.pose(b) for b in bodies}
        renderer = self.renderer(a)
        fam = a.part.family
        object_cat = 1 + sorted({self.assets[p].part.family for p in cfg.parts}).index(fam)
        files: dict[str, bytes] = {}
        frames, images, fn_anns, obj_anns = [], [], [], []
        removed: list[int] = []
        pick_stops: Counter = Counter()
        live = list(bodies)
        for step in range(cfg.picking_steps + 1):
            if step > 0:
                why = self._pick_top(a, live, ids, removed, times)
                if why is not None:
                    pick_stops[why] += 1
                    break
            poses = {ids[b]: self.sim.pose(b) for b in live}
            for v in range(cfg.views_per_pile):
                fr, im, fa, oa = self._frame(i, len(frames), step, v, a, poses, removed, renderer, rng,
                                             object_cat, times, files)
                frames.append(fr)
                images.append(im)
                fn_anns += fa
                obj_anns += oa
        scene_json = {
            "scene": i, "seed": [cfg.seed, i], "attempt": attempt, "part": a.part.name,
            "part_file": a.label, "family": fam,
            "bin": {"inner_size_m": list(cfg.bin.inner_size_m), "wall_height_m": cfg.bin.wall_height_m,
                    "wall_thickness_m": cfg.bin.wall_thickness_m,
                    "floor_thickness_m": cfg.bin.floor_thickness_m},
            "parts": [{"id": k, "T_world_part": initial[k].tolist()} for k in sorted(initial)],
            "frames": frames,
        }
        records = {"images": images, "functions": fn_anns, "objects": obj_anns,
                   "redraws": dict(sorted(redraws.items())), "pick_stops": dict(sorted(pick_stops.items())),
                   "attempts": attempt + 1}
        result = SceneResult(i, len(frames), attempt + 1, dict(redraws), dict(pick_stops), dict(times))
        return scene_json, records, files, result

    def _pile(self, a, i: int, times: Counter):
        """A settled pile of scene ``i`` without faults: (bodies, attempt, its rng, redraws)."""
        cfg = self.cfg
        redraws: Counter = Counter()
        t0 = time.perf_counter()
        for attempt in range(cfg.physics.max_attempts):
            rng = np.random.default_rng([cfg.seed, i, attempt])
            lo, hi = cfg.parts_per_scene
            n = int(rng.integers(lo, hi + 1))
            bodies, _steps, why = self.drop(a, n, rng)
            if why is None:
                why, _fig = self.faults(a, bodies)
            if why is None:
                break
            redraws[why] += 1
        else:
            raise RuntimeError(f"scene {i}: no valid pile in {cfg.physics.max_attempts} attempts "
                               f"({dict(redraws)}); fewer parts, a bigger bin or physics.max_attempts")
        times["physics"] += time.perf_counter() - t0
        return bodies, attempt, rng, redraws

    def _pick_top(self, a, live: list, ids: dict, removed: list, times: Counter) -> str | None:
        """Take the highest part out and let the rest settle; the reason to stop, or None."""
        from funcbin.datagen import physics

        cfg = self.cfg
        t1 = time.perf_counter()
        top = max(live, key=lambda b: self.sim.pose(b)[2, 3])
        removed.append(ids[top])
        live.remove(top)
        self.sim.remove(top)
        _s, why = physics.settle_or_reason(self.sim, live, cfg.physics.settle,
                                           max_steps=cfg.physics.settle.pick_max_steps)
        if why is None:
            why, _fig = self.faults(a, live)
        times["physics"] += time.perf_counter() - t1
        return why

    def _frame(self, i, f, step, v, a, poses, removed, renderer, rng, object_cat, times, files):
        """Frame ``f`` of scene ``i``: (scene.json frame, COCO image, function and object
        annotations); its PNGs go into ``files``."""
        import cv2

        from funcbin.datagen import coco, sensor
        from funcbin.depth import m_to_mm
        from funcbin.labels import taxonomy

        cfg = self.cfg
        K = cfg.camera.K()
        W, H = cfg.camera.width, cfg.camera.height
        T_wc = self.camera_pose(rng)
        t1 = time.perf_counter()
        maps = renderer.render(poses, K, T_wc, W, H)
        depth = sensor.apply(maps["depth_m"], maps["normal_cam"], cfg.sensor, rng, K)
        times["render"] += time.perf_counter() - t1
        t1 = time.perf_counter()
        iid = image_id(i, f)
        fa, oa, stats = coco.frame_records(maps, a.part, iid, 1, cfg.min_visible_px,
                                           cfg.torchvision_compatible, part_ids=sorted(poses),
                                           object_category_id=object_cat)
        stem = f"f{f:02d}"
        image = {"id": iid, "file_name": f"scenes/{scene_dir_name(i)}/{stem}.depth.png",
                 "width": W, "height": H, "scene": i, "frame": f}
        for key, arr in (("depth", m_to_mm(depth)), ("instance", maps["instance"]),
                         ("function", maps["function"]), ("region", maps["region"]),
                         ("hole", maps["hole"])):
            ok, png = cv2.imencode(".png", arr)
            if not ok:
                raise RuntimeError(f"scene {i}: PNG encoding of {key} failed")
            files[f"{stem}.{key}.png"] = png.tobytes()
        T_cw = np.linalg.inv(T_wc)
        holes = [r for r in a.part.regions if r.function == "action" and r.hole is not None]
        frame = {
            "frame": f, "pick_step": step, "view": v,
            "camera": {"K": K.tolist(), "T_world_cam": T_wc.tolist(), "width": W, "height": H},
            "removed": list(removed),
            "parts": [self._part_record(k, poses[k], T_cw, stats.get(k), maps, holes, a, taxonomy)
                      for k in sorted(poses)],
        }
        times["write"] += time.perf_counter() - t1
        return frame, image, fa, oa

    def _part_record(self, k, T_wp, T_cw, st, maps, holes, a, taxonomy) -> dict:
        T_cp = T_cw @ T_wp
        hv = a.hull_vertices @ T_wp[:3, :3].T + T_wp[:3, 3]
        b = self.cfg.bin
        tol = self.cfg.physics.wall_tol_m
        in_bin = bool(np.all(np.abs(hv[:, 0]) <= b.inner_size_m[0] / 2 + tol)
                      and np.all(np.abs(hv[:, 1]) <= b.inner_size_m[1] / 2 + tol)
                      and hv[:, 2].min() >= -self.cfg.physics.floor_tol_m
                      and hv[:, 2].min() <= b.wall_height_m)
        st = st or {"visible_px": 0, "regions": [], "holes": []}
        sil = int(maps["silhouette_px"].get(k, 0))
        hole_px = {h["region"]: h["visible_px"] for h in st["holes"]}
        hole_recs = []
        for r in holes:
            c_w = T_wp[:3, :3] @ np.asarray(r.hole.centre) + T_wp[:3, 3]
            a_w = T_wp[:3, :3] @ np.asarray(r.hole.axis)
            c_c = T_cp[:3, :3] @ np.asarray(r.hole.centre) + T_cp[:3, 3]
            a_c = T_cp[:3, :3] @ np.asarray(r.hole.axis)
            hole_recs.append({
                "region": r.name, "category_id": taxonomy.category_id(a.part.family, r.function, r.region_class),
                "centre_world": c_w.tolist(), "axis_world": a_w.tolist(), "centre_cam": c_c.tolist(),
                "axis_cam": a_c.tolist(), "diameter_m": float(r.hole.diameter_m),
                "visible_px": int(hole_px.get(r.name, 0)),
            })
        return {
            "id": int(k), "T_world_part": T_wp.tolist(), "T_cam_part": T_cp.tolist(), "in_bin": in_bin,
            "visible_px": int(st["visible_px"]), "silhouette_px": sil,
            "visible_fraction": float(st["visible_px"] / sil) if sil else 0.0,
            "regions": st["regions"], "holes": hole_recs,
        }


# -- writing --------------------------------------------------------------------------
def write_scene(out_dir: Path, i: int, scene_json: dict, records: dict, files: dict[str, bytes]) -> Path:
    """Write a scene folder under a temporary name, then rename it into place."""
    scenes = out_dir / "scenes"
    final = scenes / scene_dir_name(i)
    tmp = scenes / f".tmp-{scene_dir_name(i)}-{socket.gethostname()}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    files = {**files, SCENE_RECORDS: compact_json(records).encode("utf-8"),
             "scene.json": dumps_json(scene_json).encode("utf-8")}
    try:
        for fname, data in files.items():
            (tmp / fname).write_bytes(data)
        (tmp / CHECKSUMS).write_text(checksum_text(files), encoding="utf-8")
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


