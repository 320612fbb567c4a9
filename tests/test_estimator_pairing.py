"""estimator: which bar a hole pairs with -- the gap rule, object recognition alone, a bar
mask over two crossing bars cut at the depth step, the holes the family assembles."""

import numpy as np
import pytest
from test_estimator import ROD, K, _hole_owner, _pixel, _scene

from funcbin.estimator import synthetic as S
from funcbin.estimator.config import EstimatorConfig
from funcbin.estimator.estimate import estimate
from funcbin.labels import taxonomy


def test_a_bar_lying_over_a_neighbours_ring_is_not_paired_with_its_hole():
    # rod 2 lies on top (17 mm nearer), its bar across the big ring of rod 1, whose own
    # bar the model missed: in the image the only bar touching that ring is rod 2's
    r1 = S.FlatRod((-0.05, 0.0), 0.0, 0.785)
    r2 = S.FlatRod((-0.12, -0.05), 0.0, 0.768)
    depth, inst, lab, masks, objects = _scene([r1, r2])
    masks = [m for m in masks if not (m["part_id"] == 1 and m["function"] == "grasping")]

    def pairs(cfg):
        out = []
        for c in estimate(depth, K, masks, cfg)["candidates"]:
            owner, dist = _hole_owner(np.array(c["A"]["position_cam"]), [r1, r2])
            out.append((owner if dist < 5e-3 else None, int(inst[_pixel(c["G"]["position_cam"])])))
        return out

    # eq. 2 alone pairs rod 1's hole with rod 2's bar, a rod thickness above the ring
    assert (1, 2) in pairs(EstimatorConfig(max_pair_gap_m=None))
    # with the gap rule rod 1's hole has no bar; rod 2's own hole keeps its pair
    kept = pairs(EstimatorConfig())
    assert kept and all(p == (2, 2) for p in kept)
    with pytest.raises(ValueError, match="max_pair_gap_m"):
        EstimatorConfig(max_pair_gap_m=0.0)


def test_object_recognition_alone_pairs_every_hole_with_its_own_bar_whatever_the_mask_order():
    # OR (w1 = w2 = 0, w3 = 1) visits the bars in mask order, not nearest first: a far bar
    # met before a ring's own one must not end that ring's search
    from funcbin.estimator.config import Weights

    r1, r2 = S.FlatRod((-0.08, -0.05), 0.0, 0.785), S.FlatRod((0.02, 0.08), 0.0, 0.785)
    depth, inst, lab, masks, objects = _scene([r1, r2])
    masks = sorted(masks, key=lambda m: (m["function"] != "grasping", -m["part_id"]))  # rod 2's bar first
    cfg = EstimatorConfig(weights=Weights(w1=0.0, w2=0.0, w3=1.0))
    owners = set()
    for c in estimate(depth, K, masks, cfg, objects=objects)["candidates"]:
        owner, dist = _hole_owner(np.array(c["A"]["position_cam"]), [r1, r2])
        assert dist < 5e-3 and inst[_pixel(c["G"]["position_cam"])] == owner
        owners.add(owner)
    assert owners == {1, 2}


def test_a_bar_mask_over_two_crossing_bars_is_cut_at_the_depth_step():
    # rod 2's bar lies across rod 1's bar (2 mm above it); the model drew one grasping mask
    # over both bars: whole, one Graspability peak serves both holes and one G is on the
    # other rod; cut at the 17 mm step, each hole pairs with its own bar
    r1 = S.FlatRod((-0.07, 0.0), 0.0, 0.785)
    r2 = S.FlatRod((0.03, -0.11), np.pi / 2, 0.768, length_m=0.17)
    depth, inst, _, masks, _ = _scene([r1, r2])
    bars = [m for m in masks if m["function"] == "grasping"]
    merged = dict(bars[0], mask=bars[0]["mask"] | bars[1]["mask"])
    masks = [dict(m, part_id=None) for m in [merged] + [m for m in masks if m["function"] != "grasping"]]

    def pairs(step):
        out = set()
        for c in estimate(depth, K, masks, EstimatorConfig(grasp_split_step_m=step))["candidates"]:
            owner, dist = _hole_owner(np.array(c["A"]["position_cam"]), [r1, r2])
            assert dist < 1.5e-3
            out.add((owner, int(inst[_pixel(c["G"]["position_cam"])])))
        return out

    assert len({g for _, g in pairs(None)}) == 1  # taken whole: one G for both holes
    assert pairs(0.004) == {(1, 1), (2, 2)}
    with pytest.raises(ValueError, match="grasp_split_step_m"):
        EstimatorConfig(grasp_split_step_m=0.0)


def test_split_at_steps_keeps_one_surface_whole_and_drops_slivers():
    from funcbin.estimator.regions import split_at_steps

    depth = np.full((60, 80), 0.78)
    depth[:, :40] = 0.80 + np.linspace(0.0, 0.012, 40)[None, :]  # a tilted face: 0.3 mm a pixel
    cols = np.arange(80)[None, :]
    mask = np.zeros_like(depth, dtype=bool)
    mask[10:50, 5:75] = True
    halves = split_at_steps(mask, depth, 0.004, 30)  # a 3 cm step between columns 39 and 40
    assert len(halves) == 2 and not (halves[0] & halves[1]).any()
    assert [int(h.sum()) for h in halves] == [40 * 34, 40 * 34]  # each side whole, less the step's pixels
    left = mask & (cols < 39)
    assert len(split_at_steps(left, depth, 0.004, 30)) == 1  # the tilted face alone: not cut
    assert (split_at_steps(left, depth, 0.004, 30)[0] == left).all()
    sliver = mask & (cols < 42)  # a column past the step's: 40 pixels, under min_px, dropped
    assert (split_at_steps(sliver, depth, 0.004, 60)[0] == sliver).all()
    assert len(split_at_steps(sliver, depth, 0.004, 30)) == 2


def test_the_holes_to_assemble_are_the_familys_unless_the_config_names_them():
    from funcbin.estimator.estimate import assembly_classes

    depth, inst, _, masks, _ = _scene([ROD])
    assert assembly_classes(masks) == ["big_end"]  # a rod's: connecting_rod.yaml's assembly_class
    est = estimate(depth, K, masks, EstimatorConfig())
    assert len(est["candidates"]) == 1  # the big end's hole only
    assert len(estimate(depth, K, masks, EstimatorConfig(action_classes=[]))["candidates"]) == 2
    plain = [dict(m, region_class=None) for m in masks]  # a family that refines nothing: every hole
    assert assembly_classes(plain) == []
    taxonomy.register_family(data={"format": "funcbin-family/1", "name": "test_wheel",
                                   "functions": ["grasping", "action", "action_assist"],
                                   "classes": {"action": ["hub", "rim"], "action_assist": ["hub", "rim"]},
                                   "assembly_class": "rim"}, source="test")
    try:
        assert assembly_classes([dict(m, region_class={"big_end": "hub", "small_end": "rim"}.get(m["region_class"]))
                                 for m in masks]) == ["rim"]
    finally:
        taxonomy.FAMILIES.pop("test_wheel")
