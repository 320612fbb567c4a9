"""YOLO segmentation export: ``images/<split>/``, ``labels/<split>/*.txt``, ``data.yaml``.

A label line is ``class x1 y1 x2 y2 ...`` (normalised to [0, 1]). A region with holes (a
ring) or in several pieces (a part cut by an occluder) is one polygon: its outlines and
hole outlines (OpenCV contours) joined by zero-width cuts there and back, which a polygon
filler (``cv2.fillPoly``, the trainers' rasteriser) fills without the holes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def mask_polygon(mask: np.ndarray) -> np.ndarray:
    """(N, 2) float pixel coordinates (x, y) of one polygon that fills back to ``mask``.

    Contours come from ``cv2.findContours`` (``RETR_CCOMP``: outlines and the outlines of
    their holes, through the region's own boundary pixels). Each further contour is cut
    into the path at the closest pair of points (path, contour): walked round from there
    and left back along the same cut, so the cuts add no area.
    """
    import cv2

    contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    rest = [c[:, 0, :].astype(np.float64) for c in contours]
    if not rest:
        return np.zeros((0, 2))
    rest.sort(key=len, reverse=True)
    path = np.vstack([rest[0], rest[0][:1]])
    rest = rest[1:]
    while rest:
        # the contour nearest to the path so far, and where
        best = None
        for j, c in enumerate(rest):
            d = ((path[:, None, :] - c[None, :, :]) ** 2).sum(axis=2)
            i, k = np.unravel_index(int(np.argmin(d)), d.shape)
            if best is None or d[i, k] < best[0]:
                best = (d[i, k], j, int(i), int(k))
        _, j, i, k = best
        c = rest.pop(j)
        loop = np.vstack([c[k:], c[:k], c[k:k + 1]])
        path = np.vstack([path[:i + 1], loop, path[i:]])
    return path


def fill_polygon(poly_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: what a YOLO trainer rasterises from a label polygon (``cv2.fillPoly``)."""
    import cv2

    out = np.zeros(shape, np.uint8)
    if len(poly_px):
        cv2.fillPoly(out, [np.rint(poly_px).astype(np.int32)], 1)
    return out.astype(bool)


def label_lines(anns: list[dict], classes: dict[int, int], width: int, height: int) -> list[str]:
    from pycocotools import mask as mask_utils

    lines = []
    for a in anns:
        if a.get("iscrowd"):
            continue
        seg = a["segmentation"]
        rle = mask_utils.frPyObjects(seg, height, width) if isinstance(seg.get("counts"), list) else seg
        poly = mask_polygon(mask_utils.decode(rle))
        if len(poly) < 3:
            continue
        xy = poly / np.array([width, height], np.float64)
        lines.append(f"{classes[int(a['category_id'])]} " + " ".join(f"{v:.6f}" for v in xy.ravel()))
    return lines


def export_yolo(root: Path, man: dict, out: Path, progress: bool, splits: list[str], final: Path) -> dict:
    """One YOLO dataset of the function regions (``--task`` objects: see docs/datagen.md)."""
    from funcbin.bars import progress_bar
    from funcbin.datagen.export import _coco, _imwrite, eq1_rgb, image_name

    enc = man["encoding"]
    counts: dict[str, dict] = {}
    names: list[str] = []
    for split in splits:
        data = _coco(root, "functions", split)
        cats = sorted(data["categories"], key=lambda c: c["id"])
        names = [c["name"] for c in cats]
        classes = {int(c["id"]): i for i, c in enumerate(cats)}
        by_image: dict[int, list[dict]] = {}
        for a in data["annotations"]:
            by_image.setdefault(int(a["image_id"]), []).append(a)
        n = 0
        for im in progress_bar(data["images"], desc=f"yolo {split}", unit="frame", disable=not progress, leave=False):
            name = image_name(im["file_name"])
            _imwrite(out / "images" / split / name, eq1_rgb(root / im["file_name"], enc["p_min_m"], enc["p_max_m"]))
            lines = label_lines(by_image.get(int(im["id"]), []), classes, int(im["width"]), int(im["height"]))
            lab = out / "labels" / split / (Path(name).stem + ".txt")
            lab.parent.mkdir(parents=True, exist_ok=True)
            lab.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
            n += len(lines)
        counts[split] = {"functions": n}
    yaml = [f"path: {final.resolve()}"]
    yaml += [f"{s}: images/{s}" for s in splits]
    yaml += ["names:"] + [f"  {i}: {n}" for i, n in enumerate(names)]
    (out / "data.yaml").write_text("\n".join(yaml) + "\n", encoding="utf-8")
    return counts
