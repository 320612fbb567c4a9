"""Piles the trials make themselves (no dataset given): drop, settle, render, as datagen does.

Uses datagen's physics (``Sim``: the same contact parameters and collision hulls as a
dataset) and its Embree label renderer, so the oracle masks are exact.
"""

from __future__ import annotations

import logging

import numpy as np

from funcbin.assembly.config import CameraConfig, PileConfig

log = logging.getLogger(__name__)


def settle_pile(part, collision_obj: str, cfg: PileConfig, rng: np.random.Generator,
                sim=None) -> dict[int, np.ndarray]:
    """Drop ``parts_min..parts_max`` parts into the bin and settle them.

    Returns {part id k >= 1: (4, 4) T_world_part} of the parts that came to rest inside
    the bin. ``rng`` decides the count, positions and orientations.
    """
    from funcbin.datagen.physics import Sim, SimParams, mass_properties
    from funcbin.datagen.scene import bin_boxes, in_bin, pose_matrix, random_rotation

    own = sim is None
    sim = sim or Sim(SimParams())
    try:
        sim.reset()
        sim.add_boxes(bin_boxes(cfg.inner_size_m, cfg.wall_height_m, cfg.wall_thickness_m))
        # mass only: the body frame stays the part frame (parts are centred on their COM)
        props = {"mass_kg": mass_properties(part, cfg.density_kg_m3)["mass_kg"]}
        n = int(rng.integers(cfg.parts_min, cfg.parts_max + 1))
        hx = cfg.inner_size_m[0] / 2 - cfg.margin_m
        hy = cfg.inner_size_m[1] / 2 - cfg.margin_m
        bodies = {}
        for k in range(1, n + 1):
            pos = [rng.uniform(-hx, hx), rng.uniform(-hy, hy),
                   cfg.drop_height_m + (k - 1) * cfg.drop_spacing_m]
            bodies[k] = sim.add_part(collision_obj, props, pose_matrix(pos, random_rotation(rng)))
        steps, settled = sim.settle(bodies.values(), max_steps=cfg.max_settle_steps)
        if not settled:
            log.debug("pile did not come to rest in %d steps; using it as it is", steps)
        poses = {k: sim.pose(b) for k, b in bodies.items()}
        return {k: T for k, T in poses.items()
                if in_bin(T[:3, 3], cfg.inner_size_m, cfg.wall_height_m, margin_m=0.01)}
    finally:
        if own:
            sim.close()


def camera(cfg: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), T_world_cam (4, 4)) of a camera straight above the bin centre."""
    from funcbin.datagen.scene import look_at

    K = np.array([[cfg.fx_px, 0.0, cfg.width / 2], [0.0, cfg.fx_px, cfg.height / 2], [0, 0, 1.0]])
    return K, look_at([0.0, 0.0, cfg.height_m], [0.0, 0.0, 0.0])


def render(renderer, poses: dict[int, np.ndarray], cfg: CameraConfig, sensor=None,
           rng: np.random.Generator | None = None) -> dict:
    """Depth and label maps of ``poses`` (``datagen.render.Renderer``), plus ``K``, ``T_world_cam``.

    With ``sensor`` (``datagen.sensor.SensorConfig``) and ``rng``, ``depth_m`` is what the
    cell's camera gives: the sensor model (when enabled), then whole millimetres, as a
    16-bit depth camera and the dataset's PNGs store it. The label maps stay exact."""
    K, T = camera(cfg)
    maps = renderer.render(poses, K, T, cfg.width, cfg.height)
    maps["K"], maps["T_world_cam"] = K, T
    if sensor is not None:
        from funcbin.datagen import sensor as sensor_model

        d = sensor_model.apply(maps["depth_m"], maps["normal_cam"], sensor, rng, K)
        maps["depth_m"] = (np.rint(d * 1000.0) / 1000.0).astype(np.float32)
    return maps
