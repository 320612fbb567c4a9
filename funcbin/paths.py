"""Where built-in parts and caches live, whatever the working directory."""

from __future__ import annotations

import os
from pathlib import Path


def _builtin_parts() -> Path:
    from funcbin import labels  # light: its heavy names load on first use

    return Path(labels.__file__).resolve().parent / "parts"


BUILTIN_PARTS = _builtin_parts()


def parts_dir(value: str | os.PathLike | None) -> Path:
    """A configured parts folder; empty or None = the built-in parts (package data)."""
    return BUILTIN_PARTS if not value else Path(value)


def cache_dir(value: str | os.PathLike) -> Path:
    """A configured cache folder. A relative one lies under ``$FUNCBIN_CACHE_ROOT`` (default
    the home folder), never the working directory: the default ``.cache/funcbin/collision``
    is ``~/.cache/funcbin/collision`` from wherever a command runs."""
    p = Path(value).expanduser()
    if p.is_absolute():
        return p
    return Path(os.environ.get("FUNCBIN_CACHE_ROOT") or Path.home()) / p
