"""`funcbin trials`: the same seed gives the same table, whatever the pool; bad input is one line."""

from __future__ import annotations

import pytest
from treeutil import live_processes

from funcbin.cli import main

SMALL = """\
seed: 7
trials_per_rod: 1
rods: [rod_A]
methods: [fc, baseline]
snapshots: 1
workers: 1
retries: 2
second_look: true
cache_dir: {cache}
pile: {{parts_min: 3, parts_max: 3}}
camera: {{width: 320, height: 240, fx_px: 290.0, height_m: 0.75}}
"""


@pytest.fixture(scope="module")
def small_config(tmp_path_factory):
    d = tmp_path_factory.mktemp("trials")
    p = d / "small.yaml"
    p.write_text(SMALL.format(cache=d / "hulls"))
    return p


def test_same_seed_same_table_serial_or_pool(small_config, tmp_path):
    from funcbin.assembly.main import trials

    a = trials(small_config, out=tmp_path / "a", workers=1)
    b = trials(small_config, out=tmp_path / "b", workers=2)
    for name in ("tables.md", "trials.csv", "config.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert (tmp_path / "a" / "trials.png").is_file()
    rows = a["rows"]
    assert [(r["rod"], r["trial"], r["method"]) for r in rows] == [("rod_A", 0, "fc"), ("rod_A", 0, "baseline")]
    assert all(r["success"] in (0, 1) and (r["success"] == 1) == (r["reason"] == "") for r in rows)
    # every attempt is counted: its reasons, the last one the row's
    for r in rows:
        got = r["reasons"].split(";")
        assert r["attempts"] + r["refused"] == len(got) and r["attempts"] <= 3
        assert got[-1] == (r["reason"] or "success")
        assert all(x in ("approach_collision", "missed_grasp", "tangled_lift", "slip_or_drop") for x in got[:-1])
    text = (tmp_path / "a" / "tables.md").read_text()
    assert "Table 1" in text and "Table 2" in text and "| rod A |" in text
    assert b["means"] == a["means"]


def test_a_retry_takes_the_best_candidate_not_yet_tried():
    import numpy as np

    from funcbin.assembly.config import TrialsConfig
    from funcbin.assembly.run import _untried

    cands = [{"G": {"position_world": [0.0, 0.0, 0.05]}}, {"G": {"position_world": [0.01, 0.0, 0.05]}},
             {"G": {"position_world": [0.1, 0.0, 0.05]}}]
    assert _untried(cands, []) is cands[0]
    assert _untried(cands, [np.array([0.0, 0.0, 0.05])]) is cands[2]  # 1 cm away is the same grasp
    assert _untried(cands, [np.array([0.0, 0.0, 0.05]), np.array([0.1, 0.0, 0.05])]) is None
    with pytest.raises(ValueError, match="retries"):
        TrialsConfig(retries=-1)


def test_a_path_the_planner_refuses_costs_no_retry_and_the_next_candidate_is_tried(small_config, monkeypatch):
    import sys

    import numpy as np

    import funcbin.assembly.trial as trial
    from funcbin.assembly import run
    from funcbin.assembly.config import load_trials_config
    from funcbin.assembly.trial import TrialResult

    est_mod = sys.modules["funcbin.estimator.estimate"]
    cands = [{"G": {"position_world": [0.05 * i, 0.0, 0.02]}, "A": {"position_world": [0.0, 0.0, 0.02]},
              "part_id": i} for i in range(6)]
    images = []
    monkeypatch.setattr(est_mod, "estimate", lambda depth, *a, **k: images.append(depth) or {"candidates": cands})
    plan = iter(["refused", "refused", "moved", "refused", "moved", "moved", "moved"])
    tried = []

    def fake_trial(scene, cand, cfg, **kw):
        tried.append(cand["part_id"])
        res = TrialResult(False, "approach_collision", tried_g=cand["G"]["position_world"],
                          pile_after=dict(scene.poses), refused=next(plan) == "refused")
        return res

    monkeypatch.setattr(trial, "run_trial", fake_trial)
    cfg = load_trials_config(small_config)
    cfg.methods = ["fc"]
    rows, _ = run.run_job(cfg, run.Source(), run.Job("rod_A", 0, 0, False))
    (row,) = rows
    # 1 + retries = 3 moves; the 3 refusals on the way cost none of them
    assert tried == [0, 1, 2, 3, 4, 5] and row["attempts"] == 3 and row["refused"] == 3
    assert row["reasons"].split(";") == ["approach_collision"] * 6
    # a refusal leaves the pile as it was: only a move has the pile imaged again
    assert len(images) == 3
    assert np.isfinite(images[0]).all()


def test_cli_bad_config_key_is_one_line_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("trials_per_rods: 3\n")
    rc = main(["trials", "--config", str(bad), "--oracle", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "trials_per_rods" in err and "trials_per_rod" in err
    assert not (tmp_path / "out").exists()


def test_cli_unknown_method_and_missing_dataset(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("methods: [fc, magic]\n")
    assert main(["trials", "--config", str(cfg), "--oracle", "--out", str(tmp_path / "o")]) == 2
    assert "magic" in capsys.readouterr().err
    cfg.write_text("rods: [rod_A]\n")
    rc = main(["trials", "--config", str(cfg), "--oracle", "--dataset", str(tmp_path / "nope"),
               "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "dataset.json" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_trials_on_dataset_frames(tiny_dataset, tmp_path):
    """--dataset: the piles are the dataset's frames (its poses, depth and label maps)."""
    import json

    from funcbin.assembly.main import trials
    from funcbin.assembly.trial import REASONS

    cfg = tmp_path / "d.yaml"
    cfg.write_text(f"trials_per_rod: 1\nrods: [rod_B]\nmethods: [fc]\nworkers: 1\nsnapshots: 0\n"
                   f"retries: 0\nsecond_look: false\ncache_dir: {tmp_path / 'hulls'}\n")
    out = trials(cfg, out=tmp_path / "o", dataset=tiny_dataset)
    (row,) = out["rows"]
    scenes = {json.loads(p.read_text())["scene"]: json.loads(p.read_text())["part"]
              for p in (tiny_dataset / "scenes").glob("*/scene.json")}
    assert scenes[row["scene"]] == "rod_B" and row["frame"] == 0
    # the trial ran on that frame's pile: its parts, less the ones the frame has picked away
    fr = json.loads((tiny_dataset / "scenes" / f"{row['scene']:06d}" / "scene.json").read_text())["frames"][0]
    assert row["parts"] == len(fr["parts"]) - len(fr.get("removed", []))
    assert row["reason"] in REASONS or (row["success"] == 1 and row["reason"] == "")
    assert "dataset" in (tmp_path / "o" / "tables.md").read_text()


def test_model_detections_become_estimator_masks():
    import numpy as np

    from funcbin.assembly.run import model_masks
    from funcbin.estimator.config import EstimatorConfig
    from funcbin.labels.taxonomy import categories

    cats = categories("connecting_rod")

    class Fake:  # what infer.load returns: categories, __call__ -> masks (N, H, W)
        categories = cats

        def __call__(self, depth, score_threshold=0.0):
            m = np.zeros((2, 4, 5), np.float32)
            m[0, 1:3, 1:4] = 0.9
            m[1, 0, 0] = 0.9
            return {"labels": np.array([1, 4]), "scores": np.array([0.9, 0.2]), "masks": m,
                    "boxes": np.zeros((2, 4))}

    out = model_masks(Fake(), np.ones((4, 5), np.float32), EstimatorConfig())
    assert len(out) == 1  # the 0.2 detection is under min_score
    (m,) = out
    assert (m["category"], m["function"], m["region_class"]) == ("grasping", "grasping", None)
    assert m["mask"].shape == (4, 5) and int(m["mask"].sum()) == 6 and m["part_id"] is None


RESUME = """\
seed: 3
trials_per_rod: 5
rods: [rod_A]
methods: [fc]
snapshots: 1
workers: 1
retries: 0
second_look: false
cache_dir: {cache}
pile: {{parts_min: 3, parts_max: 4}}
camera: {{width: 320, height: 240, fx_px: 290.0, height_m: 0.75}}
"""


@pytest.fixture(scope="module")
def straight_trials(tmp_path_factory):
    from funcbin.assembly.main import trials

    d = tmp_path_factory.mktemp("resume")
    cfg = d / "c.yaml"
    cfg.write_text(RESUME.format(cache=d / "hulls"))
    return cfg, trials(cfg, out=d / "straight")


def test_oracle_masks_put_most_rods_in(straight_trials):
    """A working pipeline inserts most rods with oracle masks (measured 91 % of 200 with
    retries, 78.5 % at the first attempt); a broken one inserts none. At 75 % per trial the
    chance of at most 1 of 5 is 1.6 %, at the measured first-attempt rate 0.7 %."""
    _, res = straight_trials
    wins = sum(r["success"] for r in res["rows"])
    assert len(res["rows"]) == 5 and wins >= 2, [r["reason"] for r in res["rows"]]


def test_trials_stopped_then_resumed_equal_the_straight_run(straight_trials, tmp_path, monkeypatch):
    from funcbin.assembly import run
    from funcbin.assembly.main import trials

    cfg, _ = straight_trials
    real = run.run_job

    def killed_at_3(c, source, job):
        if job.trial == 3:
            raise KeyboardInterrupt  # the run stopped while this pile ran
        return real(c, source, job)

    monkeypatch.setattr(run, "run_job", killed_at_3)
    with pytest.raises(KeyboardInterrupt):
        trials(cfg, out=tmp_path / "r")
    assert not (tmp_path / "r" / "trials.csv").exists()
    assert len((tmp_path / "r" / "progress" / "jobs.jsonl").read_text().splitlines()) == 1 + 3
    monkeypatch.setattr(run, "run_job", real)
    calls = []
    monkeypatch.setattr(run, "run_job", lambda c, s, j: calls.append(j.trial) or real(c, s, j))
    assert main(["trials", "--config", str(cfg), "--oracle", "--out", str(tmp_path / "r"), "--resume"]) == 0
    assert calls == [3, 4]  # the finished piles are not run again
    straight = cfg.parent / "straight"
    for name in ("tables.md", "trials.csv", "config.json", "trials.png"):
        assert (tmp_path / "r" / name).read_bytes() == (straight / name).read_bytes(), name


def test_resume_of_another_config_or_of_nothing_is_refused(straight_trials, tmp_path, capsys):
    cfg, _ = straight_trials
    out = str(tmp_path / "x")
    assert main(["trials", "--config", str(cfg), "--oracle", "--out", out, "--resume"]) == 2
    assert "drop --resume" in capsys.readouterr().err
    rc = main(["trials", "--config", str(cfg), "--oracle", "--out", str(cfg.parent / "straight"),
               "--resume", "--seed", "4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "another config" in err[0]


def test_out_that_is_a_file_is_refused_before_any_trial(straight_trials, tmp_path, capsys, monkeypatch):
    from funcbin.assembly import run

    cfg, _ = straight_trials
    monkeypatch.setattr(run, "run_job", lambda *a: pytest.fail("a trial ran"))
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["trials", "--config", str(cfg), "--oracle", "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file, not a folder" in err[0]


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="/proc and prctl")
def test_a_killed_run_takes_its_pool_workers_with_it(straight_trials, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg, _ = straight_trials
    proc = subprocess.Popen([sys.executable, "-m", "funcbin", "trials", "--config", str(cfg), "--oracle",
                             "--out", str(tmp_path / "o"), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while len(kids := live_processes(parent=proc.pid)) < 2 and time.time() < deadline:
            time.sleep(0.2)
        assert len(kids) >= 2, "the pool did not start"
        time.sleep(2.0)  # the workers are into their first piles
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    deadline = time.time() + 15
    while any(_alive(k) for k in kids) and time.time() < deadline:
        time.sleep(0.2)
    assert not [k for k in kids if _alive(k)], "pool workers outlived the killed run"


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_wrong_pairing_fails_as_the_pairing_says(small_config, monkeypatch):
    """The estimate pairs one part's grasp with another part's hole (what a mask spanning
    two parts does to the function method): the robot carries the wrong A over the shaft,
    misses it, and the table puts the failure at the estimation stage."""
    import importlib

    import numpy as np

    from funcbin.assembly import report, run
    from funcbin.assembly.config import load_trials_config

    est_mod = importlib.import_module("funcbin.estimator.estimate")  # the package re-exports the function

    real = est_mod.estimate
    seen = {}

    def wrong_pair(depth, *a, **k):
        res = real(depth, *a, **k)
        cands = res["candidates"]
        other = next((c for c in cands[1:] if c["part_id"] != cands[0]["part_id"]), None)
        assert other is not None, "the pile needs candidates on two parts"
        seen["pair"] = (cands[0]["part_id"], other["part_id"])
        seen["a_gap_m"] = float(np.linalg.norm(np.subtract(cands[0]["A"]["position_world"],
                                                           other["A"]["position_world"])))
        return dict(res, candidates=[dict(cands[0], A=other["A"])])

    monkeypatch.setattr(est_mod, "estimate", wrong_pair)
    cfg = load_trials_config(small_config)
    cfg.methods, cfg.retries, cfg.second_look = ["fc"], 0, False
    (row,), _ = run.run_job(cfg, run.Source(), run.Job("rod_A", 0, 0, False))
    assert seen["a_gap_m"] > 0.02  # the two holes are centimetres apart
    assert not row["success"] and row["grasped_part"] == seen["pair"][0]
    assert row["reason"] in ("missed_shaft", "wrong_hole") and float(row["a_est_mm"]) > 20.0, row
    assert report.stage(row) == "estimation"
