"""``funcbin dataset --ray``: a 2-CPU local Ray cluster makes the same bytes as a straight
run (also as one shard of two, the other made without Ray); --ray with --workers, without
ray installed, or at a dead address is one line, exit 2, nothing written."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from treeutil import tree_hash

from funcbin.cli import main


@pytest.fixture(scope="module")
def tiny_config(tiny_dataset) -> Path:
    """The tiny dataset's own config.json (conftest TINY_DATASET_CONFIG, its collision cache)
    as --config: a run of it writes the tiny dataset's config.json."""
    return tiny_dataset / "config.json"


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray of 2 CPUs for this module, no dashboard, no usage stats."""
    ray = pytest.importorskip("ray")
    mp = pytest.MonkeyPatch()
    mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 1024**2,
             log_to_driver=False)
    yield ray
    ray.shutdown()
    mp.undo()


def _args(cfg: Path, out: Path, *extra: str) -> list[str]:
    return ["dataset", "--config", str(cfg), "--out", str(out), "--no-progress", *extra]


def test_ray_run_equals_the_straight_run_byte_for_byte(ray_cluster, tiny_config, tiny_dataset,
                                                       tmp_path):
    from funcbin.datagen.config import load_config
    from funcbin.datagen.pipeline import generate

    out = tmp_path / "ray"
    s = generate(load_config(tiny_config), out, source=str(tiny_config), progress=False, ray="")
    assert s["finalized"] and s["written"] == 4
    assert s["rss_mb"] and os.getpid() not in s["rss_mb"]  # the scenes ran in Ray's workers
    got, want = tree_hash(out), tree_hash(tiny_dataset)
    assert sorted(got) == sorted(want)  # the same files: no temp or lock folder left
    assert got == want


def test_ray_shard_and_a_plain_shard_share_one_out(ray_cluster, tiny_config, tiny_dataset,
                                                   tmp_path, capsys):
    out = tmp_path / "shared"
    assert main(_args(tiny_config, out, "--ray", "--shard", "0/2")) == 0
    assert "shard 0/2 done" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "scenes").iterdir()) == ["000000", "000002"]
    assert main(_args(tiny_config, out, "--shard", "1/2")) == 0
    assert "complete (4 scenes)" in capsys.readouterr().out
    assert tree_hash(out) == tree_hash(tiny_dataset)


def test_ray_with_workers_is_refused_in_one_line(tiny_config, tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(_args(tiny_config, out, "--ray", "--workers", "2")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--workers 2 with --ray" in err[0], err
    assert not out.exists()


def test_ray_not_installed_says_how_to_install(tiny_config, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "ds"
    assert main(_args(tiny_config, out, "--ray")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'funcbin[ray]'" in err[0], err
    assert not out.exists()


def test_ray_at_a_dead_address_is_refused_at_once(tiny_config, tmp_path):
    pytest.importorskip("ray")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "funcbin", *_args(tiny_config, out, "--ray",
                                                                 f"127.0.0.1:{port}")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and f"--ray 127.0.0.1:{port}: nothing answers there" in err[0], err
    assert not out.exists()
