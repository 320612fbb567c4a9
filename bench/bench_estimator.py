"""Benchmark: ms for one 640x480 scene with 15 flat rods, 8 jaw orientations, one core.

Target (issue 6): < 100 ms for the whole estimate (function method), after the first
call (imports). Prints the median of several runs for both methods.

    .venv/bin/python bench/bench_estimator.py [--parts 15] [--repeat 7]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def scene(n_parts: int, seed: int = 0):
    from estimator import synthetic as S

    rng = np.random.default_rng([seed, n_parts])
    K = S.camera_K()
    rods = []
    for k in range(n_parts):
        rods.append(
            S.FlatRod(
                centre_xy=(float(rng.uniform(-0.22, 0.12)), float(rng.uniform(-0.16, 0.14))),
                yaw_rad=float(rng.uniform(0, 2 * np.pi)),
                z_top_m=0.785 - 0.016 * (k % 4),
            )
        )
    depth, *maps = S.render_rods(rods, K)
    masks, objects = S.rod_masks(rods, *maps)
    return depth, K, masks, objects


def main() -> None:
    import cv2

    from estimator.config import EstimatorConfig
    from estimator.estimate import estimate

    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", type=int, default=15)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    depth, K, masks, objects = scene(args.parts)
    for method in ("function", "baseline"):
        cfg = EstimatorConfig(method=method)
        estimate(depth, K, masks, cfg, objects=objects)  # warm-up: imports
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            est = estimate(depth, K, masks, cfg, objects=objects)
            times.append((time.perf_counter() - t) * 1e3)
        print(
            f"{method:8s}: {np.median(times):6.1f} ms median of {args.repeat} "
            f"(min {min(times):.1f}) for 640x480, {args.parts} parts, {len(masks)} masks, "
            f"{cfg.graspability.orientations} orientations, "
            f"{len(est['candidates'])} candidates"
        )


if __name__ == "__main__":
    main()
