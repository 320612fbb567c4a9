"""Diagnostics that separate the simulator from the estimator; they print figures.

``python -m assembly.diagnose jaw``      a flat rod grasped on its bar with the jaw turned
                                         0 / 10 / 20 degrees off "across the bar": how far
                                         the hole ends up from the shaft, and the outcome.
``python -m assembly.diagnose estimate [N]``  oracle-mask estimates (method fc_or) on N
                                         default piles per rod: approach error (to the
                                         grasped rod's face normal) and jaw error (to across
                                         its bar), degrees.
"""

from __future__ import annotations

import sys

import numpy as np

BIN = {"inner_size_m": [0.4, 0.3], "wall_height_m": 0.12, "wall_thickness_m": 0.05}
RODS = ("rod_A", "rod_B", "rod_C", "rod_D")


def jaw_sensitivity(parts_dir: str = "", cache_dir: str = ".cache/funcbin/hulls",
                    offsets_deg=(0.0, 10.0, 20.0)) -> list[dict]:
    """One trial per rod, bar position (30/50/70 % along the bar) and jaw offset."""
    from funcbin.assembly.trial import TrialConfig, TrialScene, run_trial
    from funcbin.datagen.decompose import collision_obj
    from funcbin.labels import load_part

    rows = []
    for rod in RODS:
        from funcbin.paths import parts_dir as resolve_parts

        part = load_part(resolve_parts(parts_dir) / f"{rod}.ply")
        obj = str(collision_obj(part, cache_dir))
        lo, hi = np.asarray(part.mesh.bounds)
        big, small = part.region("big_end_hole").hole, part.region("small_end_hole").hole
        x0, x1 = big.centre[0] + big.diameter_m / 2, small.centre[0] - small.diameter_m / 2
        T = np.eye(4)
        T[2, 3] = -lo[2] + 2e-4
        for f in (0.3, 0.5, 0.7):
            for off in offsets_deg:
                a = np.radians(off)
                est = {"G": {"position_world": [x0 + f * (x1 - x0), 0.0, hi[2] - lo[2]],
                             "approach_world": [0.0, 0.0, -1.0],
                             "jaw_axis_world": [np.sin(a), np.cos(a), 0.0], "opening_m": 0.085},
                       "A": {"position_world": (T[:3, :3] @ big.centre + T[:3, 3]).tolist()}}
                r = run_trial(TrialScene(part, obj, [(1, T)], BIN), est, TrialConfig())
                rows.append({"rod": rod, "along_bar": f, "jaw_off_deg": off, "success": r.success,
                             "reason": r.reason, "hover_offset_mm": None if r.hover_offset_m is None
                             else 1000 * r.hover_offset_m})
    return rows


def estimate_errors(n: int = 5, config: str = "configs/trials/default.yaml") -> dict:
    """Approach and jaw errors (degrees) of oracle-mask ``fc_or`` estimates on default piles."""
    from funcbin.assembly import run as R
    from funcbin.assembly.config import load_trials_config
    from funcbin.assembly.oracle import oracle_masks
    from funcbin.estimator.estimate import estimate

    cfg = load_trials_config(config)
    approach, jaw = [], []
    for ri, rod in enumerate(cfg.rods):
        part, obj, rend = R._part(cfg, rod)
        for i in range(n):
            poses, _, maps = R._scene_of(cfg, job := R.Job(rod, ri, i, False), part, obj, rend, R._camera_rng(cfg, job))
            masks, objects = oracle_masks(maps, part)
            est = estimate(maps["depth_m"], maps["K"], masks, R._estimator_cfg(cfg, "fc_or"),
                           maps["T_world_cam"], objects=objects)
            if not est["candidates"]:
                continue
            c = est["candidates"][0]
            T = poses[c["part_id"]]
            ap, jw = np.asarray(c["G"]["approach_world"]), np.asarray(c["G"]["jaw_axis_world"])
            approach.append(np.degrees(np.arccos(min(1.0, abs(float(ap @ T[:3, 2]))))))
            jaw.append(np.degrees(np.arccos(min(1.0, abs(float(jw @ T[:3, 1]))))))
    return {"n": len(jaw), "approach_deg": np.asarray(approach), "jaw_deg": np.asarray(jaw)}


def main(argv: list[str]) -> int:
    what = argv[0] if argv else "jaw"
    if what == "jaw":
        rows = jaw_sensitivity()
        print("| jaw off across-bar | trials | success | hole from shaft axis at hover, mm (median, max) |")
        print("|---|---|---|---|")
        for off in sorted({r["jaw_off_deg"] for r in rows}):
            rs = [r for r in rows if r["jaw_off_deg"] == off]
            h = [r["hover_offset_mm"] for r in rs if r["hover_offset_mm"] is not None]
            print(f"| {off:.0f}° | {len(rs)} | {sum(r['success'] for r in rs)} | "
                  f"{np.median(h):.1f}, {max(h):.1f} |")
    elif what == "estimate":
        e = estimate_errors(int(argv[1]) if len(argv) > 1 else 5)
        for k in ("approach_deg", "jaw_deg"):
            v = e[k]
            print(f"{k}: n {e['n']}, median {np.median(v):.1f}, p90 {np.percentile(v, 90):.1f}, "
                  f"max {v.max():.1f}")
    else:
        print(__doc__)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
