"""Reading depth images and a funcbin dataset's COCO files (CONTRACTS.md "Dataset on disk")."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from funcbin.errors import UserError


def read_depth(path: str | Path) -> np.ndarray:
    """A depth image -> (H, W) float32 metres, 0 = no measurement: ``funcbin.frame.read_depth``
    (16-bit PNG/TIFF or integer ``.npy`` in millimetres, float TIFF/``.npy`` in metres)."""
    from funcbin.frame import read_depth as read

    return read(path)


def check_size(depth: np.ndarray, image: dict, path) -> np.ndarray:
    """``depth`` unchanged if it has the size its COCO ``image`` record gives, else a UserError."""
    want = (image.get("height"), image.get("width"))
    if None not in want and depth.shape != want:
        raise UserError(f"{path}: depth is {depth.shape[0]}x{depth.shape[1]} but its dataset says "
                        f"{want[0]}x{want[1]}; the image was replaced or resized: regenerate that scene")
    return depth


def find_dataset_root(path: str | Path) -> Path | None:
    """The dataset folder (holding dataset.json) that ``path`` lies in, or None."""
    p = Path(path).resolve()
    for parent in p.parents:
        if (parent / "dataset.json").is_file():
            return parent
    return None


def split_file(dataset: str | Path, split: str, task: str = "functions") -> Path:
    """DATASET/annotations/{task}_{split}.json, checked (datagen.io.annotation_file)."""
    from funcbin.datagen.io import annotation_file

    return annotation_file(dataset, task, split)


def load_coco(path: str | Path) -> dict:
    """A checked COCO file (datagen.io.read_coco)."""
    from funcbin.datagen.io import read_coco

    return read_coco(path)


def dataset_images(root: str | Path) -> dict[str, dict]:
    """``file_name`` -> COCO image record over every split's functions_*.json of a dataset."""
    out: dict[str, dict] = {}
    for path in sorted((Path(root) / "annotations").glob("functions_*.json")):
        for img in load_coco(path)["images"]:
            out[img["file_name"]] = img
    return out


def sample_depths(dataset: str | Path, n: int) -> list[np.ndarray]:
    """Up to ``n`` depth images of a dataset, test split first, then val, then train."""
    from funcbin.datagen.io import load_manifest

    root = Path(dataset)
    load_manifest(root)
    out: list[np.ndarray] = []
    for split in ("test", "val", "train"):
        path = root / "annotations" / f"functions_{split}.json"
        if not path.is_file():
            continue
        for img in load_coco(path)["images"]:
            if len(out) >= n:
                return out
            out.append(read_depth(root / img["file_name"]))
    if not out:
        raise UserError(f"{root}: has no images in annotations/functions_*.json for parity samples")
    return out


def synthetic_depths(n: int, height: int, width: int, p_min_m: float, p_max_m: float) -> list[np.ndarray]:
    """``n`` made-up bin views (H, W) float32 metres: a floor with raised bars and rings.

    Deterministic (``default_rng([0, i])``); used for the export parity check when no
    dataset is given.
    """
    import cv2

    out = []
    for i in range(n):
        rng = np.random.default_rng([0, i])
        floor = p_min_m + 0.8 * (p_max_m - p_min_m)
        d = np.full((height, width), floor, np.float32)
        for _ in range(4):
            cx, cy = rng.uniform(0.15, 0.85) * width, rng.uniform(0.15, 0.85) * height
            top = floor - rng.uniform(0.1, 0.5) * (p_max_m - p_min_m)
            half = rng.uniform(0.05, 0.2) * min(height, width)
            ang = rng.uniform(0, 180)
            box = cv2.boxPoints(((cx, cy), (2 * half, half / 2), ang)).astype(np.int32)
            cv2.fillConvexPoly(d, box, float(top))
            cv2.circle(d, (int(cx), int(cy)), int(half / 2), float(top), thickness=max(2, int(half / 6)))
        d[rng.random(d.shape) < 0.01] = 0.0  # missing measurements
        out.append(d)
    return out
