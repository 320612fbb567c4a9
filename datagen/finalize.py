"""A dataset's splits and its assembly from scene folders: ``finalize`` writes dataset.json and
the COCO files from the folders alone, ``merge`` joins shard folders (same bytes as a straight run)."""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections import Counter
from pathlib import Path

import numpy as np

from funcbin import __version__
from funcbin.datagen.config import (
    SPLIT_NAMES,
    DatasetConfig,
    load_checked_part,
    part_file_label,
    resolve_part_path,
)
from funcbin.datagen.integrity import damage
from funcbin.datagen.layout import (
    FORMAT,
    RUN_CONFIG,
    SCENE_RECORDS,
    compact_json,
    config_dict,
    scene_dir_name,
    scene_folders,
)
from funcbin.errors import UserError
from funcbin.io import write_json, write_text

log = logging.getLogger(__name__)


SPLIT_ORDER = SPLIT_NAMES


def split_order(names) -> list[str]:
    """train, val, test first, then any other split (``extra_splits``) alphabetically: the order
    never depends on how the config's mapping was written or read back (config.json's keys are
    sorted)."""
    return sorted(names, key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s))


def split_of(cfg: DatasetConfig) -> dict[str, list[int]]:
    """Scenes per split: contiguous blocks in :func:`split_order` (scenes are i.i.d. draws)."""
    n = cfg.scenes
    names = split_order(cfg.splits)
    bounds = np.rint(np.cumsum([cfg.splits[s] for s in names]) * n).astype(int)
    out, start = {}, 0
    for s, end in zip(names, bounds, strict=True):
        out[s] = list(range(start, int(end)))
        start = int(end)
    return out


def finalize(out_dir: str | Path, cfg: DatasetConfig) -> Path:
    """Assemble the COCO files per split and dataset.json from the scene folders."""
    from funcbin.datagen import coco
    from funcbin.labels import taxonomy

    out_dir = Path(out_dir)
    families = sorted({load_checked_part(p).family for p in cfg.parts})
    if len(families) != 1:
        log.warning("parts of several families (%s): function categories are the first's", families)
    categories = taxonomy.categories(families[0])
    object_categories = taxonomy.object_categories(families)
    splits = split_of(cfg)
    counts = {"scenes": cfg.scenes, "frames": 0, "images": {}, "function_annotations": {},
              "object_annotations": {}, "redraws": Counter(), "pick_stops": Counter(), "attempts": 0}
    for split, ids in splits.items():
        images, fns, objs = [], [], []
        for i in ids:
            rec = json.loads((out_dir / "scenes" / scene_dir_name(i) / SCENE_RECORDS).read_text(encoding="utf-8"))
            images += rec["images"]
            fns += rec["functions"]
            objs += rec["objects"]
            counts["redraws"].update(rec["redraws"])
            counts["pick_stops"].update(rec["pick_stops"])
            counts["attempts"] += rec["attempts"]
        counts["frames"] += len(images)
        counts["images"][split] = len(images)
        counts["function_annotations"][split] = len(fns)
        counts["object_annotations"][split] = len(objs)
        write_text(out_dir / "annotations" / f"functions_{split}.json",
                   compact_json(coco.build(images, fns, categories)))
        write_text(out_dir / "annotations" / f"objects_{split}.json",
                   compact_json(coco.build(images, objs, object_categories)))
    counts["redraws"] = dict(sorted(counts["redraws"].items()))
    counts["pick_stops"] = dict(sorted(counts["pick_stops"].items()))
    from funcbin.datagen.scene import bin_boxes

    boxes = bin_boxes(cfg.bin.inner_size_m, cfg.bin.wall_height_m, cfg.bin.wall_thickness_m,
                      cfg.bin.floor_thickness_m)
    parts = {}
    for name in cfg.parts:
        part = load_checked_part(name)
        parts[part.name] = part_file_label(resolve_part_path(name))
    manifest = {
        "format": FORMAT, "version": __version__, "config": config_dict(cfg), "seed": cfg.seed,
        "parts": parts,
        "bin": {"inner_size_m": list(cfg.bin.inner_size_m), "wall_height_m": cfg.bin.wall_height_m,
                "wall_thickness_m": cfg.bin.wall_thickness_m, "floor_thickness_m": cfg.bin.floor_thickness_m,
                "boxes": [{"centre": c.tolist(), "half_extents": h.tolist()} for c, h in boxes]},
        "camera": {"K": cfg.camera.K().tolist(), "width": cfg.camera.width, "height": cfg.camera.height},
        "family": families[0], "categories": categories, "object_categories": object_categories,
        **({"family_defs": defs} if (defs := taxonomy.family_defs(families)) else {}),
        "splits": splits, "counts": counts,
        "encoding": {"name": "depth_u8", "p_min_m": cfg.encoding.p_min_m, "p_max_m": cfg.encoding.p_max_m},
    }
    for line in sparse_categories(out_dir, cfg, categories, counts["frames"]):
        log.warning("%s", line)
    return write_json(out_dir / "dataset.json", manifest)


def sparse_categories(out_dir: Path, cfg: DatasetConfig, categories: list[dict], frames: int) -> list[str]:
    """One line per category of the family with fewer annotations than 2 % of the frames
    (at least 1), with the reason when its regions were seen but under ``min_visible_px``."""
    from funcbin.datagen.io import load_scene

    made, small, most = Counter(), Counter(), Counter()
    for i in range(cfg.scenes):
        for fr in load_scene(out_dir, i)["frames"]:
            for part in fr["parts"]:
                for r in list(part.get("regions", [])) + list(part.get("holes", [])):
                    px, c = int(r["visible_px"]), int(r["category_id"])
                    if px >= max(cfg.min_visible_px, 1):
                        made[c] += 1
                    elif px > 0:
                        small[c] += 1
                        most[c] = max(most[c], px)
    out = []
    for c in categories:
        n = made[c["id"]]
        if n >= max(1, 0.02 * frames):
            continue
        why = (f"; it was seen {small[c['id']]} more times under min_visible_px = {cfg.min_visible_px} (at most "
               f"{most[c['id']]} px): lower min_visible_px, or give the camera more pixels or bring it closer"
               if small[c["id"]] else "; no part showed it: check the part's labels (funcbin parts check)")
        out.append(f"{out_dir}: category {c['name']!r} has {n} annotations in {frames} frames{why}")
    return out


def merge(out_dir: str | Path, shard_dirs: list[str | Path]) -> Path:
    """Join shard folders of one config into ``out_dir`` and finalize it."""
    from funcbin.config import from_dict

    out_dir = Path(out_dir)
    cfgs = []
    for d in shard_dirs:
        p = Path(d) / RUN_CONFIG
        if not p.is_file():
            raise UserError(f"{d}: not a funcbin dataset shard (no {RUN_CONFIG})")
        cfgs.append(json.loads(p.read_text(encoding="utf-8")))
    if any(c != cfgs[0] for c in cfgs[1:]):
        raise UserError(f"{shard_dirs[0]} and the other shards were made from different configs; "
                        "merge only shards of one config")
    cfg = from_dict(DatasetConfig, cfgs[0], source=str(Path(shard_dirs[0]) / RUN_CONFIG))
    have: dict[int, Path] = {}
    for d in shard_dirs:
        for i, p in scene_folders(Path(d)).items():
            why = damage(p)
            if why is not None:
                raise UserError(f"{p}: scene {i} is damaged: {why}; regenerate it with "
                                f"`funcbin dataset --resume` on that shard, then merge again")
            have.setdefault(i, p)
    missing = sorted(set(range(cfg.scenes)) - set(have))
    if missing:
        raise UserError(f"merge: scenes {missing[:5]}{' ...' if len(missing) > 5 else ''} are in none of "
                        f"the shards ({len(missing)} missing); finish those shards (--resume) first")
    if (out_dir / RUN_CONFIG).is_file():
        if json.loads((out_dir / RUN_CONFIG).read_text(encoding="utf-8")) != cfgs[0]:
            raise UserError(f"{out_dir}: holds a dataset of another config; choose a new OUT")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise UserError(f"{out_dir}: exists and is not a funcbin dataset folder; choose a new OUT")
    (out_dir / "scenes").mkdir(parents=True, exist_ok=True)
    write_json(out_dir / RUN_CONFIG, cfgs[0])
    for i in range(cfg.scenes):
        dst = out_dir / "scenes" / scene_dir_name(i)
        src = have[i]
        if src.resolve() == dst.resolve() or (dst.exists() and damage(dst) is None):
            continue
        if dst.exists():
            shutil.rmtree(dst)
        tmp = out_dir / "scenes" / f".tmp-{scene_dir_name(i)}-{os.getpid()}"
        shutil.copytree(src, tmp)
        os.rename(tmp, dst)
    return finalize(out_dir, cfg)
