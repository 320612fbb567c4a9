"""``funcbin estimate`` and ``funcbin estimate-eval`` (no heavy imports at module top)."""

from __future__ import annotations

import argparse
from pathlib import Path

from funcbin.errors import UserError


def _source_args(p: argparse.ArgumentParser, dataset_required: bool = True) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--model", help="exported function model (model.pt) or checkpoint")
    g.add_argument("--oracle", action="store_true", help="ground-truth masks of the dataset")
    p.add_argument("--objects-model", help="object (whole part) model for object_recog and the baseline")
    p.add_argument("--dataset", required=dataset_required, help="dataset folder (funcbin dataset)")
    p.add_argument("--config", help="estimator YAML (configs/estimator/); defaults when left out")


def register(sub) -> None:
    p = sub.add_parser(
        "estimate",
        help="grasp point G and action point A of dataset frames (paper 4.2)",
        description="Estimate G (x, y, z, angles) and A (x, y, z) from a frame's depth and "
        "function masks; writes S_fF.estimate.json and .png per frame into --out.",
    )
    _source_args(p, dataset_required=False)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--scene", type=int, help="scene id (with --dataset)")
    where.add_argument("--split", help="every frame of a split (train, val, test; with --dataset)")
    where.add_argument("--depth", metavar="FRAME", help="a camera's depth file (16-bit PNG/TIFF mm, float "
                       "TIFF/.npy metres, 8-bit eq. 1 with --depth-encoding); needs --model, --camera")
    p.add_argument("--camera", help="with --depth: intrinsics (ROS camera_info / OpenCV calibration YAML or "
                   "JSON, or fx, fy, cx, cy), optionally T_world_cam")
    p.add_argument("--depth-encoding", default="auto", choices=("auto", "eq1"))
    p.add_argument("--depth-range", nargs=2, type=float, metavar=("PMIN", "PMAX"),
                   help="metres of eq. 1's 1 and 255 (8-bit depth)")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per unit of integer depth (0.001)")
    p.add_argument("--cell", help="with --depth: the cell file (camera, gripper, bin; funcbin/cell.py); "
                   "its camera stands in for --camera")
    p.add_argument("--top", type=int, help="with --depth: keep the N best candidates")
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
    v = sub.add_parser("serve", help="the estimator as an HTTP JSON service for the robot cell",
                       description="Load the models once; POST /estimate with a depth frame's bytes, get "
                       "the ranked candidates. Binds to localhost unless --host says otherwise.")
    v.add_argument("--model", required=True, help="exported function model (model.pt)")
    v.add_argument("--objects-model", help="objects model (w3 = 1 and the baseline)")
    v.add_argument("--camera", help="the cell camera's intrinsics (as estimate --camera; or --cell's)")
    v.add_argument("--cell", help="the cell file: camera, gripper, bin (funcbin/cell.py)")
    v.add_argument("--config", help="estimator YAML")
    v.add_argument("--host", default="127.0.0.1", help="interface (default 127.0.0.1: this machine only)")
    v.add_argument("--port", type=int, default=8000)
    v.add_argument("--max-upload-mb", type=float, default=32.0, help="largest frame accepted (MiB)")
    v.add_argument("--read-timeout-s", type=float, default=10.0,
                   help="a request's headers and body must arrive within this (default 10 s)")
    v.add_argument("--token", help="shared secret /estimate wants as 'Authorization: Bearer TOKEN' "
                   "(default: $FUNCBIN_SERVE_TOKEN; the environment keeps it out of ps)")
    v.set_defaults(func=_serve)

    e.set_defaults(func=_evaluate, outputs=[("out", "file")])


def _serve(args) -> int:
    try:
        import fastapi  # noqa: F401
        import uvicorn  # noqa: F401
    except ModuleNotFoundError:
        raise UserError("serve: needs fastapi and uvicorn; pip install 'funcbin[serve]'") from None
    from funcbin.serve import serve

    serve(args.model, args.camera, args.objects_model, args.config, args.host, args.port, args.max_upload_mb,
          cell=args.cell, token=args.token, read_timeout_s=args.read_timeout_s)
    return 0


def _common(args):
    from funcbin.datagen.io import load_manifest
    from funcbin.estimator.config import load_config
    from funcbin.estimator.run import MaskSource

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
    from funcbin.estimator import sources

    frames = sources.split_frames(args.dataset, args.split)
    if not frames:
        raise UserError(f"{args.dataset}: split {args.split!r} has no frames")
    if args.limit is not None:
        if args.limit < 1:
            raise UserError("--limit: must be >= 1")
        frames = frames[: args.limit]
    return frames


def _estimate_depth(args) -> int:
    from funcbin.api import Estimator
    from funcbin.cell import load_cell
    from funcbin.estimator.run import write_frame
    from funcbin.frame import check_frame, read_camera, read_depth

    if args.oracle or not (args.camera or args.cell) or args.dataset:
        raise UserError("--depth: give --model M and --camera C or --cell CELL (a real frame has no dataset or oracle)")
    if args.top is not None and args.top < 1:
        raise UserError("--top: must be >= 1")
    cell = load_cell(args.cell)
    if not args.camera and cell.camera is None:
        raise UserError(f"{args.cell}: the cell file names no camera; add camera: or give --camera")
    # the frame and its camera first: a bad file is one line before a model takes seconds to load
    depth = read_depth(args.depth, args.depth_encoding, args.depth_scale,
                       tuple(args.depth_range) if args.depth_range else None)
    cam = read_camera(args.camera) if args.camera else cell.camera
    check_frame(depth, cam, str(args.depth))
    est = Estimator.load(args.model, args.objects_model, args.config, cell=cell, method=args.method)
    res = est(depth, cam, top=args.top)
    res.update(source={"depth": str(args.depth), "camera": str(args.camera or args.cell)},
               K=cam["K"].tolist(), T_world_cam=None if cam["T_world_cam"] is None else cam["T_world_cam"].tolist())
    json_path, _ = write_frame(Path(args.out), {"depth_m": depth, "K": cam["K"]}, res, name=Path(args.depth).stem)
    why = f" ({res['reason']})" if res.get("reason") else ""
    print(f"{json_path}: {len(res['candidates'])} candidates{why}")
    return 0


def _estimate(args) -> int:
    from funcbin.estimator.run import frame_name, run

    if args.depth is not None:
        return _estimate_depth(args)
    if not args.dataset:
        raise UserError("estimate: --dataset D with --scene/--split, or --depth FRAME --camera C")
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
    from funcbin.estimator.evaluate import markdown_table
    from funcbin.estimator.run import evaluate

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
