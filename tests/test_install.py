"""funcbin claims one import name: installed into a fresh venv beside a foreign ``labels``
distribution, and run from a folder holding ``labels.py`` and ``train.py``, every stage
is still funcbin's own."""

import site
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def venv(tmp_path_factory):
    d = tmp_path_factory.mktemp("venv")
    v = d / "v"
    subprocess.run([sys.executable, "-m", "venv", str(v)], check=True)
    py = v / "bin" / "python"
    sp = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip())
    # the dependencies (torch, pybullet, ...) from this environment, not downloaded again
    (sp / "deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    # a foreign distribution that owns the name "labels"
    (sp / "labels").mkdir()
    (sp / "labels" / "__init__.py").write_text("raise ImportError('the foreign labels package')\n")
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(ROOT)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return v


def test_installed_funcbin_ignores_foreign_and_local_modules_of_its_stage_names(venv, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    for name in ("labels", "train", "infer", "datagen"):
        (work / f"{name}.py").write_text("raise ImportError('a local file of a stage name')\n")
    fb = str(venv / "bin" / "funcbin")
    for cmd in ([fb, "--help"], [str(venv / "bin" / "python"), "-m", "funcbin.cli", "--help"]):
        r = subprocess.run(cmd, cwd=work, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        for sub in ("parts", "dataset", "train", "export", "estimate", "trials"):
            assert sub in r.stdout, (cmd, sub)
    # a command that reads package data: the built-in rod, found from another folder
    r = subprocess.run([fb, "parts", "check", "--help"], cwd=work, capture_output=True, text=True)
    assert r.returncode == 0
    r = subprocess.run([str(venv / "bin" / "python"), "-c",
                        "from funcbin.paths import BUILTIN_PARTS; from funcbin import labels; "
                        "p = labels.load_part(BUILTIN_PARTS / 'rod_A.ply'); print(p.name, len(p.regions))"],
                       cwd=work, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.split()[0] == "rod_A", r.stderr[-2000:]
