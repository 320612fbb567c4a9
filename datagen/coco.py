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
from funcbin.labels import taxonomy


def _encode(strip: np.ndarray, u0: int, width: int, compressed: bool) -> tuple[dict, int, list[float]]:
    """RLE, area and bbox of an (H, W) mask that is zero outside columns u0..u0+n-1.

    strip : (n, H) bool, those columns (the transposed mask's rows), C-contiguous, so
    its flat order is COCO's column-major order. Counts are made for the strip and the
    zero columns around it added to the first and last runs.
    """
    from pycocotools import mask as mask_utils

    h = strip.shape[1]
    flat = strip.ravel()
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    counts = np.diff(np.concatenate([[0], change, [flat.size]])).tolist()
    if flat[0]:
        counts.insert(0, 0)
    counts[0] += u0 * h
    tail = (width - u0 - strip.shape[0]) * h
    if tail:
        if len(counts) % 2:  # odd number of runs: the last one counts zeros
            counts[-1] += tail
        else:
            counts.append(tail)
    size = [int(h), int(width)]
    rle = mask_utils.frPyObjects({"size": size, "counts": counts}, h, width)
    area = int(mask_utils.area(rle))
    bbox = [float(v) for v in mask_utils.toBbox(rle)]
    if compressed:
        return {"size": size, "counts": rle["counts"].decode("ascii")}, area, bbox
    return {"size": size, "counts": counts}, area, bbox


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

    part_ids = _frame_parts(instance, hole, part_ids)
    surface = [r for r in part.regions if not (r.function == "action" and r.hole is not None)]
    holes = [r for r in part.regions if r.function == "action" and r.hole is not None]
    cat = {r.id: taxonomy.category_id(part.family, r.function, r.region_class) for r in part.regions}

    top = max(part_ids, default=0) + 1
    n_inst = np.bincount(instance.ravel(), minlength=top)
    n_key = np.bincount((instance.astype(np.int32) * 256 + region).ravel(), minlength=top * 256)
    n_hole = np.bincount((hole.astype(np.int32) * 256 + hole_region).ravel(), minlength=top * 256)
    min_px = max(int(min_area_px), 1)

    fn_anns: list[dict] = []
    obj_anns: list[dict] = []
    stats: dict[int, dict] = {}
    width, first = instance.shape[1], int(first_ann_id)

    # each part's extent (transposed image), so masks are computed on crops only
    from scipy.ndimage import find_objects

    inst_box = find_objects(inst_t.astype(np.int32), max_label=top)
    hole_box = find_objects(hole_t.astype(np.int32), max_label=top)
    for k in part_ids:
        st = {"visible_px": int(n_inst[k]), "regions": [], "holes": []}
        stats[k] = st
        for r in surface:
            px = int(n_key[k * 256 + r.id + 1])
            st["regions"].append({"region": r.name, "function": r.function, "category_id": cat[r.id], "visible_px": px})
            if px >= min_px:
                m = _crop_mask(inst_box[k - 1], (inst_t, k), (reg_t, r.id + 1))
                fn_anns.append(_ann(m, first + len(fn_anns), image_id, cat[r.id], k, r.name, width, compressed))
        for r in holes:
            px = int(n_hole[k * 256 + r.id + 1])
            st["holes"].append({"region": r.name, "category_id": cat[r.id], "visible_px": px})
            if px >= min_px:
                m = _crop_mask(hole_box[k - 1], (hole_t, k), (hreg_t, r.id + 1))
                fn_anns.append(_ann(m, first + len(fn_anns), image_id, cat[r.id], k, r.name, width, compressed))
    for k in part_ids:
        if stats[k]["visible_px"] >= min_px:
            m = _crop_mask(inst_box[k - 1], (inst_t, k))
            obj_anns.append(_ann(m, first + len(fn_anns) + len(obj_anns), image_id, object_category_id, k, None,
                                 width, compressed))
    return fn_anns, obj_anns, stats


def _frame_parts(instance: np.ndarray, hole: np.ndarray, part_ids) -> list[int]:
    """The frame's part ids, sorted: ``part_ids`` if given, else those seen in the maps."""
    if part_ids is not None:
        return sorted(int(k) for k in part_ids)
    seen = np.flatnonzero(np.bincount(instance.ravel())[1:]).tolist() + np.flatnonzero(np.bincount(hole.ravel())[1:]).tolist()
    return sorted({int(k) + 1 for k in seen})


def _crop_mask(box, *pairs) -> tuple[np.ndarray, int]:
    """(strip of the transposed mask over the box's image columns, first column): the
    pixels of the box where every ``(array, value)`` pair holds (arrays transposed, (W, H))."""
    cols, rows = box
    strip = np.zeros((cols.stop - cols.start, pairs[0][0].shape[1]), dtype=bool)
    sel = np.ones((cols.stop - cols.start, rows.stop - rows.start), dtype=bool)
    for arr, value in pairs:
        sel &= arr[box] == value
    strip[:, rows] = sel
    return strip, cols.start


def _ann(mask, ann_id: int, image_id: int, category_id: int, k: int, name, width: int, compressed: bool) -> dict:
    """One COCO annotation of a cropped mask (``_crop_mask``)."""
    rle, area, bbox = _encode(*mask, width, compressed)
    a = {
        "id": int(ann_id), "image_id": int(image_id), "category_id": int(category_id),
        "segmentation": rle, "area": area, "bbox": bbox, "iscrowd": 0, "part_id": int(k),
    }
    if name is not None:
        a["region"] = name
    return a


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
