"""estimator: a part held on a round head with a peg beside it (a bolt lying in the bin) on
analytic depth images -- the pads close over the part's own shank, and grasps that would
close on the head obliquely are refused when ``max_turn_deg`` asks."""

import math
from pathlib import Path

import numpy as np

from funcbin.estimator import synthetic as S
from funcbin.estimator.config import EstimatorConfig, Gripper
from funcbin.estimator.estimate import estimate
from funcbin.estimator.graspability import graspability_peaks

K = S.camera_K()
FLOOR_M = 0.80
# the built-in bolt lying on the floor: a 19 mm head 8 mm long, a 12 mm shank 40 mm long
# whose top is 3.5 mm below the head's
HEAD_TOP_M, SHANK_TOP_M = FLOOR_M - 0.019, FLOOR_M - 0.0155
BOLT_GRIPPER = Gripper(opening_m=0.04, min_insertion_m=0.011)
X0 = 0.08  # the head 8 cm right of the optical axis: the view ray through it leans 6 deg


def _bolt(neighbour: bool = False):
    """(depth, head mask, shank mask): a bolt along the camera's x, head at x = X0; with
    ``neighbour`` another shank lies across the bolt's line 26 mm beside the head, where a
    finger closing across the bolt goes down."""
    depth = np.full((480, 640), FLOOR_M, np.float32)
    inst = np.zeros(depth.shape, np.int32)
    head = S.add_block(depth, inst, K, (X0, 0.0), (0.008, 0.019), HEAD_TOP_M)
    shank = S.add_block(depth, inst, K, (X0 + 0.024, 0.0), (0.040, 0.012), SHANK_TOP_M)
    if neighbour:
        S.add_block(depth, inst, K, (X0, 0.026), (0.06, 0.012), SHANK_TOP_M)
    return depth, head, shank


def test_the_pads_close_across_a_bolts_head_over_its_own_shank():
    cfg = EstimatorConfig(gripper=BOLT_GRIPPER)
    depth, head, shank = _bolt()
    across = math.pi / 2  # the jaws close along the image's y: across the bolt
    # the closing pads sweep a band 22 mm wide along the bolt: over the head's 8 mm and the
    # shank beside it, only 3.5 mm lower; counted as an obstacle, nothing is graspable there
    alone = graspability_peaks(depth, K, head, cfg.gripper, cfg.graspability, 1, jaw_angle_rad=across)
    assert not alone or alone[0].fallback
    # the shank is the same part, narrower than the head: the pads may pass over it
    own = graspability_peaks(depth, K, head, cfg.gripper, cfg.graspability, 1, jaw_angle_rad=across,
                             own_mask=shank)
    assert own and not own[0].fallback
    assert abs(own[0].jaw_angle_rad - across) < 1e-6
    # past the head's equator: tips at least min_insertion below the top, above the floor
    assert own[0].tip_depth_m - HEAD_TOP_M >= BOLT_GRIPPER.min_insertion_m
    assert own[0].tip_depth_m <= FLOOR_M + 1e-6  # float32 depth


def _masks(head, shank):
    return [{"category": "grasping", "function": "grasping", "region_class": None, "mask": head, "score": 1.0,
             "part_id": 1},
            {"category": "action", "function": "action", "region_class": None, "mask": shank, "score": 1.0,
             "part_id": 1}]


def test_a_lone_bolt_is_grasped_across_its_head_and_its_tip_is_a():
    depth, head, shank = _bolt()
    est = estimate(depth, K, _masks(head, shank), EstimatorConfig(gripper=BOLT_GRIPPER, max_turn_deg=10.0))
    assert est["candidates"], est.get("reason")
    c = est["candidates"][0]
    assert abs(c["G"]["jaw_angle_rad"] - math.pi / 2) < 0.05  # across the bolt (along the image's y)
    assert abs(c["G"]["turn_rad"]) < 1e-6
    # A: the shank's far end, on its axis (6 mm below the crest), the axis out of the tip
    a = np.asarray(c["A"]["position_cam"])
    assert abs(a[0] - (X0 + 0.044)) < 1.5e-3 and abs(a[1]) < 1.5e-3
    assert np.asarray(c["A"]["axis_cam"])[0] > 0.99


def test_max_turn_deg_refuses_grasps_that_close_on_the_head_obliquely():
    depth, head, shank = _bolt(neighbour=True)
    masks = _masks(head, shank)
    # the neighbour is under a finger across the bolt: only oblique jaws are graspable
    loose = estimate(depth, K, masks, EstimatorConfig(gripper=BOLT_GRIPPER))
    assert loose["candidates"]
    assert all(abs(c["G"]["turn_rad"]) > math.radians(10) for c in loose["candidates"])
    strict = estimate(depth, K, masks, EstimatorConfig(gripper=BOLT_GRIPPER, max_turn_deg=10.0))
    assert strict["candidates"] == []
    assert "max_turn_deg" in strict["reason"]


def test_approach_view_goes_along_the_optical_axis_where_the_face_leans():
    depth, head, shank = _bolt()
    # the patch of a round head the plane is fitted to leans: here 8.5 deg across the bolt
    v = np.nonzero(head)[0] + 0.5
    depth[head] += 0.15 * (v - v.mean()) / K[1, 1] * HEAD_TOP_M
    T = np.eye(4)  # world = camera: the *_world fields are the camera frame's
    face = estimate(depth, K, _masks(head, shank), EstimatorConfig(gripper=BOLT_GRIPPER), T)
    view = estimate(depth, K, _masks(head, shank), EstimatorConfig(gripper=BOLT_GRIPPER, approach="view"), T)
    g_face, g_view = face["candidates"][0]["G"], view["candidates"][0]["G"]
    lean = np.degrees(np.arccos(np.asarray(g_face["approach_world"]) @ [0.0, 0.0, 1.0]))
    assert 5.0 < lean < 12.0  # the face normal leans with the patch: one pad goes deeper
    # view: straight along the optical axis (an overhead camera's down), both pads level
    assert np.allclose(g_view["approach_world"], [0.0, 0.0, 1.0], atol=1e-6)
    assert abs(g_view["jaw_axis_world"][2]) < 1e-6


def test_estimate_eval_scores_a_bolts_a_against_its_shanks_tip():
    from funcbin.estimator.evaluate import frame_truth, score_candidate
    from funcbin.labels import load_part
    from funcbin.labels.geometry import assembly_peg
    from funcbin.paths import parts_dir

    _, peg = assembly_peg(load_part(parts_dir("") / "bolt.ply"))
    # the bolt 0.7 m in front of the camera, turned 90 deg about the optical axis
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.01, -0.02, 0.7]
    inst = np.zeros((480, 640), np.int32)
    fn = np.zeros_like(inst)
    inst[200:280, 280:360], fn[200:280, 280:360] = 1, 1  # G's pixel: the bolt's grasping region
    frame = {"scene": {"part_file": "labels/parts/bolt.ply"},
             "frame": {"parts": [{"id": 1, "T_cam_part": T.tolist(), "holes": []}]},
             "instance": inst, "function": fn, "K": K}
    truth = frame_truth(frame, Path("."), None)
    tip = T[:3, :3] @ peg.centre + T[:3, 3]
    assert len(truth["holes"]) == 1 and np.allclose(truth["holes"][0]["top"], tip)
    # A 2 mm beside the tip (across the shank) and 3 mm back along it
    side = np.cross(T[:3, :3] @ peg.axis, [0.0, 0.0, 1.0])
    a = tip + 0.002 * side / np.linalg.norm(side) - 0.003 * (T[:3, :3] @ peg.axis)
    c = {"G": {"position_cam": [0.0, 0.0, 0.7]}, "A": {"position_cam": a.tolist()}}
    m = score_candidate(c, truth)
    assert abs(m["a_err_mm"] - np.hypot(2.0, 3.0)) < 0.01
    assert abs(m["a_lat_mm"] - 2.0) < 0.01  # off the axis: what the socket cares about
    assert m["same_part"] and m["g_on_grasping"]


def test_a_models_masks_short_of_the_head_and_spilling_off_the_shank_still_work():
    depth, head, shank = _bolt()
    # as a model's: the head's mask a pixel short of the head where it meets the shank, the
    # shank's three pixels past its tip onto the floor 15.5 mm below its crest
    short_head = head.copy()
    short_head[:, np.nonzero(head.any(axis=0))[0].max()] = False
    fat_shank = shank.copy()
    for k in (1, 2, 3):
        fat_shank[:, k:] |= shank[:, :-k]
    cfg = EstimatorConfig(gripper=BOLT_GRIPPER, max_turn_deg=10.0)
    est = estimate(depth, K, _masks(short_head, fat_shank), cfg)
    # the head's missed rim is the same part: the pads still close across the bolt
    assert est["candidates"], est.get("reason")
    c = est["candidates"][0]
    assert abs(c["G"]["jaw_angle_rad"] - math.pi / 2) < 0.05 and abs(c["G"]["turn_rad"]) < 1e-6
    # the floor pixels are not the shank's: its tip within 1.5 mm, as from exact masks
    exact = estimate(depth, K, _masks(head, shank), cfg)["candidates"][0]["A"]["position_cam"]
    assert np.linalg.norm(np.subtract(c["A"]["position_cam"], exact)) < 1.5e-3


def test_shank_pixels_the_heads_mask_claims_too_are_the_heads():
    depth, head, shank = _bolt()
    cfg = EstimatorConfig(gripper=BOLT_GRIPPER, max_turn_deg=10.0)
    exact = estimate(depth, K, _masks(head, shank), cfg)["candidates"][0]["A"]["position_cam"]
    # as a model's overlapping masks: the shank's covers the head too, whose top is 3.5 mm
    # higher and 19 mm wide (taken for the shank's, A moves 1.9 mm)
    c = estimate(depth, K, _masks(head, shank | head), cfg)["candidates"][0]
    assert np.linalg.norm(np.subtract(c["A"]["position_cam"], exact)) < 1.0e-3
