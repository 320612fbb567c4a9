"""Opening a big split for training: the whole-file pycocotools path vs the index.

    python bench/bench_train_index.py [--n 1000 10000 50000] [--anns 40] [--dir /tmp/bench_index]

Per N, a dataset folder with ``annotations/functions_train.json`` of N images x ``--anns``
annotations (compressed-RLE-like counts of ~200 characters, as finalize writes them) is made
once, then each way of opening it runs in a fresh subprocess, which prints its open time,
its peak RSS (``ru_maxrss``) and that peak above its RSS after the imports (``+peak``):

- ``old``: ``read_coco`` + ``pycocotools.COCO`` of the whole file (what ``open_split`` did);
- ``new cold``: ``open_split`` with no sidecar (streams the file, writes the sidecar);
- ``new warm``: ``open_split`` reading the sidecar (every later open, every DDP rank);

and the time to read 200 images' annotations (``load`` minus the depth PNG). Scene folder
checks are left out (the same in both: the images are not under ``scenes/``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# the characters of pycocotools' compressed counts, less the backslash JSON would escape
_ALPHABET = np.frombuffer(bytes(c for c in range(48, 112) if c != 92), np.uint8)


def make_dataset(root: Path, n_images: int, n_anns: int) -> Path:
    """A funcbin-dataset/1 folder with one train split of ``n_images`` x ``n_anns``."""
    from funcbin.labels import taxonomy

    ann = root / "annotations" / "functions_train.json"
    if ann.is_file():
        return ann
    ann.parent.mkdir(parents=True, exist_ok=True)
    (root / "dataset.json").write_text(json.dumps({
        "format": "funcbin-dataset/1", "family": "connecting_rod",
        "encoding": {"name": "depth_u8", "p_min_m": 0.5, "p_max_m": 1.5}}))
    cats = taxonomy.categories("connecting_rod")
    rng = np.random.default_rng(0)
    tmp = ann.with_suffix(".tmp")
    with open(tmp, "w", encoding="utf-8") as f:  # one record at a time: 50k images are ~700 MB
        f.write('{"annotations":[')
        k = 0
        for i in range(1, n_images + 1):
            counts = _ALPHABET[rng.integers(0, len(_ALPHABET), (n_anns, 200))]
            for j in range(n_anns):
                k += 1
                rle = {"counts": counts[j].tobytes().decode("ascii"), "size": [480, 640]}
                rec = {"area": 1234, "bbox": [10.0, 20.0, 30.0, 40.0], "id": k, "image_id": i,
                       "category_id": cats[j % len(cats)]["id"], "iscrowd": 0, "segmentation": rle}
                text = json.dumps(rec, sort_keys=True, separators=(",", ":"))
                f.write(("," if k > 1 else "") + text)
        f.write('],"categories":' + json.dumps(cats, separators=(",", ":")) + ',"images":[')
        f.write(",".join(json.dumps({"file_name": f"images/{i:06d}.depth.png", "height": 480,
                                     "id": i, "width": 640}, separators=(",", ":"))
                         for i in range(1, n_images + 1)))
        f.write('],"info":{},"licenses":[]}\n')
    tmp.rename(ann)
    return ann


def child(mode: str, root: Path) -> None:
    """One way of opening ``root``'s train split; prints a JSON line."""
    from funcbin.datagen.io import read_coco
    from funcbin.train.data import _load_coco, open_split

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    ann = root / "annotations" / "functions_train.json"
    if mode == "old":
        coco = _load_coco(read_coco(ann))
        ids = sorted(coco.getImgIds())
        get = lambda i: coco.imgToAnns.get(i, [])  # noqa: E731
    else:
        split = open_split(root, "functions", "train")
        ids = split.image_ids
        get = split.index.annotations
    open_s = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    pick = np.random.default_rng(1).choice(ids, 200)
    t0 = time.perf_counter()
    n = sum(len(get(int(i))) for i in pick)
    read_ms = (time.perf_counter() - t0) / len(pick) * 1e3
    print(json.dumps({"open_s": open_s, "peak_mib": (peak - base) / 1024, "rss_mib": peak / 1024,
                      "read_ms": read_ms, "anns": n}))


def run(mode: str, root: Path) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", mode, str(root)], check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--anns", type=int, default=40)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/bench_train_index"))
    ap.add_argument("--child", nargs=2, metavar=("MODE", "ROOT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child[0], Path(args.child[1]))
    print(f"{'N':>7} {'MB':>7} {'way':>9} {'open s':>8} {'+peak MiB':>9} {'peak RSS':>9} "
          f"{'read ms/img':>12}")
    for n in args.n:
        root = args.dir / f"n{n}x{args.anns}"
        ann = make_dataset(root, n, args.anns)
        side = ann.with_name("functions_train.index.npz")
        side.unlink(missing_ok=True)
        got = {"old": run("old", root), "new cold": run("new", root), "new warm": run("new", root)}
        for way, r in got.items():
            print(f"{n:>7} {ann.stat().st_size / 1e6:>7.0f} {way:>9} {r['open_s']:>8.2f} "
                  f"{r['peak_mib']:>9.0f} {r['rss_mib']:>9.0f} {r['read_ms']:>12.3f}")
        old = got["old"]
        for way in ("new cold", "new warm"):
            r = got[way]
            print(f"{'':>7} {'':>7} {way:>9} old/new: open x{old['open_s'] / r['open_s']:.1f}, "
                  f"peak RSS x{old['rss_mib'] / r['rss_mib']:.1f}, memory added by the open "
                  f"x{old['peak_mib'] / max(r['peak_mib'], 1):.0f}; "
                  f"sidecar {side.stat().st_size / 1e6:.0f} MB")


if __name__ == "__main__":
    main()
