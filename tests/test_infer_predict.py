"""infer/: predict with the exported tiny model, evaluate, overlays, thresholds, depth files."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from infer_data import FAMILY, P_MAX, P_MIN, _scene

from funcbin.cli import main as cli
from funcbin.depth import encode_u8, m_to_mm, mm_to_m
from funcbin.labels import taxonomy


def test_predict_on_dataset_scenes_writes_results_cocoeval_accepts(bundle, tiny_dataset, dataset, tmp_path):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gt_file = tiny_dataset / "annotations" / "functions_test.json"
    images = json.loads(gt_file.read_text())["images"][:2]
    inputs = [str(tiny_dataset / im["file_name"]) for im in images]
    assert cli(["predict", "--model", str(bundle), *inputs, "--out", str(tmp_path / "p"), "--score-threshold", "0"]) == 0
    results = json.loads((tmp_path / "p" / "results.json").read_text())
    ids = [im["id"] for im in images]
    assert results and {r["image_id"] for r in results} == set(ids)  # the dataset's ids, not 1..n
    gt = COCO(str(gt_file))
    # every result mask is an RLE of its image's size, and COCOeval scores them (a number)
    sizes = {im["id"]: [im["height"], im["width"]] for im in images}
    assert all(r["segmentation"]["size"] == sizes[r["image_id"]] for r in results)
    ev = COCOeval(gt, gt.loadRes(results), "segm")
    ev.params.imgIds = ids
    ev.evaluate()
    ev.accumulate()
    assert ev.eval["precision"].shape[2] == len(gt.getCatIds())
    written = json.loads((tmp_path / "p" / "images.json").read_text())["images"]
    assert [im["id"] for im in written] == ids
    over = cv2.imread(str(tmp_path / "p" / written[0]["overlay"]))
    assert over.shape == (images[0]["height"], images[0]["width"], 3)
    # inputs not all of one dataset (a PNG and an .npy in metres): ids 1..n in order;
    # nothing detected at score >= 1: the overlay is the eq. 1 grey image itself
    png = str(dataset / "scenes/000007/f00.depth.png")
    np.save(tmp_path / "cam.npy", _scene(8)[0])
    assert cli(["predict", "--model", str(bundle), png, str(tmp_path / "cam.npy"), "--out", str(tmp_path / "q"),
                "--score-threshold", "1"]) == 0
    written = json.loads((tmp_path / "q" / "images.json").read_text())["images"]
    assert [(im["id"], im["overlay"]) for im in written] == [(1, "overlays/f00.overlay.png"), (2, "overlays/cam.overlay.png")]
    grey = cv2.imread(str(tmp_path / "q" / "overlays" / "f00.overlay.png"))
    assert np.array_equal(grey[..., 0], encode_u8(mm_to_m(cv2.imread(png, -1)), P_MIN, P_MAX))
    assert json.loads((tmp_path / "q" / "results.json").read_text()) == []


def test_overlay_paints_masks_in_function_colours():
    from funcbin.infer.results import overlay

    d = np.full((50, 60), 0.75, np.float32)
    m = np.zeros((1, 50, 60), np.float32)
    m[0, 20:35, 20:35] = 1
    cats = taxonomy.categories(FAMILY)
    det = {"boxes": np.array([[20, 20, 35, 35]], np.float32), "labels": np.array([1]), "scores": np.array([0.9]), "masks": m}
    img = overlay(d, det, cats, P_MIN, P_MAX)
    grey = encode_u8(d, P_MIN, P_MAX)[0, 0]
    blue = np.array(taxonomy.BY_NAME["grasping"].color[::-1])  # BGR
    assert np.allclose(img[30, 30], 0.45 * grey + 0.55 * blue, atol=1)
    assert np.array_equal(img[45, 5], [grey] * 3)


def test_coco_eval_of_ground_truth_is_ap_one_per_category(dataset):
    from funcbin.infer.results import coco_eval, table

    gt = json.loads((dataset / "annotations" / "functions_test.json").read_text())
    perfect = [dict(a, score=1.0) for a in gt["annotations"]]
    rep = coco_eval(gt, perfect)
    for iou_type in ("segm", "bbox"):
        per = rep[iou_type]["per_category"]
        assert per["grasping"]["AP"] == pytest.approx(1.0) and per["action_big_end"]["AP50"] == pytest.approx(1.0)
        assert per["action_small_end"]["AP"] is None and per["action_small_end"]["gt"] == 0
        assert rep[iou_type]["AP"] == pytest.approx(1.0)
    assert coco_eval(gt, [])["segm"]["per_category"]["grasping"]["AP"] == 0.0
    assert "action_assist_big_end" in table(rep)


def test_evaluate_prints_table_and_writes_json(bundle, tiny_dataset, dataset, tmp_path, capsys):
    assert cli(["evaluate", "--model", str(bundle), "--dataset", str(tiny_dataset), "--split", "test",
                "--limit", "2", "--json", str(tmp_path / "ev.json")]) == 0
    out = capsys.readouterr().out
    rep = json.loads((tmp_path / "ev.json").read_text())
    assert rep["images"] == 2 and rep["detections"] > 0
    # a category with ground truth in the two images gets an AP; one without gets none
    gt = json.loads((tiny_dataset / "annotations" / "functions_test.json").read_text())
    ids = {im["id"] for im in gt["images"][:2]}
    present = {a["category_id"] for a in gt["annotations"] if a["image_id"] in ids}
    assert present
    for c in taxonomy.categories(FAMILY):
        assert c["name"] in out
        for t in ("segm", "bbox"):
            ap = rep[t]["per_category"][c["name"]]["AP"]
            assert (ap is not None and 0.0 <= ap <= 1.0) if c["id"] in present else ap is None, (c, ap)
    assert cli(["evaluate", "--model", str(bundle), "--dataset", str(dataset), "--split", "val"]) == 2
    assert "no annotations for split 'val'" in capsys.readouterr().err


def test_predictor_batches_like_single_images(bundle):
    from funcbin import infer

    p = infer.load(bundle, batch_size=2)
    assert p.kind == "torchscript" and p.categories == taxonomy.categories(FAMILY)
    a, b = _scene(7)[0], _scene(8)[0]
    batch = p([a, b])
    assert len(batch) == 2
    single = p(m_to_mm(b), score_threshold=0.1)  # uint16 millimetres
    assert np.all(single["scores"] >= 0.1)
    keep = batch[1]["scores"] >= 0.1
    assert np.array_equal(batch[1]["labels"][keep], single["labels"])
    assert np.allclose(batch[1]["boxes"][keep], single["boxes"], atol=1e-2)


def test_score_threshold_drops_detections_before_their_masks_and_changes_nothing_else(bundle, checkpoint):
    from funcbin import infer

    for path in (bundle, checkpoint):
        p = infer.load(path)
        floor = float(p.module.model.roi_heads.score_thresh)
        depth = _scene(7)[0]
        every = p(depth)
        th = float(np.median(every["scores"]))  # half of them above
        kept = p(depth, score_threshold=th)
        keep = every["scores"] >= th
        assert 0 < len(kept["scores"]) < len(every["scores"]) and len(kept["scores"]) == keep.sum()
        for k in ("boxes", "labels", "scores", "masks"):
            assert np.allclose(every[k][keep], kept[k], atol=1e-5), k
        assert float(p.module.model.roi_heads.score_thresh) == floor  # restored for the next call


def test_mask_threshold_goes_from_the_model_config_to_the_predictor_results_and_estimator(bundle, checkpoint, tmp_path):
    from pycocotools import mask as mask_util

    from funcbin import infer
    from funcbin.estimator.sources import model_masks
    from funcbin.infer.results import to_coco

    assert json.loads(bundle.with_suffix(".json").read_text())["mask_threshold"] == 0.5
    ck = torch.load(checkpoint, weights_only=True)
    ck["model_config"]["mask_threshold"] = 0.3
    low = tmp_path / "low.pt"
    torch.save(ck, low)
    p = infer.load(low)
    assert p.mask_threshold == 0.3 and infer.load(bundle).mask_threshold == 0.5
    depth = _scene(7)[0]
    det = p(depth)
    assert len(det["scores"]) > 0
    recs = to_coco(det, 7, p.mask_threshold)
    for r, m in zip(recs, det["masks"], strict=True):
        assert np.array_equal(mask_util.decode(r["segmentation"]).astype(bool), m >= 0.3)
    own = model_masks(p, depth, None, 0.0)  # the estimator's default: the model's own cut
    given = model_masks(p, depth, 0.9, 0.0)
    assert [m["mask"].sum() for m in own] == [int((m >= 0.3).sum()) for m in det["masks"]]
    assert [m["mask"].sum() for m in given] == [int((m >= 0.9).sum()) for m in det["masks"]]
    assert sum(m["mask"].sum() for m in own) > sum(m["mask"].sum() for m in given)  # soft masks: the cut matters


def test_depth_files_that_would_give_silent_nonsense_are_refused(bundle, tiny_dataset, tmp_path, capsys):
    import shutil

    d = _scene(8)[0]
    np.save(tmp_path / "mm.npy", d * 1000.0)  # float millimetres
    np.save(tmp_path / "nan.npy", np.full_like(d, np.nan))
    for name, why in (("mm.npy", "look like millimetres"), ("nan.npy", "no pixel has a depth")):
        assert cli(["predict", "--model", str(bundle), str(tmp_path / name), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and name in err[0] and why in err[0], err
    assert not (tmp_path / "o").exists()
    # a dataset whose depth image was replaced by one of another size: evaluate says which (its
    # scene's checksums catch it when the split opens, before the size would)
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    im = json.loads((ds / "annotations" / "functions_test.json").read_text())["images"][0]
    cv2.imwrite(str(ds / im["file_name"]), np.full((50, 60), 700, np.uint16))
    assert cli(["evaluate", "--model", str(bundle), "--dataset", str(ds), "--split", "test", "--limit", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    scene, name = Path(im["file_name"]).parent.as_posix(), Path(im["file_name"]).name
    assert err.startswith("funcbin evaluate: error: ") and f"{scene}: scene damaged: {name}" in err, err
    # a COCO file without a key the readers need
    ann = ds / "annotations" / "functions_test.json"
    coco = json.loads(ann.read_text())
    del coco["annotations"][0]["segmentation"]
    ann.write_text(json.dumps(coco))
    assert cli(["evaluate", "--model", str(bundle), "--dataset", str(ds), "--split", "test"]) == 2
    assert "annotations[0] has no 'segmentation'" in capsys.readouterr().err
