"""Trial rows -> the paper's Table 1 and Table 2 as markdown, a CSV, a picture of a few trials.

Pure functions from rows (dicts, one a trial) to text; files go through funcbin.io.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from assembly.trial import GRIP_PHASES, REASONS

CSV_FIELDS = ("rod", "trial", "method", "scene", "frame", "parts", "estimate_part", "success",
              "reason", "grasped_part", "target_part", "target_hole", "hole_depth_m",
              "hole_offset_m", "hole_tilt_deg", "hover_offset_m", "hover_tilt_deg", "sim_time_s",
              *(f"grip_{ph}_{u}" for ph in GRIP_PHASES for u in ("mm", "deg")),
              "a_est_mm", "a_hover_mm", "look_mm", "attempts", "refused", "reasons", "detail", "note")

METHOD_TITLES = {
    "baseline": "Without function (object recognition + Graspability + hole detection)",
    "fc_or": "With function (ours: FC + OR)",
    "fc": "FC only (w3 = 0)",
    "or": "OR only (w1 = w2 = 0, w3 = 1)",
    "gt": "True G and A (no clutter check)",
}


def rates(rows: list[dict], rods: list[str], methods: list[str]) -> dict:
    """{method: {rod: (successes, trials)}}."""
    out = {m: {r: [0, 0] for r in rods} for m in methods}
    for row in rows:
        if row["method"] not in out or row["rod"] not in out[row["method"]]:
            continue
        c = out[row["method"]][row["rod"]]
        c[0] += int(row["success"])
        c[1] += 1
    return {m: {r: tuple(v) for r, v in d.items()} for m, d in out.items()}


def _pct(s: int, n: int) -> str:
    return "–" if n == 0 else f"{100.0 * s / n:.1f}% ({s}/{n})"


def _mean(d: dict) -> str:
    vals = [s / n for s, n in d.values() if n]
    return "–" if not vals else f"{100.0 * float(np.mean(vals)):.1f}%"


def mean_rate(rows: list[dict], rods: list[str], method: str) -> float | None:
    """Mean over rods of the success rate of ``method`` (None without trials)."""
    d = rates(rows, rods, [method])[method]
    vals = [s / n for s, n in d.values() if n]
    return float(np.mean(vals)) if vals else None


def _label(rod: str) -> str:
    return rod.replace("_", " ")


def table1(rows: list[dict], rods: list[str], methods: list[str]) -> str:
    """Rods as rows, baseline and ours as columns (the paper's Table 1)."""
    cols = [m for m in ("baseline", "fc_or", "gt") if m in methods]
    if not cols:
        return ""
    r = rates(rows, rods, cols)
    lines = ["| | " + " | ".join(METHOD_TITLES[m] for m in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for rod in rods:
        lines.append(f"| {_label(rod)} | " + " | ".join(_pct(*r[m][rod]) for m in cols) + " |")
    lines.append("| Mean | " + " | ".join(_mean(r[m]) for m in cols) + " |")
    return "\n".join(lines)


def table2(rows: list[dict], rods: list[str], methods: list[str]) -> str:
    """The eq. 2 ablation: FC + OR, FC only, OR only (the paper's Table 2)."""
    flags = {"fc_or": ("✓", "✓"), "fc": ("✓", ""), "or": ("", "✓")}
    ms = [m for m in ("fc_or", "fc", "or") if m in methods]
    if not ms:
        return ""
    r = rates(rows, rods, ms)
    lines = ["| Functional consistency | Object recognition | " + " | ".join(_label(x) for x in rods)
             + " | Mean |", "|---|---|" + "---|" * (len(rods) + 1)]
    for m in ms:
        fc, orr = flags[m]
        lines.append(f"| {fc} | {orr} | " + " | ".join(_pct(*r[m][rod]) for rod in rods)
                     + f" | {_mean(r[m])} |")
    return "\n".join(lines)


def failures(rows: list[dict], methods: list[str]) -> str:
    """Failure reasons per method (counts over all rods; a retried trial counts its last
    attempt's reason), with the successes at the first attempt and the attempts made."""
    used = [x for x in REASONS if any(r["reason"] == x for r in rows)]
    lines = ["| method | trials | success | at 1st attempt | attempts | "
             + " | ".join(x.replace("_", " ") for x in used) + " |",
             "|---|---|---|---|---|" + "---|" * len(used)]
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        ok = sum(int(r["success"]) for r in rs)
        first = sum(int(r["success"]) and int(r.get("attempts", 1)) == 1 for r in rs)
        tries = sum(int(r.get("attempts", 1)) for r in rs)
        lines.append(f"| {m} | {len(rs)} | {ok} | {first} | {tries} | "
                     + " | ".join(str(sum(r["reason"] == x for r in rs)) for x in used) + " |")
    return "\n".join(lines)


def markdown(rows: list[dict], rods: list[str], methods: list[str], header: str) -> str:
    parts = [header, ""]
    t1, t2 = table1(rows, rods, methods), table2(rows, rods, methods)
    if t1:
        parts += ["## Table 1: success rate of assembly (connecting rods)", "", t1, ""]
    if t2:
        parts += ["## Table 2: ablation of eq. 2", "", t2, ""]
    parts += ["## Failure reasons", "", failures(rows, methods), ""]
    return "\n".join(parts)


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_FIELDS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})
    return buf.getvalue()


def picture(pictures: list, rows: list[dict], methods: list[str]) -> np.ndarray | None:
    """A grid (BGR uint8): one row per pictured trial and method, grasp and insertion side by
    side, each captioned with rod, trial, method and outcome."""
    import cv2

    outcome = {(r["rod"], r["trial"], r["method"]): r for r in rows}
    tiles = []
    for job, imgs in pictures:
        for m in methods:
            pair = [imgs.get(f"{m}/grasp"), imgs.get(f"{m}/insert")]
            if all(p is None for p in pair):
                continue
            h, w = next(p for p in pair if p is not None).shape[:2]
            pair = [np.zeros((h, w, 3), np.uint8) if p is None else p[:, :, ::-1].copy() for p in pair]
            r = outcome.get((job.rod, job.trial, m), {})
            text = f"{job.rod} #{job.trial} {m}: " + ("success" if r.get("success") else r.get("reason", "?"))
            row = np.concatenate(pair, axis=1)
            cv2.putText(row, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2, cv2.LINE_AA)
            cv2.putText(row, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(row)
    if not tiles:
        return None
    return np.concatenate(tiles, axis=0)
