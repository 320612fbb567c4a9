"""Training-step throughput: images/s and the share of step time spent waiting for data.

    .venv/bin/python bench/bench_train.py [--config configs/train/cpu_small.yaml]
        [--dataset data/default] [--steps 12] [--device cpu|cuda] [--threads N]

Without a dataset (or when --dataset does not exist) it writes a synthetic one
(train.synthetic) at the config's image size. Prints one line per measured setting.
The first 2 steps are warm-up and not counted.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def measure(cfg, dataset: Path, steps: int, device: str) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from funcbin.train.data import DepthCocoDataset, collate, open_split
    from funcbin.train.model import build_model

    split = open_split(dataset, cfg.data.task, cfg.data.train_split)
    ds = DepthCocoDataset(split, cfg.data.channels, cfg.data.aug, seed=cfg.seed,
                          repeat=max(1, -(-(steps + 2) * cfg.data.batch_size // len(split.image_ids))))
    loader = DataLoader(ds, batch_size=cfg.data.batch_size, shuffle=True, num_workers=cfg.data.workers,
                        collate_fn=collate, generator=torch.Generator().manual_seed(0),
                        pin_memory=device == "cuda")
    dev = torch.device(device)
    torch.manual_seed(0)
    model = build_model(cfg.model, len(split.categories) + 1).to(dev).train()
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-3, momentum=0.9)
    amp = cfg.amp and device == "cuda"
    scaler = torch.amp.GradScaler("cuda") if amp else None
    wait = busy = 0.0
    n_img = 0
    it = iter(loader)
    for i in range(steps + 2):
        t0 = time.perf_counter()
        imgs, targets = next(it)
        t1 = time.perf_counter()
        imgs = [im.to(dev, non_blocking=True) for im in imgs]
        targets = [{k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in t.items()} for t in targets]
        with torch.autocast(device_type=dev.type, enabled=amp):
            loss = sum(model(imgs, targets).values())
        opt.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
        else:
            loss.backward()
            opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        if i >= 2:
            wait += t1 - t0
            busy += t2 - t1
            n_img += len(imgs)
    return {"images_per_s": n_img / (wait + busy), "step_s": (wait + busy) / steps,
            "data_wait_share": wait / (wait + busy)}


def main() -> int:
    import torch

    from funcbin.train.synthetic import write_dataset
    from funcbin.train.train import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/train/cpu_small.yaml")
    ap.add_argument("--dataset", default="data/default")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--device", choices=("cpu", "cuda"))
    ap.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0 = default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    dataset = Path(args.dataset)
    tmp = None
    if not (dataset / "dataset.json").is_file():
        tmp = tempfile.TemporaryDirectory()
        dataset = write_dataset(Path(tmp.name) / "syn", n_train=16, n_val=2, width=cfg.model.max_size,
                                height=cfg.model.min_size, parts=(10, 15))
        print(f"# {args.dataset} not found: synthetic dataset {cfg.model.max_size}x{cfg.model.min_size}, 10-15 rods")
    print(f"# {args.config} arch={cfg.model.arch} {cfg.model.max_size}x{cfg.model.min_size} "
          f"batch={cfg.data.batch_size} device={device} torch threads={torch.get_num_threads()}")
    for workers in sorted({0, cfg.data.workers}):
        c = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, workers=workers))
        r = measure(c, dataset, args.steps, device)
        print(f"workers={workers}: {r['images_per_s']:.2f} images/s, {r['step_s']:.2f} s/step, "
              f"data wait {100 * r['data_wait_share']:.1f} % of step time")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
