"""Mask R-CNN construction for function recognition (torchvision).

``build_model`` is the one constructor training, export and evaluation share, so a
checkpoint's ``model_config`` rebuilds the exact network that wrote it.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path

log = logging.getLogger(__name__)

ARCHS = ("maskrcnn_resnet50_fpn_v2", "maskrcnn_resnet50_fpn", "resnet18_fpn", "resnet18_fpn_tiny")


class WeightsNotFound(FileNotFoundError):
    """Pretrained weights were asked for and cannot be found locally."""


@dataclass
class ModelConfig:
    """Network shape. Image sizes are torchvision's GeneralizedRCNNTransform sizes (px)."""

    arch: str = "resnet18_fpn"
    min_size: int = 480
    max_size: int = 640
    # "none" | "coco" (torchvision's COCO weights from the torch cache) | a local file path
    pretrained: str = "none"
    trainable_backbone_layers: int = 5
    box_detections_per_img: int = 100
    rpn_batch_size_per_image: int = 256
    box_batch_size_per_image: int = 512

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"model.arch: unknown {self.arch!r}; choose one of {', '.join(ARCHS)}")
        if not 0 <= self.trainable_backbone_layers <= 5:
            raise ValueError("model.trainable_backbone_layers: must be 0..5")

    def to_dict(self) -> dict:
        return asdict(self)


def _resolve_pretrained(spec: str, arch: str) -> Path | None:
    """Local file holding pretrained weights, or None for random init. Never downloads."""
    if spec in ("", "none"):
        return None
    if spec != "coco":
        path = Path(spec).expanduser()
        if not path.is_file():
            raise WeightsNotFound(f"model.pretrained: {path} does not exist; give a local .pth file, 'coco' or 'none'")
        return path
    import torch.hub
    from torchvision.models.detection import (
        MaskRCNN_ResNet50_FPN_V2_Weights,
        MaskRCNN_ResNet50_FPN_Weights,
    )

    weights = {
        "maskrcnn_resnet50_fpn_v2": MaskRCNN_ResNet50_FPN_V2_Weights.COCO_V1,
        "maskrcnn_resnet50_fpn": MaskRCNN_ResNet50_FPN_Weights.COCO_V1,
    }.get(arch)
    if weights is None:
        raise WeightsNotFound(f"model.pretrained: no COCO weights exist for arch {arch!r}; use 'none' or a file")
    path = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
    if not path.is_file():
        raise WeightsNotFound(
            f"model.pretrained: COCO weights for {arch} not found at {path}; copy "
            f"{Path(weights.url).name} there, give its path, or set pretrained: none"
        )
    return path


def build_model(cfg: ModelConfig, num_classes: int):
    """A torchvision MaskRCNN with box and mask heads for ``num_classes`` (incl. background).

    Pretrained weights (``cfg.pretrained``) are loaded from a local file only; heads
    whose shapes do not match ``num_classes`` are kept freshly initialised.
    """
    import torch
    from torchvision.models import resnet18
    from torchvision.models.detection import (
        MaskRCNN,
        maskrcnn_resnet50_fpn,
        maskrcnn_resnet50_fpn_v2,
    )

    kw = dict(
        min_size=cfg.min_size,
        max_size=cfg.max_size,
        box_detections_per_img=cfg.box_detections_per_img,
        rpn_batch_size_per_image=cfg.rpn_batch_size_per_image,
        box_batch_size_per_image=cfg.box_batch_size_per_image,
        # depth encoded in [0, 1] in every channel: no ImageNet normalisation
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.25, 0.25, 0.25],
    )
    if cfg.arch == "maskrcnn_resnet50_fpn_v2":
        model = maskrcnn_resnet50_fpn_v2(
            weights=None, weights_backbone=None, num_classes=num_classes,
            trainable_backbone_layers=cfg.trainable_backbone_layers, **kw,
        )
    elif cfg.arch == "maskrcnn_resnet50_fpn":
        model = maskrcnn_resnet50_fpn(
            weights=None, weights_backbone=None, num_classes=num_classes,
            trainable_backbone_layers=cfg.trainable_backbone_layers, **kw,
        )
    else:
        from torchvision.ops import misc as misc_nn_ops

        backbone = resnet18(weights=None, norm_layer=misc_nn_ops.FrozenBatchNorm2d)
        if cfg.arch == "resnet18_fpn_tiny":
            # CPU tests: fewer FPN channels and smaller heads
            model = _tiny(_fpn(backbone, cfg.trainable_backbone_layers, 64), num_classes, kw)
        else:
            model = MaskRCNN(_fpn(backbone, cfg.trainable_backbone_layers, 256), num_classes=num_classes, **kw)

    path = _resolve_pretrained(cfg.pretrained, cfg.arch)
    if path is not None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        state = state.get("model", state) if isinstance(state, dict) else state
        own = model.state_dict()
        kept = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        skipped = sorted(k for k in state if k not in kept)
        model.load_state_dict(kept, strict=False)
        log.info("loaded %d tensors from %s (%d skipped: heads sized for other classes)", len(kept), path, len(skipped))
    return model


def _fpn(resnet, trainable_layers: int, out_channels: int):
    """torchvision's resnet FPN extractor with a chosen FPN width."""
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    layers = ["layer4", "layer3", "layer2", "layer1", "conv1"][:trainable_layers]
    if trainable_layers == 5:
        layers.append("bn1")
    for name, p in resnet.named_parameters():
        if not any(name.startswith(layer) for layer in layers):
            p.requires_grad_(False)
    c2 = resnet.inplanes // 8
    return BackboneWithFPN(
        resnet, {f"layer{k}": str(k - 1) for k in (1, 2, 3, 4)},
        [c2 * 2 ** (k - 1) for k in (1, 2, 3, 4)], out_channels, extra_blocks=LastLevelMaxPool(),
    )


def _tiny(backbone, num_classes: int, kw: dict):
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

    c = backbone.out_channels
    return MaskRCNN(
        backbone,
        num_classes=None,
        box_head=TwoMLPHead(c * 7 * 7, 256),
        box_predictor=FastRCNNPredictor(256, num_classes),
        mask_head=MaskRCNNHeads(c, (64, 64), 1),
        mask_predictor=MaskRCNNPredictor(64, 64, num_classes),
        **kw,
    )
