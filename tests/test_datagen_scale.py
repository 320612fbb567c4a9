"""datagen at scale: finalize streams each split's COCO files (the in-memory build's bytes,
memory flat in the scenes), merge --link / --move (the copy's bytes, no second copy), and
--resume trusting finished scenes by their record unless --verify."""

import importlib.util
import json
import os
import shutil
import tracemalloc
from collections import Counter
from pathlib import Path

import pytest
import yaml
from treeutil import tree_hash

from funcbin.cli import main
from funcbin.datagen import coco
from funcbin.datagen.finalize import finalize
from funcbin.datagen.layout import RUN_CONFIG, compact_json

ROOT = Path(__file__).resolve().parents[1]




def _cfg(ds: Path, **over):
    from funcbin.config import from_dict
    from funcbin.datagen.config import DatasetConfig

    d = {**json.loads((ds / RUN_CONFIG).read_text()), **over}
    return from_dict(DatasetConfig, d, str(ds / RUN_CONFIG))


def _in_memory_coco(ds: Path, ids: list[int], task: str, categories: list[dict]) -> str:
    """What finalize wrote before it streamed: one coco.build over the whole split."""
    images, anns = [], []
    for i in ids:
        rec = json.loads((ds / "scenes" / f"{i:06d}" / "annotations.json").read_text())
        images += rec["images"]
        anns += rec[task]
    return compact_json(coco.build(images, anns, categories))


def test_streamed_coco_files_have_the_in_memory_builds_bytes(tiny_dataset, tmp_path):
    ds = shutil.copytree(tiny_dataset, tmp_path / "ds")
    man = json.loads((ds / "dataset.json").read_text())
    shutil.rmtree(ds / "annotations")
    (ds / "dataset.json").unlink()
    finalize(ds, _cfg(ds))
    assert tree_hash(ds) == tree_hash(tiny_dataset)  # dataset.json too
    for split, ids in man["splits"].items():
        for task, cats in (("functions", man["categories"]), ("objects", man["object_categories"])):
            got = (ds / "annotations" / f"{task}_{split}.json").read_text()
            assert got == _in_memory_coco(ds, ids, task, cats), (task, split)
            assert json.loads(got)["annotations"], (task, split)  # not a trivially empty file
    assert sorted(p.name for p in (ds / "annotations").iterdir()) == sorted(
        f"{t}_{s}.json" for t in ("functions", "objects") for s in man["splits"])  # no temp left


def _bench():
    spec = importlib.util.spec_from_file_location("bench_finalize", ROOT / "bench" / "bench_finalize.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _records_only(template: Path, out: Path, n: int) -> list[int]:
    """``out``/scenes/i/annotations.json for i < n: ``template``'s records renumbered, all
    :func:`write_split` reads."""
    renumbered = _bench().renumbered
    scene = json.loads((template / "scene.json").read_text())
    rec = json.loads((template / "annotations.json").read_text())
    for i in range(n):
        d = out / "scenes" / f"{i:06d}"
        d.mkdir(parents=True)
        (d / "annotations.json").write_text(compact_json(renumbered(scene, rec, i)[1]))
    return list(range(n))


def _peak(fn, *args) -> int:
    tracemalloc.start()
    try:
        fn(*args)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_splits_coco_files_are_written_in_memory_flat_in_the_scenes(tiny_dataset, tmp_path):
    from funcbin.datagen.finalize import write_split

    man = json.loads((tiny_dataset / "dataset.json").read_text())
    cats = {"functions": man["categories"], "objects": man["object_categories"]}
    new, old = {}, {}
    for n in (25, 200):  # tracemalloc makes allocating ~10x slower: small enough
        ids = _records_only(tiny_dataset / "scenes" / "000000", tmp_path / f"n{n}", n)
        counts = {"redraws": Counter(), "pick_stops": Counter(), "attempts": 0}
        new[n] = _peak(write_split, tmp_path / f"n{n}", "train", ids, cats, counts)
        old[n] = _peak(_in_memory_coco, tmp_path / f"n{n}", ids, "functions", cats["functions"])
        got = json.loads((tmp_path / f"n{n}" / "annotations" / "functions_train.json").read_text())
        assert len(got["images"]) == 4 * n and counts["attempts"] == n
    # the measure sees records held: the one build's peak grows ~6x (8 -> 47 MB at 50 -> 400)
    assert old[200] > 4 * old[25], old
    assert new[200] < 1.5 * new[25], (new, old)  # ~0.3 MB at both


def test_a_scene_record_out_of_order_is_refused_not_silently_reordered(tiny_dataset, tmp_path):
    from funcbin.datagen.finalize import write_split

    ds = shutil.copytree(tiny_dataset, tmp_path / "ds")
    with pytest.raises(ValueError, match="000000/annotations.json: image id 1 is not after"):
        write_split(ds, "x", [1, 0], {"functions": []}, {"redraws": {}, "pick_stops": {},
                                                            "attempts": 0})
    assert not (ds / "annotations" / "functions_x.json").exists()


# -- merge --link / --move -------------------------------------------------------------


def _shards(ds: Path, root: Path) -> list[Path]:
    """Two shard folders of ``ds``'s scenes (even, odd), as `--shard k/2` runs leave them."""
    out = []
    for k in range(2):
        d = root / f"s{k}"
        (d / "scenes").mkdir(parents=True)
        shutil.copy2(ds / RUN_CONFIG, d / RUN_CONFIG)
        for p in sorted((ds / "scenes").iterdir()):
            if int(p.name) % 2 == k:
                shutil.copytree(p, d / "scenes" / p.name)
        out.append(d)
    return out


def test_merge_link_gives_the_copys_bytes_and_links_the_files(tiny_dataset, tmp_path):
    shards = _shards(tiny_dataset, tmp_path)
    assert main(["dataset", "merge", str(tmp_path / "copy"), *map(str, shards)]) == 0
    assert main(["dataset", "merge", str(tmp_path / "link"), *map(str, shards), "--link"]) == 0
    assert tree_hash(tmp_path / "link") == tree_hash(tmp_path / "copy") == tree_hash(tiny_dataset)
    linked = (tmp_path / "link" / "scenes" / "000003" / "f00.depth.png").stat()
    src = (shards[1] / "scenes" / "000003" / "f00.depth.png").stat()
    assert linked.st_ino == src.st_ino and linked.st_nlink == 2
    assert (tmp_path / "copy" / "scenes" / "000003" / "f00.depth.png").stat().st_nlink == 1
    assert not list((tmp_path / "link" / "scenes").glob(".tmp-*"))


def test_merge_link_copies_where_it_cannot_link_saying_so_once(tiny_dataset, tmp_path, monkeypatch,
                                                              caplog):
    import errno

    shards = _shards(tiny_dataset, tmp_path)

    def other_fs(src, dst):
        raise OSError(errno.EXDEV, os.strerror(errno.EXDEV))

    monkeypatch.setattr(os, "link", other_fs)
    with caplog.at_level("WARNING"):
        assert main(["dataset", "merge", str(tmp_path / "m"), *map(str, shards), "--link"]) == 0
    lines = [r.getMessage() for r in caplog.records if "copying it instead" in r.getMessage()]
    assert len(lines) == 1 and "Invalid cross-device link" in lines[0], lines
    assert f"{shards[0]}/scenes/000000/" in lines[0] and f"into {tmp_path / 'm'} " in lines[0]
    assert tree_hash(tmp_path / "m") == tree_hash(tiny_dataset)
    assert (tmp_path / "m" / "scenes" / "000000" / "f00.depth.png").stat().st_nlink == 1


def test_merge_move_empties_the_shards_and_runs_again_after_an_interruption(tiny_dataset, tmp_path,
                                                                            monkeypatch):
    from funcbin.datagen import finalize as fin

    shards = _shards(tiny_dataset, tmp_path)

    def killed(out_dir, cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(fin, "finalize", killed)
    with pytest.raises(KeyboardInterrupt):  # killed after the scenes moved, before finalize
        fin.merge(tmp_path / "m", shards, mode="move")
    monkeypatch.undo()
    assert not any(list((s / "scenes").iterdir()) for s in shards)
    assert main(["dataset", "merge", str(tmp_path / "m"), *map(str, shards), "--move"]) == 0
    assert tree_hash(tmp_path / "m") == tree_hash(tiny_dataset)


def test_merge_link_and_move_together_are_refused(tiny_dataset, tmp_path, capsys):
    shards = _shards(tiny_dataset, tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["dataset", "merge", str(tmp_path / "m"), *map(str, shards), "--link", "--move"])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


# -- --resume trusts finished scenes; --verify hashes them --------------------------------


def _resume(ds: Path, cfg_file: Path, *extra: str) -> int:
    return main(["dataset", "--config", str(cfg_file), "--out", str(ds), "--resume", "--no-progress",
                 *extra])


def test_resume_trusts_a_finished_scene_and_verify_remakes_an_edited_one(tiny_dataset, tmp_path,
                                                                         capsys):
    ds = shutil.copytree(tiny_dataset, tmp_path / "ds")
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(json.loads((ds / RUN_CONFIG).read_text())))
    png = ds / "scenes" / "000001" / "f00.depth.png"
    png.write_bytes(png.read_bytes() + b"edited")  # after the scene was finished
    (ds / "scenes" / "000003" / "files.sha256").unlink()  # an unfinished scene is still made
    capsys.readouterr()
    # trusted at start-up: not made again; finalize, which reads every scene, refuses it
    assert _resume(ds, cfg_file) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "000001: scene damaged: f00.depth.png does not match" in err[0], err
    assert "--resume --verify" in err[0]
    assert png.read_bytes().endswith(b"edited")
    assert (ds / "scenes" / "000003" / "files.sha256").is_file()
    # --verify hashes every scene and makes the edited one again: the dataset as it was
    assert _resume(ds, cfg_file, "--verify") == 0
    assert "1 scenes written (3 already there)" in capsys.readouterr().out
    assert tree_hash(ds) == tree_hash(tiny_dataset)


def test_verify_without_resume_is_refused(tiny_dataset, tmp_path, capsys):
    assert main(["dataset", "--out", str(tmp_path / "new"), "--verify", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--verify" in err[0] and "--resume" in err[0]
    assert not (tmp_path / "new").exists()

