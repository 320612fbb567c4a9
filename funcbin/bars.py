"""Progress bars that suit where they are written: tqdm on a terminal, lines in a log.

tqdm redraws its bar with ``\\r``; written into a file or a CI log that makes one line of
hundreds of kilobytes. When stderr is not a terminal, ``progress_bar`` writes one plain line
at most every ``LOG_INTERVAL_S`` seconds (and the last state when the bar closes), so the log
of a long run reads as a list of progress lines.
"""

from __future__ import annotations

import re
import sys

LOG_INTERVAL_S = 30.0
_ESCAPES = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class _Lines:
    """A file for tqdm that turns each redraw into one newline-terminated line."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, s: str) -> None:
        text = _ESCAPES.sub("", s).replace("\r", "").strip()
        if text:
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable=None, **kwargs):
    """``tqdm(iterable, **kwargs)``; off a terminal, periodic one-line updates instead."""
    from tqdm import tqdm

    stream = kwargs.pop("file", None) or sys.stderr
    if not getattr(stream, "isatty", lambda: False)():
        kwargs.update(file=_Lines(stream), mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S,
                      ascii=True, dynamic_ncols=False, ncols=100)
        kwargs["leave"] = True  # a log keeps its last line: where the loop ended
    else:
        kwargs["file"] = stream
    return tqdm(iterable, **kwargs)
