"""A (G, A) candidate while the estimator ranks it, and the ranking key.

The estimate JSON (CONTRACTS.md) holds ``Candidate.to_json()``: G and A, the pair score,
the grasp confidence, the indices of the two regions and the part. What only ranks a
candidate (the approach's lean, the gripper points on its path, a neighbour lying over the
part, an open ring) are typed fields here and never reach the JSON.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Candidate:
    G: dict  # the grasp's fields as written (estimator.grasp)
    A: dict  # the action point's fields as written (estimator.action.action_params)
    pair_score: float | None  # eq. 2; None for the baseline
    grasp_confidence: float
    grasping_index: int
    action_index: int
    part_id: int | None
    view_cos: float = 1.0  # cos of the approach to the viewing ray
    path_hits: int = 0  # gripper points inside matter (or outside the bin) on the approach path
    covered: float = 0.0  # share of the part's outline with a nearer surface just outside it
    open_ring: bool = False  # A on a hole whose ring is occluded across (open_ring_fallback)

    @classmethod
    def of(cls, G: dict, **fields) -> Candidate:
        """From the grasp dict of ``estimator.grasp`` with its private ``_view_cos`` and
        ``_path_hits``, which become fields."""
        G = dict(G)
        return cls(G=G, view_cos=float(G.pop("_view_cos")), path_hits=int(G.pop("_path_hits")), **fields)

    def to_json(self) -> dict:
        return {
            "G": dict(self.G),
            "A": self.A,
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
    score (both as written: equal printed scores tie), action index."""
    # the tilted gripper's 3D path through the observed surface or the bin: last of all
    blocked = c.path_hits > 0
    # Domae's footprint model holds for an approach along the view ray; one leaning more
    # than prefer_approach_tilt_deg sweeps fingers and palm beside the checked
    # footprint (into the neighbours such a part leans on): such grasps come last
    steep = bool(c.view_cos < np.cos(np.radians(cfg.prefer_approach_tilt_deg)))
    # pads closing on a bar far off across it hold it by its edges: it turns, flips or slips
    oblique = bool(abs(c.G.get("turn_rad", 0.0)) > np.radians(cfg.prefer_max_turn_deg))
    # a path cleared only by tilting the approach off the face normal (reorient_deg): after
    # the grasps that are clear along it
    tilted = bool(c.G.get("reorient_deg", 0.0))
    # a part with a neighbour lying over it: lifting it drags the neighbour or slips out
    covered = c.covered > cfg.max_covered_fraction
    return (blocked, c.open_ring, covered, tilted, oblique, steep, -round(float(c.grasp_confidence), 6),
            -round(float(c.pair_score or 0.0), 6), c.action_index)
