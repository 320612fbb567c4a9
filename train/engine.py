"""One training epoch and one COCO evaluation (after torchvision references/detection)."""

from __future__ import annotations

import contextlib
import io
import logging
import math
import time

import numpy as np

log = logging.getLogger(__name__)


class TrainingDiverged(RuntimeError):
    """A loss went NaN or infinite: training stops rather than writing a broken checkpoint."""


def train_one_epoch(model, optimizer, scheduler, loader, device, epoch: int, *, scaler=None,
                    amp: bool = False, clip_grad_norm: float = 0.0, show_progress: bool = True,
                    loss_weights: dict | None = None) -> dict:
    """Train ``model`` for one pass over ``loader``; the scheduler steps every iteration.

    The loss trained on is the sum of torchvision's losses, each times its ``loss_weights``
    factor (1 where none is given); "loss" and "losses" report that sum and the unweighted parts.

    Returns ``{"loss", "losses": {name: mean}, "steps", "images", "time_s",
    "images_per_s", "data_wait_share"}`` where ``data_wait_share`` is the fraction of
    wall time spent waiting for the next batch. Raises TrainingDiverged on a non-finite loss.
    """
    import torch

    from funcbin.bars import progress_bar

    model.train()
    weights = loss_weights or {}
    sums: dict[str, float] = {}
    total = 0.0
    steps = images = 0
    wait = 0.0
    t0 = time.perf_counter()
    bar = progress_bar(total=len(loader), desc=f"epoch {epoch}", unit="step", disable=not show_progress, leave=False)
    it = iter(loader)
    while True:
        t_wait = time.perf_counter()
        try:
            imgs, targets = next(it)
        except StopIteration:
            break
        wait += time.perf_counter() - t_wait
        imgs = [im.to(device, non_blocking=True) for im in imgs]
        targets = [{k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in t.items()}
                   for t in targets]
        with torch.autocast(device_type=device.type, enabled=amp):
            loss_dict = model(imgs, targets)
            loss = sum(float(weights.get(k, 1.0)) * v for k, v in loss_dict.items())
        value = float(loss.detach())
        if not math.isfinite(value):
            parts = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in loss_dict.items())
            raise TrainingDiverged(
                f"epoch {epoch} step {steps}: loss is {value} ({parts}); lower optim.lr, raise "
                "optim.warmup_steps or set optim.clip_grad_norm, then rerun (or --resume from the last checkpoint)"
            )
        optimizer.zero_grad(set_to_none=True)
        params = [p for g in optimizer.param_groups for p in g["params"]]
        if scaler is not None:
            scaler.scale(loss).backward()
            if clip_grad_norm > 0:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(params, clip_grad_norm)
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            if clip_grad_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, clip_grad_norm)
            optimizer.step()
        scheduler.step()
        steps += 1
        images += len(imgs)
        total += value
        for k, v in loss_dict.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        elapsed = time.perf_counter() - t0
        bar.set_postfix(loss=f"{value:.3f}", img_s=f"{images / max(elapsed, 1e-9):.2f}", refresh=False)
        bar.update()
    bar.close()
    elapsed = time.perf_counter() - t0
    return {
        "loss": total / max(steps, 1),
        "losses": {k: v / max(steps, 1) for k, v in sorted(sums.items())},
        "steps": steps,
        "images": images,
        "time_s": elapsed,
        "images_per_s": images / max(elapsed, 1e-9),
        "data_wait_share": wait / max(elapsed, 1e-9),
    }


def predict(model, loader, device, show_progress: bool = False, mask_threshold: float = 0.5) -> list[dict]:
    """COCO result records (segm RLE and bbox) of ``model`` over ``loader``; a mask holds the
    pixels whose probability is at least ``mask_threshold``."""
    import torch
    from pycocotools import mask as mask_util

    from funcbin.bars import progress_bar

    model.eval()
    results: list[dict] = []
    with torch.inference_mode():
        for imgs, targets in progress_bar(loader, desc="eval", unit="step", disable=not show_progress, leave=False):
            outs = model([im.to(device) for im in imgs])
            for out, t in zip(outs, targets, strict=True):
                boxes = out["boxes"].cpu().numpy()
                scores = out["scores"].cpu().numpy()
                labels = out["labels"].cpu().numpy()
                masks = (out["masks"][:, 0] >= mask_threshold).cpu().numpy().astype(np.uint8)
                for i in range(len(scores)):
                    rle = mask_util.encode(np.asfortranarray(masks[i]))
                    x0, y0, x1, y1 = (float(v) for v in boxes[i])
                    results.append({
                        "image_id": int(t["image_id"]),
                        "category_id": int(labels[i]),
                        "score": float(scores[i]),
                        "bbox": [x0, y0, x1 - x0, y1 - y0],
                        "segmentation": {"size": rle["size"], "counts": rle["counts"].decode("ascii")},
                    })
    return results


def coco_metrics(coco_gt, results: list[dict], image_ids: list[int], categories: list[dict]) -> dict:
    """COCOeval segm and bbox: ``{iou_type: {"AP", "AP50", "AP75", "per_category": {name: {"AP", "AP50"}}}}``.

    Values in [0, 1]; None where the split has no ground truth for it (COCOeval's -1).
    """
    from pycocotools.cocoeval import COCOeval

    def clean(x: float):
        return None if x < 0 else float(x)

    out: dict[str, dict] = {}
    for iou_type in ("segm", "bbox"):
        per_cat = {c["name"]: {"AP": 0.0, "AP50": 0.0} for c in categories}
        if not results:
            out[iou_type] = {"AP": 0.0, "AP50": 0.0, "AP75": 0.0, "per_category": per_cat}
            continue
        with contextlib.redirect_stdout(io.StringIO()) as buf:
            dt = coco_gt.loadRes([dict(r) for r in results])
            ev = COCOeval(coco_gt, dt, iou_type)
            ev.params.imgIds = list(image_ids)
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
        log.debug("COCOeval %s\n%s", iou_type, buf.getvalue())
        prec = ev.eval["precision"]  # (T iou, R recall, K cat, A area, M maxdets)
        for k, cat_id in enumerate(ev.params.catIds):
            name = next(c["name"] for c in categories if c["id"] == cat_id)
            p_all = prec[:, :, k, 0, -1]
            p50 = prec[0, :, k, 0, -1]
            per_cat[name] = {
                "AP": float(p_all[p_all > -1].mean()) if (p_all > -1).any() else None,
                "AP50": float(p50[p50 > -1].mean()) if (p50 > -1).any() else None,
            }
        out[iou_type] = {"AP": clean(ev.stats[0]), "AP50": clean(ev.stats[1]), "AP75": clean(ev.stats[2]),
                         "per_category": per_cat}
    return out


def evaluate(model, loader, split, device, show_progress: bool = False, mask_threshold: float = 0.5) -> dict:
    """COCO metrics of ``model`` on the images of ``loader`` (a DepthCocoDataset without aug)."""
    t0 = time.perf_counter()
    results = predict(model, loader, device, show_progress, mask_threshold)
    metrics = coco_metrics(split.coco, results, loader.dataset.ids, split.categories)
    metrics["detections"] = len(results)
    metrics["time_s"] = time.perf_counter() - t0
    return metrics
