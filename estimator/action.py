"""Action regions from function masks (paper 4.2.2): the holes inside the action-assist
rings (or the model's own hole masks), their action points, and the baseline's hole
inside a whole-part mask."""

from __future__ import annotations

import numpy as np

from funcbin.estimator import geometry
from funcbin.estimator.config import EstimatorConfig
from funcbin.estimator.regions import (
    Region,
    bbox_of,
    hole_region,
    inner_components,
    split_at_steps,
    surface_region,
)


def function_regions(depth, K, masks, cfg: EstimatorConfig):
    """Grasping and action regions of the function masks (4.2.2, 4.2.3).

    Returns ``(grasping: list[Region], action: list[Region])``. Action regions are the
    holes inside ``action_assist`` masks. An ``action`` mask of a class that has rings
    is a hole mask (a model's, or the dataset's): it is replaced by the hole its ring
    encloses, and used (with ``action_from_masks``) only where no ring encloses a hole
    over it -- a model's ring mask with its hole filled in, or a ring occluded across --
    then measured like a detected hole on the ring around it. Unrefined ``action``
    masks (a bolt's shank) are used directly. ``cfg.action_classes`` keeps the classes
    to assemble (a refined class only). Without ``action_from_masks``,
    ``open_ring_fallback`` adds those hole masks' regions too, marked
    ``extra["open_ring"]``.
    """
    grasping, action, pending = regions_of(depth, K, masks, cfg)
    action = visible_actions(action, cfg)
    if cfg.action_from_masks or cfg.open_ring_fallback:
        action = action + from_hole_masks(pending, depth, K, cfg)
    return grasping, action


def regions_of(depth, K, masks, cfg: EstimatorConfig):
    """``function_regions`` without the regions of hole masks no ring encloses and without
    the view filter: ``(grasping, action, pending)``, ``pending`` what ``_from_hole_masks``
    needs for those."""
    keep_cls = set(cfg.action_classes)
    grasping, action = [], []
    rings: list[tuple[int, np.ndarray, str | None]] = []
    hole_masks: list[np.ndarray] = []
    pending: list[int] = []
    assist_classes = {m.get("region_class") for m in masks if m.get("function") == "action_assist"}
    for i, m in enumerate(masks):
        mask = np.asarray(m["mask"], dtype=bool)
        fn, cls = m.get("function"), m.get("region_class")
        part, score = m.get("part_id"), float(m.get("score", 1.0))
        if fn == "grasping":
            pieces = [mask] if cfg.grasp_split_step_m is None else split_at_steps(
                mask, depth, cfg.grasp_split_step_m, cfg.min_region_px)
            for piece in pieces:
                r = surface_region(i, fn, cls, piece, depth, K, cfg.min_region_px, part, score)
                if r is not None:
                    grasping.append(r)
        elif fn == "action_assist":
            if keep_cls and cls is not None and cls not in keep_cls:
                continue
            rings.append((i, mask, cls))
            holes = inner_components(mask, cfg.min_region_px)
            if not holes:
                continue  # the ring is open (occluded) or unseen: no action region (4.2.2)
            hole_masks.append(holes[0])
            r = hole_region(
                i, cls, mask, holes[0], depth, K, cfg.plane_inlier_m, cfg.action_point, part, score
            )
            if r is not None:
                action.append(r)
        elif fn == "action":
            if cls is not None and keep_cls and cls not in keep_cls:
                continue
            if cls in assist_classes:
                # a hole mask (its family has rings of its class; a classless family's when
                # it has rings at all: a plate's hole, not a bolt's shank): the rings come first
                pending.append(i)
                continue
            r = surface_region(i, fn, cls, mask, depth, K, cfg.min_region_px, part, score)
            if r is not None:
                action.append(r)
    return grasping, action, (pending, masks, rings, hole_masks)


# a peg's seen surface lies within this of its crest (a 12 mm shank's reaches 6 mm down)
PEG_BAND_M = 0.008


def peg_tip(x: Region, y: Region, min_elongation: float) -> tuple[np.ndarray, np.ndarray] | None:
    """A on a peg-like action region (a bolt's shank, lying) paired with grasping region
    ``y``: ``(the tip on the peg's axis (3,), the unit axis out of the tip (3,))``, camera
    frame. The tip is the end of the region's long axis away from ``y``; the visible crest
    of a round peg of width w lies about (pi / 4) w / 2 above its axis on average, so the
    point goes that far down the view normal. None for a hole (a ring's) or a region with
    no long axis (a shank seen end on keeps its centroid)."""
    if x.extra.get("ring") or len(x.points) < 10:
        return None
    n = np.asarray(x.normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    pts = x.points
    if len(y.points):  # pixels the head's mask claims too (a model's masks overlap) are the head's
        from scipy.spatial import cKDTree

        pts = pts[~np.isfinite(cKDTree(y.points).query(pts, distance_upper_bound=1e-6)[0])]
        if len(pts) < 10:
            return None
    c = pts.mean(axis=0)
    # a model's mask spills past the peg's edge onto what lies below it (the floor 15 mm
    # under a bolt's crest): only the points within PEG_BAND_M of the crest are the peg's,
    # and its plane, axis and width are theirs (exact masks: every point, the same values)
    h = (pts - c) @ (n if n @ c < 0 else -n)
    pts = pts[h >= float(np.percentile(h, 90)) - PEG_BAND_M]
    if len(pts) < 10:
        return None
    if len(pts) < len(x.points):
        n = np.asarray(geometry.fit_plane(pts)[1], dtype=np.float64)
        n = n / np.linalg.norm(n)
    axis, elong = geometry.long_axis(pts, n)
    if elong < min_elongation:
        return None
    c = pts.mean(axis=0)
    towards_cam = n if n @ c < 0 else -n
    if (c - y.points.mean(axis=0)) @ axis < 0:
        axis = -axis
    s = (pts - c) @ axis
    t = (pts - c) @ np.cross(n, axis)
    r = 0.5 * float(np.percentile(t, 98) - np.percentile(t, 2))
    return c + float(np.percentile(s, 99.5)) * axis - (np.pi / 4) * r * towards_cam, axis


def visible_actions(action: list, cfg: EstimatorConfig) -> list:
    if cfg.max_tilt_deg < 90:
        cos_max = np.cos(np.radians(cfg.max_tilt_deg))
        action = [x for x in action if _view_cos(x.action_point, x.normal) >= cos_max]
    return action


def from_hole_masks(pending, depth, K, cfg) -> list[Region]:
    """Action regions of the hole masks no ring encloses (``_regions``' ``pending``) seen
    within ``max_tilt_deg``, marked ``extra["open_ring"]`` unless ``action_from_masks``
    makes them first-class."""
    pending, masks, rings, hole_masks = pending
    out = []
    for i in pending:
        r = _hole_from_mask(i, masks[i], rings, hole_masks, depth, K, cfg)
        if r is not None:
            if not cfg.action_from_masks:
                r.extra["open_ring"] = True  # a last resort (rank_key)
            out.append(r)
    return visible_actions(out, cfg)


def _hole_from_mask(i, m, rings, hole_masks, depth, K, cfg) -> Region | None:
    """Action region from a hole mask no detected hole covers, on the ring of its class
    that borders it most; None when a detected hole covers it or no ring borders it."""
    import cv2

    hole = np.asarray(m["mask"], dtype=bool)
    box = bbox_of(hole, pad=3)
    if box is None:
        return None
    r0, r1, c0, c1 = box
    h_c = hole[r0:r1, c0:c1]
    n = int(h_c.sum())
    if n < cfg.min_region_px:
        return None
    for hm in hole_masks:  # replaced by a hole its ring encloses
        if int((hm[r0:r1, c0:c1] & h_c).sum()) > 0.3 * n:
            return None
    rim = cv2.dilate(h_c.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    best, best_n = None, 0
    for j, ring, cls in rings:
        if cls != m.get("region_class"):
            continue
        k = int((ring[r0:r1, c0:c1] & rim & ~h_c).sum())
        if k > best_n:
            best, best_n = (j, ring), k
    if best is None or best_n < 8:
        return None
    surround = best[1] & ~hole  # a model's ring mask may cover its hole
    return hole_region(
        i, m.get("region_class"), surround, hole, depth, K, cfg.plane_inlier_m,
        cfg.action_point, m.get("part_id"), float(m.get("score", 1.0)),
    )


def _view_cos(point: np.ndarray, normal: np.ndarray) -> float:
    """cos of the angle between a surface normal and the direction back to the camera."""
    p = np.asarray(point, dtype=np.float64)
    return float(-(p @ normal) / max(np.linalg.norm(p), 1e-9))


def object_hole(i, mask, part_id, depth, K, cfg, cos_max: float):
    """The baseline's hole detection: the first hole inside object ``i``'s mask seen at
    most ``max_tilt_deg`` obliquely (``cos_max``), or None."""
    for hm in inner_components(mask, cfg.min_region_px):
        hole = hole_region(i, None, mask, hm, depth, K, cfg.plane_inlier_m, cfg.action_point, part_id)
        if hole is not None and _view_cos(hole.action_point, hole.normal) >= cos_max:
            return hole
    return None
