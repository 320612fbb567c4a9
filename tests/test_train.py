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
from funcbin.depth import encode_u8
from funcbin.errors import UserError
from funcbin.labels import taxonomy
from funcbin.train.data import AugConfig, DepthCocoDataset, augment, open_split
from funcbin.train.encoding import encode
from funcbin.train.model import ModelConfig, build_model
from funcbin.train.synthetic import write_dataset
from funcbin.train.train import DataConfig, OptimConfig, TrainConfig, load_checkpoint, main

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(arch="resnet18_fpn_tiny", min_size=96, max_size=128, anchor_sizes=[8, 16, 32, 64, 128],
            rpn_batch_size_per_image=64, box_batch_size_per_image=64)
NO_AUG = AugConfig(hflip=0.0, vflip=0.0, rot90=0.0)


@pytest.fixture(autouse=True)
def _one_thread():
    # 2 shared cores: one intra-op thread is several times faster than two fighting
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def syn(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("syn") / "ds", n_train=4, n_val=2, n_empty=1)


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


# ---------------------------------------------------------------- encoding


def test_encode_equals_funcbin_encode_u8_exactly():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.3, 1.3, (40, 50)).astype(np.float32)  # includes out-of-range depths
    d[0, :4] = [0.0, np.nan, np.inf, -1.0]  # all "no measurement"
    d[1, :10] = 0.5 + (np.arange(10) + 0.5) / 255 * 0.5  # exact halves: round half to even
    want = encode_u8(d, 0.5, 1.0)
    scripted = torch.jit.script(encode)
    for fn in (encode, scripted):
        x = fn(torch.from_numpy(d), 0.5, 1.0, "depth3")
        assert x.shape == (3, 40, 50) and x.dtype == torch.float32
        assert torch.equal(x[0], x[1]) and torch.equal(x[0], x[2])
        assert np.array_equal(np.rint(x[0].numpy() * 255).astype(np.uint8), want)
        assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    assert float(encode(torch.from_numpy(d), 0.5, 1.0)[0, 0, 0]) == 0.0


def test_normals_channels_of_a_plane():
    h, w = 30, 40
    flat = torch.full((h, w), 0.8)
    x = encode(flat, 0.5, 1.0, "normals")
    assert torch.allclose(x[1:], torch.full((2, h, w), 0.5))  # facing the camera
    # z rising with u: dz/dx = dz/du * f / z with f = W -> normal tilts to -x
    slope = 0.8 / w * 0.5  # dz/dx = 0.5 at z ~ 0.8
    ramp = 0.8 + slope * (torch.arange(w, dtype=torch.float32) - w / 2)[None].expand(h, w)
    n = encode(ramp, 0.5, 1.0, "normals")
    nx = float(n[1, h // 2, w // 2]) * 2 - 1
    assert nx == pytest.approx(-0.5 / np.sqrt(1.25), abs=0.01)
    assert float(n[2, h // 2, w // 2]) == pytest.approx(0.5, abs=1e-6)
    ramp[5, 5] = 0.0  # a hole: depth 0 there, neighbours fall back to facing the camera
    n = encode(ramp, 0.5, 1.0, "normals")
    assert float(n[0, 5, 5]) == 0.0 and float(n[1, 5, 6]) == 0.5


def test_normals_of_a_training_window_are_those_of_its_frame(syn):
    # inference computes normals on whole frames: a crop window must give the same, not
    # normals as if the window were a frame of its own (focal length = window width)
    from funcbin.depth import read_depth_png

    split = open_split(syn, "functions", "train")
    aug = AugConfig(hflip=0, vflip=0, rot90=0, crop=[48, 64])
    ds = DepthCocoDataset(split, channels="normals", aug=aug, seed=0)
    image, _ = ds[0]
    depth = read_depth_png(split.root / split.coco.imgs[ds.ids[0]]["file_name"], "")
    whole = encode(torch.from_numpy(depth), split.p_min_m, split.p_max_m, "normals")
    (y0, x0), = [(i, j) for i in range(depth.shape[0] - 47) for j in range(depth.shape[1] - 63)
                 if torch.equal(whole[0, i:i + 48, j:j + 64], image[0])]
    inner = (slice(None), slice(1, -1), slice(1, -1))  # central differences need both neighbours
    assert not torch.allclose(image[1:], torch.full_like(image[1:], 0.5))  # the window holds slopes
    assert torch.allclose(image[inner], whole[:, y0:y0 + 48, x0:x0 + 64][inner], atol=1e-6)


# ---------------------------------------------------------------- dataset


def test_dataset_targets_match_coco(syn):
    split = open_split(syn, "functions", "train")
    assert split.family == "connecting_rod" and split.categories == taxonomy.categories("connecting_rod")
    ds = DepthCocoDataset(split)
    img, t = ds[0]
    anns = split.coco.imgToAnns[ds.ids[0]]
    assert img.shape == (3, 96, 128) and len(t["labels"]) == len(anns) > 0
    assert t["labels"].tolist() == [a["category_id"] for a in anns]
    for m, box, a in zip(t["masks"].numpy(), t["boxes"].numpy(), anns, strict=True):
        assert np.array_equal(m, split.coco.annToMask(a))
        x, y, bw, bh = a["bbox"]
        assert np.allclose(box, [x, y, x + bw, y + bh])
    # empty images are kept, with empty targets
    empties = [i for i, iid in enumerate(ds.ids) if not split.coco.imgToAnns.get(iid)]
    assert empties
    _, te = ds[empties[0]]
    assert te["boxes"].shape == (0, 4) and te["masks"].shape == (0, 96, 128)


def test_reads_the_datagen_tiny_dataset(tiny_dataset):
    from funcbin.datagen.io import load_frame

    for task, n_cats in (("functions", len(taxonomy.categories("connecting_rod"))), ("objects", 1)):
        split = open_split(tiny_dataset, task, "train")
        assert len(split.categories) == n_cats and split.image_ids
        ds = DepthCocoDataset(split)
        img, t = ds[0]
        info = split.coco.imgs[ds.ids[0]]
        frame = load_frame(tiny_dataset, info["scene"], info["frame"])
        want = encode_u8(frame["depth_m"], split.p_min_m, split.p_max_m)
        assert np.array_equal(np.rint(img[0].numpy() * 255).astype(np.uint8), want)
        assert len(t["labels"]) == len(split.coco.imgToAnns[ds.ids[0]]) > 0
        assert set(t["labels"].tolist()) <= {c["id"] for c in split.categories}
        assert bool((t["boxes"][:, 2:] > t["boxes"][:, :2]).all())


def test_augment_moves_depth_and_masks_together():
    rng_img = np.random.default_rng(1)
    depth = rng_img.uniform(0.6, 0.9, (20, 30)).astype(np.float32)
    masks = (depth > 0.75)[None].astype(np.uint8)
    for seed in range(8):
        d, m = augment(depth, masks, AugConfig(hflip=0.5, vflip=0.5, rot90=0.5), np.random.default_rng(seed))
        assert np.array_equal(m[0].astype(bool), d > 0.75)  # every geometric change applied to both
    d, m = augment(depth, masks, AugConfig(scale_jitter=0.3, rot90=1.0), np.random.default_rng(3))
    assert d.shape == m.shape[1:] and np.array_equal(m[0].astype(bool), d > 0.75)
    d, _ = augment(depth, masks, AugConfig(hflip=0, vflip=0, rot90=0, dropout=0.5, depth_noise_m=0.01),
                   np.random.default_rng(0))
    assert 0.4 < (d == 0).mean() < 0.6 and 0.003 < np.abs(d - depth)[d > 0].mean() < 0.02


def test_crop_takes_a_window_at_full_resolution_and_drops_slivers():
    depth = np.random.default_rng(1).uniform(0.6, 0.9, (48, 64)).astype(np.float32)
    masks = np.zeros((3, 48, 64), np.uint8)
    masks[0] = depth > 0.75
    masks[1, :, 0] = 1  # a thin strip along the left edge
    masks[2, :, 20:40] = 1  # a band through the middle: in every window
    aug = AugConfig(hflip=0, vflip=0, rot90=0, crop=[32, 40])
    seen_strip = []
    for seed in range(16):
        d, m = augment(depth, masks, aug, np.random.default_rng(seed))
        assert d.shape == (32, 40) == m.shape[1:] and len(m) == 3  # masks stay aligned with labels
        # the window is a piece of the frame, depth and masks cut alike, not resampled
        ys, xs = [(i, j) for i in range(17) for j in range(25) if np.array_equal(depth[i:i + 32, j:j + 40], d)][0]
        assert np.array_equal(m[0], masks[0, ys:ys + 32, xs:xs + 40])
        assert m[1].sum() in (0, 32) and m[2].any()
        seen_strip.append(bool(m[1].any()))
    assert any(seen_strip) and not all(seen_strip)  # windows move
    # a part cut to fewer than CROP_MIN_PX pixels is emptied, not kept as a target
    from funcbin.train.data import CROP_MIN_PX

    masks[1] = 0
    masks[1, 20:26, 0:6] = 1  # 36 px at the left edge: windows starting at x 1..5 cut it
    emptied = 0
    for seed in range(64):
        d, m = augment(depth, masks, aug, np.random.default_rng(seed))
        xs = [j for i in range(17) for j in range(25) if np.array_equal(depth[i:i + 32, j:j + 40], d)][0]
        inside = int(masks[1, :, xs:xs + 40].sum())  # rows 20..25 lie in every window
        assert m[1].sum() == (inside if inside >= CROP_MIN_PX else 0)
        emptied += 0 < inside < CROP_MIN_PX
    assert emptied > 0


def test_crop_on_parts_keeps_the_window_on_the_pile():
    depth = np.full((96, 128), 0.8, np.float32)
    masks = np.zeros((2, 96, 128), np.uint8)
    masks[0, 4:20, 100:120] = 1  # a small part near the top-right corner
    on_parts = AugConfig(hflip=0, vflip=0, rot90=0, crop=[48, 64], crop_on_parts=1.0)
    anywhere = AugConfig(hflip=0, vflip=0, rot90=0, crop=[48, 64])
    whole = [bool(augment(depth, masks, c, np.random.default_rng(s))[1][0].sum() == 320)
             for c in (on_parts, anywhere) for s in range(32)]
    assert all(whole[:32]) and not all(whole[32:])  # it fits the window: always all of it
    half = AugConfig(hflip=0, vflip=0, rot90=0, crop=[48, 64], crop_on_parts=0.5)
    whole = [bool(augment(depth, masks, half, np.random.default_rng(s))[1][0].sum() == 320) for s in range(64)]
    assert 0.5 < np.mean(whole) < 1.0  # on the pile half the time, anywhere otherwise
    # parts spread wider than the window: it stays within their span (rows 4..79, cols 0..119)
    masks[1, 60:80, 0:12] = 1
    starts = set()
    for seed in range(32):
        depth = np.random.default_rng(seed).uniform(0.6, 0.9, (96, 128)).astype(np.float32)
        d, _ = augment(depth, masks, on_parts, np.random.default_rng(seed))
        (y0, x0), = [(i, j) for i in range(49) for j in range(65) if np.array_equal(depth[i:i + 48, j:j + 64], d)]
        assert 4 <= y0 <= 80 - 48 and 0 <= x0 <= 120 - 64
        starts.add((y0, x0))
    assert len(starts) > 8  # and moves within it
    with pytest.raises(ValueError, match="crop_on_parts"):
        AugConfig(crop_on_parts=1.5)


def test_crop_needs_native_scale_training_and_the_model_keeps_crop_size():
    with pytest.raises(ValueError, match="resize_train"):
        TrainConfig(data=DataConfig(aug=AugConfig(crop=[64, 64])))
    model = build_model(ModelConfig(**{**TINY, "min_size": 96, "max_size": 128, "resize_train": False}), 6)
    model.train()
    images, _ = model.transform([torch.rand(3, 40, 56)], [{"boxes": torch.tensor([[1.0, 1, 9, 9]]),
                                                           "labels": torch.tensor([1])}])
    assert tuple(images.image_sizes[0]) == (40, 56)  # not scaled up to min_size in training
    model.eval()
    images, _ = model.transform([torch.rand(3, 40, 56)])
    assert tuple(images.image_sizes[0]) == (91, 128)  # evaluation resizes as configured


def test_augmentation_is_seeded_by_epoch(syn):
    split = open_split(syn, "functions", "train")
    aug = AugConfig(depth_noise_m=0.002, dropout=0.05, scale_jitter=0.1)
    a, b = DepthCocoDataset(split, aug=aug, seed=3), DepthCocoDataset(split, aug=aug, seed=3)
    assert torch.equal(a[1][0], b[1][0])
    b.set_epoch(1)
    assert a[1][0].shape != b[1][0].shape or not torch.equal(a[1][0], b[1][0])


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
