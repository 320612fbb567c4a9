"""``funcbin trials``: simulated grasp-and-insert trials (the paper's Tables 1 and 2).

Nothing heavy is imported here; the handler imports the trial machinery.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "trials",
        help="grasp-carry-insert trials in pybullet: success per rod and method (Tables 1, 2)",
        description="Run N trials per rod per method (baseline, FC + OR, FC, OR) with oracle "
        "masks or a model, and write tables.md, trials.csv, trials.png and config.json into --out.",
    )
    p.add_argument("--config", required=True, help="trials YAML (configs/trials/*.yaml)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--oracle", action="store_true", help="exact function masks from the label maps")
    src.add_argument("--model", metavar="M", help="function model (model.pt bundle or checkpoint)")
    p.add_argument("--objects-model", metavar="M",
                   help="object (whole part) model for the baseline and w3; with --model only")
    p.add_argument("--dataset", metavar="D", help="take piles from this dataset's frames "
                   "(default: settle piles here from the config's seed)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--workers", type=int, help="processes (default: the config's workers)")
    p.add_argument("--trials", type=int, help="trials per rod (overrides trials_per_rod)")
    p.add_argument("--seed", type=int, help="overrides the config's seed")
    p.add_argument("--resume", action="store_true",
                   help="keep the piles a stopped run of the same config finished (--out/progress/)")
    p.add_argument("--cell", help="the cell file: its gripper and bin over the config's (funcbin/cell.py)")
    p.set_defaults(func=_trials, outputs=[("out", "dir")], lock="out")


def _trials(args) -> int:
    from funcbin.assembly.main import trials
    from funcbin.errors import UserError

    if args.objects_model and not args.model:
        raise UserError("--objects-model: only with --model (oracle masks include the objects)")
    for name in ("workers", "trials"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UserError(f"--{name}: must be >= 1, got {v}")
    summary = trials(args.config, out=args.out, model=args.model, objects_model=args.objects_model,
                     dataset=args.dataset, workers=args.workers, trials_per_rod=args.trials,
                     seed=args.seed, resume=args.resume, cell=args.cell)
    print(summary["text"])
    return 0
