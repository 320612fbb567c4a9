"""``funcbin estimate`` and ``funcbin estimate-eval`` (no heavy imports at module top)."""

from __future__ import annotations

import argparse
from pathlib import Path

from funcbin.errors import UserError


def _source_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--model", help="exported function model (model.pt) or checkpoint")
    g.add_argument("--oracle", action="store_true", help="ground-truth masks of the dataset")
    p.add_argument("--objects-model", help="object (whole part) model for object_recog and the baseline")
    p.add_argument("--dataset", required=True, help="dataset folder (funcbin dataset)")
    p.add_argument("--config", help="estimator YAML (configs/estimator/); defaults when left out")


def register(sub) -> None:
    p = sub.add_parser(
        "estimate",
        help="grasp point G and action point A of dataset frames (paper 4.2)",
        description="Estimate G (x, y, z, angles) and A (x, y, z) from a frame's depth and "
        "function masks; writes S_fF.estimate.json and .png per frame into --out.",
    )
    _source_args(p)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--scene", type=int, help="scene id")
    where.add_argument("--split", help="every frame of a split (train, val, test)")
    p.add_argument("--frame", type=int, default=0, help="frame of --scene (default 0)")
    p.add_argument("--method", choices=("function", "baseline"), help="overrides the config's method")
    p.add_argument("--limit", type=int, help="with --split: the first N frames only")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_estimate, outputs=[("out", "dir")], lock="out")

    e = sub.add_parser(
        "estimate-eval",
        help="estimates of a split against ground truth, both methods, as a markdown table",
        description="Runs the function method and the baseline on every frame of --split and "
        "prints A error (mm, vs the assembly hole's centre), rate of G on a grasping region "
        "and rate of G and A on one part.",
    )
    _source_args(e)
    e.add_argument("--split", default="test")
    e.add_argument("--limit", type=int, help="the first N frames only")
    e.add_argument("--out", help="also write the table (.md) and per-frame rows (.json) here")
    e.set_defaults(func=_evaluate, outputs=[("out", "file")])


def _common(args):
    from datagen.io import load_manifest
    from estimator.config import load_config
    from estimator.run import MaskSource

    dataset = Path(args.dataset)
    load_manifest(dataset)
    if args.model and not Path(args.model).exists():
        raise UserError(f"{args.model}: model not found; give an exported model.pt or a checkpoint")
    if args.objects_model and not Path(args.objects_model).exists():
        raise UserError(f"{args.objects_model}: objects model not found")
    cfg = load_config(args.config, method=getattr(args, "method", None))
    src = MaskSource(
        "oracle" if args.oracle else "model", dataset, args.model, args.objects_model
    )
    return cfg, src


def _frames(args):
    from estimator import sources

    frames = sources.split_frames(args.dataset, args.split)
    if not frames:
        raise UserError(f"{args.dataset}: split {args.split!r} has no frames")
    if args.limit is not None:
        if args.limit < 1:
            raise UserError("--limit: must be >= 1")
        frames = frames[: args.limit]
    return frames


def _estimate(args) -> int:
    from estimator.run import frame_name, run

    cfg, src = _common(args)
    frames = [(args.scene, args.frame)] if args.scene is not None else _frames(args)
    summary = run(src, frames, cfg, Path(args.out), fail_fast=args.scene is not None)
    if args.scene is not None:
        f = summary["frames"][0]
        why = f" ({f['reason']})" if f.get("reason") else ""
        print(f"{Path(args.out) / frame_name(args.scene, args.frame)}.estimate.json: {f['candidates']} candidates{why}")
    else:
        ok = sum(1 for f in summary["frames"] if f["candidates"])
        print(f"{args.out}: {ok} of {len(frames)} frames with a candidate (summary.json)")
    return 0


def _evaluate(args) -> int:
    from estimator.evaluate import markdown_table
    from estimator.run import evaluate

    cfg, src = _common(args)
    res = evaluate(src, _frames(args), cfg)
    table = markdown_table(res["summary"], src.kind)
    print(table, end="")
    if args.out:
        from funcbin.io import write_json, write_text

        out = Path(args.out)
        write_text(out.with_suffix(".md"), table)
        write_json(out.with_suffix(".json"), res)
    return 0
