"""Per-scene checksums: a scene folder is whole only if every file it lists hashes right.

``write_scene`` writes ``files.sha256`` last (``sha256sum`` format: ``<hex>  <name>``,
one line a file, names sorted), so ``sha256sum -c files.sha256`` checks a scene by hand
too. ``merge``, ``audit``, ``export`` and ``--resume --verify`` call :func:`damage` and name
what is wrong; a plain ``--resume`` trusts a finished scene by its record
(:func:`unfinished`, nothing hashed), so a shard's start-up does not read the whole
dataset; every reader of a dataset calls :func:`check_scene` (through ``datagen.io``) once a
scene a process, so a file edited after generation is refused, not trained on.
"""

from __future__ import annotations

import hashlib
import logging
import os
from functools import lru_cache
from pathlib import Path

from funcbin.errors import UserError

log = logging.getLogger(__name__)

CHECKSUMS = "files.sha256"
MAPS = ("depth", "instance", "function", "region", "hole")  # fNN.<map>.png of every frame
_PNG = b"\x89PNG\r\n\x1a\n"


def checksum_text(files: dict[str, bytes]) -> str:
    """``files``: name -> bytes of every file of a scene -> the ``files.sha256`` text."""
    return "".join(f"{hashlib.sha256(data).hexdigest()}  {name}\n" for name, data in sorted(files.items()))


def damage(scene_dir: Path) -> str | None:
    """None if ``scene_dir`` is whole, else why not (one phrase naming the file): every file
    ``files.sha256`` lists hashes right, scene.json parses and each frame's PNGs have the
    size of its camera (so a checksum file rewritten to match an edit is caught too)."""
    return _checksum_damage(Path(scene_dir)) or _content_damage(Path(scene_dir))


# what every finished scene has (annotations.json: layout.SCENE_RECORDS, not imported: a cycle)
FINISHED = (CHECKSUMS, "scene.json", "annotations.json")


def unfinished(scene_dir: Path) -> str | None:
    """None if ``scene_dir`` holds the files a finished scene always has (``write_scene``
    writes them under a temporary name and renames the folder last), else which is missing.
    Nothing is read or hashed: an edit after the scene was written is :func:`damage`'s."""
    if not (Path(scene_dir) / CHECKSUMS).is_file():
        return f"no {CHECKSUMS} (unfinished, or written before checksums)"
    for name in FINISHED[1:]:
        if not (Path(scene_dir) / name).is_file():
            return f"{name} is missing"
    return None


def _checksum_damage(scene_dir: Path) -> str | None:
    sums = scene_dir / CHECKSUMS
    if not sums.is_file():
        return f"no {CHECKSUMS} (unfinished, or written before checksums)"
    listed = set()
    for line in sums.read_text(encoding="utf-8", errors="replace").splitlines():
        digest, _, name = line.partition("  ")
        if not name or "/" in name or len(digest) != 64:
            return f"{CHECKSUMS} is damaged"
        listed.add(name)
        f = scene_dir / name
        if not f.is_file():
            return f"{name} is missing"
        if hashlib.sha256(f.read_bytes()).hexdigest() != digest:
            return f"{name} does not match its checksum (truncated or changed)"
    if "scene.json" not in listed:
        return f"{CHECKSUMS} does not list scene.json"
    return None


def png_size(path: Path) -> tuple[int, int] | None:
    """(height, width) from a PNG's header (24 bytes read, nothing decoded), None if not a PNG."""
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or not head.startswith(_PNG) or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def _content_damage(scene_dir: Path) -> str | None:
    from funcbin.datagen.io import json_cached  # the parse load_scene then reuses

    p = scene_dir / "scene.json"
    try:
        frames = json_cached(str(p), p.stat().st_mtime_ns)["frames"]
        if not isinstance(frames, list):
            raise TypeError
    except (OSError, ValueError, KeyError, TypeError):
        return "scene.json is not readable JSON with a frames list"
    for k, fr in enumerate(frames):
        cam = fr.get("camera", {}) if isinstance(fr, dict) else {}
        want = (cam.get("height"), cam.get("width"))
        for key in MAPS:
            name = f"f{k:02d}.{key}.png"
            if not (scene_dir / name).is_file():
                return f"{name} is missing"
            got = png_size(scene_dir / name)
            if got is None:
                return f"{name} is not a PNG"
            if None not in want and got != want:
                return (f"{name} is {got[0]}x{got[1]} but its camera is {want[0]}x{want[1]} "
                        "(scene.json)")
    return None


def _signature(scene_dir: Path) -> bytes:
    """A digest of (name, size, mtime) of every file of a folder: changes whenever one is
    written (a digest, not the tuple: the cache below holds one per scene, 30x smaller)."""
    with os.scandir(scene_dir) as it:
        stats = [(e.name, e.stat()) for e in it if e.is_file()]
    key = repr(sorted((name, s.st_size, s.st_mtime_ns) for name, s in stats))
    return hashlib.blake2b(key.encode(), digest_size=16).digest()


@lru_cache(maxsize=8192)
def _checked(scene_dir: str, signature: bytes) -> str | None:
    return damage(Path(scene_dir))


def cached_damage(scene_dir: Path) -> str | None:
    """:func:`damage`, hashed once a process while the folder's files stay as they are."""
    return _checked(str(scene_dir), _signature(scene_dir))


def damaged_error(scene_dir: Path, why: str) -> UserError:
    return UserError(f"{scene_dir}: scene damaged: {why}; regenerate it with "
                     "`funcbin dataset --config C --out D --resume --verify`")


def missing_error(root: Path, scene: int) -> UserError:
    return UserError(f"{root / 'scenes' / f'{scene:06d}'}: scene {scene} (in "
                     f"{root / 'dataset.json'}'s splits) is missing; regenerate it with "
                     "`funcbin dataset --config C --out D --resume`")


_unchecked: set[str] = set()


def check_scene(scene_dir: str | Path) -> None:
    """Refuse a damaged scene folder of a dataset: a UserError naming the folder and the file.

    The files are hashed once a process for a folder whose files keep their sizes and
    modification times (a later edit is checked again). A scene of a ``funcbin dataset``
    folder (it has config.json) without ``files.sha256`` is damaged, as merge and --resume
    say; in a folder written by hand it cannot be checked: one warning a dataset says so.
    """
    d = Path(scene_dir)
    if not d.is_dir():
        raise UserError(f"{d}: scene folder missing; regenerate it with "
                        "`funcbin dataset --config C --out D --resume`")
    if not (d / CHECKSUMS).is_file():
        root = str(d.parent.parent)
        if (d.parent.parent / "config.json").is_file():
            raise damaged_error(d, damage(d))
        if root not in _unchecked:
            _unchecked.add(root)
            log.warning("%s: scene folders without %s (%s first): their files are read unchecked",
                        root, CHECKSUMS, d.name)
        return
    why = cached_damage(d)
    if why is not None:
        raise damaged_error(d, why)


def problems(root: Path, man: dict | None, n_scenes: int = 0) -> dict:
    """What is wrong with a dataset folder, for ``audit`` to report and ``export`` to refuse.

    ``damaged``: scene id -> :func:`damage` of every scene folder; ``missing``: the scenes
    ``man``'s splits list (without a manifest: ``range(n_scenes)``) that have no folder;
    ``coco``: annotation file -> why, for each split's functions and objects file that is
    missing, unreadable (``datagen.io.read_coco``) or not of the split's scenes.
    """
    from funcbin.datagen.finalize import split_order
    from funcbin.datagen.layout import scene_folders

    root = Path(root)
    folders = scene_folders(root)
    damaged = {i: why for i, p in folders.items() if (why := cached_damage(p)) is not None}
    splits = (man or {}).get("splits") or {}
    want = {int(i) for v in splits.values() for i in v} if splits else set(range(n_scenes))
    coco = {}
    for split in split_order(splits):
        for task in ("functions", "objects"):
            p = root / "annotations" / f"{task}_{split}.json"
            why = _coco_problem(p, split, {int(i) for i in splits[split]})
            if why is not None:
                coco[str(p)] = why
    return {"damaged": damaged, "missing": sorted(want - set(folders)), "coco": coco}


def _coco_problem(path: Path, split: str, scenes: set[int]) -> str | None:
    from funcbin.datagen.io import read_coco

    if not path.is_file():
        return f"missing (split {split!r} of dataset.json); regenerate the dataset"
    try:
        data = read_coco(path, check_scenes=False)
    except UserError as e:
        return str(e).removeprefix(f"{path}: ")
    names = {Path(str(im["file_name"])).parent.name for im in data["images"]}
    got = {int(n) if n.isdigit() else -1 for n in names}
    if got != scenes:
        return (f"its images are of scenes {sorted(got)[:8]}, split {split!r} of dataset.json "
                f"lists {sorted(scenes)[:8]}; regenerate the dataset")
    return None


def require_whole(root: Path, man: dict) -> None:
    """A UserError naming the first thing :func:`problems` finds, else nothing."""
    root = Path(root)
    found = problems(root, man)
    if found["damaged"]:
        i, why = next(iter(found["damaged"].items()))
        raise damaged_error(root / "scenes" / f"{i:06d}", why)
    if found["missing"]:
        raise missing_error(root, found["missing"][0])
    if found["coco"]:
        path, why = next(iter(found["coco"].items()))
        raise UserError(f"{path}: {why}")
