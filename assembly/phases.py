"""One trial's motion as phases: approach, close, lift, look, carry, lower, judge.

:class:`Play` holds what a trial knows as it goes (the grasp and pre-grasp poses, the held
part, A in the grip); each phase is a method that returns the :class:`TrialResult` that
ends the trial (a failure, the robot backing out) or None to go on. ``run_trial``
(assembly/trial.py) builds the world and plays it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from funcbin.assembly.geometry import (
    angle_between,
    downward_frame,
    gripper_frame,
    transform_points,
    unit,
)
from funcbin.assembly.gripper import Gripper
from funcbin.assembly.motion import (
    LINKS,
    carry_waypoints,
    force_insert,
    insert_depth,
    path_into_cell,
    retreat,
    too_heavy,
    too_light,
    turn_onto,
    weigh,
    weighed,
    wrist_f,
)
from funcbin.assembly.trial import TrialResult, grip_motion, judge, off_axis
from funcbin.assembly.trial_world import TrialWorld


class Play:
    """The motion of one trial on ``t`` (a built world) for ``estimate`` (a candidate with G
    and A) and ``look`` (the second look, or None); ``run()`` returns the result."""

    def __init__(self, t: TrialWorld, estimate: dict | None, look=None):
        self.t, self.cfg, self.estimate, self.look_fn = t, t.cfg, estimate, look

    def run(self) -> TrialResult:
        t, cfg = self.t, self.cfg
        t.step(int(round(cfg.settle_s / cfg.timestep_s)))
        est = self.estimate
        if not est or "G" not in est or "A" not in est:
            return TrialResult(False, "no_estimate")
        self._plan(est)
        for phase in (self.approach, self.close, self.lift, self.look, self.carry, self.lower):
            out = phase()
            if out is not None:
                return out
        return self.judge()

    # ------------------------------------------------------------------ the plan
    def _plan(self, est: dict) -> None:
        """Grasp and pre-grasp poses from G, the hole A aims at, the gripper spawned open."""
        t, cfg = self.t, self.cfg
        G = self.G = est["G"]
        self.g_pos = np.asarray(G["position_world"], dtype=np.float64)
        approach = unit(G.get("approach_world", [0.0, 0.0, -1.0]))
        self.flipped = bool(approach[2] > 0)
        if self.flipped:  # an outward surface normal: the gripper moves against it
            approach = -approach
        self.approach_dir = approach
        jaw = G.get("jaw_axis_world")
        if jaw is None:
            a = float(G.get("jaw_angle_rad", 0.0))
            jaw = [math.cos(a), math.sin(a), 0.0]
        self.R = gripper_frame(approach, jaw)
        self.A_world = np.asarray(est["A"]["position_world"], dtype=np.float64)
        target_part, target_hole = t.targeted_hole(self.A_world)
        self.res = TrialResult(False, "", target_part=target_part, target_hole=target_hole)
        T_grasp = np.eye(4)
        T_grasp[:3, :3] = self.R
        # how deep the tips go past G: the estimator's checked insertion when it gives one
        depth = float(G.get("insertion_m") or cfg.finger_depth_m)
        T_grasp[:3, 3] = self.g_pos + approach * depth
        T_pre = T_grasp.copy()
        T_pre[:3, 3] = T_grasp[:3, 3] - approach * cfg.pre_grasp_m
        self.T_grasp, self.T_pre = T_grasp, T_pre
        opening = G.get("opening_m")
        gcfg = cfg.gripper
        self.gap = gcfg.stroke_m if opening is None else min(gcfg.stroke_m, float(opening) + cfg.opening_margin_m)
        t.grip = Gripper(t.cid, gcfg, T_pre, self.gap)
        self.g = t.grip

    def _retreat(self, put_back: np.ndarray | None = None) -> TrialResult:
        return retreat(self.t, self.res, self.T_pre, self.gap, put_back=put_back)

    # ------------------------------------------------------------------ approach
    def _on_approach(self, p_cmd):
        t, res, cfg = self.t, self.res, self.cfg
        push: dict[tuple[int, int], float] = {}  # (gripper link, part id) -> N
        for lk, b, _, f in self.g.contacts():
            if b in t.static and b != t.shaft:
                res.detail = f"{LINKS[lk]} touched the {'floor' if b == t.floor else 'bin'}"
                return "approach_collision"
            if b in t.part_of_body:
                key = (lk, t.part_of_body[b])
                push[key] = push.get(key, 0.0) + f
        if sum(push.values()) > cfg.approach_force_limit_n:
            (lk, k), f = max(push.items(), key=lambda kv: kv[1])
            res.detail = (f"pushed the pile with {sum(push.values()):.0f} N "
                          f"(most: {LINKS[lk]} on part {k}, {f:.0f} N)")
            return "approach_collision"
        return None

    def approach(self) -> TrialResult | None:
        """The planner's check of the straight approach, then the approach, watched."""
        t, res, cfg, g = self.t, self.res, self.cfg, self.g
        res.tried_g = self.g_pos.tolist()
        into = path_into_cell(t, self.T_pre, self.T_grasp)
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
        why = t.move(self.T_grasp, cfg.approach_speed_m_s, self._on_approach)
        short = t.pose_error(self.T_grasp[:3, 3])
        if why or short > cfg.track_tol_m:
            t.snapshot("grasp", self.T_grasp[:3, 3])
            res.reason = "approach_collision"
            res.detail = res.detail or f"stopped {1000 * short:.0f} mm short of the grasp pose"
            return self._retreat()
        return None

    # ------------------------------------------------------------------ close
    def close(self) -> TrialResult | None:
        """Close on the part; which part is held, and where A is in the grip."""
        t, res, cfg, g = self.t, self.res, self.cfg, self.g
        dt = cfg.timestep_s
        T_g_open = g.pose()
        self.before = {k: np.linalg.inv(T_g_open) @ t.part_pose(k) for k in t.bodies}  # parts in the TCP frame
        g.close()
        n_close = int(round(cfg.close_time_s / dt))
        for i in range(n_close):
            t.step(1)
            if i > 20 and max(abs(v) for v in g.finger_speeds()) < 1e-3:
                break
        g.lock()  # the fingers stopped: a self-locking drive holds them there
        t.step(int(0.1 / dt))
        t.snapshot("grasp", self.T_grasp[:3, 3])
        held = t.parts_touching(0) & t.parts_touching(1)
        if g.gap() < cfg.min_gap_m or not held:
            return self._missed(held)
        pid = self.pid = min(held, key=lambda k: np.linalg.norm(t.part_pose(k)[:3, 3] - self.g_pos))
        res.grasped_part = pid
        self.T_g0 = g.pose()
        self.rel0 = np.linalg.inv(self.T_g0) @ t.part_pose(pid)
        # the robot carries A where it expects it once the pads have closed: they centre what
        # they close on (the estimate's shift_m along the jaw) and square a bar gripped
        # obliquely (turn_rad about the approach)
        G = self.G
        turn = float(G.get("turn_rad") or 0.0)
        axis = unit(G.get("approach_world", self.approach_dir))  # the estimate's own sign: turn_rad is about it
        A_held = self.A_world + float(G.get("shift_m") or 0.0) * self.R[:, 0]
        self.turn_vec = axis * turn
        A_held = self.g_pos + Rotation.from_rotvec(self.turn_vec).apply(A_held - self.g_pos)
        self.A_grip = transform_points(np.linalg.inv(self.T_g0), A_held)
        self.hole_name, self.hole = t.target
        res.a_est_mm = 1000.0 * off_axis(self.A_world, T_g_open @ self.before[pid], self.hole)
        self.record("close")
        self.z0 = {k: t.part_pose(k)[2, 3] for k in t.bodies if k != pid}
        return None

    def _missed(self, held: set) -> TrialResult:
        t, res, cfg, g = self.t, self.res, self.cfg, self.g
        res.reason = "missed_grasp"
        res.detail = ("the fingers closed on nothing" if g.gap() < cfg.min_gap_m
                      else "no part between both pads")
        # the finger position says the gripper closed on nothing; a gap held open by
        # something other than a part between both pads is not visible to the robot: it
        # lifts, and only the wrist's weighing at the top of the lift can tell
        if g.gap() < cfg.min_gap_m:
            return self._retreat()
        T_g0 = g.pose()
        T_lift = T_g0.copy()
        T_lift[2, 3] += cfg.lift_m
        t.move(T_lift, cfg.lift_speed_m_s)
        load_kg = weigh(t)
        res.detail += "; " + weighed(t, load_kg)
        if too_light(t, load_kg) or too_heavy(t, load_kg):  # the robot sees it holds nothing (or too much): back, try again
            return self._retreat(put_back=T_g0)
        return res

    def record(self, phase: str) -> None:
        """The held part's motion in the grip since the pads were open (TrialResult.grip)."""
        t = self.t
        self.res.grip[phase] = grip_motion(self.before[self.pid], np.linalg.inv(self.g.pose()) @ t.part_pose(self.pid))

    def slipped(self) -> bool:
        rel = np.linalg.inv(self.g.pose()) @ self.t.part_pose(self.pid)
        tol = self.cfg.slip_tol_m
        return tol is not None and float(np.linalg.norm(rel[:3, 3] - self.rel0[:3, 3])) > tol

    def _on_carry(self, p_cmd):
        t = self.t
        if t.shaft_touched:
            return "gripper_shaft_collision"
        if not (t.parts_touching(0) | t.parts_touching(1)) & {self.pid}:
            return "slip_or_drop"
        return None

    # ------------------------------------------------------------------ lift
    def _on_lift(self, p_cmd):
        if self.cfg.lift_force_limit_n is not None:
            self.felt = float(np.linalg.norm(wrist_f(self.t) - self.f_start))
            if self.felt > self.cfg.lift_force_limit_n:
                return "caught"
        return self._on_carry(p_cmd)

    def _dragged(self, k: int) -> bool:
        t = self.t
        b = t.bodies[k]
        return bool(t.pb.getContactPoints(bodyA=b, bodyB=t.bodies[self.pid], physicsClientId=t.cid)
                    or t.pb.getContactPoints(bodyA=b, bodyB=self.g.body, physicsClientId=t.cid))

    def _lifted_along(self) -> list[int]:
        t, cfg = self.t, self.cfg
        return [k for k in self.z0 if t.part_pose(k)[2, 3] - self.z0[k] > cfg.tangle_rise_m
                and self._dragged(k)]

    def lift(self) -> TrialResult | None:
        """Lift, weigh, and look for tangled neighbours and a slipping part."""
        t, res, cfg, g = self.t, self.res, self.cfg, self.g
        T_lift = self.T_lift = self.T_g0.copy()
        T_lift[2, 3] += cfg.lift_m
        self.f_start = wrist_f(t)
        self.felt = 0.0
        if t.move(T_lift, cfg.lift_speed_m_s, self._on_lift) == "caught":
            res.reason = "tangled_lift"
            res.detail = (f"the wrist felt {self.felt:.0f} N {1000 * (g.pose()[2, 3] - self.T_g0[2, 3]):.0f} mm "
                          f"into the lift (a protective stop)")
            return self._retreat(put_back=self.T_g0)  # put it back where it was taken, open, back out
        load_kg = weigh(t)
        self.record("lift")
        heavy = too_heavy(t, load_kg)
        risen = self._lifted_along()
        self.wall_top = float(t.scene.bin["wall_height_m"]) if t.scene.bin else 0.0
        if risen and not heavy:
            # a neighbour on the part the wrist does not feel (levered up, leaning on it): the arm
            # goes on up to the carry's height with the pile still there, and holds; one that is
            # dragged along is still on the part there, one that was only levered up has fallen off
            T_up = T_lift.copy()
            T_up[2, 3] = max(T_lift[2, 3], self.wall_top + cfg.clear_height_m)
            why = t.move(T_up, cfg.lift_speed_m_s, self._on_carry)
            if why:
                res.reason = why
                return res
            t.step(int(round(cfg.hold_s / cfg.timestep_s)))
            risen = self._lifted_along()
        if risen or heavy:
            res.reason = "tangled_lift"
            res.detail = (("lifted along: " + ", ".join(f"part {k}" for k in risen) + "; ") if risen else "")
            res.detail += weighed(t, load_kg)
            if heavy:  # put it back where it was taken, open, back out
                return self._retreat(put_back=self.T_g0)
            return res
        if t.shaft_touched:
            res.reason = "gripper_shaft_collision"
            return res
        if self.slipped() or not (t.parts_touching(0) & t.parts_touching(1)) & {self.pid}:
            res.reason = "slip_or_drop"
            if too_light(t, load_kg):
                # it fell out in the lift: the wrist weighs nothing, the robot tries again
                res.detail = weighed(t, load_kg, " after the lift")
                return self._retreat(put_back=self.T_g0)
            return res
        t.drop_others(self.pid)  # the pile has had its say; carrying and inserting involve the part only
        return None

    # ------------------------------------------------------------------ second look
    def look(self) -> TrialResult | None:
        """Which way is down for the carry; with the second look, A measured again in the grip."""
        t, G, R = self.t, self.G, self.R
        # the direction in the TCP frame that the carry turns straight down: the approach, or
        # for a grasp approached tilted about the jaw axis from the face normal (the estimate's
        # reorient_deg, to clear a bin wall) the face normal, so the hole's axis ends upright
        self.down_tcp = np.array([0.0, 0.0, 1.0])
        tilt = math.radians(float(G.get("reorient_deg") or 0.0))
        if tilt and not self.flipped:
            self.down_tcp = R.T @ Rotation.from_rotvec(-tilt * R[:, 0]).apply(self.approach_dir)
        axis = self.estimate["A"].get("axis_world")
        if axis is not None:  # a peg: the axis out of its tip (as the pads left it) turns straight down
            self.down_tcp = self.T_g0[:3, :3].T @ Rotation.from_rotvec(self.turn_vec).apply(unit(axis))
        if self.look_fn is None:
            return None
        T_look = self.g.pose()
        a_pred = transform_points(T_look, self.A_grip)
        seen = [(np.asarray(p["position_world"], dtype=np.float64), np.asarray(p["normal_world"], dtype=np.float64))
                for p in self.look_fn(self.pid, t.part_pose(self.pid), self.g.boxes(), a_pred)]
        near = [(float(np.linalg.norm(p - a_pred)), p, n) for p, n in seen]
        near = [x for x in near if x[0] <= self.cfg.look_radius_m]
        if near:
            dist, p, n = min(near, key=lambda x: x[0])
            self.res.look_mm = 1000.0 * dist
            self.A_grip = transform_points(np.linalg.inv(T_look), p)
            self.down_tcp = -(T_look[:3, :3].T @ unit(n))
        return None

    # ------------------------------------------------------------------ carry
    def tcp_for(self, a_target: np.ndarray) -> np.ndarray:
        """The TCP pose that puts A at ``a_target`` with the carry's orientation."""
        T = np.eye(4)
        T[:3, :3] = self.R_down
        T[:3, 3] = a_target - self.R_down @ self.A_grip
        return T

    def carry(self) -> TrialResult | None:
        """A over the shaft, the gripper turned straight down, clear of the bin's walls."""
        t, res, cfg = self.t, self.res, self.cfg
        R_down = downward_frame(self.T_g0[:3, :3]) @ turn_onto(self.down_tcp, np.array([0.0, 0.0, 1.0]))
        # the heading about the vertical: the part's body (from A towards the TCP) pointing away
        # from the bin, so a long rod held by its bar does not lie back over the bin wall
        d = -(R_down @ self.A_grip)[:2]
        away = t.shaft_xy if np.linalg.norm(t.shaft_xy) > 1e-6 else np.array([1.0, 0.0])  # bin at the origin
        if np.linalg.norm(d) > 1e-3:
            psi = math.atan2(away[1], away[0]) - math.atan2(d[1], d[0])
            R_down = Rotation.from_euler("z", psi).as_matrix() @ R_down
        self.R_down = R_down
        self.top = np.array([t.shaft_xy[0], t.shaft_xy[1], cfg.shaft_height_m])
        T_above = self.tcp_for(self.top + np.array([0, 0, cfg.carry_height_m]))
        T_turn = self.tcp_for(transform_points(self.T_lift, self.A_grip))
        waypoints = carry_waypoints(self.T_lift, T_turn, T_above, self.wall_top + cfg.clear_height_m)
        for T_target in waypoints:
            why = t.move(T_target, cfg.carry_speed_m_s, self._on_carry)
            if why:
                res.reason = why
                return res
        self.record("carry")
        if self.slipped():
            res.reason = "slip_or_drop"
            return res
        return None

    # ------------------------------------------------------------------ lower
    def _on_lower(self, p_cmd):
        # a force-limited insertion: the arm stops where the part (or gripper) is blocked
        if self.t.shaft_touched:
            return "gripper_shaft_collision"
        return "blocked" if self.t.pose_error(p_cmd) > self.cfg.track_tol_m else None

    def lower(self) -> TrialResult | None:
        """Hover, then lower onto the shaft (force-controlled with ``insert_force_n``)."""
        t, res, cfg, g, top, hole = self.t, self.res, self.cfg, self.g, self.top, self.hole
        why = t.move(self.tcp_for(top + np.array([0, 0, cfg.hover_m])), cfg.carry_speed_m_s, self._on_carry)
        if why:
            res.reason = why
            return res
        T_p = t.part_pose(self.pid)
        c_hover = transform_points(T_p, hole.centre)
        res.hover_offset_m = float(np.linalg.norm(c_hover[:2] - top[:2]))
        res.a_hover_mm = 1000.0 * off_axis(transform_points(g.pose(), self.A_grip), T_p, hole)
        res.hover_tilt_deg = math.degrees(angle_between(T_p[:3, :3] @ np.asarray(hole.axis, dtype=np.float64),
                                                        [0, 0, 1], undirected=True))
        T_in = self.tcp_for(top - np.array([0, 0, insert_depth(cfg, g, self.tcp_for(top), top, t.shaft_d)]))
        if cfg.insert_force_n is None:
            why = t.move(T_in, cfg.lower_speed_m_s, self._on_lower)
            if why == "blocked":
                g.command(g.pose())
        else:
            force_insert(t, T_in)
        t.step(int(0.2 / cfg.timestep_s))
        self.record("lower")
        t.snapshot("insert", top)
        return None

    # ------------------------------------------------------------------ judge
    def judge(self) -> TrialResult:
        """Inserted: the assembly hole over the shaft, deep enough, upright, the shaft untouched."""
        t = self.t
        return judge(self.res, t.part_pose(self.pid), self.top, self.hole, self.cfg, t.shaft_touched,
                     self.pid, self.hole_name)
