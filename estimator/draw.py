"""Pictures like the paper's Fig. 7 / 8(d): G as a point with the jaw line, A as a
point, over the depth image (cv2)."""

from __future__ import annotations

import numpy as np

from funcbin.depth import project

RED, BLUE, GREY = (0, 0, 255), (255, 0, 0), (150, 150, 150)  # BGR


def depth_to_bgr(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 grey, near = bright, no measurement = black."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = d > 0
    out = np.zeros(d.shape, np.uint8)
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        g = 1.0 - (np.clip(d, lo, hi) - lo) / max(hi - lo, 1e-6)
        out[valid] = np.rint(40 + 200 * g[valid]).astype(np.uint8)
    return np.repeat(out[..., None], 3, axis=2)


def draw_estimate(depth_m: np.ndarray, K: np.ndarray, est: dict, max_others: int = 10) -> np.ndarray:
    """BGR uint8 picture of ``est`` (the estimate JSON) over ``depth_m``.

    The chosen candidate: G red with its jaw line (the opening, in pixels at G's
    depth), A blue, joined by a thin line; up to ``max_others`` other candidates in grey.
    """
    import cv2

    img = depth_to_bgr(depth_m)
    cands = est.get("candidates", [])

    def pt(p):
        u, v = project(np.asarray(p, dtype=np.float64)[None], K)[0]
        return int(round(u * 4)), int(round(v * 4))  # 2 fractional bits for cv2

    for rank, c in reversed(list(enumerate(cands[: max_others + 1]))):
        g, a = c["G"]["position_cam"], c["A"]["position_cam"]
        col_g, col_a, thick = (RED, BLUE, 2) if rank == 0 else (GREY, GREY, 1)
        half = 0.5 * c["G"]["opening_m"] * K[0, 0] / max(g[2], 1e-6)
        th = c["G"]["jaw_angle_rad"]
        gu, gv = pt(g)
        dx, dy = half * np.cos(th) * 4, half * np.sin(th) * 4
        p0 = (int(round(gu - dx)), int(round(gv - dy)))
        p1 = (int(round(gu + dx)), int(round(gv + dy)))
        cv2.line(img, p0, p1, col_g, thick, cv2.LINE_AA, shift=2)
        cv2.line(img, (gu, gv), pt(a), col_g if rank else (0, 200, 255), 1, cv2.LINE_AA, shift=2)
        cv2.circle(img, (gu, gv), 4 * (4 if rank == 0 else 2), col_g, -1, cv2.LINE_AA, shift=2)
        cv2.circle(img, pt(a), 4 * (4 if rank == 0 else 2), col_a, -1, cv2.LINE_AA, shift=2)
    return img
