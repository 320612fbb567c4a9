"""Trial tables counted as the paper counts: first attempt, Wilson intervals, stages."""

import csv
import io

import pytest

from funcbin.assembly import report

# a small trials.csv as a run writes it (only the columns the counts read)
CSV = """rod,trial,method,success,reason,attempts,a_est_mm
rod_A,0,fc_or,1,,1,0.4
rod_A,1,fc_or,1,,2,0.6
rod_A,2,fc_or,0,tangled_lift,3,0.5
rod_A,3,fc_or,0,no_estimate,1,
rod_B,0,fc_or,1,,1,1.0
rod_B,1,fc_or,0,missed_shaft,1,7.5
rod_A,0,baseline,0,gripper_shaft_collision,1,0.3
rod_A,1,baseline,1,,1,0.2
rod_A,2,baseline,0,missed_shaft,1,1.2
rod_A,3,baseline,1,,3,0.9
rod_B,0,baseline,0,wrong_hole,1,40.0
rod_B,1,baseline,0,slip_or_drop,2,0.1
"""


@pytest.fixture
def rows():
    return list(csv.DictReader(io.StringIO(CSV)))


def test_wilson_interval_matches_the_textbook_value():
    lo, hi = report.wilson(8, 10)  # Wilson (1927) score interval, z = 1.96: 0.490 - 0.943
    assert abs(lo - 0.4902) < 5e-4 and abs(hi - 0.9433) < 5e-4
    assert report.wilson(0, 20)[0] == 0.0 and report.wilson(20, 20)[1] == 1.0
    assert report.wilson(0, 0) == (0.0, 1.0)


def test_first_attempt_and_with_retries_counts_match_hand_counts(rows):
    rods, methods = ["rod_A", "rod_B"], ["fc_or", "baseline"]
    first = report.rates(rows, rods, methods, first=True)
    anyhow = report.rates(rows, rods, methods)
    # fc_or rod_A: successes at attempts 1 and 2 -> 1 first, 2 in all, of 4
    assert first["fc_or"] == {"rod_A": (1, 4), "rod_B": (1, 2)}
    assert anyhow["fc_or"] == {"rod_A": (2, 4), "rod_B": (1, 2)}
    # baseline rod_A: a success at attempt 3 counts only with retries
    assert first["baseline"] == {"rod_A": (1, 4), "rod_B": (0, 2)}
    assert anyhow["baseline"] == {"rod_A": (2, 4), "rod_B": (0, 2)}
    assert report.mean_rate(rows, rods, "fc_or", first=True) == pytest.approx((0.25 + 0.5) / 2)
    t1 = report.table1(rows, rods, methods)
    assert "25.0 % [5–70] (1/4)" in t1 and "50.0 % [15–85] (2/4)" in t1 and "81.5 %" in t1


def test_a_part_the_paper_did_not_try_gets_no_paper_figures(rows):
    plate = [dict(r, rod="plate_A") for r in rows if r["rod"] == "rod_A"]
    text = report.markdown(plate, ["plate_A"], ["fc_or", "baseline", "fc"], "# plate")
    assert "(plate A)" in text and "connecting rods" not in text
    assert "paper" not in report.table1(plate, ["plate_A"], ["fc_or", "baseline"])
    assert "| paper |" not in report.table2(plate, ["plate_A"], ["fc_or", "fc"])
    assert "| paper |" in report.table2(rows, ["rod_A", "rod_B"], ["fc_or", "fc"])


def test_failures_are_put_to_their_stage(rows):
    got = [(r["reason"], report.stage(r)) for r in rows if not int(r["success"])]
    assert got == [("tangled_lift", "robot"), ("no_estimate", "perception"), ("missed_shaft", "estimation"),
                   ("gripper_shaft_collision", "estimation"), ("missed_shaft", "robot"),
                   ("wrong_hole", "estimation"), ("slip_or_drop", "robot")]
    table = report.failures(rows, ["fc_or", "baseline"])
    # fc_or: perception 1, estimation 1, robot 1; baseline: 0, 2, 2
    assert table.splitlines()[2].endswith("| 1 | 1 | 1 |") and table.splitlines()[3].endswith("| 0 | 2 | 2 |")


def test_rate_plot_is_written(rows, tmp_path):
    assert report.rate_plot(rows, ["rod_A", "rod_B"], ["fc_or", "baseline"], tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 5_000
