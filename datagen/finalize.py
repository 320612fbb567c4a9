"""A dataset's splits and its assembly from scene folders: ``finalize`` writes dataset.json and
the COCO files from the folders alone, ``merge`` joins shard folders (same bytes as a straight run)."""

from __future__ import annotations

import contextlib
import errno
import functools
import json
import logging
import os
import shutil
import tempfile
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
from funcbin.io import atomic_write, write_json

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
    """Assemble the COCO files per split and dataset.json from the scene folders.

    Every scene is read and checked against its checksums first (``sparse_categories``
    through ``io.load_scene``: nothing is written from a damaged one); each split's COCO
    files are then streamed scene by scene, so memory does not grow with the frames.
    """
    from funcbin.labels import taxonomy

    out_dir = Path(out_dir)
    families = sorted({load_checked_part(p).family for p in cfg.parts})
    if len(families) != 1:
        log.warning("parts of several families (%s): function categories are the first's", families)
    categories = taxonomy.categories(families[0])
    object_categories = taxonomy.object_categories(families)
    splits = split_of(cfg)
    sparse = sparse_categories(out_dir, cfg, categories)
    counts = {"scenes": cfg.scenes, "frames": 0, "images": {}, "function_annotations": {},
              "object_annotations": {}, "redraws": Counter(), "pick_stops": Counter(), "attempts": 0}
    for split, ids in splits.items():
        n = write_split(out_dir, split, ids, {"functions": categories, "objects": object_categories},
                        counts)
        counts["frames"] += n["images"]
        counts["images"][split] = n["images"]
        counts["function_annotations"][split] = n["functions"]
        counts["object_annotations"][split] = n["objects"]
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
    for line in sparse:
        log.warning("%s", line)
    return write_json(out_dir / "dataset.json", manifest)


def write_split(out_dir: Path, split: str, ids: list[int], categories: dict[str, list[dict]],
                counts: dict) -> Counter:
    """Write ``annotations/{task}_{split}.json`` for each task of ``categories`` (functions,
    objects) from scenes ``ids``' records, one scene in memory at a time; add the scenes'
    redraws, pick stops and attempts to ``counts``. Returns images and annotations written.

    The bytes are ``compact_json(coco.build(all images, all annotations, categories))``'s:
    each scene's records go through ``coco.build`` (checked, images sorted, annotations
    numbered), are renumbered after the scenes before and appended to temporary files,
    which are joined under the keys' sorted order at the end.
    """
    from funcbin.datagen import coco

    ann_dir = out_dir / "annotations"
    ann_dir.mkdir(parents=True, exist_ok=True)
    n: Counter = Counter()
    last_image = 0
    with contextlib.ExitStack() as stack:
        spool = {k: stack.enter_context(tempfile.TemporaryFile(dir=ann_dir))
                 for k in ("images", *categories)}
        for i in ids:
            path = out_dir / "scenes" / scene_dir_name(i) / SCENE_RECORDS
            rec = json.loads(path.read_text(encoding="utf-8"))
            for task in categories:
                built = coco.build(rec["images"], rec[task], [])
                for a in built["annotations"]:  # build's own copies, numbered from 1
                    a["id"] += n[task]
                _append(spool[task], built["annotations"], n[task])
                n[task] += len(built["annotations"])
            ims = built["images"]
            if ims and int(ims[0]["id"]) <= last_image:  # build sorts a split's images by id
                raise ValueError(f"{path}: image id {ims[0]['id']} is not after the previous "
                                 f"scene's ({last_image}); scene ids must ascend in a split")
            _append(spool["images"], ims, n["images"])
            n["images"] += len(ims)
            last_image = int(ims[-1]["id"]) if ims else last_image
            counts["redraws"].update(rec["redraws"])
            counts["pick_stops"].update(rec["pick_stops"])
            counts["attempts"] += rec["attempts"]
        for task, cats in categories.items():
            fill = {"images": spool["images"], "annotations": spool[task]}
            atomic_write(ann_dir / f"{task}_{split}.json",
                         functools.partial(_join, shell=coco.build([], [], cats), fill=fill))
    return n


def _append(f, items: list, before: int) -> None:
    """Append ``items`` to the body of a JSON array (no brackets) in ``f`` that holds ``before``."""
    if items:
        body = compact_json(items)[1:-2]  # "[a,b]\n" -> "a,b"
        f.write((("," if before else "") + body).encode("utf-8"))


def _join(path: Path, shell: dict, fill: dict) -> None:
    """Write ``compact_json(shell)``'s bytes to ``path``, each key of ``fill`` (an empty list in
    ``shell``) holding the array body in ``fill[key]``, a file."""
    with open(path, "wb") as out:
        for k, key in enumerate(sorted(shell)):
            out.write(("," if k else "{").encode() + json.dumps(key).encode() + b":")
            if key not in fill:
                out.write(compact_json(shell[key]).rstrip("\n").encode("utf-8"))
                continue
            if shell[key] != []:
                raise ValueError(f"{key}: only an empty list can be filled from a file")
            fill[key].seek(0)
            out.write(b"[")
            shutil.copyfileobj(fill[key], out)
            out.write(b"]")
        out.write(b"}\n")


def sparse_categories(out_dir: Path, cfg: DatasetConfig, categories: list[dict],
                      frames: int | None = None) -> list[str]:
    """One line per category of the family with fewer annotations than 2 % of the frames
    (``frames``, else those of the scenes' scene.json; at least 1), with the reason when its
    regions were seen but under ``min_visible_px``. Every scene is checked
    (``io.load_scene``): a damaged one is a UserError."""
    from funcbin.datagen.io import load_scene

    made, small, most = Counter(), Counter(), Counter()
    seen = 0
    for i in range(cfg.scenes):
        scene_frames = load_scene(out_dir, i)["frames"]
        seen += len(scene_frames)
        for fr in scene_frames:
            for part in fr["parts"]:
                for r in list(part.get("regions", [])) + list(part.get("holes", [])):
                    px, c = int(r["visible_px"]), int(r["category_id"])
                    if px >= max(cfg.min_visible_px, 1):
                        made[c] += 1
                    elif px > 0:
                        small[c] += 1
                        most[c] = max(most[c], px)
    frames = seen if frames is None else frames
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


MERGE_MODES = ("copy", "link", "move")
# link(2) errors that mean "not here", not "something is wrong": copy the file instead
_NO_LINK = {errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP}


def merge(out_dir: str | Path, shard_dirs: list[str | Path], mode: str = "copy") -> Path:
    """Join shard folders of one config into ``out_dir`` and finalize it.

    Every shard scene is checked against its checksums first. ``mode``: ``copy`` each scene
    folder; ``link``: hard-link its files (no second copy of the bytes; a file that cannot
    be linked, e.g. on another filesystem, is copied, said once in the log); ``move``:
    rename the folders out of the shards (copied where the filesystems differ). Scenes
    already whole in ``out_dir`` count as there, so an interrupted merge runs again.
    """
    from funcbin.config import from_dict

    if mode not in MERGE_MODES:
        raise ValueError(f"merge mode {mode!r}: one of {MERGE_MODES}")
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
    if (out_dir / RUN_CONFIG).is_file():
        if json.loads((out_dir / RUN_CONFIG).read_text(encoding="utf-8")) != cfgs[0]:
            raise UserError(f"{out_dir}: holds a dataset of another config; choose a new OUT")
    elif out_dir.exists() and any(out_dir.iterdir()):
        raise UserError(f"{out_dir}: exists and is not a funcbin dataset folder; choose a new OUT")
    have = _shard_scenes(shard_dirs)
    for i, p in scene_folders(out_dir).items():
        if i not in have and damage(p) is None:
            have[i] = p
    missing = sorted(set(range(cfg.scenes)) - set(have))
    if missing:
        raise UserError(f"merge: scenes {missing[:5]}{' ...' if len(missing) > 5 else ''} are in none of "
                        f"the shards ({len(missing)} missing); finish those shards (--resume) first")
    (out_dir / "scenes").mkdir(parents=True, exist_ok=True)
    write_json(out_dir / RUN_CONFIG, cfgs[0])
    place = _Placer(mode, out_dir)
    for i in range(cfg.scenes):
        dst = out_dir / "scenes" / scene_dir_name(i)
        src = have[i]
        if src.resolve() == dst.resolve() or (dst.exists() and damage(dst) is None):
            continue
        if dst.exists():
            shutil.rmtree(dst)
        place(src, dst)
    return finalize(out_dir, cfg)


def _shard_scenes(shard_dirs: list[str | Path]) -> dict[int, Path]:
    """Scene id -> its folder in the first shard that has it; a UserError for a damaged one."""
    have: dict[int, Path] = {}
    for d in shard_dirs:
        for i, p in scene_folders(Path(d)).items():
            why = damage(p)
            if why is not None:
                raise UserError(f"{p}: scene {i} is damaged: {why}; regenerate it with "
                                f"`funcbin dataset --resume --verify` on that shard, then merge again")
            have.setdefault(i, p)
    return have


class _Placer:
    """Puts a scene folder at ``dst`` (absent) whole or not at all: a copy, links or the folder
    itself (``mode``), built under a temporary name beside ``dst`` and renamed."""

    def __init__(self, mode: str, out_dir: Path):
        self.mode, self.out_dir, self.fell_back = mode, out_dir, False

    def __call__(self, src: Path, dst: Path) -> None:
        if self.mode == "move":
            try:
                os.replace(src, dst)
                return
            except OSError as e:
                if e.errno != errno.EXDEV:
                    raise
                self._fall_back(src, e)
        tmp = dst.parent / f".tmp-{dst.name}-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        try:
            shutil.copytree(src, tmp, copy_function=self._link if self.mode == "link" else shutil.copy2)
            os.rename(tmp, dst)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _link(self, src: str, dst: str) -> str:
        try:
            os.link(src, dst)
            return dst
        except OSError as e:
            if e.errno not in _NO_LINK:
                raise
            self._fall_back(Path(src), e)
            return shutil.copy2(src, dst)

    def _fall_back(self, src: Path, e: OSError) -> None:
        if not self.fell_back:
            self.fell_back = True
            log.warning("merge --%s: cannot %s %s into %s (%s): copying it instead, and any other "
                        "that cannot be", self.mode, self.mode, src, self.out_dir,
                        os.strerror(e.errno))
