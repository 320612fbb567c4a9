"""Rebuild the trained network from a checkpoint as a raw-depth ``DepthMaskRCNN``.

This is the one place infer/ touches training code (``train.model.build_model``);
the exported TorchScript file needs none of it.
"""

from __future__ import annotations

from pathlib import Path

from funcbin.errors import UserError
from funcbin.infer.files import FORMAT


def meta_of(ckpt: dict, path: str | Path) -> dict:
    """The self-description a bundle carries: family, categories (labels/), input, sizes."""
    from funcbin.labels import taxonomy

    family = str(ckpt["family"])
    taxonomy.register_family_defs(ckpt.get("family_defs"), str(path))
    task = ckpt.get("task", "functions")
    if task in ("functions", "joint"):
        if family not in taxonomy.FAMILIES:
            raise UserError(f"{path}: family {family!r} is not in labels.taxonomy; known: {', '.join(taxonomy.FAMILIES)}")
        cats = taxonomy.categories(family) if task == "functions" else taxonomy.joint_categories(family)
    elif task == "objects":  # whole-part model: family "connecting_rod" or "connecting_rod+bolt"
        names = family.split("+")
        unknown = [n for n in names if n not in taxonomy.FAMILIES]
        if unknown:
            raise UserError(f"{path}: object families {unknown} are not in labels.taxonomy; known: {', '.join(taxonomy.FAMILIES)}")
        cats = taxonomy.object_categories(names)
    else:
        raise UserError(f"{path}: task {task!r} is none of 'functions', 'objects', 'joint'")
    saved = ckpt.get("categories")
    if saved and [(c.get("id"), c.get("name")) for c in saved] != [(c["id"], c["name"]) for c in cats]:
        raise UserError(
            f"{path}: its categories {[c.get('name') for c in saved]} differ from labels.taxonomy's for "
            f"{family} {[c['name'] for c in cats]}; retrain with the current taxonomy"
        )
    inp = ckpt["input"]
    mc = dict(ckpt["model_config"])
    return {
        "format": FORMAT,
        "family": family,
        "task": task,
        "categories": cats,
        "num_classes": len(cats) + 1,
        "input": {
            "encoding": inp["encoding"],
            "p_min_m": float(inp["p_min_m"]),
            "p_max_m": float(inp["p_max_m"]),
            "channels": inp.get("channels", "depth3"),
            "accepts": "(H, W) float32 metres or (H, W) uint16 millimetres; 0 = no measurement",
        },
        "image_size": {"min_size": mc.get("min_size"), "max_size": mc.get("max_size")},
        # mask probability at or above which a pixel is the detection's (train.model.ModelConfig)
        "mask_threshold": float(mc.get("mask_threshold", 0.5)),
        "model_config": mc,
        **({"family_defs": ckpt["family_defs"]} if ckpt.get("family_defs") else {}),
    }


def eager_from_checkpoint(ckpt: dict, path: str | Path):
    """(DepthMaskRCNN in eval mode on CPU, meta dict) from a checkpoint read by ``read_checkpoint``."""
    from funcbin.config import from_dict
    from funcbin.infer.module import DepthMaskRCNN
    from funcbin.io import dumps_json
    from funcbin.train.model import ModelConfig, build_model

    meta = meta_of(ckpt, path)
    cfg = from_dict(ModelConfig, dict(ckpt["model_config"]), source=f"{path}: model_config")
    cfg.pretrained = "none"  # the checkpoint carries every weight
    model = build_model(cfg, meta["num_classes"])
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except (RuntimeError, TypeError, AttributeError) as e:
        first = str(e).strip().splitlines()[0][:160]
        raise UserError(f"{path}: weights do not fit its model_config ({first}); the checkpoint is damaged or mixed up") from None
    module = DepthMaskRCNN(
        model, meta["input"]["p_min_m"], meta["input"]["p_max_m"], meta["input"]["channels"], dumps_json(meta)
    )
    return module.eval(), meta
