"""Preview overlays of a dataset, like the paper's Fig. 8(c).

Each frame's depth (paper eq. 1, 8-bit) in grey, the visible surface coloured by
function with the taxonomy palette (grasping blue, action red, action assist yellow),
the hole action regions (pixels that see through a hole) in the action colour, and a
white outline around every part instance.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from funcbin.errors import UserError

log = logging.getLogger(__name__)

def _palette(manifest: dict) -> dict[int, tuple[int, int, int]]:
    """Function category id -> RGB from the manifest's categories (taxonomy colours)."""
    from funcbin.labels import taxonomy

    out = {}
    for c in manifest.get("categories", []):
        colour = c.get("color")
        if colour is None:
            colour = taxonomy.BY_NAME[c.get("function") or c.get("supercategory")].color
        out[int(c["id"])] = tuple(int(v) for v in colour)
    return out


def overlay(maps: dict, palette: dict[int, tuple[int, int, int]], p_min_m: float, p_max_m: float,
            alpha: float = 0.55) -> np.ndarray:
    """(H, W, 3) uint8 RGB overlay of one frame's maps (see the module docstring)."""
    import cv2

    from funcbin.depth import encode_u8
    from funcbin.labels import taxonomy

    grey = encode_u8(maps["depth_m"], p_min_m, p_max_m)
    img = np.repeat(grey[..., None], 3, axis=2).astype(np.float32)
    fn = np.asarray(maps["function"])
    lut = np.zeros((256, 3), np.float32)
    for cid, rgb in palette.items():
        lut[cid] = rgb
    coloured = fn > 0
    img[coloured] = (1 - alpha) * img[coloured] + alpha * lut[fn[coloured]]
    hole = np.asarray(maps["hole"]) > 0
    img[hole] = 0.2 * img[hole] + 0.8 * np.array(taxonomy.BY_NAME["action"].color, np.float32)
    inst = np.asarray(maps["instance"]).astype(np.uint16)
    k3 = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(inst, k3) != cv2.erode(inst, k3)) & (cv2.dilate(inst, k3) > 0)
    img[edge] = 255.0
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def write_previews(dataset_dir, out_dir, n: int) -> list[Path]:
    """Write overlays of the first ``n`` frames (by scene, then frame) of a dataset.

    dataset_dir : a dataset folder (dataset.json, scenes/); out_dir : where the PNGs go,
    named ``{scene:06d}_f{frame:02d}.png``. Returns their paths. All or nothing: the PNGs
    are written into a temporary folder beside ``out_dir`` and moved in once all are made,
    so a damaged or missing scene (a UserError naming it) leaves no preview behind.
    """
    import os
    import shutil

    from funcbin.datagen.io import frames, load_manifest

    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    if n < 1:
        raise UserError(f"preview: n must be at least 1, got {n}")
    if not (dataset_dir / "dataset.json").is_file() or not (dataset_dir / "scenes").is_dir():
        raise UserError(f"{dataset_dir}: not a funcbin dataset (no dataset.json or scenes/); "
                        "pass the folder `funcbin dataset` wrote")
    manifest = load_manifest(dataset_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a folder; give another --out")
    chosen = frames(dataset_dir, n)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".{out_dir.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        names = [_write_one(dataset_dir, manifest, scene, frame, tmp) for scene, frame in chosen]
        if not out_dir.exists():
            tmp.rename(out_dir)
        else:
            for name in names:
                os.replace(tmp / name, out_dir / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("wrote %d previews to %s", len(names), out_dir)
    return [out_dir / name for name in names]


def _write_one(dataset_dir: Path, manifest: dict, scene: int, frame: int, folder: Path) -> str:
    """The overlay PNG of one frame, written into ``folder``; its file name."""
    import cv2

    from funcbin.datagen.io import load_frame

    enc = manifest.get("encoding", {})
    maps = load_frame(dataset_dir, scene, frame)
    d = np.asarray(maps["depth_m"])
    p_min = enc.get("p_min_m", float(d[d > 0].min()) if (d > 0).any() else 0.0)
    p_max = enc.get("p_max_m", float(d.max()) if (d > 0).any() else 1.0)
    rgb = overlay(maps, _palette(manifest), p_min, p_max)
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    name = f"{scene:06d}_f{frame:02d}.png"
    (folder / name).write_bytes(png.tobytes())
    return name
