"""A part family as data: ``<name>.family.yaml`` (format ``funcbin-family/1``).

A family names the functions its parts have, the region classes that refine a function
into categories of their own, its regions' names, the consistency rules (how many
regions of each category, which are holes, which functions touch, which directions
agree) and the region class that goes into assembly. The built-in families are files in
``labels/families/``; a new one is a file beside the part (``<family>.family.yaml``).
docs/labels.md "A family is a file".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from funcbin.errors import UserError

FAMILY_FORMAT = "funcbin-family/1"
FAMILY_SUFFIX = ".family.yaml"
BUILTIN_DIR = Path(__file__).resolve().parent / "families"
BUILTIN = ("connecting_rod", "bolt", "plate")  # in this order: category tables list them so
KEYS = ("format", "name", "functions", "classes", "region_names", "counts", "holes", "adjacent",
        "directions_agree", "required_meta", "assembly_class")


@dataclass(frozen=True)
class Family:
    """A part family: the functions its parts have and the region classes refining them.

    ``refined`` maps a function name to the region classes that split it (in rank
    order: rings take them by hole diameter, largest first); a function not named keeps
    one category. ``counts``: category -> (min, max or None) regions a part has.
    """

    name: str
    functions: tuple[str, ...]
    refined: tuple[tuple[str, tuple[str, ...]], ...] = ()
    region_names: tuple[tuple[str, str], ...] = ()
    counts: tuple[tuple[str, tuple[int, int | None]], ...] = ()
    holes: tuple[str, ...] = ()
    adjacent: tuple[tuple[str, str], ...] = ()
    directions_agree: tuple[tuple[str, str, float], ...] = ()
    required_meta: tuple[str, ...] = ()
    assembly_class: str | None = None
    source: str = field(default="", compare=False)  # the file it was read from

    def to_dict(self) -> dict:
        """The family file's content (a dataset, checkpoint or bundle carries it for a family
        that is not built in, so every later stage knows it without the file)."""
        return {"format": FAMILY_FORMAT, "name": self.name, "functions": list(self.functions),
                "classes": {f: list(c) for f, c in self.refined}, "region_names": dict(self.region_names),
                "counts": {k: list(v) for k, v in self.counts}, "holes": list(self.holes),
                "adjacent": [list(x) for x in self.adjacent], "directions_agree": [list(x) for x in self.directions_agree],
                "required_meta": list(self.required_meta), "assembly_class": self.assembly_class}

    def classes_of(self, function: str) -> tuple[str, ...]:
        return dict(self.refined).get(function, ())

    def region_name(self, key: str, region_class: str | None) -> str:
        """The name of a region of function ``key`` (or ``"hole"``) and its class."""
        return dict(self.region_names).get(key, key).format(cls=region_class)

    def class_rank(self, region_class: str | None) -> int:
        """Order of a region class among the family's (unrefined regions last)."""
        ranks = [c for _, cs in self.refined for c in cs]
        return ranks.index(region_class) if region_class in ranks else len(ranks)


def _pairs(d: dict, key: str, where: str, width: int) -> tuple:
    v = d.get(key) or []
    if not isinstance(v, list) or not all(isinstance(x, list) and len(x) == width for x in v):
        raise UserError(f"{where}: {key} must be a list of [{', '.join(['a', 'b', 'deg'][:width])}] entries")
    return tuple(tuple(x) for x in v)


def family_from_dict(d: dict, where: str, function_names: tuple[str, ...]) -> Family:
    """A Family from a parsed file; bad content raises UserError naming ``where`` and the key."""
    if not isinstance(d, dict) or d.get("format") != FAMILY_FORMAT:
        raise UserError(f"{where}: format must be {FAMILY_FORMAT!r} (a family file, docs/labels.md)")
    unknown = sorted(set(d) - set(KEYS))
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r}; a family file has {', '.join(KEYS)}")
    name = d.get("name")
    if not isinstance(name, str) or not name.isidentifier():
        raise UserError(f"{where}: name must be a word (letters, digits, _), got {name!r}")
    fns = d.get("functions")
    if not isinstance(fns, list) or not fns or any(f not in function_names for f in fns):
        raise UserError(f"{where}: functions must list some of {', '.join(function_names)}, got {fns!r}")
    fns = tuple(f for f in function_names if f in fns)  # taxonomy order
    classes = d.get("classes") or {}
    if not isinstance(classes, dict) or any(f not in fns or not isinstance(c, list) or not c for f, c in classes.items()):
        raise UserError(f"{where}: classes maps a function of the family to a list of region classes")
    refined = tuple((f, tuple(str(c) for c in classes[f])) for f in fns if f in classes)
    cats = [f if f not in classes else f"{f}_{c}" for f in fns for c in (classes.get(f) or [None])]
    counts = d.get("counts") or {c: [0, None] for c in cats}
    if not isinstance(counts, dict):
        raise UserError(f"{where}: counts maps a category to [min, max]")
    for cat, mm in counts.items():
        if cat not in cats or not isinstance(mm, list) or len(mm) != 2 or not isinstance(mm[0], int) \
                or not (mm[1] is None or isinstance(mm[1], int) and mm[1] >= mm[0]):
            raise UserError(f"{where}: counts.{cat}: a category of the family ({', '.join(cats)}) -> [min, max or null]")
    holes = tuple(d.get("holes") or ())
    if any(h not in cats or not h.startswith("action") for h in holes):
        raise UserError(f"{where}: holes lists action categories of the family ({', '.join(c for c in cats if c.startswith('action_') or c == 'action')})")
    agree = _pairs(d, "directions_agree", where, 3)
    assembly = d.get("assembly_class")
    if assembly is not None and assembly not in dict(refined).get("action", ()):
        raise UserError(f"{where}: assembly_class {assembly!r} is not a region class of action ({dict(refined).get('action', ())})")
    names = d.get("region_names") or {}
    if not isinstance(names, dict) or any(not isinstance(v, str) for v in names.values()):
        raise UserError(f"{where}: region_names maps a function (or hole) to a name pattern")
    return Family(name, fns, refined, tuple(sorted(names.items())), tuple((c, (counts[c][0], counts[c][1])) for c in cats if c in counts),
                  holes, _pairs(d, "adjacent", where, 2), tuple((a, b, float(x)) for a, b, x in agree),
                  tuple(d.get("required_meta") or ()), assembly, str(where))


def read_family(path: str | Path, function_names: tuple[str, ...]) -> Family:
    from funcbin.config import load_yaml

    return family_from_dict(load_yaml(path), str(path), function_names)
