"""One grasp-carry-insert trial in pybullet: approach G, close, lift, carry A over the shaft, lower.

``run_trial(scene, estimate, cfg)`` builds a fresh world (floor, bin, shaft, the settled
pile), spawns the gripper at the pre-grasp pose, and plays the motion the paper's robot
plays (5.1): approach G along its approach axis, close with a bounded force, lift, move
so the action point A is over the shaft, lower. Friction and contact decide what
happens; the trial only watches and names the first thing that went wrong:

==========================  ================================================================
``approach_collision``      the gripper hit the bin/floor, pushed the pile harder than
                            ``approach_force_limit_n``, or could not reach the grasp pose
``missed_grasp``            no part between both pads after closing (gap closed, or no part
                            touching both pads; the robot sees the latter only when the
                            wrist weighs less than ``payload_min_ratio`` parts after the lift)
``tangled_lift``            another part rose with the lift (``tangle_rise_m``) and still
                            touches the part or the gripper (dragged along), or the wrist
                            weighed more than ``payload_ratio`` parts and put it back, or
                            the wrist felt more than ``lift_force_limit_n`` during the lift
``slip_or_drop``            the part left a pad (or, with ``slip_tol_m``, moved beyond it in the grip)
``gripper_shaft_collision`` a gripper link touched the shaft
``wrong_hole``              A was in a hole other than the one meant for the shaft
``missed_shaft``            the assembly hole did not go over the shaft to ``insert_depth_m``
``no_estimate``             the estimator gave no candidate
==========================  ================================================================

Success: the assembly hole's centre is below the shaft top by ``insert_depth_m`` or more,
the shaft axis passes through the hole, the hole axis is within ``max_tilt_deg`` of the
shaft axis, and no gripper link ever touched the shaft.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from funcbin.assembly import world
from funcbin.assembly.geometry import (
    angle_between,
    transform_points,
    unit,
)
from funcbin.assembly.gripper import GripperConfig
from funcbin.labels.geometry import assembly_peg

log = logging.getLogger(__name__)

REASONS = (
    "approach_collision",
    "missed_grasp",
    "slip_or_drop",
    "tangled_lift",
    "wrong_hole",
    "missed_shaft",
    "gripper_shaft_collision",
    "no_estimate",
)


# phases at which the part's pose in the gripper is recorded (TrialResult.grip)
GRIP_PHASES = ("close", "lift", "carry", "lower")


def grip_motion(rel0: np.ndarray, rel: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) of part pose ``rel`` (4, 4) against ``rel0`` (4, 4), both
    the part in the same (TCP) frame."""
    dt_mm = 1000.0 * float(np.linalg.norm(rel[:3, 3] - rel0[:3, 3]))
    dR = rel0[:3, :3].T @ rel[:3, :3]
    ang = math.degrees(math.acos(float(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
    return dt_mm, ang


def off_axis(point: np.ndarray, T_world_part: np.ndarray, hole) -> float:
    """Distance (m) of world ``point`` (3,) from the axis of ``hole`` (part frame) on a part at
    ``T_world_part`` (4, 4): how far A is from where the shaft must go."""
    c = transform_points(T_world_part, hole.centre)
    ax = unit(T_world_part[:3, :3] @ np.asarray(hole.axis, dtype=np.float64))
    d = np.asarray(point, dtype=np.float64) - c
    return float(np.linalg.norm(d - np.dot(d, ax) * ax))


@dataclass
class TrialConfig:
    """Physics and motion of a trial (metres, seconds, newtons, degrees)."""

    timestep_s: float = 1.0 / 240.0
    solver_iterations: int = 50
    settle_s: float = 0.1  # let the pile settle on the trial's own collision shapes
    part_friction: float = 0.5
    part_density_kg_m3: float = 1240.0  # the paper's rods are 3D printed (PLA)
    pre_grasp_m: float = 0.06  # start this far back along the approach axis
    finger_depth_m: float = 0.010  # fingertips go this far past G (when G has no insertion_m)
    opening_margin_m: float = 0.02  # open to the estimate's opening plus this (capped at stroke)
    approach_speed_m_s: float = 0.2
    approach_force_limit_n: float = 150.0  # summed normal force on the pile during approach
    # (the arm's protective stop: a UR5's stops below 150 N, its manual says; a pad brushing
    # or nudging a neighbour aside goes on, landing on one is stopped. Rounds 1-7: 50 N)
    track_tol_m: float = 0.006  # a pose the arm cannot reach within this is blocked
    # the planner checks the straight approach (poses plan_step_m apart) against the cell's
    # known geometry (bin, floor) before the arm moves, and refuses a path into it
    plan_step_m: float = 0.005
    close_time_s: float = 0.7
    min_gap_m: float = 0.002  # closed further than this: nothing was grasped
    lift_m: float = 0.10
    lift_speed_m_s: float = 0.25
    hold_s: float = 0.2
    # a part that moved more than this in the grip (still between both pads) by the end of the
    # lift or the carry is a slip; null (round 8): only one that left a pad is -- one held
    # askew is carried on, the second look re-measures A on it, and the shaft decides
    slip_tol_m: float | None = None
    # a neighbour that rose this far counts as lifted along only while it still touches the
    # part or the gripper at the end of the hold (dragged along); one knocked up that fell or
    # slid away from it does not. One the wrist does not weigh (payload_ratio) is judged again
    # once the arm has gone on up to the carry's height (clear_height_m above the wall top)
    # with the pile still simulated, and held hold_s: one dragged along is still on it there
    tangle_rise_m: float = 0.03
    carry_height_m: float = 0.08  # A above the shaft top while carrying
    hover_m: float = 0.04  # A above the shaft top where the slow insertion starts (A is on the
    # ring's top face: the ring's underside, up to 2 cm lower, must clear the shaft there)
    clear_height_m: float = 0.10  # the carry runs with the TCP this far above the bin's wall top
    carry_speed_m_s: float = 0.3
    turn_speed_rad_s: float = 1.5
    max_accel_m_s2: float = 1.2  # the TCP's acceleration bound (URScript movel's default a = 1.2)
    lower_speed_m_s: float = 0.05
    shaft_height_m: float = 0.06
    shaft_xy_m: list[float] | None = None  # default: beside the bin on +x
    shaft_gap_m: float = 0.15  # distance from the bin's outer wall to the shaft axis
    insert_depth_m: float = 0.015  # hole centre below the shaft top
    lower_extra_m: float = 0.01  # the arm aims A this far below the insertion depth
    max_tilt_deg: float = 20.0
    # force-controlled insertion (a UR's force mode): push with this force once the wrist
    # senses contact_force_n, spiralling out; null: lower by position, stop where blocked
    insert_force_n: float | None = 5.0
    contact_force_n: float = 2.0
    search_radius_m: float = 0.008
    search_pitch_m: float = 0.0015
    search_speed_m_s: float = 0.02  # (round 4: 1 cm/s for at most 4 s reached only 4.4 mm)
    search_time_s: float = 8.0
    retreat_settle_s: float = 0.5  # after backing out of a failed grasp, the pile settles this long
    # the second look (run_trial's ``look``): a hole measured within this of where the robot
    # expects A on the part it holds is taken as A
    look_radius_m: float = 0.03
    # the wrist weighs the load during the hold (a wrist force sensor, e.g. Robotiq FT 300:
    # 0.1 N noise): more than this many times the part's weight (known from its model) is
    # another part hanging on it; the robot puts it back, backs out and tries again.
    # null: no wrist check (a tangle is found only when the trial judges it)
    payload_ratio: float | None = 1.5
    # ... and less than this many times the part's weight is nothing held (the fingers
    # stopped on something that is not between both pads, or the part fell out in the
    # lift): the robot puts back what it may hold, backs out and tries again. null: no check
    payload_min_ratio: float | None = 0.5
    # the wrist during the lift: a force this far (N, any direction) from its reading when
    # the lift began is the part caught on the pile (a protective stop, as the approach's);
    # the robot stops, puts the part back, backs out and tries again. null: no check
    lift_force_limit_n: float | None = 50.0
    gripper: GripperConfig = field(default_factory=GripperConfig)

    def __post_init__(self):
        if not 1e-4 <= self.timestep_s <= 0.02:
            raise ValueError(f"trial.timestep_s: {self.timestep_s} out of range [1e-4, 0.02]")
        if self.payload_min_ratio is not None and not (
                0 <= self.payload_min_ratio < (self.payload_ratio or math.inf)):
            raise ValueError("trial.payload_min_ratio: must be >= 0 and below payload_ratio (or null)")
        if self.clear_height_m < 0:
            raise ValueError(f"trial.clear_height_m: must be >= 0, got {self.clear_height_m}")
        if self.shaft_xy_m is not None and len(self.shaft_xy_m) != 2:
            raise ValueError("trial.shaft_xy_m: two numbers [x, y] or null")
        for name in ("plan_step_m", "pre_grasp_m", "lift_m", "approach_speed_m_s", "lift_speed_m_s",
                     "carry_speed_m_s", "lower_speed_m_s", "hover_m", "shaft_height_m", "insert_depth_m",
                     "part_density_kg_m3", "turn_speed_rad_s", "max_accel_m_s2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"trial.{name}: must be > 0, got {getattr(self, name)}")


@dataclass
class TrialScene:
    """A settled pile: the part type, its collision OBJ, each part's pose, the bin."""

    part: object  # labels.Part
    collision_obj: str
    poses: list[tuple[int, np.ndarray]]  # (part id, (4, 4) T_world_part)
    bin: dict | None = None  # {"inner_size_m", "wall_height_m", "wall_thickness_m"}


@dataclass
class TrialResult:
    success: bool
    reason: str  # "" on success, else one of REASONS
    grasped_part: int | None = None
    target_part: int | None = None  # the part whose hole A was in, if any
    target_hole: str | None = None
    hole_depth_m: float | None = None  # assembly hole centre below the shaft top
    hole_offset_m: float | None = None  # hole centre from the shaft axis
    hole_tilt_deg: float | None = None
    hover_offset_m: float | None = None  # assembly hole centre from the shaft axis, before lowering
    hover_tilt_deg: float | None = None  # assembly hole axis from vertical, before lowering
    sim_time_s: float = 0.0
    detail: str = ""  # what the trial saw, in words (which contact, how far short)
    # how the grasped part sat in the gripper, phase by phase (see ``GRIP_PHASES``):
    # {phase: (translation mm, rotation deg)} of the part's pose in the TCP frame against
    # its pose there just before the pads closed (for "close": its motion during closing)
    grip: dict = field(default_factory=dict)
    a_est_mm: float | None = None  # A (the estimate) from the true assembly hole's axis, before the grasp
    a_hover_mm: float | None = None  # A, carried in the TCP frame, from the true hole's axis at hover
    # after a failure the robot itself notices with the parts still in the bin (an arm's
    # protective stop or blocked approach; fingers closed on nothing), the gripper opens and
    # backs out to the pre-grasp pose and the pile settles: {part id: (4, 4) T_world_part}
    # of every part as it then lies (the caller re-images it for another attempt); else None
    pile_after: dict | None = field(default=None, repr=False)
    tried_g: list | None = None  # G's world position (3,) of this attempt
    # the planner refused the approach against the cell's known geometry before the arm
    # moved (an approach_collision that changed nothing): the caller tries its next candidate
    refused: bool = False
    look_mm: float | None = None  # the second look: A measured on the held part from A expected
    images: dict = field(default_factory=dict, repr=False)  # name -> (H, W, 3) uint8

    def row(self) -> dict:
        """Plain values for the CSV (no images)."""
        def r(v, k=4):
            return None if v is None else round(float(v), k)

        return {
            "success": int(self.success), "reason": self.reason,
            "grasped_part": self.grasped_part, "target_part": self.target_part,
            "target_hole": self.target_hole, "hole_depth_m": r(self.hole_depth_m),
            "hole_offset_m": r(self.hole_offset_m), "hole_tilt_deg": r(self.hole_tilt_deg, 2),
            "hover_offset_m": r(self.hover_offset_m), "hover_tilt_deg": r(self.hover_tilt_deg, 2),
            "sim_time_s": r(self.sim_time_s, 3), "detail": self.detail,
            **{f"grip_{ph}_{u}": (None if ph not in self.grip else r(self.grip[ph][i], 2))
               for ph in GRIP_PHASES for i, u in enumerate(("mm", "deg"))},
            "a_est_mm": r(self.a_est_mm, 2), "a_hover_mm": r(self.a_hover_mm, 2),
            "look_mm": r(self.look_mm, 2),
        }


def part_holes(part) -> list:
    """The part's holes as (region name, Hole), in region order."""
    return [(r.name, r.hole) for r in part.regions if r.hole is not None and r.function == "action"]


def assembly_hole(part) -> tuple[str, object]:
    """The hole meant for the shaft: ``meta["assembly_region"]`` if named, else the hole whose
    diameter is closest to shaft diameter + clearance among those wider than the shaft."""
    holes = part_holes(part)
    if not holes:
        raise ValueError(f"{part.name}: no hole regions; a trial needs a part with a hole")
    name = part.meta.get("assembly_region") or part.meta.get("assembly_hole")
    if name:
        for n, h in holes:
            if n == name:
                return n, h
    d = float(part.meta["shaft_diameter_m"])
    want = d + float(part.meta.get("clearance_m", 0.005))
    wide = [(n, h) for n, h in holes if h.diameter_m > d] or holes
    return min(wide, key=lambda nh: abs(nh[1].diameter_m - want))


def assembly_target(part) -> tuple[str, object]:
    """What goes onto the fixture: the peg (:func:`assembly_peg`) into a socket, else the
    assembly hole (:func:`assembly_hole`) onto the shaft."""
    return assembly_peg(part) or assembly_hole(part)


def shaft_position(cfg: TrialConfig, bin_spec: dict | None) -> np.ndarray:
    """(2,) shaft axis position: ``cfg.shaft_xy_m`` or beside the bin's +x wall."""
    if cfg.shaft_xy_m is not None:
        return np.asarray(cfg.shaft_xy_m, dtype=np.float64)
    half_x = 0.25
    if bin_spec:
        half_x = float(bin_spec["inner_size_m"][0]) / 2 + float(bin_spec["wall_thickness_m"])
    return np.array([half_x + cfg.shaft_gap_m, 0.0])


def judge(res: TrialResult, T_p: np.ndarray, top: np.ndarray, hole, cfg: TrialConfig, shaft_touched: bool,
          pid: int, hole_name: str) -> TrialResult:
    """``res`` judged with the held part ``pid`` at ``T_p`` (4, 4) and the shaft's top centre
    ``top`` (3,): inserted (the assembly hole ``hole_name`` over the shaft, deep enough,
    upright, the shaft untouched by the gripper), else why not."""
    c = transform_points(T_p, hole.centre)
    ax = T_p[:3, :3] @ np.asarray(hole.axis, dtype=np.float64)
    res.hole_depth_m = float(top[2] - c[2])
    res.hole_offset_m = float(np.linalg.norm(c[:2] - top[:2]))
    res.hole_tilt_deg = math.degrees(angle_between(ax, [0, 0, 1], undirected=True))
    inserted = (
        res.hole_depth_m >= cfg.insert_depth_m
        and res.hole_offset_m < hole.diameter_m / 2
        and res.hole_tilt_deg <= cfg.max_tilt_deg
    )
    if shaft_touched:
        res.reason = "gripper_shaft_collision"
    elif inserted:
        res.success = True
    elif res.target_part == pid and res.target_hole is not None and res.target_hole != hole_name:
        res.reason = "wrong_hole"
    else:
        res.reason = "missed_shaft"
    if res.reason == "missed_shaft":
        from funcbin.assembly.motion import grip_words

        res.detail = grip_words(res)
    return res


def run_trial(scene: TrialScene, estimate: dict | None, cfg: TrialConfig, *,
              cid: int | None = None, snapshots: bool = False, look=None) -> TrialResult:
    """Play one trial; ``estimate`` is a candidate ``{"G": {...}, "A": {...}}`` (CONTRACTS.md
    estimate JSON: G position_world, approach_world, jaw_axis_world, opening_m; A
    position_world) or None. ``cid``: a pybullet client to reuse (it is reset).

    ``look``: the second look, or None. Once the part is lifted clear, the robot holds it
    still and the cell's camera images it: ``look(part id, T_world_part (4, 4), gripper
    boxes [(T_world_box, half extents)], A expected (3,))`` renders that view (the part as
    it now lies in the grip, the gripper in front of it) and returns the action points the
    method measures there, ``[{"position_world", "normal_world"}]``; the one nearest the
    expected A (within ``cfg.look_radius_m``) becomes A, and its normal the axis the carry
    turns straight up."""
    own = cid is None
    if own:
        cid = world.new_client(cfg.timestep_s, cfg.solver_iterations)
    try:
        from funcbin.assembly.trial_world import TrialWorld

        t = TrialWorld(cid, scene, cfg, snapshots)
        t.images = {}
        from funcbin.assembly.phases import Play

        res = Play(t, estimate, look).run()
        res.sim_time_s = t.steps * cfg.timestep_s
        res.images = t.images
        return res
    finally:
        if own:
            import pybullet as pb

            pb.disconnect(cid)
