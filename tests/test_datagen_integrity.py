"""Dataset integrity: shards merge into the straight run whatever the shard count, and a
damaged scene file is found by --resume --verify (which regenerates it), merge and audit."""

import json
from pathlib import Path

import pytest
from treeutil import tree_hash

from funcbin.cli import main
from funcbin.datagen import pipeline
from funcbin.datagen.config import load_config

# the shipped split fractions; 10 scenes give each split at least one
SHIPPED_SPLITS = {
    "scenes": 10,
    "seed": 3,
    "parts_per_scene": [1, 2],
    "views_per_pile": 1,
    "picking_steps": 0,
    "splits": {"train": 0.8, "val": 0.1, "test": 0.1},
    "min_visible_px": 5,
    "camera": {"width": 64, "height": 48, "fx": 61.5, "fy": 61.5},
}




@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    return load_config(None, {**SHIPPED_SPLITS, "physics": {"cache_dir": str(tmp_path_factory.mktemp("c"))}})


@pytest.fixture(scope="module")
def straight(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("straight") / "ds"
    assert pipeline.generate(cfg, out, workers=2, progress=False)["finalized"]
    return out


def _cfg_file(tmp_path, cfg) -> Path:
    import yaml

    from funcbin.config import to_dict

    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    return p


def test_three_shards_merged_equal_the_straight_run(cfg, straight, tmp_path):
    splits = json.loads((straight / "dataset.json").read_text())["splits"]
    assert splits == {"train": list(range(8)), "val": [8], "test": [9]}
    shards = [tmp_path / f"s{k}" for k in range(3)]
    for k, d in enumerate(shards):
        assert not pipeline.generate(cfg, d, shard=(k, 3), progress=False)["finalized"]
    assert main(["dataset", "merge", str(tmp_path / "m"), *map(str, shards)]) == 0
    assert tree_hash(tmp_path / "m") == tree_hash(straight)


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_a_truncated_file_is_found_by_audit_resume_and_merge(cfg, straight, tmp_path, capsys):
    ds = _copy(straight, tmp_path / "ds")
    png = ds / "scenes" / "000004" / "f00.depth.png"
    png.write_bytes(png.read_bytes()[:100])
    # audit: names the scene and fails
    assert main(["dataset", "audit", str(ds), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "damaged scenes: 4 (f00.depth.png does not match its checksum" in out and "FAILED" in out
    # merge: refuses to copy it, naming the scene
    assert main(["dataset", "merge", str(tmp_path / "m"), str(ds)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scene 4 is damaged" in err[0] and "--resume" in err[0]
    assert not (tmp_path / "m" / "dataset.json").exists()
    # resume --verify: regenerates that scene, and the dataset is the straight run's again
    cfg_file = _cfg_file(tmp_path, cfg)
    assert main(["dataset", "--config", str(cfg_file), "--out", str(ds), "--resume", "--verify",
                 "--no-progress"]) == 0
    assert "1 scenes written" in capsys.readouterr().out
    assert tree_hash(ds) == tree_hash(straight)


def test_audit_fails_when_a_listed_scene_is_missing_or_its_scene_json_is_cut(straight, tmp_path, capsys):
    import shutil

    ds = _copy(straight, tmp_path / "ds")
    shutil.rmtree(ds / "scenes" / "000009")
    sj = ds / "scenes" / "000002" / "scene.json"
    sj.write_text(sj.read_text()[:50])
    assert main(["dataset", "audit", str(ds), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "scenes missing: 9" in out and "damaged scenes: 2 (scene.json does not match" in out
