"""COCO records from exact label maps: pure functions, no filesystem.

``frame_records`` turns one rendered frame's maps into function annotations (one per
visible functional region of each part, plus one per visible hole action region) and
object annotations (one per visible part); ``build`` assembles a plain COCO dict.
Masks are RLE from pycocotools: compressed (``counts`` a str) by default, or
uncompressed (``counts`` a list of ints) with ``torchvision_compatible``, the form
torchvision's reference loader (``frPyObjects``) also accepts.
"""

from __future__ import annotations

import numpy as np

from funcbin import __version__
from labels import taxonomy


def _encode(mask_t: np.ndarray, compressed: bool) -> dict:
    """RLE of the (H, W) mask whose transpose ``mask_t`` (W, H) bool C-contiguous is given."""
    from pycocotools import mask as mask_utils

    if compressed:
        rle = mask_utils.encode(mask_t.view(np.uint8).T)  # (H, W) Fortran view, no copy
        return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}
    flat = mask_t.ravel()  # column-major order of the (H, W) mask
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat[0]:
        counts.insert(0, 0)
    return {"size": [int(mask_t.shape[1]), int(mask_t.shape[0])], "counts": counts}


def _area_bbox(rle: dict) -> tuple[int, list[float]]:
    from pycocotools import mask as mask_utils

    r = rle
    if isinstance(rle["counts"], list):
        r = mask_utils.frPyObjects(rle, *rle["size"])
    elif isinstance(rle["counts"], str):
        r = {"size": rle["size"], "counts": rle["counts"].encode("ascii")}
    return int(mask_utils.area(r)), [float(v) for v in mask_utils.toBbox(r)]


def hole_regions_from_maps(maps: dict, part) -> np.ndarray:
    """(H, W) uint8 hole region id + 1 for every pixel of ``maps["hole"]``.

    The renderer returns it as ``maps["hole_region"]``; read back from disk (hole.png
    stores only the part id) it is recovered here: each connected component of
    ``hole == k`` goes to the hole of part k whose ring (``parent`` region) touches it
    most, else whose visible ring is nearest.
    """
    import cv2

    hole = np.asarray(maps["hole"])
    out = np.zeros(hole.shape, dtype=np.uint8)
    holes = [r for r in part.regions if r.function == "action" and r.hole is not None]
    if not holes:
        return out
    instance = np.asarray(maps["instance"])
    region = np.asarray(maps["region"])
    k3 = np.ones((5, 5), np.uint8)
    for k in np.unique(hole[hole > 0]):
        sel = hole == k
        if len(holes) == 1:
            out[sel] = holes[0].id + 1
            continue
        rings = [(instance == k) & (region == (h.parent if h.parent is not None else h.id) + 1) for h in holes]
        n, comp = cv2.connectedComponents(sel.astype(np.uint8), connectivity=8)
        for c in range(1, n):
            cm = comp == c
            grown = cv2.dilate(cm.astype(np.uint8), k3).astype(bool)
            touch = [int(np.count_nonzero(grown & rg)) for rg in rings]
            if max(touch) > 0:
                best = int(np.argmax(touch))
            else:
                cy, cx = np.argwhere(cm).mean(axis=0)
                dist = [
                    np.hypot(*(np.argwhere(rg).mean(axis=0) - (cy, cx))) if rg.any() else np.inf for rg in rings
                ]
                best = int(np.argmin(dist))
            out[cm] = holes[best].id + 1
    return out


def frame_records(
    maps: dict,
    part,
    image_id: int,
    first_ann_id: int,
    min_area_px: int,
    torchvision_compatible: bool = False,
    *,
    part_ids=None,
    object_category_id: int = 1,
) -> tuple[list[dict], list[dict], dict]:
    """COCO annotations of one frame.

    maps : ``instance`` (H, W) uint16, ``region`` uint8 (region id + 1), ``hole`` uint16,
        optionally ``hole_region`` uint8 (else recovered by ``hole_regions_from_maps``)
    part : labels.Part of every instance in the frame
    first_ann_id : id of the first annotation; function then object annotations are
        numbered on from it in order
    min_area_px : annotations with fewer visible pixels are left out (stats keep them)
    part_ids : the parts of the frame (for stats of fully hidden parts); default the
        ids seen in the maps

    Returns ``(function_anns, object_anns, stats)``; stats is ``{k: {"visible_px",
    "regions": [{"region", "function", "category_id", "visible_px"}], "holes":
    [{"region", "category_id", "visible_px"}]}}`` over every region and hole of the part.
    """
    instance = np.asarray(maps["instance"])
    region = np.asarray(maps["region"])
    hole = np.asarray(maps["hole"])
    hole_region = maps.get("hole_region")
    hole_region = hole_regions_from_maps(maps, part) if hole_region is None else np.asarray(hole_region)
    compressed = not torchvision_compatible
    # transposed C-contiguous copies: a mask of them is the (H, W) mask in Fortran order
    inst_t = np.ascontiguousarray(instance.T)
    reg_t = np.ascontiguousarray(region.T)
    hole_t = np.ascontiguousarray(hole.T)
    hreg_t = np.ascontiguousarray(hole_region.T)

    if part_ids is None:
        seen = set(np.unique(instance).tolist()) | set(np.unique(hole).tolist())
        part_ids = sorted(int(k) for k in seen if k > 0)
    else:
        part_ids = sorted(int(k) for k in part_ids)
    surface = [r for r in part.regions if not (r.function == "action" and r.hole is not None)]
    holes = [r for r in part.regions if r.function == "action" and r.hole is not None]
    cat = {r.id: taxonomy.category_id(part.family, r.function, r.region_class) for r in part.regions}

    top = max(part_ids, default=0) + 1
    n_inst = np.bincount(instance.ravel(), minlength=top)
    n_key = np.bincount((instance.astype(np.int64) * 256 + region).ravel(), minlength=top * 256)
    n_hole = np.bincount((hole.astype(np.int64) * 256 + hole_region).ravel(), minlength=top * 256)
    min_px = max(int(min_area_px), 1)

    fn_anns: list[dict] = []
    obj_anns: list[dict] = []
    stats: dict[int, dict] = {}
    next_id = int(first_ann_id)

    def ann(mask_t, category_id, k, name):
        nonlocal next_id
        rle = _encode(mask_t, compressed)
        area, bbox = _area_bbox(rle)
        a = {
            "id": next_id, "image_id": int(image_id), "category_id": int(category_id),
            "segmentation": rle, "area": area, "bbox": bbox, "iscrowd": 0, "part_id": int(k),
        }
        if name is not None:
            a["region"] = name
        next_id += 1
        return a

    for k in part_ids:
        st = {"visible_px": int(n_inst[k]), "regions": [], "holes": []}
        stats[k] = st
        for r in surface:
            px = int(n_key[k * 256 + r.id + 1])
            st["regions"].append({"region": r.name, "function": r.function, "category_id": cat[r.id], "visible_px": px})
            if px >= min_px:
                fn_anns.append(ann((inst_t == k) & (reg_t == r.id + 1), cat[r.id], k, r.name))
        for r in holes:
            px = int(n_hole[k * 256 + r.id + 1])
            st["holes"].append({"region": r.name, "category_id": cat[r.id], "visible_px": px})
            if px >= min_px:
                fn_anns.append(ann((hole_t == k) & (hreg_t == r.id + 1), cat[r.id], k, r.name))
    for k in part_ids:
        if stats[k]["visible_px"] >= min_px:
            obj_anns.append(ann(inst_t == k, object_category_id, k, None))
    return fn_anns, obj_anns, stats


def build(images: list[dict], annotations: list[dict], categories: list[dict]) -> dict:
    """A plain COCO dict: images sorted by id, annotations renumbered from 1 in order.

    Image ids must be unique and >= 1 and every annotation's ``image_id`` must name one
    (ValueError otherwise). No timestamps: ``info`` holds the producer and version only.
    """
    ids = [int(im["id"]) for im in images]
    if len(set(ids)) != len(ids) or any(i < 1 for i in ids):
        raise ValueError("COCO images: ids must be unique and start from 1")
    known = set(ids)
    anns = []
    for i, a in enumerate(annotations, start=1):
        if int(a["image_id"]) not in known:
            raise ValueError(f"COCO annotation {a.get('id')}: image_id {a['image_id']} is not among the images")
        anns.append({**a, "id": i})
    return {
        "info": {"description": "funcbin synthetic bin-scene depth dataset", "version": __version__},
        "licenses": [],
        "images": sorted(images, key=lambda im: int(im["id"])),
        "annotations": anns,
        "categories": list(categories),
    }
