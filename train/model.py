"""Mask R-CNN construction for function recognition (torchvision).

``build_model`` is the one constructor training, export and evaluation share, so a
checkpoint's ``model_config`` rebuilds the exact network that wrote it.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

from funcbin.errors import UserError

log = logging.getLogger(__name__)

NORMS = ("frozen_bn", "bn", "gn")
ARCHS = ("maskrcnn_resnet50_fpn_v2", "maskrcnn_resnet50_fpn", "resnet18_fpn", "resnet18_fpn_lite", "resnet18_fpn_tiny")


class WeightsNotFound(UserError, FileNotFoundError):
    """Pretrained weights were asked for and cannot be found locally (no silent fallback)."""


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
    # test time: RPN proposals kept per FPN level before NMS and per image after it
    # (torchvision: 1000 each); the box head runs on every one of them
    rpn_proposals_test: int = 1000
    rpn_batch_size_per_image: int = 256
    box_batch_size_per_image: int = 512
    # resnet18 backbones: "gn" GroupNorm(32) (batch-size independent, learns from scratch,
    # the same under DDP), "bn" BatchNorm2d, "frozen_bn" (an identity unless pretrained)
    norm: str = "gn"
    # resnet18 archs: "gn" adds GroupNorm(32) to the FPN and the mask head convs, as
    # training detectors from scratch wants (torchvision's v2 heads carry their own norms)
    head_norm: str = "none"
    # false: training images reach the network at their own size (e.g. data.aug.crop
    # windows at the frame's resolution); evaluation still resizes to min_size/max_size
    resize_train: bool = True
    # RPN anchor side per FPN level (px at the network's input size); torchvision's
    # default (32 .. 512) misses the small holes and rings of a downscaled bin image
    anchor_sizes: list[int] = field(default_factory=lambda: [32, 64, 128, 256, 512])
    # side of the RoIAlign grid the mask head sees (torchvision: 14; its masks are twice
    # that). A big-end ring is ~1.5 bins wide on a 14-grid; 21 gives the head ~2.2
    mask_roi_size: int = 14
    # resnet18 archs: channels of each mask head conv; empty = the arch's own (lite: 128, 128)
    mask_head_layers: list[int] = field(default_factory=list)
    # resnet18 archs: dilation of the mask head convs. A whole part lying across its box
    # needs the head to see the box end to end: 4 convs at dilation 2 span 17 bins of a
    # 14-grid, 2 at dilation 1 only 5 (docs/experiments/2026-12-17-mask-head.md)
    mask_head_dilation: int = 1
    # test time: a pixel belongs to a detection where its mask probability is at least this
    # (MMDetection's mask_thr_binary); evaluation, export and the estimator read it from here
    mask_threshold: float = 0.5

    def __post_init__(self) -> None:
        if self.norm not in NORMS:
            raise ValueError(f"model.norm: unknown {self.norm!r}; choose one of {', '.join(NORMS)}")
        if self.head_norm not in ("none", "gn"):
            raise ValueError(f"model.head_norm: unknown {self.head_norm!r}; choose none or gn")
        if self.head_norm != "none" and self.arch.startswith("maskrcnn_resnet50"):
            raise ValueError(f"model.head_norm: only for the resnet18 archs; {self.arch} keeps torchvision's heads")
        if self.arch not in ARCHS:
            raise ValueError(f"model.arch: unknown {self.arch!r}; choose one of {', '.join(ARCHS)}")
        if not 0 <= self.trainable_backbone_layers <= 5:
            raise ValueError("model.trainable_backbone_layers: must be 0..5")
        if len(self.anchor_sizes) != 5 or any(a <= 0 for a in self.anchor_sizes):
            raise ValueError("model.anchor_sizes: give 5 positive sizes, one per FPN level (P2..P6)")
        if not 7 <= self.mask_roi_size <= 56:
            raise ValueError("model.mask_roi_size: give a grid side between 7 and 56 (torchvision's is 14)")
        if not 32 <= self.min_size <= self.max_size:
            raise ValueError(f"model.min_size/max_size: need 32 <= min_size <= max_size (got {self.min_size}, "
                             f"{self.max_size}); the frame's short side and long side in px, e.g. 480, 640")
        if self.rpn_proposals_test < self.box_detections_per_img:
            raise ValueError("model.rpn_proposals_test: must be >= box_detections_per_img")
        if self.box_detections_per_img < 1:
            raise ValueError("model.box_detections_per_img: must be >= 1")
        if not 0.0 < self.mask_threshold < 1.0:
            raise ValueError("model.mask_threshold: give a mask probability between 0 and 1 (0.5 is usual)")
        if not 1 <= self.mask_head_dilation <= 4:
            raise ValueError("model.mask_head_dilation: give 1 to 4 (torchvision's is 1)")
        if self.mask_head_dilation != 1 and self.arch.startswith("maskrcnn_resnet50"):
            raise ValueError(f"model.mask_head_dilation: only for the resnet18 archs; {self.arch} keeps torchvision's heads")
        if self.mask_head_layers and (self.arch.startswith("maskrcnn_resnet50") or min(self.mask_head_layers) <= 0):
            raise ValueError("model.mask_head_layers: positive channel counts, for the resnet18 archs only")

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
    from torchvision.models.detection import (
        maskrcnn_resnet50_fpn,
        maskrcnn_resnet50_fpn_v2,
    )

    kw = dict(
        min_size=cfg.min_size,
        max_size=cfg.max_size,
        box_detections_per_img=cfg.box_detections_per_img,
        rpn_pre_nms_top_n_test=cfg.rpn_proposals_test,
        rpn_post_nms_top_n_test=cfg.rpn_proposals_test,
        rpn_batch_size_per_image=cfg.rpn_batch_size_per_image,
        box_batch_size_per_image=cfg.box_batch_size_per_image,
        # depth encoded in [0, 1] in every channel: no ImageNet normalisation
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.25, 0.25, 0.25],
        _skip_resize=not cfg.resize_train,
    )
    resnet50 = {"maskrcnn_resnet50_fpn_v2": maskrcnn_resnet50_fpn_v2, "maskrcnn_resnet50_fpn": maskrcnn_resnet50_fpn}
    if cfg.arch in resnet50:
        model = resnet50[cfg.arch](weights=None, weights_backbone=None, num_classes=num_classes,
                                   trainable_backbone_layers=cfg.trainable_backbone_layers, **kw)
    else:
        model = _resnet18_model(cfg, num_classes, kw)

    if list(cfg.anchor_sizes) != [32, 64, 128, 256, 512]:
        from torchvision.models.detection.anchor_utils import AnchorGenerator

        # same 3 aspect ratios a location, so the RPN head's shapes do not change
        model.rpn.anchor_generator = AnchorGenerator(
            tuple((int(a),) for a in cfg.anchor_sizes), ((0.5, 1.0, 2.0),) * 5
        )

    if cfg.mask_roi_size != 14:
        from torchvision.ops import MultiScaleRoIAlign

        model.roi_heads.mask_roi_pool = MultiScaleRoIAlign(["0", "1", "2", "3"], cfg.mask_roi_size, 2)

    path = _resolve_pretrained(cfg.pretrained, cfg.arch)
    if path is not None:
        _load_pretrained(model, path, cfg.arch)
    return model


def _resnet18_model(cfg: ModelConfig, num_classes: int, kw: dict):
    """The resnet18 archs: FPN width and head sizes per arch, GroupNorm where asked."""
    import torch
    from torchvision.models import resnet18
    from torchvision.ops import misc as misc_nn_ops

    def gn(c):
        return torch.nn.GroupNorm(32, c)

    norm_layer = {"frozen_bn": misc_nn_ops.FrozenBatchNorm2d, "bn": torch.nn.BatchNorm2d, "gn": gn}[cfg.norm]
    backbone = resnet18(weights=None, norm_layer=norm_layer)
    head_norm = gn if cfg.head_norm == "gn" else None
    own = tuple(int(c) for c in cfg.mask_head_layers)  # empty: the arch's own mask head
    # fpn_tiny: CPU tests, fewer FPN channels and smaller heads. fpn_lite: CPU training;
    # the 4 x 256-channel mask head on every positive RoI is most of a resnet18_fpn step
    # on CPU, a 128-channel FPN and 2 x 128 mask convs cut it ~10x
    fpn, box_rep, mask = {"resnet18_fpn_tiny": (64, 256, (64, 64)), "resnet18_fpn_lite": (128, 512, (128, 128)),
                          "resnet18_fpn": (256, 1024, (256,) * 4)}[cfg.arch]
    return _small(_fpn(backbone, cfg.trainable_backbone_layers, fpn, head_norm), num_classes, kw, box_rep,
                  own or mask, head_norm, cfg.mask_head_dilation)


def _load_pretrained(model, path: Path, arch: str) -> None:
    """The tensors of a local state dict that fit ``model`` (a plain resnet one: its trunk)."""
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle/zip errors of a file that is no state dict
        raise UserError(f"model.pretrained: {path} is not a torch state dict ({type(e).__name__}); "
                        "give a .pth/.pt file saved with torch.save(model.state_dict())") from None
    state = state.get("model", state) if isinstance(state, dict) else state
    if not isinstance(state, dict):
        raise UserError(f"model.pretrained: {path} holds no state dict")
    own = model.state_dict()
    if not any(k in own for k in state) and any(f"backbone.body.{k}" in own for k in state):
        # a plain classification backbone (torchvision resnet state dict): its trunk
        state = {f"backbone.body.{k}": v for k, v in state.items()}
    kept = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if not kept:
        raise UserError(f"model.pretrained: no tensor of {path} fits arch {arch!r}; "
                        "give weights of the same architecture or set pretrained: none")
    skipped = sorted(k for k in state if k not in kept)
    model.load_state_dict(kept, strict=False)
    log.info("loaded %d tensors from %s (%d skipped: heads sized for other classes)", len(kept), path, len(skipped))


def _fpn(resnet, trainable_layers: int, out_channels: int, norm_layer=None):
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
        norm_layer=norm_layer,
    )


def _small(backbone, num_classes: int, kw: dict, box_rep: int, mask_layers: tuple, norm_layer=None,
           dilation: int = 1):
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor

    c = backbone.out_channels
    return MaskRCNN(
        backbone,
        num_classes=None,
        box_head=TwoMLPHead(c * 7 * 7, box_rep),
        box_predictor=FastRCNNPredictor(box_rep, num_classes),
        mask_head=MaskRCNNHeads(c, mask_layers, dilation, norm_layer=norm_layer),
        mask_predictor=MaskRCNNPredictor(mask_layers[-1], mask_layers[-1], num_classes),
        **kw,
    )
