"""The exported network: Mask R-CNN behind a raw-depth front end (the model bundle).

``DepthMaskRCNN`` takes depth images as they come off the sensor or out of a dataset --
(H, W) float metres, or (H, W) integer millimetres (uint16 PNGs) -- applies the input
encoding the network was trained with (``train.encoding.encode``: paper eq. 1, 0 = no
point, channels) and returns per image ``boxes`` (N, 4) x0 y0 x1 y1 px, ``labels`` (N,)
COCO function category ids, ``scores`` (N,) and ``masks`` (N, H, W) float in [0, 1].

The same class runs eagerly (checkpoint predictor, export parity reference) and under
``torch.jit.script`` (the exported ``model.pt``), so both paths share one code.
"""

from __future__ import annotations

from typing import Dict, List  # noqa: UP035 -- TorchScript reads these annotations

import torch

from funcbin.infer.files import FORMAT  # stamped into the TorchScript module and model.json

# the training stage's encoder is the one truth about the input encoding; scripting
# the wrapper compiles it into model.pt, so loading the file needs no training code
from funcbin.train.encoding import CHANNELS, encode


class DepthMaskRCNN(torch.nn.Module):
    """A torchvision MaskRCNN that eats raw depth.

    ``forward(depth)`` -> one detections dict; ``predict_batch([depth, ...])`` -> a list,
    run as one batch. Integer input is millimetres (0 = missing), floating input metres.
    ``meta`` is model.json's text without the export-only fields (self-describing file).
    """

    def __init__(self, model: torch.nn.Module, p_min_m: float, p_max_m: float, channels: str, meta: str):
        super().__init__()
        if channels not in CHANNELS:
            raise ValueError(f"input.channels: unknown {channels!r}; choose one of {', '.join(CHANNELS)}")
        self.model = model
        self.p_min_m = float(p_min_m)
        self.p_max_m = float(p_max_m)
        self.channels = channels
        self.funcbin_format = FORMAT
        self.meta = meta
        # the scripted GeneralizedRCNN warns on its first call that it returns a tuple;
        # we unwrap the tuple, so mark the warning as given
        model._has_warned = True

    def forward(self, depth: torch.Tensor) -> Dict[str, torch.Tensor]:  # noqa: UP006
        return self.predict_batch([depth])[0]

    @torch.jit.export
    def encode_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """(H, W) metres or integer mm -> the network's (3, H, W) input."""
        if depth.dim() != 2:
            raise ValueError("depth must be one (H, W) image")
        if not torch.is_floating_point(depth):
            depth = depth.to(torch.float32) / 1000.0
        return encode(depth.to(torch.float32), self.p_min_m, self.p_max_m, self.channels)

    @torch.jit.export
    def predict_batch(self, depths: List[torch.Tensor]) -> List[Dict[str, torch.Tensor]]:  # noqa: UP006
        with torch.no_grad():  # outputs without autograd history, also for raw torch.jit.load users
            images: List[torch.Tensor] = []  # noqa: UP006
            for d in depths:
                images.append(self.encode_depth(d))
            if torch.jit.is_scripting():
                detections = self.model(images)[1]  # scripted RCNN: (losses, detections)
            else:
                detections = self.model(images)
        out: List[Dict[str, torch.Tensor]] = []  # noqa: UP006
        for det in detections:
            out.append(
                {
                    "boxes": det["boxes"],
                    "labels": det["labels"],
                    "scores": det["scores"],
                    "masks": det["masks"].squeeze(1),
                }
            )
        return out
