"""infer/: export a small trained model, reload it in a fresh process, predict, evaluate."""

import hashlib
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from infer_data import CFG, FAMILY, P_MAX, P_MIN, H, W, _scene

from funcbin.cli import main as cli
from funcbin.depth import encode_u8, m_to_mm, mm_to_m
from funcbin.labels import taxonomy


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
