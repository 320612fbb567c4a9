"""Robot motion parameters from function masks and depth (paper 4.2, Fig. 5).

``estimate(depth_m, K, masks, cfg)`` returns the estimate JSON of CONTRACTS.md:

- ``method: function`` (the paper's method): action regions from the action-assist
  rings (4.2.2), point clouds (eq. 1), for each action region x the grasping region
  y maximising SC(x, y, O) (eq. 2), Graspability on y gives G[x] and its confidence,
  A[x] is the action point of x; candidates sorted by grasp confidence (line 14).
- ``method: baseline`` ("without function", paper 5.1): object masks, Graspability
  over the whole part, hole detection inside the part's mask; same output.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from funcbin.errors import UserError
from funcbin.estimator import geometry
from funcbin.estimator.action import (
    from_hole_masks,
    function_regions,
    object_hole,
    peg_tip,
    regions_of,
    visible_actions,
)
from funcbin.estimator.candidate import Action, Candidate, rank_key
from funcbin.estimator.config import EstimatorConfig
from funcbin.estimator.grasp import (
    across_jaw,
    avoid_mask,
    box_distances,
    clear_grasp,
    covered_fraction,
    face_axis,
    jaw_across,
    part_axis,
)
from funcbin.estimator.regions import Region, bbox_of, crop_cloud

log = logging.getLogger(__name__)


def to_metres(depth, cfg: EstimatorConfig) -> np.ndarray:
    """Depth as float metres: uint8 -> eq. 1 (``cfg.depth_u8`` range), uint16 -> mm."""
    from funcbin import depth as fdepth

    d = np.asarray(depth)
    if d.dtype == np.uint8:
        return fdepth.decode_u8(d, cfg.depth_u8.p_min_m, cfg.depth_u8.p_max_m).astype(np.float32)
    if d.dtype == np.uint16:
        return fdepth.mm_to_m(d)
    d = np.array(d, dtype=np.float32)
    d[~(np.isfinite(d) & (d > 0))] = 0.0
    return d


class NoEstimate(Exception):
    """Nothing to estimate in a frame (nothing detected, no grasping region, no hole): a
    result, not bad input. ``estimate`` returns it as ``candidates: []`` and ``reason``."""


def _check_inputs(depth, K, masks, objects):
    if depth.ndim != 2:
        raise UserError(f"depth: expected an (H, W) image, got shape {depth.shape}; pass one depth map")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UserError("K: expected a 3x3 intrinsic matrix with fx, fy > 0; check the camera entry")
    for name, items in (("masks", masks), ("objects", objects or [])):
        for i, m in enumerate(items):
            if "mask" not in m:
                raise UserError(f"{name}[{i}]: no 'mask' key; each entry needs an (H, W) bool mask")
            shape = np.shape(m["mask"])
            if shape != depth.shape:
                raise UserError(
                    f"{name}[{i}]: mask is {shape[0] if shape else '?'}x{shape[1] if len(shape) > 1 else '?'} "
                    f"but the depth image is {depth.shape[0]}x{depth.shape[1]}; "
                    "masks and depth must come from the same frame at the same size"
                )
    if not (depth > 0).any():
        raise UserError("depth: empty scene: no pixel has a depth measurement; check the depth image")
    return K


def _object_of(region: Region, objects: list[dict], frac: float) -> int | None:
    """Index of the object mask holding at least ``frac`` of the region's support."""
    r0, r1, c0, c1 = region.support_bbox
    sup = region.support[r0:r1, c0:c1]
    n = int(sup.sum())
    if n == 0:
        return None
    best, best_f = None, 0.0
    for i, o in enumerate(objects):
        f = float((sup & o["mask"][r0:r1, c0:c1]).sum()) / n
        if f > best_f:
            best, best_f = i, f
    return best if best_f >= frac else None


def _estimate_function(depth, K, masks, cfg, T_world_cam, objects, keep=None):
    if not masks:
        raise NoEstimate(
            "masks: empty scene: no function masks (nothing in view, or the model detected "
            "nothing above min_score); nothing to estimate in this frame"
        )
    w = cfg.weights
    if w.w3 != 0 and objects is None:
        raise UserError(
            "weights.w3: object_recog needs object masks (an objects model or --oracle); "
            "set weights.w3: 0 or give object masks"
        )
    grasping, action, pending = regions_of(depth, K, masks, cfg)
    action = visible_actions(action, cfg)
    if cfg.action_from_masks:
        action = action + from_hole_masks(pending, depth, K, cfg)
    # A on an open ring (open_ring_fallback) is a last resort: those regions are made only
    # when no candidate on a closed ring has a clear path (it saves their Graspability)
    fallback = cfg.open_ring_fallback and not cfg.action_from_masks
    if not grasping:
        raise NoEstimate(
            "masks: no grasping region (none, or all smaller than min_region_px); "
            "G needs at least one 'grasping' mask"
        )
    if fallback and not action:  # no closed ring at all: the open rings are all there is
        action, fallback = from_hole_masks(pending, depth, K, cfg), False
    if not action:
        raise NoEstimate(
            "masks: no action region: no action_assist ring encloses a hole and no action mask "
            f"of classes {sorted(cfg.action_classes) or 'any'}; A needs one"
        )
    use_obj = bool(objects) and w.w3 != 0
    obj_g = [_object_of(g, objects, cfg.same_object_fraction) for g in grasping] if use_obj else None
    faces: dict[int, tuple | None] = {}
    peaks: dict = {}
    cands = []
    batch = list(enumerate(action))
    while batch:
        for j, x, i, score in _pairs(batch, grasping, objects if use_obj else None, obj_g, K, cfg):
            g = grasping[i]
            if i not in faces:
                faces[i] = face_axis(g.points, cfg)
            # the jaws close across the part: the region's long axis, or the line to this A
            # where the region has none or it runs across that line (part_axis)
            axis, to_a = part_axis(faces[i], cfg, x.action_point)
            # a peg (a bolt's shank) is the same part as its head: the pads may sweep over it
            peg = peg_tip(x, g, cfg.graspability.min_elongation)
            own = x.mask if peg is not None else None
            key = (i, j) if to_a or own is not None else i
            if key not in peaks:
                hint = jaw_across(faces[i], axis, K)
                peaks[key] = clear_grasp(depth, K, g.mask, cfg, g.bbox, hint, T_world_cam, keep, own)
            peak, G = peaks[key]
            if peak is None:
                log.debug("action region %d: its grasping region %d has no graspable position", j, i)
                continue
            cands.append(_candidate(x, grasping[i], obj_g[i] if obj_g is not None else None, objects, peak, G,
                                    score, peg, depth, K, cfg, T_world_cam))
        batch = []
        if fallback and not any(c.G.path_hits == 0 for c in cands):
            batch = list(enumerate(from_hole_masks(pending, depth, K, cfg), start=len(action)))
            fallback = False
    return cands


def _pairs(batch, grasping, objects, obj_g, K, cfg) -> list[tuple[int, Region, int, float]]:
    """(action index, action region, grasping index, SC) of each action region's grasping
    region: the one maximising eq. 2; for a hole in a ring, among those within
    ``max_pair_gap_m`` of the ring beyond pixel adjacency (none there: no pair). A
    one-to-one assignment of holes to bars was measured and lost
    (docs/experiments/2026-12-17-pairing-gap.md)."""
    from scipy.spatial import cKDTree

    w = cfg.weights
    trees = [cKDTree(g.edge if len(g.edge) else g.points) for g in grasping]
    boxes = np.array([[t.mins, t.maxes] for t in trees])  # (G, 2, 3)
    out = []
    for j, x in batch:
        x_pts = x.edge if len(x.edge) else x.points
        # a ring and the bar it grows from are one surface; other action regions (a bolt's
        # shank, under its head) may meet their grasping region across a step. Outlines
        # of adjoining regions lie a pixel apart: the gap is counted beyond 1.5 pixels
        gap = np.inf
        if cfg.max_pair_gap_m is not None and x.extra.get("ring"):
            gap = float(cfg.max_pair_gap_m) + 1.5 * float(np.median(x_pts[:, 2])) / K[0, 0]
        obj_x = _object_of(x, objects, cfg.same_object_fraction) if objects is not None else None
        # eq. 2 over every grasping region y; the nearest-point search runs nearest first
        # and stops once a region's best possible score (its bounding boxes' distance)
        # cannot beat the best so far, or once its boxes are farther than the gap
        lb = box_distances(x_pts, boxes)
        order = np.argsort(lb, kind="stable") if w.w2 > 0 else np.arange(len(grasping))
        scores = np.full(len(grasping), -np.inf)
        best = -np.inf
        for i in order:
            if lb[i] > gap:
                if w.w2 > 0:
                    break  # nearest first: every region after this one is farther still
                continue
            if w.w2 > 0 and max(w.w1, 0) + w.w2 * (1 - lb[i]) + max(w.w3, 0) < best:
                break
            _, _, dist = geometry.nearest_points(x_pts, None, trees[i])
            if dist > gap:
                continue
            same = obj_g is not None and obj_x is not None and obj_g[i] == obj_x
            scores[i] = geometry.pair_score(x.normal, grasping[i].normal, dist, same, w.w1, w.w2, w.w3)
            best = max(best, scores[i])
        if np.isfinite(best):
            i = int(np.argmax(scores))
            out.append((j, x, i, float(scores[i])))
    return out


def _candidate(x, y, obj, objects, peak, G, score, peg, depth, K, cfg, T_world_cam) -> Candidate:
    """One candidate of the function method: G on grasping region ``y``, A of action region ``x``
    (``peg``: :func:`peg_tip` of the pair, the shank's tip and axis, or None for a hole)."""
    part = y.part_id
    if part is None and obj is not None:
        part = objects[obj].get("part_id")
    # the part's mask: its object mask where object recognition gives it, else the
    # grasping region and the action region's ring
    whole = objects[obj]["mask"] if obj is not None else y.mask | x.support
    A = Action.at(x.action_point, T_world_cam) if peg is None else Action.at(peg[0], T_world_cam, axis=peg[1])
    return Candidate(G=G, A=A, pair_score=score,
                     grasp_confidence=float(peak.confidence), grasping_index=y.index, action_index=x.index,
                     part_id=part, covered=covered_fraction(whole, depth, K, cfg),
                     open_ring=bool(x.extra.get("open_ring")))


def _estimate_baseline(depth, K, cfg, T_world_cam, objects, keep=None):
    if objects is None:
        raise UserError(
            "method baseline: needs object masks (an objects model or --oracle); "
            "or use method: function"
        )
    if not objects:
        raise NoEstimate("objects: empty scene: no object masks; nothing to estimate in this frame")
    cands = []
    cos_max = np.cos(np.radians(cfg.max_tilt_deg))
    for i, o in enumerate(objects):
        mask = o["mask"]
        box = bbox_of(mask)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        if int((mask[r0:r1, c0:c1] & (depth[r0:r1, c0:c1] > 0)).sum()) < cfg.min_region_px:
            continue
        hole = object_hole(i, mask, o.get("part_id"), depth, K, cfg, cos_max)
        if hole is None:
            continue
        # the same gripper rule as the function method, on the whole part
        pts = crop_cloud(depth, K, box)[mask[r0:r1, c0:c1] & (depth[r0:r1, c0:c1] > 0)]
        hint = across_jaw(pts, K, cfg)
        peak, G = clear_grasp(depth, K, mask, cfg, box, hint, T_world_cam, keep)
        if peak is None:
            continue
        cands.append(Candidate(G=G, A=Action.at(hole.action_point, T_world_cam), pair_score=None,
                               grasp_confidence=float(peak.confidence), grasping_index=i, action_index=i,
                               part_id=o.get("part_id"), covered=covered_fraction(mask, depth, K, cfg)))
    return cands


def assembly_classes(masks: list[dict]) -> list[str]:
    """The action classes to assemble when the config leaves them to the family: the
    ``assembly_class`` of the family whose action classes the masks' classes are (a
    rod's masks: ``[big_end]``); every class (``[]``) for masks of unrefined functions."""
    from funcbin.labels import taxonomy

    seen = {m.get("region_class") for m in masks if m.get("function") in ("action", "action_assist")} - {None}
    for fam in taxonomy.FAMILIES.values():
        refined = set(fam.classes_of("action")) | set(fam.classes_of("action_assist"))
        if seen and seen <= refined and fam.assembly_class:
            return [fam.assembly_class]
    return []


def _with_assembly_classes(cfg: EstimatorConfig, masks: list[dict]) -> EstimatorConfig:
    """``cfg`` with ``action_classes`` resolved from the masks' family when it is null."""
    return cfg if cfg.action_classes is not None else replace(cfg, action_classes=assembly_classes(masks))


def action_points(depth_m, K, masks: list[dict], cfg: EstimatorConfig, T_world_cam,
                  objects: list[dict] | None = None) -> list[dict]:
    """Every action point the method measures in one image, without grasps: ``[{"position_world"
    (3,), "normal_world" (3,) unit, towards the camera}]``. ``method: function``: the action
    regions of the function masks (4.2.2, the classes of ``cfg.action_classes``);
    ``baseline``: the most visible hole inside each object mask (its hole detection). What a
    robot measures when it looks at a part it already holds (assembly's second look)."""
    cfg = _with_assembly_classes(cfg, masks)
    depth = to_metres(depth_m, cfg)
    K = _check_inputs(depth, K, masks, objects)
    T = np.asarray(T_world_cam, dtype=np.float64)
    found = []
    if cfg.method == "function":
        if masks:
            found = [(x.action_point, x.normal) for x in function_regions(depth, K, masks, cfg)[1]]
    else:
        cos_max = np.cos(np.radians(cfg.max_tilt_deg))
        for i, o in enumerate(objects or []):
            hole = object_hole(i, np.asarray(o["mask"], dtype=bool), o.get("part_id"), depth, K, cfg, cos_max)
            if hole is not None:
                found.append((hole.action_point, hole.normal))
    out = []
    for p, n in found:
        n = np.asarray(n, dtype=np.float64)
        if n @ np.asarray(p, dtype=np.float64) > 0:
            n = -n  # towards the camera
        out.append({"position_world": T[:3, :3] @ np.asarray(p, dtype=np.float64) + T[:3, 3],
                    "normal_world": T[:3, :3] @ n})
    return out


def estimate(
    depth_m,
    K,
    masks: list[dict],
    cfg: EstimatorConfig,
    T_world_cam=None,
    objects: list[dict] | None = None,
    scene: int | None = None,
    frame: int | None = None,
    mask_source: str = "model",
    avoid_world=None,
) -> dict:
    """Estimate JSON (CONTRACTS.md "Estimate") for one depth image.

    ``depth_m``: (H, W) float metres (0 = no measurement), or uint16 mm, or uint8
    eq. 1 image (range ``cfg.depth_u8``). ``K``: 3x3 intrinsics. ``masks``: function
    masks ``{"category", "function", "region_class", "mask" (H, W) bool, "score",
    "part_id"}``. ``objects``: object (whole part) masks ``{"mask", "score",
    "part_id"}`` for object_recog (w3) and the baseline. ``T_world_cam``: 4x4, or None
    (then the ``*_world`` fields are null and angles are in the camera frame).
    Candidates: the chosen one first, then by grasp confidence. ``avoid_world``: (n, 3)
    world points (needs ``T_world_cam``) where no grasp may be found again, within
    ``cfg.gripper.finger_width_m`` (a robot's failed grasps). Bad input raises UserError.
    """
    cfg = _with_assembly_classes(cfg, masks)
    depth = to_metres(depth_m, cfg)
    K = _check_inputs(depth, K, masks, objects)
    objects = (
        [dict(o, mask=np.asarray(o["mask"], dtype=bool)) for o in objects]
        if objects is not None
        else None
    )
    keep = None
    if avoid_world is not None and T_world_cam is not None:
        keep = avoid_mask(depth.shape, K, T_world_cam, avoid_world, cfg.gripper.finger_width_m)
    reason = None
    try:
        if cfg.method == "function":
            cands = _estimate_function(depth, K, masks, cfg, T_world_cam, objects, keep)
        else:
            cands = _estimate_baseline(depth, K, cfg, T_world_cam, objects, keep)
    except NoEstimate as e:
        cands, reason = [], str(e)
    if cands and cfg.max_turn_deg < 90:
        turn_max = np.radians(cfg.max_turn_deg)
        kept = [c for c in cands if abs(float(c.G.turn_rad)) <= turn_max]
        if not kept:
            reason = (f"every grasp closes obliquely: the pads would turn the part more than "
                      f"max_turn_deg ({cfg.max_turn_deg:g}) to square it")
        cands = kept
    cands = [c.to_json() for c in sorted(cands, key=lambda c: rank_key(c, cfg))]
    out = {"scene": scene, "frame": frame, "method": cfg.method, "masks": mask_source, "candidates": cands}
    if not cands:
        out["reason"] = reason or "no graspable candidate"
        log.debug("no estimate in this frame: %s", out["reason"])
    return out
