"""Ground-truth G and A from the part model and the true poses: the simulator's own check.

Method ``gt`` grasps the least occluded, highest flat rod at the middle of its bar with the
jaws across the bar and the approach against the bar's upward face, and puts the
assembly hole's true centre over the shaft. It checks no clutter around the fingers (the
estimator's Graspability does), so most of its failures are approach collisions.
"""

from __future__ import annotations

import numpy as np

from funcbin.assembly.trial import assembly_hole


def ground_truth_candidate(part, poses: dict[int, np.ndarray], maps: dict,
                           bin_spec: dict | None = None, min_visible: float = 0.9,
                           palm_reach_m: float = 0.065, max_tilt_deg: float = 30.0) -> dict | None:
    """A candidate in the estimate JSON's shape (world fields only), or None.

    ``maps``: ``instance`` (H, W) and ``silhouette_px`` {k: px} of the rendered frame.
    The rod: among parts tilted at most ``max_tilt_deg`` with ``instance`` px /
    silhouette px >= ``min_visible`` (else the most visible), preferring those whose palm clears the bin walls, the one whose
    bar centre is highest.
    """
    grasp = [r for r in part.regions if r.function == "grasping"]
    if not grasp or not poses:
        return None
    verts = np.asarray(part.mesh.vertices)[np.asarray(part.vertex_region) == grasp[0].id]
    if len(verts) == 0:
        return None
    c = 0.5 * (verts.min(axis=0) + verts.max(axis=0))  # bar centre, part frame
    half_t = 0.5 * float(np.ptp(np.asarray(part.mesh.vertices)[:, 2]))
    inst = np.asarray(maps["instance"])
    sil = maps.get("silhouette_px") or {}
    counts = np.bincount(inst.ravel(), minlength=max(poses) + 1)
    vis = {k: counts[k] / max(int(sil.get(k, counts[k])), 1) for k in poses if counts[k] > 0}
    if not vis:
        return None
    flat = {k for k in vis if abs(poses[k][2, 2]) >= np.cos(np.radians(max_tilt_deg))}
    pool = ([k for k, v in vis.items() if v >= min_visible and k in flat]
            or [max(vis, key=lambda j: (j in flat, vis[j]))])
    if bin_spec:  # keep the palm (``palm_reach_m`` either side along the jaw) off the walls
        hx, hy = (0.5 * float(v) for v in bin_spec["inner_size_m"])
        clear = []
        for j in pool:
            gc = poses[j][:3, :3] @ c + poses[j][:3, 3]
            ends = gc[:2] + np.outer([-palm_reach_m, palm_reach_m], poses[j][:2, 1])
            if np.all(np.abs(ends[:, 0]) < hx) and np.all(np.abs(ends[:, 1]) < hy):
                clear.append(j)
        pool = clear or pool
    k = max(pool, key=lambda j: (poses[j][:3, :3] @ c + poses[j][:3, 3])[2])
    T = poses[k]
    up = 1.0 if T[2, 2] >= 0 else -1.0  # the face whose normal points up
    g = T[:3, :3] @ (c + np.array([0.0, 0.0, up * half_t])) + T[:3, 3]
    _, hole = assembly_hole(part)
    a = T[:3, :3] @ hole.centre + T[:3, 3]
    return {
        "G": {"position_world": g.tolist(), "approach_world": (-up * T[:3, 2]).tolist(),
              "jaw_axis_world": T[:3, 1].tolist(), "opening_m": None},
        "A": {"position_world": a.tolist()},
        "part_id": int(k),
    }
