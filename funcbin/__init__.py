"""funcbin: function-aware bin picking toolkit (see README.md)."""

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "Estimator":  # loads torch: only when asked for
        from funcbin.api import Estimator

        return Estimator
    raise AttributeError(f"module 'funcbin' has no attribute {name!r}")
