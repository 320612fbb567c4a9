"""`funcbin trials` without --resume never wipes finished piles or another command's folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from treeutil import tree_hash

from funcbin.cli import main

TWO_PILES = """\
seed: 3
trials_per_rod: 2
rods: [rod_A]
methods: [fc]
snapshots: 1
workers: 1
retries: 0
second_look: false
cache_dir: {cache}
pile: {{parts_min: 3, parts_max: 3}}
camera: {{width: 160, height: 120, fx_px: 145.0, height_m: 0.75}}
"""


def _trials(cfg: Path, out: Path, *extra: str) -> int:
    return main(["trials", "--config", str(cfg), "--oracle", "--out", str(out), *extra])


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.fixture
def cfg(tmp_path_factory):
    d = tmp_path_factory.mktemp("refuse")
    p = d / "c.yaml"
    p.write_text(TWO_PILES.format(cache=d / "hulls"))
    return p


def test_a_rerun_without_resume_is_refused_untouched_and_resume_continues(cfg, tmp_path, capsys,
                                                                          monkeypatch):
    from funcbin.assembly import run

    out = tmp_path / "o"
    real = run.run_job
    calls = []

    def stopped_at_the_second(c, source, job):
        calls.append(job.trial)
        if job.trial == 1:
            raise KeyboardInterrupt  # the user stopped the run while this pile ran
        return real(c, source, job)

    monkeypatch.setattr(run, "run_job", stopped_at_the_second)
    assert _trials(cfg, out) == 130
    capsys.readouterr()
    jobs = out / "progress" / "jobs.jsonl"
    assert len(jobs.read_text().splitlines()) == 2  # the signature and the finished pile
    before = tree_hash(out)

    monkeypatch.setattr(run, "run_job", lambda *a: pytest.fail("a trial ran"))
    assert _trials(cfg, out) == 2
    err = _one_line(capsys)
    assert str(out) in err and "1 finished pile" in err
    assert "--resume to continue, or another --out" in err
    assert tree_hash(out) == before
    # another config into the same folder: refused too, and --resume would not help
    assert _trials(cfg, out, "--seed", "4") == 2
    err = _one_line(capsys)
    assert str(out) in err and "another config" in err and "--resume" not in err
    assert tree_hash(out) == before

    calls.clear()
    monkeypatch.setattr(run, "run_job", lambda c, s, j: calls.append(j.trial) or real(c, s, j))
    assert _trials(cfg, out, "--resume") == 0
    capsys.readouterr()
    assert calls == [1]  # the finished pile is not run again
    assert len(jobs.read_text().splitlines()) == 3
    assert (out / "trials.csv").read_text().count("rod_A") == 2
    # the whole run finished: a rerun without --resume still may not overwrite it
    done = tree_hash(out)
    assert _trials(cfg, out) == 2
    assert "2 finished piles" in _one_line(capsys)
    assert tree_hash(out) == done


def test_a_folder_of_another_command_is_refused_before_any_trial(cfg, tmp_path, capsys,
                                                                monkeypatch):
    from funcbin.assembly import run

    monkeypatch.setattr(run, "run_job", lambda *a: pytest.fail("a trial ran"))
    out = tmp_path / "dataset"
    out.mkdir()
    (out / "config.json").write_text('{"a dataset": true}\n')  # what trials would write over
    before = tree_hash(out)
    assert _trials(cfg, out) == 2
    err = _one_line(capsys)
    assert str(out) in err and "no trials run" in err and "another --out" in err
    assert tree_hash(out) == before


def _progress(out: Path, lines: list[str], resume: bool = False):
    from funcbin.assembly.progress import Progress

    (out / "progress").mkdir(parents=True)
    (out / "progress" / "jobs.jsonl").write_text("".join(x + "\n" for x in lines))
    return Progress(out, {"config": 1}, resume=resume)


HEAD = json.dumps({"signature": {"config": 1}})
PILE = json.dumps({"rod": "rod_A", "trial": 0, "rows": [{"success": 1}]})


@pytest.mark.parametrize("lines", [[HEAD], [HEAD, PILE[:20]], ["not json", PILE]],
                         ids=["no pile finished", "only a cut line", "unreadable first line"])
def test_a_progress_file_with_nothing_to_lose_starts_afresh(tmp_path, lines):
    """A run killed before its first pile finished (or a file --resume cannot read) is rerun
    without --resume: nothing refused, the old progress files cleared."""
    p = _progress(tmp_path, lines)
    (tmp_path / "progress" / "rod_A-1.npz").write_bytes(b"stale")  # a killed run's picture
    assert p.load([]) == {}
    assert not any((tmp_path / "progress").iterdir())


def test_resume_drops_a_cut_last_line_so_the_next_pile_has_a_line_of_its_own(tmp_path):
    from funcbin.assembly.run import Job

    p = _progress(tmp_path, [HEAD, PILE], resume=True)
    with p.file.open("a") as f:
        f.write('{"rod": "rod_A", "tri')  # killed in the middle of the second pile's line
    first, second = Job("rod_A", 0, 0, False), Job("rod_A", 0, 1, False)
    assert list(p.load([first, second])) == [first]
    p.start()
    assert p.file.read_text().splitlines() == [HEAD, PILE]
    p.add(second, [{"success": 0}], {})
    assert list(p.load([first, second])) == [first, second]
