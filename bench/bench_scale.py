"""What a dataset costs per frame, and what 100k and 1M frames would cost from that.

    .venv/bin/python bench/bench_scale.py DATASET --gen-wall-s S [--cores C]

DATASET: a finished ``funcbin dataset`` folder; S: the wall seconds its generation took (the
run's last log line says it) on C cores. Measures, each in a fresh process: finalize's wall time
and peak RSS (on a copy), and training's start-up (``open_split`` of the joint train split: wall
time and peak RSS, without and with the annotation index beside it). Prints the per-frame costs
and a table extrapolated linearly to 10k, 100k and 1M frames.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

FINALIZE = """
import json, resource, sys, time
from funcbin.datagen.config import load_config
from funcbin.datagen.finalize import finalize
root = sys.argv[1]
cfg = load_config(root + "/config.json", {})
t = time.perf_counter()
finalize(root, cfg)
print(json.dumps([time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024]))
"""
OPEN = """
import json, resource, sys, time
t = time.perf_counter()
from funcbin.train.data import open_split
open_split(sys.argv[1], "joint", "train")
print(json.dumps([time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024]))
"""


def _run(code: str, root: Path) -> tuple[float, float]:
    out = subprocess.run([sys.executable, "-c", code, str(root)], capture_output=True, text=True,
                         check=True)
    return tuple(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--gen-wall-s", type=float, required=True)
    ap.add_argument("--cores", type=int, default=2)
    a = ap.parse_args()
    man = json.loads((a.dataset / "dataset.json").read_text())
    frames = int(man["counts"]["frames"])
    files = [p for p in a.dataset.rglob("*") if p.is_file()]
    disk = sum(p.stat().st_size for p in files)
    coco = sum(p.stat().st_size for p in (a.dataset / "annotations").glob("*.json"))
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "d"
        shutil.copytree(a.dataset, copy, ignore=shutil.ignore_patterns("*.index.npz"))
        fin_s, fin_mb = _run(FINALIZE, copy)
        cold_s, cold_mb = _run(OPEN, copy)  # builds the index
        warm_s, warm_mb = _run(OPEN, copy)  # reads it
    per = {"disk MB": disk / 1e6 / frames, "files": len(files) / frames,
           "COCO MB": coco / 1e6 / frames, f"generation s on {a.cores} cores": a.gen_wall_s / frames}
    print(f"{a.dataset}: {frames} frames, {man['counts']['scenes']} scenes")
    print(f"finalize {fin_s:.1f} s, peak RSS {fin_mb:.0f} MiB; train open_split (joint train) "
          f"{cold_s:.1f} s / {cold_mb:.0f} MiB building its index, {warm_s:.1f} s / "
          f"{warm_mb:.0f} MiB with it")
    print("per frame: " + ", ".join(f"{k} {v:.4g}" for k, v in per.items()))
    print(f"| frames | disk GB | files | COCO GB | generation h on {a.cores} cores |")
    print("|---|---|---|---|---|")
    for n in (10_000, 100_000, 1_000_000):
        print(f"| {n:,} | {per['disk MB'] * n / 1e3:.1f} | {per['files'] * n:,.0f} | "
              f"{per['COCO MB'] * n / 1e3:.2f} | {a.gen_wall_s / frames * n / 3600:.1f} |")


if __name__ == "__main__":
    main()
