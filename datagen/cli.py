"""``funcbin dataset``: generate, merge, preview and audit bin-scene datasets.

Nothing heavy is imported at module level; handlers import what they need.
"""

from __future__ import annotations

import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "dataset",
        help="generate a bin-scene depth dataset (or: merge, preview, audit)",
        description="funcbin dataset --config C --out D [--scenes N] "
                    "[--workers W | --ray [ADDRESS]] [--shard K/N] [--resume]; "
                    "or funcbin dataset merge|preview|export|audit ...",
    )
    p.add_argument("--config", default=None, help="dataset YAML (default: built-in defaults)")
    p.add_argument("--out", default=None, help="output folder")
    p.add_argument("--scenes", type=int, default=None, help="number of scenes (overrides the config)")
    p.add_argument("--seed", type=int, default=None, help="base seed (overrides the config)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default 1)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="one Ray task per scene: on a local Ray (no ADDRESS; RAY_ADDRESS if "
                        "set) or the cluster at ADDRESS; --out must be on a filesystem every "
                        "node shares; combines with --shard, not --workers "
                        "(needs pip install 'funcbin[ray]')")
    p.add_argument("--shard", default=None, metavar="K/N",
                   help="generate scenes i with i %% N == K (default: from SLURM_ARRAY_TASK_ID/"
                        "SLURM_ARRAY_TASK_COUNT or JOB_COMPLETION_INDEX/FUNCBIN_SHARD_COUNT, else 0/1); "
                        "the shards may share one --out")
    p.add_argument("--resume", action="store_true", help="keep the finished scenes of --out, make the rest")
    p.add_argument("--verify", action="store_true",
                   help="with --resume: hash every finished scene's files and make again those that "
                        "do not match files.sha256 (without it a finished scene is trusted)")
    p.add_argument("--cell", default=None, help="render for this cell: its camera (size, intrinsics) and bin "
                   "(funcbin/cell.py) over the config's")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_generate, outputs=[("out", "dir")])
    sub = p.add_subparsers(dest="dataset_command", metavar="ACTION")

    m = sub.add_parser("merge", help="join shard folders of one config into OUT and write its COCO files")
    m.add_argument("merge_out", metavar="OUT")
    m.add_argument("shards", nargs="+", metavar="SHARD_DIR")
    how = m.add_mutually_exclusive_group()
    how.add_argument("--link", dest="merge_mode", action="store_const", const="link",
                     help="hard-link the scene files into OUT instead of copying them (no second "
                          "copy on disk; copied where OUT is on another filesystem)")
    how.add_argument("--move", dest="merge_mode", action="store_const", const="move",
                     help="move the scene folders out of the shards into OUT")
    m.set_defaults(func=_merge, outputs=[("merge_out", "dir")], lock="merge_out", merge_mode="copy")

    v = sub.add_parser("preview", help="write overlays (function colours over depth, outlines) of a dataset")
    v.add_argument("dataset", metavar="D")
    v.add_argument("--out", dest="preview_out", default=None, help="folder (default: D/preview)")
    v.add_argument("-n", type=int, default=8, help="frames (default 8)")
    v.set_defaults(func=_preview, outputs=[("preview_out", "dir")], lock=None)

    e = sub.add_parser("export", help="write a dataset in a stock tool's layout: coco, yolo (segmentation), bop")
    e.add_argument("dataset", metavar="D")
    e.add_argument("--format", dest="export_format", required=True, choices=("coco", "yolo", "bop"))
    e.add_argument("--out", dest="export_out", required=True, help="new folder (must not exist or be empty)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=_export, outputs=[("export_out", "dir")], lock="export_out")

    a = sub.add_parser("audit", help="re-check every scene: floor, bin, interpenetration, re-draw rate")
    a.add_argument("dataset", metavar="D")
    a.add_argument("--json", dest="json_out", default=None, help="also write the report as JSON here")
    a.add_argument("--no-progress", action="store_true", help="no progress bar")
    a.set_defaults(func=_audit, outputs=[("json_out", "file")], lock=None)


def _generate(args) -> int:
    from funcbin.errors import UserError

    if args.out is None:
        raise UserError("dataset: --out is required (the folder to write the dataset to)")
    if args.ray is not None and args.workers is not None:
        raise UserError(f"--workers {args.workers} with --ray: Ray runs one scene per cluster CPU; "
                        "drop --workers (size the cluster with `ray start --num-cpus`)")
    if args.verify and not args.resume:
        raise UserError("--verify: it checks the finished scenes --resume keeps; pass --resume too")
    workers = 1 if args.workers is None else args.workers
    if workers < 1:
        raise UserError(f"--workers {workers}: must be >= 1")
    if args.ray is not None:
        from funcbin.datagen.ray_backend import require_ray

        require_ray()  # before the config loads and --out is made
    from funcbin.datagen.config import load_config
    from funcbin.datagen.pipeline import generate, parse_shard

    overrides = {}
    if args.scenes is not None:
        if args.scenes < 1:
            raise UserError(f"--scenes {args.scenes}: a dataset needs at least 1 scene")
        overrides["scenes"] = args.scenes
    if args.seed is not None:
        overrides["seed"] = args.seed
    shard = parse_shard(args.shard)
    from funcbin.cell import load_cell

    cfg = load_config(args.config, overrides, cell=load_cell(args.cell))
    s = generate(cfg, args.out, workers=workers, shard=shard, resume=args.resume,
                 source=args.config or "config", progress=not args.no_progress, ray=args.ray,
                 verify=args.verify)
    t = s["times"]
    fps = s["frames"] / s["elapsed_s"] if s["elapsed_s"] > 0 else 0.0
    red = ", ".join(f"{k} {v}" for k, v in sorted(s["redraws"].items())) or "none"
    print(f"{args.out}: {s['written']} scenes written ({s['skipped']} already there), {s['frames']} frames "
          f"in {s['elapsed_s']:.1f} s ({fps:.2f} frames/s); re-draws: {red}; "
          f"physics {t.get('physics', 0):.1f} s, render {t.get('render', 0):.1f} s, write {t.get('write', 0):.1f} s")
    if s["rss_mb"]:
        print("worker RSS MB (first scene -> last, max): " + "; ".join(
            f"{a:.0f} -> {b:.0f}, {m:.0f}" for a, b, m in s["rss_mb"].values()))
    if s["finalized"]:
        print(f"{args.out}: complete ({cfg.scenes} scenes): dataset.json and annotations/ written")
    else:
        print(f"{args.out}: shard {shard[0]}/{shard[1]} done; run the other shards into this --out "
              "(the last to finish writes the COCO files), or join shard folders with "
              "`funcbin dataset merge`")
    return 0


def _merge(args) -> int:
    from funcbin.datagen.finalize import merge

    path = merge(args.merge_out, args.shards, mode=args.merge_mode)
    print(path)
    return 0


def _preview(args) -> int:
    from pathlib import Path

    from funcbin.datagen.preview import write_previews

    out = args.preview_out or str(Path(args.dataset) / "preview")
    for p in write_previews(args.dataset, out, args.n):
        print(p)
    return 0


def _export(args) -> int:
    from funcbin.datagen.export import export

    print(export(args.dataset, args.export_format, args.export_out, progress=not args.no_progress))
    return 0


def _audit(args) -> int:
    from funcbin.datagen.audit import audit, format_report
    from funcbin.io import write_json

    report = audit(args.dataset, progress=not args.no_progress)
    print(format_report(report))
    if args.json_out:
        write_json(args.json_out, report)
    if not report["ok"]:
        print(f"{args.dataset}: audit failed", file=sys.stderr)
        return 1
    return 0
