"""funcbin: function-aware bin picking toolkit (see README.md)."""

__version__ = "0.1.0"
