"""``funcbin dataset export``: a finished dataset in the layouts stock tools read unchanged.

- ``coco``: ``images/<split>/`` paper eq. 1 8-bit depth in 3 channels (what a Mask R-CNN
  trainer takes as an image), ``depth/<split>/`` the 16-bit millimetre PNGs, and
  ``annotations/instances_<split>.json`` (function regions) and
  ``annotations/objects_<split>.json`` (whole parts) with uncompressed RLE, the form
  torchvision's reference loader (``frPyObjects`` + ``decode``) reads; ``train2017/`` and
  ``annotations/instances_train2017.json`` style links for that loader's fixed names.
- ``yolo``: ``images/<split>/``, ``labels/<split>/*.txt`` (one polygon a region, holes
  joined to their outline by a zero-width cut), ``data.yaml``.
- ``bop``: see :mod:`funcbin.datagen.export_bop`.

Every export is written to a temporary folder beside ``out`` and renamed when complete,
and only from a whole dataset (``integrity.require_whole``: every scene's checksums and
map sizes, every split's scenes and COCO files); anything wrong is a UserError naming it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

FORMATS = ("coco", "yolo", "bop")
TASKS = {"functions": "instances", "objects": "objects"}


def image_name(file_name: str) -> str:
    """``scenes/000012/f03.depth.png`` -> ``000012_f03.png``."""
    p = Path(file_name)
    return f"{p.parent.name}_{p.name.split('.')[0]}.png"


def uncompressed_rle(mask: np.ndarray) -> dict:
    """COCO uncompressed RLE (``counts`` a list of ints, column-major, zeros first)."""
    flat = np.asarray(mask, dtype=bool).ravel(order="F")
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
    if flat.size and flat[0]:
        counts.insert(0, 0)
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": [int(c) for c in counts]}


def eq1_rgb(depth_png: Path, p_min_m: float, p_max_m: float) -> np.ndarray:
    """(H, W, 3) uint8: the paper's eq. 1 encoding of a 16-bit millimetre depth PNG, 3 times."""
    from funcbin.depth import encode_u8, read_depth_png

    v = encode_u8(read_depth_png(depth_png, "regenerate the dataset"), p_min_m, p_max_m)
    return np.repeat(v[:, :, None], 3, axis=2)


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: cv2.imwrite failed")


def _splits(root: Path, man: dict) -> list[str]:
    """Every split of the manifest (``integrity.require_whole`` has checked their files)."""
    from funcbin.datagen.finalize import split_order

    have = split_order(man.get("splits") or {})
    if not have:
        raise UserError(f"{root / 'dataset.json'}: lists no splits; finish the dataset with "
                        "`funcbin dataset ... --resume`")
    return have


def _coco(root: Path, task: str, split: str) -> dict:
    from funcbin.datagen.io import read_split

    return read_split(root, task, split)


def _link(target: str, link: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(target, link)


def export_coco(root: Path, man: dict, out: Path, progress: bool) -> dict:
    from pycocotools import mask as mask_utils

    from funcbin.bars import progress_bar
    from funcbin.io import dumps_json

    enc = man["encoding"]
    counts: dict[str, dict] = {}
    for split in _splits(root, man):
        fn = _coco(root, "functions", split)
        for im in progress_bar(fn["images"], desc=f"coco {split}", unit="frame", disable=not progress, leave=False):
            src = root / im["file_name"]
            _imwrite(out / "images" / split / image_name(im["file_name"]), eq1_rgb(src, enc["p_min_m"], enc["p_max_m"]))
            (out / "depth" / split).mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, out / "depth" / split / image_name(im["file_name"]))
        for task, stem in TASKS.items():
            data = fn if task == "functions" else _coco(root, task, split)
            images = [dict(im, file_name=image_name(im["file_name"]), depth_file=f"depth/{split}/"
                           f"{image_name(im['file_name'])}") for im in data["images"]]
            anns = [dict(a, segmentation=uncompressed_rle(mask_utils.decode(a["segmentation"])))
                    if isinstance(a["segmentation"].get("counts"), str) else dict(a) for a in data["annotations"]]
            doc = dict(data, images=images, annotations=anns)
            path = out / "annotations" / f"{stem}_{split}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(dumps_json(doc), encoding="utf-8")
            counts.setdefault(split, {})[task] = len(anns)
        # torchvision references/detection (get_coco) look for train2017/ and
        # annotations/instances_train2017.json; links keep one copy of each file
        _link(f"images/{split}", out / f"{split}2017")
        _link(f"instances_{split}.json", out / "annotations" / f"instances_{split}2017.json")
    return counts


def _format_readme(fmt: str, man: dict, counts: dict) -> str:
    enc = man["encoding"]
    lines = [f"# funcbin dataset, {fmt} export", "",
             f"Exported by `funcbin dataset export --format {fmt}` from a funcbin dataset "
             f"(family {man.get('family')}, seed {man.get('seed')}).", "",
             "Images are depth, not colour: the paper's eq. 1 encoding "
             f"P_z = ({enc['p_max_m']} - {enc['p_min_m']}) / 255 * I + {enc['p_min_m']} metres, "
             "0 = no measurement, the same value in all 3 channels.", "",
             "| split | " + " | ".join(sorted({k for c in counts.values() for k in c})) + " |",
             "|---|" + "---|" * len({k for c in counts.values() for k in c})]
    for split, c in counts.items():
        lines.append(f"| {split} | " + " | ".join(str(c[k]) for k in sorted(c)) + " |")
    return "\n".join(lines) + "\n"


def export(dataset: str | Path, fmt: str, out: str | Path, progress: bool = True) -> Path:
    """Write ``dataset`` as ``fmt`` (coco, yolo, bop) into the new folder ``out``."""
    from funcbin.datagen.integrity import require_whole
    from funcbin.datagen.io import load_manifest
    from funcbin.io import dumps_json

    if fmt not in FORMATS:
        raise UserError(f"--format {fmt}: choose one of {', '.join(FORMATS)}")
    root, out = Path(dataset), Path(out)
    man = load_manifest(root)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UserError(f"{out}: exists and is not empty; remove it or give another --out")
    # what merge and audit check (checksums, sizes, each split's COCO files), before writing
    require_whole(root, man)
    _splits(root, man)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        if fmt == "coco":
            counts = export_coco(root, man, tmp, progress)
        elif fmt == "yolo":
            from funcbin.datagen.export_yolo import export_yolo

            counts = export_yolo(root, man, tmp, progress, _splits(root, man), out)
        else:
            from funcbin.datagen.export_bop import export_bop

            counts = export_bop(root, man, tmp, progress, _splits(root, man))
        info = {"format": fmt, "source": str(root.resolve()), "family": man.get("family"),
                "encoding": man["encoding"], "counts": counts, "funcbin_version": man.get("version")}
        (tmp / "dataset_info.json").write_text(dumps_json(info), encoding="utf-8")
        (tmp / "README.md").write_text(_format_readme(fmt, man, counts), encoding="utf-8")
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
