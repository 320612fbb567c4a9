"""Reading a dataset back: ``load_frame`` is what downstream stages use (CONTRACTS.md).

Every scene folder a reader opens (``load_scene``, and the scenes of a dataset's COCO file
through ``read_coco``) is checked against its ``files.sha256`` and its cameras' sizes first,
once a process (``integrity.check_scene``): a damaged or edited scene is a UserError."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

MAPS = ("instance", "function", "region", "hole")


@lru_cache(maxsize=64)
def json_cached(path: str, mtime_ns: int) -> dict:
    """A JSON file parsed once while its modification time stays (do not modify the result)."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def load_scene(dataset_dir: str | Path, scene: int) -> dict:
    """The scene.json of ``scene`` (cached; do not modify the returned dict), its folder
    checked against its checksums first (``integrity.check_scene``: once a process)."""
    from funcbin.datagen.integrity import check_scene

    p = Path(dataset_dir) / "scenes" / f"{int(scene):06d}" / "scene.json"
    if not p.is_file():
        raise UserError(f"{p}: no such scene in the dataset; list {Path(dataset_dir) / 'scenes'}")
    check_scene(p.parent)
    try:
        return json_cached(str(p), p.stat().st_mtime_ns)
    except json.JSONDecodeError as e:
        raise UserError(f"{p}: not valid JSON ({e.msg}); regenerate the scene") from None


def _png(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UserError(f"{path}: missing or not a PNG; regenerate the scene")
    return img


def load_frame(dataset_dir: str | Path, scene: int, frame: int) -> dict:
    """One frame of a dataset.

    Returns ``depth_m`` (H, W) float32 metres (0 = no measurement), ``instance`` uint16,
    ``function`` uint8, ``region`` uint8, ``hole`` uint16 arrays, ``K`` (3, 3),
    ``T_world_cam`` (4, 4) float64, ``frame`` (the frame's entry of scene.json) and
    ``scene`` (scene.json without the frames).
    """
    from funcbin.depth import read_depth_png

    sj = load_scene(dataset_dir, scene)
    frames = sj.get("frames", [])
    if not 0 <= int(frame) < len(frames):
        raise UserError(f"scene {scene}: no frame {frame}; it has frames 0..{len(frames) - 1}")
    fr = frames[int(frame)]
    base = Path(dataset_dir) / "scenes" / f"{int(scene):06d}"
    stem = f"f{int(frame):02d}"
    out = {"depth_m": read_depth_png(base / f"{stem}.depth.png", "regenerate the scene")}
    cam = fr["camera"]
    want = (cam.get("height"), cam.get("width"))
    for key in MAPS:
        out[key] = _png(base / f"{stem}.{key}.png")
    for key in ("depth_m", *MAPS):
        shape = out[key].shape[:2]
        if None not in want and shape != want:
            name = f"{stem}.{'depth' if key == 'depth_m' else key}.png"
            raise UserError(f"{base / name}: is {shape[0]}x{shape[1]} but its camera is {want[0]}x{want[1]} "
                            "(scene.json); the file was replaced or resized: regenerate the scene")
    out["K"] = np.asarray(fr["camera"]["K"], dtype=np.float64)
    out["T_world_cam"] = np.asarray(fr["camera"]["T_world_cam"], dtype=np.float64)
    out["frame"] = fr
    out["scene"] = {k: v for k, v in sj.items() if k != "frames"}
    return out


def resolve_part_file(label: str, dataset_dir: str | Path) -> Path | None:
    """A part file as scene.json / dataset.json name it (``labels/parts/rod_A.ply`` for a
    built-in, else the path as resolved when the dataset was made): the file, or None."""
    from funcbin import labels

    if not label:
        return None
    here = Path(labels.__file__).resolve().parent.parent
    for p in (Path(label), Path(dataset_dir) / label, here / label):
        if p.is_file():
            return p
    return None


def annotation_file(dataset_dir: str | Path, task: str, split: str) -> Path:
    """``DATASET/annotations/{task}_{split}.json`` (task: functions | objects), checked to
    exist: the one place its name is made. A UserError lists the splits there are."""
    root = Path(dataset_dir)
    if not root.is_dir():
        raise UserError(f"{root}: no such dataset folder")
    path = root / "annotations" / f"{task}_{split}.json"
    if not path.is_file():
        have = sorted(p.stem.removeprefix(f"{task}_") for p in (root / "annotations").glob(f"{task}_*.json"))
        raise UserError(f"{path}: no annotations for split {split!r}; this dataset has: {', '.join(have) or 'none'}")
    return path


def read_coco(path: str | Path, check_scenes: bool = True) -> dict:
    """A COCO annotation file, checked for the fields funcbin reads (funcbin.coco.check).

    A dataset's own file (``DATASET/annotations/*.json``) has the scene folders its images
    lie in checked against their checksums too (``integrity.check_scene``, once a process),
    unless ``check_scenes`` is False (audit, which reports damage instead of refusing it).
    """
    from funcbin import coco

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: not readable COCO JSON ({e}); regenerate the dataset") from None
    coco.check(data, path)
    if check_scenes:
        check_scenes_of(path, [im["file_name"] for im in data["images"]])
    return data


def check_scenes_of(path: str | Path, file_names) -> None:
    """``integrity.check_scene`` of each scene folder the images ``file_names`` of the COCO
    file ``path`` lie in, where that is a dataset's own (``DATASET/annotations/*.json``)."""
    if Path(path).parent.name != "annotations":
        return
    from funcbin.datagen.integrity import check_scene

    root = Path(path).parent.parent
    for d in sorted(r for r in _parents(file_names) if r.parent == Path("scenes")):
        check_scene(root / d)


def _parents(file_names) -> set[Path]:
    """``{Path(f).parent for f in file_names}``, one Path made a folder (a Path each of 50k
    names takes seconds): names ``head/tail`` with one ``head`` share their parent."""
    one: dict[str, str] = {}
    out = set()
    for f in map(str, file_names):
        head, _, tail = f.rpartition("/")
        if head and tail not in ("", "."):
            one.setdefault(head, f)
        else:  # "x.png", "/x.png", "a/b/", "a/b/.": pathlib's own answer
            out.add(Path(f).parent)
    return out | {Path(f).parent for f in one.values()}


def read_split(dataset_dir: str | Path, task: str, split: str) -> dict:
    """The checked COCO dict of one split's ``task`` annotations."""
    return read_coco(annotation_file(dataset_dir, task, split))


def load_manifest(dataset_dir: str | Path) -> dict:
    """``DATASET/dataset.json``, checked to be a funcbin dataset: the one manifest reader.

    A missing, unreadable or foreign manifest is a UserError naming the folder or file.
    """
    p = Path(dataset_dir) / "dataset.json"
    if not p.is_file():
        raise UserError(f"{dataset_dir}: not a funcbin dataset (no dataset.json); make one with "
                        "`funcbin dataset`, or finish a partial one with `funcbin dataset ... --resume`")
    try:
        man = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise UserError(f"{p}: not valid JSON ({e.msg}, line {e.lineno}); regenerate the dataset") from None
    if not isinstance(man, dict) or man.get("format") != "funcbin-dataset/1":
        raise UserError(f"{p}: format is not funcbin-dataset/1; regenerate the dataset with `funcbin dataset`")
    if man.get("family_defs"):  # families that are not built in travel with the dataset
        from funcbin.labels import taxonomy

        taxonomy.register_family_defs(man["family_defs"], str(p))
    return man


def frames(dataset_dir: str | Path, limit: int | None = None) -> list[tuple[int, int]]:
    """Every (scene, frame) of a dataset folder, in order (the first ``limit``, reading only
    the scenes they are in): the scenes its manifest's splits list (a UserError names one
    that is missing), else the scene folders there are."""
    root = Path(dataset_dir) / "scenes"
    splits = load_manifest(dataset_dir).get("splits") or {}
    ids = sorted({int(i) for v in splits.values() for i in v})
    if not splits:
        ids = sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())
    for i in ids:
        if not (root / f"{i:06d}").is_dir():
            from funcbin.datagen.integrity import missing_error

            raise missing_error(Path(dataset_dir), i)
    out = []
    for i in ids:
        if limit is not None and len(out) >= limit:
            break
        out += [(i, f) for f in range(len(load_scene(dataset_dir, i).get("frames", [])))]
    return out[:limit]
