"""Eager vs TorchScript latency of the exported model, per image (CPU here; GPU if present).

    .venv/bin/python bench/bench_infer.py [--checkpoint CKPT] [--arch resnet18_fpn]
        [--height 240 --width 320 --min-size 240 --max-size 320] [--runs 10] [--device cpu]
        [--score-threshold 0.5]

Without --checkpoint a randomly initialised network of --arch is timed (latency does
not depend on the weights, but on the detections kept: random heads keep about
box_detections_per_img of them, the worst case for mask pasting). Prints ms/image for
both and the ratio TorchScript / eager (target <= 1.05).
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint")
    ap.add_argument("--arch", default="resnet18_fpn")
    ap.add_argument("--family", default="connecting_rod")
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--min-size", type=int, default=240)
    ap.add_argument("--max-size", type=int, default=320)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1, help="images per call")
    ap.add_argument("--device", default="cuda" if _cuda() else "cpu")
    ap.add_argument("--score-threshold", type=float, default=0.0,
                    help="drop detections under it before their masks are pasted (as infer.Predictor)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--jit-optimize", choices=("auto", "on", "off"), default="auto",
                    help="TorchScript graph optimizer (auto: as infer.load, on for CUDA only)")
    args = ap.parse_args()

    import numpy as np
    import torch

    from funcbin.infer.data import synthetic_depths
    from funcbin.infer.export import _script
    from funcbin.infer.files import quiet_torchscript

    if args.threads:
        torch.set_num_threads(args.threads)
    eager, meta = _model(args)
    p = meta["input"]
    eager = eager.to(args.device)
    scripted = _script(eager)
    if args.score_threshold > 0:
        for m in (eager, scripted):
            m.model.roi_heads.score_thresh = args.score_threshold
    depths = [torch.from_numpy(d).to(args.device)
              for d in synthetic_depths(args.batch, args.height, args.width, p["p_min_m"], p["p_max_m"])]

    def once(module) -> tuple[float, float, int]:
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        w, c = time.perf_counter(), time.process_time()
        dets = module.predict_batch(depths)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        n = len(depths)
        return (time.perf_counter() - w) / n, (time.process_time() - c) / n, int(np.mean([len(d["scores"]) for d in dets]))

    optimize = {"on": True, "off": False}.get(args.jit_optimize, args.device.startswith("cuda"))

    # alternate eager and scripted run by run (and which goes first), so drifting
    # machine load (2 shared cores here) hits both alike
    times = {"eager": [], "torchscript": []}
    with torch.inference_mode(), quiet_torchscript():
        for k in range(args.warmup + args.runs):
            order = [("eager", eager), ("torchscript", scripted)]
            for name, module in order if k % 2 == 0 else order[::-1]:
                with torch.jit.optimized_execution(optimize):
                    r = once(module)
                if k >= args.warmup:
                    times[name].append(r)
    ndet = times["eager"][-1][2]
    e, s = (statistics.median(t[0] for t in times[n]) for n in ("eager", "torchscript"))
    ec, sc = (statistics.median(t[1] for t in times[n]) for n in ("eager", "torchscript"))
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"cpu, {torch.get_num_threads()} threads"
    print(f"model {meta['model_config']['arch']} min/max size {meta['model_config']['min_size']}/"
          f"{meta['model_config']['max_size']}, input {args.height}x{args.width}, batch {args.batch}, "
          f"{ndet} detections/image, {dev}, torch {torch.__version__}, {args.runs} runs each, "
          f"jit optimizer {'on' if optimize else 'off'}, score threshold {args.score_threshold}")
    print(f"eager       {1000 * e:8.1f} ms/image wall  {1000 * ec:8.1f} ms/image cpu (medians)")
    print(f"torchscript {1000 * s:8.1f} ms/image wall  {1000 * sc:8.1f} ms/image cpu (medians)")
    print(f"ratio torchscript/eager: wall {s / e:.3f}, cpu {sc / ec:.3f} (target <= 1.05)")


def _model(args):
    """(eager module, meta): the checkpoint's, or a randomly initialised ``--arch``."""
    import torch

    from funcbin.infer.build import eager_from_checkpoint, meta_of
    from funcbin.infer.files import read_checkpoint
    from funcbin.io import dumps_json

    if args.checkpoint:
        return eager_from_checkpoint(read_checkpoint(args.checkpoint), args.checkpoint)
    from funcbin.infer.module import DepthMaskRCNN
    from funcbin.labels import taxonomy
    from funcbin.train.model import ModelConfig, build_model

    torch.manual_seed(0)
    cfg = ModelConfig(arch=args.arch, min_size=args.min_size, max_size=args.max_size)
    ckpt = {"family": args.family, "model_config": cfg.to_dict(),
            "input": {"encoding": "depth_u8", "p_min_m": 0.5, "p_max_m": 1.0, "channels": "depth3"}}
    meta = meta_of(ckpt, "random")
    eager = DepthMaskRCNN(build_model(cfg, taxonomy.num_classes(args.family)), 0.5, 1.0, "depth3",
                          dumps_json(meta)).eval()
    return eager, meta


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except ImportError:
        return False


if __name__ == "__main__":
    main()
