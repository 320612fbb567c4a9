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
                            touches the part or the gripper (``tangle_contact``), or the wrist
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
from scipy.spatial.transform import Rotation, Slerp

from funcbin.assembly import world
from funcbin.assembly.geometry import (
    angle_between,
    downward_frame,
    gripper_frame,
    matrix_to_pose,
    transform_points,
    unit,
)
from funcbin.assembly.gripper import Gripper, GripperConfig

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
    sleep_pile: bool = True  # parts start asleep (Bullet wakes what is touched): ~same physics, faster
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
    # known geometry (bin, floor) before the arm moves, and refuses a path into it;
    # false: the pre-grasp pose alone (rounds 1-7; a path into a wall was met on the way)
    plan_path: bool = True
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
    tangle_rise_m: float = 0.03
    # a neighbour that rose counts as lifted along only while it still touches the part or
    # the gripper at the end of the hold (dragged along); one knocked up that fell or slid
    # away from it does not. false: any neighbour that rose (rounds 1-6)
    tangle_contact: bool = True
    # ... and one still touching it that the wrist does not weigh (payload_ratio) is judged
    # again once the arm has gone on up to the carry's height (clear_height_m above the wall
    # top) with the pile still simulated, and held hold_s: a neighbour dragged along is still
    # on it there. false: judged at the top of the lift (rounds 1-7)
    tangle_follow: bool = True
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
    # lower A no deeper than the gripper's links clear the shaft top (see run_trial's lower);
    # False: always insert_depth_m + lower_extra_m (rounds 1-5)
    shaft_clearance: bool = True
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


def shaft_position(cfg: TrialConfig, bin_spec: dict | None) -> np.ndarray:
    """(2,) shaft axis position: ``cfg.shaft_xy_m`` or beside the bin's +x wall."""
    if cfg.shaft_xy_m is not None:
        return np.asarray(cfg.shaft_xy_m, dtype=np.float64)
    half_x = 0.25
    if bin_spec:
        half_x = float(bin_spec["inner_size_m"][0]) / 2 + float(bin_spec["wall_thickness_m"])
    return np.array([half_x + cfg.shaft_gap_m, 0.0])


class _Trial:
    """The state of one running trial (one world in one client)."""

    def __init__(self, cid: int, scene: TrialScene, cfg: TrialConfig, snapshots: bool):
        self.cid = cid
        self.cfg = cfg
        self.scene = scene
        self.snapshots = snapshots
        self.steps = 0
        import pybullet as pb

        self.pb = pb
        world.reset(cid, cfg.timestep_s, cfg.solver_iterations)
        self.floor = world.add_floor(cid, cfg.part_friction)
        self.walls = world.add_bin(cid, scene.bin, cfg.part_friction) if scene.bin else []
        part = scene.part
        self.shaft_d = float(part.meta["shaft_diameter_m"])
        self.shaft_xy = shaft_position(cfg, scene.bin)
        self.shaft = world.add_shaft(cid, self.shaft_xy, self.shaft_d, cfg.shaft_height_m)
        from funcbin.datagen.physics import mass_properties

        mass = mass_properties(part, cfg.part_density_kg_m3)["mass_kg"]
        self.part_mass_kg = float(mass)
        self.bodies: dict[int, int] = {}
        shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(scene.collision_obj),
                                        physicsClientId=cid)  # one shape, shared by every body
        for pid, T in scene.poses:
            self.bodies[int(pid)] = world.add_part(cid, scene.collision_obj, mass, T,
                                                   cfg.part_friction, shape)
            if cfg.sleep_pile:
                b = self.bodies[int(pid)]
                pb.changeDynamics(b, -1, activationState=pb.ACTIVATION_STATE_ENABLE_SLEEPING,
                                  physicsClientId=cid)
                pb.changeDynamics(b, -1, activationState=pb.ACTIVATION_STATE_SLEEP,
                                  physicsClientId=cid)
        self.part_of_body = {b: k for k, b in self.bodies.items()}
        self.static = {self.floor, self.shaft, *self.walls}
        self.grip: Gripper | None = None
        self.shaft_touched = False

    # --- stepping ----------------------------------------------------------------
    def step(self, n: int = 1, monitor=None) -> str | None:
        for _ in range(n):
            self.pb.stepSimulation(physicsClientId=self.cid)
            self.steps += 1
            if self.grip is not None:
                if self.grip.contacts(self.shaft):
                    self.shaft_touched = True
                self.grip.ratchet()
            if monitor is not None:
                why = monitor()
                if why:
                    return why
        return None

    def move(self, T_target: np.ndarray, speed_m_s: float, monitor=None) -> str | None:
        """Drive the TCP to ``T_target`` in a straight line (slerped rotation), then let it
        settle; returns a monitor's failure or None. Blocked arms are the caller's to judge."""
        g = self.grip
        T0 = g.pose()
        dist = float(np.linalg.norm(T_target[:3, 3] - T0[:3, 3]))
        rots = Rotation.from_matrix(np.stack([T0[:3, :3], T_target[:3, :3]]))
        ang = float((rots[0].inv() * rots[1]).magnitude())
        dt = self.cfg.timestep_s
        # a minimum-jerk profile (an arm accelerates and brakes; a step from 0.3 m/s to rest in
        # one 4 ms step swings a bar held by friction about the jaw axis): peak speed
        # 1.875x the mean, peak acceleration 5.77 dist / T^2 <= max_accel_m_s2
        T = max(1.875 * dist / speed_m_s, 1.875 * ang / self.cfg.turn_speed_rad_s,
                math.sqrt(5.77 * dist / self.cfg.max_accel_m_s2))
        n = max(1, math.ceil(T / dt))
        tau = np.arange(1, n + 1) / n
        s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
        quats = Slerp([0.0, 1.0], rots)(s).as_quat()
        poss = (1 - s)[:, None] * T0[:3, 3] + s[:, None] * T_target[:3, 3]
        cur = [poss[0]]
        mon = None if monitor is None else (lambda: monitor(cur[0]))
        for i in range(n):
            cur[0] = poss[i]
            g.command_pq(poss[i].tolist(), quats[i].tolist())
            why = self.step(1, mon)
            if why:
                return why
        for _ in range(int(0.25 / dt)):
            why = self.step(1, mon)
            if why:
                return why
            if self.pose_error(T_target[:3, 3]) < 0.5 * self.cfg.track_tol_m:
                break
        return None

    def pose_error(self, target_pos: np.ndarray) -> float:
        """Distance of the TCP from ``target_pos`` (3,), metres."""
        pos, _ = self.pb.getBasePositionAndOrientation(self.grip.body, physicsClientId=self.cid)
        return float(np.linalg.norm(np.asarray(pos) - target_pos))

    def snapshot(self, name: str, target: np.ndarray) -> None:
        if not self.snapshots:
            return
        pb = self.pb
        w, h = 320, 240
        eye = np.asarray(target) + np.array([0.10, -0.17, 0.28])  # above the bin walls
        view = pb.computeViewMatrix(eye.tolist(), list(map(float, target)), [0, 0, 1])
        proj = pb.computeProjectionMatrixFOV(50, w / h, 0.05, 3.0)
        img = pb.getCameraImage(w, h, view, proj, renderer=pb.ER_TINY_RENDERER,
                                physicsClientId=self.cid)
        rgba = np.reshape(np.asarray(img[2], dtype=np.uint8), (h, w, 4))
        self.images[name] = rgba[:, :, :3].copy()

    # --- queries -----------------------------------------------------------------
    def part_pose(self, pid: int) -> np.ndarray:
        return world.body_pose(self.cid, self.bodies[pid])

    def drop_others(self, keep: int) -> None:
        """Remove every part but ``keep`` from the world."""
        for k in [k for k in self.bodies if k != keep]:
            self.pb.removeBody(self.bodies.pop(k), physicsClientId=self.cid)
        self.part_of_body = {b: k for k, b in self.bodies.items()}

    def parts_touching(self, link: int) -> set[int]:
        """Part ids touching gripper link ``link`` (0, 1: the fingers)."""
        return {self.part_of_body[b] for lk, b, _, _ in self.grip.contacts()
                if lk == link and b in self.part_of_body}

    def targeted_hole(self, A_world: np.ndarray) -> tuple[int | None, str | None]:
        """The (part id, hole name) whose bore A lies in (radially inside, within 5 cm axially)."""
        best = (None, None, np.inf)
        for pid in self.bodies:
            T = self.part_pose(pid)
            for name, hole in part_holes(self.scene.part):
                c = transform_points(T, hole.centre)
                ax = unit(T[:3, :3] @ np.asarray(hole.axis, dtype=np.float64))
                d = A_world - c
                axial = float(np.dot(d, ax))
                radial = float(np.linalg.norm(d - axial * ax))
                if radial < hole.diameter_m / 2 and abs(axial) < 0.05 and radial < best[2]:
                    best = (pid, name, radial)
        return best[0], best[1]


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
        t = _Trial(cid, scene, cfg, snapshots)
        t.images = {}
        res = _play(t, estimate, look)
        res.sim_time_s = t.steps * cfg.timestep_s
        res.images = t.images
        return res
    finally:
        if own:
            import pybullet as pb

            pb.disconnect(cid)


def _play(t: _Trial, estimate: dict | None, look=None) -> TrialResult:
    cfg, gcfg = t.cfg, t.cfg.gripper
    dt = cfg.timestep_s
    t.step(int(round(cfg.settle_s / dt)))
    if not estimate or "G" not in estimate or "A" not in estimate:
        return TrialResult(False, "no_estimate")
    G = estimate["G"]
    g_pos = np.asarray(G["position_world"], dtype=np.float64)
    approach = unit(G.get("approach_world", [0.0, 0.0, -1.0]))
    flipped = bool(approach[2] > 0)
    if flipped:  # an outward surface normal: the gripper moves against it
        approach = -approach
    jaw = G.get("jaw_axis_world")
    if jaw is None:
        a = float(G.get("jaw_angle_rad", 0.0))
        jaw = [math.cos(a), math.sin(a), 0.0]
    R = gripper_frame(approach, jaw)
    A_world = np.asarray(estimate["A"]["position_world"], dtype=np.float64)
    target_part, target_hole = t.targeted_hole(A_world)
    res = TrialResult(False, "", target_part=target_part, target_hole=target_hole)

    T_grasp = np.eye(4)
    T_grasp[:3, :3] = R
    # how deep the tips go past G: the estimator's checked insertion when it gives one
    depth = float(G.get("insertion_m") or cfg.finger_depth_m)
    T_grasp[:3, 3] = g_pos + approach * depth
    T_pre = T_grasp.copy()
    T_pre[:3, 3] = T_grasp[:3, 3] - approach * cfg.pre_grasp_m
    opening = G.get("opening_m")
    gap = gcfg.stroke_m if opening is None else min(gcfg.stroke_m, float(opening) + cfg.opening_margin_m)
    t.grip = Gripper(t.cid, gcfg, T_pre, gap)
    g = t.grip

    # --- approach --------------------------------------------------------------------
    def on_approach(p_cmd):
        push: dict[tuple[int, int], float] = {}  # (gripper link, part id) -> N
        for lk, b, _, f in g.contacts():
            if b in t.static and b != t.shaft:
                res.detail = f"{_LINKS[lk]} touched the {'floor' if b == t.floor else 'bin'}"
                return "approach_collision"
            if b in t.part_of_body:
                key = (lk, t.part_of_body[b])
                push[key] = push.get(key, 0.0) + f
        if sum(push.values()) > cfg.approach_force_limit_n:
            (lk, k), f = max(push.items(), key=lambda kv: kv[1])
            res.detail = (f"pushed the pile with {sum(push.values()):.0f} N "
                          f"(most: {_LINKS[lk]} on part {k}, {f:.0f} N)")
            return "approach_collision"
        return None

    res.tried_g = g_pos.tolist()
    into = _path_into_cell(t, T_pre, T_grasp)
    if into is not None:
        res.reason = "approach_collision"
        res.detail = ("pre-grasp pose inside the bin or floor" if into == 0.0 else
                      f"the approach runs into the bin or floor {1000 * into:.0f} mm along it")
        # the planner refuses the path before the arm moves: nothing in the bin changed
        res.refused = True
        t.pb.removeBody(g.body, physicsClientId=t.cid)
        t.grip = None
        res.pile_after = {k: t.part_pose(k) for k in sorted(t.bodies)}
        return res
    why = t.move(T_grasp, cfg.approach_speed_m_s, on_approach)
    short = t.pose_error(T_grasp[:3, 3])
    if why or short > cfg.track_tol_m:
        t.snapshot("grasp", T_grasp[:3, 3])
        res.reason = "approach_collision"
        res.detail = res.detail or f"stopped {1000 * short:.0f} mm short of the grasp pose"
        return _retreat(t, res, T_pre, gap)

    # --- close ---------------------------------------------------------------------
    T_g_open = g.pose()
    before = {k: np.linalg.inv(T_g_open) @ t.part_pose(k) for k in t.bodies}  # parts in the TCP frame
    g.close()
    n_close = int(round(cfg.close_time_s / dt))
    for i in range(n_close):
        t.step(1)
        if i > 20 and max(abs(v) for v in g.finger_speeds()) < 1e-3:
            break
    g.lock()  # the fingers stopped: a self-locking drive holds them there
    t.step(int(0.1 / dt))
    t.snapshot("grasp", T_grasp[:3, 3])
    held = t.parts_touching(0) & t.parts_touching(1)
    if g.gap() < cfg.min_gap_m or not held:
        res.reason = "missed_grasp"
        res.detail = ("the fingers closed on nothing" if g.gap() < cfg.min_gap_m
                      else "no part between both pads")
        # the finger position says the gripper closed on nothing; a gap held open by
        # something other than a part between both pads is not visible to the robot: it
        # lifts, and only the wrist's weighing at the top of the lift can tell
        if g.gap() < cfg.min_gap_m:
            return _retreat(t, res, T_pre, gap)
        T_g0 = g.pose()
        T_lift = T_g0.copy()
        T_lift[2, 3] += cfg.lift_m
        t.move(T_lift, cfg.lift_speed_m_s)
        load_kg = _weigh(t)
        res.detail += "; " + _weighed(t, load_kg)
        if _light(t, load_kg) or _heavy(t, load_kg):  # the robot sees it holds nothing (or too much): back, try again
            return _retreat(t, res, T_pre, gap, put_back=T_g0)
        return res
    pid = min(held, key=lambda k: np.linalg.norm(t.part_pose(k)[:3, 3] - g_pos))
    res.grasped_part = pid
    T_g0 = g.pose()
    rel0 = np.linalg.inv(T_g0) @ t.part_pose(pid)
    # the robot carries A where it expects it once the pads have closed: they centre what
    # they close on (the estimate's shift_m along the jaw) and square a bar gripped
    # obliquely (turn_rad about the approach)
    turn = float(G.get("turn_rad") or 0.0)
    axis = unit(G.get("approach_world", approach))  # the estimate's own sign: turn_rad is about it
    A_held = A_world + float(G.get("shift_m") or 0.0) * R[:, 0]
    A_held = g_pos + Rotation.from_rotvec(axis * turn).apply(A_held - g_pos)
    A_grip = transform_points(np.linalg.inv(T_g0), A_held)
    name, hole = assembly_hole(t.scene.part)
    res.a_est_mm = 1000.0 * off_axis(A_world, T_g_open @ before[pid], hole)

    def record(phase: str) -> None:
        res.grip[phase] = grip_motion(before[pid], np.linalg.inv(g.pose()) @ t.part_pose(pid))

    record("close")
    z0 = {k: t.part_pose(k)[2, 3] for k in t.bodies if k != pid}

    def slipped() -> bool:
        rel = np.linalg.inv(g.pose()) @ t.part_pose(pid)
        return cfg.slip_tol_m is not None and float(np.linalg.norm(rel[:3, 3] - rel0[:3, 3])) > cfg.slip_tol_m

    def on_carry(p_cmd):
        if t.shaft_touched:
            return "gripper_shaft_collision"
        if not (t.parts_touching(0) | t.parts_touching(1)) & {pid}:
            return "slip_or_drop"
        return None

    # --- lift ----------------------------------------------------------------------
    T_lift = T_g0.copy()
    T_lift[2, 3] += cfg.lift_m
    f_start = _wrist_f(t)
    felt = [0.0]

    def on_lift(p_cmd):
        if cfg.lift_force_limit_n is not None:
            felt[0] = float(np.linalg.norm(_wrist_f(t) - f_start))
            if felt[0] > cfg.lift_force_limit_n:
                return "caught"
        return on_carry(p_cmd)

    if t.move(T_lift, cfg.lift_speed_m_s, on_lift) == "caught":
        res.reason = "tangled_lift"
        res.detail = (f"the wrist felt {felt[0]:.0f} N {1000 * (g.pose()[2, 3] - T_g0[2, 3]):.0f} mm "
                      f"into the lift (a protective stop)")
        return _retreat(t, res, T_pre, gap, put_back=T_g0)  # put it back where it was taken, open, back out
    load_kg = _weigh(t)
    record("lift")
    heavy = _heavy(t, load_kg)
    def dragged(k: int) -> bool:
        b = t.bodies[k]
        return bool(t.pb.getContactPoints(bodyA=b, bodyB=t.bodies[pid], physicsClientId=t.cid)
                    or t.pb.getContactPoints(bodyA=b, bodyB=g.body, physicsClientId=t.cid))

    def lifted_along() -> list[int]:
        return [k for k in z0 if t.part_pose(k)[2, 3] - z0[k] > cfg.tangle_rise_m
                and (not cfg.tangle_contact or dragged(k))]

    risen = lifted_along()
    wall_top = float(t.scene.bin["wall_height_m"]) if t.scene.bin else 0.0
    if risen and not heavy and cfg.tangle_follow:
        # a neighbour on the part the wrist does not feel (levered up, leaning on it): the arm
        # goes on up to the carry's height with the pile still there, and holds; one that is
        # dragged along is still on the part there, one that was only levered up has fallen off
        T_up = T_lift.copy()
        T_up[2, 3] = max(T_lift[2, 3], wall_top + cfg.clear_height_m)
        why = t.move(T_up, cfg.lift_speed_m_s, on_carry)
        if why:
            res.reason = why
            return res
        t.step(int(round(cfg.hold_s / dt)))
        risen = lifted_along()
    if risen or heavy:
        res.reason = "tangled_lift"
        res.detail = (("lifted along: " + ", ".join(f"part {k}" for k in risen) + "; ") if risen else "")
        res.detail += _weighed(t, load_kg)
        if heavy:  # put it back where it was taken, open, back out
            return _retreat(t, res, T_pre, gap, put_back=T_g0)
        return res
    if t.shaft_touched:
        res.reason = "gripper_shaft_collision"
        return res
    if slipped() or not (t.parts_touching(0) & t.parts_touching(1)) & {pid}:
        res.reason = "slip_or_drop"
        if _light(t, load_kg):
            # it fell out in the lift: the wrist weighs nothing, the robot tries again
            res.detail = _weighed(t, load_kg, " after the lift")
            return _retreat(t, res, T_pre, gap, put_back=T_g0)
        return res
    t.drop_others(pid)  # the pile has had its say; carrying and inserting involve the part only

    # the direction in the TCP frame that the carry turns straight down: the approach, or
    # for a grasp approached tilted about the jaw axis from the face normal (the estimate's
    # reorient_deg, to clear a bin wall) the face normal, so the hole's axis ends upright
    down_tcp = np.array([0.0, 0.0, 1.0])
    tilt = math.radians(float(G.get("reorient_deg") or 0.0))
    if tilt and not flipped:
        down_tcp = R.T @ Rotation.from_rotvec(-tilt * R[:, 0]).apply(approach)
    # --- second look: the held part imaged above the bin, A (and its axis) measured again ---
    if look is not None:
        T_look = g.pose()
        a_pred = transform_points(T_look, A_grip)
        seen = [(np.asarray(p["position_world"], dtype=np.float64), np.asarray(p["normal_world"], dtype=np.float64))
                for p in look(pid, t.part_pose(pid), g.boxes(), a_pred)]
        near = [(float(np.linalg.norm(p - a_pred)), p, n) for p, n in seen]
        near = [x for x in near if x[0] <= cfg.look_radius_m]
        if near:
            dist, p, n = min(near, key=lambda x: x[0])
            res.look_mm = 1000.0 * dist
            A_grip = transform_points(np.linalg.inv(T_look), p)
            down_tcp = -(T_look[:3, :3].T @ unit(n))

    # --- carry A over the shaft, gripper turned straight down ----------------------------
    R_down = downward_frame(T_g0[:3, :3]) @ _turn_onto(down_tcp, np.array([0.0, 0.0, 1.0]))
    # the heading about the vertical: the part's body (from A towards the TCP) pointing away
    # from the bin, so a long rod held by its bar does not lie back over the bin wall
    d = -(R_down @ A_grip)[:2]
    away = t.shaft_xy if np.linalg.norm(t.shaft_xy) > 1e-6 else np.array([1.0, 0.0])  # bin at the origin
    if np.linalg.norm(d) > 1e-3:
        psi = math.atan2(away[1], away[0]) - math.atan2(d[1], d[0])
        R_down = Rotation.from_euler("z", psi).as_matrix() @ R_down
    top = np.array([t.shaft_xy[0], t.shaft_xy[1], cfg.shaft_height_m])

    def tcp_for(a_target: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = R_down
        T[:3, 3] = a_target - R_down @ A_grip
        return T

    T_turn = tcp_for(transform_points(T_lift, A_grip))
    T_turn[2, 3] = max(T_turn[2, 3], T_lift[2, 3])
    above = top + np.array([0, 0, cfg.carry_height_m])
    T_above = tcp_for(above)
    # a pick-and-place retreat: the TCP rises clear of the bin's walls before it moves
    # sideways (a part held 10 cm above the floor would be dragged across a 12 cm wall)
    T_turn[2, 3] = max(T_turn[2, 3], T_above[2, 3], wall_top + cfg.clear_height_m)
    T_over = T_above.copy()
    T_over[2, 3] = max(T_above[2, 3], T_turn[2, 3])
    # rise before turning: the turn about the vertical swings a long part's far end round,
    # and below the wall top it swings it into the wall
    T_rise = T_lift.copy()
    T_rise[2, 3] = max(T_lift[2, 3], T_turn[2, 3])
    for T_target in (T_rise, T_turn, T_over, T_above):
        why = t.move(T_target, cfg.carry_speed_m_s, on_carry)
        if why:
            res.reason = why
            return res
    record("carry")
    if slipped():
        res.reason = "slip_or_drop"
        return res

    # --- lower onto the shaft ----------------------------------------------------------
    why = t.move(tcp_for(top + np.array([0, 0, cfg.hover_m])), cfg.carry_speed_m_s, on_carry)
    if why:
        res.reason = why
        return res
    T_p = t.part_pose(pid)
    c_hover = transform_points(T_p, hole.centre)
    res.hover_offset_m = float(np.linalg.norm(c_hover[:2] - top[:2]))
    res.a_hover_mm = 1000.0 * off_axis(transform_points(g.pose(), A_grip), T_p, hole)
    res.hover_tilt_deg = math.degrees(angle_between(T_p[:3, :3] @ np.asarray(hole.axis, dtype=np.float64),
                                                    [0, 0, 1], undirected=True))
    # the planner knows its gripper and the fixture: A goes no deeper than the gripper's
    # links (palm and pads, as held now, the spiral's reach added) clear the shaft's top
    # (a tilted palm or a pad near the ring reaches it), but at least insert_depth_m
    depth = cfg.insert_depth_m + cfg.lower_extra_m
    if cfg.shaft_clearance:
        clear = _shaft_clearance(g, tcp_for(top) @ np.linalg.inv(g.pose()), top,
                                 t.shaft_d / 2.0 + cfg.search_radius_m + 0.002)
        depth = max(cfg.insert_depth_m, min(depth, clear - 0.002))
    T_in = tcp_for(top - np.array([0, 0, depth]))

    def on_lower(p_cmd):
        # a force-limited insertion: the arm stops where the part (or gripper) is blocked
        if t.shaft_touched:
            return "gripper_shaft_collision"
        return "blocked" if t.pose_error(p_cmd) > cfg.track_tol_m else None

    if cfg.insert_force_n is None:
        why = t.move(T_in, cfg.lower_speed_m_s, on_lower)
        if why == "blocked":
            g.command(g.pose())
    else:
        _force_insert(t, T_in)
    t.step(int(0.2 / dt))
    record("lower")
    t.snapshot("insert", top)

    # --- judge -------------------------------------------------------------------------
    T_p = t.part_pose(pid)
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
    if t.shaft_touched:
        res.reason = "gripper_shaft_collision"
    elif inserted:
        res.success = True
    elif target_part == pid and target_hole is not None and target_hole != name:
        res.reason = "wrong_hole"
    else:
        res.reason = "missed_shaft"
    if res.reason == "missed_shaft":
        res.detail = _grip_words(res)
    return res


def _turn_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the least rotation taking unit direction ``a`` (3,) onto ``b`` (3,)."""
    a, b = unit(a), unit(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-9:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * unit(np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9
                                                                        else np.cross(a, [0, 1.0, 0]))).as_matrix()
    return Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix()


def _retreat(t: _Trial, res: TrialResult, T_pre: np.ndarray, gap_m: float,
             put_back: np.ndarray | None = None) -> TrialResult:
    """Lower what is held back to ``put_back`` (the grasp pose) when given, open to
    ``gap_m``, back out to ``T_pre`` (unmonitored, force-bounded as always), take the gripper
    away and let the pile settle; ``res.pile_after`` gets every part's pose."""
    pb, g = t.pb, t.grip
    if put_back is not None:
        t.move(put_back, t.cfg.lift_speed_m_s)
    g.hold_fingers(g.q_for_gap(gap_m))
    t.step(int(0.3 / t.cfg.timestep_s))
    t.move(T_pre, t.cfg.approach_speed_m_s)
    pb.removeBody(g.body, physicsClientId=t.cid)
    t.grip = None
    t.step(int(round(t.cfg.retreat_settle_s / t.cfg.timestep_s)))
    res.pile_after = {k: t.part_pose(k) for k in sorted(t.bodies)}
    return res


def _shaft_clearance(g: Gripper, T_move: np.ndarray, top: np.ndarray, radius_m: float) -> float:
    """How far (m) the gripper can go down from its pose after the rigid motion ``T_move``
    (4, 4) before a palm or pad point within ``radius_m`` of the vertical shaft axis through
    ``top`` (3,) reaches the shaft top's height; inf if none is that close."""
    u = np.linspace(-1.0, 1.0, 9)
    grid = np.stack(np.meshgrid(u, u, u, indexing="ij"), -1).reshape(-1, 3)
    grid = grid[np.abs(grid).max(axis=1) == 1.0]  # the box surfaces
    best = math.inf
    for T_box, half in g.boxes():
        pts = transform_points(T_move @ T_box, grid * np.asarray(half))
        near = np.linalg.norm(pts[:, :2] - top[:2], axis=1) < radius_m
        if near.any():
            best = min(best, float(pts[near, 2].min() - top[2]))
    return best


def _light(t: _Trial, load_kg: float) -> bool:
    """The wrist weighs less than ``payload_min_ratio`` parts: nothing held."""
    r = t.cfg.payload_min_ratio
    return r is not None and load_kg < r * t.part_mass_kg


def _heavy(t: _Trial, load_kg: float) -> bool:
    """The wrist weighs more than ``payload_ratio`` parts: something hangs on it."""
    r = t.cfg.payload_ratio
    return r is not None and load_kg > r * t.part_mass_kg


def _weighed(t: _Trial, load_kg: float, when: str = "") -> str:
    return f"the wrist weighed {1000 * load_kg:.0f} g{when} (the part: {1000 * t.part_mass_kg:.0f} g)"


def _weigh(t: _Trial) -> float:
    """Hold still for ``hold_s`` and weigh: the wrist's mean vertical force over the hold
    (the arm constraint's, a wrist force sensor) as kg, less the gripper's own mass."""
    cfg, gcfg = t.cfg, t.cfg.gripper
    fz = []
    for _ in range(int(round(cfg.hold_s / cfg.timestep_s))):
        t.step(1)
        fz.append(_wrist_fz(t))
    return float(np.mean(fz)) / 9.81 - (gcfg.palm_mass_kg + 2 * gcfg.finger_mass_kg)


def _wrist_f(t: _Trial) -> np.ndarray:
    """(3,) the force the arm holds the gripper (and its load) with, N."""
    return np.asarray(t.pb.getConstraintState(t.grip.constraint, physicsClientId=t.cid)[:3], dtype=np.float64)


def _wrist_fz(t: _Trial) -> float:
    """The vertical force the arm holds the gripper (and its load) up with, N."""
    return float(_wrist_f(t)[2])


def _force_insert(t: _Trial, T_in: np.ndarray) -> None:
    """Lower towards ``T_in`` as a force-controlled arm inserts: the wrist's load against
    its reading at hover is the contact force; once it exceeds ``contact_force_n`` the arm
    pushes down with ``insert_force_n`` (an admittance loop on z) while the TCP spirals
    out (``search_pitch_m`` a turn, at ``search_speed_m_s``, to ``search_radius_m``); it
    ends when the TCP is within 2 mm of ``T_in``'s height, the spiral is out, or
    ``search_time_s`` has passed. A light push keeps the rim's moment on the grip small
    (the pads hold the part by friction)."""
    cfg, g, dt = t.cfg, t.grip, t.cfg.timestep_s
    n_ref = max(1, int(0.1 / dt))
    ref = 0.0
    for _ in range(n_ref):
        t.step(1)
        ref += _wrist_fz(t) / n_ref
    pos0, quat = t.pb.getBasePositionAndOrientation(g.body, physicsClientId=t.cid)
    pos0 = np.asarray(pos0, dtype=np.float64)
    z_end = float(T_in[2, 3])
    z = float(pos0[2])
    f = 0.0
    # descend at lower_speed until the contact force rises
    while z > z_end:
        z = max(z_end, z - cfg.lower_speed_m_s * dt)
        g.command_pq([pos0[0], pos0[1], z], list(quat))
        t.step(1)
        f = 0.8 * f + 0.2 * (ref - _wrist_fz(t))
        if f > cfg.contact_force_n or t.shaft_touched:
            break
    if t.shaft_touched or f <= cfg.contact_force_n:
        t.step(int(0.1 / dt))
        return
    # contact: push with insert_force_n and spiral out until the part drops in
    gain = 0.004  # m/s per N of force error: an admittance loop, stable against the stiff contact
    theta, r = 0.0, 0.0
    for _ in range(int(round(cfg.search_time_s / dt))):
        f = 0.8 * f + 0.2 * (ref - _wrist_fz(t))
        z = max(z_end, z - gain * (cfg.insert_force_n - f) * dt)
        theta += cfg.search_speed_m_s * dt / max(r, cfg.search_pitch_m)
        r = cfg.search_pitch_m * theta / (2.0 * math.pi)
        if r > cfg.search_radius_m:
            break
        xy = pos0[:2] + r * np.array([math.cos(theta), math.sin(theta)])
        g.command_pq([float(xy[0]), float(xy[1]), z], list(quat))
        t.step(1)
        cur = t.pb.getBasePositionAndOrientation(g.body, physicsClientId=t.cid)[0]
        if t.shaft_touched or cur[2] < z_end + 0.002:
            break
    # the part went down the shaft: finish the stroke there; else stay where it gave up
    cur = np.asarray(t.pb.getBasePositionAndOrientation(g.body, physicsClientId=t.cid)[0])
    down = cur[2] < z_end + 0.002
    g.command_pq([float(cur[0]), float(cur[1]), z_end if down else float(cur[2])], list(quat))


def _grip_words(res: TrialResult) -> str:
    """One line on why a hole missed: where A was against the hole, how the part moved."""
    moved = ", ".join(f"{ph} {mm:.1f} mm/{deg:.1f}°" for ph, (mm, deg) in res.grip.items())
    return (f"hole {1000 * res.hover_offset_m:.1f} mm off the shaft axis at hover (A {res.a_hover_mm:.1f} mm "
            f"off the hole's axis; estimated A {res.a_est_mm:.1f} mm), tilt {res.hover_tilt_deg:.1f}° at hover, "
            f"{res.hole_tilt_deg:.1f}° at the end; "
            f"part in the grip since opening: {moved}")


_LINKS = {-1: "palm", 0: "finger", 1: "finger"}


def _path_into_cell(t: _Trial, T_pre: np.ndarray, T_grasp: np.ndarray) -> float | None:
    """How far along the straight approach from ``T_pre`` to ``T_grasp`` the open gripper
    (its palm and pads as boxes) first goes more than 2 mm into the bin or floor (metres; 0:
    at the pre-grasp pose), or None when the whole path is clear. The planner's check
    against the cell's known geometry, poses ``plan_step_m`` apart (with ``cfg.plan_path``;
    else the pre-grasp pose alone): shape queries only, nothing in the world is moved."""
    pb, cid = t.pb, t.cid
    T0_inv = np.linalg.inv(t.grip.pose())
    boxes = []
    for T_box, half in t.grip.boxes():
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
        boxes.append((shape, T0_inv @ T_box))  # the box in the TCP frame
    length = float(np.linalg.norm(T_grasp[:3, 3] - T_pre[:3, 3]))
    n = 1 + int(np.ceil(length / t.cfg.plan_step_m)) if t.cfg.plan_path else 1
    for s in np.linspace(0.0, 1.0, n):
        T = T_pre.copy()
        T[:3, 3] = (1.0 - s) * T_pre[:3, 3] + s * T_grasp[:3, 3]
        for shape, rel in boxes:
            pos, quat = matrix_to_pose(T @ rel)
            for b in sorted(t.static):
                if any(float(c[8]) < -0.002 for c in pb.getClosestPoints(
                        b, -1, 0.0, collisionShapeB=shape, collisionShapePositionB=pos,
                        collisionShapeOrientationB=quat, physicsClientId=cid)):
                    return float(s * length)
    return None
