"""The trial's motion pieces: the cell camera's box depth, the self-locking grip, the carry
rising clear of the wall before it turns, the protective stop in the lift, the shaft
clearance of the gripper's lowest link."""

from __future__ import annotations

import numpy as np
import pytest
from test_assembly import BIN, _bar_and_ring, _estimate

from funcbin.assembly.trial import TrialConfig, TrialScene, run_trial


def test_box_depth_is_the_nearest_face_along_the_camera_axis():
    from funcbin.assembly.geometry import box_depth

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    T_cam = np.diag([1.0, -1.0, -1.0, 1.0])
    T_cam[2, 3] = 1.0  # 1 m above the origin, looking down
    box = np.eye(4)
    box[:3, 3] = [0.0, 0.0, 0.3]  # a 10 cm cube: top face 0.35 m above the floor
    d = box_depth(K, T_cam, 64, 48, [(box, [0.05, 0.05, 0.05])])
    assert d[24, 32] == pytest.approx(0.65) and np.isinf(d[0, 0])
    assert np.isfinite(d).sum() == pytest.approx((100 * 0.1 / 0.65) ** 2, rel=0.15)  # the top face, in pixels


@pytest.mark.parametrize("self_locking", [True, False])
def test_a_self_locking_grip_is_not_pushed_open_and_squeezes_with_the_grip_force(self_locking):
    # the 2F-85's drive is not back-drivable: fingers that stopped on a part stay where they
    # stopped under a load far above the grip force; a force-bounded position motor opens
    import pybullet as pb

    from funcbin.assembly.gripper import Gripper, GripperConfig

    cid = pb.connect(pb.DIRECT)
    try:
        cfg = GripperConfig(self_locking=self_locking)
        g = Gripper(cid, cfg, np.eye(4), cfg.stroke_m)
        box = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.0165, 0.01, 0.05], physicsClientId=cid)
        part = pb.createMultiBody(0, box, basePosition=[0, 0, -0.02], physicsClientId=cid)
        g.close()
        for _ in range(400):
            pb.stepSimulation(physicsClientId=cid)
        g.lock()
        for _ in range(50):
            pb.stepSimulation(physicsClientId=cid)
        assert g.gap() == pytest.approx(0.033, abs=1e-3)
        squeeze = np.mean([sum(c[9] for c in pb.getContactPoints(g.body, part, k, -1, physicsClientId=cid))
                           for k in (0, 1)])  # a pad's normal force, N
        assert squeeze == pytest.approx(cfg.grip_force_n, rel=0.1)  # bounded, not the stop's stiffness
        pb.removeBody(part, physicsClientId=cid)
        for _ in range(250):  # 5x the grip force pulls the pads apart (a levered, twisting part)
            for link, sign in ((0, -1.0), (1, 1.0)):
                pb.applyExternalForce(g.body, link, [sign * 5 * cfg.grip_force_n, 0, 0], [0, 0, 0],
                                      pb.LINK_FRAME, physicsClientId=cid)
            g.ratchet()
            pb.stepSimulation(physicsClientId=cid)
        if self_locking:
            assert g.gap() == pytest.approx(0.033, abs=1e-3)
            g.hold_fingers(g.q_for_gap(cfg.stroke_m))  # opening releases the lock
            for _ in range(250):
                pb.stepSimulation(physicsClientId=cid)
            assert g.gap() == pytest.approx(cfg.stroke_m, abs=1e-3)
        else:
            assert g.gap() > 0.05
    finally:
        pb.disconnect(cid)


@pytest.fixture(scope="module")
def long_rod(tmp_path_factory):
    from funcbin.datagen.decompose import collision_obj
    from funcbin.labels import load_part

    part = load_part("labels/parts/rod_D.ply")  # 22 cm long
    return part, str(collision_obj(part, tmp_path_factory.mktemp("hulls_d")))


@pytest.mark.parametrize("yaw_deg, y_m", [(210.0, 0.08), (150.0, -0.08)])
def test_a_long_rod_near_the_wall_rises_clear_of_it_before_its_heading_turns(long_rod, yaw_deg, y_m):
    # rod D lies 7 cm from a side wall with its hole towards the wall's end: the carry turns
    # its heading by 150 deg; turned while rising (rounds 1-5) its far end swings into the wall
    # (the part knocked out of the grip), turned above the wall top it goes over the shaft
    from scipy.spatial.transform import Rotation

    part, obj = long_rod
    lo, hi = np.asarray(part.mesh.bounds)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = [0.0, y_m, -lo[2] + 2e-4]
    x_bar, _, a_world = _bar_and_ring(part, T)
    g = T[:3, :3] @ [x_bar, 0.0, 0.0] + T[:3, 3]
    est = _estimate(g[:2], float(hi[2] - lo[2]), (T[:3, :3] @ [0.0, 1.0, 0.0]).tolist(), a_world)
    res = run_trial(TrialScene(part, obj, [(1, T)], BIN), est, TrialConfig())
    assert res.success, res
    assert res.grip["carry"][0] < 3.0  # mm: the part did not move in the grip


def test_a_lift_the_wrist_feels_caught_is_stopped_put_back_and_handed_back(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    est = _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world)
    # a free lift stays far below the 50 N protective stop (the first test goes over the
    # shaft); a robot whose stop is set below the lift's own acceleration stops at once
    res = run_trial(scene, est, TrialConfig(lift_force_limit_n=0.5))
    assert res.reason == "tangled_lift" and "protective stop" in res.detail
    assert res.pile_after is not None  # put back, opened, backed out: another attempt can follow
    assert np.linalg.norm(res.pile_after[1][:3, 3] - T[:3, 3]) < 0.01


def test_the_gripper_clears_the_shaft_top_by_its_lowest_link_near_the_axis():
    # the planner's depth limit for the insertion: a gripper pointing down, TCP (fingertips)
    # 10 cm up, shaft top at 6 cm, its axis 45 mm off along y. Within 2 cm of the axis only
    # the palm's edge (3 cm out; its underside 4 cm above the tips): 8 cm to go; within 4 cm
    # a pad (11 mm out) too: 4 cm
    import pybullet as pb

    from funcbin.assembly.gripper import Gripper, GripperConfig
    from funcbin.assembly.motion import shaft_clearance as _shaft_clearance

    cid = pb.connect(pb.DIRECT)
    try:
        T = np.diag([1.0, -1.0, -1.0, 1.0])
        T[:3, 3] = [0.0, 0.0, 0.10]
        g = Gripper(cid, GripperConfig(), T, 0.04)
        top = np.array([0.0, 0.045, 0.06])
        assert _shaft_clearance(g, np.eye(4), top, 0.02) == pytest.approx(0.08, abs=1e-4)
        assert _shaft_clearance(g, np.eye(4), top, 0.04) == pytest.approx(0.04, abs=1e-4)
        assert _shaft_clearance(g, np.eye(4), top + [0.0, 0.2, 0.0], 0.04) == np.inf
    finally:
        pb.disconnect(cid)
