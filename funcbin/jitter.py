"""The perturbation switch: ``FUNCBIN_SIM_JITTER=<seed>`` shows which results sit on a knife edge.

Contact outcomes in pybullet and float results of training differ between CPUs of one kind
(another instruction order, another last bit). A test that passes on one machine only because
one chaotic outcome fell its way fails on the next. With the switch set, every dynamic part
body starts moved by at most ``POSITION_M`` and turned by at most ``ANGLE_RAD`` about a random
axis, and training perturbs its initial weights by a relative ``WEIGHT_REL``: far below
anything a robot or a sensor could tell apart, and of the size by which two CPUs disagree
after a few hundred steps. A result that changes under the switch was never a property of
the code. Unset (the default) changes nothing.

The perturbation is drawn from ``(seed, what is perturbed)``, never from process state, so a
run under one seed is still deterministic, serial or in a pool (``make test-jitter``).
"""

from __future__ import annotations

import os
import zlib

import numpy as np

ENV = "FUNCBIN_SIM_JITTER"
POSITION_M = 1e-6
ANGLE_RAD = 1e-5
WEIGHT_REL = 1e-6


def seed() -> int | None:
    """The switch's seed, or None when it is off. A value that is no integer is an error."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return None
    try:
        return int(raw)
    except ValueError:
        raise SystemExit(f"{ENV}={raw!r}: give an integer seed, or unset it") from None


def _rng(s: int, key: bytes) -> np.random.Generator:
    return np.random.default_rng([s, zlib.crc32(key)])


def pose(T: np.ndarray) -> np.ndarray:
    """``T`` (4, 4) moved by <= POSITION_M and turned by <= ANGLE_RAD when the switch is on."""
    s = seed()
    if s is None:
        return T
    T = np.asarray(T, dtype=np.float64)
    rng = _rng(s, T.tobytes())
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, ANGLE_RAD)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    shift = rng.uniform(-1.0, 1.0, 3)
    shift *= POSITION_M / max(np.linalg.norm(shift), 1e-12) * rng.uniform()
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + shift
    return out


def weights(model) -> None:
    """Perturb a torch module's floating parameters in place by a relative WEIGHT_REL."""
    s = seed()
    if s is None:
        return
    import torch

    g = torch.Generator().manual_seed(int(_rng(s, b"weights").integers(2**62)))
    with torch.no_grad():
        for p in model.parameters():
            if p.is_floating_point():
                noise = torch.rand(p.shape, generator=g, dtype=p.dtype) * 2 - 1
                p.add_(p * noise * WEIGHT_REL)
