"""Subcommands ``export``, ``predict`` and ``evaluate`` (nothing heavy imported here)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="checkpoint -> TorchScript model.pt + model.json (parity-checked)")
    p.add_argument("--checkpoint", required=True, help="training checkpoint .pt (funcbin train)")
    p.add_argument("--out", required=True, help="model.pt to write; model.json goes beside it")
    p.add_argument("--dataset", help="dataset folder whose images serve as parity samples (default: synthetic depth)")
    p.add_argument("--samples", type=int, default=2, help="parity samples (default 2)")
    p.add_argument("--box-tol", type=float, default=0.5, help="parity: max box corner difference, px")
    p.add_argument("--score-tol", type=float, default=1e-3, help="parity: max score difference")
    p.add_argument("--mask-iou", type=float, default=0.98, help="parity: min IoU of matched masks")
    p.add_argument("--proposals", type=int, help="RPN proposals the exported model keeps at test time "
                   "(model.rpn_proposals_test; default: the checkpoint's)")
    p.set_defaults(func=_export, outputs=[("out", "file")])

    p = sub.add_parser("predict", help="function masks for depth images -> COCO results + overlays")
    p.add_argument("--model", required=True, help="model.pt (funcbin export) or a training checkpoint")
    p.add_argument("inputs", nargs="+", metavar="DEPTH", help="uint16 mm depth PNGs (or .npy metres)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--score-threshold", type=float, default=0.5, help="keep detections scoring at least this (0.5)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1 ...")
    p.add_argument("--batch-size", type=int, default=1)
    p.set_defaults(func=_predict, outputs=[("out", "dir")], lock="out")

    p = sub.add_parser("evaluate", help="COCO segm + bbox AP per category on a dataset split")
    p.add_argument("--model", required=True, help="model.pt (funcbin export) or a training checkpoint")
    p.add_argument("--dataset", required=True, help="dataset folder")
    p.add_argument("--split", default="test")
    p.add_argument("--json", help="also write the report here")
    p.add_argument("--score-threshold", type=float, default=0.0, help="drop detections below this before COCOeval")
    p.add_argument("--limit", type=int, help="first N images only")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-size", type=int, default=2)
    p.set_defaults(func=_evaluate, outputs=[("json", "file")])


def _positive(args, name: str) -> None:
    from funcbin.errors import UserError

    if getattr(args, name) is not None and getattr(args, name) < 1:
        raise UserError(f"--{name.replace('_', '-')}: must be at least 1")


def _fraction(args, name: str) -> None:
    from funcbin.errors import UserError

    v = getattr(args, name)
    if not 0.0 <= v <= 1.0:
        raise UserError(f"--{name.replace('_', '-')} {v:g}: a detection score is between 0 and 1")


def _export(args) -> int:
    from funcbin.infer.export import Tolerance, export

    _positive(args, "samples")
    _positive(args, "proposals")
    info = export(args.checkpoint, args.out, dataset=args.dataset, samples=args.samples,
                  tol=Tolerance(args.box_tol, args.score_tol, args.mask_iou), proposals=args.proposals)
    par = info["parity"]
    print(f"wrote {args.out} (+ model.json): {info['family']}, {len(info['categories'])} categories; "
          f"parity on {par['samples']} {par['source']} samples: {par['detections']} detections matched, "
          f"max box diff {par['box_px']:.2g} px, max score diff {par['score']:.2g}, min mask IoU {par['mask_iou']:.4f}")
    return 0


def _predict(args) -> int:
    from funcbin import infer
    from funcbin.infer.predict import predict_files

    _positive(args, "batch_size")
    _fraction(args, "score_threshold")
    predictor = infer.load(args.model, device=args.device, batch_size=args.batch_size)
    n = predict_files(predictor, args.inputs, args.out, score_threshold=args.score_threshold)
    print(f"{n['images']} images, {n['detections']} detections >= {args.score_threshold} -> {args.out}/results.json, overlays/")
    return 0


def _evaluate(args) -> int:
    from funcbin import infer
    from funcbin.infer.predict import evaluate_split
    from funcbin.infer.results import table
    from funcbin.io import write_json

    _positive(args, "batch_size")
    _positive(args, "limit")
    _fraction(args, "score_threshold")
    predictor = infer.load(args.model, device=args.device, batch_size=args.batch_size)
    report = evaluate_split(predictor, args.dataset, args.split, args.score_threshold, args.limit)
    report["model"] = str(args.model)
    print(f"{args.dataset} {args.split}: {report['images']} images, {report['detections']} detections")
    print(table(report))
    if args.json:
        write_json(args.json, report)
    return 0
