"""The ``funcbin`` console script: one subcommand per stage.

Each stage's ``<package>/cli.py`` exposes ``register(subparsers)``; those modules
import nothing heavy at top level so ``funcbin --help`` answers at once. Heavy work
is imported inside the handler a subcommand sets as ``func``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from funcbin import __version__
from funcbin.errors import UserError

# stage modules that add subcommands, in the order --help lists them
STAGES = tuple(f"funcbin.{s}.cli" for s in ("labels", "datagen", "train", "infer", "estimator", "assembly"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="funcbin",
        description="Function-aware bin picking: parts -> datasets -> Mask R-CNN -> grasp/action points -> trials.",
    )
    parser.add_argument("--version", action="version", version=f"funcbin {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in STAGES:
        # a stage that does not import is a broken install: fail loudly, never drop its commands
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return _run(args)
    except UserError as e:
        print(f"funcbin {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (PermissionError, IsADirectoryError, NotADirectoryError, FileExistsError) as e:
        # an output the checks before work could not foresee (e.g. a folder made read-only mid-run)
        print(f"funcbin {args.command}: error: {e.filename}: {e.strerror}; choose another path or fix "
              "its permissions", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _run(args) -> int:
    """Check the subcommand's declared outputs, hold its folder lock, run it."""
    import contextlib
    import os

    from funcbin.outputs import check_output, exclusive

    for attr, kind in getattr(args, "outputs", ()):
        if getattr(args, attr, None) is not None:
            check_output(getattr(args, attr), kind, _flag(attr))
    lock = getattr(args, "lock", None)
    if os.environ.get("RANK", "0") != "0":
        lock = None  # under torchrun every rank runs this; rank 0 holds the folder
    held = exclusive(getattr(args, lock), _flag(lock)) if lock and getattr(args, lock, None) else None
    with held or contextlib.nullcontext():
        return int(args.func(args) or 0)


def _flag(attr: str) -> str:
    """The option an args attribute came from (``json_out`` -> ``--json``)."""
    return {"merge_out": "OUT", "preview_out": "--out", "json_out": "--json", "json": "--json"}.get(attr, f"--{attr}")


if __name__ == "__main__":
    sys.exit(main())
