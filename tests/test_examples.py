"""examples/: the Slurm array script is valid bash whose funcbin line parses, and run as two
array tasks at once makes the straight run's bytes; the Kubernetes manifest is an Indexed Job
whose funcbin command parses, whose shard count is its completions, and whose volume and
config are mounted where the command reads and writes."""

import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from treeutil import tree_hash

from funcbin.cli import build_parser
from funcbin.datagen.cli import _generate
from funcbin.datagen.pipeline import parse_shard

ROOT = Path(__file__).resolve().parents[1]
SBATCH = ROOT / "examples" / "slurm" / "dataset.sbatch"
MANIFEST = ROOT / "examples" / "kubernetes" / "dataset-job.yaml"


def _funcbin_line(script: str, values: dict[str, str]) -> list[str]:
    """The script's one ``funcbin dataset`` command, its shell variables set to ``values``."""
    lines = [ln for ln in script.splitlines() if ln.startswith("funcbin dataset")]
    assert len(lines) == 1, lines
    argv = shlex.split(lines[0])
    assert all(a.lstrip("$") in values for a in argv if a.startswith("$")), argv
    return [values[a[1:]] if a.startswith("$") else a for a in argv]


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_sbatch_script_is_bash_and_an_array_job_whose_command_parses():
    subprocess.run(["bash", "-n", str(SBATCH)], check=True)
    text = SBATCH.read_text()
    array = [ln for ln in text.splitlines() if ln.startswith("#SBATCH --array=")]
    assert len(array) == 1 and array[0].split("=", 1)[1].startswith("0-"), array
    argv = _funcbin_line(text, {"CONFIG": "c.yaml", "OUT": "/shared/d", "WORKERS": "2"})
    args = build_parser().parse_args(argv[1:])
    assert args.func is _generate and args.dataset_command is None
    assert args.shard is None  # the shard comes from the array task's environment
    assert (args.config, args.out, args.workers, args.resume) == ("c.yaml", "/shared/d", 2, True)


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_sbatch_script_as_two_array_tasks_equals_a_straight_run(tiny_dataset, tmp_path):
    out = tmp_path / "shared"
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "CONFIG": str(tiny_dataset / "config.json"), "OUT": str(out),
           "SLURM_ARRAY_TASK_COUNT": "2", "SLURM_ARRAY_TASK_MIN": "0"}
    env.pop("SLURM_CPUS_PER_TASK", None)
    env.pop("JOB_COMPLETION_INDEX", None)
    tasks = [subprocess.Popen(["bash", str(SBATCH)], env={**env, "SLURM_ARRAY_TASK_ID": str(k)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for k in (0, 1)]
    results = [t.communicate(timeout=300) for t in tasks]
    assert [t.returncode for t in tasks] == [0, 0], [e for _, e in results]
    assert all(": 2 scenes written" in o for o, _ in results), results  # a share each
    assert any("complete (4 scenes)" in o for o, _ in results)  # the last to finish finalized
    assert tree_hash(out) == tree_hash(tiny_dataset)


def _manifest() -> dict[str, dict]:
    docs = [d for d in yaml.safe_load_all(MANIFEST.read_text()) if d]
    by_kind = {d["kind"]: d for d in docs}
    assert len(by_kind) == len(docs), "one document of each kind"
    return by_kind


def test_kubernetes_manifest_is_an_indexed_job_running_funcbin_dataset(monkeypatch):
    docs = _manifest()
    job = docs["Job"]["spec"]
    assert job["completionMode"] == "Indexed"
    n = job["completions"]
    assert 1 <= job["parallelism"] <= n
    pod = job["template"]["spec"]
    (c,) = pod["containers"]
    assert c["command"][:2] == ["funcbin", "dataset"]
    args = build_parser().parse_args(c["command"][1:])
    assert args.func is _generate and args.shard is None and args.resume
    env = {e["name"]: e["value"] for e in c["env"]}
    assert env["FUNCBIN_SHARD_COUNT"] == str(n)
    # what funcbin makes of the pod's environment: the last pod is shard n-1 of n
    for k in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("JOB_COMPLETION_INDEX", str(n - 1))
    monkeypatch.setenv("FUNCBIN_SHARD_COUNT", env["FUNCBIN_SHARD_COUNT"])
    assert parse_shard(None) == (n - 1, n)
    # --out on the shared claim, --config from the ConfigMap, both mounted where they are read
    mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
    vols = {v["name"]: v for v in pod["volumes"]}
    out_vol = next(k for k, p in mounts.items() if Path(args.out).is_relative_to(p))
    claim = vols[out_vol]["persistentVolumeClaim"]["claimName"]
    assert docs["PersistentVolumeClaim"]["metadata"]["name"] == claim
    assert "ReadWriteMany" in docs["PersistentVolumeClaim"]["spec"]["accessModes"]
    cfg_vol = next(k for k, p in mounts.items() if Path(args.config).parent == Path(p))
    cm = docs["ConfigMap"]
    assert vols[cfg_vol]["configMap"]["name"] == cm["metadata"]["name"]
    assert Path(args.config).name in cm["data"]


def test_kubernetes_configmap_holds_a_valid_dataset_config(tmp_path):
    from funcbin.datagen.config import load_config

    (name, text), = _manifest()["ConfigMap"]["data"].items()
    p = tmp_path / name
    p.write_text(text)
    cfg = load_config(p)  # unknown keys or bad values raise UserError
    assert cfg.scenes == yaml.safe_load(text)["scenes"]
