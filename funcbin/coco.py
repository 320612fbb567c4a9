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
    _check_ids(data, path)
    return data


def _check_ids(data: dict, path) -> None:
    """What pycocotools' index assumes: ids unique, every annotation's image listed (categories
    are the readers' to check against the taxonomy, which names what is wrong better)."""
    ids = {}
    for what in ("images", "annotations", "categories"):
        recs = data[what]
        if what == "categories" and any(not isinstance(c, dict) or "id" not in c for c in recs):
            raise UserError(f"{path}: a category has no 'id'; regenerate the dataset")
        try:
            ids[what] = {r["id"] for r in recs}
        except TypeError:
            raise UserError(f"{path}: {what} ids must be numbers; regenerate the dataset") from None
        if len(ids[what]) != len(recs):
            raise UserError(f"{path}: {what} ids are not unique; regenerate the dataset")
    for a in data["annotations"]:
        if a["image_id"] not in ids["images"]:
            raise UserError(f"{path}: annotation {a['id']} has image_id {a['image_id']!r}, which "
                            "is not among its images; regenerate the dataset")


def merge_joint(functions: dict, objects: dict, categories: list[dict], path) -> dict:
    """One COCO dict for a joint model: the function annotations and the whole-part ones of
    the same images, object category ids moved to theirs in ``categories`` (kind "object")."""
    fn_ids = sorted(int(im["id"]) for im in functions["images"])
    if fn_ids != sorted(int(im["id"]) for im in objects["images"]):
        raise UserError(f"{path}: the functions and objects files list different images; regenerate the dataset")
    by_name = {c["name"]: c["id"] for c in categories if c.get("kind") == "object"}
    move = {}
    for c in objects["categories"]:
        if c["name"] not in by_name:
            raise UserError(f"{path}: object category {c['name']!r} is not among the joint categories")
        move[int(c["id"])] = by_name[c["name"]]
    first = 1 + max((int(a["id"]) for a in functions["annotations"]), default=0)
    anns = list(functions["annotations"]) + [
        dict(a, id=first + i, category_id=move[int(a["category_id"])]) for i, a in enumerate(objects["annotations"])
    ]
    return dict(functions, annotations=anns, categories=[dict(c) for c in categories])
