"""Where and how the gripper closes: G from a Graspability peak (approach, jaw, angles),
the jaw across a region's long axis, the fingers' 3D path and what blocks it, and where
a peak may not lie (paper 4.2.3, Fig. 5)."""

from __future__ import annotations

import numpy as np

from funcbin.estimator import geometry
from funcbin.estimator.candidate import Grasp
from funcbin.estimator.config import EstimatorConfig
from funcbin.estimator.graspability import GraspPeak, graspability
from funcbin.estimator.regions import crop_cloud


def box_distances(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance (G,) between the bounding box of ``points`` (n, 3) and each of ``boxes``
    (G, 2, 3): a lower bound of the nearest-point distance."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    gap = np.maximum(0.0, np.maximum(boxes[:, 0] - hi, lo - boxes[:, 1]))
    return np.linalg.norm(gap, axis=1)


def face_axis(points: np.ndarray, cfg: EstimatorConfig):
    """``(centre (3,), normal (3,), long axis (3,), elongation)`` of a grasp region's top
    face (RANSAC plane, side walls out; PCA in that plane), or None (too few points, or
    ``graspability.across_long_axis`` off)."""
    if not cfg.graspability.across_long_axis or len(points) < 10:
        return None
    _, n, keep = geometry.fit_plane_ransac(points, cfg.approach_inlier_m)
    top = points[keep]
    if len(top) < 10:
        return None
    axis, elong = geometry.long_axis(top, n)
    return top.mean(axis=0), n, axis, elong


def part_axis(face, cfg: EstimatorConfig, toward=None) -> tuple[np.ndarray | None, bool]:
    """``(the direction the part runs in on the face (3,) or None, whether it is the line
    to ``toward``)``: the face's own long axis; with ``toward`` (the action point the
    region pairs with) and ``graspability.toward_action``, the line from the face's centre
    to it where the face has no long axis (a lug's face, about as long as wide) or its long
    axis runs more across that line than along it (a bolt's head, wide across the bolt)."""
    if face is None:
        return None, False
    c, n, axis, elong = face
    own = elong >= cfg.graspability.min_elongation
    if toward is None or not cfg.graspability.toward_action:
        return (axis if own else None), False
    line = np.asarray(toward, dtype=np.float64) - c
    line -= (line @ n) * n
    if np.linalg.norm(line) < 1e-3:
        return (axis if own else None), False
    line /= np.linalg.norm(line)
    if own and abs(float(axis @ line)) >= np.cos(np.pi / 4):
        return axis, False
    return line, True


def jaw_across(face, axis, K: np.ndarray):
    """``(jaw (3,) camera frame, jaw angle in the image (rad, [0, pi)))`` across ``axis`` on
    ``face`` (:func:`face_axis`), or None without an axis."""
    if axis is None:
        return None
    c, n = face[0], face[1]
    jaw = np.cross(n, axis)
    jaw /= np.linalg.norm(jaw)
    from funcbin.depth import project

    uv = project(np.vstack([c, c + 0.01 * jaw]), K)
    d = uv[1] - uv[0]
    return jaw, float(np.arctan2(d[1], d[0]) % np.pi)


def across_jaw(points: np.ndarray, K: np.ndarray, cfg: EstimatorConfig, toward=None):
    """Jaw direction across the grasp region's long axis: ``(jaw (3,) camera frame,
    jaw angle in the image (rad, [0, pi)))``, or None when the region has no long axis.

    A parallel gripper closing on a bar obliquely squares it between its pads: the part
    turns in the grip and whatever the robot measured on it (A) moves. So the jaws
    close across the region's principal axis (:func:`face_axis`); the jaw axis is normal
    x long axis. ``toward``: the action point the region pairs with (:func:`part_axis`).
    """
    face = face_axis(points, cfg)
    return jaw_across(face, part_axis(face, cfg, toward)[0], K)


def _grasp_params(peak: GraspPeak, region_mask, depth, K, cfg, T_world_cam, jaw_hint=None):
    """G of the contract from a Graspability peak: position, approach, jaw axis, angles.

    ``jaw_hint``: the across-the-long-axis jaw direction (camera frame) the peak was
    computed for; None (or a fallback peak): the jaw is the peak's image angle.
    """
    pos, n, px = _top_face(peak, region_mask, depth, K, cfg)
    if cfg.approach == "view":  # along the camera's optical axis (an overhead camera: straight down)
        n = np.array([0.0, 0.0, -1.0])
    approach = -n  # from the gripper into the part
    jaw, img_jaw = _jaw_axes(peak, px, pos, n, K, jaw_hint)
    approach, insertion, hits, tilt = _clear_approach(peak, pos, approach, jaw, depth, K, cfg, T_world_cam)
    turn = squaring_turn(approach, jaw, jaw_hint) if peak.fallback else 0.0
    shift = float(peak.shift_m) * float(img_jaw @ jaw)  # along the output jaw axis
    return _grasp_of(peak, pos, approach, jaw, insertion, turn, shift, tilt, hits, cfg, T_world_cam)


def _top_face(peak: GraspPeak, region_mask, depth, K, cfg) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(G on the region's top face, the face normal toward the camera, G's pixel (col,
    row) on the region) at the peak."""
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
    # G on the top face through the (sub-pixel) grasp centre
    on_top = geometry.intersect_plane(geometry.pixel_rays([peak.u], [peak.v], K), c_top, n)[0]
    if np.isfinite(on_top).all() and np.linalg.norm(on_top - pos) < 0.02:
        pos = on_top
    return pos, n, (col, row)


def _jaw_axes(peak: GraspPeak, px, pos, n, K, jaw_hint) -> tuple[np.ndarray, np.ndarray]:
    """(the output jaw axis, the peak's image jaw direction at pixel ``px``), both on the top face."""
    # the peak's image jaw direction on the top face (the sign of the peak's shift_m)
    col, row = px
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
    if jaw[0] < -1e-9 or (abs(jaw[0]) <= 1e-9 and jaw[1] < 0):
        jaw = -jaw  # the jaws are symmetric: one sign, for stable output
    return jaw, img_jaw


def _clear_approach(peak: GraspPeak, pos, approach, jaw, depth, K, cfg, T_world_cam):
    """(approach, insertion_m, path hits, tilt deg): along the face normal, or tilted about
    the jaw axis by the least of ``reorient_deg`` whose 3D path is clear."""
    gr = cfg.gripper

    def insertion_for(a) -> float:
        # how deep past G the tips go: Graspability's tip depth, kept tip_clearance_m above
        # the highest surface under the fingers (depth along the view, a bound along the
        # approach); a leaning approach tilts the pads: their lower corners reach below
        sin_t = float(np.sqrt(max(0.0, 1.0 - min(1.0, abs(float(a[2]))) ** 2)))
        corner = 0.5 * float(np.hypot(gr.finger_thickness_m, gr.finger_width_m)) * sin_t
        tip = min(peak.free_depth_m - gr.tip_clearance_m - corner, peak.tip_depth_m)
        return max(tip - float(pos[2]), gr.min_insertion_m)

    insertion = insertion_for(approach)
    if not cfg.path_check:
        return approach, insertion, 0, 0.0

    def hits_for(a, ins) -> int:
        pts = gripper_points(pos + ins * a, a, jaw, gr.opening_m, gr, cfg.pre_grasp_m)
        return path_hits(pts, depth, K, cfg, T_world_cam)

    hits = hits_for(approach, insertion)
    # a blocked path (a bin wall, a neighbour): the same grasp approached tilted about the
    # jaw axis -- the pads still close across the bar, their faces still parallel to its
    # sides -- the least tilt whose path is clear
    for deg in sorted({abs(float(d)) for d in cfg.reorient_deg if d}) if hits else ():
        for sgn in (1.0, -1.0):
            a = _rotate(approach, jaw, np.radians(sgn * deg))
            ins = insertion_for(a)
            if hits_for(a, ins) == 0:
                return a, ins, 0, sgn * deg
    return approach, insertion, hits, 0.0


def _grasp_of(peak: GraspPeak, pos, approach, jaw, insertion, turn, shift, tilt, hits, cfg, T_world_cam) -> Grasp:
    """G with its ranking fields, in the world frame too with ``T_world_cam``."""
    from scipy.spatial.transform import Rotation

    R = np.column_stack([jaw, np.cross(approach, jaw), approach])
    world = {}
    if T_world_cam is not None:
        T = np.asarray(T_world_cam, dtype=np.float64)
        R = T[:3, :3] @ R
        world = {"position_world": T[:3, :3] @ pos + T[:3, 3], "approach_world": T[:3, :3] @ approach,
                 "jaw_axis_world": T[:3, :3] @ jaw}
    return Grasp(position_cam=np.asarray(pos, dtype=np.float64), jaw_angle_rad=float(peak.jaw_angle_rad),
                 opening_m=float(cfg.gripper.opening_m), insertion_m=float(insertion), turn_rad=float(turn),
                 shift_m=float(shift), reorient_deg=float(tilt), angles_rad=Rotation.from_matrix(R).as_euler("xyz"),
                 view_cos=float(approach @ pos / max(np.linalg.norm(pos), 1e-9)), path_hits=int(hits), **world)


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


def clear_grasp(depth, K, mask, cfg, bbox, hint, T_world_cam, keep=None, own=None):
    """(peak, G) on ``mask``: Graspability's peak, and while the gripper's 3D path from it
    is blocked (``path_hits``) up to ``cfg.path_retries`` more peaks with a disc of
    ``finger_width_m`` around the blocked ones taken out of the region; the first clear
    one, else the first. ``keep`` (H, W) bool: where a peak may lie (``avoid_mask``);
    ``own``: the part's peg the pads may sweep (``graspability``'s ``own_mask``).
    (None, None) when nothing is graspable."""
    import cv2

    ang = hint[1] if hint is not None else None
    jaw = hint[0] if hint is not None else None
    peak = graspability(depth, K, mask if keep is None else mask & keep, cfg.gripper,
                        cfg.graspability, bbox, ang, own)
    if peak is None:
        return None, None
    G = _grasp_params(peak, mask, depth, K, cfg, T_world_cam, jaw)
    first = (peak, G)
    if not cfg.path_check or G.path_hits == 0 or cfg.path_retries == 0:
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
        peak = graspability(depth, K, left, cfg.gripper, cfg.graspability, bbox, ang, own)
        if peak is None:
            break
        G = _grasp_params(peak, mask, depth, K, cfg, T_world_cam, jaw)
        if G.path_hits == 0:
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
