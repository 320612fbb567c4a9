"""A family file with a mistake in it is refused when it is read, with one line that names
the file and the key (labels/family.py); a good one, built in or beside a part, still loads."""

import math
import shutil
from pathlib import Path

import pytest
import yaml

from funcbin.cli import main
from funcbin.errors import UserError
from funcbin.labels import taxonomy
from funcbin.labels.family import BUILTIN, BUILTIN_DIR, family_from_dict, read_family

ROOT = Path(__file__).resolve().parents[1]
FUNCTIONS = tuple(taxonomy.BY_NAME)


def _at(d: dict, path: str):
    """The container holding the last key of a dotted path (list items by index), and that key."""
    *head, last = path.split(".")
    for k in head:
        d = d[int(k)] if isinstance(d, list) else d[k]
    return d, int(last) if isinstance(d, list) else last


def _set(path: str, value):
    """A mutation: the value at ``path`` becomes ``value``."""
    def mutate(d: dict) -> None:
        node, key = _at(d, path)
        node[key] = value
    return mutate


def _append(path: str, value):
    def mutate(d: dict) -> None:
        node, key = _at(d, path)
        node[key].append(value)
    return mutate


def _hole_without_its_ring_class(d: dict) -> None:
    d["classes"]["action"].append("tiny")
    d["holes"].append("action_tiny")  # rings are big_end or small_end: no tiny hole can be


# (built-in file to start from, what is changed, the key the message must name)
CASES = [
    ("connecting_rod", _set("name", "rod2"), "name"),
    ("connecting_rod", _set("name", "my rod"), "name"),
    ("connecting_rod", _set("format", "funcbin-family/2"), "format"),
    ("connecting_rod", _set("hole_count", 2), "unknown key 'hole_count'"),
    ("connecting_rod", _set("directions_agree.0.2", "fifteen"), "directions_agree[0][2]"),
    ("connecting_rod", _set("directions_agree.0.2", math.nan), "directions_agree[0][2]"),
    ("connecting_rod", _set("directions_agree.1.2", math.inf), "directions_agree[1][2]"),
    ("connecting_rod", _set("directions_agree.0.2", -5.0), "directions_agree[0][2]"),
    ("connecting_rod", _set("directions_agree.0.2", 120), "directions_agree[0][2]"),
    ("connecting_rod", _set("directions_agree.0.2", True), "directions_agree[0][2]"),
    ("connecting_rod", _set("directions_agree.0", ["grasping", "action"]), "directions_agree[0]"),
    ("connecting_rod", _set("directions_agree.0.1", "action_big_end"), "directions_agree[0][1]"),
    ("connecting_rod", _append("directions_agree", ["action", "grasping", 10.0]),
     "directions_agree[2]"),
    ("bolt", _set("directions_agree.0.0", "action_assist"), "directions_agree[0][0]"),
    ("connecting_rod", _set("region_names.action", "{cls_action"), "region_names.action"),
    ("connecting_rod", _set("region_names.action_assist", "{klass}_ring"),
     "region_names.action_assist"),
    ("connecting_rod", _set("region_names.grasping", "{cls}_bar"), "region_names.grasping"),
    ("connecting_rod", _set("region_names.grasp", "bar"), "region_names.grasp"),
    ("connecting_rod", _set("region_names.grasping", 5), "region_names.grasping"),
    ("connecting_rod", _set("required_meta", 5), "required_meta"),
    ("connecting_rod", _append("required_meta", "clearance_m"), "required_meta[2]"),
    ("connecting_rod", _set("adjacent.0.1", "hole"), "adjacent[0][1]"),
    ("connecting_rod", _set("adjacent.0.1", "action_big_end"), "adjacent[0][1]"),
    ("connecting_rod", _append("adjacent", ["grasping", "grasping"]), "adjacent[1]"),
    ("connecting_rod", _append("adjacent", ["grasping", "action_assist"]), "adjacent[1]"),
    ("connecting_rod", _set("adjacent", "grasping"), "adjacent"),
    ("connecting_rod", _set("counts", []), "counts"),
    ("connecting_rod", _set("region_names", ""), "region_names"),
    ("connecting_rod", _set("counts.grasping", [-3, None]), "counts.grasping[0]"),
    ("connecting_rod", _set("counts.action_big_end", [2, 1]), "counts.action_big_end[1]"),
    ("connecting_rod", _set("counts.grasping", ["1", None]), "counts.grasping[0]"),
    ("connecting_rod", _set("counts.grasping", 1), "counts.grasping"),
    ("connecting_rod", _set("counts.grasping", [1.5, None]), "counts.grasping[0]"),
    ("connecting_rod", _set("counts.action", [1, 1]), "counts.action"),
    ("plate", _set("counts", {"grasping": [0, 0]}), "counts"),
    ("connecting_rod", _append("functions", "grasping"), "functions[3]"),
    ("connecting_rod", _append("functions", "hole"), "functions[3]"),
    ("connecting_rod", _set("functions", "grasping"), "functions"),
    ("connecting_rod", _append("classes.action", "big_end"), "classes.action[2]"),
    ("connecting_rod", _set("classes.action", "big_end"), "classes.action"),
    ("connecting_rod", _set("classes.action.0", "big end"), "classes.action[0]"),
    ("connecting_rod", _set("classes.hole", ["x"]), "classes.hole"),
    ("connecting_rod", _set("holes", ["action_assist_big_end"]), "holes[0]"),
    ("connecting_rod", _append("holes", "action_big_end"), "holes[2]"),
    ("connecting_rod", _set("holes", "action_big_end"), "holes"),
    ("bolt", _set("holes", ["action"]), "holes"),
    ("connecting_rod", _hole_without_its_ring_class, "holes[2]"),
    ("connecting_rod", _set("assembly_class", "crank"), "assembly_class"),
]


def _case_id(case) -> str:
    return f"{case[0]}-{case[2]}"


def _write(tmp_path: Path, base: str, mutate) -> Path:
    d = yaml.safe_load((BUILTIN_DIR / f"{base}.yaml").read_text())
    mutate(d)
    p = tmp_path / f"{base}.family.yaml"
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


@pytest.mark.parametrize("case", CASES, ids=[_case_id(c) for c in CASES])
def test_a_mistake_in_a_family_file_is_one_line_naming_file_and_key(tmp_path, case):
    base, mutate, key = case
    p = _write(tmp_path, base, mutate)
    with pytest.raises(UserError) as e:
        read_family(p, FUNCTIONS)
    msg = str(e.value)
    assert msg.startswith((f"{p}: {key}: ", f"{p}: {key}; ")), msg
    assert "\n" not in msg and len(msg) > len(f"{p}: {key}: ") + 10, msg


def test_a_key_given_twice_is_refused_not_silently_the_last(tmp_path):
    text = (BUILTIN_DIR / "plate.yaml").read_text()
    p = tmp_path / "plate.family.yaml"
    twice = "  grasping: [1, null]\n  grasping: [0, 0]\n"
    p.write_text(text.replace("  grasping: [1, null]\n", twice))
    with pytest.raises(UserError, match=r"family\.yaml: counts\.grasping: given twice \(line 9\)"):
        read_family(p, FUNCTIONS)


def test_the_message_names_the_functions_the_family_has(tmp_path):
    p = _write(tmp_path, "connecting_rod", _set("adjacent.0.1", "hole"))
    with pytest.raises(UserError) as e:
        read_family(p, FUNCTIONS)
    assert "'hole' is not one of this family's functions (grasping, action, action_assist)" \
        in str(e.value)


def test_rules_that_go_round_and_parallel_regions_of_one_function_load(tmp_path):
    """No rule is an order: a cycle of touching functions, both ways round, and every hole of a
    part parallel to every other (directions_agree of a function with itself) are rules."""
    def mutate(d):
        d["adjacent"] = [["grasping", "action_assist"], ["action_assist", "grasping"]]
        d["directions_agree"] += [["grasping", "action_assist", 15.0], ["action", "action", 5]]
    fam = read_family(_write(tmp_path, "connecting_rod", mutate), FUNCTIONS)
    assert fam.adjacent == (("grasping", "action_assist"), ("action_assist", "grasping"))
    assert fam.directions_agree[-1] == ("action", "action", 5.0)


@pytest.mark.parametrize("name", BUILTIN)
def test_built_in_families_load_and_travel_as_family_defs(name):
    fam = read_family(BUILTIN_DIR / f"{name}.yaml", FUNCTIONS)
    assert fam == taxonomy.FAMILIES[name]
    assert family_from_dict(fam.to_dict(), "dataset.json: family_defs", FUNCTIONS) == fam


def test_the_test_family_file_loads():
    fam = read_family(ROOT / "tests" / "data" / "families" / "tab.family.yaml", FUNCTIONS)
    assert fam.name == "tab" and fam.holes == ("action",)


@pytest.mark.parametrize("change, key", [
    (lambda d: d.update(name="tab2"), "name"),  # once a KeyError traceback
    (lambda d: d["counts"].update(grasping=[-3, None]), "counts.grasping[0]"),
])
def test_parts_check_with_a_bad_family_file_exits_2_with_one_line(tmp_path, capsys, change, key):
    shutil.copy(ROOT / "labels" / "parts" / "plate_A.ply", tmp_path / "plate.ply")
    d = yaml.safe_load((ROOT / "tests" / "data" / "families" / "tab.family.yaml").read_text())
    change(d)
    fam = tmp_path / "tab.family.yaml"
    fam.write_text(yaml.safe_dump(d))
    before = dict(taxonomy.FAMILIES)
    assert main(["parts", "check", str(tmp_path / "plate.ply"), "--family", "tab"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{fam}: {key}: " in err[0], err
    assert taxonomy.FAMILIES == before  # nothing half-registered


def test_a_family_file_that_is_not_text_is_one_line(tmp_path):
    p = tmp_path / "tab.family.yaml"
    p.write_bytes(b"\xff\xfeformat: funcbin-family/1\n")
    with pytest.raises(UserError, match=r"tab\.family\.yaml: cannot be read as a UTF-8 text file"):
        read_family(p, FUNCTIONS)
