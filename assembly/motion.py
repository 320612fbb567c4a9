"""The robot's primitives a trial is played with: the planner's path check, backing out,
weighing at the wrist, the force-controlled insertion, and how far the gripper clears the
shaft (assembly/phases.py plays them)."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from funcbin.assembly.geometry import matrix_to_pose, transform_points, unit
from funcbin.assembly.gripper import Gripper
from funcbin.assembly.trial import TrialResult
from funcbin.assembly.trial_world import TrialWorld


def turn_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the least rotation taking unit direction ``a`` (3,) onto ``b`` (3,)."""
    a, b = unit(a), unit(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-9:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * unit(np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9
                                                                        else np.cross(a, [0, 1.0, 0]))).as_matrix()
    return Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix()


def retreat(t: TrialWorld, res: TrialResult, T_pre: np.ndarray, gap_m: float,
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


def shaft_clearance(g: Gripper, T_move: np.ndarray, top: np.ndarray, radius_m: float) -> float:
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


def too_light(t: TrialWorld, load_kg: float) -> bool:
    """The wrist weighs less than ``payload_min_ratio`` parts: nothing held."""
    r = t.cfg.payload_min_ratio
    return r is not None and load_kg < r * t.part_mass_kg


def too_heavy(t: TrialWorld, load_kg: float) -> bool:
    """The wrist weighs more than ``payload_ratio`` parts: something hangs on it."""
    r = t.cfg.payload_ratio
    return r is not None and load_kg > r * t.part_mass_kg


def weighed(t: TrialWorld, load_kg: float, when: str = "") -> str:
    return f"the wrist weighed {1000 * load_kg:.0f} g{when} (the part: {1000 * t.part_mass_kg:.0f} g)"


def weigh(t: TrialWorld) -> float:
    """Hold still for ``hold_s`` and weigh: the wrist's mean vertical force over the hold
    (the arm constraint's, a wrist force sensor) as kg, less the gripper's own mass."""
    cfg, gcfg = t.cfg, t.cfg.gripper
    fz = []
    for _ in range(int(round(cfg.hold_s / cfg.timestep_s))):
        t.step(1)
        fz.append(wrist_fz(t))
    return float(np.mean(fz)) / 9.81 - (gcfg.palm_mass_kg + 2 * gcfg.finger_mass_kg)


def wrist_f(t: TrialWorld) -> np.ndarray:
    """(3,) the force the arm holds the gripper (and its load) with, N."""
    return np.asarray(t.pb.getConstraintState(t.grip.constraint, physicsClientId=t.cid)[:3], dtype=np.float64)


def wrist_fz(t: TrialWorld) -> float:
    """The vertical force the arm holds the gripper (and its load) up with, N."""
    return float(wrist_f(t)[2])


def force_insert(t: TrialWorld, T_in: np.ndarray) -> None:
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
        ref += wrist_fz(t) / n_ref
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
        f = 0.8 * f + 0.2 * (ref - wrist_fz(t))
        if f > cfg.contact_force_n or t.shaft_touched:
            break
    if t.shaft_touched or f <= cfg.contact_force_n:
        t.step(int(0.1 / dt))
        return
    # contact: push with insert_force_n and spiral out until the part drops in
    gain = 0.004  # m/s per N of force error: an admittance loop, stable against the stiff contact
    theta, r = 0.0, 0.0
    for _ in range(int(round(cfg.search_time_s / dt))):
        f = 0.8 * f + 0.2 * (ref - wrist_fz(t))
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


def grip_words(res: TrialResult) -> str:
    """One line on why a hole missed: where A was against the hole, how the part moved."""
    moved = ", ".join(f"{ph} {mm:.1f} mm/{deg:.1f}°" for ph, (mm, deg) in res.grip.items())
    return (f"hole {1000 * res.hover_offset_m:.1f} mm off the shaft axis at hover (A {res.a_hover_mm:.1f} mm "
            f"off the hole's axis; estimated A {res.a_est_mm:.1f} mm), tilt {res.hover_tilt_deg:.1f}° at hover, "
            f"{res.hole_tilt_deg:.1f}° at the end; "
            f"part in the grip since opening: {moved}")


LINKS = {-1: "palm", 0: "finger", 1: "finger"}


def path_into_cell(t: TrialWorld, T_pre: np.ndarray, T_grasp: np.ndarray) -> float | None:
    """How far along the straight approach from ``T_pre`` to ``T_grasp`` the open gripper
    (its palm and pads as boxes) first goes more than 2 mm into the bin or floor (metres; 0:
    at the pre-grasp pose), or None when the whole path is clear. The planner's check
    against the cell's known geometry, poses ``plan_step_m`` apart: shape queries only,
    nothing in the world is moved."""
    pb, cid = t.pb, t.cid
    T0_inv = np.linalg.inv(t.grip.pose())
    boxes = []
    for T_box, half in t.grip.boxes():
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
        boxes.append((shape, T0_inv @ T_box))  # the box in the TCP frame
    length = float(np.linalg.norm(T_grasp[:3, 3] - T_pre[:3, 3]))
    n = 1 + int(np.ceil(length / t.cfg.plan_step_m))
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


def carry_waypoints(T_lift: np.ndarray, T_turn: np.ndarray, T_above: np.ndarray, clear_z: float) -> list[np.ndarray]:
    """TCP poses from the lift to above the shaft: rise, turn, over, above.

    ``T_turn``: the carry's orientation where the lift ended; ``T_above``: the pose over
    the shaft; ``clear_z``: the TCP height clear of the bin's walls. A pick-and-place
    retreat: the TCP rises clear of the walls before it moves sideways (a part held 10 cm
    above the floor would be dragged across a 12 cm wall), and rises before turning (the
    turn about the vertical swings a long part's far end round, below the wall top into it).
    """
    T_turn = T_turn.copy()
    T_turn[2, 3] = max(T_turn[2, 3], T_lift[2, 3], T_above[2, 3], clear_z)
    T_over = T_above.copy()
    T_over[2, 3] = max(T_above[2, 3], T_turn[2, 3])
    T_rise = T_lift.copy()
    T_rise[2, 3] = max(T_lift[2, 3], T_turn[2, 3])
    return [T_rise, T_turn, T_over, T_above]


def insert_depth(cfg, g: Gripper, T_top: np.ndarray, top: np.ndarray, shaft_d: float) -> float:
    """How far below the shaft's top A is lowered. The planner knows its gripper and the
    fixture: A goes no deeper than the gripper's links (palm and pads, as held now, the
    spiral's reach added) clear the shaft's top (a tilted palm or a pad near the ring
    reaches it), but at least ``insert_depth_m``. ``T_top``: the TCP with A at the top."""
    depth = cfg.insert_depth_m + cfg.lower_extra_m
    clear = shaft_clearance(g, T_top @ np.linalg.inv(g.pose()), top, shaft_d / 2.0 + cfg.search_radius_m + 0.002)
    return max(cfg.insert_depth_m, min(depth, clear - 0.002))
