"""funcbin.bars: a progress bar in a log is lines, on a terminal a tqdm bar."""

from __future__ import annotations

import io

from funcbin import bars


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_the_bar_writes_whole_lines_and_its_last_state(monkeypatch):
    monkeypatch.setattr(bars, "LOG_INTERVAL_S", 0.0)  # every update a line
    log = io.StringIO()
    for _ in bars.progress_bar(range(5), desc="dataset", unit="scene", file=log, leave=False):
        pass
    text = log.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert len(lines) >= 2 and all(line.startswith("dataset") for line in lines)
    assert "5/5" in lines[-1]  # where the loop ended stays in the log, leave=False or not


def test_off_a_terminal_updates_are_at_most_one_an_interval():
    log = io.StringIO()
    for _ in bars.progress_bar(range(10000), desc="x", file=log):
        pass
    assert len(log.getvalue().splitlines()) <= 3  # the first, perhaps one more, the last


def test_on_a_terminal_it_is_tqdms_bar():
    tty = _Tty()
    for _ in bars.progress_bar(range(3), desc="x", file=tty):
        pass
    assert "\r" in tty.getvalue()


def test_a_postfix_set_each_step_as_the_loops_do_stays_within_the_interval():
    # datagen's and train's loops set a rate each step; refresh=False leaves it to the interval
    log = io.StringIO()
    bar = bars.progress_bar(total=500, desc="dataset", file=log)
    for i in range(500):
        bar.set_postfix_str(f"{i} frames/s", refresh=False)
        bar.update()
    bar.close()
    assert len(log.getvalue().splitlines()) <= 3 and "frames/s" in log.getvalue()
