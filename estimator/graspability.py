"""Graspability (Domae et al. 2014) for a parallel-jaw gripper on one region of a depth map.

Domae binarises the depth map at a depth level d (the finger tips' depth), convolves
the binary map with a contact template (the gap between the pads) and a collision
template (the two finger footprints), and keeps the positions with contact and
without collision; a Gaussian then smooths the binary "graspable" map and its peak
is the grasp. For binary templates the test holds at every level at once:

    (T (*) [depth < d])(p) > 0   <=>   min over T placed at p of depth  <  d,

so one min filter (``cv2.erode``) per template replaces the convolutions at all
levels (exact, no level quantisation). Position p at jaw angle theta is graspable
when some tip depth d satisfies

- contact: the region's top inside the gap, z_c = min of the region's depth over
  the gap, lies at least ``min_insertion_m`` above the tips: z_c + min_ins <= d,
  and the region covers at least ``min_contact_fraction`` of the gap;
- no collision: nothing (region or not) lies above the tips in either finger
  footprint: d <= z_f = min depth over both footprints;
- the tips go no deeper than ``insertion_depth_m`` below z_c: d = min(z_f, z_c + ins).

Pixels without a measurement (depth 0) collide with nothing; outside the image is
``cfg.border``: ``blocked`` (default: nothing is known there, so no finger may go there)
or ``free``. :func:`graspability_peaks` gives the best N grasps of one region from one
computation of the maps (non-maximum suppression). For each orientation the
region of interest (the region's bounding box plus the gripper's reach) is rotated
and scaled (one ``warpAffine``) so that the closing direction is the x axis and the
opening spans ``opening_px`` pixels; the templates are then axis-aligned boxes cut to
the gripper's extent. The binary map is smoothed with a Gaussian (``sigma_m`` on the
surface): its value is the weighted share of graspable positions around a pixel, so
the peak lies in the middle of the widest graspable area — which also prefers jaws
across a bar (the widest slack between pads). The peak on the region's pixels gives
the grasp position, jaw angle and confidence in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from funcbin.estimator.config import Graspability as GraspabilityConfig
from funcbin.estimator.config import Gripper

FREE_DEPTH_M = 1.0e3  # stands for "no surface" (no measurement; outside the image with border: free)
BLOCKED_DEPTH_M = 1.0e-3  # a surface at the camera: outside the image with border: blocked


@dataclass
class GraspPeak:
    """Peak of the Graspability map.

    ``u``, ``v``: continuous image coordinates of the grasp centre (pixel centre);
    ``jaw_angle_rad``: angle of the closing direction in the image, from the x axis
    toward the y axis, in [0, pi); ``confidence``: map value at the peak in [0, 1];
    ``tip_depth_m``: depth of the finger tips; ``px``: (col, row) pixel index.
    """

    u: float
    v: float
    jaw_angle_rad: float
    confidence: float
    tip_depth_m: float
    px: tuple[int, int]
    free_depth_m: float = FREE_DEPTH_M
    fallback: bool = False
    # how far (m, along the image jaw direction) the closing pads move the region: from the
    # middle of its extent between the pads to the grasp centre (0 when G is that middle)
    shift_m: float = 0.0


def _odd(x: float) -> int:
    n = max(1, int(round(x)))
    return n if n % 2 == 1 else n + 1


def _two_fingers(z_f1: np.ndarray, off: int) -> np.ndarray:
    """out[:, x] = min(z_f1[:, x - off], z_f1[:, x + off]), free outside the image."""
    import cv2

    w = z_f1.shape[1]
    p = cv2.copyMakeBorder(z_f1, 0, 0, off, off, cv2.BORDER_CONSTANT, value=FREE_DEPTH_M)
    return np.minimum(p[:, :w], p[:, 2 * off : 2 * off + w])


def graspable_map(
    depth_m: np.ndarray,
    region: np.ndarray,
    gap_px: int,
    fw_px: int,
    ft_px: int,
    finger_off: int,
    min_insertion_m: float,
    min_contact_fraction: float,
):
    """Binary graspable map for jaws closing along the image x axis.

    ``depth_m`` (h, w) float32 metres, ``FREE_DEPTH_M`` where nothing is; ``region``
    (h, w) bool; gap template ``gap_px`` x ``fw_px`` (x, y), finger footprints
    ``ft_px`` x ``fw_px`` centred ``finger_off`` px left and right of the position.
    Returns ``(ok (h, w) bool, z_c, z_f)``: z_c the region's top in the gap, z_f the
    highest surface under either finger (metres).
    """
    import cv2

    border = cv2.BORDER_CONSTANT
    z_reg = np.where(region, depth_m, FREE_DEPTH_M).astype(np.float32)
    gap_k = np.ones((fw_px, gap_px), np.uint8)
    finger_k = np.ones((fw_px, ft_px), np.uint8)
    z_c = cv2.erode(z_reg, gap_k, borderType=border, borderValue=FREE_DEPTH_M)
    z_f1 = cv2.erode(depth_m, finger_k, borderType=border, borderValue=FREE_DEPTH_M)
    z_f = _two_fingers(z_f1, finger_off)
    cover = cv2.boxFilter(region.astype(np.float32), -1, (gap_px, fw_px), borderType=border)
    ok = (z_c + min_insertion_m <= z_f) & (cover >= min_contact_fraction)
    return ok, z_c, z_f


def graspability(
    depth_m: np.ndarray,
    K: np.ndarray,
    region_mask: np.ndarray,
    gripper: Gripper,
    cfg: GraspabilityConfig,
    bbox: tuple[int, int, int, int] | None = None,
    jaw_angle_rad: float | None = None,
    own_mask: np.ndarray | None = None,
) -> GraspPeak | None:
    """Best parallel-jaw grasp on ``region_mask`` (H, W) bool of ``depth_m`` (H, W) metres.

    ``bbox``: (r0, r1, c0, c1) of the region when known (saves a pass over the image).
    ``jaw_angle_rad``: a prescribed jaw angle in the image (e.g. across a bar): the map
    is computed at that angle only, Graspability choosing the position; only when no
    position is graspable there are the ``cfg.orientations`` angles searched (the
    peak's ``fallback`` is then True). ``own_mask`` (H, W) bool: more of the same part
    that the closing pads may sweep over (a bolt's shank beside its head: narrower, it
    moves with the head); the finger footprints still collide with it. Returns None when
    no position is graspable.
    """
    peaks = graspability_peaks(depth_m, K, region_mask, gripper, cfg, 1, bbox=bbox, jaw_angle_rad=jaw_angle_rad,
                               own_mask=own_mask)
    return peaks[0] if peaks else None


def graspability_peaks(
    depth_m: np.ndarray,
    K: np.ndarray,
    region_mask: np.ndarray,
    gripper: Gripper,
    cfg: GraspabilityConfig,
    top: int = 5,
    nms_m: float | None = None,
    bbox: tuple[int, int, int, int] | None = None,
    jaw_angle_rad: float | None = None,
    own_mask: np.ndarray | None = None,
) -> list[GraspPeak]:
    """Up to ``top`` grasps on ``region_mask``, best first, from one computation of the maps:
    after each peak, every position within ``nms_m`` (default: half the opening) of it is
    taken out (non-maximum suppression). The first is :func:`graspability`'s peak."""
    _check(depth_m, K, region_mask, top)
    got = _setup(np.asarray(depth_m, dtype=np.float32), np.asarray(K, np.float64), region_mask, gripper, cfg, bbox,
                 own_mask)
    if got is None:
        return []
    ctx, args = got
    maps, fallback = [], False
    if jaw_angle_rad is not None:
        # the preferred jaw angle first; the others only when it collides everywhere
        maps = _angle_maps([float(jaw_angle_rad) % math.pi], *args)
        if _pick(maps, ctx) is None:
            maps, fallback = [], True
    if not maps:
        maps = _angle_maps([math.pi * j / cfg.orientations for j in range(cfg.orientations)], *args)
    radius_px = (0.5 * gripper.opening_m if nms_m is None else float(nms_m)) * ctx["px_per_m"]
    out: list[GraspPeak] = []
    while len(out) < top:
        peak = _pick(maps, ctx)
        if peak is None:
            break
        peak.fallback = fallback
        out.append(peak)
        if len(out) < top:
            _suppress(maps, ctx, peak, max(radius_px, 1.0))
    return out


def _check(depth_m, K, region_mask, top: int) -> None:
    from funcbin.errors import UserError

    d, m = np.asarray(depth_m), np.asarray(region_mask)
    if d.ndim != 2:
        raise UserError(f"graspability: depth must be an (H, W) map, got shape {d.shape}; pass one channel")
    if not np.issubdtype(d.dtype, np.floating):
        raise UserError(f"graspability: depth is {d.dtype}; give float metres (funcbin.frame.read_depth converts)")
    finite = d[np.isfinite(d) & (d > 0)]
    if finite.size and float(np.median(finite)) > 20.0:
        raise UserError("graspability: depth values look like millimetres (median "
                        f"{float(np.median(finite)):.0f}); give metres")
    if m.shape != d.shape:
        raise UserError(f"graspability: region mask is {m.shape}, depth is {d.shape}; give a mask of the depth's size")
    if np.asarray(K).shape != (3, 3):
        raise UserError(f"graspability: K must be 3 x 3, got shape {np.asarray(K).shape}")
    if top < 1:
        raise UserError(f"graspability: top must be >= 1, got {top}")


def _setup(depth, K, region_mask, gripper, cfg, bbox, own_mask=None):
    """(context, _angle_maps arguments) of one region, or None when it has no measured pixel.

    The region of interest is the region's box plus the gripper's reach. Where that reaches
    past the image, ``cfg.border`` says what lies there: ``blocked`` (a surface at the camera:
    no finger goes outside the image) or ``free`` (nothing).
    """
    import cv2

    h_img, w_img = depth.shape
    if bbox is None:
        x, y, w, h = cv2.boundingRect(region_mask.astype(np.uint8))
        bbox = (y, y + h, x, x + w)
    if bbox[1] <= bbox[0] or bbox[3] <= bbox[2]:
        return None
    b0, b1, b2, b3 = bbox
    reg_box = region_mask[b0:b1, b2:b3] & (depth[b0:b1, b2:b3] > 0)
    zs = depth[b0:b1, b2:b3][reg_box]
    if len(zs) == 0:
        return None
    px_per_m = 0.5 * (K[0, 0] + K[1, 1]) / float(np.median(zs))
    open_full = gripper.opening_m * px_per_m
    scale = min(1.0, cfg.opening_px / open_full) if cfg.opening_px > 0 else 1.0
    ppm = px_per_m * scale  # pixels per metre in the rotated, scaled frame

    open_px = gripper.opening_m * ppm
    fw_px = _odd(gripper.finger_width_m * ppm)
    ft_px = _odd(gripper.finger_thickness_m * ppm)
    gap_px = _odd(open_px)
    finger_off = int(round(open_px / 2 + ft_px / 2))
    reach_px = math.hypot(finger_off + ft_px / 2, fw_px / 2)
    palm = None
    if gripper.palm_width_m > 0 and gripper.palm_depth_m > 0:
        # the palm is finger_length nearer the camera: its footprint a little larger
        z_med = float(np.median(zs))
        grow = z_med / max(z_med - gripper.finger_length_m - gripper.insertion_depth_m, 0.05)
        pw, pd = _odd(gripper.palm_width_m * ppm * grow), _odd(gripper.palm_depth_m * ppm * grow)
        palm = (pd, pw, gripper.finger_length_m)
        reach_px = max(reach_px, math.hypot(pw / 2, pd / 2))
    reach = int(math.ceil(reach_px / scale)) + 2

    r0, r1 = max(b0 - reach, 0), min(b1 + reach, h_img)
    c0, c1 = max(b2 - reach, 0), min(b3 + reach, w_img)
    d_roi = depth[r0:r1, c0:c1]
    d_roi = np.where(d_roi > 0, d_roi, FREE_DEPTH_M).astype(np.float32)
    pad = (r0 - (b0 - reach), (b1 + reach) - r1, c0 - (b2 - reach), (b3 + reach) - c1)
    if cfg.border == "blocked" and any(pad):
        d_roi = cv2.copyMakeBorder(d_roi, *pad, cv2.BORDER_CONSTANT, value=BLOCKED_DEPTH_M)
        r0, c0 = r0 - pad[0], c0 - pad[2]
    if cfg.median_px > 1:
        d_roi = cv2.medianBlur(d_roi, cfg.median_px)  # speckle must not block a finger
    m_roi = np.zeros(d_roi.shape, bool)
    m_roi[b0 - r0 : b1 - r0, b2 - c0 : b3 - c0] = reg_box
    # one warp carries both: region pixels as negative depth
    signed = np.where(m_roi, -d_roi, d_roi).astype(np.float32)
    own = None
    if own_mask is not None:
        own = np.zeros(d_roi.shape, np.uint8)
        o0, o1, p0, p1 = max(r0, 0), min(r0 + d_roi.shape[0], h_img), max(c0, 0), min(c0 + d_roi.shape[1], w_img)
        own[o0 - r0 : o1 - r0, p0 - c0 : p1 - c0] = own_mask[o0:o1, p0:p1] | region_mask[o0:o1, p0:p1]
        # the part (region and peg) grown by the median filter's reach and a pixel: the filter
        # spreads its edges, and a model's masks miss a pixel or two of it at their borders
        # (a bolt's head mask short of the head by 27 of 185 pixels blocked every grasp)
        own = cv2.dilate(own, np.ones((cfg.median_px + 2,) * 2, np.uint8))
    hr, wr = d_roi.shape
    side = int(math.ceil(math.hypot(hr, wr) * scale)) + 2
    src_c = np.array([(wr - 1) / 2.0, (hr - 1) / 2.0])
    dst_c = np.array([(side - 1) / 2.0, (side - 1) / 2.0])
    # the pads must overlap the region by min_insertion with tip_clearance to spare above
    # whatever lies under the fingers (the room G's insertion_m then reports)
    min_ins = gripper.min_insertion_m + gripper.tip_clearance_m
    ctx = {"side": side, "wr": wr, "hr": hr, "c0": c0, "r0": r0, "fw_px": fw_px,
           "ins": gripper.insertion_depth_m, "ppm": ppm, "px_per_m": px_per_m}
    args = (signed, side, src_c, dst_c, scale, gap_px, fw_px, ft_px, finger_off, min_ins,
            cfg.sigma_m * ppm, cfg, palm, own)
    return ctx, args


def _centred(m_r: np.ndarray, ok: np.ndarray, yr: int, xr: int, fw_px: int) -> tuple[float, float]:
    """Grasp centre moved along the jaw axis (x) to the middle of the region between the
    pads: a parallel gripper's symmetric jaws centre what they close on, so a centre off
    the part's middle shifts the part in the grip by the difference (and A with it).

    The region's extent on the pads' band (rows ``yr`` +- ``fw_px`` / 2) is the run of
    columns holding region pixels that contains ``xr``; its middle (sub-pixel) is used
    when that position is graspable too, else ``xr``. Returns (centre used, middle).
    """
    h, w = m_r.shape
    a, b = max(yr - fw_px // 2, 0), min(yr + fw_px // 2 + 1, h)
    cols = m_r[a:b].any(axis=0)
    if not cols[xr]:
        return float(xr), float(xr)
    lo = xr
    while lo > 0 and cols[lo - 1]:
        lo -= 1
    hi = xr
    while hi < w - 1 and cols[hi + 1]:
        hi += 1
    xc = 0.5 * (lo + hi)
    return (xc if ok[yr, int(round(xc))] else float(xr)), xc


def _angle_maps(thetas, signed, side, src_c, dst_c, scale, gap_px, fw_px, ft_px, finger_off,
                min_ins, sigma_px, cfg, palm=None, own=None) -> list[dict]:
    """The smoothed Graspability map of every jaw angle in ``thetas`` (image radians), in
    the rotated frame of each (``M`` maps its pixels back to the region of interest).

    ``palm``: ``(rows, cols, finger_length_m)``: the palm's footprint (across, along the
    jaw axis) in the rotated frame and how far above the tips its underside is; the
    tips may go no deeper than ``finger_length_m`` below the highest surface under it.
    ``own``: (uint8, the region of interest's shape) pixels the pads' sweep ignores.
    """
    import cv2

    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    border = cv2.BORDER_CONSTANT
    out = []
    for theta in thetas:
        ct, st = math.cos(theta), math.sin(theta)
        rot = np.array([[ct, -st], [st, ct]]) / scale
        # dst -> src: the rotated image's x axis is the jaw direction (ct, st)
        M = np.hstack([rot, (src_c - rot @ dst_c)[:, None]])
        s_r = cv2.warpAffine(signed, M, (side, side), flags=flags, borderValue=FREE_DEPTH_M)
        m_r = s_r < 0
        if not m_r.any():
            continue
        d_r = np.abs(s_r)
        ok, z_c, z_f = graspable_map(
            d_r, m_r, gap_px, fw_px, ft_px, finger_off, min_ins, cfg.min_contact_fraction
        )
        # the closing pads sweep the gap: whatever else shows there above the tips would be
        # squeezed with (or stop) the pads, so it bounds the tips like the finger footprints
        swept = m_r if own is None else m_r | (cv2.warpAffine(own, M, (side, side), flags=flags) > 0)
        z_o = cv2.erode(np.where(swept, FREE_DEPTH_M, d_r).astype(np.float32),
                        np.ones((fw_px, gap_px), np.uint8), borderType=border,
                        borderValue=FREE_DEPTH_M)
        ok &= z_c + min_ins <= z_o
        z_f = np.minimum(z_f, z_o)
        if palm is not None:  # the palm is one more collision template, finger_length higher
            z_p = cv2.erode(d_r, np.ones(palm[:2], np.uint8), borderType=border,
                            borderValue=FREE_DEPTH_M) + palm[2]
            ok &= z_c + min_ins <= z_p
            z_f = np.minimum(z_f, z_p)
        g = ok.astype(np.float32)
        if sigma_px > 0.5:
            g = cv2.GaussianBlur(g, (0, 0), sigma_px, borderType=border)
        g = np.where(m_r & ok, g, -1.0)  # G is a graspable position on the region
        out.append({"theta": theta, "M": M, "g": g, "ok": ok, "m_r": m_r, "z_c": z_c, "z_f": z_f})
    return out


def _pick(maps: list[dict], ctx: dict) -> GraspPeak | None:
    """The highest peak over the angle maps (the first angle and the first pixel on ties)."""
    best, arg = None, None
    for e in maps:
        idx = int(np.argmax(e["g"]))
        val = float(e["g"].flat[idx])
        if val <= 0 or (best is not None and val <= best):
            continue
        best, arg = val, (e, idx)
    if arg is None:
        return None
    e, idx = arg
    side, wr, hr, c0, r0, fw_px, ins, ppm = (ctx[k] for k in ("side", "wr", "hr", "c0", "r0", "fw_px", "ins", "ppm"))
    yr, xr = divmod(idx, side)
    xc, x_mid = _centred(e["m_r"], e["ok"], yr, xr, fw_px)
    xr = int(round(xc))
    sx, sy = e["M"] @ np.array([xc, yr, 1.0])
    col = min(max(int(round(sx)), 0), wr - 1) + c0
    row = min(max(int(round(sy)), 0), hr - 1) + r0
    z_f, z_c = e["z_f"], e["z_c"]
    return GraspPeak(
        u=float(min(max(sx, 0.0), wr - 1.0)) + c0 + 0.5,
        v=float(min(max(sy, 0.0), hr - 1.0)) + r0 + 0.5,
        jaw_angle_rad=e["theta"],
        confidence=min(best, 1.0),
        tip_depth_m=min(float(z_f[yr, xr]), float(z_c[yr, xr]) + ins),
        px=(col, row),
        free_depth_m=float(z_f[yr, xr]),
        shift_m=(xc - x_mid) / ppm,
    )


def _suppress(maps: list[dict], ctx: dict, peak: GraspPeak, radius_px: float) -> None:
    """Take every position within ``radius_px`` (image pixels) of ``peak`` out of the maps."""
    side = ctx["side"]
    ys, xs = np.mgrid[0:side, 0:side].astype(np.float64)
    for e in maps:
        M = e["M"]
        u = M[0, 0] * xs + M[0, 1] * ys + M[0, 2] + ctx["c0"] + 0.5
        v = M[1, 0] * xs + M[1, 1] * ys + M[1, 2] + ctx["r0"] + 0.5
        e["g"] = np.where((u - peak.u) ** 2 + (v - peak.v) ** 2 < radius_px ** 2, -1.0, e["g"])
