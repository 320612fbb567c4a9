"""The COCO fields funcbin's readers rely on, checked once where a file is read."""

from __future__ import annotations

from funcbin.errors import UserError

ANNOTATION_KEYS = ("id", "image_id", "category_id", "segmentation")
IMAGE_KEYS = ("id", "file_name")


def check(data: dict, path) -> dict:
    """``data`` (a loaded COCO file) unchanged, or a UserError naming ``path``, the record
    and the missing key."""
    if not isinstance(data, dict):
        raise UserError(f"{path}: not a COCO file (top level is not a mapping)")
    for key in ("images", "annotations", "categories"):
        if not isinstance(data.get(key), list):
            raise UserError(f"{path}: COCO file without a {key!r} list; regenerate the dataset")
    for what, keys in (("images", IMAGE_KEYS), ("annotations", ANNOTATION_KEYS)):
        for i, rec in enumerate(data[what]):
            missing = [k for k in keys if not isinstance(rec, dict) or k not in rec]
            if missing:
                raise UserError(f"{path}: {what}[{i}] has no {missing[0]!r}; a COCO {what[:-1]} needs "
                                f"{', '.join(keys)} (regenerate the dataset)")
    return data
