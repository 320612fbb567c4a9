"""Per-scene checksums: a scene folder is whole only if every file it lists hashes right.

``write_scene`` writes ``files.sha256`` last (``sha256sum`` format: ``<hex>  <name>``,
one line a file, names sorted), so ``sha256sum -c files.sha256`` checks a scene by hand
too. ``--resume``, ``merge`` and ``audit`` call :func:`damage` and name what is wrong.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

CHECKSUMS = "files.sha256"


def checksum_text(files: dict[str, bytes]) -> str:
    """``files``: name -> bytes of every file of a scene -> the ``files.sha256`` text."""
    return "".join(f"{hashlib.sha256(data).hexdigest()}  {name}\n" for name, data in sorted(files.items()))


def damage(scene_dir: Path) -> str | None:
    """None if ``scene_dir`` is whole, else why not (one phrase naming the file)."""
    sums = scene_dir / CHECKSUMS
    if not sums.is_file():
        return f"no {CHECKSUMS} (unfinished, or written before checksums)"
    listed = set()
    for line in sums.read_text(encoding="utf-8").splitlines():
        digest, _, name = line.partition("  ")
        if not name or "/" in name or len(digest) != 64:
            return f"{CHECKSUMS} is damaged"
        listed.add(name)
        f = scene_dir / name
        if not f.is_file():
            return f"{name} is missing"
        if hashlib.sha256(f.read_bytes()).hexdigest() != digest:
            return f"{name} does not match its checksum (truncated or changed)"
    if "scene.json" not in listed:
        return f"{CHECKSUMS} does not list scene.json"
    return None
