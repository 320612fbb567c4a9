"""train/: encoding, dataset, model, training loop, resume, DDP and bad input."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from funcbin.cli import main as cli_main
from funcbin.errors import UserError
from funcbin.labels import taxonomy
from funcbin.train.data import AugConfig, DepthCocoDataset, open_split
from funcbin.train.model import ModelConfig, build_model
from funcbin.train.synthetic import write_dataset
from funcbin.train.train import DataConfig, OptimConfig, TrainConfig, load_checkpoint, main

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(arch="resnet18_fpn_tiny", min_size=96, max_size=128, anchor_sizes=[8, 16, 32, 64, 128],
            rpn_batch_size_per_image=64, box_batch_size_per_image=64)
NO_AUG = AugConfig(hflip=0.0, vflip=0.0, rot90=0.0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_cfg(**kw) -> TrainConfig:
    data = kw.pop("data", {})
    optim = kw.pop("optim", {})
    return TrainConfig(
        seed=0, epochs=kw.pop("epochs", 1), device="cpu", amp=False,
        model=ModelConfig(**{**TINY, **kw.pop("model", {})}),
        data=DataConfig(**{"batch_size": 2, "max_val_images": 1, "aug": NO_AUG, **data}),
        optim=OptimConfig(**{"name": "sgd", "lr": 0.02, "warmup_steps": 5, "clip_grad_norm": 10.0, **optim}),
        **kw,
    )




# ---------------------------------------------------------------- model


def test_pretrained_local_file_and_missing_weights(tmp_path):
    torch.manual_seed(0)
    src = build_model(ModelConfig(**TINY), 6)
    path = tmp_path / "w.pth"
    torch.save(src.state_dict(), path)
    torch.manual_seed(1)
    dst = build_model(ModelConfig(**{**TINY, "pretrained": str(path)}), 6)
    assert all(torch.equal(v, dst.state_dict()[k]) for k, v in src.state_dict().items())
    # another class count: the backbone loads, the predictors stay freshly sized
    other = build_model(ModelConfig(**{**TINY, "pretrained": str(path)}), 3)
    assert other.roi_heads.box_predictor.cls_score.out_features == 3
    assert torch.equal(other.backbone.body.conv1.weight, src.backbone.body.conv1.weight)
    # a bare backbone state dict (e.g. a torchvision resnet18 file) fills the trunk
    torch.save(src.backbone.body.state_dict(), tmp_path / "trunk.pth")
    trunk = build_model(ModelConfig(**{**TINY, "pretrained": str(tmp_path / "trunk.pth")}), 6)
    assert torch.equal(trunk.backbone.body.layer4[1].conv2.weight, src.backbone.body.layer4[1].conv2.weight)
    with pytest.raises(UserError, match="does not exist"):
        build_model(ModelConfig(**{**TINY, "pretrained": str(tmp_path / "nope.pth")}), 6)
    with pytest.raises(UserError, match="no COCO weights"):
        build_model(ModelConfig(**{**TINY, "pretrained": "coco"}), 6)


def test_head_norm_puts_group_norm_in_fpn_and_mask_head_and_checks_the_arch():
    plain = build_model(ModelConfig(**TINY), 6)
    normed = build_model(ModelConfig(**{**TINY, "head_norm": "gn"}), 6)
    def gn_in(m):
        return sum(isinstance(x, torch.nn.GroupNorm) for x in m.modules())
    assert gn_in(plain.backbone.fpn) == gn_in(plain.roi_heads.mask_head) == 0
    assert gn_in(normed.backbone.fpn) == 8 and gn_in(normed.roi_heads.mask_head) == 2  # 4 inner + 4 layer convs
    normed.eval()
    with torch.inference_mode():
        assert set(normed([torch.rand(3, 72, 96)])[0]) >= {"boxes", "labels", "scores", "masks"}
    with pytest.raises(ValueError, match="head_norm"):
        ModelConfig(arch="maskrcnn_resnet50_fpn_v2", head_norm="gn")
    with pytest.raises(ValueError, match="head_norm"):
        ModelConfig(**{**TINY, "head_norm": "bn"})


def test_mask_roi_size_and_head_layers_shape_the_mask_head_and_its_masks_are_twice_the_grid():
    model = build_model(ModelConfig(**{**TINY, "mask_roi_size": 21, "mask_head_layers": [32, 48]}), 6)
    assert model.roi_heads.mask_roi_pool.output_size == (21, 21)
    convs = [m for m in model.roi_heads.mask_head.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32, 48] and model.roi_heads.mask_predictor.mask_fcn_logits.out_channels == 6
    logits = []
    model.roi_heads.mask_predictor.register_forward_hook(lambda m, i, o: logits.append(o.shape))
    img = torch.rand(3, 72, 96)
    target = {"boxes": torch.tensor([[10.0, 10.0, 50.0, 40.0]]), "labels": torch.tensor([1]),
              "masks": torch.zeros(1, 72, 96, dtype=torch.uint8)}
    target["masks"][0, 15:35, 15:45] = 1
    model.train()
    losses = model([img], [target])
    assert torch.isfinite(losses["loss_mask"]) and logits[-1][-2:] == (42, 42)
    model.eval()
    with torch.inference_mode():
        assert model([img])[0]["masks"].shape[-2:] == (72, 96)
    with pytest.raises(ValueError, match="mask_roi_size"):
        ModelConfig(**{**TINY, "mask_roi_size": 3})
    with pytest.raises(ValueError, match="mask_head_layers"):
        ModelConfig(arch="maskrcnn_resnet50_fpn_v2", mask_head_layers=[64])
    with pytest.raises(ValueError, match="mask_threshold"):
        ModelConfig(**{**TINY, "mask_threshold": 1.0})


# ---------------------------------------------------------------- training


def _ious(model, ds) -> list[float]:
    """Best IoU of each training mask with a prediction of its class (score > 0.3)."""
    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(len(ds.ids)):
            img, t = ds[i]
            p = model([img])[0]
            pm = (p["masks"][:, 0] > 0.5).numpy()
            for g, lab in zip(t["masks"].numpy().astype(bool), t["labels"].tolist(), strict=True):
                ks = np.flatnonzero((p["labels"].numpy() == lab) & (p["scores"].numpy() > 0.3))
                out.append(max([(pm[k] & g).sum() / (pm[k] | g).sum() for k in ks], default=0.0))
    return out


def test_tiny_overfit_recovers_training_masks(tmp_path):
    ds_dir = write_dataset(tmp_path / "of", n_train=2, n_val=1, parts=(1, 1), seed=5)
    cfg = tiny_cfg(epochs=4, eval_every=4, data={"repeat": 20, "val_split": "train", "max_val_images": 0})
    rec = main(cfg, ds_dir, tmp_path / "run", show_progress=False)
    hist = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [h["train"]["steps"] for h in hist] == [20] * 4
    assert hist[-1]["train"]["loss"] < 0.35 * hist[0]["train"]["loss"]
    # ten regions: each one traced under IoU 0.5 costs about 0.1 of AP50 (measured 0.82)
    assert rec["val"]["segm"]["AP50"] > 0.6
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    model = build_model(ModelConfig(**ckpt["model_config"]), len(ckpt["categories"]) + 1)
    model.load_state_dict(ckpt["model"])
    ious = _ious(model, DepthCocoDataset(open_split(ds_dir, "functions", "train")))
    # every training region is found and most are traced; at 96 x 128 px a small ring is a
    # few dozen pixels, where a one-pixel boundary shift moves its IoU by ~0.1, so the bound
    # on the worst region is "found" (0.3), not "traced" (measured: worst 0.48, mean 0.71,
    # median 0.73 on CPUs of this kind)
    assert len(ious) >= 8 and min(ious) > 0.3, ious
    assert np.median(ious) > 0.6 and np.mean(ious) > 0.6, ious
    assert (tmp_path / "run" / "curves.png").stat().st_size > 10_000


def test_resume_equals_unbroken_run_and_checkpoint_is_weights_only(syn, tmp_path):
    cfg = tiny_cfg(epochs=2, keep_checkpoints="all",
                   data={"workers": 1, "aug": AugConfig(depth_noise_m=0.001, dropout=0.01, scale_jitter=0.1)})
    main(cfg, syn, tmp_path / "a", show_progress=False)
    ck = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    assert ck["epoch"] == 2 and ck["step"] == 6 and ck["family"] == "connecting_rod"
    assert ck["input"] == {"encoding": "depth_u8", "p_min_m": 0.5, "p_max_m": 1.0, "channels": "depth3"}
    assert ck["categories"] == taxonomy.categories("connecting_rod")
    assert ck["model_config"] == cfg.model.to_dict()
    # a run stopped after epoch 1, then resumed; its checkpoint predates three ModelConfig
    # fields, which it holds at their defaults
    (tmp_path / "b").mkdir()
    old = torch.load(tmp_path / "a" / "epoch_001.pt", weights_only=True)
    for key in ("mask_roi_size", "mask_head_layers", "mask_threshold"):
        del old["model_config"][key]
    torch.save(old, tmp_path / "b" / "last.pt")
    with pytest.raises(UserError, match="--resume"):
        main(cfg, syn, tmp_path / "b", show_progress=False)
    main(cfg, syn, tmp_path / "b", resume=True, show_progress=False)
    ca = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    cb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["model"]
    assert ca.keys() == cb.keys() and all(torch.equal(ca[k], cb[k]) for k in ca)
    ha = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    hb = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["train"]["loss"] for x in ha] == [json.loads(x)["train"]["loss"] for x in hb]


def test_loss_weights_scale_each_loss_in_the_sum_trained_on(syn):
    from torch.utils.data import DataLoader

    from funcbin.train.data import collate
    from funcbin.train.engine import train_one_epoch

    ds = DepthCocoDataset(open_split(syn, "functions", "train"), "depth3", NO_AUG, seed=0)
    loader = DataLoader(ds, batch_size=2, collate_fn=collate)
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY), 6)
    head = [p.detach().clone() for p in model.roi_heads.mask_predictor.parameters()]
    box = [p.detach().clone() for p in model.roi_heads.box_predictor.parameters()]
    opt = torch.optim.SGD(model.parameters(), lr=0.02)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    stats = train_one_epoch(model, opt, sched, loader, torch.device("cpu"), 1, show_progress=False,
                            loss_weights={"loss_mask": 0.0})
    # a zero weight: the mask predictor, which only the mask loss reaches, learns nothing
    assert all(torch.equal(a, b) for a, b in zip(head, model.roi_heads.mask_predictor.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(box, model.roi_heads.box_predictor.parameters(), strict=True))
    assert stats["losses"]["loss_mask"] > 0  # reported unweighted
    with pytest.raises(ValueError, match="loss_weights"):
        OptimConfig(loss_weights={"loss_masks": 2.0})
    with pytest.raises(ValueError, match="loss_weights"):
        OptimConfig(loss_weights={"loss_mask": -1.0})


def test_non_finite_loss_stops_with_a_message(syn, tmp_path):
    from funcbin.train.engine import TrainingDiverged

    cfg = tiny_cfg(optim={"lr": 1e12, "warmup_steps": 0, "clip_grad_norm": 0.0}, epochs=3)
    with pytest.raises(TrainingDiverged, match="lower optim.lr"):
        main(cfg, syn, tmp_path / "nan", show_progress=False)
    assert not (tmp_path / "nan" / "last.pt").exists()  # diverged in epoch 1: no checkpoint


# ---------------------------------------------------------------- DDP


DDP_CFG = dict(epochs=1, optim={"warmup_steps": 0, "lr": 0.005})


def test_torchrun_two_processes_agree_with_one(syn, tmp_path):
    script = tmp_path / "run_ddp.py"
    script.write_text(
        "import sys, torch\n"
        "torch.set_num_threads(1)\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from tests.test_train import DDP_CFG, tiny_cfg\n"
        "from train.train import main\n"
        "main(tiny_cfg(**DDP_CFG), sys.argv[1], sys.argv[2], show_progress=False)\n"
    )
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                        str(script), str(syn), str(tmp_path / "ddp")],
                       env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    main(tiny_cfg(**DDP_CFG), syn, tmp_path / "one", show_progress=False)  # one process, same global batch
    a = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "one" / "last.pt", weights_only=True)
    assert a["step"] == 3 and b["step"] == 3  # 5 images, global batch 2 -> 3 steps
    assert json.loads((tmp_path / "ddp" / "config.json").read_text())["world_size"] == 2
    torch.manual_seed(0)
    init = build_model(ModelConfig(**TINY), 6).state_dict()
    moved = diff = 0.0
    for k, v in init.items():
        if v.is_floating_point():
            moved += float((b["model"][k] - v).pow(2).sum())
            diff += float((a["model"][k] - b["model"][k]).pow(2).sum())
    # same data order and averaged gradients: the runs differ by the proposal sampling's
    # randomness only, much less than either moved from the common initialisation
    assert moved > 0 and diff < 0.25 * moved, (diff, moved)


# ---------------------------------------------------------------- bad input


def _cli(args, capsys) -> tuple[int, str]:
    code = cli_main(["train", "--no-progress", *map(str, args)])
    return code, capsys.readouterr().err.strip()


def test_bad_input_is_one_line_exit_2(syn, tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"model: {json.dumps(TINY)}\ndata: {{batch_size: 2}}\nepochs: 1\n")
    # not one of our datasets
    (tmp_path / "notads").mkdir()
    code, err = _cli(["--config", cfg, "--dataset", tmp_path / "notads", "--out", tmp_path / "o1"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "not a funcbin dataset" in err
    # categories that do not match the taxonomy / the model
    bad = tmp_path / "badcats"
    shutil.copytree(syn, bad)
    f = bad / "annotations" / "functions_train.json"
    coco = json.loads(f.read_text())
    coco["categories"] = coco["categories"][:3]
    f.write_text(json.dumps(coco))
    code, err = _cli(["--config", cfg, "--dataset", bad, "--out", tmp_path / "o2"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "differ from labels.taxonomy.categories" in err
    # an empty split
    empty = tmp_path / "empty"
    shutil.copytree(syn, empty)
    f = empty / "annotations" / "functions_val.json"
    coco = json.loads(f.read_text())
    coco["images"], coco["annotations"] = [], []
    f.write_text(json.dumps(coco))
    code, err = _cli(["--config", cfg, "--dataset", empty, "--out", tmp_path / "o3"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "has no images" in err
    # a config key that does not exist, a family that is not the dataset's
    cfg2 = tmp_path / "c2.yaml"
    cfg2.write_text("optim: {lr: 0.1, lrr: 2}\n")
    code, err = _cli(["--config", cfg2, "--dataset", syn, "--out", tmp_path / "o4"], capsys)
    assert code == 2 and "unknown key optim.lrr" in err
    cfg3 = tmp_path / "c3.yaml"
    cfg3.write_text(cfg.read_text() + "family: bolt\n")
    code, err = _cli(["--config", cfg3, "--dataset", syn, "--out", tmp_path / "o5"], capsys)
    assert code == 2 and "'bolt'" in err
    for o in ("o1", "o2", "o3", "o4", "o5"):
        assert not (tmp_path / o).exists()  # nothing half-written


def test_resume_into_a_run_of_other_categories_is_refused(syn, tmp_path):
    cfg = tiny_cfg(epochs=1)
    ck = {"model": {}, "model_config": cfg.model.to_dict(), "categories": taxonomy.categories("bolt")}
    (tmp_path / "r").mkdir()
    torch.save(ck, tmp_path / "r" / "last.pt")
    with pytest.raises(UserError, match="trained on categories"):
        main(cfg, syn, tmp_path / "r", resume=True, show_progress=False)


def test_shipped_configs_load():
    from funcbin.train.train import load_config

    paper = load_config(ROOT / "configs" / "train" / "paper.yaml")
    assert (paper.epochs, paper.data.batch_size, paper.model.arch) == (30, 16, "maskrcnn_resnet50_fpn_v2")
    assert (paper.model.min_size, paper.model.max_size) == (480, 640)
    small = load_config(ROOT / "configs" / "train" / "cpu_small.yaml")
    assert small.model.arch == "resnet18_fpn_lite" and small.device == "cpu"
