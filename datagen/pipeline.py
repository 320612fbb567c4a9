"""Dataset generation: scene i of a dataset depends only on (seed, i).

One scene = one settled pile of one part type; frames = ``views_per_pile`` jittered
camera views of the pile, then of the pile after each picking step (the top part taken
away and the rest settled again). Attempt j of scene i draws from
``default_rng([seed, i, j])``; an attempt whose pile has a part below the floor, out of
the bin, interpenetrating another beyond tolerance, or still moving is drawn again and
its reason counted.

A scene folder is written under a temporary name and renamed, so it is whole or
absent; ``--resume`` skips whole folders. Each folder keeps its COCO records
(``annotations.json``), so the COCO files are assembled from the folders alone
(``finalize``): shards merged, resumed runs and straight runs give the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import socket
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from funcbin import __version__
from funcbin.config import to_dict
from funcbin.datagen.config import (
    MAX_FRAMES_PER_SCENE,
    DatasetConfig,
    load_checked_part,
    part_file_label,
    resolve_part_path,
)
from funcbin.datagen.integrity import CHECKSUMS, checksum_text, damage
from funcbin.errors import UserError
from funcbin.io import dumps_json, write_json, write_text

log = logging.getLogger(__name__)

FORMAT = "funcbin-dataset/1"
SCENE_RECORDS = "annotations.json"
RUN_CONFIG = "config.json"  # written first: the resolved config a partial folder belongs to


def compact_json(obj) -> str:
    """Sorted keys, no whitespace: same object, same bytes, and json's C encoder (the
    indented canonical form goes through the pure-Python one, ~10x slower on COCO)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n"


def scene_dir_name(i: int) -> str:
    return f"{i:06d}"


def image_id(scene: int, frame: int) -> int:
    """COCO image id, fixed by (scene, frame) so shards and resumed runs agree."""
    return scene * MAX_FRAMES_PER_SCENE + frame + 1


def config_dict(cfg: DatasetConfig) -> dict:
    return json.loads(dumps_json(to_dict(cfg)))


def config_hash(cfg: DatasetConfig) -> str:
    return hashlib.sha256(dumps_json(config_dict(cfg)).encode()).hexdigest()


# -- one worker's state ----------------------------------------------------------------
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
        import cv2

        from funcbin.datagen import coco, physics, sensor
        from funcbin.depth import m_to_mm
        from funcbin.labels import taxonomy

        cfg = self.cfg
        name = cfg.parts[i % len(cfg.parts)]
        a = self.assets[name]
        times = Counter()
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
        ids = {b: k + 1 for k, b in enumerate(bodies)}  # part id k >= 1 in drop order
        initial = {ids[b]: self.sim.pose(b) for b in bodies}
        K = cfg.camera.K()
        W, H = cfg.camera.width, cfg.camera.height
        renderer = self.renderer(a)
        fam = a.part.family
        object_cat = 1 + sorted({self.assets[p].part.family for p in cfg.parts}).index(fam)
        holes = [r for r in a.part.regions if r.function == "action" and r.hole is not None]
        files: dict[str, bytes] = {}
        frames, images, fn_anns, obj_anns = [], [], [], []
        removed: list[int] = []
        pick_stops: Counter = Counter()
        live = list(bodies)
        for step in range(cfg.picking_steps + 1):
            if step > 0:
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
                if why is not None:
                    pick_stops[why] += 1
                    break
            poses = {ids[b]: self.sim.pose(b) for b in live}
            for v in range(cfg.views_per_pile):
                f = len(frames)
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
                fn_anns += fa
                obj_anns += oa
                stem = f"f{f:02d}"
                images.append({"id": iid, "file_name": f"scenes/{scene_dir_name(i)}/{stem}.depth.png",
                               "width": W, "height": H, "scene": i, "frame": f})
                for key, arr in (("depth", m_to_mm(depth)), ("instance", maps["instance"]),
                                 ("function", maps["function"]), ("region", maps["region"]),
                                 ("hole", maps["hole"])):
                    ok, png = cv2.imencode(".png", arr)
                    if not ok:
                        raise RuntimeError(f"scene {i}: PNG encoding of {key} failed")
                    files[f"{stem}.{key}.png"] = png.tobytes()
                T_cw = np.linalg.inv(T_wc)
                frames.append({
                    "frame": f, "pick_step": step, "view": v,
                    "camera": {"K": K.tolist(), "T_world_cam": T_wc.tolist(), "width": W, "height": H},
                    "removed": list(removed),
                    "parts": [self._part_record(k, poses[k], T_cw, stats.get(k), maps, holes, a, taxonomy)
                              for k in sorted(poses)],
                })
                times["write"] += time.perf_counter() - t1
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


_WORKER: dict = {}


def _worker_init(cfg: DatasetConfig, source: str, out_dir: str, log_level: int):
    logging.getLogger().setLevel(log_level)
    _WORKER["gen"] = Generator(cfg, source)
    _WORKER["out"] = Path(out_dir)


def _worker_scene(i: int) -> SceneResult:
    gen: Generator = _WORKER["gen"]
    scene_json, records, files, result = gen.scene(i)
    t = time.perf_counter()
    write_scene(_WORKER["out"], i, scene_json, records, files)
    result.times["write"] = result.times.get("write", 0.0) + time.perf_counter() - t
    result.pid, result.rss_mb = os.getpid(), _rss_mb()
    return result


def _rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def parse_shard(text: str | None) -> tuple[int, int]:
    """``K/N`` (or None: from SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT or
    JOB_COMPLETION_INDEX/FUNCBIN_SHARD_COUNT; else 0/1)."""
    if text is None:
        env = os.environ
        if "SLURM_ARRAY_TASK_ID" in env and "SLURM_ARRAY_TASK_COUNT" in env:
            k = int(env["SLURM_ARRAY_TASK_ID"]) - int(env.get("SLURM_ARRAY_TASK_MIN", "0"))
            text = f"{k}/{env['SLURM_ARRAY_TASK_COUNT']}"
        elif "JOB_COMPLETION_INDEX" in env:
            n = env.get("FUNCBIN_SHARD_COUNT")
            if n is None:
                raise UserError("JOB_COMPLETION_INDEX is set: also set FUNCBIN_SHARD_COUNT to the job's completions")
            text = f"{env['JOB_COMPLETION_INDEX']}/{n}"
        else:
            return 0, 1
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise UserError(f"--shard {text!r}: expected K/N, e.g. 0/4") from None
    if not 0 <= k < n:
        raise UserError(f"--shard {text}: need 0 <= K < N")
    return k, n


def scene_folders(out_dir: Path) -> dict[int, Path]:
    """Scene id -> folder of every (finished or damaged) scene folder under ``out_dir``."""
    scenes = Path(out_dir) / "scenes"
    if not scenes.is_dir():
        return {}
    return {int(p.name): p for p in sorted(scenes.iterdir()) if p.is_dir() and p.name.isdigit()}


def complete_scenes(out_dir: Path) -> set[int]:
    """Ids of the scenes whose files all match their checksums; each damaged one is logged."""
    done = set()
    for i, p in scene_folders(out_dir).items():
        why = damage(p)
        if why is None:
            done.add(i)
        else:
            log.warning("%s: scene %d is damaged: %s", out_dir, i, why)
    return done


def prepare_out(out_dir: Path, cfg: DatasetConfig, resume: bool, shard: tuple[int, int] = (0, 1)) -> None:
    """Create ``out_dir`` (or check it belongs to this config when resuming).

    Leftover temporary scene folders of this shard's scenes (a killed run's) are removed;
    other shards' are left alone, so shards may share one folder (all with --resume).
    """
    cfg_path = out_dir / RUN_CONFIG
    if cfg_path.is_file():
        old = json.loads(cfg_path.read_text(encoding="utf-8"))
        if old != config_dict(cfg):
            raise UserError(f"{out_dir}: holds a dataset of another config; use a new --out "
                            "(or delete the folder)")
        if not resume:
            raise UserError(f"{out_dir}: already holds a dataset; pass --resume to finish it or "
                            "choose a new --out")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise UserError(f"{out_dir}: exists and is not a funcbin dataset folder; choose a new --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(cfg_path, config_dict(cfg))
    scenes = out_dir / "scenes"
    scenes.mkdir(exist_ok=True)
    k, n = shard
    for p in scenes.iterdir():
        parts = p.name.split("-")
        if p.name.startswith(".tmp-") and len(parts) >= 3 and parts[1].isdigit() and int(parts[1]) % n == k:
            shutil.rmtree(p, ignore_errors=True)  # a killed run's unfinished scene


def generate(cfg: DatasetConfig, out_dir: str | Path, workers: int = 1, shard: tuple[int, int] = (0, 1),
             resume: bool = False, source: str = "config", progress: bool = True) -> dict:
    """Generate the scenes of ``shard`` into ``out_dir``; finalize when all are there.

    Returns a summary: scenes written, frames, redraws by reason, timings, whether the
    dataset was finalized.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    k, n = shard
    prepare_out(out_dir, cfg, resume, shard)
    done = complete_scenes(out_dir)
    todo = [i for i in range(cfg.scenes) if i % n == k and i not in done]
    # decompositions once, before the workers start (they find them in the cache)
    prepare_collision_objs(cfg, source)
    summary = {"written": 0, "frames": 0, "redraws": Counter(), "times": Counter(), "skipped": len(done),
               "rss_mb": {}}
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), unit="scene", disable=not progress or not todo, desc="dataset")

    def take(res: SceneResult):
        summary["written"] += 1
        summary["frames"] += res.frames
        summary["redraws"].update(res.redraws)
        summary["times"].update(res.times)
        first = summary["rss_mb"].setdefault(res.pid, [res.rss_mb, res.rss_mb, res.rss_mb])
        first[1], first[2] = res.rss_mb, max(first[2], res.rss_mb)  # [first, last, max]
        el = time.perf_counter() - t0
        bar.set_postfix_str(f"{summary['frames'] / max(el, 1e-9):.2f} frames/s")
        bar.update(1)

    try:
        if workers <= 1 or len(todo) <= 1:
            _worker_init(cfg, source, str(out_dir), logging.getLogger().level)
            try:
                for i in todo:
                    take(_worker_scene(i))
            finally:
                _WORKER.pop("gen").close()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init,
                          initargs=(cfg, source, str(out_dir), logging.getLogger().level),
                          maxtasksperchild=None) as pool:
                for res in pool.imap_unordered(_worker_scene, todo, chunksize=1):
                    take(res)
    finally:
        bar.close()
    summary["elapsed_s"] = time.perf_counter() - t0
    summary["finalized"] = False
    if complete_scenes(out_dir) >= set(range(cfg.scenes)):
        finalize(out_dir, cfg)
        summary["finalized"] = True
    return summary


def prepare_collision_objs(cfg: DatasetConfig, source: str) -> None:
    """Compute (cache) every part's collision OBJ in this process."""
    from funcbin.datagen import decompose

    for name in dict.fromkeys(cfg.parts):
        decompose.collision_obj(load_checked_part(name, source), cfg.physics.cache_dir,
                                method=cfg.physics.decomposition, sectors=cfg.physics.sectors)


SPLIT_ORDER = ("train", "val", "test")


def split_order(names) -> list[str]:
    """train, val, test first, then any other split alphabetically: the order never depends on
    how the config's mapping was written or read back (config.json's keys are sorted)."""
    return sorted(names, key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s))


def split_of(cfg: DatasetConfig) -> dict[str, list[int]]:
    """Scenes per split: contiguous blocks in :func:`split_order` (scenes are i.i.d. draws)."""
    n = cfg.scenes
    names = split_order(cfg.splits)
    bounds = np.rint(np.cumsum([cfg.splits[s] for s in names]) * n).astype(int)
    out, start = {}, 0
    for s, end in zip(names, bounds, strict=True):
        out[s] = list(range(start, int(end)))
        start = int(end)
    return out


def finalize(out_dir: str | Path, cfg: DatasetConfig) -> Path:
    """Assemble the COCO files per split and dataset.json from the scene folders."""
    from funcbin.datagen import coco
    from funcbin.labels import taxonomy

    out_dir = Path(out_dir)
    families = sorted({load_checked_part(p).family for p in cfg.parts})
    if len(families) != 1:
        log.warning("parts of several families (%s): function categories are the first's", families)
    categories = taxonomy.categories(families[0])
    object_categories = taxonomy.object_categories(families)
    splits = split_of(cfg)
    counts = {"scenes": cfg.scenes, "frames": 0, "images": {}, "function_annotations": {},
              "object_annotations": {}, "redraws": Counter(), "pick_stops": Counter(), "attempts": 0}
    for split, ids in splits.items():
        images, fns, objs = [], [], []
        for i in ids:
            rec = json.loads((out_dir / "scenes" / scene_dir_name(i) / SCENE_RECORDS).read_text(encoding="utf-8"))
            images += rec["images"]
            fns += rec["functions"]
            objs += rec["objects"]
            counts["redraws"].update(rec["redraws"])
            counts["pick_stops"].update(rec["pick_stops"])
            counts["attempts"] += rec["attempts"]
        counts["frames"] += len(images)
        counts["images"][split] = len(images)
        counts["function_annotations"][split] = len(fns)
        counts["object_annotations"][split] = len(objs)
        write_text(out_dir / "annotations" / f"functions_{split}.json",
                   compact_json(coco.build(images, fns, categories)))
        write_text(out_dir / "annotations" / f"objects_{split}.json",
                   compact_json(coco.build(images, objs, object_categories)))
    counts["redraws"] = dict(sorted(counts["redraws"].items()))
    counts["pick_stops"] = dict(sorted(counts["pick_stops"].items()))
    from funcbin.datagen.scene import bin_boxes

    boxes = bin_boxes(cfg.bin.inner_size_m, cfg.bin.wall_height_m, cfg.bin.wall_thickness_m,
                      cfg.bin.floor_thickness_m)
    parts = {}
    for name in cfg.parts:
        part = load_checked_part(name)
        parts[part.name] = part_file_label(resolve_part_path(name))
    manifest = {
        "format": FORMAT, "version": __version__, "config": config_dict(cfg), "seed": cfg.seed,
        "parts": parts,
        "bin": {"inner_size_m": list(cfg.bin.inner_size_m), "wall_height_m": cfg.bin.wall_height_m,
                "wall_thickness_m": cfg.bin.wall_thickness_m, "floor_thickness_m": cfg.bin.floor_thickness_m,
                "boxes": [{"centre": c.tolist(), "half_extents": h.tolist()} for c, h in boxes]},
        "camera": {"K": cfg.camera.K().tolist(), "width": cfg.camera.width, "height": cfg.camera.height},
        "family": families[0], "categories": categories, "object_categories": object_categories,
        "splits": splits, "counts": counts,
        "encoding": {"name": "depth_u8", "p_min_m": cfg.encoding.p_min_m, "p_max_m": cfg.encoding.p_max_m},
    }
    return write_json(out_dir / "dataset.json", manifest)


def merge(out_dir: str | Path, shard_dirs: list[str | Path]) -> Path:
    """Join shard folders of one config into ``out_dir`` and finalize it."""
    from funcbin.config import from_dict

    out_dir = Path(out_dir)
    cfgs = []
    for d in shard_dirs:
        p = Path(d) / RUN_CONFIG
        if not p.is_file():
            raise UserError(f"{d}: not a funcbin dataset shard (no {RUN_CONFIG})")
        cfgs.append(json.loads(p.read_text(encoding="utf-8")))
    if any(c != cfgs[0] for c in cfgs[1:]):
        raise UserError(f"{shard_dirs[0]} and the other shards were made from different configs; "
                        "merge only shards of one config")
    cfg = from_dict(DatasetConfig, cfgs[0], source=str(Path(shard_dirs[0]) / RUN_CONFIG))
    have: dict[int, Path] = {}
    for d in shard_dirs:
        for i, p in scene_folders(Path(d)).items():
            why = damage(p)
            if why is not None:
                raise UserError(f"{p}: scene {i} is damaged: {why}; regenerate it with "
                                f"`funcbin dataset --resume` on that shard, then merge again")
            have.setdefault(i, p)
    missing = sorted(set(range(cfg.scenes)) - set(have))
    if missing:
        raise UserError(f"merge: scenes {missing[:5]}{' ...' if len(missing) > 5 else ''} are in none of "
                        f"the shards ({len(missing)} missing); finish those shards (--resume) first")
    if (out_dir / RUN_CONFIG).is_file():
        if json.loads((out_dir / RUN_CONFIG).read_text(encoding="utf-8")) != cfgs[0]:
            raise UserError(f"{out_dir}: holds a dataset of another config; choose a new OUT")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise UserError(f"{out_dir}: exists and is not a funcbin dataset folder; choose a new OUT")
    (out_dir / "scenes").mkdir(parents=True, exist_ok=True)
    write_json(out_dir / RUN_CONFIG, cfgs[0])
    for i in range(cfg.scenes):
        dst = out_dir / "scenes" / scene_dir_name(i)
        src = have[i]
        if src.resolve() == dst.resolve() or (dst.exists() and damage(dst) is None):
            continue
        if dst.exists():
            shutil.rmtree(dst)
        tmp = out_dir / "scenes" / f".tmp-{scene_dir_name(i)}-{os.getpid()}"
        shutil.copytree(src, tmp)
        os.rename(tmp, dst)
    return finalize(out_dir, cfg)
