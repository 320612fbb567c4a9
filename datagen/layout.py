"""Names and small helpers of a dataset folder shared by generation, finalising and reading."""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

from funcbin.config import to_dict
from funcbin.datagen.config import MAX_FRAMES_PER_SCENE, DatasetConfig
from funcbin.datagen.integrity import damage, unfinished
from funcbin.io import dumps_json

log = logging.getLogger("funcbin.datagen.pipeline")

FORMAT = "funcbin-dataset/1"
SCENE_RECORDS = "annotations.json"
RUN_CONFIG = "config.json"  # written first: the resolved config a partial folder belongs to


def compact_json(obj) -> str:
    """Sorted keys, no whitespace: same object, same bytes, and json's C encoder (the
    indented canonical form goes through the pure-Python one, ~10x slower on COCO)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n"


def scene_dir_name(i: int) -> str:
    return f"{i:06d}"


def image_id(scene: int, frame: int) -> int:
    """COCO image id, fixed by (scene, frame) so shards and resumed runs agree."""
    return scene * MAX_FRAMES_PER_SCENE + frame + 1


def config_dict(cfg: DatasetConfig) -> dict:
    return json.loads(dumps_json(to_dict(cfg)))


def config_hash(cfg: DatasetConfig) -> str:
    return hashlib.sha256(dumps_json(config_dict(cfg)).encode()).hexdigest()


# -- one worker's state ----------------------------------------------------------------


def scene_folders(out_dir: Path) -> dict[int, Path]:
    """Scene id -> folder of every (finished or damaged) scene folder under ``out_dir``."""
    scenes = Path(out_dir) / "scenes"
    if not scenes.is_dir():
        return {}
    return {int(p.name): p for p in sorted(scenes.iterdir()) if p.is_dir() and p.name.isdigit()}


def complete_scenes(out_dir: Path, verify: bool = False) -> set[int]:
    """Ids of the finished scenes: whose folder has its checksum file, scene.json and records
    (nothing hashed: a folder is renamed into place whole), or with ``verify`` whose files
    all match their checksums (every file read). Each scene left out is logged."""
    done = set()
    for i, p in scene_folders(out_dir).items():
        why = damage(p) if verify else unfinished(p)
        if why is None:
            done.add(i)
        else:
            log.warning("%s: scene %d is damaged: %s", out_dir, i, why)
    return done
