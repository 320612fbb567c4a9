"""A damaged dataset is refused, naming the file, by every reader: export, audit, preview,
the core reader (load_frame, read_split) that train, evaluate and the estimator go through."""

import hashlib
import json
import shutil

import cv2
import numpy as np
import pytest

from funcbin.cli import main
from funcbin.errors import UserError


@pytest.fixture
def ds(tiny_dataset, tmp_path):
    """A copy of the session's tiny dataset, free to damage."""
    return shutil.copytree(tiny_dataset, tmp_path / "ds")


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _rewrite_checksums(scene_dir):
    """files.sha256 made to match the files as they are now (a careful edit)."""
    sums = scene_dir / "files.sha256"
    lines = []
    for line in sums.read_text().splitlines():
        _, _, name = line.partition("  ")
        lines.append(f"{hashlib.sha256((scene_dir / name).read_bytes()).hexdigest()}  {name}\n")
    sums.write_text("".join(lines))


def _edit_depth(ds, scene=1, frame=0, shape=None):
    """Another valid 16-bit depth PNG in place of a frame's (of another size if ``shape``)."""
    png = ds / "scenes" / f"{scene:06d}" / f"f{frame:02d}.depth.png"
    mm = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    mm = np.zeros(shape, np.uint16) + 700 if shape else mm + 5
    assert cv2.imwrite(str(png), mm)
    return png


def _export(ds, tmp_path, fmt="coco"):
    return main(["dataset", "export", str(ds), "--format", fmt, "--out", str(tmp_path / "x"),
                 "--no-progress"])


@pytest.mark.parametrize("damage", ["wrong_size", "wrong_size_checksums_too", "scene_json_cut",
                                    "edited_depth", "functions_test_missing", "functions_test_cut",
                                    "scene_missing"])
def test_export_refuses_a_damaged_dataset_naming_the_file(ds, tmp_path, capsys, damage):
    if damage.startswith("wrong_size"):
        png = _edit_depth(ds, 1, 0, shape=(60, 80))
        if damage.endswith("too"):
            _rewrite_checksums(png.parent)
            want = "000001: scene damaged: f00.depth.png is 60x80 but its camera is 120x160"
        else:
            want = "000001: scene damaged: f00.depth.png does not match its checksum"
    elif damage == "scene_json_cut":
        sj = ds / "scenes" / "000002" / "scene.json"
        sj.write_text(sj.read_text()[:80])
        want = "000002: scene damaged: scene.json does not match its checksum"
    elif damage == "edited_depth":
        _edit_depth(ds, 3, 1)
        want = "000003: scene damaged: f01.depth.png does not match its checksum"
    elif damage == "functions_test_missing":
        (ds / "annotations" / "functions_test.json").unlink()
        want = "functions_test.json: missing (split 'test' of dataset.json)"
    elif damage == "functions_test_cut":
        ann = ds / "annotations" / "functions_test.json"
        ann.write_text(ann.read_text()[:200])
        want = "functions_test.json: not readable COCO JSON"
    else:
        shutil.rmtree(ds / "scenes" / "000003")
        want = "000003: scene 3 (in "
    for fmt in ("coco", "bop"):
        assert _export(ds, tmp_path, fmt) == 2
        assert want in _error(capsys)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no export, no partial folder


def test_an_undamaged_dataset_exports_and_audits_clean(ds, tmp_path, capsys):
    assert _export(ds, tmp_path) == 0
    assert (tmp_path / "x" / "annotations" / "instances_test.json").is_file()
    assert main(["dataset", "audit", str(ds), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "COCO files: ok" in out and "damaged scenes: none" in out and "OK" in out


@pytest.mark.parametrize("cut", [True, False])
def test_audit_reads_every_splits_coco_files(ds, capsys, cut):
    ann = ds / "annotations" / "objects_val.json"
    if cut:
        ann.write_text(ann.read_text()[:300])
    else:
        ann.unlink()
    assert main(["dataset", "audit", str(ds), "--no-progress"]) == 1
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if "COCO files:" in x)
    assert str(ann) in line
    assert ("not readable COCO JSON" if cut else "missing (split 'val'") in line
    assert "FAILED" in out


def test_audit_finds_a_coco_file_of_other_scenes_or_with_dangling_ids(ds, capsys):
    val, test = (ds / "annotations" / f"functions_{s}.json" for s in ("val", "test"))
    val.write_bytes(test.read_bytes())  # a valid COCO file, of the wrong split's scenes
    data = json.loads(test.read_text())
    data["annotations"][0]["image_id"] = 99999
    test.write_text(json.dumps(data))
    assert main(["dataset", "audit", str(ds), "--no-progress"]) == 1
    line = next(x for x in capsys.readouterr().out.splitlines() if "COCO files:" in x)
    assert "functions_val.json: its images are of scenes [3], split 'val' of dataset.json" in line
    assert "lists [2]" in line
    assert "functions_test.json: annotation" in line and "image_id 99999" in line


def test_every_reader_refuses_an_edited_depth_png(ds):
    from funcbin.datagen.io import load_frame, read_split
    from funcbin.estimator.sources import OracleMasks
    from funcbin.train.data import open_split

    load_frame(ds, 3, 1)  # checked once and whole, then edited: the edit is still found
    png = _edit_depth(ds, 3, 1)
    want = f"{png.parent}: scene damaged: f01.depth.png does not match its checksum"
    for read in (lambda: load_frame(ds, 3, 0), lambda: read_split(ds, "functions", "test"),
                 lambda: open_split(ds, "functions", "test"),
                 lambda: open_split(ds, "joint", "test"),
                 lambda: OracleMasks(ds)(3, 0)):
        with pytest.raises(UserError) as e:
            read()
        assert want in str(e.value)
    load_frame(ds, 0, 0)  # other scenes read on


def test_estimate_and_preview_refuse_an_edited_depth_png_leaving_nothing(ds, tmp_path, capsys):
    _edit_depth(ds, 1, 0)
    assert main(["estimate", "--oracle", "--dataset", str(ds), "--scene", "1",
                 "--out", str(tmp_path / "est")]) == 2
    assert "000001: scene damaged: f00.depth.png does not match its checksum" in _error(capsys)
    out = tmp_path / "prev"
    assert main(["dataset", "preview", str(ds), "--out", str(out), "-n", "16"]) == 2
    assert "000001: scene damaged: f00.depth.png" in _error(capsys)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    # into a folder that exists: nothing added, nothing left beside it
    out.mkdir()
    (out / "keep.png").write_bytes(b"x")
    assert main(["dataset", "preview", str(ds), "--out", str(out), "-n", "16"]) == 2
    capsys.readouterr()
    assert [p.name for p in out.iterdir()] == ["keep.png"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_preview_names_a_missing_scene_and_writes_all_or_nothing(ds, tmp_path, capsys):
    from funcbin.datagen.preview import write_previews

    shutil.rmtree(ds / "scenes" / "000002")
    out = tmp_path / "prev"
    assert main(["dataset", "preview", str(ds), "--out", str(out), "-n", "2"]) == 2
    assert "000002: scene 2 (in " in _error(capsys) and not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    (ds / "dataset.json").write_text(json.dumps({**json.loads((ds / "dataset.json").read_text()),
                                                "splits": {"train": [0, 1]}}))
    paths = write_previews(ds, out, 3)
    assert [p.name for p in paths] == ["000000_f00.png", "000000_f01.png", "000000_f02.png"]
    assert sorted(p.name for p in out.iterdir()) == [p.name for p in paths]


def test_a_scene_is_hashed_once_a_process_and_again_after_an_edit(ds, monkeypatch):
    from funcbin.datagen import integrity
    from funcbin.datagen.io import load_frame

    calls = []
    real = integrity.damage
    monkeypatch.setattr(integrity, "damage", lambda d: calls.append(d.name) or real(d))
    for _ in range(3):  # three epochs
        for f in range(4):
            load_frame(ds, 2, f)
    assert calls == ["000002"]
    sj = ds / "scenes" / "000002" / "annotations.json"
    sj.write_text(sj.read_text() + " ")
    with pytest.raises(UserError, match="annotations.json does not match its checksum"):
        load_frame(ds, 2, 0)
    assert calls == ["000002", "000002"]


def test_a_dataset_without_checksums_is_refused_if_generated_else_read_with_one_warning(ds, caplog):
    from funcbin.datagen.io import load_frame, read_split

    for p in (ds / "scenes").glob("*/files.sha256"):
        p.unlink()
    with pytest.raises(UserError, match="000000: scene damaged: no files.sha256"):
        load_frame(ds, 0, 0)
    (ds / "config.json").unlink()  # as a dataset written by hand (tests, other tools)
    with caplog.at_level("WARNING"):
        read_split(ds, "functions", "train")
        load_frame(ds, 0, 0)
        load_frame(ds, 1, 0)
    lines = [r.getMessage() for r in caplog.records if "files.sha256" in r.getMessage()]
    assert len(lines) == 1 and "read unchecked" in lines[0]
