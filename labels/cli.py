"""``funcbin parts make | check | show``: built-in parts, validation, pictures.

Nothing heavy is imported at module level; handlers import what they need.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser("parts", help="annotated parts: make the built-ins, check a part, draw it")
    sub = p.add_subparsers(dest="parts_command", metavar="ACTION")

    mk = sub.add_parser("make", help="write the built-in parts (rods A-D, bolt) as PLY + .labels.json")
    mk.add_argument("--out", default="labels/parts", help="output folder (default: labels/parts)")
    mk.set_defaults(func=_make, outputs=[("out", "dir")])

    ck = sub.add_parser("check", help="check parts against sanity and functional-consistency rules")
    ck.add_argument("files", nargs="+", metavar="FILE", help="mesh (.ply/.obj/.glb), with or without a .labels.json beside it")
    _load_options(ck)
    ck.set_defaults(func=_check)

    rl = sub.add_parser("relabel", help="take a repainted mesh's labels, keeping its sidecar's name, family and meta")
    rl.add_argument("file", metavar="FILE", help="the repainted mesh; its .labels.json is rewritten")
    rl.add_argument("--tolerance", type=int, default=None, help="max per-channel distance to a palette colour")
    rl.set_defaults(func=_relabel)

    sh = sub.add_parser("show", help="draw a part coloured by function from a few viewpoints (PNG)")
    sh.add_argument("file", metavar="FILE")
    sh.add_argument("--out", default=None, help="PNG path (default: FILE with .png)")
    sh.add_argument("--size", type=int, default=400, help="pixels per view (default 400)")
    _load_options(sh)
    sh.set_defaults(func=_show, outputs=[("out", "file")])

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _quiet_trimesh() -> None:
    import logging

    # trimesh logs routine steps ("triangulating faces") at INFO; keep check output to findings
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        logging.getLogger("trimesh").setLevel(logging.WARNING)


def _load_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--family", default=None, help="part family when the file has no sidecar (connecting_rod, bolt); default: inferred")
    p.add_argument("--tolerance", type=int, default=40, help="max per-channel distance (0-255) of a vertex colour from the palette (default 40)")


def _make(args) -> int:
    from funcbin.labels.make import make_parts

    for path in make_parts(args.out):
        print(path)
    return 0


def _relabel(args) -> int:
    from funcbin.labels.partio import DEFAULT_TOLERANCE, load_part, relabel

    side = relabel(args.file, DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance)
    load_part(args.file)  # the rewritten pair reads back, and passes the sanity rules
    print(side)
    return 0


def _check(args) -> int:
    from funcbin.errors import UserError
    from funcbin.labels.consistency import check_part
    from funcbin.labels.partio import load_part

    _quiet_trimesh()
    status = 0
    for file in args.files:
        try:
            part = load_part(file, family=args.family, tolerance=args.tolerance, validate=False)
        except UserError as e:
            msg = str(e)
            if msg.startswith(f"{file}: "):
                msg = msg[len(f"{file}: "):]
            print(f"{file}: error: {msg}", file=sys.stderr)
            status = 2
            continue
        findings = check_part(part)
        errors = [f for f in findings if f.level == "error"]
        for f in findings:
            print(f"{file}: {f.level}: {f.message}", file=sys.stderr)
        if errors:
            status = 2
        else:
            n_warn = len(findings)
            print(
                f"{file}: ok: {part.family} {part.name!r}, {len(part.mesh.vertices)} vertices, "
                f"{len(part.mesh.faces)} faces, regions {', '.join(r.name for r in part.regions)}"
                + (f" ({n_warn} warning{'s' * (n_warn != 1)})" if n_warn else "")
            )
    return status


def _show(args) -> int:
    from pathlib import Path

    from funcbin.errors import UserError
    from funcbin.labels.partio import load_part
    from funcbin.labels.show import render_part_png

    if not 16 <= args.size <= 4096:
        raise UserError(f"--size {args.size}: give the pixels per view, 16 to 4096 (default 400)")
    _quiet_trimesh()
    part = load_part(args.file, family=args.family, tolerance=args.tolerance, validate=False)
    out = Path(args.out) if args.out else Path(args.file).with_suffix(".png")
    render_part_png(part, out, size_px=args.size)
    print(out)
    return 0
