"""estimator: known answers on analytic depth images of flat rods (camera looking down)."""


import numpy as np
import pytest

from funcbin import depth as fdepth
from funcbin.errors import UserError
from funcbin.estimator import synthetic as S
from funcbin.estimator.config import EstimatorConfig, load_config
from funcbin.estimator.estimate import estimate
from funcbin.io import dumps_json
from funcbin.labels import taxonomy

K = S.camera_K()


def _scene(rods):
    depth, inst, lab, hole_of, hole_cls = S.render_rods(rods, K)
    masks, objects = S.rod_masks(rods, inst, lab, hole_of, hole_cls)
    return depth, inst, lab, masks, objects


def _pixel(p_cam):
    u, v = fdepth.project(np.asarray(p_cam, dtype=float)[None], K)[0]
    return int(v), int(u)


def _hole_owner(a, rods):
    """(rod number, distance m) of the hole centre nearest to A."""
    d = [min(np.linalg.norm(a - r.big_centre), np.linalg.norm(a - r.small_centre)) for r in rods]
    return int(np.argmin(d)) + 1, float(min(d))


ROD = S.FlatRod(centre_xy=(-0.05, 0.01), yaw_rad=0.3, z_top_m=0.785)


def test_flat_rod_A_at_big_hole_centre_and_G_across_the_bar():
    depth, inst, lab, masks, objects = _scene([ROD])
    est = estimate(depth, K, masks, EstimatorConfig())
    assert est["method"] == "function" and len(est["candidates"]) == 1
    c = est["candidates"][0]
    a = np.array(c["A"]["position_cam"])
    # the big hole's centre on the ring's top face, within 1.5 mm
    assert np.linalg.norm(a - ROD.big_centre) < 1.5e-3
    g = np.array(c["G"]["position_cam"])
    assert lab[_pixel(g)] == S.BAR and inst[_pixel(g)] == 1
    # on the bar between the rings, near its middle (visible bar: 40..90 mm from the big end)
    along = (g - ROD.big_centre) @ ROD.axis
    assert 0.05 < along < 0.08
    # jaws across the bar (its top face's long axis), not the nearest of 8 orientations
    angle_to_axis = np.degrees(np.arccos(abs(np.cos(c["G"]["jaw_angle_rad"] - ROD.yaw_rad))))
    assert angle_to_axis > 89.0
    # G centred across the bar (the jaws centre what they close on)
    across = np.array([-ROD.axis[1], ROD.axis[0], 0.0])
    assert abs((g - ROD.big_centre) @ across) < 1.0e-3
    # the tips go past G by the room Graspability found: down to the floor (15 mm below
    # the top face) less the 2 mm tip clearance
    assert abs(c["G"]["insertion_m"] - 0.013) < 1.0e-3
    # approach straight down onto the face seen from above (camera +z)
    assert c["grasp_confidence"] > 0.9 and c["grasping_index"] == 0


def test_world_frame_outputs_follow_T_world_cam():
    depth, _, _, masks, _ = _scene([ROD])
    # camera 0.8 m above the floor looking down: x_w = x_c, y_w = -y_c, z_w = 0.8 - z_c
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.8], [0, 0, 0, 1]])
    c = estimate(depth, K, masks, EstimatorConfig(), T_world_cam=T)["candidates"][0]
    a_w = np.array(c["A"]["position_world"])
    big = ROD.big_centre
    assert np.allclose(a_w, [big[0], -big[1], 0.8 - big[2]], atol=1.5e-3)
    assert np.allclose(c["G"]["approach_world"], [0, 0, -1], atol=1e-3)
    jaw = np.array(c["G"]["jaw_axis_world"])
    assert abs(jaw @ [1, 0, 0]) ** 2 + abs(jaw @ [0, 1, 0]) ** 2 == pytest.approx(1, abs=1e-6)
    # angles: the gripper frame's z is the approach; from the Euler angles back again
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", c["G"]["angles_rad"]).as_matrix()
    assert np.allclose(R[:, 2], c["G"]["approach_world"], atol=1e-5)
    assert np.allclose(R[:, 0], jaw, atol=1e-5)


def test_every_class_gives_one_candidate_per_hole_and_small_hole_centre_is_right():
    depth, _, _, masks, _ = _scene([ROD])
    est = estimate(depth, K, masks, EstimatorConfig(action_classes=[]))
    assert len(est["candidates"]) == 2
    got = sorted(np.linalg.norm(np.array(c["A"]["position_cam"]) - ROD.small_centre) for c in est["candidates"])
    assert got[0] < 1.5e-3  # one of them at the small hole's centre


@pytest.mark.parametrize(
    "rods",
    [
        # side by side, rings touching
        [S.FlatRod((-0.08, -0.04), 0.0, 0.785), S.FlatRod((-0.08, 0.04), 0.0, 0.785)],
        # head to tail: each big ring touches the other's small ring
        [S.FlatRod((-0.08, -0.04), 0.0, 0.785), S.FlatRod((0.04, 0.04), np.pi, 0.785)],
    ],
)
def test_two_touching_rods_pairs_stay_within_one_part(rods):
    depth, inst, _, masks, _ = _scene(rods)
    est = estimate(depth, K, masks, EstimatorConfig(action_classes=[]))
    assert len(est["candidates"]) == 4
    for c in est["candidates"]:
        owner, dist = _hole_owner(np.array(c["A"]["position_cam"]), rods)
        assert dist < 1.5e-3
        assert inst[_pixel(c["G"]["position_cam"])] == owner == c["part_id"]


def test_object_recog_term_separates_a_ring_touching_another_bar():
    # rod 2's big ring touches rod 1's bar from the side (a T): both bars are next to
    # that ring with the same normal, so only object_recog (w3) tells them apart
    r1 = S.FlatRod((-0.10, 0.0), 0.0, 0.785)
    r2 = S.FlatRod((-0.035, 0.055), np.pi / 2, 0.785)
    rods = [r1, r2]
    depth, inst, _, masks, objects = _scene(rods)
    cfg = load_config(None, weights={"w1": 1.0, "w2": 5.0, "w3": 1.0})
    est = estimate(depth, K, masks, cfg, objects=objects)
    # rod 1's bar has rod 2's ring in its jaws' sweep wherever the jaws close across it:
    # no candidate there; rod 2's ring pairs with rod 2's bar, not the touching one
    assert len(est["candidates"]) == 1
    for c in est["candidates"]:
        owner, dist = _hole_owner(np.array(c["A"]["position_cam"]), rods)
        assert dist < 1.5e-3
        assert inst[_pixel(c["G"]["position_cam"])] == owner
        assert c["pair_score"] > 6.9  # normals + distance + same object


def test_baseline_grasps_near_a_ring_where_the_function_method_takes_the_bar():
    # Fig. 7: in a pile the bar of rod 1 lies between two higher parts (blocks 10 mm
    # above it, 15 mm from its sides) while its rings stick out; rod 2 lies free
    r1, r2 = S.FlatRod((-0.05, 0.0), 0.0, 0.785), S.FlatRod((0.05, 0.1), 0.0, 0.785)
    rods = [r1, r2]
    depth, inst, lab, hole_of, hole_cls = S.render_rods(rods, K)
    for side in (1, -1):
        lab[S.add_block(depth, inst, K, (0.015, side * 0.04), (0.05, 0.02), 0.775)] = 0
    masks, objects = S.rod_masks(rods, inst, lab, hole_of, hole_cls)
    base = estimate(depth, K, masks, EstimatorConfig(method="baseline"), objects=objects)
    func = estimate(depth, K, masks, EstimatorConfig(), objects=objects)
    assert base["method"] == "baseline" and all(c["pair_score"] is None for c in base["candidates"])
    b1 = next(c for c in base["candidates"] if c["part_id"] == 1)
    g = np.array(b1["G"]["position_cam"])
    # the baseline's Graspability peak over the whole of rod 1 is on a ring, by a hole
    assert lab[_pixel(g)] in (S.BIG_RING, S.SMALL_RING)
    assert min(
        np.linalg.norm(g - r1.big_centre) - r1.big_outer_m,
        np.linalg.norm(g - r1.small_centre) - r1.small_outer_m,
    ) < 0
    # the function method grasps only grasping regions, and takes the free rod first
    assert func["candidates"][0]["part_id"] == 2
    for c in func["candidates"]:
        assert lab[_pixel(c["G"]["position_cam"])] == S.BAR
    # hole detection: the most visible hole of the part
    a = np.array(b1["A"]["position_cam"])
    assert np.linalg.norm(a - r1.big_centre) < 1.5e-3
    with pytest.raises(UserError, match="object masks"):
        estimate(depth, K, masks, EstimatorConfig(method="baseline"))


def test_same_input_same_bytes_and_depth_encodings():
    depth, _, _, masks, _ = _scene([ROD])
    cfg = EstimatorConfig()
    a = dumps_json(estimate(depth, K, masks, cfg))
    assert a == dumps_json(estimate(depth, K, masks, cfg))
    # uint16 millimetres and the paper's 8-bit images (eq. 1) give the same hole, within a step
    mm = estimate(fdepth.m_to_mm(depth), K, masks, cfg)["candidates"][0]
    assert np.linalg.norm(np.array(mm["A"]["position_cam"]) - ROD.big_centre) < 2e-3
    cfg8 = load_config(None, depth_u8={"p_min_m": 0.7, "p_max_m": 0.9})
    u8 = fdepth.encode_u8(depth, 0.7, 0.9)
    c8 = estimate(u8, K, masks, cfg8)["candidates"][0]
    a8 = np.array(c8["A"]["position_cam"])
    step = 0.2 / 255
    assert np.linalg.norm(a8[:2] - ROD.big_centre[:2]) < 2e-3
    assert abs(a8[2] - ROD.big_centre[2]) < step


def test_an_open_ring_gives_no_action_region_unless_its_hole_mask_is_used():
    # a thin part lying across the big ring breaks it: no hole is enclosed (4.2.2); the
    # paper's rule then gives no action region; with action_from_masks the hole mask
    # (a model's or the dataset's) is measured on the ring around it
    depth, _, _, masks, _ = _scene([ROD])
    ring = next(m for m in masks if m["category"] == "action_assist_big_end")
    cut = ring["mask"].copy()
    rows = np.nonzero(cut.any(axis=1))[0]
    cut[rows[len(rows) // 2] - 2 : rows[len(rows) // 2] + 2, :] = False
    broken = [dict(m, mask=cut) if m is ring else m for m in masks]
    assert _no_estimate(estimate(depth, K, broken, EstimatorConfig(open_ring_fallback=False)), "no action region")
    # by default the hole mask still gives a candidate, a last resort (open_ring_fallback)
    c = estimate(depth, K, broken, EstimatorConfig())["candidates"][0]
    assert np.linalg.norm(np.array(c["A"]["position_cam"]) - ROD.big_centre) < 1.5e-3
    on = EstimatorConfig(action_from_masks=True)
    c = estimate(depth, K, broken, on)["candidates"][0]
    assert np.linalg.norm(np.array(c["A"]["position_cam"]) - ROD.big_centre) < 1.5e-3
    # a model's ring mask with its hole filled in: the hole mask gives the action region
    filled = [dict(m, mask=m["mask"] | next(h["mask"] for h in masks if h["category"] == "action_big_end"))
              if m is ring else m for m in masks]
    c = estimate(depth, K, filled, on)["candidates"][0]
    assert np.linalg.norm(np.array(c["A"]["position_cam"]) - ROD.big_centre) < 1.5e-3
    # without hole masks the open ring gives nothing
    no_holes = [m for m in broken if m["function"] != "action"]
    assert _no_estimate(estimate(depth, K, no_holes, on), "no action region")


def _no_estimate(est: dict, why: str) -> bool:
    return est["candidates"] == [] and why in est["reason"]


def test_bad_input_is_one_clear_error():
    depth, _, _, masks, _ = _scene([ROD])
    small = [dict(m, mask=m["mask"][:240, :320]) for m in masks]
    with pytest.raises(UserError, match=r"masks\[0\]: mask is 240x320 but the depth image is 480x640"):
        estimate(depth, K, small, EstimatorConfig())
    # nothing to estimate is a result with its reason, not bad input
    no_grasp = [m for m in masks if m["function"] != "grasping"]
    assert _no_estimate(estimate(depth, K, no_grasp, EstimatorConfig()), "no grasping region")
    assert _no_estimate(estimate(depth, K, [], EstimatorConfig()), "no function masks")
    assert _no_estimate(estimate(depth, K, masks, EstimatorConfig(method="baseline"), objects=[]), "no object masks")
    with pytest.raises(UserError, match="empty scene"):
        estimate(np.zeros_like(depth), K, masks, EstimatorConfig())
    with pytest.raises(UserError, match="w3"):
        estimate(depth, K, masks, load_config(None, weights={"w3": 1.0}))


def test_config_errors_name_the_key(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text("method: magic\n")
    with pytest.raises(UserError, match="method"):
        load_config(p)
    p.write_text("gripper:\n  opening_mm: 85\n")
    with pytest.raises(UserError, match="gripper.opening_mm"):
        load_config(p)


def test_min_filter_graspability_equals_domae_binarised_levels():
    # Domae: binarise the depth at a level, convolve (filter2D) with the contact and
    # collision templates; graspable = contact at some level and no collision there.
    # The estimator's min filters must give the same map (at every region depth + min
    # insertion the test changes, so those levels are exhaustive).
    import cv2

    from funcbin.estimator.graspability import FREE_DEPTH_M, graspable_map

    rod = S.FlatRod((-0.02, 0.0), 0.4, 0.78)
    depth, _, lab, _, _ = S.render_rods([rod, S.FlatRod((0.02, 0.07), 2.0, 0.77)], K)
    rng = np.random.default_rng([6, 0])
    d = np.round(depth + rng.normal(0, 0.002, depth.shape), 3)[150:330, 250:470]  # mm steps
    region = (lab == S.BAR)[150:330, 250:470] & (rng.random(d.shape) > 0.05)
    d = d.astype(np.float32)
    d[rng.random(d.shape) < 0.02] = FREE_DEPTH_M  # no measurement
    gap, fw, ft, off, min_ins = 61, 11, 7, 34, 0.004
    ok, _, _ = graspable_map(d, region, gap, fw, ft, off, min_ins, 0.1)

    gap_k = np.ones((fw, gap), np.float32)
    fingers_k = np.zeros((fw, 2 * off + ft), np.float32)
    fingers_k[:, :ft] = fingers_k[:, 2 * off :] = 1
    cover = cv2.filter2D(region.astype(np.float32), -1, gap_k / gap_k.size, borderType=cv2.BORDER_CONSTANT)
    ref = np.zeros_like(ok)
    for level in np.unique(d[region]) + min_ins:
        contact = cv2.filter2D((region & (d <= level - min_ins + 1e-6)).astype(np.float32), -1, gap_k,
                               borderType=cv2.BORDER_CONSTANT) > 0.5
        collide = cv2.filter2D((d < level - 1e-6).astype(np.float32), -1, fingers_k,
                               borderType=cv2.BORDER_CONSTANT) > 0.5
        ref |= contact & ~collide
    ref &= cover >= 0.1 - 1e-6
    assert ref.sum() > 200  # the bar is graspable somewhere
    assert np.array_equal(ok, ref)


def test_shipped_configs_load():
    from pathlib import Path

    files = sorted((Path(__file__).parent.parent / "configs" / "estimator").glob("*.yaml"))
    assert {f.name for f in files} >= {"default.yaml", "paper.yaml", "baseline.yaml"}
    cfgs = {f.stem: load_config(f) for f in files}
    assert cfgs["default"] == EstimatorConfig()  # the file spells out the defaults
    assert cfgs["paper"].weights.w3 == 1.0 and cfgs["baseline"].method == "baseline"


def test_obliquely_seen_holes_are_left_out():
    # a flat rod near the image corner is seen 25 deg off its normal: kept at the
    # default 60 deg, left out at 20 deg (the paper's failure: surfaces not facing the sensor)
    rod = S.FlatRod((-0.33, -0.22), 0.0, 0.785)
    depth, _, _, masks, _ = _scene([rod])
    c = estimate(depth, K, masks, EstimatorConfig())["candidates"][0]
    assert np.linalg.norm(np.array(c["A"]["position_cam"]) - rod.big_centre) < 1.5e-3
    assert _no_estimate(estimate(depth, K, masks, EstimatorConfig(max_tilt_deg=20.0)), "no action region")


def test_model_detections_become_masks_with_taxonomy_functions():
    from funcbin.estimator.sources import model_masks, model_objects

    depth, _, _, masks, objects = _scene([ROD])
    cats = {c["name"]: c for c in taxonomy.categories("connecting_rod")}

    class FakePredictor:  # what infer.load returns: categories + __call__(depth) -> dict
        categories = [{"id": c["id"], "name": c["name"]} for c in cats.values()]

        def __call__(self, d, score_threshold=0.0):  # the filter is kept too: a predictor may not apply it
            ms = [m for m in masks if m["function"] != "action"] + [{"category": "grasping", "mask": masks[0]["mask"]}]
            return {
                "labels": np.array([cats[m["category"]]["id"] for m in ms]),
                "scores": np.array([0.9] * (len(ms) - 1) + [0.3]),  # the last one is below min_score
                "masks": np.stack([m["mask"].astype(np.float32) * 0.8 for m in ms]),
                "boxes": np.zeros((len(ms), 4)),
            }

    got = model_masks(FakePredictor(), depth, 0.5, 0.5)
    assert [(m["function"], m["region_class"]) for m in got] == [
        ("grasping", None), ("action_assist", "big_end"), ("action_assist", "small_end")]
    assert all(m["part_id"] is None and m["mask"].dtype == bool for m in got)
    c = estimate(depth, K, got, EstimatorConfig())["candidates"][0]
    assert np.linalg.norm(np.array(c["A"]["position_cam"]) - ROD.big_centre) < 1.5e-3
    assert c["part_id"] is None
    objs = model_objects(FakePredictor(), depth, 0.5, 0.95)
    assert objs == []


def test_oracle_masks_decode_compressed_and_uncompressed_rle():
    from pycocotools import mask as mask_utils

    from funcbin.estimator.sources import _decode

    rng = np.random.default_rng([3, 0])
    m = rng.random((7, 5)) > 0.6
    m[0, 0] = False
    rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    assert np.array_equal(_decode(rle), m)
    # uncompressed: run lengths in column-major order, starting with a run of zeros
    flat = m.flatten(order="F").astype(np.int64)
    edges = np.flatnonzero(np.diff(flat)) + 1
    counts = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist()
    if flat[0]:
        counts = [0] + counts
    got = _decode({"size": [7, 5], "counts": counts})
    assert got.shape == (7, 5) and got.dtype == bool and np.array_equal(got, m)


def test_bolt_without_action_assist_takes_its_action_mask_directly():
    # a bolt lying flat: head (grasping) 20 x 20 mm, shank (action) 40 x 12 mm beside it
    depth = np.full((480, 640), 0.8, np.float32)
    inst = np.zeros(depth.shape, np.int32)
    head = S.add_block(depth, inst, K, (0.0, 0.0), (0.02, 0.02), 0.78)
    shank = S.add_block(depth, inst, K, (0.03, 0.0), (0.04, 0.012), 0.786)
    cats = {c["name"]: c for c in taxonomy.categories("bolt")}
    masks = [
        {"category": n, "function": cats[n]["function"], "region_class": cats[n]["region_class"],
         "mask": m, "score": 1.0, "part_id": 1}
        for n, m in (("grasping", head), ("action", shank))
    ]
    c = estimate(depth, K, masks, EstimatorConfig())["candidates"][0]
    # A: the shank's tip (its end away from the head), on its axis: below the visible top by
    # up to the shank's half width; the axis out of the tip
    a = np.asarray(c["A"]["position_cam"])
    assert abs(a[0] - 0.05) < 1.5e-3 and abs(a[1]) < 1e-3 and 0.786 < a[2] < 0.786 + 0.006
    assert np.asarray(c["A"]["axis_cam"]) @ np.array([1.0, 0.0, 0.0]) > 0.99
    assert head[_pixel(c["G"]["position_cam"])]


def test_a_classless_familys_hole_mask_is_a_hole_not_the_floor_behind_it():
    # a plate-like family: rings and holes with no region class (a model gives both masks)
    depth, inst, lab, masks, objects = _scene([ROD])
    plain = [dict(m, region_class=None, category=m["function"]) for m in masks]
    est = estimate(depth, K, plain, EstimatorConfig(action_classes=[]))
    assert est["candidates"]
    for c in est["candidates"]:
        a = np.array(c["A"]["position_cam"])
        # on the ring's top plane at a hole's centre; the hole's own pixels see the floor
        # 15 mm lower, which is no action point
        assert _hole_owner(a, [ROD])[1] < 0.003, a
