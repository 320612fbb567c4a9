"""infer/: export a small trained model, reload it in a fresh process, predict, evaluate."""

import hashlib
import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
import torch

from funcbin.cli import main as cli
from funcbin.depth import encode_u8, m_to_mm, mm_to_m
from funcbin.labels import taxonomy

FAMILY = "connecting_rod"
P_MIN, P_MAX = 0.5, 1.0
H, W = 128, 160
CFG = dict(arch="resnet18_fpn_tiny", min_size=128, max_size=160, rpn_batch_size_per_image=64,
           box_batch_size_per_image=64)


def _scene(i):
    """Depth (H, W) metres and its function masks: a rod-ish bar and a ring with a hole."""
    rng = np.random.default_rng([7, i])
    d = np.full((H, W), 0.9, np.float32)
    cx, cy = int(rng.integers(50, 110)), int(rng.integers(45, 85))
    bar = np.zeros((H, W), np.uint8)
    cv2.rectangle(bar, (cx - 40, cy - 6), (cx + 10, cy + 6), 1, -1)
    ring = np.zeros((H, W), np.uint8)
    cv2.circle(ring, (cx + 22, cy), 18, 1, -1)
    hole = np.zeros((H, W), np.uint8)
    cv2.circle(hole, (cx + 22, cy), 9, 1, -1)
    ring &= 1 - hole
    bar &= 1 - ring - hole
    d[bar > 0] = 0.8
    d[ring > 0] = 0.78
    cat = {c["name"]: c["id"] for c in taxonomy.categories(FAMILY)}
    masks = [(cat["grasping"], bar), (cat["action_assist_big_end"], ring), (cat["action_big_end"], hole)]
    return d, masks


def _coco(image_ids, scenes, split):
    from pycocotools import mask as mask_util

    images, anns = [], []
    for iid, s in zip(image_ids, scenes, strict=True):
        images.append({"id": iid, "file_name": f"scenes/{s:06d}/f00.depth.png", "width": W, "height": H,
                       "scene": s, "frame": 0})
        for cid, m in _scene(s)[1]:
            rle = mask_util.encode(np.asfortranarray(m))
            x, y, w, h = cv2.boundingRect(m)
            rle["counts"] = rle["counts"].decode()
            anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": cid, "segmentation": rle,
                         "area": int(m.sum()), "bbox": [x, y, w, h], "iscrowd": 0, "part_id": 1, "region": "r"})
    return {"images": images, "annotations": anns, "categories": taxonomy.categories(FAMILY)}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A dataset laid out as CONTRACTS.md says: scenes 1-6 train, 7-8 test (image ids 21, 22)."""
    root = tmp_path_factory.mktemp("ds")
    (root / "annotations").mkdir()
    for s in range(1, 9):
        (root / "scenes" / f"{s:06d}").mkdir(parents=True)
        cv2.imwrite(str(root / "scenes" / f"{s:06d}" / "f00.depth.png"), m_to_mm(_scene(s)[0]))
    splits = {"train": ([1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5, 6]), "test": ([21, 22], [7, 8])}
    for split, (ids, scenes) in splits.items():
        (root / "annotations" / f"functions_{split}.json").write_text(json.dumps(_coco(ids, scenes, split)))
    (root / "dataset.json").write_text(json.dumps({"format": "funcbin-dataset/1", "categories": taxonomy.categories(FAMILY),
                                                   "encoding": {"p_min_m": P_MIN, "p_max_m": P_MAX}}))
    return root


def _input(d):
    return torch.from_numpy(encode_u8(d, P_MIN, P_MAX).astype(np.float32) / 255).expand(3, -1, -1).contiguous()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A resnet18_fpn_tiny trained for a few steps, saved in the CONTRACTS.md checkpoint format."""
    from funcbin.train.model import ModelConfig, build_model

    torch.manual_seed(0)
    cfg = ModelConfig(**CFG)
    model = build_model(cfg, taxonomy.num_classes(FAMILY))
    # a few small steps: enough to be a trained checkpoint, few enough that the heads
    # still keep detections above torchvision's 0.05 score floor
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.002, momentum=0.9)
    model.train()
    for step in range(3):
        images, targets = [], []
        for s in (step + 1,):
            d, masks = _scene(s)
            images.append(_input(d))
            ms = np.stack([m for _, m in masks])
            boxes = [[x, y, x + w, y + h] for x, y, w, h in (cv2.boundingRect(m) for m in ms)]
            targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32),
                            "labels": torch.tensor([c for c, _ in masks]), "masks": torch.from_numpy(ms)})
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    path = tmp_path_factory.mktemp("ckpt") / "last.pt"
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": {}, "epoch": 1,
                "step": 3, "model_config": cfg.to_dict(), "train_config": {"lr": 0.01, "epochs": 1},
                "categories": taxonomy.categories(FAMILY), "family": FAMILY,
                "input": {"encoding": "depth_u8", "p_min_m": P_MIN, "p_max_m": P_MAX, "channels": "depth3"},
                "metrics": {"segm_AP": 0.01, "loss": float(loss.detach())}}, path)
    return path


@pytest.fixture(scope="module")
def bundle(checkpoint, dataset):
    out = checkpoint.parent / "export" / "model.pt"
    assert cli(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--dataset", str(dataset),
                "--samples", "1"]) == 0
    return out


def test_model_encodes_raw_depth_as_eq1_over_255_metres_or_millimetres(checkpoint):
    from funcbin.infer.build import eager_from_checkpoint
    from funcbin.infer.files import read_checkpoint

    module, _ = eager_from_checkpoint(read_checkpoint(checkpoint), checkpoint)
    d = np.array([[0.0, 0.5, 0.7, 1.0, 1.3, np.nan]], np.float32)
    want = encode_u8(d, P_MIN, P_MAX)[None].astype(np.float32) / 255
    got = module.encode_depth(torch.from_numpy(d))
    assert got.shape == (3, 1, 6) and np.allclose(got.numpy(), want)
    mm = torch.from_numpy(m_to_mm(d))  # uint16
    assert np.allclose(module.encode_depth(mm).numpy(), want)


def test_model_json_names_taxonomy_categories_and_checkpoint_hash(bundle, checkpoint):
    meta = json.loads(bundle.with_suffix(".json").read_text())
    assert meta["categories"] == taxonomy.categories(FAMILY)
    assert meta["family"] == FAMILY and meta["num_classes"] == taxonomy.num_classes(FAMILY)
    assert meta["checkpoint"]["sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert meta["input"]["p_min_m"] == P_MIN and meta["input"]["channels"] == "depth3"
    assert meta["image_size"] == {"min_size": 128, "max_size": 160, "height": H, "width": W}
    assert meta["train_config"] == {"lr": 0.01, "epochs": 1} and meta["metrics"]["segm_AP"] == 0.01
    assert meta["parity"]["samples"] == 1 and meta["parity"]["detections"] > 0
    assert not list(bundle.parent.glob(".*tmp*")), "temporary files left behind"


FRESH = """
import json, sys
import numpy as np, torch, torchvision
m = torch.jit.load(sys.argv[1])
d = np.load(sys.argv[2])
raw = m(torch.from_numpy(d))
assert "train" not in sys.modules and "infer" not in sys.modules
from funcbin import infer
batch = infer.load(sys.argv[1])([np.round(d * 1000).astype(np.uint16)] * 2)  # millimetres, batched
assert "train" not in sys.modules, "loading model.pt imported training code"
np.savez(sys.argv[3], **{"m_" + k: v.numpy() for k, v in raw.items()},
         **{"b1_" + k: v for k, v in batch[1].items()})
print(json.dumps(json.loads(m.meta)["categories"]))
"""


def test_exported_model_in_fresh_process_gives_eager_outputs(bundle, checkpoint, tmp_path):
    from funcbin import infer

    d = mm_to_m(m_to_mm(_scene(7)[0]))
    np.save(tmp_path / "d.npy", d)
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(FRESH), str(bundle), str(tmp_path / "d.npy"),
                        str(tmp_path / "o.npz")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout) == taxonomy.categories(FAMILY)
    got = np.load(tmp_path / "o.npz")
    eager = infer.load(checkpoint)
    assert eager.kind == "checkpoint"
    ref = eager(d)
    assert len(ref["scores"]) > 0
    for prefix in ("m_", "b1_"):
        assert np.array_equal(got[prefix + "labels"], ref["labels"]), prefix
        assert np.allclose(got[prefix + "boxes"], ref["boxes"], atol=1e-3), prefix
        assert np.allclose(got[prefix + "scores"], ref["scores"], atol=1e-5), prefix
        assert got[prefix + "masks"].shape == (len(ref["scores"]), H, W)
        assert np.abs(got[prefix + "masks"] - ref["masks"]).max() < 1e-3, prefix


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


def _foreign_torchscript(path):
    from funcbin.infer.files import quiet_torchscript

    with quiet_torchscript():
        torch.jit.script(torch.nn.Linear(2, 2)).save(str(path))


@pytest.mark.parametrize(
    "make",
    [
        lambda p: p.write_bytes(np.random.default_rng(0).bytes(2000)),
        lambda p: torch.save(torch.nn.Linear(2, 2).state_dict(), p),
        lambda p: torch.save({"model": {}, "epoch": 3}, p),
        _foreign_torchscript,
        lambda p: p.write_bytes(b"PK\x03\x04 truncated zip"),
        None,
    ],
    ids=["random-bytes", "state-dict", "not-funcbin-dict", "foreign-torchscript", "broken-zip", "missing"],
)
def test_bad_model_file_is_one_line_exit_2(make, tmp_path, dataset, capsys):
    bad = tmp_path / "bad.pt"
    if make:
        make(bad)
    depth = str(dataset / "scenes/000007/f00.depth.png")
    for argv in (["predict", "--model", str(bad), depth, "--out", str(tmp_path / "o")],
                 ["export", "--checkpoint", str(bad), "--out", str(tmp_path / "m.pt")]):
        capsys.readouterr()
        assert cli(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(bad) in err[0], err
    assert not (tmp_path / "o").exists() and not (tmp_path / "m.pt").exists()


def test_export_writes_nothing_when_parity_fails(checkpoint, monkeypatch, tmp_path, capsys):
    import funcbin.infer.export as infer_export
    from funcbin.infer.build import eager_from_checkpoint
    from funcbin.infer.files import read_checkpoint

    def other_weights(module):
        other, _ = eager_from_checkpoint(read_checkpoint(checkpoint), checkpoint)
        with torch.no_grad():
            other.model.roi_heads.box_predictor.bbox_pred.bias.add_(3.0)
        return other

    monkeypatch.setattr(infer_export, "_script", other_weights)
    out = tmp_path / "model.pt"
    assert cli(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--samples", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "parity check failed" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_compare_detections_tolerates_only_score_floor_stragglers():
    from funcbin.infer.export import Tolerance, compare_detections

    m = np.zeros((3, 4, 4), np.float32)
    m[:, 1:3, 1:3] = 1
    ref = {"boxes": np.array([[0, 0, 4, 4], [1, 1, 3, 3], [0, 0, 2, 2]], np.float32),
           "labels": np.array([1, 2, 1]), "scores": np.array([0.9, 0.5, 0.0505], np.float32), "masks": m}
    tol = Tolerance()
    assert compare_detections(ref, ref, tol, 0.05)[0] == []
    drop_floor = {k: v[:2] for k, v in ref.items()}
    assert compare_detections(ref, drop_floor, tol, 0.05)[0] == []
    shifted = dict(ref, boxes=ref["boxes"] + np.array([2, 0, 2, 0], np.float32))
    # both confident detections unmatched, each way; the one at the score floor tolerated
    assert len(compare_detections(ref, shifted, tol, 0.05)[0]) == 4
    relabelled = dict(ref, labels=np.array([1, 3, 1]))
    assert compare_detections(ref, relabelled, tol, 0.05)[0]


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


def test_objects_checkpoint_gets_object_categories_and_bad_family_is_user_error():
    from funcbin.errors import UserError
    from funcbin.infer.build import meta_of

    ck = {"family": "connecting_rod+bolt", "task": "objects", "model_config": CFG,
          "input": {"encoding": "depth_u8", "p_min_m": P_MIN, "p_max_m": P_MAX, "channels": "depth3"}}
    meta = meta_of(ck, "objects.pt")
    assert meta["categories"] == taxonomy.object_categories(["connecting_rod", "bolt"]) and meta["num_classes"] == 3
    with pytest.raises(UserError, match="piston"):
        meta_of(dict(ck, family="piston", task="functions"), "x.pt")
    with pytest.raises(UserError, match="differ from labels.taxonomy"):
        meta_of(dict(ck, family="bolt", task="functions", categories=taxonomy.categories(FAMILY)), "x.pt")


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
    # a dataset whose depth image was replaced by one of another size: evaluate says which
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    im = json.loads((ds / "annotations" / "functions_test.json").read_text())["images"][0]
    cv2.imwrite(str(ds / im["file_name"]), np.full((50, 60), 700, np.uint16))
    assert cli(["evaluate", "--model", str(bundle), "--dataset", str(ds), "--split", "test", "--limit", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert err.startswith("funcbin evaluate: error: ") and "is 50x60 but its dataset says" in err, err
    # a COCO file without a key the readers need
    ann = ds / "annotations" / "functions_test.json"
    coco = json.loads(ann.read_text())
    del coco["annotations"][0]["segmentation"]
    ann.write_text(json.dumps(coco))
    assert cli(["evaluate", "--model", str(bundle), "--dataset", str(ds), "--split", "test"]) == 2
    assert "annotations[0] has no 'segmentation'" in capsys.readouterr().err


def test_export_with_fewer_proposals_keeps_them_in_the_model_and_model_json(checkpoint, dataset, tmp_path, capsys):
    from funcbin import infer

    out, n = tmp_path / "few.pt", 100  # 100: the checkpoint's box_detections_per_img (ModelConfig's default)
    assert cli(["export", "--checkpoint", str(checkpoint), "--out", str(out), "--dataset", str(dataset),
                "--samples", "1", "--proposals", str(n)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["model_config"]["rpn_proposals_test"] == n
    rpn = infer.load(out).module.model.rpn
    assert rpn._pre_nms_top_n["testing"] == rpn._post_nms_top_n["testing"] == n  # parity was checked on it
    # fewer than the detections kept a frame: refused with the key's name
    assert cli(["export", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "bad.pt"),
                "--proposals", str(n - 1)]) == 2
    assert "rpn_proposals_test" in capsys.readouterr().err and not (tmp_path / "bad.pt").exists()
