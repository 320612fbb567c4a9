"""A structured-light depth sensor model applied to exact rendered depth.

Effects, in this order (each off at its neutral value):

1. noise: Gaussian along the camera axis with sigma_m = noise_a_m + noise_b_per_m * z^2
   (structured light: the depth error grows with the square of the distance);
2. quantisation to ``quant_step_m`` (the sensor's depth step);
3. missing pixels at grazing angles: the angle between the surface normal and the
   view ray above ``grazing_deg``;
4. missing pixels along depth edges: wherever the depth jumps by more than
   ``edge_jump_m`` between neighbours, a band ``edge_width_px`` wide goes missing
   (the projector's pattern is lost at occluding boundaries).

Missing is 0, as in the depth PNGs. ``apply`` is pure: it never changes its inputs,
and with ``enabled: false`` it returns the ground truth unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SensorConfig:
    """``sensor:`` keys of a dataset config (metres, degrees, pixels)."""

    enabled: bool = False
    noise_a_m: float = 0.0005
    noise_b_per_m: float = 0.0015
    quant_step_m: float = 0.001
    grazing_deg: float = 80.0
    edge_jump_m: float = 0.01
    edge_width_px: int = 2

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ValueError("sensor.enabled: must be true or false")
        for key in ("noise_a_m", "noise_b_per_m", "quant_step_m"):
            v = getattr(self, key)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"sensor.{key}: must be a number >= 0, got {v!r}")
        if self.noise_a_m > 0.05 or self.noise_b_per_m > 0.1:
            raise ValueError("sensor.noise_a_m/noise_b_per_m: noise this large (> 5 cm) is not a depth sensor; use metres")
        if self.quant_step_m > 0.05:
            raise ValueError(f"sensor.quant_step_m: {self.quant_step_m} m is too coarse; use metres (e.g. 0.001)")
        if not (0 < self.grazing_deg <= 90):
            raise ValueError(f"sensor.grazing_deg: must be in (0, 90] degrees (90 = off), got {self.grazing_deg!r}")
        if not (np.isfinite(self.edge_jump_m) and self.edge_jump_m > 0):
            raise ValueError(f"sensor.edge_jump_m: must be > 0 metres, got {self.edge_jump_m!r}")
        if isinstance(self.edge_width_px, bool) or not isinstance(self.edge_width_px, int) or not 0 <= self.edge_width_px <= 20:
            raise ValueError(f"sensor.edge_width_px: must be an integer 0..20 (0 = off), got {self.edge_width_px!r}")


def noise_sigma_m(depth_m: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """(H, W) per-pixel noise standard deviation in metres at depth ``depth_m``."""
    z = np.asarray(depth_m, dtype=np.float64)
    return cfg.noise_a_m + cfg.noise_b_per_m * z * z


def grazing_mask(normal_cam: np.ndarray, K: np.ndarray | None, grazing_deg: float) -> np.ndarray:
    """(H, W) bool: surface seen at more than ``grazing_deg`` from its normal.

    normal_cam : (H, W, 3) unit normals in the camera frame (0 where nothing was hit,
        which never counts as grazing)
    K : (3, 3) intrinsics for the exact per-pixel view rays; None uses the optical axis.
    """
    n = np.asarray(normal_cam, dtype=np.float32)
    h, w = n.shape[:2]
    if K is None:
        x = np.zeros(w, np.float32)
        y = np.zeros(h, np.float32)
    else:
        K = np.asarray(K, dtype=np.float64)
        x = ((np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]).astype(np.float32)
        y = ((np.arange(h) + 0.5 - K[1, 2]) / K[1, 1]).astype(np.float32)
    # |n . d| / |d| with d = (x_u, y_v, 1), all separable in u and v
    dot = n[..., 0] * x[None, :] + n[..., 1] * y[:, None] + n[..., 2]
    inv_len = 1.0 / np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0)
    cos = np.abs(dot) * inv_len
    has_normal = (n[..., 2] != 0) | (n[..., 0] != 0) | (n[..., 1] != 0)
    return has_normal & (cos < np.float32(np.cos(np.deg2rad(grazing_deg))))


def edge_mask(depth_m: np.ndarray, jump_m: float, width_px: int) -> np.ndarray:
    """(H, W) bool: valid pixels within ``width_px`` of a depth jump larger than ``jump_m``.

    A pixel is on a jump when the depth range of its 3x3 neighbourhood exceeds
    ``jump_m`` (so both sides of the jump, one pixel each); missing pixels (0) count as
    far away, so the border of missing data is a jump too. That set is dilated
    (OpenCV morphology) to ``width_px`` pixels on each side.
    """
    import cv2

    gt = np.asarray(depth_m, dtype=np.float32)
    if width_px <= 0:
        return np.zeros(gt.shape, dtype=bool)
    valid = gt > 0
    far = np.float32(float(gt.max(initial=0.0)) + 2.0 * jump_m + 1.0)
    d = np.where(valid, gt, far).astype(np.float32)
    k3 = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(d, k3) - cv2.erode(d, k3)) > jump_m
    if width_px > 1:
        kw = np.ones((2 * width_px - 1, 2 * width_px - 1), np.uint8)
        jump = cv2.dilate(jump.astype(np.uint8), kw).astype(bool)
    return jump & valid


def apply(
    depth_m: np.ndarray,
    normal_cam: np.ndarray,
    cfg: SensorConfig,
    rng: np.random.Generator,
    K: np.ndarray | None = None,
) -> np.ndarray:
    """Sensor-model depth (H, W) float32 metres, 0 = missing, from exact ``depth_m``.

    depth_m : (H, W) metres, 0 = no hit; normal_cam : (H, W, 3) unit camera-frame normals;
    rng : the scene's generator (the only randomness); K : intrinsics for exact view rays
    at grazing angles (None: the optical axis stands in for every ray).
    Off (``cfg.enabled`` false): returns ``depth_m`` unchanged (a float32 copy).
    """
    gt = np.asarray(depth_m, dtype=np.float32)
    if not cfg.enabled:
        return gt.copy()
    valid = gt > 0
    sigma = np.float32(cfg.noise_a_m) + np.float32(cfg.noise_b_per_m) * gt * gt
    noise = rng.standard_normal(gt.shape, dtype=np.float32) * sigma
    out = np.where(valid, gt + noise, np.float32(0.0))
    if cfg.quant_step_m > 0:
        step = np.float64(cfg.quant_step_m)
        out = (np.rint(out / step) * step).astype(np.float32)
    missing = ~valid | (out <= 0)
    if cfg.grazing_deg < 90:
        missing |= grazing_mask(normal_cam, K, cfg.grazing_deg)
    missing |= edge_mask(gt, cfg.edge_jump_m, cfg.edge_width_px)
    return np.where(missing, 0.0, out).astype(np.float32)
