"""Analytic depth images of flat connecting rods, for tests and the benchmark.

A camera looks straight down at a floor; each rod lies flat (its faces parallel to
the image plane): a bar (rectangle) between a big and a small ring (annuli), every
depth computed by exact ray casting (top face, bore wall, floor). Returns depth,
per-pixel labels and the masks ``estimator.estimate`` takes, with the known answers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from funcbin.labels.taxonomy import categories


@dataclass
class FlatRod:
    """A rod lying flat, top face at camera depth ``z_top_m``; in-plane coordinates are
    the camera's x, y on that plane (metres). Big end at ``centre_xy``, small end at
    ``centre_xy + length_m * (cos yaw, sin yaw)``."""

    centre_xy: tuple[float, float]
    yaw_rad: float
    z_top_m: float
    length_m: float = 0.12  # big-end centre to small-end centre
    thickness_m: float = 0.015
    bar_width_m: float = 0.03
    big_outer_m: float = 0.04  # radii
    big_inner_m: float = 0.03
    small_outer_m: float = 0.03
    small_inner_m: float = 0.02

    @property
    def big_centre(self) -> np.ndarray:
        return np.array([*self.centre_xy, self.z_top_m])

    @property
    def small_centre(self) -> np.ndarray:
        d = np.array([np.cos(self.yaw_rad), np.sin(self.yaw_rad)])
        return np.array([*(np.asarray(self.centre_xy) + self.length_m * d), self.z_top_m])

    @property
    def axis(self) -> np.ndarray:
        return np.array([np.cos(self.yaw_rad), np.sin(self.yaw_rad), 0.0])


def camera_K(fx: float = 615.0, width: int = 640, height: int = 480) -> np.ndarray:
    return np.array([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])


# per-pixel label codes of render_rods()
BAR, BIG_RING, SMALL_RING, BIG_HOLE, SMALL_HOLE = 1, 2, 3, 4, 5


def _render_one(rod: FlatRod, rx: np.ndarray, ry: np.ndarray):
    """Depth (H, W) (inf = missed) and label codes of one rod for rays (rx, ry, 1)."""
    z_t, z_b = rod.z_top_m, rod.z_top_m + rod.thickness_m
    X, Y = rx * z_t, ry * z_t  # where the rays meet the top face
    depth = np.full(rx.shape, np.inf)
    lab = np.zeros(rx.shape, np.uint8)
    rings = (
        (rod.big_centre, rod.big_outer_m, rod.big_inner_m, BIG_RING, BIG_HOLE),
        (rod.small_centre, rod.small_outer_m, rod.small_inner_m, SMALL_RING, SMALL_HOLE),
    )
    in_any_disc = np.zeros(rx.shape, bool)
    for c, ro, ri, ring_code, hole_code in rings:
        r2 = (X - c[0]) ** 2 + (Y - c[1]) ** 2
        in_disc = r2 <= ro**2
        in_any_disc |= in_disc
        top = in_disc & (r2 > ri**2)
        depth[top], lab[top] = z_t, ring_code
        inside = in_disc & ~top
        # through the top circle: the bore wall (exit of the vertical cylinder) or below
        a = rx**2 + ry**2
        b = -2 * (rx * c[0] + ry * c[1])
        cc = c[0] ** 2 + c[1] ** 2 - ri**2
        s_exit = (-b + np.sqrt(np.maximum(b * b - 4 * a * cc, 0))) / (2 * np.maximum(a, 1e-12))
        wall = inside & (s_exit < z_b)
        depth[wall], lab[wall] = s_exit[wall], ring_code
        lab[inside & ~wall] = hole_code
    d = rod.axis[:2]
    q = np.stack([X - rod.centre_xy[0], Y - rod.centre_xy[1]], axis=-1)
    along, across = q @ d, q @ np.array([-d[1], d[0]])
    bar = (along >= 0) & (along <= rod.length_m) & (np.abs(across) <= rod.bar_width_m / 2)
    bar &= ~in_any_disc
    depth[bar], lab[bar] = z_t, BAR
    return depth, lab


def render_rods(rods: list[FlatRod], K: np.ndarray, shape=(480, 640), floor_m: float = 0.8):
    """Render ``rods`` over a floor at depth ``floor_m``.

    Returns ``depth_m`` (H, W) float32, ``instance`` (H, W) int (k = rods[k-1], 0
    floor), ``label`` (H, W) uint8 codes (BAR, BIG_RING, SMALL_RING of the
    surface seen), ``hole_of`` (H, W) int (k when the pixel looks through a hole of
    rod k) and ``hole_class`` (H, W) uint8 (BIG_HOLE or SMALL_HOLE there).
    """
    h, w = shape
    u = np.arange(w)[None, :] + 0.5
    v = np.arange(h)[:, None] + 0.5
    rx = np.broadcast_to((u - K[0, 2]) / K[0, 0], shape)
    ry = np.broadcast_to((v - K[1, 2]) / K[1, 1], shape)
    depth = np.full(shape, floor_m)
    instance = np.zeros(shape, np.int32)
    label = np.zeros(shape, np.uint8)
    hole_of = np.zeros(shape, np.int32)
    hole_class = np.zeros(shape, np.uint8)
    holes = []
    for k, rod in enumerate(rods, start=1):
        d, lab = _render_one(rod, rx, ry)
        hit = np.isfinite(d) & (d < depth)
        depth[hit], instance[hit], label[hit] = d[hit], k, lab[hit]
        holes.append((k, rod.z_top_m, lab))
    for k, z_top, lab in holes:
        # looking through the hole: nothing nearer than the hole's top face
        through = (lab >= BIG_HOLE) & (depth > z_top)
        hole_of[through], hole_class[through] = k, lab[through]
    return depth.astype(np.float32), instance, label, hole_of, hole_class


def rod_masks(rods, instance, label, hole_of, hole_class, with_holes: bool = True):
    """The function masks (estimator input format) and object masks of rendered rods."""
    cats = {c["name"]: c for c in categories("connecting_rod")}

    def entry(name, mask, k):
        c = cats[name]
        return {
            "category": name,
            "function": c["function"],
            "region_class": c["region_class"],
            "mask": mask,
            "score": 1.0,
            "part_id": k,
        }

    masks, objects = [], []
    for k in range(1, len(rods) + 1):
        mine = instance == k
        for name, code in (
            ("grasping", BAR),
            ("action_assist_big_end", BIG_RING),
            ("action_assist_small_end", SMALL_RING),
        ):
            m = mine & (label == code)
            if m.any():
                masks.append(entry(name, m, k))
        if with_holes:
            for name, code in (("action_big_end", BIG_HOLE), ("action_small_end", SMALL_HOLE)):
                m = (hole_of == k) & (hole_class == code)
                if m.any():
                    masks.append(entry(name, m, k))
        if mine.any():
            objects.append({"mask": mine, "score": 1.0, "part_id": k})
    return masks, objects


def add_block(depth_m, instance, K, centre_xy, size_xy, z_top_m, yaw_rad: float = 0.0):
    """Draw a flat block's top face (clutter: another part's side, a bin wall) in place.

    ``depth_m``/``instance`` (H, W) as from ``render_rods``; the block is nearer than
    whatever it covers only where its top is nearer. Its pixels get instance 0.
    """
    h, w = depth_m.shape
    u = np.arange(w)[None, :] + 0.5
    v = np.arange(h)[:, None] + 0.5
    X = (u - K[0, 2]) / K[0, 0] * z_top_m
    Y = (v - K[1, 2]) / K[1, 1] * z_top_m
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    dx, dy = X - centre_xy[0], Y - centre_xy[1]
    inside = (np.abs(dx * c + dy * s) <= size_xy[0] / 2) & (np.abs(-dx * s + dy * c) <= size_xy[1] / 2)
    inside &= depth_m > z_top_m
    depth_m[inside] = z_top_m
    instance[inside] = 0
    return inside
