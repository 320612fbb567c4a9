"""The trial's pybullet world: floor, bin, the fixed shaft, the parts of a settled pile.

Every builder takes the pybullet client id explicitly. The floor's top is z = 0 and the
bin is centred on the origin (CONTRACTS.md world frame).
"""

from __future__ import annotations

import numpy as np

from funcbin.assembly.geometry import pose_to_matrix


def new_client(timestep_s: float, solver_iterations: int) -> int:
    """A headless (DIRECT) pybullet client with gravity and reproducible contacts."""
    import pybullet as pb

    cid = pb.connect(pb.DIRECT)
    reset(cid, timestep_s, solver_iterations)
    return cid


def reset(cid: int, timestep_s: float, solver_iterations: int) -> None:
    """Empty the world (frees collision shapes too) and set the physics parameters."""
    import pybullet as pb

    pb.resetSimulation(physicsClientId=cid)
    pb.setPhysicsEngineParameter(
        fixedTimeStep=timestep_s, numSolverIterations=solver_iterations,
        deterministicOverlappingPairs=1, physicsClientId=cid,
    )
    pb.setGravity(0, 0, -9.81, physicsClientId=cid)


def add_static_box(cid: int, half_extents, position, rgba=(0.6, 0.6, 0.6, 1), friction=0.5) -> int:
    import pybullet as pb

    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=cid)
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=list(rgba),
                               physicsClientId=cid)
    body = pb.createMultiBody(0, col, vis, basePosition=list(position), physicsClientId=cid)
    pb.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=cid)
    return body


def add_floor(cid: int, friction: float) -> int:
    """A 4 x 4 m static slab whose top is z = 0."""
    return add_static_box(cid, [2.0, 2.0, 0.05], [0, 0, -0.05], rgba=(0.85, 0.85, 0.85, 1),
                          friction=friction)


def add_bin(cid: int, bin_spec: dict, friction: float) -> list[int]:
    """Static wall boxes of ``bin_spec`` ({"inner_size_m", "wall_height_m", "wall_thickness_m"}),
    the same boxes datagen settles its piles in (``datagen.scene.bin_boxes``; the floor box is
    left out, the world floor is under everything)."""
    from funcbin.datagen.scene import bin_boxes

    boxes = bin_boxes(bin_spec["inner_size_m"], bin_spec["wall_height_m"],
                      bin_spec.get("wall_thickness_m", 0.05))
    return [add_static_box(cid, half, centre, rgba=(0.45, 0.5, 0.6, 1), friction=friction)
            for centre, half in boxes[1:]]


def add_shaft(cid: int, xy, diameter_m: float, height_m: float) -> int:
    """A fixed vertical cylinder standing on the floor at ``xy``, top at z = height_m."""
    import pybullet as pb

    r = diameter_m / 2.0
    col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=height_m, physicsClientId=cid)
    vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=height_m,
                               rgbaColor=[0.8, 0.55, 0.1, 1], physicsClientId=cid)
    body = pb.createMultiBody(0, col, vis, basePosition=[float(xy[0]), float(xy[1]), height_m / 2],
                              physicsClientId=cid)
    pb.changeDynamics(body, -1, lateralFriction=0.3, physicsClientId=cid)
    return body


SOCKET_OUTER_M = 0.04  # the socket block's width (a bolt's trials: 12.5 mm walls round a 15 mm bore)


def add_socket(cid: int, xy, bore_m: float, height_m: float, outer_m: float = SOCKET_OUTER_M) -> int:
    """A fixed block standing on the floor at ``xy``, top at z = height_m, with a square bore
    ``bore_m`` wide through it (four boxes round the bore: a round peg narrower than the
    bore goes in), ``outer_m`` wide outside."""
    import pybullet as pb

    h, b, o = height_m / 2.0, bore_m / 2.0, outer_m / 2.0
    w = (o - b) / 2.0  # half the wall's thickness
    halves = [[w, o, h], [w, o, h], [b, w, h], [b, w, h]]
    centres = [[b + w, 0, 0], [-b - w, 0, 0], [0, b + w, 0], [0, -b - w, 0]]
    col = pb.createCollisionShapeArray([pb.GEOM_BOX] * 4, halfExtents=halves, collisionFramePositions=centres,
                                       physicsClientId=cid)
    vis = pb.createVisualShapeArray([pb.GEOM_BOX] * 4, halfExtents=halves, visualFramePositions=centres,
                                    rgbaColors=[[0.8, 0.55, 0.1, 1]] * 4, physicsClientId=cid)
    body = pb.createMultiBody(0, col, vis, basePosition=[float(xy[0]), float(xy[1]), h], physicsClientId=cid)
    pb.changeDynamics(body, -1, lateralFriction=0.3, physicsClientId=cid)
    return body


def add_part(cid: int, obj_path: str, mass_kg: float, T_world_part, friction: float,
             shape_id: int | None = None) -> int:
    """A rigid part from a multi-hull OBJ (``datagen.decompose.collision_obj``), through
    ``datagen.physics.load_part_body`` so it has the dataset's contact parameters.

    No inertial-frame offset is passed: pybullet reports a body's *inertial* frame from
    ``getBasePositionAndOrientation``, and parts are centred on their centre of mass, so the
    body frame stays the part frame and ``body_pose`` is ``T_world_part``.
    """
    from funcbin.datagen.physics import SimParams, load_part_body

    params = SimParams(lateral_friction=friction)
    return load_part_body(cid, obj_path, mass_kg, np.asarray(T_world_part, dtype=np.float64),
                          params=params, shape_id=shape_id)


def body_pose(cid: int, body: int) -> np.ndarray:
    import pybullet as pb

    pos, quat = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
    return pose_to_matrix(pos, quat)
