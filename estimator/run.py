"""Estimates of dataset frames: one frame or a whole split, written to a folder.

Files per frame (``S`` scene, ``F`` frame): ``S_fF.estimate.json`` (CONTRACTS.md) and
``S_fF.estimate.png`` (the picture); ``config.json`` the resolved config; a batch
also writes ``summary.json`` (per frame: candidates, or the reason there is none).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from funcbin.config import to_dict
from funcbin.errors import UserError
from funcbin.estimator import sources
from funcbin.estimator.config import EstimatorConfig

log = logging.getLogger(__name__)


@dataclass
class MaskSource:
    """``oracle`` (dataset ground truth) or ``model`` (a bundle; ``objects_model``
    optional, for object_recog and the baseline: a joint model gives both itself)."""

    kind: str
    dataset: Path
    model: str | None = None
    objects_model: str | None = None

    def __post_init__(self):
        self._oracle = sources.OracleMasks(self.dataset) if self.kind == "oracle" else None
        self._pred = None
        self._opred = None

    def masks(self, frame: dict, scene: int, index: int, cfg: EstimatorConfig):
        """(function masks, object masks or None) of one loaded frame."""
        if self._oracle is not None:
            return self._oracle(scene, index)
        from funcbin import infer

        if self._pred is None:
            self._pred = infer.load(self.model)
            if self.objects_model:
                self._opred = infer.load(self.objects_model)
        depth = frame["depth_m"]
        masks = sources.model_masks(self._pred, depth, cfg.mask_threshold, cfg.min_score)
        opred = sources.objects_source(self._pred, self._opred)
        objects = sources.model_objects(opred, depth, cfg.mask_threshold, cfg.min_score) if opred is not None else None
        return masks, objects


def frame_name(scene: int, frame: int) -> str:
    return f"{int(scene):06d}_f{int(frame):02d}"


def estimate_frame(source: MaskSource, scene: int, frame: int, cfgs: list[EstimatorConfig]):
    """Load one frame and estimate it with each config. Returns (frame dict, [estimate
    or UserError message])."""
    from funcbin.datagen.io import load_frame
    from funcbin.estimator.estimate import estimate

    fr = load_frame(source.dataset, scene, frame)
    masks, objects = source.masks(fr, scene, frame, cfgs[0])
    out = []
    for cfg in cfgs:
        try:
            out.append(
                estimate(
                    fr["depth_m"], fr["K"], masks, cfg, fr["T_world_cam"], objects=objects,
                    scene=int(scene), frame=int(frame), mask_source=source.kind,
                )
            )
        except UserError as e:
            out.append(str(e))
    return fr, out


def write_frame(out_dir: Path, fr: dict, est: dict, name: str | None = None) -> list[Path]:
    """``<name>.estimate.json`` and ``.png`` (name: the frame's, by default)."""
    import cv2

    from funcbin.estimator.draw import draw_estimate
    from funcbin.io import atomic_write, write_json

    name = name or frame_name(est["scene"], est["frame"])
    pj = write_json(out_dir / f"{name}.estimate.json", est)
    img = draw_estimate(fr["depth_m"], np.asarray(fr["K"]), est)

    def _png(p):
        if not cv2.imwrite(str(p), img):
            raise OSError(f"{p}: cv2 could not write the picture")

    pp = atomic_write(out_dir / f"{name}.estimate.png", _png)
    return [pj, pp]


def run(source: MaskSource, frames: list[tuple[int, int]], cfg: EstimatorConfig, out_dir: Path,
        fail_fast: bool) -> dict:
    """Estimate ``frames`` into ``out_dir``; returns the summary. ``fail_fast``: a frame
    without an estimate is an error (one frame asked for), else it is recorded."""
    from funcbin.bars import progress_bar
    from funcbin.io import write_json

    out_dir = Path(out_dir)
    summary = {"method": cfg.method, "masks": source.kind, "frames": []}
    for scene, frame in progress_bar(frames, desc="estimate", unit="frame", disable=len(frames) < 2):
        fr, (est,) = estimate_frame(source, scene, frame, [cfg])
        if isinstance(est, str):
            if fail_fast:
                raise UserError(est)
            log.info("scene %d frame %d: %s", scene, frame, est)
            summary["frames"].append({"scene": scene, "frame": frame, "candidates": 0, "error": est})
            continue
        write_frame(out_dir, fr, est)
        summary["frames"].append({"scene": scene, "frame": frame, "candidates": len(est["candidates"]),
                                  "error": None, **({"reason": est["reason"]} if "reason" in est else {})})
    write_json(out_dir / "config.json", to_dict(cfg))
    if len(frames) > 1:
        write_json(out_dir / "summary.json", summary)
    return summary


def evaluate(source: MaskSource, frames: list[tuple[int, int]], cfg: EstimatorConfig) -> dict:
    """Both methods on ``frames``: {"rows": {method: [...]}, "summary": {method: {...}}}."""
    from dataclasses import replace

    from funcbin.bars import progress_bar
    from funcbin.estimator import evaluate as ev

    cfgs = [replace(cfg, method="function"), replace(cfg, method="baseline")]
    rows: dict[str, list] = {c.method: [] for c in cfgs}
    for scene, frame in progress_bar(frames, desc="estimate-eval", unit="frame"):
        fr, ests = estimate_frame(source, scene, frame, cfgs)
        truth = ev.frame_truth(fr, source.dataset, cfg.action_classes)
        for c, est in zip(cfgs, ests, strict=True):
            row = {"scene": scene, "frame": frame, "metrics": None, "error": None}
            if isinstance(est, str):
                row["error"] = est
            elif est["candidates"]:
                row["metrics"] = ev.score_candidate(est["candidates"][0], truth)
            else:
                row["error"] = est["reason"]
            rows[c.method].append(row)
    return {"rows": rows, "summary": {m: ev.summarise(r) for m, r in rows.items()}}
