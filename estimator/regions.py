"""Functional regions as point clouds (paper 4.2.2 action function detection, 4.2.3).

A ``Region`` is one mask turned into camera-frame points with a plane normal. Action
regions inside an ``action_assist`` ring (a hole) are found with connected components
of the background inside the ring (OpenCV); the hole sees whatever lies below it, so
its points are the rays through its pixels met with the ring's top plane, and its
action point is the centre of the ring's inner circle on that plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from funcbin.estimator import geometry


@dataclass
class Region:
    """One region. ``index``: the input mask it came from (a hole: its ring's mask);
    ``bbox``: (r0, r1, c0, c1) of ``mask``; ``points`` (n, 3) camera metres;
    ``edge`` (m, 3) the points on the region's outline (nearest points between two
    regions lie there); ``normal`` (3,) toward the camera; ``action_point`` (3,) for
    action regions; ``support``: (H, W) bool pixels that decide object membership (a
    hole: its ring, since the hole's own pixels show something else)."""

    index: int
    function: str
    region_class: str | None
    mask: np.ndarray
    bbox: tuple[int, int, int, int]
    points: np.ndarray
    edge: np.ndarray
    normal: np.ndarray
    support: np.ndarray
    support_bbox: tuple[int, int, int, int]
    part_id: int | None = None
    score: float = 1.0
    action_point: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def bbox_of(mask: np.ndarray, pad: int = 0) -> tuple[int, int, int, int] | None:
    """(r0, r1, c0, c1) of the True pixels of ``mask`` grown by ``pad``; None if empty."""
    import cv2

    x, y, w, h = cv2.boundingRect(np.asarray(mask).view(np.uint8))
    if w == 0 or h == 0:
        return None
    H, W = mask.shape
    return max(y - pad, 0), min(y + h + pad, H), max(x - pad, 0), min(x + w + pad, W)


def crop_cloud(depth_m: np.ndarray, K: np.ndarray, box) -> np.ndarray:
    """Eq. 1 point cloud (h, w, 3) of the crop ``box`` of ``depth_m`` (funcbin.depth)."""
    from funcbin.depth import backproject

    r0, r1, c0, c1 = box
    Kc = np.array(K, dtype=np.float64)
    Kc[0, 2] -= c0
    Kc[1, 2] -= r0
    return backproject(depth_m[r0:r1, c0:c1], Kc)


def _outline(m: np.ndarray) -> np.ndarray:
    """Pixels of ``m`` (h, w) bool next to a pixel outside it (8-neighbourhood)."""
    import cv2

    inner = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0)
    return m & (inner == 0)


def inner_components(mask: np.ndarray, min_px: int) -> list[np.ndarray]:
    """Connected components of the background enclosed by ``mask`` (H, W) bool.

    Labels the background (4-connected, the dual of an 8-connected ring) of the mask's
    bounding box padded by one pixel; components that reach the padding are the
    outside, the others are holes. Returns full-size (H, W) bool masks of the holes
    with at least ``min_px`` pixels, largest first.
    """
    import cv2

    box = bbox_of(mask)
    if box is None:
        return []
    r0, r1, c0, c1 = box
    crop = np.pad(mask[r0:r1, c0:c1], 1, constant_values=False)
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~crop).astype(np.uint8), connectivity=4)
    hh, ww = crop.shape
    out = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if x == 0 or y == 0 or x + w == ww or y + h == hh or area < min_px:
            continue
        full = np.zeros(mask.shape, dtype=bool)
        full[r0:r1, c0:c1] = (lab == k)[1:-1, 1:-1]
        out.append((int(area), k, full))
    out.sort(key=lambda t: (-t[0], t[1]))
    return [f for _, _, f in out]


def split_at_steps(mask: np.ndarray, depth: np.ndarray, step_m: float, min_px: int) -> list[np.ndarray]:
    """``mask`` (H, W) bool cut where the depth steps by more than ``step_m`` between
    4-neighbours: one mask drawn over two parts lying one over the other (a model's bar
    mask across two crossing bars) becomes its surfaces. Pixels at a step go to neither
    side; pieces under ``min_px`` pixels (the step's slivers) are dropped. Returns
    ``[mask]`` unchanged unless at least two pieces remain, else the pieces, largest first
    (full-size (H, W) bool)."""
    import cv2

    box = bbox_of(mask)
    if box is None:
        return [mask]
    r0, r1, c0, c1 = box
    m = mask[r0:r1, c0:c1] & (depth[r0:r1, c0:c1] > 0)
    d = np.where(m, depth[r0:r1, c0:c1], np.nan).astype(np.float64)
    step = np.zeros(m.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        dv = np.abs(np.diff(d, axis=0)) > step_m  # nan (outside the mask) compares False
        dh = np.abs(np.diff(d, axis=1)) > step_m
    step[1:] |= dv
    step[:-1] |= dv
    step[:, 1:] |= dh
    step[:, :-1] |= dh
    n, lab, stats, _ = cv2.connectedComponentsWithStats((m & ~step).astype(np.uint8), connectivity=4)
    keep = sorted((k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= min_px),
                  key=lambda k: (-int(stats[k, cv2.CC_STAT_AREA]), k))
    if len(keep) < 2:
        return [mask]
    out = []
    for k in keep:
        full = np.zeros(mask.shape, dtype=bool)
        full[r0:r1, c0:c1] = lab == k
        out.append(full)
    return out


def surface_region(index, function, region_class, mask, depth, K, min_px, part_id=None, score=1.0):
    """Region from a mask of seen surface; None when it has fewer than ``min_px`` points."""
    box = bbox_of(mask)
    if box is None:
        return None
    r0, r1, c0, c1 = box
    m = mask[r0:r1, c0:c1] & (depth[r0:r1, c0:c1] > 0)
    if int(m.sum()) < max(min_px, 3):
        return None
    cloud = crop_cloud(depth, K, box)
    pts = cloud[m]
    c, n = geometry.fit_plane(pts)
    return Region(
        index=index,
        function=function,
        region_class=region_class,
        mask=mask,
        bbox=box,
        points=pts,
        edge=cloud[_outline(m)],
        normal=n,
        support=mask,
        support_bbox=box,
        part_id=part_id,
        score=score,
        action_point=pts.mean(axis=0) if function == "action" else None,
    )


def hole_region(
    index: int,
    region_class: str | None,
    surround: np.ndarray,
    hole: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    inlier_m: float,
    action_point: str = "circle_fit",
    part_id: int | None = None,
    score: float = 1.0,
) -> Region | None:
    """Action region of a hole (H, W) bool enclosed by ``surround`` (a ring or a part).

    The ring's top plane is fitted (robustly: bore-wall points are outliers) to the
    surround pixels within one hole radius of the hole. ``circle_fit``: the action
    point is the centre of the circle through the top-face pixels on the hole's rim,
    their rays met with the plane; ``centroid``: the mean of the hole's rays met with
    the plane. The region's points are the ring's top face plus the hole's rays on
    that plane. Returns None when the ring has too few points.
    """
    import cv2

    hole_box = bbox_of(hole)
    if hole_box is None:
        return None
    r_px = max(2, int(np.ceil(np.sqrt(hole.sum() / np.pi))))
    box = bbox_of(hole, pad=r_px + 2)
    r0, r1, c0, c1 = box
    sl = (slice(r0, r1), slice(c0, c1))
    h_c = hole[sl]
    near = cv2.distanceTransform((~h_c).astype(np.uint8), cv2.DIST_L2, 3) <= r_px
    ring_all = surround[sl] & near
    ring_c = ring_all & (depth[sl] > 0)
    if ring_c.sum() < 6:
        return None
    cloud = crop_cloud(depth, K, box)
    pts = cloud[ring_c]
    c, n, inl = geometry.fit_plane_robust(pts, inlier_m)
    top = np.zeros_like(ring_c)
    top[ring_c] = inl

    rim = _hole_rim(h_c, ring_all, top, depth[sl] > 0)

    hr, hc = np.nonzero(h_c)
    hole_pts = geometry.intersect_plane(geometry.pixel_rays(hc + c0 + 0.5, hr + r0 + 0.5, K), c, n)
    ap = hole_pts.mean(axis=0)
    radius = None
    if action_point == "circle_fit":
        rr, rc = np.nonzero(rim)
        if len(rr) >= 8:
            rim_pts = geometry.intersect_plane(
                geometry.pixel_rays(rc + c0 + 0.5, rr + r0 + 0.5, K), c, n
            )
            centre, radius = geometry.fit_circle_3d(rim_pts, c, n)
            if np.all(np.isfinite(centre)):
                ap = centre
    sup_box = bbox_of(surround) or box
    return Region(
        index=index,
        function="action",
        region_class=region_class,
        mask=hole,
        bbox=hole_box,
        points=np.vstack([pts[inl], hole_pts]),
        edge=cloud[_outline(ring_c) & top],
        normal=n,
        support=surround,
        support_bbox=sup_box,
        part_id=part_id,
        score=score,
        action_point=ap,
        extra={"hole_radius_m": radius, "ring": True},  # A from a ring (action_assist)
    )


def _hole_rim(h_c: np.ndarray, ring_all: np.ndarray, top: np.ndarray, valid_c: np.ndarray) -> np.ndarray:
    """The ring pixels on the hole's rim (crop): the top face's inner edge."""
    import cv2

    # the hole plus whatever non-top pixels join it (the bore wall, and pixels without a
    # measurement: a sensor drops those at the rim's depth jump): its rim is the top's
    # inner edge
    inner = ((ring_all & ~top) | h_c).astype(np.uint8)
    _, lab = cv2.connectedComponents(inner, connectivity=8)
    ids = np.unique(lab[h_c])
    inner_m = np.isin(lab, ids[ids > 0])
    k3 = np.ones((3, 3), np.uint8)
    bore = inner_m & valid_c & ~h_c  # measured, off the top face, joined to the hole
    # top pixels next to the bore wall (a tilted ring), and ring pixels right next to
    # the hole -- by label, measured or not (a sensor drops the depth at the rim's
    # jump) -- unless they belong to the bore wall or its dropped far edge
    near_bore = cv2.dilate(bore.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    by_hole = ring_all & (cv2.dilate(h_c.astype(np.uint8), k3) > 0) & ~bore
    by_hole &= valid_c | ~near_bore
    return by_hole | (top & (cv2.dilate(bore.astype(np.uint8), k3) > 0))
