"""Depth encodings and back-projection shared by every stage (paper eq. 1).

Camera frame is OpenCV's: x right, y down, z forward, metres. ``K`` is the 3x3
intrinsic matrix in continuous image coordinates where the image spans [0, W] x [0, H]
(an ideal centred 640x480 camera has cx = 320, cy = 240). Pixel (u, v) -- column u,
row v -- is the ray through its centre (u + 0.5, v + 0.5).
"""

from __future__ import annotations

import numpy as np

from funcbin.errors import UserError


def encode_u8(depth_m: np.ndarray, p_min_m: float, p_max_m: float) -> np.ndarray:
    """Paper eq. 1 inverted: depth (H, W) metres -> (H, W) uint8, 0 = no measurement.

    Valid depths map to 1..255 (clipped to the range), so 0 keeps eq. 1's meaning
    "no point from this pixel".
    """
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    v = np.rint((d - p_min_m) / (p_max_m - p_min_m) * 255.0)
    v = np.clip(v, 1, 255)
    return np.where(valid, v, 0).astype(np.uint8)


def decode_u8(img_u8: np.ndarray, p_min_m: float, p_max_m: float) -> np.ndarray:
    """Paper eq. 1: P_z = (P_max - P_min) / 255 * I_v + P_min; 0 -> 0 (no point)."""
    v = np.asarray(img_u8, dtype=np.float64)
    z = (p_max_m - p_min_m) / 255.0 * v + p_min_m
    return np.where(v > 0, z, 0.0)


def mm_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres (0 = missing) -> float32 metres (0 = missing)."""
    return np.asarray(depth_mm, dtype=np.float32) / 1000.0


def m_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """float metres (0/NaN/inf = missing) -> uint16 millimetres, rounded, 0 = missing."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    mm = np.clip(np.rint(np.where(valid, d, 0.0) * 1000.0), 0, 65535)
    return mm.astype(np.uint16)


def backproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth (H, W) metres -> (H, W, 3) points in the camera frame, metres.

    Eq. 1 with the real principal point (cx, cy) in place of the ideal c/2.
    Pixels with depth 0 give (0, 0, 0).
    """
    d = np.asarray(depth_m, dtype=np.float64)
    h, w = d.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = np.arange(w, dtype=np.float64)[None, :] + 0.5
    v = np.arange(h, dtype=np.float64)[:, None] + 0.5
    x = (u - cx) / fx * d
    y = (v - cy) / fy * d
    return np.stack([x, y, d], axis=-1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points, metres -> (N, 2) continuous image coordinates (u, v).

    The pixel holding a point is ``floor(u), floor(v)``.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    uv = p[:, :2] / p[:, 2:3]
    return np.stack([uv[:, 0] * K[0, 0] + K[0, 2], uv[:, 1] * K[1, 1] + K[1, 2]], axis=1)


def read_depth_png(path, fix: str) -> np.ndarray:
    """A one-channel uint16 millimetre depth PNG (the dataset's ``fNN.depth.png``) as
    (H, W) float32 metres, 0 = no measurement.

    A missing or unreadable file, or any other pixel type, is a UserError naming the file
    and ending with ``fix`` (what the user should do about it)."""
    import cv2

    mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mm is None:
        raise UserError(f"{path}: missing or not a readable PNG; {fix}")
    if mm.ndim != 2 or mm.dtype != np.uint16:
        raise UserError(f"{path}: expected a one-channel uint16 millimetre depth PNG, got {mm.dtype} "
                        f"with shape {mm.shape}; {fix}")
    return mm_to_m(mm)
