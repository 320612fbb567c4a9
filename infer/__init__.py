"""infer/: from a training checkpoint to a predictor and a TorchScript model bundle.

``infer.load(path, device="cpu")`` returns a :class:`infer.predictor.Predictor` for a
``model.pt`` written by ``funcbin export`` or for a training checkpoint. Importing this
package is light: torch loads on the first call, training code only for checkpoints.
"""

from __future__ import annotations


def load(path, device: str = "cpu", batch_size: int = 4, jit_optimize: bool | None = None):
    """See :func:`infer.predictor.load`."""
    from funcbin.infer.predictor import load as _load

    return _load(path, device=device, batch_size=batch_size, jit_optimize=jit_optimize)


__all__ = ["load"]
