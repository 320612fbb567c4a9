"""Detections -> COCO results (compressed RLE), overlay images, COCOeval per category."""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

log = logging.getLogger(__name__)


def to_coco(det: dict, image_id: int, mask_threshold: float = 0.5) -> list[dict]:
    """One image's detections -> COCO result records (masks binarised at ``mask_threshold``,
    the model's ``Predictor.mask_threshold``; RLE counts as str)."""
    from pycocotools import mask as mask_util

    out = []
    for box, label, score, m in zip(det["boxes"], det["labels"], det["scores"], det["masks"], strict=True):
        rle = mask_util.encode(np.asfortranarray((m >= mask_threshold).astype(np.uint8)))
        rle["counts"] = rle["counts"].decode("ascii")
        x0, y0, x1, y1 = (float(v) for v in box)
        out.append(
            {
                "image_id": int(image_id),
                "category_id": int(label),
                "segmentation": rle,
                "bbox": [round(x0, 2), round(y0, 2), round(x1 - x0, 2), round(y1 - y0, 2)],
                "score": round(float(score), 5),
            }
        )
    return out


def overlay(depth_m: np.ndarray, det: dict, categories: list[dict], p_min_m: float, p_max_m: float,
            mask_threshold: float = 0.5) -> np.ndarray:
    """(H, W, 3) uint8 BGR: depth (eq. 1 grey) under the masks in their function colours.

    Lower scores are drawn first so the most confident detection lies on top.
    """
    import cv2

    from funcbin.depth import encode_u8

    grey = encode_u8(depth_m, p_min_m, p_max_m)
    img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR).astype(np.float32)
    by_id = {c["id"]: c for c in categories}
    for k in np.argsort(det["scores"], kind="stable"):
        cat = by_id.get(int(det["labels"][k]))
        if cat is None:
            continue
        bgr = np.array(_colour(cat)[::-1], np.float32)
        m = det["masks"][k] >= mask_threshold
        img[m] = 0.45 * img[m] + 0.55 * bgr
    img = img.astype(np.uint8)
    for k in np.argsort(det["scores"], kind="stable"):
        cat = by_id.get(int(det["labels"][k]))
        if cat is None:
            continue
        colour = tuple(int(c) for c in _colour(cat)[::-1])
        x0, y0, x1, y1 = (int(round(v)) for v in det["boxes"][k])
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 1)
        cv2.putText(img, f"{cat['name']} {det['scores'][k]:.2f}", (x0, max(10, y0 - 3)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
    return img


def _colour(cat: dict) -> list[int]:
    """A category's RGB: the taxonomy's function colour; object (whole-part) categories,
    which have none, green."""
    return list(cat.get("color") or (0, 200, 0))


def coco_eval(gt: dict, results: list[dict]) -> dict:
    """segm and bbox AP of ``results`` against COCO ground truth ``gt`` (a dict).

    Returns ``{"segm": {...}, "bbox": {...}}``, each with COCOeval's summary ``AP``,
    ``AP50``, ``AP75`` and ``per_category`` {name: {"AP", "AP50", "gt"}}; AP is None for
    a category without ground truth, 0.0 where nothing was detected.
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = gt
        coco_gt.createIndex()
    n_gt = {c["id"]: 0 for c in gt["categories"]}
    for a in gt["annotations"]:
        n_gt[a["category_id"]] = n_gt.get(a["category_id"], 0) + 1
    out = {}
    for iou_type in ("segm", "bbox"):
        per = {}
        if not results or not gt["annotations"]:
            for c in gt["categories"]:
                ap = 0.0 if n_gt[c["id"]] else None
                per[c["name"]] = {"AP": ap, "AP50": ap, "gt": n_gt[c["id"]]}
            out[iou_type] = {"AP": 0.0 if gt["annotations"] else None, "AP50": None, "AP75": None, "per_category": per}
            out[iou_type]["AP50"] = out[iou_type]["AP75"] = out[iou_type]["AP"]
            continue
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            coco_dt = coco_gt.loadRes([dict(r) for r in results])
            ev = COCOeval(coco_gt, coco_dt, iou_type)
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
        log.debug("COCOeval %s:\n%s", iou_type, buf.getvalue())
        prec = ev.eval["precision"]  # (T iou thresholds, R recall, K categories, A areas, M maxDets)
        for k, cat_id in enumerate(ev.params.catIds):
            name = next(c["name"] for c in gt["categories"] if c["id"] == cat_id)
            p_all, p_50 = prec[:, :, k, 0, -1], prec[0, :, k, 0, -1]
            per[name] = {
                "AP": float(p_all[p_all > -1].mean()) if (p_all > -1).any() else None,
                "AP50": float(p_50[p_50 > -1].mean()) if (p_50 > -1).any() else None,
                "gt": n_gt.get(cat_id, 0),
            }
        s = [float(v) if v > -1 else None for v in ev.stats[:3]]
        out[iou_type] = {"AP": s[0], "AP50": s[1], "AP75": s[2], "per_category": per}
    return out


def table(report: dict) -> str:
    """The evaluate table: one row a category, segm and bbox AP / AP50, then 'all'."""

    def f(v):
        return "     -" if v is None else f"{100 * v:6.1f}"

    names = list(report["segm"]["per_category"])
    width = max([len("category")] + [len(n) for n in names] + [3])
    lines = [f"{'category':<{width}}  {'gt':>5}  segm AP  AP50  bbox AP  AP50"]
    for n in names:
        s, b = report["segm"]["per_category"][n], report["bbox"]["per_category"][n]
        lines.append(f"{n:<{width}}  {s['gt']:>5}  {f(s['AP'])} {f(s['AP50'])}  {f(b['AP'])} {f(b['AP50'])}")
    s, b = report["segm"], report["bbox"]
    total = sum(c["gt"] for c in s["per_category"].values())
    lines.append(f"{'all':<{width}}  {total:>5}  {f(s['AP'])} {f(s['AP50'])}  {f(b['AP'])} {f(b['AP50'])}")
    return "\n".join(lines)


def check_categories(model_cats: list[dict], gt_cats: list[dict], source: str | Path) -> None:
    mine = [(c["id"], c["name"]) for c in model_cats]
    theirs = [(c["id"], c["name"]) for c in gt_cats]
    if mine != theirs:
        raise UserError(
            f"{source}: dataset categories {[n for _, n in theirs]} differ from the model's "
            f"{[n for _, n in mine]}; evaluate a model trained for this dataset's family"
        )
