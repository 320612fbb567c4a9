"""Oracle masks: the estimator's inputs made from a rendered frame's exact label maps.

``maps`` are the arrays ``datagen.render.Renderer.render`` returns (and
``datagen.io.load_frame`` reads back): ``instance`` (H, W) uint16 part id k (0 none),
``region`` (H, W) uint8 region id + 1 of the visible surface, ``hole`` (H, W) uint16
part k seen through a hole of, and, when present, ``hole_region`` (H, W) uint8 hole
action region id + 1.
"""

from __future__ import annotations

import numpy as np

from funcbin.labels import taxonomy


def oracle_masks(maps: dict, part, min_px: int = 1) -> tuple[list[dict], list[dict]]:
    """Function masks and object masks of every visible part, as ``estimator.estimate``
    takes them: ``({"category", "function", "region_class", "mask", "score", "part_id"},
    ...)`` and ``({"mask", "score", "part_id"}, ...)``, ordered by part id then region id.

    Surface regions come from ``instance == k & region == id + 1``; a hole's action
    region from ``hole == k`` (and ``hole_region`` where given), as the dataset's COCO
    hole annotations do. Masks smaller than ``min_px`` pixels are left out.
    """
    inst = np.asarray(maps["instance"])
    reg = np.asarray(maps["region"])
    hole = np.asarray(maps["hole"]) if maps.get("hole") is not None else None
    hole_reg = np.asarray(maps["hole_region"]) if maps.get("hole_region") is not None else None
    masks, objects = [], []
    holes = [r for r in part.regions if r.function == "action" and r.hole is not None]
    for k in (int(v) for v in np.unique(inst) if v > 0):
        obj = inst == k
        if int(obj.sum()) >= min_px:
            objects.append({"mask": obj, "score": 1.0, "part_id": k})
        for r in part.regions:
            if r in holes:
                if hole is None:
                    continue
                m = hole == k
                if hole_reg is not None:
                    m &= hole_reg == r.id + 1
                elif len(holes) > 1:
                    # without hole_region: the pixels through k's holes, split by ring
                    continue
            else:
                m = obj & (reg == r.id + 1)
            if int(m.sum()) < min_px:
                continue
            masks.append({
                "category": taxonomy.category_name(
                    r.function, r.region_class if taxonomy.FAMILIES[part.family].classes_of(r.function) else None),
                "function": r.function,
                "region_class": r.region_class,
                "mask": m,
                "score": 1.0,
                "part_id": k,
            })
    return masks, objects
