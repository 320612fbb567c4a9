"""train/: the input encoding, the dataset reader and the training windows' augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_train import TINY

from funcbin.depth import encode_u8
from funcbin.labels import taxonomy
from funcbin.train.data import AugConfig, DepthCocoDataset, augment, open_split
from funcbin.train.encoding import encode
from funcbin.train.model import ModelConfig, build_model
from funcbin.train.train import DataConfig, TrainConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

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
