"""A part family as data: ``<name>.family.yaml`` (format ``funcbin-family/1``).

A family names the functions its parts have, the region classes that refine a function
into categories of their own, its regions' names, the consistency rules (how many
regions of each category, which are holes, which functions touch, which directions
agree) and the region class that goes into assembly. The built-in families are files in
``labels/families/``; a new one is a file beside the part (``<family>.family.yaml``).
docs/labels.md "A family is a file".
"""

from __future__ import annotations

import math
import string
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


def _fail(where: str, key: str, what: str) -> UserError:
    return UserError(f"{where}: {key}: {what}")


def _show(v: object) -> str:
    """A value as the file gave it, on one line and short."""
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _given(d: dict, key: str, default: object) -> object:
    """``d[key]``, or ``default`` where the file leaves it out or null (an empty text or a
    list where a mapping belongs stays, to be refused by its check)."""
    v = d.get(key)
    return default if v is None else v


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _is_whole(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _names(v: object, key: str, where: str, allowed: tuple[str, ...] | None, what: str,
           among: str = "") -> tuple:
    """``v`` as a tuple of distinct strings (each of ``allowed``, called ``among``, when
    given); None is ()."""
    if v is None:
        return ()
    if not isinstance(v, list):
        raise _fail(where, key, f"must be a list of {what}, got {_show(v)}")
    for i, x in enumerate(v):
        if not isinstance(x, str) or not x:
            raise _fail(where, f"{key}[{i}]", f"must be a name ({what}), got {_show(x)}")
        if allowed is not None and x not in allowed:
            raise _fail(where, f"{key}[{i}]", f"{x!r} is not one of {among or 'the ' + what} "
                        f"({', '.join(allowed) or 'none'})")
        if x in v[:i]:
            raise _fail(where, f"{key}[{i}]", f"{x!r} is listed twice; list it once")
    return tuple(v)


def _functions(d: dict, where: str, function_names: tuple[str, ...]) -> tuple[str, ...]:
    fns = _names(d.get("functions"), "functions", where, function_names, "functions",
                 "the functions funcbin knows")
    if not fns:
        raise _fail(where, "functions", f"list the functions its parts have (some of "
                    f"{', '.join(function_names)})")
    return tuple(f for f in function_names if f in fns)  # taxonomy order


def _classes(d: dict, where: str, fns: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    classes = _given(d, "classes", {})
    if not isinstance(classes, dict):
        raise _fail(where, "classes", f"must map a function to a list of region classes, "
                    f"got {_show(classes)}")
    out = {}
    for f, cs in classes.items():
        if f not in fns:
            raise _fail(where, f"classes.{f}", f"{f!r} is not one of this family's functions "
                        f"({', '.join(fns)})")
        out[f] = _names(cs, f"classes.{f}", where, None, "region classes")
        if not out[f]:
            raise _fail(where, f"classes.{f}", "list its region classes, or drop the key")
        for i, c in enumerate(out[f]):
            if not c.isidentifier():
                raise _fail(where, f"classes.{f}[{i}]", f"a region class is a word (letters, "
                            f"digits, _), got {c!r}")
    return out


def _counts(d: dict, where: str, cats: list[str]) -> dict[str, tuple[int, int | None]]:
    counts = _given(d, "counts", {})
    if counts == {}:  # every category any number of times
        counts = {c: [0, None] for c in cats}
    if not isinstance(counts, dict):
        raise _fail(where, "counts", f"must map a category to [min, max or null], "
                    f"got {_show(counts)}")
    out = {}
    for cat, mm in counts.items():
        key = f"counts.{cat}"
        if cat not in cats:
            raise _fail(where, key, f"{cat!r} is not a category of this family ({', '.join(cats)})")
        if not isinstance(mm, list) or len(mm) != 2:
            raise _fail(where, key, f"must be [min, max or null], got {_show(mm)}")
        lo, hi = mm
        if not _is_whole(lo) or lo < 0:
            raise _fail(where, f"{key}[0]", f"the least number of regions is a whole number >= 0, "
                        f"got {_show(lo)}")
        if hi is not None and (not _is_whole(hi) or hi < lo):
            raise _fail(where, f"{key}[1]", f"the most regions is a whole number >= {lo} (the "
                        f"least) or null (no most), got {_show(hi)}")
        out[cat] = (lo, hi)
    if not any(hi is None or hi > 0 for _, hi in out.values()):
        raise _fail(where, "counts", "no category allows a region, so no part can be of this "
                    "family; give one a max above 0 (or null)")
    return out


def _holes(d: dict, where: str, fns: tuple, classes: dict, cat_fn: dict) -> tuple[str, ...]:
    actions = [c for c, f in cat_fn.items() if f == "action"]
    holes = _names(d.get("holes"), "holes", where, tuple(actions), "action categories",
                   "this family's action categories")
    if holes and "action_assist" not in fns:
        raise _fail(where, "holes", "a hole lies inside an action_assist ring, and this family "
                    "has no action_assist; add it to functions or drop holes")
    rings = classes.get("action_assist", ())
    for i, h in enumerate(holes):
        cls = h[len("action_"):] if h != "action" else None
        if cls is not None and cls not in rings:
            raise _fail(where, f"holes[{i}]", f"a hole takes its ring's class and action_assist "
                        f"has no class {cls!r} ({', '.join(rings) or 'none'}); add it to "
                        f"classes.action_assist")
    return holes


def _pair(x: object, key: str, where: str, fns: tuple[str, ...], width: int) -> tuple:
    shape = "[function, function]" if width == 2 else "[function, function, degrees]"
    if not isinstance(x, list) or len(x) != width:
        raise _fail(where, key, f"must be {shape}, got {_show(x)}")
    for j in range(2):
        if x[j] not in fns:
            raise _fail(where, f"{key}[{j}]", f"{_show(x[j])} is not one of this family's "
                        f"functions ({', '.join(fns)}); rules name functions, not categories")
    return tuple(x)


def _adjacent(d: dict, where: str, fns: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    v = _given(d, "adjacent", [])
    if not isinstance(v, list):
        raise _fail(where, "adjacent", f"must be a list of [function, function], got {_show(v)}")
    out: list[tuple] = []
    for i, x in enumerate(v):
        a, b = _pair(x, f"adjacent[{i}]", where, fns, 2)
        if a == b:
            raise _fail(where, f"adjacent[{i}]", f"pairs {a} with itself: a region always "
                        "touches itself, so the rule checks nothing; name two functions")
        if (a, b) in out:
            raise _fail(where, f"adjacent[{i}]", f"repeats adjacent[{out.index((a, b))}]; "
                        "list each pair once")
        out.append((a, b))
    return tuple(out)


def _directions(d: dict, where: str, fns: tuple[str, ...]) -> tuple[tuple[str, str, float], ...]:
    v = _given(d, "directions_agree", [])
    if not isinstance(v, list):
        raise _fail(where, "directions_agree", f"must be a list of [function, function, "
                    f"degrees], got {_show(v)}")
    out: list[tuple] = []
    for i, x in enumerate(v):
        a, b, deg = _pair(x, f"directions_agree[{i}]", where, fns, 3)
        if not _is_number(deg) or not math.isfinite(deg) or not 0 < deg <= 90:
            raise _fail(where, f"directions_agree[{i}][2]", f"the angle is degrees, above 0 and "
                        f"at most 90 (two directions are at most 90 apart), got {_show(deg)}")
        seen = [j for j, (p, q, _) in enumerate(out) if {p, q} == {a, b}]
        if seen:
            raise _fail(where, f"directions_agree[{i}]", f"repeats directions_agree[{seen[0]}] "
                        "(the angle is the same either way round); keep one")
        out.append((a, b, float(deg)))
    return tuple(out)


def _region_names(d: dict, where: str, function_names: tuple, classes: dict) -> dict:
    names = _given(d, "region_names", {})
    if not isinstance(names, dict):
        raise _fail(where, "region_names", f"must map a function (or hole) to a name pattern, "
                    f"got {_show(names)}")
    keys = (*function_names, "hole")
    for k, pattern in names.items():
        key = f"region_names.{k}"
        if k not in keys:
            raise _fail(where, key, f"{k!r} is not a function or hole ({', '.join(keys)})")
        if not isinstance(pattern, str):
            raise _fail(where, key, f"must be a name pattern (text), got {_show(pattern)}")
        try:
            fields = [(f, spec, conv) for _, f, spec, conv in string.Formatter().parse(pattern)
                      if f is not None]
        except ValueError as e:
            raise _fail(where, key, f"{pattern!r} is not a name pattern ({e}); write {{cls}} for "
                        "the region class, {{ and }} for a brace") from None
        if any(field != ("cls", "", None) for field in fields):
            raise _fail(where, key, f"{pattern!r}: the one placeholder a pattern may hold is "
                        "{cls} (the region class)")
        refined = bool(classes.get("action_assist" if k == "hole" else k))
        if fields and not refined:
            raise _fail(where, key, f"{pattern!r} names {{cls}} but {k} regions have no region "
                        "class here (classes); write a plain name")
        if not pattern.replace("{cls}", "x").strip():
            raise _fail(where, key, "gives an empty region name; write a name")
    return names


def _expected_name(path: Path) -> str:
    n = path.name
    return n[: -len(FAMILY_SUFFIX)] if n.endswith(FAMILY_SUFFIX) else path.stem


def _duplicate_key(text: str) -> tuple[str, int] | None:
    """The first mapping key given twice in a YAML text (its key path, its line), else None:
    yaml.safe_load keeps the last silently, which would hide a rule."""
    import yaml

    todo, seen = [(yaml.compose(text), "")], set()
    while todo:
        node, path = todo.pop()
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.MappingNode):
            keys: set = set()
            for k, v in node.value:
                name = str(getattr(k, "value", k))
                if (k.tag, name) in keys:
                    return f"{path}{name}", k.start_mark.line + 1
                keys.add((k.tag, name))
                todo.append((v, f"{path}{name}."))
        elif isinstance(node, yaml.SequenceNode):
            todo.extend((v, f"{path.rstrip('.')}[{i}].") for i, v in enumerate(node.value))
    return None


def family_from_dict(d: dict, where: str, function_names: tuple[str, ...],
                     file_name: str | None = None) -> Family:
    """A Family from a parsed file; bad content raises a one-line UserError
    ``"<where>: <key>: what is wrong; what to do"``.

    Rules are checked against the family's own functions and categories: unknown names,
    names listed twice, wrong types, negative or non-finite numbers. ``adjacent`` [a, b]
    (every b region touches an a region) may not pair a function with itself (that holds
    always); ``directions_agree`` may (every region of it parallel to every other, e.g. a
    part's holes) but may not name one pair twice, either way round. No rule is an order,
    so rules that go round in a cycle are allowed. ``file_name``: the name the file gives
    the family (``tab`` for ``tab.family.yaml``); a ``name:`` that differs is refused, as
    funcbin finds a family by its file's name and would otherwise register another.
    """
    if not isinstance(d, dict) or d.get("format") != FAMILY_FORMAT:
        got = _show(d.get("format")) if isinstance(d, dict) else "no mapping"
        raise _fail(where, "format", f"must be {FAMILY_FORMAT!r}, got {got} (a family file, "
                    "docs/labels.md)")
    unknown = sorted(str(k) for k in d if k not in KEYS)
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r}; a family file has {', '.join(KEYS)}")
    name = d.get("name")
    if not isinstance(name, str) or not name.isidentifier():
        raise _fail(where, "name", f"must be a word (letters, digits, _), got {_show(name)}")
    if file_name is not None and name != file_name:
        raise _fail(where, "name", f"{name!r} differs from the file's name {file_name!r} "
                    f"(funcbin finds family X as X{FAMILY_SUFFIX}); write name: {file_name}, or "
                    f"rename the file {name}{FAMILY_SUFFIX}")
    fns = _functions(d, where, function_names)
    classes = _classes(d, where, fns)
    cat_fn = {f if f not in classes else f"{f}_{c}": f for f in fns for c in classes.get(f, [None])}
    cats = list(cat_fn)
    counts = _counts(d, where, cats)
    holes = _holes(d, where, fns, classes, cat_fn)
    assembly = d.get("assembly_class")
    if assembly is not None and assembly not in classes.get("action", ()):
        raise _fail(where, "assembly_class", f"{_show(assembly)} is not a region class of action "
                    f"({', '.join(classes.get('action', ())) or 'it has none: see classes'})")
    names = _region_names(d, where, function_names, classes)
    meta = _names(d.get("required_meta"), "required_meta", where, None, "meta keys")
    return Family(name, fns, tuple((f, classes[f]) for f in fns if f in classes),
                  tuple(sorted(names.items())), tuple((c, counts[c]) for c in cats if c in counts),
                  holes, _adjacent(d, where, fns), _directions(d, where, fns), meta, assembly,
                  str(where))


def read_family(path: str | Path, function_names: tuple[str, ...]) -> Family:
    """The family file ``path`` (``<name>.family.yaml``, a built-in ``<name>.yaml``)."""
    from funcbin.config import load_yaml

    path = Path(path)
    try:
        d = load_yaml(path)
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:  # load_yaml lets these through
        raise UserError(f"{path}: cannot be read as a UTF-8 text file ({e}); save it as "
                        "UTF-8") from None
    dup = _duplicate_key(text)
    if dup:
        raise _fail(str(path), dup[0], f"given twice (line {dup[1]}); keep one")
    return family_from_dict(d, str(path), function_names, _expected_name(path))
