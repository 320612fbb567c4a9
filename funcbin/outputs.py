"""Output paths checked before any work starts, and one run at a time per output folder.

A subcommand declares its outputs with ``set_defaults(outputs=[(attr, kind), ...],
lock=attr)``; ``funcbin.cli.main`` calls :func:`check_output` on each and holds
:func:`exclusive` on the locked folder for the whole command. ``kind`` is ``"dir"``
(a folder the command fills) or ``"file"`` (a file, or the stem of files, it writes).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from funcbin.errors import UserError


def check_output(path: str | os.PathLike, kind: str, flag: str) -> Path:
    """Refuse ``path`` unless the command can write it: right kind, writable, under a folder."""
    p = Path(path)
    if kind == "dir" and p.exists() and not p.is_dir():
        raise UserError(f"{flag} {p}: is a file, not a folder; give a folder path")
    if kind == "file" and p.is_dir():
        raise UserError(f"{flag} {p}: is a folder; give a file path")
    if kind == "file" and p.exists() and not os.access(p, os.W_OK):
        raise UserError(f"{flag} {p}: the file is not writable; choose another path or fix its permissions")
    base = p if kind == "dir" else p.parent
    anc = base
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise UserError(f"{flag} {p}: {anc} is a file, so nothing can be made under it; choose another path")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise UserError(f"{flag} {p}: {anc} is not writable; choose a folder you can write to")
    return p


@contextlib.contextmanager
def exclusive(folder: str | os.PathLike, flag: str):
    """Hold an exclusive lock on ``folder`` (created if missing; removed again if the command
    leaves it empty): a second funcbin run into the same folder is refused at once."""
    d = Path(folder)
    made = not d.exists()
    d.mkdir(parents=True, exist_ok=True)
    fd = os.open(d, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"{flag} {d}: another funcbin run is writing into this folder; wait for it "
                            f"to finish or choose another {flag}") from None
        try:
            yield d
        finally:
            if made and not any(d.iterdir()):
                d.rmdir()
    finally:
        os.close(fd)
