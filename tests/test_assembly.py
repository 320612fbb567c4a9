"""The physical trial: a rod lying flat, grasped by hand-given G and A."""

from __future__ import annotations

import numpy as np
import pytest

from funcbin.assembly.trial import TrialConfig, TrialScene, assembly_hole, run_trial

BIN = {"inner_size_m": [0.4, 0.3], "wall_height_m": 0.12, "wall_thickness_m": 0.05}


def _estimate(g_xy, top, jaw, a_world, opening=0.085):
    return {
        "G": {"position_world": [g_xy[0], g_xy[1], top], "approach_world": [0.0, 0.0, -1.0],
              "jaw_axis_world": jaw, "opening_m": opening},
        "A": {"position_world": list(a_world)},
    }


def _bar_and_ring(part, T):
    big = part.region("big_end_hole").hole
    small = part.region("small_end_hole").hole
    # bar midway between the rings' inner edges; the big ring's band half-way out
    x_bar = 0.5 * (big.centre[0] + big.diameter_m / 2 + small.centre[0] - small.diameter_m / 2)
    outer = part.meta["width_m"] / 2
    x_ring = big.centre[0] - 0.5 * (big.diameter_m / 2 + outer)
    a_world = T[:3, :3] @ big.centre + T[:3, 3]
    return x_bar, x_ring, a_world


def test_rod_grasped_on_the_bar_goes_over_the_shaft(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    cfg = TrialConfig()
    res = run_trial(scene, _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world), cfg)
    assert res.success, res
    assert res.reason == ""
    assert res.grasped_part == 1 and res.target_hole == assembly_hole(part)[0]
    assert res.hole_depth_m >= cfg.insert_depth_m
    # the hole sits on the shaft within the clearance (0.5 cm on the diameter)
    assert res.hole_offset_m <= part.meta["clearance_m"]


def test_rod_grasped_at_its_ring_hits_the_shaft(rod):
    part, scene, T, top = rod
    _, x_ring, a_world = _bar_and_ring(part, T)
    # jaws across the ring's band: one finger inside the hole, where the shaft goes
    band = (part.meta["width_m"] - part.region("big_end_hole").hole.diameter_m) / 2
    est = _estimate([x_ring, 0.0], top, [1.0, 0.0, 0.0], a_world, opening=band)
    res = run_trial(scene, est, TrialConfig())
    assert not res.success
    assert res.reason == "gripper_shaft_collision"
    assert res.grasped_part == 1  # it did hold the rod; the shaft is what failed it


def test_grasp_in_empty_air_is_a_missed_grasp(rod):
    part, scene, T, top = rod
    _, _, a_world = _bar_and_ring(part, T)
    res = run_trial(scene, _estimate([0.0, -0.09], top, [1.0, 0.0, 0.0], a_world), TrialConfig())
    assert not res.success
    assert res.reason == "missed_grasp"
    assert res.grasped_part is None


def test_an_empty_close_backs_out_and_hands_back_the_pile_for_another_attempt(rod):
    part, scene, T, top = rod
    _, _, a_world = _bar_and_ring(part, T)
    res = run_trial(scene, _estimate([0.0, -0.09], top, [1.0, 0.0, 0.0], a_world), TrialConfig())
    assert res.reason == "missed_grasp" and res.detail == "the fingers closed on nothing"
    # the finger position tells the robot; it backs out and the pile is re-imaged as it lies
    assert set(res.pile_after) == {1}
    assert np.linalg.norm(res.pile_after[1][:3, 3] - T[:3, 3]) < 0.005
    assert np.allclose(res.tried_g, [0.0, -0.09, top])
    # a failure the robot cannot notice in the bin (here: the shaft) gives no pile back
    _, x_ring, _ = _bar_and_ring(part, T)
    band = (part.meta["width_m"] - part.region("big_end_hole").hole.diameter_m) / 2
    res = run_trial(scene, _estimate([x_ring, 0.0], top, [1.0, 0.0, 0.0], a_world, opening=band),
                    TrialConfig())
    assert res.reason == "gripper_shaft_collision" and res.pile_after is None


def test_an_approach_into_the_floor_is_refused_before_the_arm_moves(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    # beside the rod, the tips sent 3 cm below the floor: the pre-grasp pose 6 cm back is clear
    est = _estimate([x_bar, 0.06], top, [0.0, 1.0, 0.0], a_world)
    est["G"]["insertion_m"] = top + 0.03
    res = run_trial(scene, est, TrialConfig())
    assert res.reason == "approach_collision" and res.refused
    assert "runs into the bin or floor" in res.detail
    along = float(res.detail.split("floor ")[1].split(" mm")[0])
    assert 25 <= along <= 40  # about where the tips reach the floor: 6 cm + 3 cm less insertion
    assert np.linalg.norm(res.pile_after[1][:3, 3] - T[:3, 3]) < 1e-3  # nothing moved
    # a path that stays clear is not refused
    assert not run_trial(scene, _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world), TrialConfig()).refused


def test_action_point_in_the_small_hole_is_the_wrong_hole(rod):
    part, scene, T, top = rod
    x_bar, _, _ = _bar_and_ring(part, T)
    small = part.region("small_end_hole").hole
    a_small = T[:3, :3] @ small.centre + T[:3, 3]
    res = run_trial(scene, _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_small), TrialConfig())
    assert not res.success
    assert res.reason == "wrong_hole"
    assert res.target_hole == "small_end_hole"


def test_no_candidate_is_recorded_as_no_estimate(rod):
    _, scene, _, _ = rod
    res = run_trial(scene, None, TrialConfig())
    assert (res.success, res.reason) == (False, "no_estimate")


def test_estimator_config_gets_the_cells_bin_and_pre_grasp_not_part_poses():
    from funcbin.assembly.config import TrialsConfig
    from funcbin.assembly.run import _estimator_cfg

    cfg = TrialsConfig()
    for method in ("baseline", "fc_or"):
        ec = _estimator_cfg(cfg, method)
        assert ec.bin_inner_box_m == [[-0.2, -0.15, 0.0], [0.2, 0.15, 0.12]]
        assert ec.pre_grasp_m == cfg.trial.pre_grasp_m
    # the user's estimator_overrides win over the cell's defaults
    cfg = TrialsConfig(estimator_overrides={"bin_inner_box_m": None, "path_check": False})
    ec = _estimator_cfg(cfg, "fc_or")
    assert ec.bin_inner_box_m is None and ec.path_check is False


def test_the_trial_records_how_the_part_sat_in_the_grip(rod):
    """Per phase, the part's pose in the gripper against before the close, and where the
    carried A is against the true hole: a jaw turned 15 deg off across-the-bar squares the
    bar between the pads at the close, which moves the hole off the A the robot carries."""
    from funcbin.assembly.report import CSV_FIELDS
    from funcbin.assembly.trial import GRIP_PHASES

    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    good = run_trial(scene, _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world), TrialConfig())
    assert good.success and set(good.grip) == set(GRIP_PHASES)
    assert all(deg < 3.0 for _, deg in good.grip.values())
    assert good.a_est_mm < 1.0 and good.a_hover_mm < 2.5  # A given at the true hole centre
    a = np.radians(15.0)
    bad = run_trial(scene, _estimate([x_bar, 0.0], top, [np.sin(a), np.cos(a), 0.0], a_world), TrialConfig())
    assert 10.0 < bad.grip["close"][1] < 20.0  # turned in the close, not later
    assert bad.a_est_mm < 1.0 and bad.a_hover_mm > 5.0
    # whether the rim then guides the hole onto the shaft anyway is chaos (it flips under
    # FUNCBIN_SIM_JITTER); a miss says where it came from
    assert bad.reason in ("", "missed_shaft")
    if bad.reason:
        assert "close" in bad.detail and "off the shaft axis" in bad.detail
    row = bad.row()
    assert {f"grip_{p}_deg" for p in GRIP_PHASES} <= set(row) <= set(CSV_FIELDS) | {"success", "reason"}


def test_an_oblique_grip_with_its_squaring_turn_still_goes_over_the_shaft(rod):
    """The pads square a bar they close on 30 deg off across: the robot that carries A
    turned by the estimate's turn_rad about the approach puts the hole on the shaft."""
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    a = np.radians(30.0)
    est = _estimate([x_bar, 0.0], top, [np.sin(a), np.cos(a), 0.0], a_world)
    est["G"]["turn_rad"] = a  # across (+y) onto the jaw: +30 deg about the approach (-z)
    res = run_trial(scene, est, TrialConfig())
    assert res.success, res
    assert 25.0 < res.grip["close"][1] < 35.0 and res.a_hover_mm < 2.5


def test_a_grip_off_the_bars_middle_with_its_shift_still_goes_over_the_shaft(rod):
    """The pads centre the bar they close on: G 8 mm off the bar's middle line moves the rod
    8 mm along the jaw; the robot that carries A shifted by the estimate's shift_m inserts."""
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    est = _estimate([x_bar, 0.008], top, [0.0, 1.0, 0.0], a_world)
    cfg = TrialConfig(search_radius_m=0.004)  # a spiral to 8 mm may find an 8 mm error
    res = run_trial(scene, est, cfg)
    assert res.reason == "missed_shaft" and res.a_hover_mm > 5.0
    est["G"]["shift_m"] = 0.008  # the rod moves +8 mm along the jaw (+y) onto the TCP
    res = run_trial(scene, est, cfg)
    assert res.success, res
    assert 6.0 < res.grip["close"][0] < 10.0 and res.a_hover_mm < 2.5


def test_the_wrist_weighs_the_lift_and_puts_back_a_load_heavier_than_the_part(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    est = _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world)
    res = run_trial(scene, est, TrialConfig())  # the lone rod weighs as one part: no alarm
    assert res.success and res.pile_after is None
    # a robot that expects a quarter of the rod's weight reads it as a tangle: it lowers the
    # rod back, opens and backs out, handing the pile back for another attempt
    res = run_trial(scene, est, TrialConfig(payload_ratio=0.25, payload_min_ratio=0.1))
    assert res.reason == "tangled_lift" and "wrist weighed" in res.detail
    assert np.linalg.norm(res.pile_after[1][:3, 3] - T[:3, 3]) < 0.01


def test_a_part_that_slides_out_of_the_grip_is_weighed_as_nothing_and_handed_back(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    est = _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world)
    # a rod of 5.8 kg: 40 N a pad cannot hold it, it slides out of the pads in the lift
    heavy = dict(part_density_kg_m3=2e5, lift_force_limit_n=None)
    res = run_trial(scene, est, TrialConfig(**heavy))
    assert res.reason == "slip_or_drop" and "wrist weighed" in res.detail
    # the robot knows it holds nothing: it backs out and hands the pile back for another try
    assert res.pile_after is not None
    # a robot without the check (payload_min_ratio: null) does not notice
    blind = run_trial(scene, est, TrialConfig(payload_min_ratio=None, **heavy))
    assert blind.reason == "slip_or_drop" and blind.pile_after is None
    with pytest.raises(ValueError, match="payload_min_ratio"):
        TrialConfig(payload_min_ratio=2.0)


def test_a_part_that_pivots_in_the_grip_but_stays_held_is_carried_on(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    # a 2.9 kg rod held 2 cm off the bar's middle: it turns about the jaw axis in the lift
    est = _estimate([x_bar + 0.02, 0.0], top, [0.0, 1.0, 0.0], a_world)
    heavy = dict(part_density_kg_m3=1e5, lift_force_limit_n=None)
    res = run_trial(scene, est, TrialConfig(**heavy))
    assert res.grip["lift"][0] > 10.0 and res.grip["lift"][1] > 20.0  # moved and turned in the grip
    assert res.reason != "slip_or_drop" and "carry" in res.grip  # still between both pads: carried on
    # judged by how far it moved in the grip (slip_tol_m, rounds 1-7) it is a slip
    res = run_trial(scene, est, TrialConfig(slip_tol_m=0.01, **heavy))
    assert res.reason == "slip_or_drop" and "carry" not in res.grip


def test_a_neighbour_lying_across_the_part_is_lifted_along_and_is_a_tangle(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    small = part.region("small_end_hole").hole
    lo = np.asarray(part.mesh.bounds)[0]
    T2 = np.eye(4)
    T2[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # across the first rod
    T2[:3, 3] = [small.centre[0], 0.0, top - lo[2] + 2e-4]  # lying on its small-end ring
    two = TrialScene(part, scene.collision_obj, [(1, T), (2, T2)], scene.bin)
    res = run_trial(two, _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world), TrialConfig())
    # it rises with the part, still on it (tangle_contact), and the wrist weighs both
    assert res.reason == "tangled_lift" and "lifted along: part 2" in res.detail
    assert res.pile_after is not None  # the wrist saw it: put back, another attempt
    # a wrist that does not feel it: followed up to the carry's height it is still on the part
    res = run_trial(two, _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world), TrialConfig(payload_ratio=3.0))
    assert res.reason == "tangled_lift" and "lifted along: part 2" in res.detail and res.pile_after is None


def test_a_neighbour_the_part_only_levers_up_falls_off_on_the_way_up_and_is_no_tangle(rod):
    import json
    from pathlib import Path

    part, scene, _, _ = rod
    # a settled pile of 10 rods A (seed 1, trial 3 of the trials) and ours' grasp there: the
    # lift levers part 5 up 3 cm+ while it still touches the part, and the wrist weighs the
    # part alone (33 g of 36 g)
    pile = json.loads((Path(__file__).parent / "data" / "levered_neighbour.json").read_text())
    poses = sorted((int(k), np.asarray(T)) for k, T in pile["poses"].items())
    many = TrialScene(part, scene.collision_obj, poses, pile["bin"])
    # followed up to the carry's height it has slid off: the trial goes on
    res = run_trial(many, pile["estimate"], TrialConfig())
    assert res.reason != "tangled_lift" and "carry" in res.grip


def test_a_hole_landing_on_the_shafts_rim_is_found_by_the_force_controlled_spiral(rod):
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    # the robot believes A 4 mm along the bar from the hole's axis (radial clearance 2.5 mm)
    est = _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], np.asarray(a_world) + [0.004, 0.0, 0.0])
    blind = run_trial(scene, est, TrialConfig(insert_force_n=None))  # lowered by position
    assert blind.reason == "missed_shaft" and blind.hover_offset_m > 0.0025
    assert blind.hole_tilt_deg > 20.0  # the ring sat on the rim and the bar pivoted in the pads
    res = run_trial(scene, est, TrialConfig())  # contact sensed, light push, spiral out
    assert res.success, res
    assert res.hole_tilt_deg < 10.0


def test_a_grasp_approached_tilted_about_the_jaw_is_carried_with_the_hole_upright(rod):
    """The estimator tilts a blocked approach about the jaw axis (G.reorient_deg); the robot
    that knows it turns the face, not the tilted approach, straight down for the carry: the
    hole stays level and goes over the shaft. Turning the approach down tilts it 25 deg at hover."""
    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    est = _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world)
    t = np.radians(25.0)
    # -z turned +25 deg about the jaw (+y, right-handed): the approach leans towards -x
    est["G"]["approach_world"] = [-np.sin(t), 0.0, -np.cos(t)]
    est["G"]["insertion_m"] = 0.005  # the tilted pads' corners stay off the floor
    res = run_trial(scene, est, TrialConfig())
    assert res.hover_tilt_deg > 20.0, res  # (the 5 N spiral may still push such a ring on)
    est["G"]["reorient_deg"] = 25.0
    res = run_trial(scene, est, TrialConfig())
    assert res.success, res
    assert res.hover_tilt_deg < 3.0


def test_the_second_look_measures_A_on_the_held_part_and_corrects_a_wrong_estimate(rod):
    """An estimate whose A is 12 mm off the hole misses the shaft (the spiral reaches 8 mm); with the second look the
    camera images the lifted part (the gripper in front of it), the method measures the
    hole again, and the part goes over. Through the palm the hole is not seen: A stays."""
    from funcbin.assembly import run as R
    from funcbin.assembly.config import TrialsConfig
    from funcbin.datagen.render import Renderer
    from funcbin.datagen.scene import bin_boxes

    part, scene, T, top = rod
    x_bar, _, a_world = _bar_and_ring(part, T)
    est = _estimate([x_bar, 0.0], top, [0.0, 1.0, 0.0], a_world + [0.0, 0.012, 0.0])
    res = run_trial(scene, est, TrialConfig())
    assert res.reason == "missed_shaft" and res.a_hover_mm > 10.0
    tcfg = TrialsConfig(methods=["fc_or", "baseline"])
    b = tcfg.pile
    renderer = Renderer(part, bin_boxes(b.inner_size_m, b.wall_height_m, b.wall_thickness_m))
    for method in tcfg.methods:
        look = R._looker(tcfg, R.Source(), part, renderer, R._estimator_cfg(tcfg, method),
                         np.random.default_rng(0))
        res = run_trial(scene, est, TrialConfig(), look=look)
        assert res.success, (method, res)
        assert 12.0 < res.look_mm < 15.0 and res.a_hover_mm < 2.0  # 12 mm across, A on the top face

    def blind(pid, T_part, boxes, a):  # a palm 1 m wide in front of everything
        big = [(boxes[0][0], [0.5, 0.5, boxes[0][1][2]])]
        return look(pid, T_part, big, a)

    res = run_trial(scene, est, TrialConfig(), look=blind)
    assert res.reason == "missed_shaft" and res.look_mm is None


def test_a_plate_held_by_its_edges_goes_onto_its_peg(tmp_path):
    # the plate's trial config: pads with friction anchors (a plate touched at one point per
    # pad pivots out of them in the lift without); jaws across the plate, G on its face
    from funcbin.assembly.config import load_trials_config
    from funcbin.datagen.decompose import collision_obj
    from funcbin.labels import load_part

    part = load_part("labels/parts/plate_A.ply")
    lo, hi = np.asarray(part.mesh.bounds)
    T = np.eye(4)
    T[2, 3] = -lo[2] + 2e-4
    scene = TrialScene(part, str(collision_obj(part, tmp_path)), [(1, T)], BIN)
    cfg = load_trials_config("configs/trials/plate.yaml").trial
    assert cfg.gripper.friction_anchor
    _, hole = assembly_hole(part)
    a_world = T[:3, :3] @ hole.centre + T[:3, 3]
    res = run_trial(scene, _estimate([0.0, 0.0], hi[2] - lo[2], [0.0, 1.0, 0.0], a_world, opening=None), cfg)
    assert res.success, res
    assert res.hole_offset_m <= part.meta["clearance_m"]
    assert max(deg for _, deg in res.grip.values()) < 5.0  # it did not turn in the grip


def _bolt_trial(scene, part, peg, yaw_deg: float, dx_m: float, cfg):
    """The bolt lying on its side, turned by ``yaw_deg`` and moved ``dx_m`` along x, held by its
    head past the equator with the jaws across it; A the shank's tip with its axis."""
    lo, hi = np.asarray(part.mesh.bounds)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [dx_m, 0.0, -lo[2] + 2e-4]
    head = np.asarray(part.mesh.vertices)[np.asarray(part.vertex_region) == part.region("head").id]
    g = T[:3, :3] @ [0.5 * (head[:, 0].min() + head[:, 0].max()), 0.0, 0.0] + T[:3, 3]
    est = _estimate(g[:2], hi[2] - lo[2], (T[:3, :3] @ [0.0, 1.0, 0.0]).tolist(),
                    T[:3, :3] @ peg.centre + T[:3, 3], opening=None)
    est["G"]["insertion_m"] = 0.014  # past the head's middle
    est["A"]["axis_world"] = (T[:3, :3] @ peg.axis).tolist()
    return run_trial(TrialScene(part, scene, [(1, T)], BIN), est, cfg)


@pytest.fixture(scope="module")
def bolt(tmp_path_factory):
    from funcbin.assembly.config import load_trials_config
    from funcbin.datagen.decompose import collision_obj
    from funcbin.labels import load_part
    from funcbin.labels.geometry import assembly_peg

    part = load_part("labels/parts/bolt.ply")
    name, peg = assembly_peg(part)
    assert name == "shank" and peg.diameter_m == pytest.approx(0.012)
    assert peg.axis @ np.array([1.0, 0.0, 0.0]) == pytest.approx(1.0)  # away from the head
    assert peg.centre[0] == pytest.approx(np.asarray(part.mesh.bounds)[1, 0], abs=1e-6)
    obj = str(collision_obj(part, tmp_path_factory.mktemp("bolt")))
    return part, peg, obj, load_trials_config("configs/trials/bolt.yaml").trial


# Where the held bolt ends is chaotic: held by its round head, it turns about the jaw axis in
# the carry's 90-degree turn by 0.2-40 degrees, and whether it goes in flips under a micrometre
# of FUNCBIN_SIM_JITTER (about 1 in 3 of such runs went in, on two machines of this kind). So
# this asserts what holds in every run: the grip holds through the lift and the carry, a bolt
# that goes in goes in tip first to the depth, and a miss is the bolt's turn in the grip, never
# the arm's aim (a miss with the bolt unturned would be a wrong A or carry).
BOLT_PLACEMENTS = [(yaw, dx) for yaw in (-3.0, 0.0, 3.0) for dx in (-0.005, 0.005)]


def test_a_steel_bolt_held_by_its_head_stays_held_and_misses_only_by_turning_in_the_grip(bolt):
    part, peg, obj, cfg = bolt
    for yaw, dx in BOLT_PLACEMENTS:
        res = _bolt_trial(obj, part, peg, yaw, dx, cfg)
        assert res.grasped_part == 1 and res.reason in ("", "missed_shaft"), (yaw, dx, res)
        if res.success:
            assert res.hole_depth_m >= cfg.insert_depth_m  # the tip this far into the socket
        else:
            turned = max(res.grip[ph][1] for ph in ("carry", "lower") if ph in res.grip)
            assert turned > 2.0, (yaw, dx, res)


@pytest.mark.slow
def test_a_steel_bolt_held_by_its_head_goes_tip_first_into_its_socket_in_some_of_its_placements(bolt):
    # the rate over 24 placements: 14 and 16 of 24 went in here (unperturbed, jitter seed 1),
    # about 1 in 3 over the fast test's narrower placements; at least 3 has a chance under 1 %
    # of failing by chance on another CPU even at p 1/3 (binomial n 24)
    part, peg, obj, cfg = bolt
    placements = [(yaw, dx) for yaw in (-4.0, -2.0, 0.0, 2.0, 4.0, 6.0)
                  for dx in (-0.01, -0.003, 0.003, 0.01)]
    results = [_bolt_trial(obj, part, peg, yaw, dx, cfg) for yaw, dx in placements]
    assert sum(r.success for r in results) >= 3, [r.reason for r in results]
