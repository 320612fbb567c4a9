"""A small synthetic dataset in the ``funcbin-dataset/1`` layout (CONTRACTS.md).

Flat "connecting rods" seen from above: a bar (grasping) between a big and a small ring
(action_assist_big_end / _small_end) around holes through which the floor is seen
(action_big_end / _small_end). No physics, no sensor model: it exists so train/ can
be tested and benchmarked without a generated dataset, with answers that are known.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from funcbin.io import write_json
from funcbin.labels import taxonomy

FAMILY = "connecting_rod"


def _rod(rng: np.random.Generator, w: int, h: int, scale: float) -> dict:
    length = rng.uniform(0.30, 0.40) * w * scale
    r_big = rng.uniform(0.070, 0.085) * w * scale
    r_small = rng.uniform(0.050, 0.060) * w * scale
    cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
    a = rng.uniform(0, np.pi)
    d = np.array([np.cos(a), np.sin(a)])
    return {
        "big": (np.array([cx, cy]) - d * length / 2, r_big),
        "small": (np.array([cx, cy]) + d * length / 2, r_small),
        "half_width": 0.45 * r_small,
        "z_m": rng.uniform(0.70, 0.76),
        "tilt": rng.uniform(-0.02, 0.02, size=2),
    }


def render_scene(rng: np.random.Generator, width: int, height: int, n_parts: int, floor_m: float = 0.8):
    """Depth (H, W) metres and per-annotation masks of one synthetic pile, top to bottom.

    Returns ``depth_m`` (float32) and ``anns``: list of dicts with ``category_id``,
    ``part_id``, ``region``, ``mask`` (H, W) bool. Later parts lie on top of earlier ones.
    """
    import cv2

    cats = {c["name"]: c["id"] for c in taxonomy.categories(FAMILY)}
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32) + 0.5
    depth = np.full((height, width), floor_m, np.float32)
    owner = np.zeros((height, width), np.int32)  # part id of the visible surface
    region = np.zeros((height, width), np.int32)  # 1 bar, 2 big ring, 3 small ring
    holes: list[tuple[int, str, np.ndarray]] = []
    scale = min(1.0, 4.0 / max(n_parts, 1)) ** 0.3
    for k in range(1, n_parts + 1):
        rod = _rod(rng, width, height, scale)
        (pb, rb), (ps, rs) = rod["big"], rod["small"]
        bar = np.zeros((height, width), np.uint8)
        cv2.line(bar, tuple(int(v) for v in pb), tuple(int(v) for v in ps), 1, max(2, int(2 * rod["half_width"])))
        ring_b = (xx - pb[0]) ** 2 + (yy - pb[1]) ** 2 <= rb**2
        ring_s = (xx - ps[0]) ** 2 + (yy - ps[1]) ** 2 <= rs**2
        hole_b = (xx - pb[0]) ** 2 + (yy - pb[1]) ** 2 <= (0.55 * rb) ** 2
        hole_s = (xx - ps[0]) ** 2 + (yy - ps[1]) ** 2 <= (0.55 * rs) ** 2
        solid = (bar > 0) | ring_b | ring_s
        solid &= ~(hole_b | hole_s)
        z = rod["z_m"] + rod["tilt"][0] * (xx / width - 0.5) + rod["tilt"][1] * (yy / height - 0.5)
        top = solid & (z < depth)
        depth[top] = z[top]
        owner[top] = k
        reg = np.where(ring_b, 2, np.where(ring_s, 3, 1))
        region[top] = reg[top]
        holes.append((k, "action_big_end", hole_b))
        holes.append((k, "action_small_end", hole_s))
    anns = []
    names = {1: ("bar", "grasping"), 2: ("big_end_ring", "action_assist_big_end"), 3: ("small_end_ring", "action_assist_small_end")}
    for k in range(1, n_parts + 1):
        for r, (rname, cname) in names.items():
            m = (owner == k) & (region == r)
            if m.sum() >= 20:
                anns.append({"category_id": cats[cname], "part_id": k, "region": rname, "mask": m})
    for k, cname, hole in holes:
        # pixels that see through the hole: inside it and nothing of part k covers them
        m = hole & (owner < k)
        if m.sum() >= 20:
            anns.append({"category_id": cats[cname], "part_id": k,
                         "region": cname.replace("action_", "") + "_hole", "mask": m})
    return depth, anns


def write_dataset(
    out: str | Path,
    n_train: int = 4,
    n_val: int = 2,
    width: int = 128,
    height: int = 96,
    parts: tuple[int, int] = (2, 3),
    seed: int = 0,
    n_empty: int = 0,
    p_min_m: float = 0.5,
    p_max_m: float = 1.0,
) -> Path:
    """Write a synthetic dataset to ``out``; ``n_empty`` extra train images have no parts.

    Returns ``out``. Same arguments, same bytes.
    """
    import cv2
    from pycocotools import mask as mask_util

    from funcbin.depth import m_to_mm

    out = Path(out)
    cats = taxonomy.categories(FAMILY)
    obj_cats = taxonomy.object_categories([FAMILY])
    splits: dict[str, list[int]] = {"train": [], "val": []}
    coco: dict[str, dict] = {}
    for split in splits:
        for task, c in (("functions", cats), ("objects", obj_cats)):
            coco[f"{task}_{split}"] = {"images": [], "annotations": [], "categories": c}
    scene = 0
    plan = [("train", n_train), ("val", n_val), ("train_empty", n_empty)]
    for split, n in plan:
        for _ in range(n):
            rng = np.random.default_rng([seed, scene])
            n_parts = 0 if split == "train_empty" else int(rng.integers(parts[0], parts[1] + 1))
            split_name = "train" if split == "train_empty" else split
            depth, anns = render_scene(rng, width, height, n_parts)
            file_name = f"scenes/{scene:06d}/f00.depth.png"
            path = out / file_name
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), m_to_mm(depth))
            image = {"id": scene + 1, "file_name": file_name, "width": width, "height": height,
                     "scene": scene, "frame": 0}
            splits[split_name].append(scene)
            for task in ("functions", "objects"):
                coco[f"{task}_{split_name}"]["images"].append(image)
            part_masks: dict[int, np.ndarray] = {}
            for a in anns:
                if not a["region"].endswith("_hole"):
                    part_masks[a["part_id"]] = part_masks.get(a["part_id"], 0) | a["mask"]
            for task, items in (("functions", anns), ("objects", [
                {"category_id": 1, "part_id": k, "region": "part", "mask": m} for k, m in sorted(part_masks.items())
            ])):
                ann_list = coco[f"{task}_{split_name}"]["annotations"]
                for a in items:
                    rle = mask_util.encode(np.asfortranarray(a["mask"].astype(np.uint8)))
                    ann_list.append({
                        "id": len(ann_list) + 1, "image_id": image["id"], "category_id": a["category_id"],
                        "segmentation": {"size": rle["size"], "counts": rle["counts"].decode("ascii")},
                        "area": float(mask_util.area(rle)), "bbox": [float(v) for v in mask_util.toBbox(rle)],
                        "iscrowd": 0, "part_id": a["part_id"], "region": a["region"],
                    })
            scene += 1
    for name, data in coco.items():
        write_json(out / "annotations" / f"{name}.json", data)
    write_json(out / "dataset.json", {
        "format": "funcbin-dataset/1", "config": {"synthetic": True, "width": width, "height": height},
        "seed": seed, "parts": {"synthetic_rod": "synthetic"}, "bin": {}, "family": FAMILY,
        "categories": cats, "object_categories": obj_cats, "splits": splits,
        "counts": {s: len(v) for s, v in splits.items()},
        "encoding": {"p_min_m": p_min_m, "p_max_m": p_max_m}, "version": "synthetic",
    })
    return out
