"""Estimator configuration: YAML (configs/estimator/*.yaml) -> dataclasses.

Every length is in metres, every angle in radians. Defaults follow the paper
(w1 = 1.0, w2 = 5.0, w3 = 0 or 1; Robotiq 2F-85 gripper).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from funcbin.config import from_dict, load_yaml

METHODS = ("function", "baseline")
ACTION_POINTS = ("circle_fit", "centroid")
APPROACHES = ("face", "view")


@dataclass
class Weights:
    """Eq. 2 weights: w1 normals, w2 nearest-point distance (metres), w3 object_recog."""

    w1: float = 1.0
    w2: float = 5.0
    w3: float = 0.0


@dataclass
class Gripper:
    """Parallel-jaw gripper, default a Robotiq 2F-85 (85 mm stroke).

    ``opening_m``: distance between the finger pads fully open; ``finger_width_m``:
    pad extent across the closing direction; ``finger_thickness_m``: finger extent
    along the closing direction; ``insertion_depth_m``: how far the finger tips may
    go below the top of what they grasp; ``min_insertion_m``: least overlap between
    the pads and the grasped surface.
    """

    opening_m: float = 0.085
    finger_width_m: float = 0.022
    finger_thickness_m: float = 0.010
    insertion_depth_m: float = 0.020
    min_insertion_m: float = 0.004
    # G's insertion_m keeps the tips this far above the highest surface under the fingers
    tip_clearance_m: float = 0.002
    # the palm above the fingers: Graspability checks its footprint too (0 = no palm check)
    finger_length_m: float = 0.040
    palm_width_m: float = 0.12  # along the closing direction
    palm_depth_m: float = 0.06  # across it
    palm_height_m: float = 0.08  # along the approach (the 3D path check samples its top)

    def __post_init__(self):
        for name in ("opening_m", "finger_width_m", "finger_thickness_m", "insertion_depth_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"gripper.{name}: must be > 0")
        if not 0 < self.min_insertion_m <= self.insertion_depth_m:
            raise ValueError("gripper.min_insertion_m: must be in (0, insertion_depth_m]")
        for name in ("tip_clearance_m", "finger_length_m", "palm_width_m", "palm_depth_m",
                     "palm_height_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"gripper.{name}: must be >= 0")


@dataclass
class Graspability:
    """Domae et al. 2014 on the grasping region (see estimator.graspability).

    ``orientations`` jaw angles over [0, pi); ``sigma_m`` Gaussian smoothing on the
    surface (metres); ``opening_px`` the opening's size in pixels the map is computed
    at (the region of interest is scaled down to it; 0 = full resolution);
    ``median_px`` median filter against depth speckle (1 = off);
    ``min_contact_fraction`` share of the gap the region must cover;
    ``across_long_axis``: close the jaws across the region's principal (long) axis in
    the plane of its top face (a parallel gripper squares a bar it closes on
    obliquely, turning the part in the grip), the map computed at that angle only and
    the ``orientations`` searched only when it collides everywhere; regions whose
    in-plane variance ratio is below ``min_elongation`` have no long axis and get the
    search; ``toward_action``: the line from the region to the action point it pairs
    with is the long axis where the region has none (a lug's face) or its own runs more
    across that line than along it (a bolt's head; grasp.part_axis); ``border``: what
    lies outside the image where the fingers would reach (``blocked``: a wall, no grasp
    reaches out of the picture; ``free``: nothing).
    """

    orientations: int = 8
    sigma_m: float = 0.008
    opening_px: float = 40.0
    median_px: int = 3
    min_contact_fraction: float = 0.1
    across_long_axis: bool = True
    min_elongation: float = 2.0
    toward_action: bool = True
    border: str = "blocked"  # outside the image: blocked (no finger goes there) | free

    def __post_init__(self):
        if self.border not in ("blocked", "free"):
            raise ValueError(f"graspability.border: {self.border!r}; choose blocked or free")
        if self.min_elongation < 1:
            raise ValueError("graspability.min_elongation: must be >= 1 (a variance ratio)")
        if self.orientations < 1:
            raise ValueError("graspability.orientations: must be >= 1")
        if self.sigma_m < 0:
            raise ValueError("graspability.sigma_m: must be >= 0")
        if self.opening_px < 0:
            raise ValueError("graspability.opening_px: must be >= 0 (0 = full resolution)")
        if self.median_px not in (1, 3, 5):
            raise ValueError("graspability.median_px: must be 1, 3 or 5")
        if not 0 < self.min_contact_fraction <= 1:
            raise ValueError("graspability.min_contact_fraction: must be in (0, 1]")


@dataclass
class DepthU8:
    """Paper eq. 1 range for depth given as 8-bit images (uint8 input)."""

    p_min_m: float = 0.5
    p_max_m: float = 1.5

    def __post_init__(self):
        if not self.p_max_m > self.p_min_m:
            raise ValueError("depth_u8.p_max_m: must be > p_min_m")


@dataclass
class EstimatorConfig:
    method: str = "function"
    # region classes whose action regions are assembled ([]: every class); null: the
    # assembly_class of the masks' family file (a rod: big_end; a family naming none: every class)
    action_classes: list[str] | None = None
    action_point: str = "circle_fit"
    weights: Weights = field(default_factory=Weights)
    gripper: Gripper = field(default_factory=Gripper)
    graspability: Graspability = field(default_factory=Graspability)
    depth_u8: DepthU8 = field(default_factory=DepthU8)
    mask_threshold: float | None = None  # model mask probability -> bool; None: the model's own (model.json)
    # model detections below this are dropped: 0.8 was chosen on the val split of the joint
    # model (0.5: 78.8 % of frames G and A on one part, 0.8: 88.6 %; docs/experiments/2026-12-18-joint-8-epochs.md)
    min_score: float = 0.8
    min_region_px: int = 30  # regions (and holes) smaller than this are ignored
    plane_inlier_m: float = 0.003  # ring top-surface inliers for the circle fit
    # top-face inliers of the RANSAC plane giving G's approach (and the long axis)
    approach_inlier_m: float = 0.002
    # G's approach: ``face`` along the grasped face's normal (a bar lying tilted is
    # gripped square to its sides); ``view`` along the camera's optical axis (an overhead
    # camera's down: a round head has no face, its fitted patch leans and one pad with it)
    approach: str = "face"
    same_object_fraction: float = 0.5  # object_recog: share of a region inside the object mask
    # a grasping region whose nearest point (3D) is farther than this from a hole's ring
    # (action_assist) is not that ring's part: a bar lying over a neighbour's ring touches it
    # in the image only, a rod thickness above it. No pair there; null = eq. 2 alone
    max_pair_gap_m: float | None = 0.002
    # a grasping mask is cut where the depth steps by more than this between neighbouring
    # pixels (a model's bar mask over two crossing bars: one lies a bar thickness over the
    # other), each surface its own grasping region; null: masks are taken whole
    grasp_split_step_m: float | None = None
    # action regions seen more obliquely than this (normal vs viewing ray) are left out:
    # their planes and hole centres are unreliable (the paper's most common failure)
    max_tilt_deg: float = 60.0
    # hole masks (class of a ring) become action regions where no ring encloses a hole
    action_from_masks: bool = False
    # ... and without action_from_masks, such holes (a ring occluded across: a neighbour on
    # it) still give candidates, chosen after every candidate on a closed ring; false: none
    open_ring_fallback: bool = True
    # grasps whose approach leans more than this from the viewing ray are chosen last
    # (Graspability checks the footprint along the view; 90 = the paper's rule alone)
    prefer_approach_tilt_deg: float = 25.0
    # grasps whose pads must turn the bar more than this to square it (an oblique fallback
    # jaw: G.turn_rad) are chosen after the others: they close on its edges; 90 = off
    prefer_max_turn_deg: float = 25.0
    # ... and more than this are no candidate at all: a round head (a bolt's) rolls between
    # pads that close on it obliquely instead of squaring as a bar does; 90 = keep all
    max_turn_deg: float = 90.0
    # 3D check of the open gripper's approach path (pads, palm underside, from the
    # pre-grasp pose pre_grasp_m back): candidates with points inside matter come last
    path_check: bool = True
    path_margin_m: float = 0.004  # a point this far behind the observed surface is inside
    pre_grasp_m: float = 0.06
    # a blocked grasp: this many more Graspability peaks tried on the rest of its region
    path_retries: int = 0
    # a blocked grasp: its approach tilted about the jaw axis by these angles (degrees,
    # each either way, smallest first) until its path is clear; [] = off
    reorient_deg: list = field(default_factory=lambda: [10.0, 20.0, 30.0])
    # grasps on a part with something lying over it (more than this share of the part's
    # outline has a surface cover_dz_m or more nearer the camera just outside it) are chosen
    # after the others: lifting it drags that neighbour along or pulls it from under it; 1 = off
    max_covered_fraction: float = 0.02
    cover_dz_m: float = 0.008
    cover_band_m: float = 0.005  # how far outside the outline a cover is looked for
    # the bin's inner volume in the world frame [[x0, y0, z0], [x1, y1, z1]] (z0 the
    # floor top, z1 the wall top): known cell geometry; null = no bin check
    bin_inner_box_m: list | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: {self.method!r} is not one of {', '.join(METHODS)}")
        if self.action_point not in ACTION_POINTS:
            raise ValueError(
                f"action_point: {self.action_point!r} is not one of {', '.join(ACTION_POINTS)}"
            )
        if self.mask_threshold is not None and not 0 <= self.mask_threshold <= 1:
            raise ValueError("mask_threshold: must be in [0, 1]")
        if not 0 < self.prefer_approach_tilt_deg <= 90:
            raise ValueError("prefer_approach_tilt_deg: must be in (0, 90] (90 = off)")
        if not 0 < self.prefer_max_turn_deg <= 90:
            raise ValueError("prefer_max_turn_deg: must be in (0, 90] (90 = off)")
        if not 0 < self.max_turn_deg <= 90:
            raise ValueError("max_turn_deg: must be in (0, 90] (90 = keep all)")
        if any(not 0 <= abs(float(d)) <= 60 for d in self.reorient_deg):
            raise ValueError(f"reorient_deg: angles within [-60, 60] degrees, got {self.reorient_deg}")
        if self.path_retries < 0:
            raise ValueError("path_retries: must be >= 0")
        if not 0 <= self.max_covered_fraction <= 1:
            raise ValueError("max_covered_fraction: must be in [0, 1] (1 = off)")
        if self.cover_dz_m <= 0 or self.cover_band_m <= 0:
            raise ValueError("cover_dz_m, cover_band_m: must be > 0")
        if self.path_margin_m < 0 or self.pre_grasp_m < 0:
            raise ValueError("path_margin_m, pre_grasp_m: must be >= 0")
        if self.bin_inner_box_m is not None:
            b = self.bin_inner_box_m
            if len(b) != 2 or any(len(v) != 3 for v in b) or any(
                float(b[1][k]) <= float(b[0][k]) for k in range(3)
            ):
                raise ValueError(
                    "bin_inner_box_m: [[x0, y0, z0], [x1, y1, z1]] with x1 > x0, y1 > y0, z1 > z0"
                )
        if self.approach not in APPROACHES:
            raise ValueError(f"approach: {self.approach!r}; choose one of {', '.join(APPROACHES)}")
        if self.approach_inlier_m <= 0:
            raise ValueError("approach_inlier_m: must be > 0")
        if self.min_region_px < 1:
            raise ValueError("min_region_px: must be >= 1")
        if not 0 < self.max_tilt_deg <= 90:
            raise ValueError("max_tilt_deg: must be in (0, 90] (90 = keep every region)")
        if self.max_pair_gap_m is not None and not self.max_pair_gap_m > 0:
            raise ValueError("max_pair_gap_m: must be > 0 (metres), or null for no limit")
        if self.grasp_split_step_m is not None and not self.grasp_split_step_m > 0:
            raise ValueError("grasp_split_step_m: must be > 0 (metres), or null to take masks whole")
        if not 0 < self.same_object_fraction <= 1:
            raise ValueError("same_object_fraction: must be in (0, 1]")


def load_config(path: str | Path | None = None, cell=None, **overrides) -> EstimatorConfig:
    """Config from YAML ``path`` (defaults when None); ``cell`` (funcbin.cell.Cell) sets the
    gripper over it; ``overrides`` replace top-level keys."""
    from funcbin.config import deep_merge

    data = load_yaml(path) if path is not None else {}
    if cell is not None:
        data = deep_merge(data, cell.estimator_overrides())
    data.update({k: v for k, v in overrides.items() if v is not None})
    return from_dict(EstimatorConfig, data, source=str(path) if path else "estimator config")
