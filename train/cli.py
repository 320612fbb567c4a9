"""``funcbin train``: fine-tune Mask R-CNN on a funcbin dataset (no heavy imports here)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train Mask R-CNN on a dataset's functions (or objects)",
        description="Train Mask R-CNN on DATASET's COCO annotations; checkpoints, metrics.jsonl and "
        "curves.png go to --out. Under torchrun it trains with DDP.",
    )
    p.add_argument("--config", required=True, help="YAML, e.g. configs/train/cpu_small.yaml")
    p.add_argument("--dataset", required=True, help="dataset folder (with dataset.json)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue from --out/last.pt")
    p.add_argument("--epochs", type=int, help="override the config's epochs")
    p.add_argument("--device", choices=("cpu", "cuda"), help="override the config's device")
    p.add_argument("--task", choices=("functions", "objects", "joint"),
                   help="override data.task: function regions, whole parts (the estimator's object term), or both")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.set_defaults(func=_handler, outputs=[("out", "dir")], lock="out")


def _handler(args: argparse.Namespace) -> int:
    import dataclasses
    import sys

    from funcbin.errors import UserError
    from funcbin.train.engine import TrainingDiverged
    from funcbin.train.train import load_config, main

    cfg = load_config(args.config)
    if args.epochs is not None:
        if args.epochs < 1:
            raise UserError("--epochs: must be >= 1")
        cfg = dataclasses.replace(cfg, epochs=args.epochs)
    if args.device is not None:
        cfg = dataclasses.replace(cfg, device=args.device)
    if args.task is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, task=args.task))
    try:
        main(cfg, args.dataset, args.out, resume=args.resume, show_progress=not args.no_progress)
    except TrainingDiverged as e:
        print(f"funcbin train: stopped: {e}", file=sys.stderr)
        return 1
    return 0
