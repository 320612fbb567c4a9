"""datagen pipeline: determinism, shards + merge, resume after a crash, bad configs,
empty bins, the on-disk contract (load_frame, COCO files)."""

import json
from pathlib import Path

import numpy as np
import pytest
from treeutil import tree_hash

from funcbin.cli import main
from funcbin.datagen import generator, pipeline
from funcbin.datagen.config import load_config

SMALL = {
    "scenes": 3,
    "seed": 11,
    "parts_per_scene": [2, 4],
    "views_per_pile": 2,
    "picking_steps": 1,
    "splits": {"train": 0.67, "val": 0.33},
    "min_visible_px": 5,
    "camera": {"width": 80, "height": 60, "fx": 76.875, "fy": 76.875},
}




@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("collision"))


@pytest.fixture(scope="module")
def cfg(cache):
    return load_config(None, {**SMALL, "physics": {"cache_dir": cache}})


@pytest.fixture(scope="module")
def straight(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("straight") / "ds"
    s = pipeline.generate(cfg, out, progress=False)
    assert s["finalized"] and s["written"] == 3
    return out


def test_same_config_and_seed_give_identical_bytes(cfg, straight, tmp_path):
    again = tmp_path / "again"
    pipeline.generate(cfg, again, workers=2, progress=False)  # a pool, scenes out of order
    assert tree_hash(again) == tree_hash(straight)
    # and a different seed gives a different dataset
    other = load_config(None, {**SMALL, "seed": 12, "physics": {"cache_dir": cfg.physics.cache_dir}})
    pipeline.generate(other, tmp_path / "other", progress=False)
    a, b = tree_hash(tmp_path / "other"), tree_hash(straight)
    assert a["scenes/000000/f00.depth.png"] != b["scenes/000000/f00.depth.png"]


def test_shards_merged_equal_a_straight_run(cfg, straight, tmp_path):
    s0 = pipeline.generate(cfg, tmp_path / "s0", shard=(0, 2), progress=False)
    s1 = pipeline.generate(cfg, tmp_path / "s1", shard=(1, 2), progress=False)
    assert not s0["finalized"] and not s1["finalized"]
    assert not (tmp_path / "s0" / "dataset.json").exists()
    assert sorted(pipeline.complete_scenes(tmp_path / "s0")) == [0, 2]
    rc = main(["dataset", "merge", str(tmp_path / "m"), str(tmp_path / "s0"), str(tmp_path / "s1")])
    assert rc == 0
    assert tree_hash(tmp_path / "m") == tree_hash(straight)


def test_shards_sharing_one_folder_finish_it(cfg, straight, tmp_path):
    out = tmp_path / "shared"
    assert not pipeline.generate(cfg, out, shard=(1, 2), progress=False)["finalized"]
    (out / "scenes" / ".tmp-000001-otherhost-1").mkdir()  # shard 1's leftover: shard 0 keeps it
    s = pipeline.generate(cfg, out, shard=(0, 2), resume=True, progress=False)
    assert s["finalized"] and (out / "scenes" / ".tmp-000001-otherhost-1").is_dir()
    (out / "scenes" / ".tmp-000001-otherhost-1").rmdir()
    assert tree_hash(out) == tree_hash(straight)


def test_merge_refuses_missing_scenes(cfg, tmp_path, capsys):
    pipeline.generate(cfg, tmp_path / "s0", shard=(0, 2), progress=False)
    rc = main(["dataset", "merge", str(tmp_path / "m"), str(tmp_path / "s0")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "scenes [1]" in err[0]
    assert not (tmp_path / "m").exists()


def test_killed_run_resumed_equals_straight_run(cfg, straight, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    real = generator.Generator.scene

    def crash_at_1(self, i):
        if i == 1:
            raise RuntimeError("worker killed")
        return real(self, i)

    monkeypatch.setattr(generator.Generator, "scene", crash_at_1)
    with pytest.raises(RuntimeError, match="worker killed"):
        pipeline.generate(cfg, out, progress=False)
    monkeypatch.setattr(generator.Generator, "scene", real)
    assert sorted(pipeline.complete_scenes(out)) == [0]
    assert not (out / "dataset.json").exists()
    assert not list((out / "scenes").glob(".tmp-*"))
    # a process killed while writing leaves a temporary folder: resume removes it
    leftover = out / "scenes" / ".tmp-000002-somehost-99999"
    leftover.mkdir()
    (leftover / "f00.depth.png").write_bytes(b"partial")
    rc = main(["dataset", "--out", str(out), "--resume", "--no-progress", "--config", str(_write_cfg(tmp_path, cfg))])
    assert rc == 0
    assert tree_hash(out) == tree_hash(straight)
    # without --resume a finished folder is refused
    rc = main(["dataset", "--out", str(out), "--no-progress", "--config", str(_write_cfg(tmp_path, cfg))])
    assert rc == 2


def test_process_killed_mid_scene_then_resumed_equals_straight_run(cfg, straight, tmp_path):
    """SIGKILL the real CLI while a scene folder is half-written, then --resume."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "funcbin", "dataset", "--config", str(_write_cfg(tmp_path, cfg)),
           "--out", str(out), "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    try:
        while proc.poll() is None and time.time() < deadline:
            if (out / "scenes").is_dir() and list((out / "scenes").glob(".tmp-*")):
                os.kill(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.002)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed mid-scene"
    assert not (out / "dataset.json").exists()
    # whatever the kill left, no scene folder is partial: complete ones only, or temp names
    for d in (out / "scenes").iterdir():
        assert d.name.startswith(".tmp-") or (d / "scene.json").is_file()
    rc = main(["dataset", "--out", str(out), "--resume", "--no-progress", "--config", str(_write_cfg(tmp_path, cfg))])
    assert rc == 0
    assert not list((out / "scenes").glob(".tmp-*"))
    assert tree_hash(out) == tree_hash(straight)


def _write_cfg(tmp_path, cfg) -> Path:
    import yaml

    from funcbin.config import to_dict

    p = tmp_path / "cfg.yaml"
    p.write_text(yaml.safe_dump(to_dict(cfg)))
    return p


@pytest.mark.parametrize("yaml_text, expect", [
    ("scenes: 2\nbogus_key: 1\n", "unknown key bogus_key"),
    ("parts_per_scene: [-1, 3]\n", "parts_per_scene"),
    ("scenes: -4\n", "scenes"),
    ("camera: {height_m: 0.2}\n", "camera"),
    ("camera: {fx: 2000, fy: 2000}\n", "camera"),
    ("drop: {orientation: sideways}\n", "drop.orientation"),
    ("splits: {train: 0.5, val: 0.2}\n", "splits"),
    ("sensor: {quant_step_m: 1.0}\n", "sensor.quant_step_m"),
    ("parts: [no_such_part]\n", "no_such_part"),
    ("bin: {inner_size_m: [0.12, 0.10]}\n", "more than the bin's inner floor"),
    ("parts_per_scene: [150, 190]\n", "cannot settle in the bin"),
])
def test_bad_config_is_one_line_exit_2_nothing_written(tmp_path, capsys, yaml_text, expect):
    c = tmp_path / "bad.yaml"
    c.write_text(yaml_text)
    out = tmp_path / "out"
    rc = main(["dataset", "--config", str(c), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and str(c) in err[0] and expect in err[0], err
    assert not out.exists()


def test_a_part_failing_parts_check_is_refused(tmp_path, capsys):
    from funcbin import labels

    mm = labels.load_part("labels/parts/rod_A.ply")
    mm.mesh.apply_scale(1000.0)  # a CAD export in millimetres
    labels.save_part(mm, tmp_path / "rod_mm.ply")
    bad = labels.load_part("labels/parts/rod_A.ply")  # small-end ring painted as bar
    bar, ring = bad.region("bar").id, bad.region("small_end_ring").id
    bad.vertex_function[bad.vertex_region == ring] = 1
    bad.vertex_region[bad.vertex_region == ring] = bar
    labels.save_part(bad, tmp_path / "rod_noring.ply")
    for name, expect in (("rod_mm.ply", "millimetres"), ("rod_noring.ply", "parts check")):
        c = tmp_path / "c.yaml"
        c.write_text(f"parts: [{tmp_path / name}]\n")
        rc = main(["dataset", "--config", str(c), "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1, err
        assert f"{c}: parts:" in err[0] and name in err[0] and expect in err[0], err
        assert not (tmp_path / "out").exists()


def test_empty_bin_has_no_annotations(cache, tmp_path):
    cfg = load_config(None, {**SMALL, "scenes": 1, "parts_per_scene": [0, 0], "splits": {"train": 1.0},
                             "picking_steps": 0, "physics": {"cache_dir": cache}})
    out = tmp_path / "empty"
    pipeline.generate(cfg, out, progress=False)
    fns = json.loads((out / "annotations" / "functions_train.json").read_text())
    objs = json.loads((out / "annotations" / "objects_train.json").read_text())
    assert len(fns["images"]) == 2 and fns["annotations"] == [] and objs["annotations"] == []
    from funcbin.datagen.io import load_frame

    f = load_frame(out, 0, 0)
    assert f["instance"].max() == 0 and f["function"].max() == 0 and f["hole"].max() == 0
    # the image centre sees the bare floor, 0.70 m (+- 5 cm jitter) below the camera
    assert f["depth_m"][30, 40] == pytest.approx(0.70, abs=0.06)


def test_load_frame_and_coco_files_follow_the_contract(straight):
    from pycocotools import mask as mask_util
    from pycocotools.coco import COCO

    from funcbin.datagen.io import load_frame

    manifest = json.loads((straight / "dataset.json").read_text())
    assert manifest["format"] == "funcbin-dataset/1"
    assert manifest["splits"] == {"train": [0, 1], "val": [2]}
    assert [c["name"] for c in manifest["categories"]][:2] == ["grasping", "action_big_end"]
    n_images = 0
    for split in manifest["splits"]:
        for kind in ("functions", "objects"):
            coco = COCO(str(straight / "annotations" / f"{kind}_{split}.json"))
            n_images += len(coco.imgs) if kind == "functions" else 0
            for ann in coco.dataset["annotations"]:
                img = coco.imgs[ann["image_id"]]
                f = load_frame(straight, img["scene"], img["frame"])
                m = mask_util.decode(ann["segmentation"]).astype(bool)
                k = ann["part_id"]
                if kind == "objects":
                    assert np.array_equal(m, f["instance"] == k)
                elif ann["region"].endswith("_hole"):
                    assert m.any() and np.all(f["hole"][m] == k)
                else:
                    rid = [r["region"] for r in f["frame"]["parts"][0]["regions"]].index(ann["region"])
                    assert np.array_equal(m, (f["instance"] == k) & (f["region"] == rid + 1))
    assert n_images == manifest["counts"]["frames"] == 12
    # the ground truth scored against itself is perfect (COCOeval reads our files as they are)
    import contextlib
    import io

    from pycocotools.cocoeval import COCOeval

    gt = COCO(str(straight / "annotations" / "functions_train.json"))
    dets = [{**a, "score": 1.0} for a in gt.dataset["annotations"]]
    with contextlib.redirect_stdout(io.StringIO()):
        ev = COCOeval(gt, gt.loadRes(dets), "segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    assert ev.stats[0] == pytest.approx(1.0)
    f = load_frame(straight, 1, 3)
    assert f["depth_m"].dtype == np.float32 and f["depth_m"].shape == (60, 80)
    assert f["instance"].dtype == np.uint16 and f["function"].dtype == np.uint8
    assert f["K"].shape == (3, 3) and f["T_world_cam"].shape == (4, 4)
    fr = f["frame"]
    assert fr["frame"] == 3 and fr["removed"] and fr["pick_step"] == 1
    removed = set(fr["removed"])
    assert removed.isdisjoint(p["id"] for p in fr["parts"])
    assert not np.isin(list(removed), f["instance"]).any()
    for p in fr["parts"]:
        assert p["in_bin"] and 0 <= p["visible_fraction"] <= 1


def test_audit_passes_on_a_generated_dataset(straight, capsys):
    rc = main(["dataset", "audit", str(straight)])
    out = capsys.readouterr().out
    assert rc == 0 and "parts below the floor (> 2 mm): 0" in out and "OK" in out


def test_shard_from_scheduler_environment(monkeypatch):
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "3")
    monkeypatch.setenv("SLURM_ARRAY_TASK_COUNT", "4")
    assert pipeline.parse_shard(None) == (3, 4)
    assert pipeline.parse_shard("1/2") == (1, 2)
    monkeypatch.delenv("SLURM_ARRAY_TASK_ID")
    monkeypatch.setenv("JOB_COMPLETION_INDEX", "2")
    monkeypatch.setenv("FUNCBIN_SHARD_COUNT", "5")
    assert pipeline.parse_shard(None) == (2, 5)
    from funcbin.errors import UserError

    with pytest.raises(UserError):
        pipeline.parse_shard("4/4")


def test_a_category_under_min_visible_px_is_named_with_its_reason(cfg, straight, tmp_path, caplog):
    import dataclasses
    import logging
    import shutil

    from funcbin.datagen import finalize as fin

    manifest = json.loads((straight / "dataset.json").read_text())
    cats, frames = manifest["categories"], manifest["counts"]["frames"]
    # the dataset as made (80 x 60, min_visible_px 5): the bars are annotated in plenty
    named = {line.split("'")[1] for line in fin.sparse_categories(straight, cfg, cats, frames)}
    assert "grasping" not in named
    # the same frames cut at 10^6 px: every category is seen, none annotated, each named
    # with the cut and the fix; finalize says so as a warning
    tight = dataclasses.replace(cfg, min_visible_px=10**6)
    lines = fin.sparse_categories(straight, tight, cats, frames)
    assert {line.split("'")[1] for line in lines} == {c["name"] for c in cats}
    assert all("under min_visible_px = 1000000" in line and "lower min_visible_px" in line for line in lines)
    copy = tmp_path / "ds"
    shutil.copytree(straight, copy)
    with caplog.at_level(logging.WARNING, logger="funcbin.datagen.finalize"):
        fin.finalize(copy, tight)
    assert sum("has 0 annotations" in r.getMessage() for r in caplog.records) == len(cats)
