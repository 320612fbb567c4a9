"""Helpers the tests share: a folder's contents as hashes, the processes still alive."""

from __future__ import annotations

import hashlib
from pathlib import Path


def tree_hash(root: Path) -> dict[str, str]:
    """{path relative to ``root``: sha256 hex} of every file under ``root``."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(root).rglob("*")) if p.is_file()}


def live_processes(*, parent: int | None = None, group: int | None = None) -> list[int]:
    """Pids of live (not zombie) processes whose parent is ``parent`` or whose process group
    is ``group`` (Linux /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] == "Z":
            continue
        if (parent is not None and int(fields[1]) == parent) or \
                (group is not None and int(fields[2]) == group):
            found.append(int(stat.parent.name))
    return found
