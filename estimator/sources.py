"""Where the estimator's inputs come from: a dataset frame (depth, camera, ground
truth) and masks from a model bundle or the dataset's COCO annotations (oracle).

Everything here reads files written by other stages, per CONTRACTS.md; bad or missing
files become UserError naming the file.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.labels import taxonomy

log = logging.getLogger(__name__)


def category_table() -> dict[str, tuple[str, str | None]]:
    """Category name -> (function, region class), over every family of the taxonomy."""
    out: dict[str, tuple[str, str | None]] = {}
    for fam in taxonomy.FAMILIES:
        for c in taxonomy.categories(fam):
            out[c["name"]] = (c["function"], c["region_class"])
    return out


def manifest(dataset: str | Path) -> dict:
    from funcbin.datagen.io import load_manifest

    return load_manifest(dataset)


def split_of(man: dict, scene: int, dataset: str | Path) -> str:
    for name, ids in (man.get("splits") or {}).items():
        if int(scene) in {int(i) for i in ids}:
            return name
    raise UserError(f"{Path(dataset) / 'dataset.json'}: scene {scene} is in no split; pick a scene it lists")


def split_frames(dataset: str | Path, split: str) -> list[tuple[int, int]]:
    """(scene, frame) of every image of ``split``'s COCO file, sorted."""
    from funcbin.datagen.io import read_split

    coco = read_split(dataset, "functions", split)
    return sorted({(int(im["scene"]), int(im["frame"])) for im in coco["images"]})


def _decode(rle: dict) -> np.ndarray:
    """COCO RLE segmentation -> (H, W) bool (pycocotools).

    Compressed RLE (``counts`` a string, the contract's form) and uncompressed RLE
    (``counts`` a list of run lengths, as written for torchvision-compatible datasets)
    are both accepted; the latter goes through ``frPyObjects`` first.
    """
    import warnings

    from pycocotools import mask as mask_utils

    with warnings.catch_warnings():  # pycocotools' numpy-2 copy= notice, once per mask
        warnings.simplefilter("ignore", DeprecationWarning)
        if isinstance(rle, dict) and isinstance(rle.get("counts"), list):
            h, w = (int(x) for x in rle["size"])
            rle = mask_utils.frPyObjects(rle, h, w)
        return mask_utils.decode(rle).astype(bool)


class OracleMasks:
    """Ground-truth masks of dataset frames from ``annotations/{functions,objects}_{split}.json``.

    ``oracle(scene, frame) -> (masks, objects)`` in the estimator's input format; the
    COCO files are read once per split.
    """

    def __init__(self, dataset: str | Path):
        self.root = Path(dataset)
        self.man = manifest(self.root)
        self._coco: dict[str, tuple[dict, dict]] = {}
        self._cats = category_table()

    def _split(self, split: str):
        if split not in self._coco:
            from funcbin.datagen.io import read_split

            fn, ob = read_split(self.root, "functions", split), read_split(self.root, "objects", split)
            index: dict[tuple[int, int], int] = {
                (int(im["scene"]), int(im["frame"])): int(im["id"]) for im in fn["images"]
            }
            oindex = {(int(im["scene"]), int(im["frame"])): int(im["id"]) for im in ob["images"]}
            by_img: dict[int, list] = {}
            for a in fn["annotations"]:
                by_img.setdefault(int(a["image_id"]), []).append(a)
            oby: dict[int, list] = {}
            for a in ob["annotations"]:
                oby.setdefault(int(a["image_id"]), []).append(a)
            cats = {int(c["id"]): c for c in fn["categories"]}
            self._coco[split] = (
                {"index": index, "by": by_img, "cats": cats},
                {"index": oindex, "by": oby},
            )
        return self._coco[split]

    def __call__(self, scene: int, frame: int) -> tuple[list[dict], list[dict]]:
        split = split_of(self.man, scene, self.root)
        fn, ob = self._split(split)
        img = fn["index"].get((int(scene), int(frame)))
        if img is None:
            raise UserError(
                f"{self.root / 'annotations' / f'functions_{split}.json'}: no image of scene "
                f"{scene} frame {frame}; check --scene/--frame"
            )
        masks = []
        for a in sorted(fn["by"].get(img, []), key=lambda a: int(a["id"])):
            cat = fn["cats"][int(a["category_id"])]
            name = cat["name"]
            if name not in self._cats:
                raise UserError(f"{self.root}: category {name!r} is not in labels/taxonomy.py")
            function, cls = self._cats[name]
            masks.append(
                {
                    "category": name,
                    "function": function,
                    "region_class": cls,
                    "mask": _decode(a["segmentation"]),
                    "score": 1.0,
                    "part_id": int(a["part_id"]) if a.get("part_id") is not None else None,
                }
            )
        objects = []
        oimg = ob["index"].get((int(scene), int(frame)))
        for a in sorted(ob["by"].get(oimg, []), key=lambda a: int(a["id"])):
            objects.append(
                {
                    "mask": _decode(a["segmentation"]),
                    "score": 1.0,
                    "part_id": int(a["part_id"]) if a.get("part_id") is not None else None,
                }
            )
        return masks, objects


def _categories_of(predictor) -> list[dict]:
    cats = getattr(predictor, "categories", None)
    if cats is None:
        meta = getattr(predictor, "meta", None) or {}
        cats = meta.get("categories")
    if not cats:
        raise UserError("model: its bundle names no categories (model.json); re-export it")
    return cats


def _threshold(predictor, mask_threshold: float | None) -> float:
    """The mask probability cut: the one given, else the model's own (``Predictor.mask_threshold``)."""
    return float(getattr(predictor, "mask_threshold", 0.5) if mask_threshold is None else mask_threshold)


def joint(predictor) -> bool:
    """A joint model (``task: joint``): function regions and whole parts from one network."""
    cats = _categories_of(predictor)
    return any(taxonomy.is_object(c) for c in cats) and not all(taxonomy.is_object(c) for c in cats)


def objects_source(predictor, objects_predictor):
    """Where whole-part masks come from: the objects model, else a joint function model, else None."""
    if objects_predictor is not None:
        return objects_predictor
    return predictor if predictor is not None and joint(predictor) else None


def _detect(predictor, depth_m: np.ndarray, min_score: float) -> dict:
    """``predictor(depth_m)``, run once for a joint model's two readers (functions, objects):
    the last frame's detections are kept on the predictor, keyed by the frame's bytes."""
    import hashlib

    depth_m = np.ascontiguousarray(depth_m)
    key = (depth_m.shape, str(depth_m.dtype), hashlib.blake2b(depth_m.tobytes(), digest_size=16).digest(),
           float(min_score))
    last = getattr(predictor, "_funcbin_last", None)
    if last is not None and last[0] == key:
        return last[1]
    det = predictor(depth_m, score_threshold=min_score)  # no masks pasted for the rest
    try:
        predictor._funcbin_last = (key, det)
    except AttributeError:  # a predictor that takes no attributes: no reuse
        pass
    return det


def model_masks(predictor, depth_m: np.ndarray, mask_threshold: float | None, min_score: float) -> list[dict]:
    """Function masks of a model (``infer.load``): detections -> estimator mask dicts.

    Categories are the bundle's (model.json); the function and region class of a
    category come from its name in the taxonomy when the bundle does not give them.
    A joint model's whole-part detections are left to ``model_objects``.
    """
    det = _detect(predictor, depth_m, min_score)
    thr = _threshold(predictor, mask_threshold)
    table = category_table()
    cats = {int(c["id"]): c for c in _categories_of(predictor)}
    out = []
    for lab, score, m in zip(det["labels"], det["scores"], det["masks"], strict=True):
        if float(score) < min_score:
            continue
        c = cats.get(int(lab))
        if c is None:
            raise UserError(f"model: label {int(lab)} is not among its categories {sorted(cats)}")
        if taxonomy.is_object(c):
            continue
        fn, cls = table.get(c["name"], (c.get("function"), c.get("region_class")))
        out.append(
            {
                "category": c["name"],
                "function": c.get("function", fn),
                "region_class": c.get("region_class", cls),
                "mask": np.asarray(m) >= thr,
                "score": float(score),
                "part_id": None,
            }
        )
    return out


def model_objects(predictor, depth_m: np.ndarray, mask_threshold: float | None, min_score: float) -> list[dict]:
    """Object (whole part) masks of an objects model, or of a joint model's whole-part categories."""
    det = _detect(predictor, depth_m, min_score)
    thr = _threshold(predictor, mask_threshold)
    cats = {int(c["id"]): c for c in _categories_of(predictor)}
    mixed = joint(predictor)
    return [
        {"mask": np.asarray(m) >= thr, "score": float(s), "part_id": None}
        for lab, s, m in zip(det["labels"], det["scores"], det["masks"], strict=True)
        if float(s) >= min_score and (not mixed or taxonomy.is_object(cats.get(int(lab), {})))
    ]
