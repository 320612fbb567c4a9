"""Pose helpers shared by the trial: 4x4 matrices, pybullet (position, quaternion), frames.

Pure numpy. Quaternions are pybullet's (x, y, z, w). Metres and radians.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def unit(v) -> np.ndarray:
    """(3,) vector scaled to length 1; ValueError on a zero vector."""
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a direction: {v.tolist()}")
    return v / n


def pose_to_matrix(pos, quat) -> np.ndarray:
    """pybullet (position (3,), quaternion xyzw (4,)) -> (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quat, dtype=np.float64)).as_matrix()
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    return T


def matrix_to_pose(T) -> tuple[list[float], list[float]]:
    """(4, 4) transform -> (position list (3,), quaternion xyzw list (4,))."""
    T = np.asarray(T, dtype=np.float64)
    quat = Rotation.from_matrix(T[:3, :3]).as_quat()
    return T[:3, 3].tolist(), quat.tolist()


def transform_points(T, points) -> np.ndarray:
    """Apply (4, 4) ``T`` to (N, 3) or (3,) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


def gripper_frame(approach, jaw_axis) -> np.ndarray:
    """(3, 3) rotation whose columns are the gripper's x (jaw), y, z (approach) in world.

    ``approach`` is the direction the gripper moves towards the part; ``jaw_axis`` the
    direction the fingers close along. The jaw axis is made orthogonal to the approach;
    if it is (nearly) parallel, a horizontal axis is chosen.
    """
    z = unit(approach)
    x = np.asarray(jaw_axis, dtype=np.float64).reshape(3)
    x = x - np.dot(x, z) * z
    if np.linalg.norm(x) < 1e-6:
        ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = ref - np.dot(ref, z) * z
    x = unit(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def downward_frame(R_grip: np.ndarray) -> np.ndarray:
    """The gripper rotation with its approach turned straight down, keeping the jaw's heading.

    ``R_grip`` (3, 3) columns x (jaw), y, z (approach) -> the same with z = (0, 0, -1) and
    x the horizontal projection of the old jaw axis (or of the old y when the jaw is vertical).
    """
    x = np.array(R_grip[:, 0], dtype=np.float64)
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:
        x = np.array(R_grip[:, 1], dtype=np.float64)
        x[2] = 0.0
    return gripper_frame([0.0, 0.0, -1.0], x)


def angle_between(a, b, undirected: bool = False) -> float:
    """Angle in radians between two vectors; ``undirected`` treats a and -a alike."""
    c = float(np.dot(unit(a), unit(b)))
    if undirected:
        c = abs(c)
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def box_depth(K, T_world_cam, width: int, height: int, boxes) -> np.ndarray:
    """(height, width) float64 depth along the camera axis of the nearest of ``boxes``
    (``[(T_world_box (4, 4), half_extents (3,))]``, oriented boxes, metres) seen by a pinhole
    camera ``K`` (3, 3) at ``T_world_cam`` (4, 4, OpenCV: z forward); inf where none is hit."""
    K = np.asarray(K, dtype=np.float64)
    u = (np.arange(width, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), axis=-1).reshape(-1, 3)  # z = 1
    T_wc = np.asarray(T_world_cam, dtype=np.float64)
    out = np.full(len(rays), np.inf)
    for T_wb, half in boxes:
        T_bc = np.linalg.inv(np.asarray(T_wb, dtype=np.float64)) @ T_wc  # camera -> box
        o = T_bc[:3, 3]
        d = rays @ T_bc[:3, :3].T
        h = np.asarray(half, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1, t2 = (-h - o) * inv, (h - o) * inv
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (near <= far) & (near > 0)
        out[hit] = np.minimum(out[hit], near[hit])  # t along a z = 1 ray is the depth
    return out.reshape(height, width)
