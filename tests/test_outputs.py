"""Every subcommand checks its outputs before it starts work, and one run at a time
writes into a folder: the wrong kind of --out, a path under a file, a read-only folder
and a folder another run holds are each one line on stderr, exit 2, nothing made."""

import os

import pytest

from funcbin.cli import main
from funcbin.outputs import check_output, exclusive

# (argv before the output path, argv after it): inputs need not exist, outputs are checked first
DIR_OUTS = [
    (["parts", "make", "--out"], []),
    (["dataset", "--out"], []),
    (["dataset", "merge"], ["shard"]),
    (["dataset", "preview", "ds", "--out"], []),
    (["train", "--config", "c.yaml", "--dataset", "ds", "--out"], []),
    (["predict", "--model", "m.pt", "x.png", "--out"], []),
    (["estimate", "--oracle", "--dataset", "ds", "--scene", "0", "--out"], []),
    (["trials", "--config", "c.yaml", "--oracle", "--out"], []),
]
FILE_OUTS = [
    ["export", "--checkpoint", "c.pt", "--out"],
    ["dataset", "audit", "ds", "--json"],
    ["evaluate", "--model", "m.pt", "--dataset", "ds", "--json"],
    ["estimate-eval", "--oracle", "--dataset", "ds", "--out"],
    ["parts", "show", "p.ply", "--out"],
]


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("before, after", DIR_OUTS, ids=lambda a: " ".join(a[:2]) if a else "")
def test_a_folder_output_given_as_a_file_or_under_a_file_is_refused(before, after, tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    assert main([*before, str(f), *after]) == 2
    assert "is a file, not a folder" in _one_line(capsys)
    assert main([*before, str(f / "sub"), *after]) == 2
    assert "nothing can be made under it" in _one_line(capsys)
    assert f.read_text() == "x" and sorted(os.listdir(tmp_path)) == ["taken"]


@pytest.mark.parametrize("before", FILE_OUTS, ids=lambda a: " ".join(a[:2]))
def test_a_file_output_given_as_a_folder_is_refused(before, tmp_path, capsys):
    assert main([*before, str(tmp_path)]) == 2
    assert "is a folder; give a file path" in _one_line(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(["parts", "make", "--out", str(ro / "parts")]) == 2
        assert "is not writable" in _one_line(capsys)
    finally:
        ro.chmod(0o700)


def test_a_second_run_into_a_held_folder_is_refused_and_the_folder_is_freed_after(tmp_path, capsys):
    out = tmp_path / "run"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("epochs: 1\n")
    with exclusive(out, "--out"):
        assert main(["train", "--config", str(cfg), "--dataset", str(tmp_path / "none"), "--out", str(out)]) == 2
        assert "another funcbin run is writing into this folder" in _one_line(capsys)
        assert main(["trials", "--config", str(cfg), "--oracle", "--out", str(out)]) == 2
        assert "another funcbin run" in _one_line(capsys)
    # the lock went with the first run; an empty folder a refused command made is removed
    assert not out.exists()
    assert main(["train", "--config", str(cfg), "--dataset", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "another funcbin run" not in _one_line(capsys)
    assert not out.exists()


def test_check_output_accepts_a_new_path_under_a_writable_folder(tmp_path):
    assert check_output(tmp_path / "a" / "b", "dir", "--out") == tmp_path / "a" / "b"
    assert check_output(tmp_path / "a" / "f.json", "file", "--json") == tmp_path / "a" / "f.json"
    assert not (tmp_path / "a").exists()  # checking makes nothing
