"""BOP export: the piles' pose ground truth in the BOP toolkit's conventions.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    camera.json                       the dataset camera (fx, fy, cx, cy, width, height, depth_scale)
    models/obj_NNNNNN.ply             part meshes in millimetres
    models/models_info.json           diameter, min_*, size_* (mm)
    models/obj_NNNNNN.functions.json  funcbin extra: per-vertex function and region
    <split>/<scene>/depth/FFFFFF.png  16-bit depth, depth_scale 1.0 (mm)
    <split>/<scene>/gray/FFFFFF.png   the paper's eq. 1 8-bit encoding of that depth
    <split>/<scene>/mask_visib/FFFFFF_GGGGGG.png
    <split>/<scene>/scene_camera.json cam_K, depth_scale, cam_R_w2c, cam_t_w2c
    <split>/<scene>/scene_gt.json     obj_id, cam_R_m2c (row-major), cam_t_m2c (mm)
    <split>/<scene>/scene_gt_info.json bbox_visib, px_count_visib, visib_fract

cam_K is in the OpenCV convention (pixel centres at integers): funcbin's K shifted by
half a pixel (funcbin.frame).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from funcbin.errors import UserError


def opencv_K(K) -> np.ndarray:
    """funcbin K (pixel centres at +0.5) -> OpenCV / BOP K (pixel centres at integers)."""
    k = np.array(K, dtype=np.float64)
    k[0, 2] -= 0.5
    k[1, 2] -= 0.5
    return k


def part_path(label: str, dataset: Path) -> Path:
    """A part file as dataset.json / scene.json name it, resolved (see datagen.io)."""
    from funcbin.datagen.io import resolve_part_file

    p = resolve_part_file(label, dataset)
    if p is None:
        raise UserError(f"{dataset}: part file {label!r} (dataset.json) not found; export where the parts are")
    return p


def _model_files(name: str, label: str, obj_id: int, root: Path, models: Path) -> dict:
    import trimesh

    from funcbin.io import dumps_json
    from funcbin.labels import load_part, taxonomy

    part = load_part(part_path(label, root))
    v_mm = np.asarray(part.mesh.vertices, np.float64) * 1000.0
    mesh = trimesh.Trimesh(v_mm, np.asarray(part.mesh.faces), process=False)
    mesh.export(models / f"obj_{obj_id:06d}.ply", encoding="ascii")
    (models / f"obj_{obj_id:06d}.functions.json").write_text(dumps_json({
        "part": name, "family": part.family,
        "vertex_function": [int(f) for f in part.vertex_function],
        "vertex_region": [int(r) for r in part.vertex_region],
        "regions": [r.to_dict() for r in part.regions],
        "functions": {f.id: f.name for f in taxonomy.FUNCTIONS},
    }), encoding="utf-8")
    hull = mesh.convex_hull.vertices
    diameter = float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=2)))
    lo, hi = v_mm.min(axis=0), v_mm.max(axis=0)
    return {"diameter": diameter, "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
            "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}


def _frame(root: Path, scene_dir: Path, sj: dict, fr: dict, obj_id: int, enc: dict, dst: Path) -> tuple:
    import cv2

    from funcbin.datagen.export import _imwrite, eq1_rgb

    i = int(fr["frame"])
    stem = f"f{i:02d}"
    shutil.copyfile(scene_dir / f"{stem}.depth.png", _mk(dst / "depth" / f"{i:06d}.png"))
    _imwrite(dst / "gray" / f"{i:06d}.png", eq1_rgb(scene_dir / f"{stem}.depth.png", enc["p_min_m"], enc["p_max_m"])[:, :, 0])
    inst = cv2.imread(str(scene_dir / f"{stem}.instance.png"), cv2.IMREAD_UNCHANGED)
    cam = fr["camera"]
    T_wc = np.linalg.inv(np.asarray(cam["T_world_cam"], np.float64))  # world -> camera
    camera = {"cam_K": opencv_K(cam["K"]).ravel().tolist(), "depth_scale": 1.0,
              "cam_R_w2c": T_wc[:3, :3].ravel().tolist(), "cam_t_w2c": (T_wc[:3, 3] * 1000).tolist()}
    gt, info = [], []
    for g, p in enumerate(fr["parts"]):
        T = np.asarray(p["T_cam_part"], np.float64)
        gt.append({"obj_id": obj_id, "cam_R_m2c": T[:3, :3].ravel().tolist(), "cam_t_m2c": (T[:3, 3] * 1000).tolist(),
                   "funcbin_part_id": int(p["id"])})
        visib = (inst == int(p["id"])).astype(np.uint8) * 255
        _imwrite(dst / "mask_visib" / f"{i:06d}_{g:06d}.png", visib)
        ys, xs = np.nonzero(visib)
        box = [int(xs.min()), int(ys.min()), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1] if len(xs) else [-1, -1, -1, -1]
        info.append({"bbox_visib": box, "px_count_visib": int(len(xs)),
                     "visib_fract": float(p.get("visible_fraction", 0.0))})
    return camera, gt, info


def _mk(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def export_bop(root: Path, man: dict, out: Path, progress: bool, splits: list[str]) -> dict:
    from funcbin.bars import progress_bar
    from funcbin.datagen.io import load_scene
    from funcbin.io import dumps_json

    names = sorted(man.get("parts") or {})
    if not names:
        raise UserError(f"{root / 'dataset.json'}: lists no parts; regenerate the dataset")
    obj_ids = {n: i + 1 for i, n in enumerate(names)}
    models = out / "models"
    models.mkdir(parents=True)
    info = {str(obj_ids[n]): _model_files(n, man["parts"][n], obj_ids[n], root, models) for n in names}
    (models / "models_info.json").write_text(dumps_json(info), encoding="utf-8")
    cam = man["camera"]
    K = opencv_K(cam["K"])
    (out / "camera.json").write_text(dumps_json({
        "cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "width": cam["width"],
        "height": cam["height"], "depth_scale": 1.0}), encoding="utf-8")
    counts: dict[str, dict] = {}
    for split in splits:
        n_gt = 0
        for scene in progress_bar(man["splits"][split], desc=f"bop {split}", unit="scene", disable=not progress, leave=False):
            sj = load_scene(root, scene)
            if sj["part"] not in obj_ids:
                raise UserError(f"{root}: scene {scene} uses part {sj['part']!r}, not in dataset.json's parts")
            dst = out / split / f"{int(scene):06d}"
            per = [_frame(root, root / "scenes" / f"{int(scene):06d}", sj, fr, obj_ids[sj["part"]], man["encoding"], dst)
                   for fr in sj["frames"]]
            for name, k in (("scene_camera", 0), ("scene_gt", 1), ("scene_gt_info", 2)):
                doc = {str(int(fr["frame"])): p[k] for fr, p in zip(sj["frames"], per, strict=True)}
                (dst / f"{name}.json").write_text(json.dumps(doc, indent=1, sort_keys=True), encoding="utf-8")
            n_gt += sum(len(p[1]) for p in per)
        counts[split] = {"poses": n_gt}
    return counts
