"""datagen.coco: masks equal the label maps, COCOeval of GT vs itself, area filter,
torchvision-readable masks; datagen.preview overlays."""

from __future__ import annotations

import contextlib
import io
import json

import embreex  # noqa: F401  (a hard dependency: missing, the tests fail, never skip)
import numpy as np
import pycocotools  # noqa: F401
import pytest

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")

from pycocotools import mask as mask_utils  # noqa: E402
from test_datagen_render import FLOOR, THICK, H, K, W, down_camera, flat_pose, make_part  # noqa: E402

from funcbin.labels import taxonomy  # noqa: E402


@pytest.fixture(scope="module")
def part():
    return make_part()


@pytest.fixture(scope="module")
def pile(part):
    """Three rods, two overlapping, one hole covered, seen from above."""
    from funcbin.datagen.render import Renderer

    r = Renderer(part, FLOOR)
    poses = {
        1: flat_pose(-0.08, -0.05),
        2: flat_pose(-0.02, -0.04, z=THICK * 1.5 + 1e-4, yaw=0.6),
        3: flat_pose(-0.05, 0.1, yaw=-0.3),
    }
    return r.render(poses, K, down_camera(), W, H)


def _decode(seg):
    if isinstance(seg["counts"], list):
        seg = mask_utils.frPyObjects(seg, *seg["size"])
    else:
        seg = {"size": seg["size"], "counts": seg["counts"].encode("ascii")}
    return mask_utils.decode(seg).astype(bool)


def test_each_mask_equals_its_regions_pixels(pile, part):
    from funcbin.datagen.coco import frame_records

    fn, obj, stats = frame_records(pile, part, image_id=5, first_ann_id=11, min_area_px=1)
    ids = [a["id"] for a in fn + obj]
    assert ids == list(range(11, 11 + len(ids)))
    by_name = {r.name: r for r in part.regions}
    holes_seen = 0
    for a in fn:
        reg = by_name[a["region"]]
        assert a["category_id"] == taxonomy.category_id(part.family, reg.function, reg.region_class)
        assert isinstance(a["segmentation"]["counts"], str) and a["segmentation"]["size"] == [H, W]
        m = _decode(a["segmentation"])
        k = a["part_id"]
        if reg.function == "action" and reg.hole is not None:
            want = (pile["hole"] == k) & (pile["hole_region"] == reg.id + 1)
            holes_seen += 1
        else:
            want = (pile["instance"] == k) & (pile["region"] == reg.id + 1)
            # the function map agrees with the category on every pixel
            assert np.all(pile["function"][m] == a["category_id"])
        np.testing.assert_array_equal(m, want)
        assert a["area"] == int(want.sum()) and a["iscrowd"] == 0 and a["image_id"] == 5
        vs, us = np.nonzero(want)
        assert a["bbox"] == [us.min(), vs.min(), us.max() - us.min() + 1, vs.max() - vs.min() + 1]
    assert holes_seen >= 4
    assert [a["part_id"] for a in obj] == [1, 2, 3]
    for a in obj:
        np.testing.assert_array_equal(_decode(a["segmentation"]), pile["instance"] == a["part_id"])
        assert a["category_id"] == 1 and a["area"] == stats[a["part_id"]]["visible_px"]
    # stats: every region of every part, visible pixel counts from the maps
    assert stats[1]["visible_px"] == int((pile["instance"] == 1).sum())
    bar = next(s for s in stats[2]["regions"] if s["region"] == "bar")
    assert bar["visible_px"] == int(((pile["instance"] == 2) & (pile["region"] == 1)).sum())
    assert {h["region"] for h in stats[3]["holes"]} == {"big_end_hole", "small_end_hole"}


def test_hole_regions_recovered_from_maps_on_disk(pile, part):
    """hole.png stores only the part id; the two holes of a part are told apart again."""
    from funcbin.datagen.coco import frame_records, hole_regions_from_maps

    disk = {k: pile[k] for k in ("instance", "region", "hole")}
    np.testing.assert_array_equal(hole_regions_from_maps(disk, part), pile["hole_region"])
    a = frame_records(pile, part, 1, 1, 1)
    b = frame_records(disk, part, 1, 1, 1)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_min_area_filter_drops_small_regions(pile, part):
    from funcbin.datagen.coco import frame_records

    fn_all, obj_all, stats = frame_records(pile, part, 1, 1, min_area_px=1)
    areas = sorted(a["area"] for a in fn_all)
    cut = areas[len(areas) // 2]
    fn, obj, stats2 = frame_records(pile, part, 1, 1, min_area_px=cut)
    assert all(a["area"] >= cut for a in fn)
    assert len(fn) == sum(a >= cut for a in areas) < len(fn_all)
    assert stats2 == stats  # stats count every region, filtered or not
    fn, obj, _ = frame_records(pile, part, 1, 1, min_area_px=10**7)
    assert fn == [] and obj == []


def test_cocoeval_of_ground_truth_against_itself_is_ap_1(pile, part, tmp_path):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    from funcbin.datagen.coco import build, frame_records

    images, anns = [], []
    for i, (maps, ax) in enumerate(((pile, 0), (pile, 1)), start=1):
        m = maps if ax == 0 else {k: (np.flip(v, axis=1).copy() if isinstance(v, np.ndarray) else v)
                                   for k, v in maps.items()}
        fn, _, _ = frame_records(m, part, i, len(anns) + 1, min_area_px=20)
        anns += fn
        images.append({"id": i, "file_name": f"scenes/{i:06d}/f00.depth.png", "width": W, "height": H,
                       "scene": i, "frame": 0})
    d = build(images, anns, taxonomy.categories(part.family))
    assert [a["id"] for a in d["annotations"]] == list(range(1, len(anns) + 1))
    assert "date_created" not in d["info"]
    p = tmp_path / "gt.json"
    p.write_text(json.dumps(d))
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(p))
        dets = [{"image_id": a["image_id"], "category_id": a["category_id"], "segmentation": a["segmentation"],
                 "score": 1.0} for a in d["annotations"]]
        dt = gt.loadRes(dets)
        ev = COCOeval(gt, dt, "segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert ev.stats[0] == pytest.approx(1.0)
    assert ev.stats[1] == pytest.approx(1.0)


def test_torchvision_compatible_masks_read_by_frpyobjects(pile, part):
    from funcbin.datagen.coco import frame_records

    fn_c, obj_c, _ = frame_records(pile, part, 1, 1, 1)
    fn_u, obj_u, _ = frame_records(pile, part, 1, 1, 1, torchvision_compatible=True)
    assert len(fn_u) == len(fn_c)
    for a, b in zip(fn_u + obj_u, fn_c + obj_c, strict=True):
        seg = a["segmentation"]
        assert isinstance(seg["counts"], list) and all(isinstance(c, int) for c in seg["counts"])
        # what torchvision's references/detection/coco_utils.py does with a segmentation
        rles = mask_utils.frPyObjects(seg, H, W)
        m = mask_utils.decode(rles)
        np.testing.assert_array_equal(m.astype(bool), _decode(b["segmentation"]))
        assert a["area"] == b["area"] and a["bbox"] == b["bbox"]
    json.dumps(fn_u)  # plain JSON


def test_build_rejects_dangling_image_ids():
    from funcbin.datagen.coco import build

    with pytest.raises(ValueError, match="image_id 9"):
        build([{"id": 1}], [{"id": 1, "image_id": 9}], [])
    with pytest.raises(ValueError, match="unique"):
        build([{"id": 1}, {"id": 1}], [], [])


def test_previews_colour_functions_holes_and_outlines(tiny_dataset, tmp_path):
    import cv2

    from funcbin.datagen.io import load_frame
    from funcbin.datagen.preview import write_previews

    paths = write_previews(tiny_dataset, tmp_path / "prev", n=2)
    assert [p.name for p in paths] == ["000000_f00.png", "000000_f01.png"]
    img = cv2.imread(str(paths[0]))[..., ::-1]  # RGB
    maps = load_frame(tiny_dataset, 0, 0)
    assert img.shape == maps["depth_m"].shape + (3,)
    inst = maps["instance"]
    k3 = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(inst, k3) != cv2.erode(inst, k3)) & (cv2.dilate(inst, k3) > 0)
    grasp = (maps["function"] == 1) & (maps["hole"] == 0) & ~edge
    assert grasp.sum() > 20 and np.all(img[grasp][:, 2] > img[grasp][:, 0] + 60)  # blue over bars
    hole = (maps["hole"] > 0) & ~edge  # outlines of parts seen through a hole stay white
    assert hole.sum() > 20 and np.all(img[hole][:, 0] > 190) and np.all(img[hole][:, 1] < 80)
    assert np.all(img[edge] == 255)
    floor = (cv2.dilate(inst, np.ones((5, 5), np.uint8)) == 0) & (maps["hole"] == 0)
    assert floor.sum() > 100 and np.all(img[floor][:, 0] == img[floor][:, 1])  # grey where no part


def test_previews_name_a_folder_that_is_not_a_dataset(tmp_path):
    from funcbin.datagen.preview import write_previews
    from funcbin.errors import UserError

    with pytest.raises(UserError, match="not a funcbin dataset"):
        write_previews(tmp_path, tmp_path / "out", 3)
    assert not (tmp_path / "out").exists()


def test_strip_rle_equals_pycocotools_on_the_full_mask():
    """Masks touching the image corners and edges encode as pycocotools encodes them."""
    from funcbin.datagen.coco import _encode

    rng = np.random.default_rng(1)
    h, w = 7, 9
    for u0, u1 in ((0, 9), (0, 3), (4, 9), (3, 6), (8, 9)):
        for _ in range(20):
            m = np.zeros((h, w), bool)
            m[:, u0:u1] = rng.random((h, u1 - u0)) < 0.5
            want = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
            strip = np.ascontiguousarray(m.T[u0:u1])
            seg, area, bbox = _encode(strip, u0, w, compressed=True)
            assert seg["counts"] == want["counts"].decode("ascii") and seg["size"] == [h, w]
            assert area == int(m.sum())
            seg, _, _ = _encode(strip, u0, w, compressed=False)
            np.testing.assert_array_equal(mask_utils.decode(mask_utils.frPyObjects(seg, h, w)), m)
