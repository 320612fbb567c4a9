"""``funcbin export``: checkpoint -> TorchScript ``model.pt`` + ``model.json``, parity-checked."""

from __future__ import annotations

import io
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.infer.files import quiet_torchscript, read_checkpoint, sha256

log = logging.getLogger(__name__)


class ParityError(UserError):
    """The scripted model's detections differ from the eager model's."""


@dataclass
class Tolerance:
    """How close scripted detections must be to eager ones (per matched detection)."""

    box_px: float = 0.5
    score: float = 1e-3
    mask_iou: float = 0.98  # IoU of the masks binarised at 0.5


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a >= 0.5, b >= 0.5
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def compare_detections(ref: dict, got: dict, tol: Tolerance, score_floor: float = 0.0, cap: int | None = None) -> tuple[list[str], dict]:
    """Match ``got`` to ``ref`` one-to-one (same label, box, score and mask within ``tol``).

    Detections within ``tol.score`` of the model's score floor, or of the lowest kept
    score when a side hit the ``cap`` of detections per image, may go unmatched (they
    can fall either side of the cut). Returns (problems, worst deviations).
    """
    problems: list[str] = []
    worst = {"box_px": 0.0, "score": 0.0, "mask_iou": 1.0, "matched": 0}
    edge = score_floor + tol.score
    for side in (ref, got):
        if cap is not None and len(side["scores"]) >= cap:
            edge = max(edge, float(side["scores"].min()) + tol.score)
    used = np.zeros(len(got["scores"]), bool)
    for i in range(len(ref["scores"])):
        best = None
        for j in np.flatnonzero(~used & (got["labels"] == ref["labels"][i])):
            db = float(np.abs(got["boxes"][j] - ref["boxes"][i]).max())
            ds = abs(float(got["scores"][j] - ref["scores"][i]))
            if db <= tol.box_px and ds <= tol.score and (best is None or db < best[1]):
                best = (j, db, ds)
        if best is None:
            if ref["scores"][i] > edge:
                problems.append(
                    f"eager detection {i} (label {int(ref['labels'][i])}, score {float(ref['scores'][i]):.4f}) has no scripted match"
                )
            continue
        j, db, ds = best
        used[j] = True
        iou = _mask_iou(ref["masks"][i], got["masks"][j])
        worst["box_px"] = max(worst["box_px"], db)
        worst["score"] = max(worst["score"], ds)
        worst["mask_iou"] = min(worst["mask_iou"], iou)
        worst["matched"] += 1
        if iou < tol.mask_iou:
            problems.append(f"detection {i}: mask IoU {iou:.3f} < {tol.mask_iou}")
    for j in np.flatnonzero(~used):
        if got["scores"][j] > edge:
            problems.append(
                f"scripted detection {j} (label {int(got['labels'][j])}, score {float(got['scores'][j]):.4f}) has no eager match"
            )
    return problems, worst


def _numpy(det) -> dict:
    return {k: v.detach().float().cpu().numpy() if k != "labels" else v.cpu().numpy() for k, v in det.items()}


def check_parity(eager, scripted, depths: list[np.ndarray], tol: Tolerance, score_floor: float, cap: int) -> dict:
    """Run both modules on every depth image; ParityError naming the first differences."""
    import torch

    report = {"samples": len(depths), "detections": 0, "box_px": 0.0, "score": 0.0, "mask_iou": 1.0}
    with torch.inference_mode(), quiet_torchscript():
        for k, d in enumerate(depths):
            t = torch.from_numpy(np.ascontiguousarray(d))
            ref = _numpy(eager(t))
            got = _numpy(scripted(t))
            problems, worst = compare_detections(ref, got, tol, score_floor, cap)
            if problems:
                more = f" (+{len(problems) - 3} more)" if len(problems) > 3 else ""
                raise ParityError(
                    f"parity check failed on sample {k}: {'; '.join(problems[:3])}{more}; "
                    "scripted and eager models disagree, nothing was written"
                )
            report["detections"] += worst["matched"]
            report["box_px"] = max(report["box_px"], worst["box_px"])
            report["score"] = max(report["score"], worst["score"])
            report["mask_iou"] = min(report["mask_iou"], worst["mask_iou"])
    return report


def _script(module):
    import torch

    with quiet_torchscript():
        return torch.jit.script(module)


def _plain(obj):
    """JSON-safe copy: NaN/inf -> None, tuples -> lists, tensors/arrays -> lists."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "tolist"):
        return _plain(obj.tolist())
    return obj


def export(
    checkpoint: str | Path,
    out: str | Path,
    dataset: str | Path | None = None,
    samples: int = 2,
    tol: Tolerance | None = None,
    proposals: int | None = None,
) -> dict:
    """Write ``out`` (TorchScript) and ``out`` with suffix .json; return model.json's dict.

    Parity samples: ``samples`` depth images of ``dataset`` when given, else synthetic
    depth at the model's ``min_size`` x ``max_size``. ``proposals``: the RPN proposals the
    model keeps at test time (``model.rpn_proposals_test``) over the checkpoint's. On a
    parity failure nothing is written (ParityError).
    """
    import torch
    import torchvision

    from funcbin.infer.build import eager_from_checkpoint
    from funcbin.infer.data import sample_depths, synthetic_depths
    from funcbin.io import dumps_json, write_bytes, write_text

    checkpoint, out = Path(checkpoint), Path(out)
    tol = tol or Tolerance()
    if out.suffix != ".pt":
        raise UserError(f"--out {out}: give a file name ending in .pt (model.json is written beside it)")
    if out.resolve() == checkpoint.resolve():
        raise UserError(f"--out {out}: would overwrite the checkpoint; choose another name")
    ckpt = read_checkpoint(checkpoint)
    if proposals is not None:
        ckpt = dict(ckpt, model_config=dict(ckpt["model_config"], rpn_proposals_test=int(proposals)))
    eager, meta = eager_from_checkpoint(ckpt, checkpoint)
    inp = meta["input"]
    if dataset is not None:
        depths = sample_depths(dataset, samples)
        source = f"dataset {Path(dataset).name}"
    else:
        h, w = meta["image_size"]["min_size"] or 480, meta["image_size"]["max_size"] or 640
        depths = synthetic_depths(samples, int(h), int(w), inp["p_min_m"], inp["p_max_m"])
        source = "synthetic depth"
    scripted = _script(eager)
    roi = eager.model.roi_heads
    parity = check_parity(eager, scripted, depths, tol, float(roi.score_thresh), int(roi.detections_per_img))
    parity.update({"source": source, "tolerance": {"box_px": tol.box_px, "score": tol.score, "mask_iou": tol.mask_iou}})
    log.debug(
        "parity on %d %s samples: %d detections matched, max box diff %.2g px, max score diff %.2g, min mask IoU %.4f",
        len(depths), source, parity["detections"], parity["box_px"], parity["score"], parity["mask_iou"],
    )
    info = dict(meta)
    info.update(
        {
            "train_config": _plain(ckpt.get("train_config") or {}),
            "metrics": _plain(ckpt.get("metrics") or {}),
            "checkpoint": {
                "file": checkpoint.name,
                "sha256": sha256(checkpoint),
                "epoch": _plain(ckpt.get("epoch")),
                "step": _plain(ckpt.get("step")),
            },
            "parity": _plain(parity),
            "score_floor": float(roi.score_thresh),
            "detections_per_img": int(roi.detections_per_img),
            "torch": torch.__version__.split("+")[0],
            "torchvision": torchvision.__version__.split("+")[0],
            "load": "import torchvision first (its ops), then torch.jit.load; or infer.load(path)",
        }
    )
    if dataset is not None:
        h, w = depths[0].shape
        info["image_size"] = dict(info["image_size"], height=int(h), width=int(w))
    text = dumps_json(_plain(info))

    # through a buffer: saving to a path names the archive after the (random) temp file
    buf = io.BytesIO()
    with quiet_torchscript():
        torch.jit.save(scripted, buf)
    write_bytes(out, buf.getvalue())
    write_text(out.with_suffix(".json"), text)
    log.debug("wrote %s and %s", out, out.with_suffix(".json"))
    return info
