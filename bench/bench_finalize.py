"""Benchmark: ``finalize`` (dataset.json and the COCO files) and ``--resume``'s start-up scan
on synthetic datasets of N scenes, without physics.

The scenes are copies of one real scene (made here with the tests' tiny config, or the
first scene of ``--template DATASET``), renumbered: each has its own image ids, file names
and checksums, so finalize reads and checks what it would in a generated dataset. Each N
runs finalize in a fresh process: wall time, peak RSS growth over the process before
finalize (VmHWM), and the tracemalloc peak in a second run. ``--baseline FILE``
runs another finalize.py on the same datasets (e.g. the one before streaming:
``git show 8fc8387:datagen/finalize.py > /tmp/old_finalize.py``).

    .venv/bin/python bench/bench_finalize.py [--scenes 200 1000 4000] [--baseline FILE]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TINY = {"scenes": 1, "seed": 7, "parts_per_scene": [3, 5], "views_per_pile": 2, "picking_steps": 1,
        "splits": {"train": 0.5, "val": 0.25, "test": 0.25}, "min_visible_px": 20,
        "camera": {"width": 160, "height": 120, "fx": 153.75, "fy": 153.75}}


def renumbered(scene: dict, rec: dict, i: int) -> tuple[dict, dict]:
    """A scene's scene.json and records (annotations.json) made scene ``i``'s: its ``scene``,
    the image ids, scene and file names of the records, the image ids of the annotations."""
    from funcbin.datagen.layout import image_id

    ids = {im["id"]: image_id(i, im["frame"]) for im in rec["images"]}
    images = [dict(im, id=ids[im["id"]], scene=i,
                   file_name=f"scenes/{i:06d}/{Path(im['file_name']).name}") for im in rec["images"]]
    anns = {k: [dict(a, image_id=ids[a["image_id"]]) for a in rec[k]] for k in ("functions", "objects")}
    return dict(scene, scene=i), dict(rec, images=images, **anns)


def clone_scenes(template: Path, out_dir: Path, n: int, cfg) -> Path:
    """Write a dataset folder ``out_dir`` (config.json of ``cfg``, no COCO files yet) of
    scenes 0..n-1, each ``template`` (a scene folder) :func:`renumbered`, with its own
    files.sha256 (``generator.write_scene``)."""
    from funcbin.datagen.generator import write_scene
    from funcbin.datagen.integrity import CHECKSUMS
    from funcbin.datagen.layout import RUN_CONFIG, SCENE_RECORDS, config_dict
    from funcbin.io import write_json

    template = Path(template)
    scene = json.loads((template / "scene.json").read_text(encoding="utf-8"))
    rec = json.loads((template / SCENE_RECORDS).read_text(encoding="utf-8"))
    files = {p.name: p.read_bytes() for p in sorted(template.iterdir())
             if p.name not in (CHECKSUMS, "scene.json", SCENE_RECORDS)}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / RUN_CONFIG, config_dict(cfg))
    (out_dir / "scenes").mkdir(exist_ok=True)
    for i in range(n):
        write_scene(out_dir, i, *renumbered(scene, rec, i), files)
    return out_dir


def template_scene(args, work: Path) -> tuple[Path, dict]:
    """A scene folder to copy and the config overrides it was made with."""
    if args.template:
        man = json.loads((Path(args.template) / "dataset.json").read_text(encoding="utf-8"))
        return Path(args.template) / "scenes" / "000000", man["config"]
    from funcbin.datagen.config import load_config
    from funcbin.datagen.pipeline import generate

    over = {**TINY, "physics": {"cache_dir": str(work / "cache")}}
    generate(load_config(None, over), work / "template", progress=False)
    return work / "template" / "scenes" / "000000", over


def child(args) -> None:
    """In a fresh process: finalize ``args.child`` once, print one JSON line of figures."""
    import importlib.util
    import tracemalloc

    from funcbin.config import from_dict
    from funcbin.datagen.config import DatasetConfig
    from funcbin.datagen.layout import RUN_CONFIG

    if args.baseline:
        spec = importlib.util.spec_from_file_location("baseline_finalize", args.baseline)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        finalize = mod.finalize
    else:
        from funcbin.datagen.finalize import finalize
    ds = Path(args.child)
    cfg = from_dict(DatasetConfig, json.loads((ds / RUN_CONFIG).read_text()), str(ds / RUN_CONFIG))
    rss0 = _status_mb("VmHWM")
    if args.trace:
        tracemalloc.start()
    t = time.perf_counter()
    finalize(ds, cfg)
    wall = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] if args.trace else 0
    rss1 = _status_mb("VmHWM")
    print(json.dumps({"wall_s": wall, "maxrss_mb": rss1, "rss_growth_mb": rss1 - rss0,
                      "trace_peak_mb": peak / 2**20}))


def _status_mb(key: str) -> float:
    """/proc/self/status's ``key`` (VmHWM: peak RSS of this program; ru_maxrss would carry
    the forking parent's over exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    return 0.0


def resume_scan(ds: Path, verify: bool) -> float:
    """Seconds for ``--resume``'s start-up scan of ``ds`` (``complete_scenes``), cold process."""
    code = ("import sys,time; from pathlib import Path; from funcbin.datagen.layout import "
            "complete_scenes as c; t=time.perf_counter(); "
            f"n=len(c(Path(sys.argv[1]), verify={verify})); print(time.perf_counter()-t)")
    return float(subprocess.run([sys.executable, "-c", code, str(ds)], check=True,
                                capture_output=True, text=True).stdout)


def _run(ds: Path, trace: bool, baseline: str | None) -> dict:
    cmd = [sys.executable, __file__, "--child", str(ds)] + (["--trace"] if trace else [])
    cmd += ["--baseline", baseline] if baseline else []
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, nargs="+", default=[200, 1000, 4000])
    ap.add_argument("--template", default=None, help="a finished dataset: copy its first scene")
    ap.add_argument("--baseline", default=None, help="also time this finalize.py")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--trace", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)
    from funcbin.datagen.config import load_config

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        template, over = template_scene(args, work)
        print(f"template scene {template}: {sum(p.stat().st_size for p in template.iterdir())} bytes")
        rows = []
        for n in args.scenes:
            cfg = load_config(None, {**over, "scenes": n})
            t = time.perf_counter()
            ds = clone_scenes(template, work / f"n{n}", n, cfg)
            made = time.perf_counter() - t
            for name, impl in [("new", None)] + ([("baseline", args.baseline)] if args.baseline else []):
                r = _run(ds, False, impl)
                r["trace_peak_mb"] = _run(ds, True, impl)["trace_peak_mb"]
                rows.append((n, name, r))
                print(f"N={n:5d} {name:8s}: finalize {r['wall_s']:6.2f} s, tracemalloc peak "
                      f"{r['trace_peak_mb']:7.1f} MB, maxrss {r['maxrss_mb']:6.0f} MB "
                      f"(+{r['rss_growth_mb']:.0f} MB in finalize)  [dataset made in {made:.1f} s]")
            fast, full = resume_scan(ds, False), resume_scan(ds, True)
            print(f"N={n:5d} --resume start-up scan: {fast:.3f} s trusting records, "
                  f"{full:.2f} s hashing every file (--verify)")
            shutil.rmtree(ds)
        for name in ("new", "baseline"):
            mine = [(n, r) for n, nm, r in rows if nm == name]
            if len(mine) > 1:
                (n0, a), (n1, b) = mine[0], mine[-1]
                print(f"{name}: N {n0} -> {n1} ({n1 / n0:.0f}x scenes): time x{b['wall_s'] / a['wall_s']:.1f}, "
                      f"tracemalloc peak x{b['trace_peak_mb'] / a['trace_peak_mb']:.2f}")


if __name__ == "__main__":
    main()
