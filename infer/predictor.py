"""``infer.load(path)``: one predictor for a TorchScript bundle or a training checkpoint."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from funcbin.errors import UserError
from funcbin.infer.files import kind_of, load_torchscript, quiet_torchscript, read_checkpoint

log = logging.getLogger(__name__)


class Predictor:
    """Function masks from raw depth.

    ``predictor(depth)`` with one (H, W) array -- float metres or uint16 millimetres,
    numpy or torch -- returns a dict of numpy arrays ``boxes`` (N, 4) float32 x0 y0 x1 y1
    px, ``labels`` (N,) int64 category ids (``categories``), ``scores`` (N,) float32 and
    ``masks`` (N, H, W) float32 in [0, 1], best score first. A list of images returns a
    list of dicts, run ``batch_size`` images at a time.

    Attributes: ``kind`` ("torchscript" | "checkpoint"), ``device``, ``meta`` (model.json's
    self-description), ``family``, ``categories``, ``p_min_m``, ``p_max_m``, ``mask_threshold``
    (the mask probability at or above which a pixel is the detection's; masks come back soft).

    ``jit_optimize`` (TorchScript only; None = on CUDA only): run the graph executor's
    profiling optimizer. On CPU it costs ~1 s of compilation on the first two calls and
    again for every new batch shape, for no steady-state gain (bench/bench_infer.py),
    so it is off there.
    """

    def __init__(self, module, meta: dict, kind: str, device: str, path: Path, batch_size: int = 4,
                 jit_optimize: bool | None = None):
        self.module = module
        self.meta = meta
        self.kind = kind
        self.device = device
        self.path = path
        self.batch_size = batch_size
        self.jit_optimize = str(device).startswith("cuda") if jit_optimize is None else jit_optimize
        self.family: str = meta["family"]
        self.categories: list[dict] = meta["categories"]
        self.p_min_m: float = meta["input"]["p_min_m"]
        self.p_max_m: float = meta["input"]["p_max_m"]
        self.mask_threshold: float = float(meta.get("mask_threshold", 0.5))  # bundles before it: 0.5

    def category(self, label: int) -> dict:
        for c in self.categories:
            if c["id"] == int(label):
                return c
        raise KeyError(f"label {label} is not a category of {self.family}")

    def _tensor(self, depth):
        import torch

        t = depth if isinstance(depth, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(depth))
        if t.dim() != 2:
            raise UserError(f"depth image: expected one (H, W) array, got shape {tuple(t.shape)}")
        if not (t.is_floating_point() or t.dtype in (torch.uint16, torch.int16, torch.int32, torch.int64, torch.uint8)):
            raise UserError(f"depth image: dtype {t.dtype} is neither float metres nor integer millimetres")
        if not t.is_floating_point() and t.device.type == "cpu":
            t = t.to(torch.int32)  # millimetres; uint16 has few kernels off the CPU
        return t.to(self.device)

    def __call__(self, depth, score_threshold: float = 0.0):
        import torch

        single = not isinstance(depth, list | tuple)
        images = [depth] if single else list(depth)
        out: list[dict] = []
        optimize = torch.jit.optimized_execution(self.jit_optimize) if self.kind == "torchscript" else _null()
        # detections under the threshold are dropped before their masks are pasted at full
        # resolution (most of a CPU frame's time with 200 detections): the same result as
        # filtering afterwards, since NMS and the top-k keep only ever compare a box with
        # higher-scoring ones. The model keeps score > thresh: the float32 just below the
        # threshold makes that score >= threshold, as ``keep`` below
        roi = self.module.model.roi_heads
        floor = float(roi.score_thresh)
        below = float(np.nextafter(np.float32(score_threshold), np.float32(-np.inf)))
        roi.score_thresh = max(floor, below)
        try:
            with torch.inference_mode(), quiet_torchscript(), optimize:
                for i in range(0, len(images), self.batch_size):
                    batch = [self._tensor(d) for d in images[i : i + self.batch_size]]
                    for det in self.module.predict_batch(batch):
                        keep = det["scores"] >= score_threshold
                        out.append(
                            {
                                "boxes": det["boxes"][keep].float().cpu().numpy(),
                                "labels": det["labels"][keep].cpu().numpy().astype(np.int64),
                                "scores": det["scores"][keep].float().cpu().numpy(),
                                "masks": det["masks"][keep].float().cpu().numpy(),
                            }
                        )
        finally:
            roi.score_thresh = floor
        return out[0] if single else out


def _null():
    import contextlib

    return contextlib.nullcontext()


def load(path: str | Path, device: str = "cpu", batch_size: int = 4, jit_optimize: bool | None = None) -> Predictor:
    """A ``Predictor`` from ``model.pt`` (funcbin export) or a training checkpoint.

    ``device``: "cpu", "cuda", "cuda:1", ... Loading a TorchScript bundle imports
    torchvision (its ops) but none of funcbin's training code.
    """
    import torch

    path = Path(path)
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device {device!r}: CUDA is not available here; use --device cpu")
    kind = kind_of(path)
    if kind == "torchscript":
        module, meta = load_torchscript(path, device)
    else:
        from funcbin.infer.build import eager_from_checkpoint

        module, meta = eager_from_checkpoint(read_checkpoint(path), path)
        module = module.to(device)
    log.debug("loaded %s %s on %s", kind, path, device)
    return Predictor(module, meta, kind, str(device), path, batch_size=batch_size, jit_optimize=jit_optimize)
