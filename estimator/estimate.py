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

import numpy as np

from funcbin.errors import UserError
from funcbin.estimator import geometry
from funcbin.estimator.config import EstimatorConfig
from funcbin.estimator.graspability import GraspPeak, graspability
from funcbin.estimator.regions import (
    Region,
    bbox_of,
    crop_cloud,
    hole_region,
    inner_components,
    surface_region,
)

log = logging.getLogger(__name__)


def _r(x, nd: int = 6):
    return [round(float(v), nd) for v in np.asarray(x, dtype=np.float64).ravel()]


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


def _box_distances(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance (G,) between the bounding box of ``points`` (n, 3) and each of ``boxes``
    (G, 2, 3): a lower bound of the nearest-point distance."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    gap = np.maximum(0.0, np.maximum(boxes[:, 0] - hi, lo - boxes[:, 1]))
    return np.linalg.norm(gap, axis=1)


def across_jaw(points: np.ndarray, K: np.ndarray, cfg: EstimatorConfig):
    """Jaw direction across the grasp region's long axis: ``(jaw (3,) camera frame,
    jaw angle in the image (rad, [0, pi)))``, or None when the region has no long axis.

    A parallel gripper closing on a bar obliquely squares it between its pads: the part
    turns in the grip and whatever the robot measured on it (A) moves. So the jaws
    close across the region's principal axis: PCA of its top-face points (RANSAC plane,
    side walls out) in that plane; the jaw axis is normal x long axis.
    """
    gcfg = cfg.graspability
    if not gcfg.across_long_axis or len(points) < 10:
        return None
    _, n, keep = geometry.fit_plane_ransac(points, cfg.approach_inlier_m)
    top = points[keep]
    if len(top) < 10:
        return None
    axis, elong = geometry.long_axis(top, n)
    if elong < gcfg.min_elongation:
        return None
    jaw = np.cross(n, axis)
    jaw /= np.linalg.norm(jaw)
    from funcbin.depth import project

    c = top.mean(axis=0)
    uv = project(np.vstack([c, c + 0.01 * jaw]), K)
    d = uv[1] - uv[0]
    return jaw, float(np.arctan2(d[1], d[0]) % np.pi)


def _grasp_params(peak: GraspPeak, region_mask, depth, K, cfg, T_world_cam, jaw_hint=None):
    """G of the contract from a Graspability peak: position, approach, jaw axis, angles.

    ``jaw_hint``: the across-the-long-axis jaw direction (camera frame) the peak was
    computed for; None (or a fallback peak): the jaw is the peak's image angle.
    """
    from scipy.spatial.transform import Rotation

    col, row = peak.px
    z_ref = float(depth[row, col]) or peak.tip_depth_m
    # the local normal uses the region within half the opening of G: crop just that
    reach = int(np.ceil(0.6 * max(cfg.gripper.opening_m, 0.02) * K[0, 0] / max(0.8 * z_ref, 1e-3)))
    box = (max(row - reach, 0), row + reach + 1, max(col - reach, 0), col + reach + 1)
    r0, _, c0, _ = box
    cloud = crop_cloud(depth, K, box)
    m = region_mask[box[0] : box[1], box[2] : box[3]] & (cloud[..., 2] > 0)
    lr, lc = row - r0, col - c0
    if not m[lr, lc]:  # rotation rounding: snap to the nearest region pixel
        rr, cc = np.nonzero(m)
        k = int(np.argmin((rr - lr) ** 2 + (cc - lc) ** 2))
        lr, lc = int(rr[k]), int(cc[k])
        row, col = lr + r0, lc + c0
    pos = cloud[lr, lc].astype(np.float64)
    # local surface normal: region points within half the opening of G
    pts = cloud[m]
    near = pts[np.linalg.norm(pts - pos, axis=1) <= max(cfg.gripper.opening_m / 2, 0.01)]
    # the top face only (RANSAC): a bar's visible side walls would tilt a plain fit
    c_top, n, _ = geometry.fit_plane_ransac(near if len(near) >= 6 else pts, cfg.approach_inlier_m)
    approach = -n  # from the gripper into the part
    # G on the top face through the (sub-pixel) grasp centre
    on_top = geometry.intersect_plane(geometry.pixel_rays([peak.u], [peak.v], K), c_top, n)[0]
    if np.isfinite(on_top).all() and np.linalg.norm(on_top - pos) < 0.02:
        pos = on_top
    # the peak's image jaw direction on the top face (the sign of the peak's shift_m)
    d = np.array([np.cos(peak.jaw_angle_rad), np.sin(peak.jaw_angle_rad)])
    uv = np.array([col + 0.5, row + 0.5])
    ends = np.vstack([uv - 5 * d, uv + 5 * d])
    p2 = geometry.intersect_plane(geometry.pixel_rays(ends[:, 0], ends[:, 1], K), pos, n)
    img_jaw = p2[1] - p2[0]
    img_jaw -= (img_jaw @ n) * n
    img_jaw /= max(np.linalg.norm(img_jaw), 1e-12)
    if jaw_hint is not None and not peak.fallback:
        jaw = np.asarray(jaw_hint, dtype=np.float64).copy()
    else:
        jaw = img_jaw.copy()
    jaw -= (jaw @ n) * n
    jaw /= np.linalg.norm(jaw)
    # how deep past G the tips go: Graspability's tip depth, kept tip_clearance_m above
    # the highest surface under the fingers (depth along the view, a bound along the approach)
    gr = cfg.gripper

    def insertion_for(a) -> float:
        # a leaning approach tilts the pads: their lower corners reach below the tips' centre
        sin_t = float(np.sqrt(max(0.0, 1.0 - min(1.0, abs(float(a[2]))) ** 2)))
        corner = 0.5 * float(np.hypot(gr.finger_thickness_m, gr.finger_width_m)) * sin_t
        tip = min(peak.free_depth_m - gr.tip_clearance_m - corner, peak.tip_depth_m)
        return max(tip - float(pos[2]), gr.min_insertion_m)

    insertion = insertion_for(approach)
    if jaw[0] < -1e-9 or (abs(jaw[0]) <= 1e-9 and jaw[1] < 0):
        jaw = -jaw  # the jaws are symmetric: one sign, for stable output
    hits = 0
    tilt = 0.0
    if cfg.path_check:
        def hits_for(a, ins) -> int:
            pts = gripper_points(pos + ins * a, a, jaw, cfg.gripper.opening_m, gr, cfg.pre_grasp_m)
            return path_hits(pts, depth, K, cfg, T_world_cam)

        hits = hits_for(approach, insertion)
        # a blocked path (a bin wall, a neighbour): the same grasp approached tilted about
        # the jaw axis -- the pads still close across the bar, their faces still parallel
        # to its sides -- the least tilt whose path is clear
        for deg in sorted({abs(float(d)) for d in cfg.reorient_deg if d}) if hits else ():
            done = False
            for sgn in (1.0, -1.0):
                a = _rotate(approach, jaw, np.radians(sgn * deg))
                ins = insertion_for(a)
                if hits_for(a, ins) == 0:
                    approach, insertion, hits, tilt, done = a, ins, 0, sgn * deg, True
                    break
            if done:
                break
    turn = squaring_turn(approach, jaw, jaw_hint) if peak.fallback else 0.0
    shift = float(peak.shift_m) * float(img_jaw @ jaw)  # along the output jaw axis
    R_cam = np.column_stack([jaw, np.cross(approach, jaw), approach])
    out = {
        "position_cam": _r(pos),
        "jaw_angle_rad": round(float(peak.jaw_angle_rad), 6),
        "opening_m": round(float(cfg.gripper.opening_m), 6),
        "position_world": None,
        "approach_world": None,
        "jaw_axis_world": None,
        "insertion_m": round(float(insertion), 6),
        "turn_rad": round(float(turn), 6),
        "shift_m": round(shift, 6),
        # the approach's tilt (deg) about the jaw axis from the face normal (reorient_deg)
        "reorient_deg": round(float(tilt), 3),
        # cos of the approach to the viewing ray (popped before output; ranks candidates)
        "_view_cos": float(approach @ pos / max(np.linalg.norm(pos), 1e-9)),
        # gripper points on the approach path inside matter (popped; ranks candidates)
        "_path_hits": hits,
    }
    R = R_cam
    if T_world_cam is not None:
        T = np.asarray(T_world_cam, dtype=np.float64)
        R = T[:3, :3] @ R_cam
        out["position_world"] = _r(T[:3, :3] @ pos + T[:3, 3])
        out["approach_world"] = _r(T[:3, :3] @ approach)
        out["jaw_axis_world"] = _r(T[:3, :3] @ jaw)
    out["angles_rad"] = _r(Rotation.from_matrix(R).as_euler("xyz"))
    return out


def _rotate(v, axis, angle_rad: float) -> np.ndarray:
    """``v`` (3,) turned by ``angle_rad`` about the unit ``axis`` (3,) (Rodrigues)."""
    v = np.asarray(v, dtype=np.float64)
    k = np.asarray(axis, dtype=np.float64)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return v * c + np.cross(k, v) * s + k * (k @ v) * (1.0 - c)


def squaring_turn(approach, jaw, across) -> float:
    """How far (rad, about ``approach``, right-handed) the pads of a parallel gripper turn a
    bar they close on obliquely: they square it, so its across direction ``across`` (unit,
    normal x long axis; None: no long axis) ends along the jaw axis ``jaw``. In
    [-pi/2, pi/2]; 0 for jaws across the bar. All three vectors in one frame."""
    if across is None:
        return 0.0
    a = np.asarray(approach, dtype=np.float64)
    h = np.asarray(across, dtype=np.float64)
    h = h - (h @ a) * a
    if np.linalg.norm(h) < 1e-9:
        return 0.0
    h = h / np.linalg.norm(h)
    ang = float(np.arctan2(np.cross(h, jaw) @ a, h @ np.asarray(jaw, dtype=np.float64)))
    if ang > np.pi / 2:  # the jaws are symmetric: the nearer of +-across lines up
        ang -= np.pi
    elif ang < -np.pi / 2:
        ang += np.pi
    return ang


def gripper_points(tip, approach, jaw, opening_m, gr, pre_grasp_m: float, steps: int = 6):
    """Sample points (N, 3) of the open gripper along its approach, in G's frame.

    ``tip``: the tips' centre at the grasp pose; ``approach`` (unit, into the part),
    ``jaw`` (unit, closing direction). Points of both pads (lower half of their
    length) and of the palm's underside and top, at ``steps`` poses from the pre-grasp pose
    (``pre_grasp_m`` back along the approach) to the grasp pose.
    """
    a = np.asarray(approach, dtype=np.float64)
    j = np.asarray(jaw, dtype=np.float64)
    b = np.cross(a, j)
    half = 0.5 * float(opening_m) + 0.5 * gr.finger_thickness_m
    pads = []
    for s in (-1.0, 1.0):
        for dj in (-0.5, 0.5):
            for db in np.linspace(-0.5, 0.5, 3):
                for da in np.linspace(0.0, 0.5, 4):
                    pads.append(s * half * j + dj * gr.finger_thickness_m * s * j
                                + db * gr.finger_width_m * b - da * gr.finger_length_m * a)
    palm = []
    if gr.palm_width_m > 0 and gr.finger_length_m > 0:
        for dj in np.linspace(-0.5, 0.5, 7):
            for db in np.linspace(-0.5, 0.5, 3):
                for dz in sorted({0.0, gr.palm_height_m}):
                    palm.append(dj * gr.palm_width_m * j + db * gr.palm_depth_m * b
                                - (gr.finger_length_m + dz) * a)
    local = np.array(pads + palm)
    offs = np.linspace(pre_grasp_m, 0.0, max(int(steps), 1))
    tip = np.asarray(tip, dtype=np.float64)
    return np.concatenate([tip + local - o * a for o in offs])


def path_hits(points_cam, depth, K, cfg, T_world_cam=None) -> int:
    """How many gripper points lie inside matter: behind the observed surface (deeper
    than the depth image there by more than ``path_margin_m``), or, with
    ``bin_inner_box_m`` and ``T_world_cam``, outside the bin's inner volume (within
    ``path_margin_m`` of a wall, below its top) or below the floor."""
    from funcbin.depth import project

    p = np.asarray(points_cam, dtype=np.float64)
    p = p[p[:, 2] > 1e-3]
    uv = project(p, K)
    h, w = depth.shape
    c, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    d = np.zeros(len(p))
    d[inside] = depth[r[inside], c[inside]]
    hits = (d > 0) & (p[:, 2] > d + cfg.path_margin_m)
    if cfg.bin_inner_box_m is not None and T_world_cam is not None:
        T = np.asarray(T_world_cam, dtype=np.float64)
        q = p @ T[:3, :3].T + T[:3, 3]
        lo, hi = (np.asarray(v, dtype=np.float64) for v in cfg.bin_inner_box_m)
        m = cfg.path_margin_m
        below_top = q[:, 2] < hi[2]
        out = ((q[:, 0] < lo[0] + m) | (q[:, 0] > hi[0] - m)
               | (q[:, 1] < lo[1] + m) | (q[:, 1] > hi[1] - m)) & below_top
        # the floor is in the depth image too (with the margin above); here only what is
        # below it counts, or the tips Graspability keeps tip_clearance_m above a floor
        # they stand on (less than path_margin_m) would block every grasp of a flat part
        hits |= out | (q[:, 2] < lo[2])
    return int(hits.sum())


def _clear_grasp(depth, K, mask, cfg, bbox, hint, T_world_cam, keep=None):
    """(peak, G) on ``mask``: Graspability's peak, and while the gripper's 3D path from it
    is blocked (``path_hits``) up to ``cfg.path_retries`` more peaks with a disc of
    ``finger_width_m`` around the blocked ones taken out of the region; the first clear
    one, else the first. ``keep`` (H, W) bool: where a peak may lie (``avoid_mask``).
    (None, None) when nothing is graspable."""
    import cv2

    ang = hint[1] if hint is not None else None
    jaw = hint[0] if hint is not None else None
    peak = graspability(depth, K, mask if keep is None else mask & keep, cfg.gripper,
                        cfg.graspability, bbox, ang)
    if peak is None:
        return None, None
    G = _grasp_params(peak, mask, depth, K, cfg, T_world_cam, jaw)
    first = (peak, G)
    if not cfg.path_check or G["_path_hits"] == 0 or cfg.path_retries == 0:
        return first
    left = mask.copy() if keep is None else mask & keep
    for _ in range(cfg.path_retries):
        col, row = peak.px
        z = float(depth[row, col]) or 0.7
        r = max(int(np.ceil(cfg.gripper.finger_width_m * K[0, 0] / z)), 2)
        m8 = left.astype(np.uint8)
        cv2.circle(m8, (int(col), int(row)), r, 0, -1)
        left = m8.astype(bool)
        if int(left.sum()) < cfg.min_region_px:
            break
        peak = graspability(depth, K, left, cfg.gripper, cfg.graspability, bbox, ang)
        if peak is None:
            break
        G = _grasp_params(peak, mask, depth, K, cfg, T_world_cam, jaw)
        if G["_path_hits"] == 0:
            return peak, G
    return first


def avoid_mask(shape: tuple[int, int], K, T_world_cam, points_world, radius_m: float) -> np.ndarray | None:
    """(H, W) bool, False within ``radius_m`` of each world point (n, 3) as the camera sees
    it (a disc of that radius at the point's depth): where a robot that failed there does
    not grasp again. None without points."""
    import cv2

    from funcbin.depth import project

    if not len(points_world):
        return None
    T = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
    q = np.asarray(points_world, dtype=np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    q = q[q[:, 2] > 0]
    keep = np.ones(shape, np.uint8)
    # the pixel holding a point is floor(u), floor(v) (funcbin.depth's convention)
    for (u, v), z in zip(np.floor(project(q, K)).astype(int), q[:, 2], strict=True):
        cv2.circle(keep, (int(u), int(v)), max(int(np.ceil(radius_m * K[0, 0] / z)), 1), 0, -1)
    return keep.astype(bool)


def covered_fraction(mask: np.ndarray, depth: np.ndarray, K, cfg: EstimatorConfig) -> float:
    """Share of a part's outline (``mask``'s pixels within ``cover_band_m`` outside it) where
    the observed surface is ``cover_dz_m`` or more nearer the camera than the part's nearest
    pixel there: something lies over the part's edge (a neighbour on it). 0 for a part on
    top of the pile, or an empty mask."""
    import cv2

    mask = np.asarray(mask, dtype=bool)
    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    if w == 0 or h == 0:
        return 0.0
    seen = depth[y : y + h, x : x + w][mask[y : y + h, x : x + w]]
    seen = seen[seen > 0]
    if len(seen) == 0:
        return 0.0
    px = max(1, int(round(cfg.cover_band_m * float(K[0, 0]) / float(np.median(seen)))))
    r0, c0 = max(y - px, 0), max(x - px, 0)
    r1, c1 = min(y + h + px, mask.shape[0]), min(x + w + px, mask.shape[1])
    m, d = mask[r0:r1, c0:c1], depth[r0:r1, c0:c1].astype(np.float32)
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    band = (cv2.dilate(m.astype(np.uint8), kernel) > 0) & ~m
    part_z = cv2.erode(np.where(m & (d > 0), d, np.float32(1e6)), kernel)  # the part's nearest
    over = band & (d > 0) & (d < part_z - cfg.cover_dz_m)
    return float(over.sum()) / max(int(band.sum()), 1)


def _action_params(point, T_world_cam):
    out = {"position_cam": _r(point), "position_world": None}
    if T_world_cam is not None:
        T = np.asarray(T_world_cam, dtype=np.float64)
        out["position_world"] = _r(T[:3, :3] @ np.asarray(point) + T[:3, 3])
    return out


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
    grasping, action, pending = _regions(depth, K, masks, cfg)
    action = _visible(action, cfg)
    if cfg.action_from_masks or cfg.open_ring_fallback:
        action = action + _from_hole_masks(pending, depth, K, cfg)
    return grasping, action


def _regions(depth, K, masks, cfg: EstimatorConfig):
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
            r = surface_region(i, fn, cls, mask, depth, K, cfg.min_region_px, part, score)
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
            if cls is not None and cls in assist_classes:
                pending.append(i)  # a hole mask: the rings come first
                continue
            r = surface_region(i, fn, cls, mask, depth, K, cfg.min_region_px, part, score)
            if r is not None:
                action.append(r)
    return grasping, action, (pending, masks, rings, hole_masks)


def _visible(action: list, cfg: EstimatorConfig) -> list:
    if cfg.max_tilt_deg < 90:
        cos_max = np.cos(np.radians(cfg.max_tilt_deg))
        action = [x for x in action if _view_cos(x.action_point, x.normal) >= cos_max]
    return action


def _from_hole_masks(pending, depth, K, cfg) -> list[Region]:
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
    return _visible(out, cfg)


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
    grasping, action, pending = _regions(depth, K, masks, cfg)
    action = _visible(action, cfg)
    if cfg.action_from_masks:
        action = action + _from_hole_masks(pending, depth, K, cfg)
    # A on an open ring (open_ring_fallback) is a last resort: those regions are made only
    # when no candidate on a closed ring has a clear path (it saves their Graspability)
    fallback = cfg.open_ring_fallback and not cfg.action_from_masks
    if not grasping:
        raise NoEstimate(
            "masks: no grasping region (none, or all smaller than min_region_px); "
            "G needs at least one 'grasping' mask"
        )
    if fallback and not action:  # no closed ring at all: the open rings are all there is
        action, fallback = _from_hole_masks(pending, depth, K, cfg), False
    if not action:
        raise NoEstimate(
            "masks: no action region: no action_assist ring encloses a hole and no action mask "
            f"of classes {sorted(cfg.action_classes) or 'any'}; A needs one"
        )
    from scipy.spatial import cKDTree

    trees = [cKDTree(g.edge if len(g.edge) else g.points) for g in grasping]
    boxes = np.array([[t.mins, t.maxes] for t in trees])  # (G, 2, 3)
    use_obj = bool(objects) and w.w3 != 0
    obj_g = [_object_of(g, objects, cfg.same_object_fraction) for g in grasping] if use_obj else None
    peaks: dict[int, GraspPeak | None] = {}
    hints: dict[int, tuple | None] = {}
    cands = []
    batch = list(enumerate(action))
    while batch:
        for j, x in batch:
            obj_x = _object_of(x, objects, cfg.same_object_fraction) if use_obj else None
            x_pts = x.edge if len(x.edge) else x.points
            # eq. 2 over every grasping region y; the nearest-point search runs nearest
            # first and stops once a region's best possible score (its bounding boxes'
            # distance) cannot beat the best so far
            lb = _box_distances(x_pts, boxes)
            order = np.argsort(lb, kind="stable") if w.w2 > 0 else np.arange(len(grasping))
            scores = np.full(len(grasping), -np.inf)
            best = -np.inf
            for i in order:
                y = grasping[i]
                if w.w2 > 0 and max(w.w1, 0) + w.w2 * (1 - lb[i]) + max(w.w3, 0) < best:
                    break
                _, _, dist = geometry.nearest_points(x_pts, None, trees[i])
                same = obj_g is not None and obj_x is not None and obj_g[i] == obj_x
                scores[i] = geometry.pair_score(x.normal, y.normal, dist, same, w.w1, w.w2, w.w3)
                best = max(best, scores[i])
            i = int(np.argmax(scores))
            if i not in peaks:
                g = grasping[i]
                hints[i] = across_jaw(g.points, K, cfg)
                peaks[i] = _clear_grasp(depth, K, g.mask, cfg, g.bbox, hints[i], T_world_cam, keep)
            peak, G = peaks[i]
            if peak is None:
                log.debug("action region %d: its grasping region %d has no graspable position", j, i)
                continue
            y = grasping[i]
            part = y.part_id
            if part is None and obj_g is not None and obj_g[i] is not None:
                part = objects[obj_g[i]].get("part_id")
            # the part's mask: its object mask where object recognition gives it, else the
            # grasping region and the action region's ring
            whole = objects[obj_g[i]]["mask"] if obj_g is not None and obj_g[i] is not None else y.mask | x.support
            cands.append(
                {
                    "_covered": covered_fraction(whole, depth, K, cfg),
                    "_open_ring": bool(x.extra.get("open_ring")),
                    "G": dict(G),
                    "A": _action_params(x.action_point, T_world_cam),
                    "pair_score": round(float(scores[i]), 6),
                    "grasp_confidence": round(float(peak.confidence), 6),
                    "grasping_index": y.index,
                    "action_index": x.index,
                    "part_id": part,
                }
            )
        batch = []
        if fallback and not any(c["G"]["_path_hits"] == 0 for c in cands):
            batch = list(enumerate(_from_hole_masks(pending, depth, K, cfg), start=len(action)))
            fallback = False
    return cands


def _object_hole(i, mask, part_id, depth, K, cfg, cos_max: float):
    """The baseline's hole detection: the first hole inside object ``i``'s mask seen at
    most ``max_tilt_deg`` obliquely (``cos_max``), or None."""
    for hm in inner_components(mask, cfg.min_region_px):
        hole = hole_region(i, None, mask, hm, depth, K, cfg.plane_inlier_m, cfg.action_point, part_id)
        if hole is not None and _view_cos(hole.action_point, hole.normal) >= cos_max:
            return hole
    return None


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
        hole = _object_hole(i, mask, o.get("part_id"), depth, K, cfg, cos_max)
        if hole is None:
            continue
        # the same gripper rule as the function method, on the whole part
        pts = crop_cloud(depth, K, box)[mask[r0:r1, c0:c1] & (depth[r0:r1, c0:c1] > 0)]
        hint = across_jaw(pts, K, cfg)
        peak, G = _clear_grasp(depth, K, mask, cfg, box, hint, T_world_cam, keep)
        if peak is None:
            continue
        cands.append(
            {
                "_covered": covered_fraction(mask, depth, K, cfg),
                "G": G,
                "A": _action_params(hole.action_point, T_world_cam),
                "pair_score": None,
                "grasp_confidence": round(float(peak.confidence), 6),
                "grasping_index": i,
                "action_index": i,
                "part_id": o.get("part_id"),
            }
        )
    return cands


def action_points(depth_m, K, masks: list[dict], cfg: EstimatorConfig, T_world_cam,
                  objects: list[dict] | None = None) -> list[dict]:
    """Every action point the method measures in one image, without grasps: ``[{"position_world"
    (3,), "normal_world" (3,) unit, towards the camera}]``. ``method: function``: the action
    regions of the function masks (4.2.2, the classes of ``cfg.action_classes``);
    ``baseline``: the most visible hole inside each object mask (its hole detection). What a
    robot measures when it looks at a part it already holds (assembly's second look)."""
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
            hole = _object_hole(i, np.asarray(o["mask"], dtype=bool), o.get("part_id"), depth, K, cfg, cos_max)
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


def rank_key(c: dict, cfg: EstimatorConfig) -> tuple:
    """Sort key of a candidate (smaller first); pops its private ``_view_cos`` and
    ``_path_hits`` from ``c["G"]`` and ``_covered``, ``_open_ring`` from ``c``: clear paths
    first, among them A on a closed ring before an open one (``open_ring_fallback``), then
    parts nothing lies over (``max_covered_fraction``), then paths along the face normal
    before ones tilted about the jaw axis (``reorient_deg``), then squaring turns within
    ``prefer_max_turn_deg``, then approaches within ``prefer_approach_tilt_deg`` of the
    view, then grasp confidence, pair score, action index."""
    v = c["G"].pop("_view_cos")
    # the tilted gripper's 3D path through the observed surface or the bin: last of all
    blocked = c["G"].pop("_path_hits") > 0
    # Domae's footprint model holds for an approach along the view ray; one leaning more
    # than prefer_approach_tilt_deg sweeps fingers and palm beside the checked
    # footprint (into the neighbours such a part leans on): such grasps come last
    steep = bool(v < np.cos(np.radians(cfg.prefer_approach_tilt_deg)))
    # pads closing on a bar far off across it hold it by its edges: it turns, flips or slips
    oblique = bool(abs(c["G"].get("turn_rad", 0.0)) > np.radians(cfg.prefer_max_turn_deg))
    # a path cleared only by tilting the approach off the face normal (reorient_deg): after
    # the grasps that are clear along it
    tilted = bool(c["G"].get("reorient_deg", 0.0))
    # a part with a neighbour lying over it: lifting it drags the neighbour or slips out
    covered = c.pop("_covered", 0.0) > cfg.max_covered_fraction
    # A on a hole whose ring is occluded across (open_ring_fallback): after closed rings
    open_ring = c.pop("_open_ring", False)
    return (blocked, open_ring, covered, tilted, oblique, steep, -c["grasp_confidence"], -(c["pair_score"] or 0.0),
            c["action_index"])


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
    keyed = [(rank_key(c, cfg), c) for c in cands]
    keyed.sort(key=lambda kc: kc[0])
    cands = [c for _, c in keyed]
    out = {"scene": scene, "frame": frame, "method": cfg.method, "masks": mask_source, "candidates": cands}
    if not cands:
        out["reason"] = reason or "no graspable candidate"
        log.debug("no estimate in this frame: %s", out["reason"])
    return out
