"""labels: the function taxonomy and annotated parts (paper 4.1).

``load_part(path)`` reads a palette-painted mesh or mesh + ``.labels.json`` sidecar,
``save_part(part, path)`` writes both, ``check_part(part)`` lists what breaks the
sanity and functional-consistency rules of the part's family.

The names below load on first use, so ``from labels import taxonomy`` (and with it
``funcbin --help``) stays free of numpy and trimesh.
"""

from importlib import import_module

_LAZY = {
    "Finding": "funcbin.labels.consistency",
    "check_part": "funcbin.labels.consistency",
    "Hole": "funcbin.labels.part",
    "Part": "funcbin.labels.part",
    "Region": "funcbin.labels.part",
    "load_part": "funcbin.labels.partio",
    "save_part": "funcbin.labels.partio",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'labels' has no attribute {name!r}")
