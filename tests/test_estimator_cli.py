"""estimator CLI on a small dataset written here per CONTRACTS.md from analytic flat rods."""

import json

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from funcbin.cli import main
from funcbin.depth import m_to_mm
from funcbin.estimator import synthetic as S
from funcbin.labels import taxonomy

K = S.camera_K()
FLOOR = 0.8
# camera 0.8 m above the floor looking down: x_w = x_c, y_w = -y_c, z_w = 0.8 - z_c
T_WC = [[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, FLOOR], [0, 0, 0, 1.0]]
THICK = 0.012  # rod_A's bore length, so the eval's top-face hole centre is exact
SCENES = {
    1: [S.FlatRod((-0.05, 0.01), 0.3, FLOOR - THICK, thickness_m=THICK)],
    2: [
        S.FlatRod((-0.08, -0.04), 0.0, FLOOR - THICK, thickness_m=THICK),
        S.FlatRod((0.04, 0.04), np.pi, FLOOR - THICK, thickness_m=THICK),
    ],
}


def _rle(m):
    r = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
    r["counts"] = r["counts"].decode("ascii")
    return r


def _write_dataset(root):
    cats = {c["name"]: c for c in taxonomy.categories("connecting_rod")}
    fn_imgs, fn_anns, ob_anns = [], [], []
    for scene, rods in SCENES.items():
        depth, inst, lab, hole_of, hole_cls = S.render_rods(rods, K, floor_m=FLOOR)
        masks, objects = S.rod_masks(rods, inst, lab, hole_of, hole_cls)
        sdir = root / "scenes" / f"{scene:06d}"
        sdir.mkdir(parents=True)
        function = np.zeros(depth.shape, np.uint8)
        region = np.zeros(depth.shape, np.uint8)
        for code, name, rid in ((S.BAR, "grasping", 0), (S.BIG_RING, "action_assist_big_end", 1),
                                (S.SMALL_RING, "action_assist_small_end", 2)):
            function[lab == code] = cats[name]["id"]
            region[lab == code] = rid + 1
        cv2.imwrite(str(sdir / "f00.depth.png"), m_to_mm(depth))
        cv2.imwrite(str(sdir / "f00.instance.png"), inst.astype(np.uint16))
        cv2.imwrite(str(sdir / "f00.function.png"), function)
        cv2.imwrite(str(sdir / "f00.region.png"), region)
        cv2.imwrite(str(sdir / "f00.hole.png"), hole_of.astype(np.uint16))
        parts = []
        for k, r in enumerate(rods, start=1):
            holes = []
            for name, c, rad in (("big_end_hole", r.big_centre, r.big_inner_m),
                                 ("small_end_hole", r.small_centre, r.small_inner_m)):
                holes.append({"region": name, "category_id": cats[f"action_{name[:-5]}"]["id"],
                              "centre_cam": (c + [0, 0, THICK / 2]).tolist(), "axis_cam": [0, 0, 1.0],
                              "centre_world": [0, 0, 0], "axis_world": [0, 0, 1.0],
                              "diameter_m": 2 * rad, "visible_px": 100})
            parts.append({"id": k, "T_world_part": np.eye(4).tolist(), "in_bin": True, "holes": holes})
        sj = {"scene": scene, "part": "rod_A", "part_file": "labels/parts/rod_A.ply",
              "frames": [{"frame": 0, "removed": [], "parts": parts,
                          "camera": {"K": K.tolist(), "T_world_cam": T_WC, "width": 640, "height": 480}}]}
        (sdir / "scene.json").write_text(json.dumps(sj))
        fn_imgs.append({"id": scene, "file_name": f"scenes/{scene:06d}/f00.depth.png",
                        "width": 640, "height": 480, "scene": scene, "frame": 0})
        for m in masks:
            fn_anns.append({"id": len(fn_anns) + 1, "image_id": scene, "category_id": cats[m["category"]]["id"],
                            "segmentation": _rle(m["mask"]), "iscrowd": 0, "part_id": m["part_id"]})
        for o in objects:
            ob_anns.append({"id": len(ob_anns) + 1, "image_id": scene, "category_id": 1,
                            "segmentation": _rle(o["mask"]), "iscrowd": 0, "part_id": o["part_id"]})
    ann = root / "annotations"
    ann.mkdir()
    (ann / "functions_test.json").write_text(json.dumps(
        {"images": fn_imgs, "annotations": fn_anns, "categories": taxonomy.categories("connecting_rod")}))
    (ann / "objects_test.json").write_text(json.dumps(
        {"images": fn_imgs, "annotations": ob_anns,
         "categories": taxonomy.object_categories(["connecting_rod"])}))
    (root / "dataset.json").write_text(json.dumps(
        {"format": "funcbin-dataset/1", "splits": {"test": list(SCENES)},
         "categories": taxonomy.categories("connecting_rod")}))
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return _write_dataset(tmp_path_factory.mktemp("ds") / "data")


def test_estimate_one_frame_writes_json_and_picture(dataset, tmp_path, capsys):
    out = tmp_path / "est"
    assert main(["estimate", "--oracle", "--dataset", str(dataset), "--scene", "1", "--out", str(out)]) == 0
    est = json.loads((out / "000001_f00.estimate.json").read_text())
    assert est["scene"] == 1 and est["frame"] == 0 and est["masks"] == "oracle"
    c = est["candidates"][0]
    rod = SCENES[1][0]
    big = rod.big_centre
    assert np.allclose(c["A"]["position_cam"], big, atol=1.5e-3)
    assert np.allclose(c["A"]["position_world"], [big[0], -big[1], FLOOR - big[2]], atol=1.5e-3)
    assert c["part_id"] == 1
    img = cv2.imread(str(out / "000001_f00.estimate.png"))
    assert img.shape == (480, 640, 3)
    # the chosen G is drawn red at its pixel
    u, v = (int(x) for x in (np.array(c["G"]["position_cam"][:2]) / c["G"]["position_cam"][2] * 615 + [320, 240]))
    assert tuple(img[v, u]) == (0, 0, 255)
    assert json.loads((out / "config.json").read_text())["method"] == "function"
    # same config, same bytes
    out2 = tmp_path / "est2"
    main(["estimate", "--oracle", "--dataset", str(dataset), "--scene", "1", "--out", str(out2)])
    assert (out / "000001_f00.estimate.json").read_bytes() == (out2 / "000001_f00.estimate.json").read_bytes()


def test_batch_over_a_split_and_baseline(dataset, tmp_path):
    out = tmp_path / "b"
    assert main(["estimate", "--oracle", "--dataset", str(dataset), "--split", "test",
                 "--method", "baseline", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [f["candidates"] for f in summary["frames"]] == [1, 2]
    assert json.loads((out / "000002_f00.estimate.json").read_text())["method"] == "baseline"


def test_estimate_eval_table_meets_the_targets_on_flat_rods(dataset, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["estimate-eval", "--oracle", "--dataset", str(dataset), "--split", "test",
                 "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert table.startswith("| method (oracle masks)")
    res = json.loads(out.with_suffix(".json").read_text())
    f = res["summary"]["function"]
    assert f["frames"] == 2 and f["estimated"] == 2
    assert f["a_within_5mm"] == 1.0 and f["g_on_grasping"] == 1.0 and f["same_part"] == 1.0
    assert f["a_err_median_mm"] < 1.5
    assert out.with_suffix(".md").read_text() == table


def test_cli_bad_input_is_one_line_exit_2(dataset, tmp_path, capsys):
    assert main(["estimate", "--oracle", "--dataset", str(dataset), "--scene", "9", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert "000009" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()  # nothing written
    assert main(["estimate", "--oracle", "--dataset", str(tmp_path / "none"), "--scene", "1",
                 "--out", str(tmp_path / "y")]) == 2
    assert "dataset.json" in capsys.readouterr().err
    assert main(["estimate", "--model", str(tmp_path / "m.pt"), "--dataset", str(dataset), "--scene", "1",
                 "--out", str(tmp_path / "y")]) == 2
    assert "model not found" in capsys.readouterr().err


def test_oracle_on_the_datagen_tiny_dataset(tiny_dataset, tmp_path, capsys):
    # datagen's own dataset (physics piles of rods A-D, 160x120): every frame of the
    # train and test splits gets an estimate whose A is within 5 mm of the assembly
    # hole's centre and whose G lies on a grasping region; with object_recog (w3 = 1)
    # G and A are on one part
    out = tmp_path / "ev"
    for split in ("train", "test"):
        assert main(["estimate-eval", "--oracle", "--dataset", str(tiny_dataset), "--split", split,
                     "--config", "configs/estimator/paper.yaml", "--out", str(out)]) == 0
        f = json.loads(out.with_suffix(".json").read_text())["summary"]["function"]
        assert f["estimated"] == f["frames"] > 0
        assert f["a_within_5mm"] == 1.0 and f["g_on_grasping"] == 1.0 and f["same_part"] == 1.0
    capsys.readouterr()
    est_dir = tmp_path / "est"
    assert main(["estimate", "--oracle", "--dataset", str(tiny_dataset), "--split", "test",
                 "--out", str(est_dir)]) == 0
    summary = json.loads((est_dir / "summary.json").read_text())
    for fr in summary["frames"]:
        est = json.loads((est_dir / f"{fr['scene']:06d}_f{fr['frame']:02d}.estimate.json").read_text())
        c = est["candidates"][0]
        # A in the world: near the bin floor (z = 0), inside the rods' reach
        assert -0.01 < c["A"]["position_world"][2] < 0.15
        assert len(c["G"]["angles_rad"]) == 3


def test_a_bad_frame_or_camera_is_refused_before_the_model_loads(tmp_path, capsys):
    # the model path does not exist: had it been loaded first, the error would name it
    depth = tmp_path / "frame.png"
    cv2.imwrite(str(depth), np.full((48, 64), 700, np.uint16))
    cam = tmp_path / "cam.yaml"
    cam.write_text("fx: 80\nfy: 80\ncx: 32\ncy: wide\nwidth: 64\nheight: 48\n")
    args = ["estimate", "--model", str(tmp_path / "none.pt"), "--depth", str(depth),
            "--camera", str(cam), "--out", str(tmp_path / "out")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "cam.yaml" in err and "cy" in err and "none.pt" not in err and len(err.splitlines()) == 1
    cam.write_text("fx: 80\nfy: 80\ncx: 32\ncy: 24\nwidth: 640\nheight: 480\n")
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "640 x 480" in err and "none.pt" not in err
    assert not (tmp_path / "out").exists()
