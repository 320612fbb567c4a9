"""pybullet physics for bin scenes: a headless simulator, the bin, part bodies, settling.

Measured on this stack (docs/datagen.md): 240 Hz with 5 cm walls does not tunnel;
collision detection (hull pairs), not the solver, is the cost; the default collision
margin leaves parts ~1 mm above what they touch, so a small margin is set per body;
``removeBody`` does not free collision shapes, so every scene starts with
``resetSimulation``; ``deterministicOverlappingPairs=1`` makes contacts reproducible.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from funcbin.datagen.scene import matrix_to_quat, quat_to_matrix

log = logging.getLogger(__name__)


@dataclass
class SimParams:
    """Physics settings; the defaults are the measured ones (docs/datagen.md)."""

    time_step_s: float = 1.0 / 240.0
    solver_iterations: int = 30
    cone_friction: bool = False  # pybullet's cone friction costs ~40 % more per step
    gravity_m_s2: float = 9.81
    collision_margin_m: float = 1e-4
    lateral_friction: float = 0.5
    rolling_friction: float = 0.0
    spinning_friction: float = 0.0
    restitution: float = 0.0
    linear_damping: float = 0.1
    angular_damping: float = 0.1

    def __post_init__(self):
        if not 0 < self.time_step_s <= 1.0 / 60:
            raise ValueError("physics.sim.time_step_s: must be in (0, 1/60]; 1/240 is measured safe")
        if self.solver_iterations < 1:
            raise ValueError("physics.sim.solver_iterations: must be >= 1")
        if self.collision_margin_m < 0:
            raise ValueError("physics.sim.collision_margin_m: must be >= 0")


def load_part_body(
    client_id: int,
    collision_obj_path: str | Path,
    mass_kg: float,
    T_world_part: np.ndarray | None = None,
    com_m: np.ndarray | None = None,
    inertia_diag_kg_m2: np.ndarray | None = None,
    inertia_R: np.ndarray | None = None,
    params: SimParams | None = None,
    shape_id: int | None = None,
) -> int:
    """Create a dynamic body from a multi-hull OBJ (datagen.decompose.collision_obj).

    The OBJ is loaded as ``GEOM_MESH`` (one convex hull per ``o`` group, no 16-piece
    limit). ``T_world_part`` (4, 4) is the part frame's pose; ``com_m`` (3,), the centre of
    mass in the part frame, ``inertia_diag_kg_m2`` (3,) the principal moments about it and
    ``inertia_R`` (3, 3) the principal axes in the part frame (pybullet derives them from
    the shape's box when not given). Pass ``shape_id`` to reuse one collision shape for
    many bodies of the same part (saves parsing the OBJ again). Returns the body id.

    Beware: pybullet's get/resetBasePositionAndOrientation work on the *inertial* frame
    (``com_m``, ``inertia_R``), not the part frame; ``inertial_frame(com_m, inertia_R)``
    gives T_part_inertial so T_world_part = T_world_inertial @ inv(T_part_inertial)
    (``Sim.pose`` / ``Sim.set_pose`` do this). Without ``com_m``/``inertia_R`` the two agree.
    """
    import pybullet as p

    params = params or SimParams()
    if shape_id is None:
        shape_id = p.createCollisionShape(p.GEOM_MESH, fileName=str(collision_obj_path),
                                          physicsClientId=client_id)
        if shape_id < 0:
            raise RuntimeError(f"{collision_obj_path}: pybullet could not load the collision mesh")
    from funcbin import jitter

    T = jitter.pose(np.eye(4) if T_world_part is None else np.asarray(T_world_part, dtype=np.float64))
    kwargs = {}
    if com_m is not None:
        kwargs["baseInertialFramePosition"] = list(map(float, com_m))
    if inertia_R is not None:
        kwargs["baseInertialFrameOrientation"] = list(map(float, matrix_to_quat(inertia_R)))
    body = p.createMultiBody(
        baseMass=float(mass_kg),
        baseCollisionShapeIndex=shape_id,
        basePosition=list(map(float, T[:3, 3])),
        baseOrientation=list(map(float, matrix_to_quat(T[:3, :3]))),
        physicsClientId=client_id,
        **kwargs,
    )
    dyn = dict(
        lateralFriction=params.lateral_friction,
        rollingFriction=params.rolling_friction,
        spinningFriction=params.spinning_friction,
        restitution=params.restitution,
        linearDamping=params.linear_damping,
        angularDamping=params.angular_damping,
        collisionMargin=params.collision_margin_m,
    )
    if inertia_diag_kg_m2 is not None:
        dyn["localInertiaDiagonal"] = list(map(float, inertia_diag_kg_m2))
    p.changeDynamics(body, -1, physicsClientId=client_id, **dyn)
    return body


def inertial_frame(com_m=None, inertia_R=None) -> np.ndarray:
    """T_part_inertial (4, 4): the body's inertial frame in the part frame."""
    T = np.eye(4)
    if inertia_R is not None:
        T[:3, :3] = inertia_R
    if com_m is not None:
        T[:3, 3] = com_m
    return T


def mass_properties(part, density_kg_m3: float = 7800.0) -> dict:
    """Mass, centre of mass, principal inertia and axes of a part mesh (steel by default).

    Returns ``{"mass_kg", "com_m" (3,), "inertia_diag_kg_m2" (3,), "inertia_R" (3, 3)}``.
    A mesh that is not watertight falls back to its convex hull's properties.
    """
    mesh = part.mesh.copy()
    mesh.merge_vertices()  # labels duplicate vertices at label boundaries
    if not mesh.is_volume:
        log.warning("%s: mesh is not a closed volume; mass properties of its convex hull", part.name)
        mesh = mesh.convex_hull
    mesh.density = density_kg_m3
    mass = float(mesh.mass)
    com = np.asarray(mesh.center_mass, dtype=np.float64)
    inertia = np.asarray(mesh.moment_inertia, dtype=np.float64)  # about the centre of mass
    w, V = np.linalg.eigh(inertia)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return {"mass_kg": mass, "com_m": com, "inertia_diag_kg_m2": w, "inertia_R": V}


class Sim:
    """A headless pybullet world: ``with Sim(params) as sim: sim.reset(); ...``.

    ``reset()`` calls ``resetSimulation`` (freeing every shape, so worker memory stays
    flat) and re-applies the engine parameters.
    """

    def __init__(self, params: SimParams | None = None):
        import pybullet as p

        self.p = p
        self.params = params or SimParams()
        self.client = p.connect(p.DIRECT)
        self._shapes: dict[str, int] = {}
        self._inertial: dict[int, np.ndarray] = {}
        self.reset()

    def __enter__(self) -> Sim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            self.p.disconnect(physicsClientId=self.client)
        self.client = None

    def reset(self) -> None:
        p, c = self.p, self.client
        p.resetSimulation(physicsClientId=c)
        self._shapes = {}
        self._inertial = {}
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.params.time_step_s,
            numSolverIterations=self.params.solver_iterations,
            deterministicOverlappingPairs=1,
            enableConeFriction=int(self.params.cone_friction),
            numSubSteps=0,
            physicsClientId=c,
        )
        p.setGravity(0, 0, -self.params.gravity_m_s2, physicsClientId=c)

    def add_boxes(self, boxes) -> list[int]:
        """Static boxes ``[(centre (3,), half_extents (3,)), ...]`` (the bin). Returns body ids."""
        p, c = self.p, self.client
        ids = []
        for centre, half in boxes:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(map(float, half)),
                                           physicsClientId=c)
            b = p.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape,
                                  basePosition=list(map(float, centre)), physicsClientId=c)
            p.changeDynamics(b, -1, lateralFriction=self.params.lateral_friction,
                             restitution=self.params.restitution,
                             collisionMargin=self.params.collision_margin_m, physicsClientId=c)
            ids.append(b)
        return ids

    def shape(self, collision_obj_path: str | Path) -> int:
        """One collision shape per OBJ per scene, shared by all bodies of that part."""
        key = str(collision_obj_path)
        if key not in self._shapes:
            sid = self.p.createCollisionShape(self.p.GEOM_MESH, fileName=key, physicsClientId=self.client)
            if sid < 0:
                raise RuntimeError(f"{key}: pybullet could not load the collision mesh")
            self._shapes[key] = sid
        return self._shapes[key]

    def add_part(self, collision_obj_path, mass_props: dict, T_world_part: np.ndarray) -> int:
        body = load_part_body(
            self.client, collision_obj_path, mass_props["mass_kg"], T_world_part,
            com_m=mass_props.get("com_m"), inertia_diag_kg_m2=mass_props.get("inertia_diag_kg_m2"),
            inertia_R=mass_props.get("inertia_R"), params=self.params,
            shape_id=self.shape(collision_obj_path),
        )
        self._inertial[body] = inertial_frame(mass_props.get("com_m"), mass_props.get("inertia_R"))
        return body

    def remove(self, body: int) -> None:
        self.p.removeBody(body, physicsClientId=self.client)
        self._inertial.pop(body, None)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.client)

    def velocities(self, bodies) -> tuple[np.ndarray, np.ndarray]:
        """(N,) linear speeds m/s and (N,) angular speeds rad/s."""
        lin, ang = [], []
        for b in bodies:
            v, w = self.p.getBaseVelocity(b, physicsClientId=self.client)
            lin.append(np.linalg.norm(v))
            ang.append(np.linalg.norm(w))
        return np.asarray(lin), np.asarray(ang)

    def settle(self, bodies, max_steps: int = 1500, lin_tol_m_s: float = 0.005,
               ang_tol_rad_s: float = 0.05, window: int = 24, check_every: int = 4) -> tuple[int, bool]:
        """Step until every body has stayed below both speed thresholds for ``window`` steps.

        Returns ``(steps taken, settled)``; ``settled`` is False when ``max_steps`` was hit
        (a rocking pile) and the caller decides what to do with it.
        """
        bodies = list(bodies)
        if not bodies:
            return 0, True
        calm, steps = 0, 0
        while steps < max_steps:
            self.step(check_every)
            steps += check_every
            lin, ang = self.velocities(bodies)
            if np.all(lin < lin_tol_m_s) and np.all(ang < ang_tol_rad_s):
                calm += check_every
                if calm >= window:
                    return steps, True
            else:
                calm = 0
        return steps, False

    def pose(self, body: int) -> np.ndarray:
        """T_world_part (4, 4) of a body (its base frame is the part frame)."""
        pos, q = self.p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(q)
        T[:3, 3] = pos
        Ti = self._inertial.get(body)
        return T if Ti is None else T @ np.linalg.inv(Ti)

    def set_pose(self, body: int, T_world_part: np.ndarray) -> None:
        T = np.asarray(T_world_part, dtype=np.float64)
        Ti = self._inertial.get(body)
        if Ti is not None:
            T = T @ Ti
        self.p.resetBasePositionAndOrientation(body, list(map(float, T[:3, 3])),
                                               list(map(float, matrix_to_quat(T[:3, :3]))),
                                               physicsClientId=self.client)

    def max_penetration(self, bodies, distance_m: float = 0.0) -> tuple[float, tuple[int, int] | None]:
        """Deepest interpenetration between any two of ``bodies``, metres (>= 0), and the pair.

        From ``getClosestPoints``: a negative contact distance is a penetration depth.
        (Bodies are stepped at least once before, so their broadphase is current.)
        """
        worst, pair = 0.0, None
        bodies = list(bodies)
        p, c = self.p, self.client
        for i, a in enumerate(bodies):
            for b in bodies[i + 1:]:
                for pt in p.getClosestPoints(a, b, distance_m, physicsClientId=c):
                    d = -pt[8]
                    if d > worst:
                        worst, pair = d, (a, b)
        return worst, pair


@dataclass
class SettleParams:
    """When a pile counts as at rest, and what a pile that never rests is.

    A pile is settled once every part stays below ``lin_tol_m_s`` and ``ang_tol_rad_s``
    for ``window`` steps. A pile still moving at ``max_steps`` (a rocking pile) is kept
    when every part moves slower than ``rocking_factor`` times the thresholds (it rocks
    in place; its poses at the cap are written), otherwise it is drawn again.
    """

    max_steps: int = 720
    lin_tol_m_s: float = 0.01
    ang_tol_rad_s: float = 0.1
    window: int = 12
    check_every: int = 4
    rocking_factor: float = 5.0
    pick_max_steps: int = 480

    def __post_init__(self):
        for k in ("max_steps", "window", "check_every", "pick_max_steps"):
            if getattr(self, k) < 1:
                raise ValueError(f"physics.settle.{k}: must be >= 1")
        for k in ("lin_tol_m_s", "ang_tol_rad_s"):
            if getattr(self, k) <= 0:
                raise ValueError(f"physics.settle.{k}: must be > 0")
        if self.rocking_factor < 1:
            raise ValueError("physics.settle.rocking_factor: must be >= 1")


def settle_or_reason(sim: Sim, bodies, sp: SettleParams, max_steps: int | None = None) -> tuple[int, str | None]:
    """Settle ``bodies``; returns (steps, None) at rest or (steps, "unsettled")."""
    steps, ok = sim.settle(bodies, max_steps=max_steps or sp.max_steps, lin_tol_m_s=sp.lin_tol_m_s,
                           ang_tol_rad_s=sp.ang_tol_rad_s, window=sp.window, check_every=sp.check_every)
    if ok:
        return steps, None
    lin, ang = sim.velocities(bodies)
    if np.all(lin < sp.rocking_factor * sp.lin_tol_m_s) and np.all(ang < sp.rocking_factor * sp.ang_tol_rad_s):
        return steps, None
    return steps, "unsettled"


def spawn_clear(sim: Sim, body: int, others, R: np.ndarray, xy: np.ndarray, z0_m: float,
                gap_m: float, dz_m: float = 0.005, max_raise: int = 400) -> np.ndarray:
    """Place ``body`` at (xy, z) with rotation R, z the lowest value from ``z0_m`` up (in
    ``dz_m`` steps) where it is at least ``gap_m`` from every body in ``others``.

    Returns the pose (4, 4). Parts start apart, so no pile starts interpenetrating.
    """
    p, c = sim.p, sim.client
    T = np.eye(4)
    T[:3, :3] = R
    for i in range(max_raise):
        T[:3, 3] = (xy[0], xy[1], z0_m + i * dz_m)
        sim.set_pose(body, T)
        if not any(p.getClosestPoints(body, o, gap_m, physicsClientId=c) for o in others):
            return T.copy()
    return T.copy()


def pile_faults(sim: Sim, bodies, hull_vertices: np.ndarray, inner_size_m, wall_height_m: float,
                floor_tol_m: float = 0.002, wall_tol_m: float = 0.002,
                penetration_tol_m: float = 0.002) -> tuple[str | None, dict]:
    """Why a settled pile must not be written, or None; and the measured figures.

    ``hull_vertices`` (N, 3): the part's convex-hull vertices, part frame. Reasons:
    ``below_floor`` (a vertex below z = -floor_tol), ``left_bin`` (the part's origin
    outside the inner walls, a vertex inside a wall -- outside the inner walls by more
    than wall_tol below the wall top --, or the part wholly above the wall top; a rod
    leaning on the rim with its tip over the wall is in the bin),
    ``interpenetration`` (two parts overlap deeper than penetration_tol).
    """
    hx, hy = inner_size_m[0] / 2, inner_size_m[1] / 2
    min_z, max_out = np.inf, 0.0
    reason = None
    for b in bodies:
        T = sim.pose(b)
        v = hull_vertices @ T[:3, :3].T + T[:3, 3]
        min_z = min(min_z, float(v[:, 2].min()))
        below_top = v[:, 2] < wall_height_m - wall_tol_m
        out_v = np.maximum(np.abs(v[:, 0]) - hx, np.abs(v[:, 1]) - hy)
        out = float(max(out_v[below_top].max(initial=0.0), 0.0))
        max_out = max(max_out, out)
        origin_out = abs(T[0, 3]) > hx or abs(T[1, 3]) > hy
        if reason is None and v[:, 2].min() < -floor_tol_m:
            reason = "below_floor"
        if reason is None and (origin_out or out > wall_tol_m or v[:, 2].min() > wall_height_m):
            reason = "left_bin"
    pen, _ = sim.max_penetration(bodies)
    if reason is None and pen > penetration_tol_m:
        reason = "interpenetration"
    return reason, {"min_z_m": min_z, "max_outside_m": max_out, "max_penetration_m": pen}
