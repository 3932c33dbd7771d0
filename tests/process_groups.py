"""The process group a session's end signals: the tests that mimic that end check that a
job leaves no process of its group behind (workers, a local Ray instance)."""

from __future__ import annotations

import contextlib
import os
import signal
import time


def group_empties(pgid: int, within: float = 30.0) -> bool:
    """Whether every process of group ``pgid`` is gone within ``within`` seconds."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.5)
    return False


def kill_group(pgid: int) -> None:
    """SIGKILL what is left of group ``pgid``: a failed test must not leave it running."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, signal.SIGKILL)
