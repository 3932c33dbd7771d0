"""A clean stop on SIGTERM or SIGINT for the long jobs (training, evaluations).

A session ends or someone stops a job by hand: finishing the unit of work in flight
(a training epoch, the evaluation chunks already running) and saving beats losing it.
A second signal stops at once.
"""

from __future__ import annotations

import logging
import signal
import threading
from types import FrameType, TracebackType

log = logging.getLogger(__name__)


class StopRequest:
    """``requested`` turns true on the first SIGTERM/SIGINT; the second raises
    KeyboardInterrupt. A context manager: the previous handlers come back on exit.

    Off the main thread (a job run from a test's or a server's thread) signals cannot be
    caught, so nothing is installed and ``requested`` stays false.
    """

    def __init__(self, doing: str = "finishing the work in flight, then saving") -> None:
        self.requested = False
        self.doing = doing
        self._old: dict[int, object] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("signal %d: %s (a second signal stops at once)", signum, self.doing)

    def __call__(self) -> bool:
        return self.requested

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)  # type: ignore[arg-type]
        self._old.clear()

    def __enter__(self) -> StopRequest:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.restore()


EXIT_STOPPED = 75
"""A job's exit status when a signal stopped it with its work kept (sysexits' EX_TEMPFAIL:
try again), so a script that chains jobs does not run the next one on a partial result."""
