"""A parallel-jaw gripper modelled on the Robotiq 2F-85, as a pybullet multi-body.

Frame (the tool centre point, TCP): origin midway between the two fingertips, z along
the approach (out of the palm, towards the part), x along the jaw axis (the fingers
close along x), y = z cross x. The fingers span z in [-pad_length, 0]; the palm box
sits above them. Each finger is a prismatic link; q = 0 is fully open (gap = stroke),
q = stroke / 2 is closed (gap 0).

The base is moved by a JOINT_FIXED constraint to the world whose pivot is changed each
step with a bounded ``maxForce``: a gripper that runs into something stops (and the
trial sees it) instead of teleporting through it. Fingers close under POSITION_CONTROL
with a bounded force, so the grip force, not a kinematic clamp, holds the part; a gear
constraint links the two fingers (q0 == q1) as the real gripper's linkage does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from funcbin.assembly.geometry import matrix_to_pose, pose_to_matrix


@dataclass
class GripperConfig:
    """Robotiq 2F-85-like sizes (metres, kilograms, newtons)."""

    stroke_m: float = 0.085  # widest gap between the pads
    pad_width_m: float = 0.022  # along y
    pad_thickness_m: float = 0.010  # along x (the jaw axis)
    pad_length_m: float = 0.040  # along z (the approach)
    palm_size_m: tuple[float, float, float] = (0.12, 0.06, 0.08)  # x, y, z of the palm box
    palm_mass_kg: float = 0.9
    finger_mass_kg: float = 0.2  # light fingers under a big force sink into the part (solver mass ratio)
    grip_force_n: float = 40.0  # per finger; 2F-85 range 20-235 N
    close_speed_m_s: float = 0.1  # per finger
    base_max_force_n: float = 300.0  # bound on the arm's push/pull (the constraint)
    pad_friction: float = 1.0  # rubber pads
    pad_spinning_friction: float = 0.01  # torque per newton about the contact normal (pad area)
    # the 2F-85's drive is not back-drivable: once the fingers stop on a part they hold where
    # they stopped (a load cannot push them open), while the motor's squeeze stays the bounded
    # grip force and can still close them further; False: a force-bounded position motor that
    # a levered or twisting part pushes open (rounds 1-5)
    self_locking: bool = True
    # Bullet friction anchors on the pads: the contact's friction point stays where the pad
    # first gripped (static friction) instead of being re-found each step, where a part
    # touched at one point creeps and pivots out of the pads (a plate held by its edges
    # falls out in the lift without them). False: as the rods' trials were measured
    friction_anchor: bool = False

    def __post_init__(self):
        if not 0.01 <= self.stroke_m <= 0.3:
            raise ValueError(f"gripper.stroke_m: {self.stroke_m} out of range [0.01, 0.3]")
        for name in ("pad_width_m", "pad_thickness_m", "pad_length_m", "grip_force_n",
                     "close_speed_m_s", "base_max_force_n", "palm_mass_kg", "finger_mass_kg"):
            if getattr(self, name) <= 0:
                raise ValueError(f"gripper.{name}: must be > 0, got {getattr(self, name)}")
        if len(self.palm_size_m) != 3 or min(self.palm_size_m) <= 0:
            raise ValueError(f"gripper.palm_size_m: three positive sizes, got {list(self.palm_size_m)}")


class Gripper:
    """A built gripper in one pybullet client: ``body``, finger joints 0 and 1, constraint."""

    def __init__(self, client, cfg: GripperConfig, T_world_tcp: np.ndarray, opening_m: float):
        import pybullet as pb

        self.pb = pb
        self.cid = client
        self.cfg = cfg
        c = cfg
        px, py, pz = c.palm_size_m
        palm_z = -(c.pad_length_m + pz / 2.0)
        palm_col = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=[px / 2, py / 2, pz / 2], collisionFramePosition=[0, 0, palm_z],
            physicsClientId=client,
        )
        palm_vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=[px / 2, py / 2, pz / 2], visualFramePosition=[0, 0, palm_z],
            rgbaColor=[0.25, 0.25, 0.28, 1], physicsClientId=client,
        )
        half = [c.pad_thickness_m / 2, c.pad_width_m / 2, c.pad_length_m / 2]
        fcol = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
        fvis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.1, 0.1, 0.1, 1],
                                    physicsClientId=client)
        x0 = c.stroke_m / 2 + c.pad_thickness_m / 2
        zc = -c.pad_length_m / 2
        pos, quat = matrix_to_pose(T_world_tcp)
        self.body = pb.createMultiBody(
            baseMass=c.palm_mass_kg,
            baseCollisionShapeIndex=palm_col,
            baseVisualShapeIndex=palm_vis,
            basePosition=pos,
            baseOrientation=quat,
            linkMasses=[c.finger_mass_kg, c.finger_mass_kg],
            linkCollisionShapeIndices=[fcol, fcol],
            linkVisualShapeIndices=[fvis, fvis],
            linkPositions=[[-x0, 0, zc], [x0, 0, zc]],
            linkOrientations=[[0, 0, 0, 1], [0, 0, 0, 1]],
            linkInertialFramePositions=[[0, 0, 0], [0, 0, 0]],
            linkInertialFrameOrientations=[[0, 0, 0, 1], [0, 0, 0, 1]],
            linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC, pb.JOINT_PRISMATIC],
            linkJointAxis=[[1, 0, 0], [-1, 0, 0]],
            physicsClientId=client,
        )
        for link in (0, 1):
            pb.changeDynamics(self.body, link, lateralFriction=c.pad_friction,
                              spinningFriction=c.pad_spinning_friction,
                              frictionAnchor=int(c.friction_anchor), physicsClientId=client)
        pb.changeDynamics(self.body, -1, lateralFriction=0.5, physicsClientId=client)
        pb.changeDynamics(self.body, -1, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING,
                          physicsClientId=client)
        self.constraint = pb.createConstraint(
            self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
            childFrameOrientation=quat, physicsClientId=client,
        )
        pb.changeConstraint(self.constraint, pos, quat, maxForce=c.base_max_force_n,
                            physicsClientId=client)
        # the 2F-85's fingers are linked: a gear keeps q0 == q1, so the pair cannot slide
        # sideways along the jaw axis under a tilted load (independent fingers do)
        self.gear = pb.createConstraint(self.body, 0, self.body, 1, pb.JOINT_GEAR, [1, 0, 0],
                                        [0, 0, 0], [0, 0, 0], physicsClientId=client)
        pb.changeConstraint(self.gear, gearRatio=-1, maxForce=20.0 * c.grip_force_n,
                            physicsClientId=client)
        self.locked_q: float | None = None  # the fingers' stop while self-locked (else None)
        q = self.q_for_gap(opening_m)
        for j in (0, 1):
            pb.resetJointState(self.body, j, q, physicsClientId=client)
        self.hold_fingers(q)

    # --- fingers -----------------------------------------------------------------
    def q_for_gap(self, gap_m: float) -> float:
        gap = float(np.clip(gap_m, 0.0, self.cfg.stroke_m))
        return (self.cfg.stroke_m - gap) / 2.0

    def gap(self) -> float:
        """Current gap between the pads, metres."""
        q = [self.pb.getJointState(self.body, j, physicsClientId=self.cid)[0] for j in (0, 1)]
        return float(self.cfg.stroke_m - q[0] - q[1])

    def hold_fingers(self, q: float) -> None:
        """Keep both fingers at joint position ``q`` (stiffly: opening / holding open); releases
        the self-lock."""
        if self.locked_q is not None:
            self._set_stop(-1.0)
            self.locked_q = None
        for j in (0, 1):
            self.pb.setJointMotorControl2(
                self.body, j, self.pb.POSITION_CONTROL, targetPosition=q,
                force=10.0 * self.cfg.grip_force_n, maxVelocity=0.2, physicsClientId=self.cid,
            )

    def close(self) -> None:
        """Start closing both fingers towards gap 0 with the bounded grip force."""
        for j in (0, 1):
            self.pb.setJointMotorControl2(
                self.body, j, self.pb.POSITION_CONTROL, targetPosition=self.cfg.stroke_m / 2,
                force=self.cfg.grip_force_n, maxVelocity=self.cfg.close_speed_m_s,
                physicsClientId=self.cid,
            )

    def lock(self) -> None:
        """The fingers have stopped on a part: with ``self_locking``, hold them where they are
        against opening (a one-sided joint stop, as stiff as a joint), the closing motor still
        squeezing with ``grip_force_n``; without it, nothing changes."""
        if self.cfg.self_locking:
            self.locked_q = self._q()
            self._set_stop(self.locked_q)

    def ratchet(self) -> None:
        """A self-locked drive that the squeeze closed further holds the new position."""
        if self.locked_q is not None:
            q = self._q()
            if q > self.locked_q + 2e-4:
                self.locked_q = q
                self._set_stop(q)

    def _q(self) -> float:
        states = self.pb.getJointStates(self.body, [0, 1], physicsClientId=self.cid)
        return float(min(states[0][0], states[1][0]))

    def _set_stop(self, q_min: float) -> None:
        # a joint limit [q_min, closed]; q_min < 0: no stop (the fingers unbounded, as built)
        lo, hi = (q_min, self.cfg.stroke_m / 2.0) if q_min >= 0 else (-1.0, 1.0)
        for j in (0, 1):
            self.pb.changeDynamics(self.body, j, jointLowerLimit=lo, jointUpperLimit=hi,
                                   physicsClientId=self.cid)

    def finger_speeds(self) -> tuple[float, float]:
        return tuple(
            float(self.pb.getJointState(self.body, j, physicsClientId=self.cid)[1]) for j in (0, 1)
        )

    def boxes(self) -> list[tuple[np.ndarray, list[float]]]:
        """The palm and both pads as ``(T_world_box (4, 4), half extents (3,))``, as they are now
        (what occludes a camera's view of the part held)."""
        c = self.cfg
        T_palm = self.pose() @ pose_to_matrix([0.0, 0.0, -(c.pad_length_m + c.palm_size_m[2] / 2.0)],
                                              [0, 0, 0, 1])
        out = [(T_palm, [s / 2.0 for s in c.palm_size_m])]
        half = [c.pad_thickness_m / 2, c.pad_width_m / 2, c.pad_length_m / 2]
        for j in (0, 1):
            st = self.pb.getLinkState(self.body, j, computeForwardKinematics=True, physicsClientId=self.cid)
            out.append((pose_to_matrix(st[4], st[5]), half))
        return out

    # --- base ----------------------------------------------------------------------
    def command(self, T_world_tcp: np.ndarray) -> None:
        """Set the arm's target TCP pose (the constraint pulls the base there, bounded)."""
        pos, quat = matrix_to_pose(T_world_tcp)
        self.pb.changeConstraint(self.constraint, pos, quat, maxForce=self.cfg.base_max_force_n,
                                 physicsClientId=self.cid)

    def command_pq(self, pos: list[float], quat: list[float]) -> None:
        """``command`` with the pose as pybullet (position, quaternion xyzw)."""
        self.pb.changeConstraint(self.constraint, pos, quat, maxForce=self.cfg.base_max_force_n,
                                 physicsClientId=self.cid)

    def pose(self) -> np.ndarray:
        """The TCP's current (4, 4) pose in world."""
        pos, quat = self.pb.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)
        return pose_to_matrix(pos, quat)

    def contacts(self, other: int | None = None) -> list[tuple[int, int, int, float]]:
        """Contact points of the gripper: (gripper link, other body, other link, normal force N)."""
        kw = {"bodyA": self.body, "physicsClientId": self.cid}
        if other is not None:
            kw["bodyB"] = other
        return [(c[3], c[2], c[4], float(c[9])) for c in self.pb.getContactPoints(**kw)]
