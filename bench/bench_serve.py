"""A depth frame through ``funcbin serve`` to ranked candidates: wall seconds per HTTP request.

    .venv/bin/python bench/bench_serve.py --model runs/export/joint.pt [--objects-model M]
        [--dataset data/default] [--frames 10] [--threads 2]

Starts the service (uvicorn, localhost, a free port) in a child process with the model
loaded once, POSTs the 16-bit PNGs of ``--frames`` test frames of the dataset one after
another with a real HTTP client (urllib), and prints the median and max wall time per
request (model + estimator + transport), the same frames' time through the Python API in
this process (``funcbin.Estimator``, no HTTP) and the ratio. Target (issue "real frames"):
a 640 x 480 frame <= 0.5 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(url: str, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise SystemExit(f"{url}: the service did not come up in {timeout_s:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--objects-model")
    ap.add_argument("--dataset", default="data/default")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2, help="OMP/torch threads of the service")
    args = ap.parse_args()

    from funcbin.estimator import sources

    frames = sources.split_frames(args.dataset, "test")[: args.frames]
    man = json.loads((Path(args.dataset) / "dataset.json").read_text())
    cam = {"fx": man["camera"]["K"][0][0], "fy": man["camera"]["K"][1][1],
           "cx": man["camera"]["K"][0][2] - 0.5, "cy": man["camera"]["K"][1][2] - 0.5,
           "width": man["camera"]["width"], "height": man["camera"]["height"]}
    paths = [Path(args.dataset) / "scenes" / f"{s:06d}" / f"f{f:02d}.depth.png" for s, f in frames]
    with tempfile.TemporaryDirectory() as tmp:
        cam_file = Path(tmp) / "camera.json"
        cam_file.write_text(json.dumps(cam))
        port = _free_port()
        cmd = [sys.executable, "-m", "funcbin.cli", "serve", "--model", args.model, "--camera", str(cam_file),
               "--port", str(port)] + (["--objects-model", args.objects_model] if args.objects_model else [])
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            _wait(f"http://127.0.0.1:{port}/health")
            http = []
            for i, p in enumerate([paths[0], *paths]):  # the first request warms up
                req = urllib.request.Request(f"http://127.0.0.1:{port}/estimate?top=5", data=p.read_bytes(),
                                             headers={"Content-Type": "application/octet-stream"})
                t0 = time.perf_counter()
                with urllib.request.urlopen(req, timeout=120) as r:
                    json.loads(r.read())
                if i:
                    http.append(time.perf_counter() - t0)
        finally:
            proc.terminate()
            proc.wait(timeout=30)

    import torch

    from funcbin.api import Estimator

    torch.set_num_threads(args.threads)
    est = Estimator.load(args.model, args.objects_model)
    api = []
    for i, p in enumerate([paths[0], *paths]):
        t0 = time.perf_counter()
        est(str(p), {"K": man["camera"]["K"], "width": cam["width"], "height": cam["height"]}, top=5)
        if i:
            api.append(time.perf_counter() - t0)
    h, a = statistics.median(http), statistics.median(api)
    print(f"frames: {len(http)} ({cam['width']} x {cam['height']}), threads {args.threads}, model {args.model}")
    print(f"serve (HTTP POST -> candidates): median {h:.3f} s, max {max(http):.3f} s")
    print(f"Python API (same frames):         median {a:.3f} s, max {max(api):.3f} s")
    print(f"HTTP / API: {h / a:.2f}")


if __name__ == "__main__":
    main()
