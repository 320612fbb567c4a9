"""The tiny function model's data for the infer tests (test_infer*.py; fixtures in
conftest.py): 128 x 160 depth scenes of a bar and a ring, their COCO records, the input."""

import cv2
import numpy as np
import torch

from funcbin.depth import encode_u8
from funcbin.labels import taxonomy

FAMILY = "connecting_rod"
P_MIN, P_MAX = 0.5, 1.0
H, W = 128, 160
CFG = dict(arch="resnet18_fpn_tiny", min_size=128, max_size=160, rpn_batch_size_per_image=64,
           box_batch_size_per_image=64)


def _scene(i):
    """Depth (H, W) metres and its function masks: a rod-ish bar and a ring with a hole."""
    rng = np.random.default_rng([7, i])
    d = np.full((H, W), 0.9, np.float32)
    cx, cy = int(rng.integers(50, 110)), int(rng.integers(45, 85))
    bar = np.zeros((H, W), np.uint8)
    cv2.rectangle(bar, (cx - 40, cy - 6), (cx + 10, cy + 6), 1, -1)
    ring = np.zeros((H, W), np.uint8)
    cv2.circle(ring, (cx + 22, cy), 18, 1, -1)
    hole = np.zeros((H, W), np.uint8)
    cv2.circle(hole, (cx + 22, cy), 9, 1, -1)
    ring &= 1 - hole
    bar &= 1 - ring - hole
    d[bar > 0] = 0.8
    d[ring > 0] = 0.78
    cat = {c["name"]: c["id"] for c in taxonomy.categories(FAMILY)}
    masks = [(cat["grasping"], bar), (cat["action_assist_big_end"], ring), (cat["action_big_end"], hole)]
    return d, masks


def _coco(image_ids, scenes, split):
    from pycocotools import mask as mask_util

    images, anns = [], []
    for iid, s in zip(image_ids, scenes, strict=True):
        images.append({"id": iid, "file_name": f"scenes/{s:06d}/f00.depth.png", "width": W, "height": H,
                       "scene": s, "frame": 0})
        for cid, m in _scene(s)[1]:
            rle = mask_util.encode(np.asfortranarray(m))
            x, y, w, h = cv2.boundingRect(m)
            rle["counts"] = rle["counts"].decode()
            anns.append({"id": len(anns) + 1, "image_id": iid, "category_id": cid, "segmentation": rle,
                         "area": int(m.sum()), "bbox": [x, y, w, h], "iscrowd": 0, "part_id": 1, "region": "r"})
    return {"images": images, "annotations": anns, "categories": taxonomy.categories(FAMILY)}


def _input(d):
    return torch.from_numpy(encode_u8(d, P_MIN, P_MAX).astype(np.float32) / 255).expand(3, -1, -1).contiguous()
