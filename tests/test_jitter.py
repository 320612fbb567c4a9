"""funcbin.jitter: the perturbation switch moves poses by no more than it says, the same way
for the same seed, and not at all when it is off."""

from __future__ import annotations

import numpy as np
import pytest

from funcbin import jitter


def _pose() -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(0.7), np.sin(0.7)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [0.1, -0.05, 0.03]
    return T


def test_off_the_pose_is_untouched(monkeypatch):
    monkeypatch.delenv(jitter.ENV, raising=False)
    T = _pose()
    assert jitter.pose(T) is T


def test_on_the_pose_moves_within_the_bounds_and_the_same_way_for_one_seed(monkeypatch):
    T = _pose()
    moved = {}
    for s in ("1", "2"):
        monkeypatch.setenv(jitter.ENV, s)
        J = jitter.pose(T)
        assert np.array_equal(J, jitter.pose(T))  # deterministic: a pool run equals a serial one
        dR = T[:3, :3].T @ J[:3, :3]
        angle = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
        assert 0 < np.linalg.norm(J[:3, 3] - T[:3, 3]) <= jitter.POSITION_M
        assert angle <= jitter.ANGLE_RAD * 1.0001
        assert np.allclose(J[:3, :3] @ J[:3, :3].T, np.eye(3), atol=1e-12)  # still a rotation
        moved[s] = J
    assert not np.array_equal(moved["1"], moved["2"])


def test_a_seed_that_is_no_integer_is_one_clear_line(monkeypatch):
    monkeypatch.setenv(jitter.ENV, "yes")
    with pytest.raises(SystemExit, match="FUNCBIN_SIM_JITTER='yes': give an integer seed"):
        jitter.pose(_pose())


def test_weights_move_by_a_relative_millionth(monkeypatch):
    import torch
    net = torch.nn.Linear(4, 3)
    before = [p.detach().clone() for p in net.parameters()]
    monkeypatch.setenv(jitter.ENV, "3")
    jitter.weights(net)
    for b, p in zip(before, net.parameters(), strict=True):
        rel = (p.detach() - b).abs() / b.abs().clamp_min(1e-12)
        assert 0 < float(rel.max()) <= jitter.WEIGHT_REL
