"""``funcbin predict`` and ``funcbin evaluate``: a predictor over files and over a dataset split."""

from __future__ import annotations

import logging
from pathlib import Path

from funcbin.bars import progress_bar
from funcbin.errors import UserError

log = logging.getLogger(__name__)


def image_records(paths: list[Path]) -> list[dict]:
    """COCO image records for the inputs: the dataset's own ids when every input is an
    image of one funcbin dataset listed in its annotations, else ids 1..n in order."""
    from funcbin.infer.data import dataset_images, find_dataset_root

    roots = {find_dataset_root(p) for p in paths}
    if len(roots) == 1 and None not in roots:
        root = roots.pop()
        known = dataset_images(root)
        recs = []
        for p in paths:
            rel = p.resolve().relative_to(root).as_posix()
            if rel not in known:
                break
            recs.append(dict(known[rel], file_name=rel, path=str(p)))
        else:
            log.info("inputs are images of dataset %s: using its image ids", root)
            return recs
    return [{"id": i + 1, "file_name": p.name, "path": str(p)} for i, p in enumerate(paths)]


def _overlay_name(rec: dict, taken: set[str]) -> str:
    if rec.get("scene") is not None and rec.get("frame") is not None:
        stem = f"{int(rec['scene']):06d}_f{int(rec['frame']):02d}"
    else:
        stem = Path(rec["file_name"]).name.split(".")[0]
    name, k = f"{stem}.overlay.png", 2
    while name in taken:
        name, k = f"{stem}-{k}.overlay.png", k + 1
    taken.add(name)
    return name


def predict_files(predictor, inputs: list[str | Path], out: str | Path, score_threshold: float = 0.5) -> dict:
    """Run ``predictor`` on depth files; write OUT/results.json (COCO results),
    OUT/images.json (COCO images with overlay names) and OUT/overlays/*.png."""
    import cv2

    from funcbin.infer.data import read_depth
    from funcbin.infer.results import overlay, to_coco
    from funcbin.io import atomic_write, write_json

    paths = [Path(p) for p in inputs]
    if not paths:
        raise UserError("predict: give at least one depth image")
    recs = image_records(paths)
    out = Path(out)
    results: list[dict] = []
    images: list[dict] = []
    taken: set[str] = set()
    for rec in progress_bar(recs, desc="predict", unit="img", disable=len(recs) < 3):
        depth = read_depth(rec["path"])
        det = predictor(depth, score_threshold=score_threshold)
        results.extend(to_coco(det, rec["id"], predictor.mask_threshold))
        name = _overlay_name(rec, taken)
        img = overlay(depth, det, predictor.categories, predictor.p_min_m, predictor.p_max_m,
                      predictor.mask_threshold)
        atomic_write(out / "overlays" / name, lambda p, img=img: _imwrite(cv2, p, img))
        images.append(
            {"id": rec["id"], "file_name": rec["file_name"], "height": int(depth.shape[0]),
             "width": int(depth.shape[1]), "overlay": f"overlays/{name}", "detections": int(len(det["scores"]))}
        )
    write_json(out / "images.json", {"images": images, "categories": predictor.categories,
                                     "score_threshold": score_threshold})
    write_json(out / "results.json", results)
    return {"images": len(images), "detections": len(results)}


def _imwrite(cv2, path: Path, img) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: cv2.imwrite failed")


def evaluate_split(predictor, dataset: str | Path, split: str = "test", score_threshold: float = 0.0,
                   limit: int | None = None) -> dict:
    """COCOeval segm + bbox AP of ``predictor`` on a dataset split: functions_{split}.json,
    objects_{split}.json for a whole-part model (model.json task "objects"), both for a joint one."""
    from funcbin.infer.data import check_size, load_coco, read_depth, split_file
    from funcbin.infer.results import check_categories, coco_eval, to_coco

    task = predictor.meta.get("task", "functions")
    gt_path = split_file(dataset, split, "functions" if task == "joint" else task)
    gt = load_coco(gt_path)
    if task == "joint":  # its function regions and its whole parts, scored together
        from funcbin.coco import merge_joint

        obj_path = split_file(dataset, split, "objects")
        gt = merge_joint(gt, load_coco(obj_path), predictor.categories, obj_path)
    check_categories(predictor.categories, gt["categories"], gt_path)
    images = gt["images"][:limit] if limit else gt["images"]
    if not images:
        raise UserError(f"{gt_path}: split {split!r} has no images")
    if limit:
        ids = {im["id"] for im in images}
        gt = dict(gt, images=images, annotations=[a for a in gt["annotations"] if a["image_id"] in ids])
    results: list[dict] = []
    batch = max(1, predictor.batch_size)
    for i in progress_bar(range(0, len(images), batch), desc=f"evaluate {split}", unit="batch"):
        chunk = images[i : i + batch]
        depths = [check_size(read_depth(Path(dataset) / im["file_name"]), im, Path(dataset) / im["file_name"])
                  for im in chunk]
        for im, det in zip(chunk, predictor(depths, score_threshold=score_threshold), strict=True):
            results.extend(to_coco(det, im["id"], predictor.mask_threshold))
    report = coco_eval(gt, results)
    report.update({"split": split, "images": len(images), "detections": len(results),
                   "dataset": str(dataset), "score_threshold": score_threshold})
    return report
