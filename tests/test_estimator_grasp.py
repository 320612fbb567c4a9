"""estimator: the grasp itself -- Graspability peaks and borders, the gripper's 3D path,
the squaring turn, the ranking of candidates, typed G and A -- on analytic depth images."""

import re

import numpy as np
import pytest
from test_estimator import ROD, K, _scene

from funcbin.errors import UserError
from funcbin.estimator import synthetic as S
from funcbin.estimator.config import EstimatorConfig, load_config
from funcbin.estimator.estimate import estimate


def test_path_hits_flags_gripper_points_inside_matter_and_outside_the_bin():
    from funcbin.estimator.config import EstimatorConfig
    from funcbin.estimator.grasp import gripper_points, path_hits

    K = np.array([[580.0, 0, 320], [0, 580.0, 240], [0, 0, 1]])
    depth = np.full((480, 640), 0.70)  # a flat floor 0.70 m from the camera
    cfg = EstimatorConfig(pre_grasp_m=0.06)
    a, j = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    # tips 1 cm above the floor, straight down: the whole path is free
    pts = gripper_points(np.array([0.0, 0.0, 0.69]), a, j, 0.085, cfg.gripper, 0.06)
    assert path_hits(pts, depth, K, cfg) == 0
    # tips 1 cm into the floor: the pads' lower points at the last poses are inside
    pts = gripper_points(np.array([0.0, 0.0, 0.71]), a, j, 0.085, cfg.gripper, 0.06)
    assert path_hits(pts, depth, K, cfg) > 0
    # tips 2 mm above the floor: free straight down, but tilted 60 deg about the jaw
    # axis the pads' corners (11 mm from the centre line) dip ~9.5 mm into the floor
    pts = gripper_points(np.array([0.0, 0.0, 0.698]), a, j, 0.085, cfg.gripper, 0.06)
    assert path_hits(pts, depth, K, cfg) == 0
    t = np.radians(60)
    a_t = np.array([0.0, np.sin(t), np.cos(t)])
    pts = gripper_points(np.array([0.0, 0.0, 0.698]), a_t, j, 0.085, cfg.gripper, 0.06)
    assert path_hits(pts, depth, K, cfg) > 0
    # the bin: camera looking down from 0.7 m above the floor at the world origin
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.70
    pts = gripper_points(np.array([0.0, 0.0, 0.65]), a, j, 0.085, cfg.gripper, 0.06)
    near_wall = EstimatorConfig(bin_inner_box_m=[[-0.2, -0.15, 0.0], [0.03, 0.15, 0.12]])
    wide = EstimatorConfig(bin_inner_box_m=[[-0.2, -0.15, 0.0], [0.2, 0.15, 0.12]])
    assert path_hits(pts, depth, K, wide, T) == 0
    assert path_hits(pts, depth, K, near_wall, T) > 0  # the palm (12 cm) overhangs x = 3 cm
    # tips 2 mm above the floor (Graspability's tip_clearance_m), straight down, in the bin:
    # clear (the floor's own margin is the depth test's); 1 cm into the floor: blocked
    pts = gripper_points(np.array([0.0, 0.0, 0.698]), a, j, 0.085, cfg.gripper, 0.06)
    assert path_hits(pts, depth, K, wide, T) == 0
    pts = gripper_points(np.array([0.0, 0.0, 0.71]), a, j, 0.085, cfg.gripper, 0.06)
    assert path_hits(pts, np.zeros_like(depth), K, wide, T) > 0  # no depth there: the floor test
    with pytest.raises(ValueError, match="bin_inner_box_m"):
        EstimatorConfig(bin_inner_box_m=[[0, 0, 0], [0, 1, 1]])


def test_squaring_turn_is_the_angle_the_pads_turn_an_oblique_bar():
    from funcbin.estimator.grasp import squaring_turn

    down, across = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])  # bar along x
    for deg in (0.0, 15.0, -30.0, 80.0):
        a = np.radians(deg)
        jaw = np.array([-np.sin(a), np.cos(a), 0.0])  # across turned by +deg about +z
        assert np.isclose(squaring_turn(down, jaw, across), a)
        assert np.isclose(squaring_turn(down, jaw, -across), a)  # either sign of "across"
        assert np.isclose(squaring_turn(-down, jaw, across), -a)  # about the other approach
    assert squaring_turn(down, across, None) == 0.0  # no long axis: nothing to square


def test_a_region_without_a_long_axis_closes_across_the_line_to_its_hole():
    from funcbin.estimator.grasp import across_jaw

    # a 30 x 30 mm face 0.6 m below the camera: no long axis of its own
    g = np.stack(np.meshgrid(np.linspace(-0.015, 0.015, 16), np.linspace(-0.015, 0.015, 16)), -1).reshape(-1, 2)
    pts = np.column_stack([g, np.full(len(g), 0.6)])
    cfg = EstimatorConfig()
    assert across_jaw(pts, K, cfg) is None  # the orientations are searched
    # its hole 4 cm along a 30-degree line: the jaws close across that line
    a = np.radians(30.0)
    toward = np.array([0.04 * np.cos(a), 0.04 * np.sin(a), 0.6])
    jaw, ang = across_jaw(pts, K, cfg, toward)
    assert abs(jaw @ np.array([np.cos(a), np.sin(a), 0.0])) < 1e-6
    assert abs(abs(np.cos(ang - (a + np.pi / 2)))) > 0.999  # the image angle agrees
    off = load_config(graspability={"toward_action": False})
    assert across_jaw(pts, K, off, toward) is None


def test_grasp_off_the_middle_reports_how_far_the_pads_move_the_part():
    from funcbin.estimator.graspability import _centred

    m = np.zeros((9, 40), bool)
    m[:, 10:21] = True  # the region spans columns 10..20 between the pads: middle 15
    ok = m.copy()
    assert _centred(m, ok, 4, 12, 3) == (15.0, 15.0)  # graspable there: G moves to it
    ok[:, 14:17] = False  # the middle collides: G stays, the pads will shift the part by 15 - 12
    assert _centred(m, ok, 4, 12, 3) == (12.0, 15.0)


def _grasp(**fields):
    from funcbin.estimator.candidate import Grasp

    base = dict(position_cam=np.zeros(3), jaw_angle_rad=0.0, opening_m=0.085, insertion_m=0.01, turn_rad=0.0,
                shift_m=0.0, reorient_deg=0.0, angles_rad=np.zeros(3))
    return Grasp(**{**base, **fields})


def test_grasp_and_action_are_rounded_only_when_written():
    from funcbin.estimator.candidate import Action

    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    G = _grasp(position_cam=np.array([0.0123456789, 0.0, 0.7]), reorient_deg=10.00049)
    assert G.position_cam[0] == 0.0123456789  # full precision while the estimator works
    assert G.to_json()["position_cam"] == [0.012346, 0.0, 0.7] and G.to_json()["reorient_deg"] == 10.0
    A = Action.at([0.01, 0.02, 0.7], T)
    assert A.to_json()["position_world"] == [0.11, 0.22, 1.0]
    assert Action.at([0.01, 0.02, 0.7]).to_json()["position_world"] is None


def test_rank_puts_blocked_then_tilted_then_oblique_then_leaning_grasps_after_the_rest():
    from funcbin.estimator.candidate import Action, Candidate, rank_key
    from funcbin.estimator.config import EstimatorConfig

    cfg = EstimatorConfig()

    def cand(conf, hits=0, turn_deg=0.0, view_cos=1.0, idx=0, tilt=0.0):
        G = _grasp(view_cos=view_cos, path_hits=hits, turn_rad=np.radians(turn_deg), reorient_deg=tilt)
        return Candidate(G=G, A=Action(np.zeros(3)), pair_score=1.0, grasp_confidence=conf, grasping_index=0,
                         action_index=idx, part_id=None)

    cands = {"best": cand(0.9), "weak": cand(0.3, idx=1), "leaning": cand(0.95, view_cos=0.5),
             "oblique": cand(0.99, turn_deg=40.0), "turn ok": cand(0.5, turn_deg=20.0, idx=2),
             "tilted": cand(0.98, tilt=20.0), "blocked": cand(1.0, hits=3)}
    order = sorted(cands, key=lambda k: rank_key(cands[k], cfg))
    assert order == ["best", "turn ok", "weak", "leaning", "oblique", "tilted", "blocked"]
    # what only ranks stays out of the estimate JSON
    out = cands["best"].to_json()
    assert not {"view_cos", "path_hits", "_view_cos", "_path_hits"} & (set(out["G"]) | set(out))
    assert out["G"]["turn_rad"] == 0.0 and out["A"] == {"position_cam": [0.0, 0.0, 0.0], "position_world": None}


def test_rank_puts_grasps_on_covered_parts_and_open_rings_after_the_rest_but_before_blocked():
    from funcbin.estimator.candidate import Action, Candidate, rank_key
    from funcbin.estimator.config import EstimatorConfig

    cfg = EstimatorConfig()

    def cand(conf, covered=0.0, open_ring=False, hits=0, tilt=0.0):
        return Candidate(G=_grasp(path_hits=hits, reorient_deg=tilt), A=Action(np.zeros(3)), pair_score=1.0,
                         grasp_confidence=conf, grasping_index=0, action_index=0, part_id=None, covered=covered,
                         open_ring=open_ring)

    cands = {"clear": cand(0.3), "covered": cand(0.9, covered=0.1), "tilted": cand(0.8, tilt=10.0),
             "barely": cand(0.5, covered=0.01), "open ring": cand(0.99, open_ring=True),
             "blocked": cand(1.0, hits=2)}
    order = sorted(cands, key=lambda k: rank_key(cands[k], cfg))
    assert order == ["barely", "clear", "tilted", "covered", "open ring", "blocked"]
    assert all(not {"_covered", "_open_ring", "covered", "open_ring"} & set(c.to_json()) for c in cands.values())
    off = EstimatorConfig(max_covered_fraction=1.0)
    a, b = cand(0.9, covered=0.5), cand(0.3)
    assert rank_key(a, off) < rank_key(b, off)


def test_covered_fraction_sees_a_neighbour_lying_over_the_part():
    from funcbin.estimator.grasp import covered_fraction

    cfg = EstimatorConfig()
    depth = np.full((120, 160), 0.75, np.float32)  # the bin floor
    part = np.zeros(depth.shape, bool)
    part[40:80, 30:130] = True
    depth[part] = 0.70  # a bar lying on the floor, 5 cm up
    assert covered_fraction(part, depth, K, cfg) == 0.0  # the top of the pile
    # a second bar across it, 2 cm higher: where it lies over the bar the bar is hidden,
    # and its outline borders something nearer the camera
    depth[20:100, 70:84] = 0.68
    hidden = part & ~((np.arange(160) >= 70) & (np.arange(160) < 84))[None, :]
    f = covered_fraction(hidden, depth, K, cfg)
    assert 0.05 < f < 0.3
    # the same neighbour 5 mm (under cover_dz_m) nearer: lying beside it, not over it
    depth[20:100, 70:84] = 0.695
    assert covered_fraction(hidden, depth, K, cfg) == 0.0
    assert covered_fraction(np.zeros_like(part), depth, K, cfg) == 0.0


def test_a_failed_grasp_is_not_found_again_where_the_robot_is_told_to_avoid():
    depth, _, _, masks, _ = _scene([ROD])
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.8], [0, 0, 0, 1]])
    first = estimate(depth, K, masks, EstimatorConfig(), T_world_cam=T)["candidates"][0]
    g1 = np.array(first["G"]["position_world"])
    # the visible bar is 50 mm long: with a finger width (22 mm) around G taken out, no room
    # is left for the pads on it
    again = estimate(depth, K, masks, EstimatorConfig(), T_world_cam=T, avoid_world=[g1])
    assert again["candidates"] == []
    # a point off the bar changes nothing
    far = estimate(depth, K, masks, EstimatorConfig(), T_world_cam=T, avoid_world=[g1 + [0.0, 0.1, 0.0]])
    assert far["candidates"][0]["G"] == first["G"]


def test_a_grasp_blocked_by_the_bin_wall_is_approached_tilted_about_the_jaw_axis():
    from funcbin.estimator.grasp import gripper_points, path_hits

    rod = S.FlatRod(centre_xy=(-0.05, 0.01), yaw_rad=0.0, z_top_m=0.785)  # bar along x
    depth, inst, lab, hole_of, hole_cls = S.render_rods([rod], K)
    masks, _ = S.rod_masks([rod], inst, lab, hole_of, hole_cls)
    T = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.8], [0, 0, 0, 1]])
    g = np.array(estimate(depth, K, masks, EstimatorConfig(), T_world_cam=T)["candidates"][0]
                 ["G"]["position_world"])
    # a wall 25 mm from G along the bar: straight down, the palm (6 cm deep) and its
    # pre-grasp pose overhang it
    box = [[-0.3, -0.3, 0.0], [float(g[0]) + 0.025, 0.3, 0.12]]
    fixed = EstimatorConfig(bin_inner_box_m=box, reorient_deg=[])
    tilted = EstimatorConfig(bin_inner_box_m=box)
    G0 = estimate(depth, K, masks, fixed, T_world_cam=T)["candidates"][0]["G"]
    G1 = estimate(depth, K, masks, tilted, T_world_cam=T)["candidates"][0]["G"]
    assert G0["reorient_deg"] == 0.0 and np.allclose(G0["approach_world"], [0, 0, -1], atol=1e-6)
    # the same G and jaw, the approach leaning 20 deg away from the wall (10 deg is not enough)
    assert G1["position_world"] == G0["position_world"] and G1["jaw_axis_world"] == G0["jaw_axis_world"]
    assert abs(G1["reorient_deg"]) == 20.0
    assert np.isclose(G1["approach_world"][0], np.sin(np.radians(20)), atol=1e-4)
    Ti = np.linalg.inv(T)

    def hits(G, cfg):
        a = Ti[:3, :3] @ np.asarray(G["approach_world"])
        p = Ti[:3, :3] @ np.asarray(G["position_world"]) + Ti[:3, 3]
        pts = gripper_points(p + G["insertion_m"] * a, a, Ti[:3, :3] @ np.asarray(G["jaw_axis_world"]),
                             cfg.gripper.opening_m, cfg.gripper, cfg.pre_grasp_m)
        return path_hits(pts, depth, K, cfg, T)

    assert hits(G0, fixed) > 0 and hits(G1, tilted) == 0
    with pytest.raises(ValueError, match="reorient_deg"):
        EstimatorConfig(reorient_deg=[90.0])


def _bar(rods, k=0):
    depth, inst, _, masks, _ = _scene(rods)
    bars = [m["mask"] for m in masks if m["function"] == "grasping"]
    return depth, inst, bars


def test_graspability_peaks_gives_the_best_n_grasps_apart_in_one_call():
    from funcbin.estimator.graspability import graspability, graspability_peaks

    cfg = EstimatorConfig()
    rods = [ROD, S.FlatRod(centre_xy=(0.08, -0.06), yaw_rad=-0.4, z_top_m=0.785)]
    depth, inst, bars = _bar(rods)
    both = bars[0] | bars[1]
    one = graspability(depth, K, both, cfg.gripper, cfg.graspability)
    peaks = graspability_peaks(depth, K, both, cfg.gripper, cfg.graspability, top=4)
    assert 2 <= len(peaks) <= 4
    assert (peaks[0].u, peaks[0].v, peaks[0].jaw_angle_rad) == (one.u, one.v, one.jaw_angle_rad)
    assert all(a.confidence >= b.confidence for a, b in zip(peaks, peaks[1:], strict=False))
    # non-maximum suppression: no two peaks within half the opening (in pixels at the bars' depth)
    r_px = 0.5 * cfg.gripper.opening_m * K[0, 0] / 0.785
    for i, a in enumerate(peaks):
        for b in peaks[i + 1:]:
            assert np.hypot(a.u - b.u, a.v - b.v) >= r_px - 1
    # the two best lie on the two bars
    assert {int(inst[p.px[1], p.px[0]]) for p in peaks[:2]} == {1, 2}


def test_graspability_border_policy_outside_the_image_is_not_free_space():
    from funcbin.estimator.config import Graspability
    from funcbin.estimator.graspability import graspability_peaks

    cfg = EstimatorConfig()
    # a rod standing along the left image edge: closing across it puts a finger outside the picture
    x_edge = (8 - K[0, 2]) * 0.785 / K[0, 0]
    rod = S.FlatRod(centre_xy=(x_edge, -0.06), yaw_rad=np.pi / 2, z_top_m=0.785)
    depth, _, bars = _bar([rod])
    free = graspability_peaks(depth, K, bars[0], cfg.gripper, Graspability(border="free"), top=3)
    blocked = graspability_peaks(depth, K, bars[0], cfg.gripper, Graspability(border="blocked"), top=3)
    assert free, "with border: free the bar at the edge is graspable"
    finger_px = 0.5 * cfg.gripper.opening_m * K[0, 0] / 0.785
    assert any(p.u - finger_px * abs(np.cos(p.jaw_angle_rad)) < 0 for p in free)
    # blocked (the default): no grasp whose finger would close from outside the image
    assert Graspability().border == "blocked"
    assert all(p.u - finger_px * abs(np.cos(p.jaw_angle_rad)) >= 0 for p in blocked)


def test_graspability_refuses_wrong_shapes_and_units():
    from funcbin.estimator.graspability import graspability_peaks

    cfg = EstimatorConfig()
    depth, _, bars = _bar([ROD])
    cases = [(np.dstack([depth] * 3), bars[0], "(H, W) map"), ((depth * 1000).astype(np.uint16), bars[0], "float metres"),
             (depth * 1000, bars[0], "look like millimetres"), (depth, bars[0][:-1], "region mask is")]
    for d, m, msg in cases:
        with pytest.raises(UserError, match=re.escape(msg)):
            graspability_peaks(d, K, m, cfg.gripper, cfg.graspability)


def test_a_shank_gives_its_tip_on_its_axis_and_the_axis_away_from_the_head():
    from funcbin.estimator.action import peg_tip
    from funcbin.estimator.regions import Region

    # a 12 mm shank lying along the camera's x at 0.6 m, seen from above: its visible crest
    r = 0.006
    x, t = np.meshgrid(np.linspace(0.0, 0.04, 81), np.linspace(-r, r, 25))
    crest = np.column_stack([x.ravel(), t.ravel(), 0.6 - np.sqrt(np.maximum(r * r - t.ravel() ** 2, 0.0))])

    def region(pts, fn):
        m = np.zeros((2, 2), bool)
        return Region(0, fn, None, m, (0, 1, 0, 1), pts, pts[:0], np.array([0.0, 0.0, -1.0]), m, (0, 1, 0, 1))

    head = region(crest[:20] - np.array([0.02, 0.0, 0.0]), "grasping")
    tip, axis = peg_tip(region(crest, "action"), head, 2.0)
    assert axis @ np.array([1.0, 0.0, 0.0]) > 0.999  # out of the tip, away from the head
    # on the axis (6 mm behind the crest) within 1.5 mm, at the shank's end within 0.5 mm
    assert abs(tip[0] - 0.04) < 5e-4
    assert np.hypot(tip[1], tip[2] - 0.6) < 1.5e-3
    ring = region(crest, "action")
    ring.extra["ring"] = True
    assert peg_tip(ring, head, 2.0) is None  # a hole keeps its own A
