"""Estimates against a dataset's ground truth (scene.json holes, function/instance maps).

Per frame, of the chosen candidate:

- ``a_err_mm``: distance from A to the nearest *assembly hole* of the frame, taken at
  the centre of the hole's top face (the face toward the camera: the centre of the
  ring's inner circle there, which is what the estimator measures; scene.json gives
  the mid-bore centre, so the top is ``centre - axis * depth / 2`` with the bore length
  from the part's labels). Assembly hole: the part's ``meta["assembly_region"]``, else
  the hole categories of ``action_classes``. A part whose assembly region is a peg (a
  bolt's shank, ``labels.geometry.assembly_peg``): the nearest peg's tip on its axis,
  from each part's pose, the peg's radius for ``same_part``.
- ``a_lat_mm``: distance from A to that hole's (or peg's) axis (what insertion needs;
  independent of the bore length).
- ``g_on_grasping``: the function map at G's pixel is a grasping category.
- ``same_part``: G's pixel lies on the part that owns that hole, and A is within the
  hole's radius of it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from funcbin.depth import project
from funcbin.labels import taxonomy

log = logging.getLogger(__name__)


def _part_info(scene_json: dict, dataset: Path) -> tuple[str | None, dict[str, float], str | None, object]:
    """(family, {hole region name: bore length m}, assembly region name, its Peg or None)
    of the scene's part, from its labels (``meta["assembly_region"]`` names the hole to
    assemble, or the peg)."""
    from funcbin.datagen.io import resolve_part_file
    from funcbin.errors import UserError

    name = scene_json.get("part_file") or ""
    p = resolve_part_file(name, dataset)
    if p is not None:
        try:
            from funcbin.labels import load_part

            part = load_part(p)
        except (UserError, OSError) as e:
            log.warning("%s: cannot read the part (%s); A is compared at mid-bore", p, e)
            return None, {}, None, None
        from funcbin.labels.geometry import assembly_peg

        depths = {r.name: float(r.hole.depth_m) for r in part.regions if r.hole is not None}
        peg = assembly_peg(part)
        return part.family, depths, part.meta.get("assembly_region"), peg[1] if peg else None
    log.warning("%s: part file not found; A is compared at mid-bore", name or "scene.json part_file")
    return None, {}, None, None


def assembly_categories(family: str | None, action_classes: list[str] | None) -> set[int] | None:
    """COCO category ids of the holes to assemble; None = every hole. ``action_classes``
    None: the family's ``assembly_class``."""
    if action_classes is None and family in taxonomy.FAMILIES:
        cls = taxonomy.FAMILIES[family].assembly_class
        action_classes = [cls] if cls else []
    if family is None or not action_classes or not taxonomy.FAMILIES[family].classes_of("action"):
        return None
    return {taxonomy.category_id(family, "action", c) for c in action_classes}


def frame_truth(frame: dict, dataset: Path, action_classes: list[str] | None) -> dict:
    """Ground truth of one frame for ``score_candidate``: holes (top centres, axes, radii,
    owner part ids), the grasping category ids and the maps."""
    sj = frame["scene"]
    family, depths, assembly_region, peg = _part_info(sj, dataset)
    keep = assembly_categories(family, action_classes)
    removed = set(int(k) for k in frame["frame"].get("removed", []))
    holes = []
    for p in frame["frame"].get("parts", []):
        if int(p["id"]) in removed:
            continue
        if peg is not None:  # the peg's tip and axis, where the part lies
            T = np.asarray(p["T_cam_part"], dtype=np.float64)
            holes.append({"part": int(p["id"]), "top": T[:3, :3] @ peg.centre + T[:3, 3],
                          "axis": T[:3, :3] @ peg.axis, "radius": peg.diameter_m / 2})
            continue
        for h in p.get("holes", []):
            if assembly_region is not None:
                if h.get("region") != assembly_region:
                    continue
            elif keep is not None and int(h["category_id"]) not in keep:
                continue
            c = np.asarray(h["centre_cam"], dtype=np.float64)
            a = np.asarray(h["axis_cam"], dtype=np.float64)
            a = a / np.linalg.norm(a)
            away = a if a[2] > 0 else -a
            top = c - away * depths.get(h.get("region", ""), 0.0) / 2
            holes.append({"part": int(p["id"]), "top": top, "axis": a, "radius": h["diameter_m"] / 2})
    grasp_ids = set()
    for fam in taxonomy.FAMILIES:
        if family in (None, fam) and "grasping" in taxonomy.FAMILIES[fam].functions:
            grasp_ids.add(taxonomy.category_id(fam, "grasping", None))
    return {
        "holes": holes,
        "grasp_ids": grasp_ids,
        "instance": np.asarray(frame["instance"]),
        "function": np.asarray(frame["function"]),
        "K": np.asarray(frame["K"], dtype=np.float64),
    }


def score_candidate(c: dict, truth: dict) -> dict:
    """Metrics of one candidate (the estimate JSON's) against ``frame_truth``."""
    inst, fn, K = truth["instance"], truth["function"], truth["K"]
    g = np.asarray(c["G"]["position_cam"], dtype=np.float64)
    a = np.asarray(c["A"]["position_cam"], dtype=np.float64)
    u, v = project(g[None], K)[0]
    h, w = inst.shape
    row, col = int(np.floor(v)), int(np.floor(u))
    inside = 0 <= row < h and 0 <= col < w
    g_part = int(inst[row, col]) if inside else 0
    out = {
        "g_part": g_part,
        "g_on_grasping": bool(inside and g_part > 0 and int(fn[row, col]) in truth["grasp_ids"]),
        "a_err_mm": None,
        "a_lat_mm": None,
        "a_part": None,
        "same_part": False,
    }
    if truth["holes"]:
        d = [float(np.linalg.norm(a - hl["top"])) for hl in truth["holes"]]
        k = int(np.argmin(d))
        hl = truth["holes"][k]
        q = a - hl["top"]
        lat = float(np.linalg.norm(q - (q @ hl["axis"]) * hl["axis"]))
        out.update(a_err_mm=1e3 * d[k], a_lat_mm=1e3 * lat, a_part=hl["part"])
        out["same_part"] = bool(g_part > 0 and hl["part"] == g_part and d[k] <= hl["radius"])
    return out


def summarise(rows: list[dict]) -> dict:
    """Rates over the frames with an estimate (chosen candidates)."""
    done = [r for r in rows if r.get("metrics")]
    m = [r["metrics"] for r in done]
    errs = [x["a_err_mm"] for x in m if x["a_err_mm"] is not None]
    lats = [x["a_lat_mm"] for x in m if x["a_lat_mm"] is not None]

    def rate(vals):
        return float(np.mean(vals)) if vals else None

    return {
        "frames": len(rows),
        "estimated": len(done),
        "a_err_median_mm": float(np.median(errs)) if errs else None,
        "a_within_5mm": rate([e <= 5.0 for e in errs]),
        "a_lateral_within_5mm": rate([e <= 5.0 for e in lats]),
        "g_on_grasping": rate([x["g_on_grasping"] for x in m]),
        "same_part": rate([x["same_part"] for x in m]),
    }


def markdown_table(summaries: dict[str, dict], masks: str) -> str:
    """One row a method: the figures of ``summarise``."""

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f} %"

    def mm(x):
        return "n/a" if x is None else f"{x:.2f}"

    lines = [
        f"| method ({masks} masks) | frames | with estimate | A error median (mm) | A ≤ 5 mm "
        "| A axis offset ≤ 5 mm | G on grasping region | G and A on one part |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in summaries.items():
        lines.append(
            f"| {name} | {s['frames']} | {s['estimated']} | {mm(s['a_err_median_mm'])} | "
            f"{pct(s['a_within_5mm'])} | {pct(s['a_lateral_within_5mm'])} | "
            f"{pct(s['g_on_grasping'])} | {pct(s['same_part'])} |"
        )
    return "\n".join(lines) + "\n"
