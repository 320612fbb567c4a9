"""Bin geometry and scene sampling: pure functions on numpy arrays, metres.

World frame (CONTRACTS.md): z up, bin floor top surface at z = 0, bin centred on the
origin. The bin is a set of axis-aligned boxes, each ``(centre (3,), half_extents (3,))``,
shared by physics (static box bodies) and the renderer (ray-cast boxes).
"""

from __future__ import annotations

import numpy as np

Box = tuple[np.ndarray, np.ndarray]


def bin_boxes(
    inner_size_m: tuple[float, float],
    wall_height_m: float,
    wall_thickness_m: float = 0.05,
    floor_thickness_m: float = 0.05,
) -> list[Box]:
    """Boxes of an open bin: floor first, then the walls at -x, +x, -y, +y.

    inner_size_m : (x, y) inner floor size
    wall_height_m : wall height above the floor top (z = 0)
    wall_thickness_m, floor_thickness_m : thick enough that parts do not tunnel at
        240 Hz (5 cm measured safe; 1 cm tunnels).

    Returns a list of ``(centre (3,), half_extents (3,))`` float64 arrays. The floor spans
    the walls' outer footprint; the x walls span the full outer y extent and the y walls
    fit between them, so the boxes touch but do not overlap.
    """
    x, y = (float(v) for v in inner_size_m)
    h, t, f = float(wall_height_m), float(wall_thickness_m), float(floor_thickness_m)
    if min(x, y, h, t, f) <= 0:
        raise ValueError("bin sizes must be positive")
    hx, hy = x / 2, y / 2
    boxes = [
        (np.array([0.0, 0.0, -f / 2]), np.array([hx + t, hy + t, f / 2])),
        (np.array([-(hx + t / 2), 0.0, h / 2]), np.array([t / 2, hy + t, h / 2])),
        (np.array([hx + t / 2, 0.0, h / 2]), np.array([t / 2, hy + t, h / 2])),
        (np.array([0.0, -(hy + t / 2), h / 2]), np.array([hx, t / 2, h / 2])),
        (np.array([0.0, hy + t / 2, h / 2]), np.array([hx, t / 2, h / 2])),
    ]
    return boxes


def inner_floor_corners(inner_size_m: tuple[float, float]) -> np.ndarray:
    """(4, 3) world points: the corners of the bin's inner floor (z = 0)."""
    hx, hy = inner_size_m[0] / 2, inner_size_m[1] / 2
    return np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])


def in_bin(position_m: np.ndarray, inner_size_m: tuple[float, float], wall_height_m: float,
           margin_m: float = 0.0) -> bool:
    """True when a point lies inside the bin's inner volume (up to the wall top + margin)."""
    p = np.asarray(position_m, dtype=np.float64)
    hx, hy = inner_size_m[0] / 2 + margin_m, inner_size_m[1] / 2 + margin_m
    return bool(abs(p[0]) <= hx and abs(p[1]) <= hy and -margin_m <= p[2] <= wall_height_m + margin_m)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed rotation (3, 3) from a unit quaternion (Shoemake)."""
    u1, u2, u3 = rng.random(3)
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    q = np.array([a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2),
                  b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)])  # x, y, z, w
    return quat_to_matrix(q)


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> rotation matrix (3, 3)."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (x, y, z, w), w >= 0."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    # Shepperd's method: divide by the largest of the four candidates (stable)
    cands = (tr, m[0, 0], m[1, 1], m[2, 2])
    i = int(np.argmax(cands))
    if i == 0:
        s = np.sqrt(1.0 + tr) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4])
    elif i == 1:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif i == 2:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def pose_matrix(position_m, R) -> np.ndarray:
    """(3,) position and (3, 3) rotation -> 4x4 homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position_m
    return T


def look_at(eye_m: np.ndarray, target_m: np.ndarray, up_hint=(0.0, 1.0, 0.0)) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera at ``eye`` looking at ``target``.

    Camera z points at the target; camera y (image down) is the hint projected out of z,
    negated, so with the default hint image "up" is world +y.
    """
    eye = np.asarray(eye_m, dtype=np.float64)
    z = np.asarray(target_m, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up_hint, dtype=np.float64)
    y = -(up - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-9:  # looking along the hint: pick another one
        up = np.array([1.0, 0.0, 0.0])
        y = -(up - np.dot(up, z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T
