"""Worker processes that do not outlive the run that started them."""

from __future__ import annotations

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """Called first in a pool worker: the kernel kills this process when its parent dies
    (Linux ``prctl(PR_SET_PDEATHSIG)``), so a killed ``funcbin`` run takes its workers
    with it instead of leaving them to finish their jobs for minutes. Elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            return
    if os.getppid() != parent_pid:  # the parent died before the call above took effect
        os._exit(1)
