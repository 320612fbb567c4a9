"""``funcbin trials``: N trials per rod per method, over a process pool, to tables and a CSV.

A *job* is one (rod, trial index): one pile (settled here from the seed, or a dataset
frame), its oracle or model masks, then, for each method, an estimate and a physical
trial on that same pile, so methods are compared on identical scenes. Job j's pile
depends only on ``(seed, rod index, trial index)`` and every trial starts from a reset
world, so the table does not depend on the number of workers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from funcbin.assembly.config import METHOD_PRESETS, TrialsConfig
from funcbin.errors import UserError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Job:
    rod: str
    rod_index: int
    trial: int
    snapshot: bool
    dataset: str | None = None
    scene: int | None = None
    frame: int | None = None


@dataclass(frozen=True)
class Source:
    """Where masks come from: ``"oracle"`` or a model bundle/checkpoint path."""

    masks: str = "oracle"
    model: str | None = None
    objects_model: str | None = None


# --------------------------------------------------------------------------- worker state

_STATE: dict = {}


def _part(cfg: TrialsConfig, rod: str):
    """(Part, collision OBJ path, datagen Renderer), cached per worker process."""
    key = ("part", rod)
    if key not in _STATE:
        from funcbin.datagen.decompose import collision_obj
        from funcbin.datagen.render import Renderer
        from funcbin.datagen.scene import bin_boxes
        from funcbin.labels import load_part
        from funcbin.paths import parts_dir

        path = parts_dir(cfg.parts_dir) / f"{rod}.ply"
        if not path.is_file():
            raise UserError(f"{path}: part file not found; rods: the names of {path.parent}/*.ply "
                            "(set parts_dir: to your parts folder)")
        part = load_part(path)
        obj = collision_obj(part, cfg.cache_dir)
        p = cfg.pile
        _STATE[key] = (part, str(obj), Renderer(part, bin_boxes(p.inner_size_m, p.wall_height_m,
                                                                p.wall_thickness_m)))
    return _STATE[key]


def _client(cfg: TrialsConfig) -> int:
    if "client" not in _STATE:
        from funcbin.assembly import world

        _STATE["client"] = world.new_client(cfg.trial.timestep_s, cfg.trial.solver_iterations)
    return _STATE["client"]


def _predictor(path: str):
    key = ("model", path)
    if key not in _STATE:
        from funcbin import infer

        _STATE[key] = infer.load(path)
    return _STATE[key]


def _estimator_cfg(cfg: TrialsConfig, method: str):
    """The estimator config of ``method``: the YAML, then ``estimator_overrides``, then the
    method preset (method, weights), each merging into nested keys."""
    from funcbin.config import from_dict, load_yaml
    from funcbin.estimator.config import EstimatorConfig

    data = load_yaml(cfg.estimator) if cfg.estimator else {}
    # the bin is part of the cell: the robot knows its inner volume (not the parts' poses)
    hx, hy = (0.5 * float(v) for v in cfg.pile.inner_size_m)
    cell = {"bin_inner_box_m": [[-hx, -hy, 0.0], [hx, hy, float(cfg.pile.wall_height_m)]],
            "pre_grasp_m": float(cfg.trial.pre_grasp_m)}
    data = _merge(cell, data)
    for over in (cfg.estimator_overrides, METHOD_PRESETS[method]):
        data = _merge(data, over)
    return from_dict(EstimatorConfig, data, source=cfg.estimator or "trials config: estimator_overrides")


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def model_masks(predictor, depth_m: np.ndarray, est_cfg) -> list[dict]:
    """Detections of a function model -> the estimator's mask dicts (no part ids)."""
    from funcbin.estimator.sources import model_masks as masks_of

    return masks_of(predictor, depth_m, est_cfg.mask_threshold, est_cfg.min_score)


def model_objects(predictor, depth_m: np.ndarray, est_cfg) -> list[dict]:
    from funcbin.estimator.sources import model_objects as objects_of

    return objects_of(predictor, depth_m, est_cfg.mask_threshold, est_cfg.min_score)


def _camera_rng(cfg: TrialsConfig, job: Job) -> np.random.Generator:
    """The sensor noise of every image taken in ``job`` (a stream of its own: the pile's
    settling draws from ``[seed, rod, trial]``)."""
    return np.random.default_rng([cfg.seed, job.rod_index, job.trial, 1])


def _scene_of(cfg: TrialsConfig, job: Job, part, obj, renderer, cam_rng) -> tuple[dict, dict, dict]:
    """(poses {k: T}, bin spec, maps with depth_m/instance/region/hole/K/T_world_cam)."""
    from funcbin.assembly import piles

    if job.dataset is None:
        rng = np.random.default_rng([cfg.seed, job.rod_index, job.trial])
        poses = piles.settle_pile(part, obj, cfg.pile, rng)
        return poses, cfg.pile.bin, piles.render(renderer, poses, cfg.camera, cfg.sensor, cam_rng)
    from funcbin.datagen.io import load_frame

    maps = load_frame(job.dataset, job.scene, job.frame)
    fr = maps["frame"]
    removed = {int(k) for k in fr.get("removed", [])}
    poses = {int(p["id"]): np.asarray(p["T_world_part"], dtype=np.float64) for p in fr["parts"]
             if int(p["id"]) not in removed}
    return poses, maps["scene"]["bin"], maps


def run_job(cfg: TrialsConfig, source: Source, job: Job) -> tuple[list[dict], dict]:
    """One pile, every method. Returns (CSV rows, {"<method>/<grasp|insert>": image})."""
    from funcbin.assembly import piles
    from funcbin.assembly.trial import TrialScene, run_trial
    from funcbin.datagen.scene import in_bin
    from funcbin.estimator.estimate import estimate

    part, obj, renderer = _part(cfg, job.rod)
    cam_rng = _camera_rng(cfg, job)
    poses, bin_spec, maps = _scene_of(cfg, job, part, obj, renderer, cam_rng)
    scene = TrialScene(part, obj, sorted(poses.items()), bin_spec)
    # one inference per pile, shared by the methods (thresholds: the first method's)
    masks, objects = _masks_of(cfg, source, maps, part)
    rows, images = [], {}
    # a retry re-images the pile with this run's renderer: only piles in its own bin
    retry_ok = dict(bin_spec) == cfg.pile.bin or cfg.retries == 0
    if not retry_ok:
        log.warning("%s trial %d: the dataset's bin is not the config's pile bin; no retries",
                    job.rod, job.trial)
    for method in cfg.methods:
        if method == "gt":
            from funcbin.assembly.groundtruth import ground_truth_candidate

            cand = ground_truth_candidate(part, poses, maps, bin_spec)
            res = run_trial(scene, cand, cfg.trial, cid=_client(cfg), snapshots=job.snapshot)
            rows.append(_row(job, method, poses, cand, res, ""))
            images.update({f"{method}/{n}": im for n, im in res.images.items()})
            continue
        est_cfg = _estimator_cfg(cfg, method)
        a_scene, a_maps, a_masks, a_objects = scene, maps, masks, objects
        tried: list[np.ndarray] = []
        reasons: list[str] = []
        moved, refused, fresh = 0, 0, True
        while True:
            if fresh:
                if moved:  # re-image the pile as the failed attempt left it (parts pushed out are gone)
                    a_poses = {k: T for k, T in res.pile_after.items()
                               if in_bin(T[:3, 3], cfg.pile.inner_size_m, cfg.pile.wall_height_m, margin_m=0.01)}
                    a_scene = TrialScene(part, obj, sorted(a_poses.items()), bin_spec)
                    a_maps = piles.render(renderer, a_poses, cfg.camera, cfg.sensor, cam_rng)
                    a_masks, a_objects = _masks_of(cfg, source, a_maps, part)
                found, w = [], ""
                try:
                    e = estimate(a_maps["depth_m"], a_maps["K"], a_masks, est_cfg, a_maps["T_world_cam"],
                                 objects=a_objects, avoid_world=tried or None,
                                 mask_source="oracle" if source.masks == "oracle" else "model")
                    found, w = e["candidates"], e.get("reason", "")
                except UserError as e:
                    w = str(e)
                if not found:
                    log.debug("%s trial %d %s: no estimate: %s", job.rod, job.trial, method, w)
                fresh = False
            c = _untried(found, tried)
            if reasons and c is None:
                break  # nothing new to try: the last failure stands
            cand, why = c, w
            res = run_trial(a_scene, cand, cfg.trial, cid=_client(cfg), snapshots=job.snapshot,
                            look=_looker(cfg, source, part, renderer, est_cfg, cam_rng) if cfg.second_look else None)
            reasons.append(res.reason or "success")
            if res.success or res.pile_after is None or res.tried_g is None:
                break
            tried.append(np.asarray(res.tried_g))
            if res.refused:  # the planner refused it before the arm moved: the next candidate, same image
                refused += 1
                continue
            moved += 1
            if moved > (cfg.retries if retry_ok else 0):
                break
            fresh = True
        rows.append({**_row(job, method, poses, cand, res, why), "attempts": len(reasons) - refused,
                     "refused": refused, "reasons": ";".join(reasons)})
        images.update({f"{method}/{n}": im for n, im in res.images.items()})
    return rows, images


def _looker(cfg: TrialsConfig, source: Source, part, renderer, est_cfg, cam_rng):
    """The second look for ``run_trial``: the cell's camera images the part held above the
    bin (rendered alone at its pose in the grip, the gripper's palm and pads in front of
    it), masks come from the same source as the pile's, and the method measures its action
    points there (``estimator.estimate.action_points``)."""
    from funcbin.assembly import piles
    from funcbin.assembly.geometry import box_depth
    from funcbin.estimator.estimate import action_points

    def look(pid, T_world_part, boxes, a_expected):
        maps = piles.render(renderer, {int(pid): T_world_part}, cfg.camera, cfg.sensor, cam_rng)
        occlude(maps, box_depth(maps["K"], maps["T_world_cam"], cfg.camera.width, cfg.camera.height, boxes))
        masks, objects = _masks_of(cfg, source, maps, part)
        try:
            return action_points(maps["depth_m"], maps["K"], masks, est_cfg, maps["T_world_cam"], objects=objects)
        except UserError:
            return []

    return look


def occlude(maps: dict, front_m: np.ndarray) -> dict:
    """Put an occluder of depth ``front_m`` (H, W; inf where none) in front of a rendered
    frame's ``maps`` in place: where it is nearer, depth is its depth and every label map 0."""
    d = maps["depth_m"]
    near = np.isfinite(front_m) & ((d <= 0) | (front_m < d))
    d[near] = front_m[near].astype(d.dtype)
    for k in ("instance", "region", "hole", "hole_region"):
        if maps.get(k) is not None:
            maps[k][near] = 0
    return maps


def _masks_of(cfg: TrialsConfig, source: Source, maps: dict, part):
    """(function masks, object masks or None) of a rendered pile, as ``run_job`` makes them."""
    from funcbin.assembly.oracle import oracle_masks

    if source.masks == "oracle":
        return oracle_masks(maps, part)
    first = _estimator_cfg(cfg, next((m for m in cfg.methods if m != "gt"), "fc"))
    depth = maps["depth_m"]
    from funcbin.estimator.sources import objects_source

    pred = _predictor(source.model)
    opred = objects_source(pred, _predictor(source.objects_model) if source.objects_model else None)
    return model_masks(pred, depth, first), (model_objects(opred, depth, first) if opred is not None else None)


def _untried(candidates: list[dict], tried: list[np.ndarray], radius_m: float = 0.02) -> dict | None:
    """The first candidate whose G is more than ``radius_m`` from every G already tried."""
    for c in candidates:
        g = np.asarray(c["G"]["position_world"], dtype=np.float64)
        if all(np.linalg.norm(g - p) > radius_m for p in tried):
            return c
    return None


def _row(job: Job, method: str, poses: dict, cand: dict | None, res, why: str) -> dict:
    return {"rod": job.rod, "trial": job.trial, "method": method,
            "scene": "" if job.scene is None else job.scene,
            "frame": "" if job.frame is None else job.frame,
            "parts": len(poses), "estimate_part": cand.get("part_id") if cand else None,
            **res.row(), "note": why.split(";")[0][:80]}


# --------------------------------------------------------------------------- driver


def dataset_jobs(cfg: TrialsConfig, dataset: str | Path) -> list[Job]:
    """Jobs over a dataset's frames: for each rod, its (scene, frame 0) in an order the seed
    shuffles, the first ``trials_per_rod`` of them."""
    from funcbin.datagen.io import load_manifest, load_scene

    root = Path(dataset)
    load_manifest(root)
    by_rod: dict[str, list[int]] = {}
    for sj in sorted((root / "scenes").glob("*/scene.json")):
        s = load_scene(root, int(sj.parent.name))  # checked and parsed as every reader does
        by_rod.setdefault(s["part"], []).append(int(s["scene"]))
    jobs = []
    shown = 0
    for ri, rod in enumerate(cfg.rods):
        scenes = by_rod.get(rod, [])
        if not scenes:
            raise UserError(f"{root}: no scene of {rod}; it has {', '.join(sorted(by_rod)) or 'none'} "
                            "(set rods: in the trials config)")
        order = np.random.default_rng([cfg.seed, ri]).permutation(len(scenes))
        if len(scenes) < cfg.trials_per_rod:
            log.warning("%s: only %d scenes of %s for %d trials", root, len(scenes), rod, cfg.trials_per_rod)
        for i, idx in enumerate(order[: cfg.trials_per_rod]):
            snap = shown < cfg.snapshots and i == 0
            shown += snap
            jobs.append(Job(rod, ri, i, snap, str(root), scenes[int(idx)], 0))
    return jobs


def pile_jobs(cfg: TrialsConfig) -> list[Job]:
    jobs = []
    for ri, rod in enumerate(cfg.rods):
        for i in range(cfg.trials_per_rod):
            jobs.append(Job(rod, ri, i, False))
    # pictures: the first trial of each rod, then the second ones, up to ``snapshots``
    order = sorted(range(len(jobs)), key=lambda j: (jobs[j].trial, jobs[j].rod_index))
    pick = set(order[: cfg.snapshots])
    return [Job(j.rod, j.rod_index, j.trial, k in pick) for k, j in enumerate(jobs)]


def run_all(cfg: TrialsConfig, source: Source, jobs: list[Job], workers: int,
            done: dict | None = None, on_result=None) -> tuple[list[dict], list]:
    """Run ``jobs`` on ``workers`` processes; rows sorted by (rod, trial, method order).

    ``done``: job -> (rows, images) already finished (a resumed run), not run again.
    ``on_result(job, rows, images)`` is called in this process as each job finishes and
    returns the (rows, images) to keep (e.g. rows as they read back from its file).
    """
    import os

    from funcbin.bars import progress_bar

    results = dict(done or {})
    todo = [j for j in jobs if j not in results]
    bar = progress_bar(total=len(jobs), initial=len(jobs) - len(todo), desc="trials", unit="pile")

    def take(job, res):
        results[job] = on_result(job, *res) if on_result is not None else res
        bar.update(1)

    try:
        if workers <= 1:
            for j in todo:
                take(j, run_job(cfg, source, j))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            from funcbin.procs import die_with_parent

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                     initializer=die_with_parent, initargs=(os.getpid(),)) as ex:
                futures = {ex.submit(run_job, cfg, source, j): j for j in todo}
                try:
                    for f in as_completed(futures):
                        take(futures[f], f.result())
                except BaseException:
                    ex.shutdown(wait=False, cancel_futures=True)  # not the queued piles too
                    raise
    finally:
        bar.close()
    rows, pictures = [], []
    for job in jobs:
        r, imgs = results[job]
        rows.extend(r)
        if imgs:
            pictures.append((job, imgs))
    m_order = {m: i for i, m in enumerate(cfg.methods)}
    rod_order = {r: i for i, r in enumerate(cfg.rods)}
    rows.sort(key=lambda r: (rod_order[r["rod"]], r["trial"], m_order[r["method"]]))
    return rows, pictures
