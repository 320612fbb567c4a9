"""The function taxonomy: the one table every stage imports (paper 4.1.1, Fig. 3).

A *function* is the role of a region of a part: ``grasping`` (where to hold, blue),
``action`` (what goes onto the other part, red) and ``action_assist`` (what makes a
hole, yellow). A part family may refine functions by a *region class* (a connecting
rod's ``big_end`` and ``small_end``), so Mask R-CNN can tell them apart (Fig. 8).

COCO category ids and ``num_classes`` are derived here and nowhere else.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Function:
    """One function: ``id`` is the per-vertex label value (0 means unlabelled)."""

    id: int
    name: str
    color: tuple[int, int, int]  # RGB 0..255, the paper's Fig. 3 colour code


FUNCTIONS: tuple[Function, ...] = (
    Function(1, "grasping", (0, 0, 255)),
    Function(2, "action", (255, 0, 0)),
    Function(3, "action_assist", (255, 255, 0)),
)
UNLABELLED = 0
BY_NAME: dict[str, Function] = {f.name: f for f in FUNCTIONS}
BY_ID: dict[int, Function] = {f.id: f for f in FUNCTIONS}


def _builtin_families() -> dict:
    from funcbin.labels.family import BUILTIN, BUILTIN_DIR, read_family

    return {n: read_family(BUILTIN_DIR / f"{n}.yaml", tuple(BY_NAME)) for n in BUILTIN}


# every family funcbin knows: the built-in files (labels/families/), then those registered
# (a part's own family file; a dataset's, checkpoint's or bundle's family_defs):
# name -> labels.family.Family
FAMILIES: dict = _builtin_families()


def register_family(path=None, data: dict | None = None, source: str | None = None) -> object:
    """Read the family file ``path`` (or take its parsed ``data``, from ``source``) and add
    it to FAMILIES (again: a no-op); a name another file already defines differently is an
    error. Returns the Family."""
    from funcbin.errors import UserError
    from funcbin.labels.family import family_from_dict, read_family

    where = str(path) if data is None else (source or "family")
    fam = read_family(path, tuple(BY_NAME)) if data is None else family_from_dict(data, where, tuple(BY_NAME))
    old = FAMILIES.get(fam.name)
    if old is not None and old != fam:
        raise UserError(f"{where}: family {fam.name!r} is already defined by {old.source}; give the new one another name")
    FAMILIES[fam.name] = fam
    return fam


def family_defs(names) -> dict:
    """``{name: family file content}`` of the families among ``names`` that are not built
    in: what a dataset, a checkpoint and a bundle carry so later stages need no file."""
    from funcbin.labels.family import BUILTIN

    return {n: FAMILIES[n].to_dict() for n in sorted(set(names)) if n not in BUILTIN and n in FAMILIES}


def register_family_defs(defs: dict | None, source: str) -> None:
    """Register the families a dataset, checkpoint or bundle carries (``family_defs``)."""
    for name, d in (defs or {}).items():
        register_family(data=d, source=f"{source}: family_defs.{name}")


def find_family(name: str, near=None) -> object | None:
    """Family ``name``: ``<name>.family.yaml`` beside the file ``near`` (read and
    registered), else a known one; None when there is none."""
    from pathlib import Path

    from funcbin.labels.family import FAMILY_SUFFIX

    if near is not None:
        p = Path(near).parent / f"{name}{FAMILY_SUFFIX}"
        if p.is_file():
            return register_family(p)
    return FAMILIES.get(name)


def function_id(name: str) -> int:
    """Per-vertex label value of function ``name``; KeyError names the valid ones."""
    try:
        return BY_NAME[name].id
    except KeyError:
        raise KeyError(f"unknown function {name!r}; known: {', '.join(BY_NAME)}") from None


def category_name(function: str, region_class: str | None) -> str:
    return function if not region_class else f"{function}_{region_class}"


def categories(family: str) -> list[dict]:
    """COCO function categories of a part family, ids from 1 in taxonomy order.

    Each dict: ``id``, ``name``, ``supercategory`` (the function), ``function``,
    ``region_class`` (None where unrefined) and ``color`` (RGB list).
    """
    fam = FAMILIES[family]
    out: list[dict] = []
    for f in FUNCTIONS:
        if f.name not in fam.functions:
            continue
        for cls in fam.classes_of(f.name) or (None,):
            out.append(
                {
                    "id": len(out) + 1,
                    "name": category_name(f.name, cls),
                    "supercategory": f.name,
                    "function": f.name,
                    "region_class": cls,
                    "color": list(f.color),
                }
            )
    return out


def category_id(family: str, function: str, region_class: str | None) -> int:
    """The COCO category id of (function, region class) within ``family``."""
    name = category_name(function, region_class if FAMILIES[family].classes_of(function) else None)
    for c in categories(family):
        if c["name"] == name:
            return c["id"]
    raise KeyError(f"family {family!r} has no category {name!r}")


def object_categories(families: list[str]) -> list[dict]:
    """COCO categories of the whole-part (object recognition) annotations: one per family."""
    return [{"id": i + 1, "name": f, "supercategory": "part"} for i, f in enumerate(families)]


def joint_categories(family: str, object_families: list[str] | None = None) -> list[dict]:
    """Categories of a joint model (``task: joint``): the family's function categories, then
    one whole-part category per object family (``kind: "object"``), numbered after them."""
    cats = [dict(c) for c in categories(family)]
    n = len(cats)
    return cats + [dict(c, id=n + c["id"], kind="object") for c in object_categories(object_families or [family])]


def is_object(category: dict) -> bool:
    """A whole-part category (of an objects or a joint model), not a function region."""
    return category.get("kind") == "object" or category.get("supercategory") == "part"


def num_classes(family: str) -> int:
    """Mask R-CNN ``num_classes`` for a family: its categories plus background."""
    return len(categories(family)) + 1
