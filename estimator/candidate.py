"""A (G, A) candidate while the estimator ranks it, and the ranking key.

``Grasp`` and ``Action`` hold G and A as computed (numpy vectors, full float precision);
the estimate JSON (CONTRACTS.md) holds ``Candidate.to_json()``, where they are rounded:
G and A, the pair score, the grasp confidence, the indices of the two regions and the
part. What only ranks a candidate (the approach's lean, the gripper points on its path, a
neighbour lying over the part, an open ring) are typed fields here and never reach the JSON.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from funcbin.estimator.geometry import rounded


def _vec(x) -> list[float] | None:
    return None if x is None else rounded(x)


@dataclass
class Grasp:
    """G (camera metres, radians): the tip centre, the jaw's image angle, the opening, how far
    the tips go past the top face, the turn the pads give an oblique bar, how far off the
    middle they close, the approach's tilt from the face normal (degrees), the gripper's
    Euler angles; with T_world_cam the world position, approach and jaw axis. ``view_cos``
    and ``path_hits`` only rank it (``rank_key``)."""

    position_cam: np.ndarray
    jaw_angle_rad: float
    opening_m: float
    insertion_m: float
    turn_rad: float
    shift_m: float
    reorient_deg: float
    angles_rad: np.ndarray
    position_world: np.ndarray | None = None
    approach_world: np.ndarray | None = None
    jaw_axis_world: np.ndarray | None = None
    view_cos: float = 1.0  # cos of the approach to the viewing ray
    path_hits: int = 0  # gripper points inside matter (or outside the bin) on the approach path

    def to_json(self) -> dict:
        return {
            "position_cam": _vec(self.position_cam),
            "jaw_angle_rad": round(float(self.jaw_angle_rad), 6),
            "opening_m": round(float(self.opening_m), 6),
            "position_world": _vec(self.position_world),
            "approach_world": _vec(self.approach_world),
            "jaw_axis_world": _vec(self.jaw_axis_world),
            "insertion_m": round(float(self.insertion_m), 6),
            "turn_rad": round(float(self.turn_rad), 6),
            "shift_m": round(float(self.shift_m), 6),
            "reorient_deg": round(float(self.reorient_deg), 3),
            "angles_rad": _vec(self.angles_rad),
        }


@dataclass
class Action:
    """A (metres): the action point in the camera frame, and the world frame with T_world_cam;
    for a peg (a bolt's shank) ``axis_*``, the unit direction out of its tip, else None."""

    position_cam: np.ndarray
    position_world: np.ndarray | None = None
    axis_cam: np.ndarray | None = None
    axis_world: np.ndarray | None = None

    @classmethod
    def at(cls, point, T_world_cam=None, axis=None) -> Action:
        p = np.asarray(point, dtype=np.float64)
        a = None if axis is None else np.asarray(axis, dtype=np.float64)
        if T_world_cam is None:
            return cls(p, axis_cam=a)
        T = np.asarray(T_world_cam, dtype=np.float64)
        return cls(p, T[:3, :3] @ p + T[:3, 3], a, None if a is None else T[:3, :3] @ a)

    def to_json(self) -> dict:
        out = {"position_cam": _vec(self.position_cam), "position_world": _vec(self.position_world)}
        if self.axis_cam is not None:
            out.update(axis_cam=_vec(self.axis_cam), axis_world=_vec(self.axis_world))
        return out


@dataclass
class Candidate:
    G: Grasp
    A: Action
    pair_score: float | None  # eq. 2; None for the baseline
    grasp_confidence: float
    grasping_index: int
    action_index: int
    part_id: int | None
    covered: float = 0.0  # share of the part's outline with a nearer surface just outside it
    open_ring: bool = False  # A on a hole whose ring is occluded across (open_ring_fallback)

    def to_json(self) -> dict:
        return {
            "G": self.G.to_json(),
            "A": self.A.to_json(),
            "pair_score": None if self.pair_score is None else round(float(self.pair_score), 6),
            "grasp_confidence": round(float(self.grasp_confidence), 6),
            "grasping_index": self.grasping_index,
            "action_index": self.action_index,
            "part_id": self.part_id,
        }


def rank_key(c: Candidate, cfg) -> tuple:
    """Sort key of a candidate (smaller first): clear paths first, among them A on a closed
    ring before an open one (``open_ring_fallback``), then parts nothing lies over
    (``max_covered_fraction``), then paths along the face normal before ones tilted about the
    jaw axis (``reorient_deg``), then squaring turns within ``prefer_max_turn_deg``, then
    approaches within ``prefer_approach_tilt_deg`` of the view, then grasp confidence, pair
    score, action index; every value as the JSON writes it (equal printed scores tie)."""
    # the tilted gripper's 3D path through the observed surface or the bin: last of all
    blocked = c.G.path_hits > 0
    # Domae's footprint model holds for an approach along the view ray; one leaning more
    # than prefer_approach_tilt_deg sweeps fingers and palm beside the checked
    # footprint (into the neighbours such a part leans on): such grasps come last
    steep = bool(c.G.view_cos < np.cos(np.radians(cfg.prefer_approach_tilt_deg)))
    # pads closing on a bar far off across it hold it by its edges: it turns, flips or slips
    oblique = bool(abs(round(float(c.G.turn_rad), 6)) > np.radians(cfg.prefer_max_turn_deg))
    # a path cleared only by tilting the approach off the face normal (reorient_deg): after
    # the grasps that are clear along it
    tilted = bool(round(float(c.G.reorient_deg), 3))
    # a part with a neighbour lying over it: lifting it drags the neighbour or slips out
    covered = c.covered > cfg.max_covered_fraction
    return (blocked, c.open_ring, covered, tilted, oblique, steep, -round(float(c.grasp_confidence), 6),
            -round(float(c.pair_score or 0.0), 6), c.action_index)
