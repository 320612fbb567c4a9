"""Our COCO depth datasets as torch Datasets (CONTRACTS.md "Dataset on disk").

``open_split`` checks a folder is one of our datasets and that its categories are the
taxonomy's; ``DepthCocoDataset`` yields ``(image (3, H, W) float32 in [0, 1], target)``
in torchvision detection form. Images without annotations are kept: an empty pile or
a frame where everything was picked is a real input, and torchvision's Mask R-CNN
trains on empty targets (they only add background to the RPN and box losses).
"""

from __future__ import annotations

import contextlib
import io
import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from funcbin.datagen.io import annotation_file, check_scenes_of
from funcbin.errors import UserError
from funcbin.labels import taxonomy
from funcbin.train.coco_index import CocoIndex, open_index

log = logging.getLogger(__name__)

TASKS = ("functions", "objects", "joint")  # joint: function regions and whole parts, one network


@dataclass
class AugConfig:
    """Augmentations that keep depth meaningful. Probabilities in [0, 1]."""

    hflip: float = 0.5
    vflip: float = 0.5
    rot90: float = 0.5  # probability of a random 90/180/270 degree rotation
    depth_noise_m: float = 0.0  # std of Gaussian noise added to valid depths, metres
    dropout: float = 0.0  # fraction of valid pixels set to "no measurement"
    scale_jitter: float = 0.0  # image scaled by a factor in [1 - j, 1 + j]
    # [height, width] px: train on a random window of the frame at its own resolution
    # (with model.resize_train: false); parts cut to under CROP_MIN_PX pixels are dropped
    crop: list[int] | None = None
    # probability that the window is placed to cover as much of the box around all the
    # frame's parts as it can, else anywhere in the frame (the pile fills the middle of the
    # frame: a window anywhere holds ~60 % of its regions, one on the pile ~95 %; only on
    # the pile, the network never sees the frame's borders and calls them bars)
    crop_on_parts: float = 0.0

    def __post_init__(self) -> None:
        if self.crop is not None and (len(self.crop) != 2 or any(int(c) < 32 for c in self.crop)):
            raise ValueError("data.aug.crop: give [height, width] in pixels, each >= 32, or null")
        for k in ("hflip", "vflip", "rot90", "dropout", "crop_on_parts"):
            if not 0.0 <= getattr(self, k) <= 1.0:
                raise ValueError(f"data.aug.{k}: must be in [0, 1]")
        if self.depth_noise_m < 0:
            raise ValueError("data.aug.depth_noise_m: must be >= 0")
        if not 0.0 <= self.scale_jitter < 1.0:
            raise ValueError("data.aug.scale_jitter: must be in [0, 1)")


@dataclass
class Split:
    """One split of one dataset, checked: what the Dataset and COCOeval need.

    ``index`` reads an image's record and annotations from the annotation file when a sample
    needs them (``CocoIndex``, ``JointIndex``); ``coco``, the pycocotools COCO of the whole
    split, is made the first time it is asked for (evaluation, on one process).
    """

    root: Path
    ann_file: Path
    task: str
    family: str
    categories: list[dict]
    image_ids: list[int]
    p_min_m: float
    p_max_m: float
    index: object  # CocoIndex | JointIndex

    @cached_property
    def coco(self):
        """pycocotools.coco.COCO of the split."""
        return _load_coco(self.index.dataset())


class JointIndex:
    """The functions and the objects file of a split read as one (what ``funcbin.coco.merge_joint``
    makes of them): an image's function annotations, then its whole-part ones with ids after
    the function ones (in the objects file's order) and category ids moved to ``categories``'s."""

    def __init__(self, functions: CocoIndex, objects: CocoIndex, categories: list[dict],
                 path: Path):
        if not np.array_equal(functions.ids, objects.ids):
            raise UserError(f"{path}: the functions and objects files list different images; "
                            "regenerate the dataset")
        by_name = {c["name"]: c["id"] for c in categories if c.get("kind") == "object"}
        self.move = {}
        for c in objects.categories:
            if c["name"] not in by_name:
                raise UserError(f"{path}: object category {c['name']!r} is not among the joint "
                                "categories")
            self.move[int(c["id"])] = by_name[c["name"]]
        self.functions, self.objects, self.path = functions, objects, path
        self.categories = categories
        self.ids, self.first = functions.ids, functions.max_annotation_id + 1

    def _moved(self, a: dict, pos: int) -> dict:
        cat = self.move.get(int(a["category_id"]))
        if cat is None:
            raise UserError(f"{self.path}: annotation {a['id']} has category_id "
                            f"{a['category_id']}, not among the file's categories; "
                            "regenerate the dataset")
        return dict(a, id=self.first + pos, category_id=cat)

    def image(self, image_id: int) -> dict:
        return self.functions.image(image_id)

    def annotations(self, image_id: int) -> list[dict]:
        ob = self.objects
        return self.functions.annotations(image_id) + [
            self._moved(ob.annotation(r), int(ob.ann_pos[r])) for r in ob.annotation_rows(image_id)]

    def dataset(self) -> dict:
        fn = self.functions.dataset()
        objs = [self._moved(a, i) for i, a in enumerate(self.objects.file_annotations())]
        return dict(fn, annotations=fn["annotations"] + objs,
                    categories=[dict(c) for c in self.categories])


def _load_coco(data: dict):
    from pycocotools.coco import COCO

    with contextlib.redirect_stdout(io.StringIO()):
        c = COCO()
        c.dataset = data
        c.createIndex()
    return c


def dataset_manifest(root: str | Path) -> dict:
    """``DATASET/dataset.json``, checked to be ours; UserError naming the folder otherwise."""
    from funcbin.datagen.io import load_manifest

    return load_manifest(root)


def family_of(meta: dict, categories: list[dict], source: str) -> str:
    """The part family whose taxonomy categories equal ``categories`` (ids and names)."""
    got = [(int(c["id"]), str(c["name"])) for c in categories]

    def expected(fam: str) -> list[tuple[int, str]]:
        return [(c["id"], c["name"]) for c in taxonomy.categories(fam)]

    fam = meta.get("family")
    if fam is None:  # dataset.json need not name it: the categories do
        fam = next((f for f in taxonomy.FAMILIES if expected(f) == got), None)
    if fam not in taxonomy.FAMILIES:
        raise UserError(f"{source}: categories {[n for _, n in got]} are no known family's "
                        f"({', '.join(taxonomy.FAMILIES)}); regenerate the dataset")
    if expected(fam) != got:
        raise UserError(f"{source}: categories {[n for _, n in got]} differ from labels.taxonomy.categories"
                        f"({fam!r}) {[n for _, n in expected(fam)]}; regenerate the dataset")
    return fam


def open_split(root: str | Path, task: str, split: str) -> Split:
    """Check and open ``DATASET/annotations/{task}_{split}.json``."""
    if task not in TASKS:
        raise UserError(f"data.task: unknown {task!r}; choose one of {', '.join(TASKS)}")
    root = Path(root)
    meta = dataset_manifest(root)
    ann_file = annotation_file(root, "functions" if task == "joint" else task, split)
    if task == "joint":
        return _open_joint(root, meta, ann_file, split)
    index = _open_index(ann_file)
    cats = sorted(index.categories, key=lambda c: c["id"])
    if task == "functions":
        family = family_of(meta, cats, str(ann_file))
    else:
        names = [c["name"] for c in cats]
        want = taxonomy.object_categories(names) if all(n in taxonomy.FAMILIES for n in names) else None
        if not cats or want is None or [(c["id"], c["name"]) for c in want] != [(c["id"], c["name"]) for c in cats]:
            raise UserError(f"{ann_file}: object categories {names} are not labels.taxonomy.object_categories "
                            "of known families; regenerate the dataset")
        family = "+".join(names)
    return _split(root, meta, ann_file, task, family, cats, index, split)


def _open_index(ann_file: Path) -> CocoIndex:
    """The file's index, and the scene folders its images lie in checked (as ``read_coco``)."""
    index = open_index(ann_file)
    check_scenes_of(ann_file, index.file_names)
    return index


def _open_joint(root: Path, meta: dict, ann_file: Path, split: str) -> Split:
    """The functions and the objects file of a split as one (labels.taxonomy.joint_categories)."""
    fn = _open_index(ann_file)
    family = family_of(meta, sorted(fn.categories, key=lambda c: c["id"]), str(ann_file))
    obj_file = annotation_file(root, "objects", split)
    ob = _open_index(obj_file)
    names = [c["name"] for c in sorted(ob.categories, key=lambda c: c["id"])]
    cats = taxonomy.joint_categories(family, names)
    index = JointIndex(fn, ob, cats, obj_file)
    return _split(root, meta, ann_file, "joint", family, cats, index, split)


def _split(root: Path, meta: dict, ann_file: Path, task: str, family: str, cats: list[dict], index,
           split: str) -> Split:
    image_ids = index.ids.tolist()
    if not image_ids:
        raise UserError(f"{ann_file}: split {split!r} has no images; generate more scenes or choose another split")
    enc = meta.get("encoding") or {}
    try:
        p_min, p_max = float(enc["p_min_m"]), float(enc["p_max_m"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{root / 'dataset.json'}: encoding.p_min_m / p_max_m missing; regenerate the dataset") from None
    if not p_max > p_min > 0:
        raise UserError(f"{root / 'dataset.json'}: encoding needs 0 < p_min_m < p_max_m, got {p_min}, {p_max}")
    return Split(root, ann_file, task, family, [dict(c) for c in cats], image_ids, p_min, p_max,
                 index)


def ann_to_mask(ann: dict, height: int, width: int) -> np.ndarray:
    """(height, width) uint8 mask of a COCO annotation: ``pycocotools.coco.COCO.annToMask``
    (polygons, uncompressed or compressed RLE) without a COCO object."""
    from pycocotools import mask as mask_utils

    segm = ann["segmentation"]
    if isinstance(segm, list):
        rle = mask_utils.merge(mask_utils.frPyObjects(segm, height, width))
    elif isinstance(segm["counts"], list):
        rle = mask_utils.frPyObjects(segm, height, width)
    else:
        rle = segm
    return mask_utils.decode(rle)


def _boxes_from_masks(masks: np.ndarray) -> np.ndarray:
    """(N, H, W) bool -> (N, 4) float32 [x0, y0, x1, y1], pixel edges (x1 exclusive)."""
    out = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        out[i] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return out


CROP_MIN_PX = 16  # a part cut by the crop window to fewer pixels than this is no target


def _window_on(occupied: np.ndarray, at: float, size: int, full: int) -> int:
    """A window start along one axis: uniform (``at`` in [0, 1)) over the starts from which a
    ``size``-long window covers as much of the span of ``occupied`` as it can."""
    idx = np.flatnonzero(occupied)
    lo, hi = sorted((int(idx[0]), int(idx[-1]) + 1 - size))
    return int(np.clip(lo + int(at * (hi - lo + 1)), 0, full - size))


def augment(depth_m: np.ndarray, masks: np.ndarray, cfg: AugConfig, rng: np.random.Generator):
    """Crop, flips, 90-degree rotations, scale jitter, depth noise and dropout.

    ``depth_m`` (H, W) float32 metres with 0 = missing; ``masks`` (N, H, W) uint8. Geometric
    changes apply to both; noise and dropout to valid depths only. Every random draw is
    made whatever the probabilities, so one config change does not reshuffle the others.
    """
    import cv2

    u = rng.random(4)
    k = int(rng.integers(1, 4))
    s = 1.0 + rng.uniform(-1.0, 1.0) * cfg.scale_jitter
    at = rng.random(2)
    if cfg.crop is not None:
        (h, w), (ch, cw) = depth_m.shape, (min(int(c), d) for c, d in zip(cfg.crop, depth_m.shape, strict=True))
        if u[3] < cfg.crop_on_parts and masks.any():
            y0, x0 = (_window_on(m, at_k, c, d) for m, at_k, c, d in
                      ((masks.any(axis=(0, 2)), at[0], ch, h), (masks.any(axis=(0, 1)), at[1], cw, w)))
        else:
            y0, x0 = int(at[0] * (h - ch + 1)), int(at[1] * (w - cw + 1))
        depth_m, masks = depth_m[y0:y0 + ch, x0:x0 + cw], masks[:, y0:y0 + ch, x0:x0 + cw]
        # emptied, not removed, so masks stay aligned with the caller's labels
        masks = masks * (masks.sum(axis=(1, 2), dtype=np.int64) >= CROP_MIN_PX)[:, None, None].astype(np.uint8)
    if u[0] < cfg.hflip:
        depth_m, masks = depth_m[:, ::-1], masks[:, :, ::-1]
    if u[1] < cfg.vflip:
        depth_m, masks = depth_m[::-1], masks[:, ::-1]
    if u[2] < cfg.rot90:
        depth_m, masks = np.rot90(depth_m, k), np.rot90(masks, k, axes=(1, 2))
    depth_m = np.ascontiguousarray(depth_m, dtype=np.float32)
    masks = np.ascontiguousarray(masks)
    if cfg.scale_jitter > 0 and abs(s - 1.0) > 1e-3:
        h, w = depth_m.shape
        size = (max(8, round(w * s)), max(8, round(h * s)))
        # nearest keeps "no measurement" pixels from blending into real depths
        depth_m = cv2.resize(depth_m, size, interpolation=cv2.INTER_NEAREST)
        if len(masks):
            masks = np.stack([cv2.resize(m, size, interpolation=cv2.INTER_NEAREST) for m in masks])
        else:
            masks = np.zeros((0, size[1], size[0]), np.uint8)
    valid = depth_m > 0
    noise = rng.standard_normal(depth_m.shape).astype(np.float32) if cfg.depth_noise_m > 0 else None
    drop = rng.random(depth_m.shape) < cfg.dropout if cfg.dropout > 0 else None
    if noise is not None:
        depth_m = np.where(valid, np.maximum(depth_m + noise * cfg.depth_noise_m, 1e-3), 0).astype(np.float32)
    if drop is not None:
        depth_m = np.where(drop, 0, depth_m).astype(np.float32)
    return depth_m, masks


class DepthCocoDataset:
    """torch Dataset over one split: ``ds[i] -> (image (3, H, W) float32, target dict)``.

    ``target``: ``boxes`` (N, 4) float32 xyxy px, ``labels`` (N,) int64 category ids,
    ``masks`` (N, H, W) uint8, ``iscrowd`` (N,) int64, ``area`` (N,) float32,
    ``image_id`` int. Crowd annotations are left out of training targets (COCOeval
    still sees them in the annotation file). ``repeat`` > 1 lists every image that
    many times an epoch. Augmentation draws from ``np.random.default_rng([seed, epoch,
    image_id, copy])``: the same epoch gives the same images in any process, worker or
    resumed run.
    """

    def __init__(self, split: Split, channels: str = "depth3", aug: AugConfig | None = None,
                 seed: int = 0, image_ids: list[int] | None = None, repeat: int = 1):
        from funcbin.train.encoding import CHANNELS

        if channels not in CHANNELS:
            raise UserError(f"data.channels: unknown {channels!r}; choose one of {', '.join(CHANNELS)}")
        self.split = split
        self.channels = channels
        self.aug = aug
        self.seed = seed
        self.epoch = 0
        self.ids = list(split.image_ids if image_ids is None else image_ids)
        self.repeat = repeat

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.ids) * self.repeat

    def load(self, image_id: int) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """(depth_m (H, W) float32, masks (N, H, W) uint8, annotations) before augmentation."""
        from funcbin.depth import read_depth_png

        index = self.split.index
        info = index.image(image_id)
        depth_m = read_depth_png(self.split.root / info["file_name"],
                                 f"it is listed in {self.split.ann_file}: regenerate the dataset")
        anns = [a for a in index.annotations(image_id) if not a.get("iscrowd", 0)]
        h, w = depth_m.shape
        if anns:
            h_w = info["height"], info["width"]
            masks = np.stack([ann_to_mask(a, *h_w) for a in anns]).astype(np.uint8)
            if masks.shape[1:] != (h, w):
                raise UserError(f"{self.split.ann_file}: image {image_id} masks are {masks.shape[1:]}, depth is {(h, w)}")
        else:
            masks = np.zeros((0, h, w), np.uint8)
        return depth_m, masks, anns

    def __getitem__(self, i: int):
        import torch

        from funcbin.train.encoding import encode

        image_id = self.ids[i % len(self.ids)]
        depth_m, masks, anns = self.load(image_id)
        # normals take the whole frame's width as focal length (what inference sees), also
        # in a crop window; a scale jitter scales it with the image
        frame = depth_m.shape
        focal_px = float(frame[1])
        labels = np.array([a["category_id"] for a in anns], np.int64)
        if self.aug is not None:
            rng = np.random.default_rng([self.seed, self.epoch, image_id, i // len(self.ids)])
            depth_m, masks = augment(depth_m, masks, self.aug, rng)
            cut = [min(int(c), d) for c, d in zip(self.aug.crop, frame, strict=True)] if self.aug.crop else frame
            focal_px *= max(depth_m.shape) / max(cut)
        keep = masks.any(axis=(1, 2))
        masks, labels = masks[keep], labels[keep]
        image = encode(torch.from_numpy(depth_m), self.split.p_min_m, self.split.p_max_m, self.channels, focal_px)
        target = {
            "boxes": torch.from_numpy(_boxes_from_masks(masks)).reshape(-1, 4),
            "labels": torch.from_numpy(labels),
            "masks": torch.from_numpy(masks),
            "iscrowd": torch.zeros(len(labels), dtype=torch.int64),
            "area": torch.from_numpy(masks.sum(axis=(1, 2), dtype=np.float32)),
            "image_id": int(image_id),
        }
        return image, target


def collate(batch):
    return tuple(zip(*batch, strict=True))
