"""datagen under misuse: a killed pool run, shards sharing one --out (one after the other and
at once), split-name typos, an empty dataset, and the built-in default being default.yaml."""

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from treeutil import live_processes, tree_hash

from funcbin.cli import main
from funcbin.config import to_dict
from funcbin.datagen import pipeline
from funcbin.datagen.config import DatasetConfig, load_config
from funcbin.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
SMALL = {
    "scenes": 3,
    "seed": 5,
    "parts": ["rod_A", "rod_C"],
    "parts_per_scene": [2, 3],
    "views_per_pile": 1,
    "picking_steps": 1,
    "splits": {"train": 0.34, "val": 0.33, "test": 0.33},
    "min_visible_px": 5,
    "camera": {"width": 80, "height": 60, "fx": 76.875, "fy": 76.875},
}




@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    cache = str(tmp_path_factory.mktemp("collision"))
    return load_config(None, {**SMALL, "physics": {"cache_dir": cache}})


@pytest.fixture(scope="module")
def cfg_file(cfg, tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "small.yaml"
    p.write_text(yaml.safe_dump(to_dict(cfg)))
    return p


@pytest.fixture(scope="module")
def straight(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("straight") / "ds"
    assert pipeline.generate(cfg, out, progress=False)["finalized"]
    return out


def _cli(cfg_file: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "funcbin", "dataset", "--config", str(cfg_file),
            "--out", str(out), "--no-progress", *extra]


def test_two_shards_one_after_the_other_into_one_out_equal_a_straight_run(cfg_file, straight,
                                                                          tmp_path, capsys):
    out = tmp_path / "shared"
    assert main(_cli(cfg_file, out, "--shard", "0/2")[3:]) == 0
    assert "run the other shards into this --out" in capsys.readouterr().out
    assert not (out / "dataset.json").exists()
    # the same shard again without --resume is refused: its scenes are there
    assert main(_cli(cfg_file, out, "--shard", "0/2")[3:]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "shard 0/2" in err[0] and "--resume" in err[0], err
    # the other shard needs no --resume, and the last to finish writes the COCO files
    assert main(_cli(cfg_file, out, "--shard", "1/2")[3:]) == 0
    assert "complete (3 scenes)" in capsys.readouterr().out
    assert tree_hash(out) == tree_hash(straight)
    # a straight run into the finished folder is still refused without --resume
    assert main(_cli(cfg_file, out)[3:]) == 2


def test_two_shards_at_once_into_one_out_equal_a_straight_run(cfg_file, straight, tmp_path):
    out = tmp_path / "shared"
    procs = [subprocess.Popen(_cli(cfg_file, out, "--shard", f"{k}/2"), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in (0, 1)]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in results]
    assert any("complete (3 scenes)" in o for o, _ in results)
    assert tree_hash(out) == tree_hash(straight)
    names = sorted(p.name for p in out.iterdir())  # no lock folder left behind
    assert names == ["annotations", "config.json", "dataset.json", "scenes"]


def test_a_second_run_of_a_running_shard_is_refused(cfg, tmp_path):
    out = tmp_path / "ds"
    pipeline.prepare_out(out, cfg, resume=False, shard=(0, 2))
    with pipeline._shard_lock(out, (0, 2)):  # as a run of shard 0/2 holds it
        with pytest.raises(UserError, match="another run is generating shard 0/2"):
            pipeline.generate(cfg, out, shard=(0, 2), resume=True, progress=False)
    assert not list((out / "scenes").iterdir())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and prctl")
def test_a_killed_dataset_run_takes_its_pool_workers_with_it(cfg, tmp_path):
    long = tmp_path / "long.yaml"
    long.write_text(yaml.safe_dump({**to_dict(cfg), "scenes": 40}))
    out = tmp_path / "ds"
    proc = subprocess.Popen(_cli(long, out, "--workers", "2"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 120
        while not _scenes(out) and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert _scenes(out) and proc.poll() is None, "no scene written while the run ran"
        group = live_processes(group=proc.pid)
        assert len(group) >= 3, "the pool did not start"  # the run and its two workers
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    at_kill = _scenes(out)
    time.sleep(1.0)
    assert not live_processes(group=proc.pid), "pool workers outlived the killed run"
    time.sleep(1.0)
    assert _scenes(out) == at_kill, "scenes were written after the run was killed"
    assert len(at_kill) < 40


def _scenes(out: Path) -> set[str]:
    d = out / "scenes"
    return {p.name for p in d.iterdir() if p.name.isdigit()} if d.is_dir() else set()


@pytest.mark.parametrize("splits, expect", [
    ("{train: 0.5, val: 0.25, tset: 0.25}", "splits.tset: not a split name (train, val, test); "
                                           "did you mean 'test'?"),
    ("{train: 0.8, validation: 0.2}", "did you mean 'val'?"),
    ("{training: 1.0}", "did you mean 'train'?"),
    ("{train: 0.9, holdout: 0.1}", "extra_splits: [holdout]"),
])
def test_a_split_name_other_than_train_val_test_is_refused(tmp_path, capsys, splits, expect):
    c = tmp_path / "c.yaml"
    c.write_text(f"scenes: 4\nsplits: {splits}\n")
    assert main(["dataset", "--config", str(c), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(c) in err[0] and expect in err[0], err
    assert not (tmp_path / "out").exists()


def test_a_declared_extra_split_gets_its_scenes_after_test():
    from funcbin.datagen.finalize import split_of

    c = load_config(None, {"scenes": 10, "splits": {"holdout": 0.2, "test": 0.1, "train": 0.7},
                           "extra_splits": ["holdout"]})
    assert split_of(c) == {"train": list(range(7)), "test": [7], "holdout": [8, 9]}
    for bad, expect in (({"extra_splits": ["val"]}, "other than train, val, test"),
                        ({"extra_splits": ["holdout"]}, "'holdout' is not in splits")):
        with pytest.raises(UserError, match=expect):
            load_config(None, bad)


@pytest.mark.parametrize("args, expect", [
    (["--scenes", "0"], "--scenes 0: a dataset needs at least 1 scene"),
    (["--scenes", "-3"], "--scenes -3: a dataset needs at least 1 scene"),
    (["--config", "{c}"], "{c}: scenes: 0: a dataset needs at least 1 scene"),
])
def test_an_empty_dataset_is_refused(tmp_path, capsys, args, expect):
    c = tmp_path / "zero.yaml"
    c.write_text("scenes: 0\n")
    args = [a.format(c=c) for a in args]
    assert main(["dataset", *args, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect.format(c=c) in err[0], err
    assert not (tmp_path / "out").exists()


def test_the_built_in_default_is_configs_datasets_default_yaml():
    shipped = load_config(ROOT / "configs" / "datasets" / "default.yaml")
    assert dataclasses.asdict(shipped) == dataclasses.asdict(DatasetConfig())
    assert dataclasses.asdict(load_config(None)) == dataclasses.asdict(DatasetConfig())
