"""The world of one running trial: a pybullet client with the bin, the shaft, the settled
pile and the gripper, and what the phases ask of it (move, step, poses, contacts).

:class:`TrialWorld` is built by ``run_trial`` (assembly/trial.py) and played by
``phases.Play``; the motion primitives of assembly/motion.py act on it.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from funcbin.assembly import world
from funcbin.assembly.geometry import (
    transform_points,
    unit,
)
from funcbin.assembly.gripper import Gripper
from funcbin.assembly.trial import (
    TrialConfig,
    TrialScene,
    assembly_target,
    part_holes,
    shaft_position,
)
from funcbin.labels.geometry import Peg

log = logging.getLogger(__name__)


class TrialWorld:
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
        self.shaft_xy = shaft_position(cfg, scene.bin)
        # what goes onto the fixture: (region name, Hole) onto the shaft, or (name, Peg) into a socket
        self.target = assembly_target(part)
        if not isinstance(self.target[1], Peg):
            self.shaft_d = float(part.meta["shaft_diameter_m"])
            self.shaft = world.add_shaft(cid, self.shaft_xy, self.shaft_d, cfg.shaft_height_m)
        else:  # the gripper must clear the socket block's top (shaft_d: its width)
            self.shaft_d = world.SOCKET_OUTER_M
            self.shaft = world.add_socket(cid, self.shaft_xy, float(part.meta["socket_diameter_m"]),
                                          cfg.shaft_height_m)
        from funcbin.datagen.physics import mass_properties

        mass = mass_properties(part, cfg.part_density_kg_m3)["mass_kg"]
        self.part_mass_kg = float(mass)
        self.bodies: dict[int, int] = {}
        shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(scene.collision_obj),
                                        physicsClientId=cid)  # one shape, shared by every body
        for pid, T in scene.poses:
            self.bodies[int(pid)] = world.add_part(cid, scene.collision_obj, mass, T,
                                                   cfg.part_friction, shape)
            # parts start asleep (Bullet wakes what is touched): the same physics, faster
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
