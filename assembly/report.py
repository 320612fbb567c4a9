"""Trial rows -> the paper's Table 1 and Table 2 as markdown, a CSV, a picture of a few trials.

Pure functions from rows (dicts, one a trial) to text; files go through funcbin.io.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from funcbin.assembly.trial import GRIP_PHASES, REASONS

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


# the paper's Tables 1 and 2 (percent, 50 trials a rod a method, one attempt each)
PAPER = {
    "baseline": {"rod_A": 40.0, "rod_B": 34.0, "rod_C": 38.0, "rod_D": 34.0, "mean": 36.5},
    "fc_or": {"rod_A": 86.0, "rod_B": 78.0, "rod_C": 88.0, "rod_D": 74.0, "mean": 81.5},
    "fc": {"rod_A": 78.0, "rod_B": 74.0, "rod_C": 80.0, "rod_D": 78.0, "mean": 77.5},
    "or": {"rod_A": 78.0, "rod_B": 74.0, "rod_C": 76.0, "rod_D": 78.0, "mean": 76.5},
}


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a rate ``successes / n`` (0 <= low <= high <= 1)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, float(mid - half)), min(1.0, float(mid + half))


def first_attempt(row: dict) -> bool:
    """Success at the first attempt, as the paper counts: one estimate, one grasp (a path the
    planner refused before the arm moved does not count as an attempt)."""
    return bool(int(row["success"])) and int(row.get("attempts", 1) or 1) == 1


def rates(rows: list[dict], rods: list[str], methods: list[str], first: bool = False) -> dict:
    """{method: {rod: (successes, trials)}}; ``first``: successes at the first attempt only."""
    out = {m: {r: [0, 0] for r in rods} for m in methods}
    for row in rows:
        if row["method"] not in out or row["rod"] not in out[row["method"]]:
            continue
        c = out[row["method"]][row["rod"]]
        c[0] += int(first_attempt(row) if first else int(row["success"]))
        c[1] += 1
    return {m: {r: tuple(v) for r, v in d.items()} for m, d in out.items()}


def _pct(s: int, n: int) -> str:
    if n == 0:
        return "–"
    lo, hi = wilson(s, n)
    return f"{100.0 * s / n:.1f} % [{100 * lo:.0f}–{100 * hi:.0f}] ({s}/{n})"


def _pooled(d: dict) -> tuple[int, int]:
    return sum(s for s, _ in d.values()), sum(n for _, n in d.values())


def _mean(d: dict) -> str:
    """The mean over rods (the paper's "Mean"), with the interval of the pooled trials."""
    vals = [s / n for s, n in d.values() if n]
    if not vals:
        return "–"
    s, n = _pooled(d)
    lo, hi = wilson(s, n)
    return f"**{100.0 * float(np.mean(vals)):.1f} %** [{100 * lo:.0f}–{100 * hi:.0f}] (n = {n})"


def mean_rate(rows: list[dict], rods: list[str], method: str, first: bool = False) -> float | None:
    """Mean over rods of the success rate of ``method`` (None without trials)."""
    d = rates(rows, rods, [method], first)[method]
    vals = [s / n for s, n in d.values() if n]
    return float(np.mean(vals)) if vals else None


def _label(rod: str) -> str:
    return rod.replace("_", " ")


def _paper(m: str, key: str) -> str:
    v = PAPER.get(m, {}).get(key)
    return "–" if v is None else f"{v:g} %"


def of_paper(rods: list[str]) -> bool:
    """Whether ``rods`` are the paper's parts (its connecting rods), so its figures stand beside."""
    return any(rod in PAPER["fc_or"] for rod in rods)


def table1(rows: list[dict], rods: list[str], methods: list[str]) -> str:
    """Rods as rows; for baseline and ours: the first-attempt rate with its interval, the
    rate with the robot's retries, and the paper's figure (the paper's Table 1; for parts
    the paper did not try, no paper column)."""
    cols = [m for m in ("baseline", "fc_or", "gt") if m in methods]
    if not cols:
        return ""
    r1, ra = rates(rows, rods, cols, first=True), rates(rows, rods, cols)
    paper = {m for m in cols if m in PAPER and of_paper(rods)}
    head = [f"{METHOD_TITLES[m]}: 1st attempt | with retries | paper" if m in paper
            else f"{METHOD_TITLES[m]}: 1st attempt | with retries" for m in cols]
    lines = ["| | " + " | ".join(head) + " |",
             "|---|" + "".join("---|---|---|" if m in paper else "---|---|" for m in cols)]

    def cells(m, rod):
        c = [_pct(*r1[m][rod]), _pct(*ra[m][rod])]
        return c + [_paper(m, rod)] if m in paper else c

    for rod in rods:
        lines.append(f"| {_label(rod)} | " + " | ".join(" | ".join(cells(m, rod)) for m in cols) + " |")
    means = [" | ".join([_mean(r1[m]), _mean(ra[m])] + ([_paper(m, "mean")] if m in paper else []))
             for m in cols]
    lines.append("| Mean | " + " | ".join(means) + " |")
    return "\n".join(lines)


def table2(rows: list[dict], rods: list[str], methods: list[str]) -> str:
    """The eq. 2 ablation at the first attempt, the paper's figure under each (Table 2)."""
    flags = {"fc_or": ("✓", "✓"), "fc": ("✓", ""), "or": ("", "✓")}
    ms = [m for m in ("fc_or", "fc", "or") if m in methods]
    if not ms:
        return ""
    r = rates(rows, rods, ms, first=True)
    lines = ["| Functional consistency | Object recognition | | " + " | ".join(_label(x) for x in rods)
             + " | Mean |", "|---|---|---|" + "---|" * (len(rods) + 1)]
    for m in ms:
        fc, orr = flags[m]
        lines.append(f"| {fc} | {orr} | ours, 1st attempt | " + " | ".join(_pct(*r[m][rod]) for rod in rods)
                     + f" | {_mean(r[m])} |")
        if of_paper(rods):
            lines.append("| | | paper | " + " | ".join(_paper(m, rod) for rod in rods)
                         + f" | {_paper(m, 'mean')} |")
    return "\n".join(lines)


A_OFF_MM = 5.0  # an estimated A this far off the true hole's axis is the estimate's fault


def stage(row: dict) -> str:
    """Which stage a failed trial's last attempt failed at: ``perception`` (no estimate: nothing
    detected, no grasping/action pair), ``estimation`` (A off the hole by more than 5 mm, the
    wrong hole, G where the gripper meets the shaft) or ``robot`` (approach, grasp, lift,
    carry, insertion with a right A); ``""`` for a success."""
    reason = row["reason"]
    if int(row["success"]):
        return ""
    if reason == "no_estimate":
        return "perception"
    a = row.get("a_est_mm")
    a_off = a not in (None, "") and float(a) > A_OFF_MM
    if reason in ("wrong_hole", "gripper_shaft_collision") or (reason == "missed_shaft" and a_off):
        return "estimation"
    return "robot"


STAGES = ("perception", "estimation", "robot")


def failures(rows: list[dict], methods: list[str]) -> str:
    """Failure reasons per method (counts over all rods; a retried trial counts its last
    attempt's reason), with the successes at the first attempt and the attempts made."""
    used = [x for x in REASONS if any(r["reason"] == x for r in rows)]
    lines = ["| method | trials | success | at 1st attempt | attempts | "
             + " | ".join(x.replace("_", " ") for x in used) + " | " + " | ".join(STAGES) + " |",
             "|---|---|---|---|---|" + "---|" * (len(used) + len(STAGES))]
    for m in methods:
        rs = [r for r in rows if r["method"] == m]
        ok = sum(int(r["success"]) for r in rs)
        first = sum(int(r["success"]) and int(r.get("attempts", 1)) == 1 for r in rs)
        tries = sum(int(r.get("attempts", 1)) for r in rs)
        lines.append(f"| {m} | {len(rs)} | {ok} | {first} | {tries} | "
                     + " | ".join(str(sum(r["reason"] == x for r in rs)) for x in used) + " | "
                     + " | ".join(str(sum(stage(r) == x for r in rs)) for x in STAGES) + " |")
    return "\n".join(lines)


def markdown(rows: list[dict], rods: list[str], methods: list[str], header: str) -> str:
    parts = [header, ""]
    t1, t2 = table1(rows, rods, methods), table2(rows, rods, methods)
    note = ("Rates at the first attempt are the paper's count (one estimate, one grasp); "
            "[a–b] is the 95 % Wilson interval, n the trials.")
    if t1:
        what = "connecting rods" if of_paper(rods) else ", ".join(_label(r) for r in rods)
        parts += [f"## Table 1: success rate of assembly ({what})", "", note, "", t1, ""]
    if t2:
        parts += ["## Table 2: ablation of eq. 2 (first attempt)", "", t2, ""]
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


def rate_plot(rows: list[dict], rods: list[str], methods: list[str], path) -> bool:
    """Per-rod bars of the first-attempt rate of each method with 95 % Wilson intervals, the
    paper's figure as a black tick over each bar it reports; written to ``path`` (PNG).
    False (nothing written) without trials."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from funcbin.io import atomic_write

    ms = [m for m in methods if m != "gt"] or list(methods)
    r = rates(rows, rods, ms, first=True)
    if not any(n for m in ms for _, n in r[m].values()):
        return False
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(rods), 3.6), dpi=110)
    width = 0.8 / len(ms)
    for k, m in enumerate(ms):
        x = np.arange(len(rods)) + (k - (len(ms) - 1) / 2) * width
        s_n = [r[m][rod] for rod in rods]
        p = np.array([100.0 * s / n if n else np.nan for s, n in s_n])
        ci = np.array([wilson(s, n) if n else (np.nan, np.nan) for s, n in s_n]) * 100.0
        ax.bar(x, p, width * 0.9, label=m, yerr=[p - ci[:, 0], ci[:, 1] - p], capsize=3)
        paper = [PAPER.get(m, {}).get(rod) for rod in rods]
        xs = [xi for xi, v in zip(x, paper, strict=True) if v is not None]
        if xs:
            ax.scatter(xs, [v for v in paper if v is not None], marker="_", s=300, c="k", zorder=3,
                       label="paper" if k == 0 else None)
    ax.set_xticks(np.arange(len(rods)), [_label(x) for x in rods])
    ax.set_ylim(0, 105)
    ax.set_ylabel("success at the 1st attempt (%)")
    ax.legend(fontsize=7, ncol=len(ms) + 1, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p))
    plt.close(fig)
    return True
