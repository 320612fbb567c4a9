"""Shared modules: depth encoding (eq. 1), atomic writes, config loading, the CLI."""

import subprocess
import sys
from dataclasses import dataclass, field

import numpy as np
import pytest

from funcbin import config, depth, io
from funcbin.errors import UserError


def test_eq1_round_trip_within_one_step_and_zero_means_no_point():
    d = np.array([[0.0, 0.5, 0.75, 1.0]])
    v = depth.encode_u8(d, 0.5, 1.0)
    assert v[0, 0] == 0 and v[0, 1] >= 1
    back = depth.decode_u8(v, 0.5, 1.0)
    assert back[0, 0] == 0
    assert np.all(np.abs(back[0, 1:] - d[0, 1:]) <= 0.5 / 255 + 1e-9)


def test_backproject_then_project_returns_pixel_centres():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    d = np.full((480, 640), 0.8)
    pts = depth.backproject(d, K)
    uv = depth.project(pts.reshape(-1, 3), K).reshape(480, 640, 2)
    assert np.allclose(uv[10, 20], [20.5, 10.5])
    # the optical axis passes between the four centre pixels
    assert np.allclose(pts[239:241, 319:321, :2].mean(axis=(0, 1)), 0.0)


def test_mm_round_trip():
    d = np.array([0.0, np.nan, 0.1234, 1.0])
    assert depth.m_to_mm(d).tolist() == [0, 0, 123, 1000]


def test_read_depth_png_reads_mm_and_names_the_file_and_fix_on_bad_input(tmp_path):
    import cv2

    mm = np.array([[0, 450], [800, 65535]], dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    np.testing.assert_allclose(depth.read_depth_png(tmp_path / "d.png", "fix it"), mm / 1000.0, rtol=1e-6)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((2, 2, 3), np.uint8))
    for name, why in (("rgb.png", "one-channel uint16"), ("none.png", "missing")):
        with pytest.raises(UserError, match=why) as e:
            depth.read_depth_png(tmp_path / name, "regenerate it")
        assert name in str(e.value) and str(e.value).endswith("regenerate it")


def test_atomic_write_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out.json"

    def boom(p):
        p.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        io.atomic_write(target, boom)
    assert list(tmp_path.iterdir()) == []
    io.write_json(target, {"b": 1, "a": [1.5]})
    assert target.read_text() == '{\n "a": [\n  1.5\n ],\n "b": 1\n}\n'
    # same permissions as a plain open() would give, not mkstemp's 0600
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert target.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


@dataclass
class _Inner:
    n: int = 1

    def __post_init__(self):
        if self.n < 0:
            raise ValueError("inner.n: must be >= 0")


@dataclass
class _Cfg:
    name: str = "x"
    size: float = 1.0
    inner: _Inner = field(default_factory=_Inner)


def test_config_unknown_key_names_key_and_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("name: a\ninner:\n  m: 3\n")
    with pytest.raises(UserError, match=r"c.yaml: unknown key inner.m"):
        config.from_dict(_Cfg, config.load_yaml(p), source=str(p))


def test_config_range_error_and_types(tmp_path):
    with pytest.raises(UserError, match="inner.n: must be >= 0"):
        config.from_dict(_Cfg, {"inner": {"n": -1}}, source="c.yaml")
    with pytest.raises(UserError, match="size: expected a number"):
        config.from_dict(_Cfg, {"size": "big"}, source="c.yaml")
    cfg = config.from_dict(_Cfg, {"size": 2, "inner": {"n": 4}}, source="c.yaml")
    assert cfg.size == 2.0 and cfg.inner.n == 4


def test_help_is_fast_and_imports_nothing_heavy():
    code = (
        "import sys, time; t = time.time()\n"
        "from funcbin.cli import build_parser; build_parser().format_help()\n"
        "heavy = [m for m in ('torch', 'pybullet', 'trimesh', 'cv2') if m in sys.modules]\n"
        "print(heavy, time.time() - t)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    heavy, _ = out.stdout.rsplit(" ", 1)
    # what makes --help slow is a heavy import; that is asserted, not a wall clock that a
    # loaded CI machine can exceed (bench/ measures start-up time)
    assert heavy == "[]"


@pytest.mark.parametrize("yaml_text, expect", [
    ("camera: {fx: .nan}\n", "camera.fx: nan is not a finite number"),
    ("camera: {width: 100000, height: 100000}\n", "camera.width/height: 100000 x 100000 is over"),
])
def test_dataset_config_values_that_crashed_are_one_line(tmp_path, capsys, yaml_text, expect):
    from funcbin.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml_text)
    assert main(["dataset", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not (tmp_path / "o").exists()  # and a fixed re-run is not blocked


def test_model_and_show_sizes_are_checked(tmp_path, capsys):
    from funcbin.cli import main

    cfg = tmp_path / "t.yaml"
    cfg.write_text("model: {min_size: 0}\n")
    assert main(["train", "--config", str(cfg), "--dataset", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "model.min_size/max_size" in capsys.readouterr().err
    part = __import__("funcbin.paths", fromlist=["x"]).BUILTIN_PARTS / "rod_A.ply"
    assert main(["parts", "show", str(part), "--size", "0", "--out", str(tmp_path / "p.png")]) == 2
    assert "--size 0" in capsys.readouterr().err


def test_shipped_configs_resolve_from_any_working_directory(tmp_path, monkeypatch):
    from pathlib import Path

    from funcbin.assembly.config import load_trials_config
    from funcbin.datagen.config import load_config, resolve_part_path
    from funcbin.paths import cache_dir, parts_dir

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("FUNCBIN_CACHE_ROOT", raising=False)
    for name in ("default", "paper"):
        t = load_trials_config(root / "configs" / "trials" / f"{name}.yaml")
        assert all((parts_dir(t.parts_dir) / f"{rod}.ply").is_file() for rod in t.rods)
        assert not str(cache_dir(t.cache_dir)).startswith(str(tmp_path))
    for name in ("default", "paper"):
        d = load_config(root / "configs" / "datasets" / f"{name}.yaml")
        assert all(resolve_part_path(p).is_file() for p in d.parts)
        assert cache_dir(d.physics.cache_dir) == Path.home() / d.physics.cache_dir
    assert not any(tmp_path.iterdir())  # nothing was written into the working directory
