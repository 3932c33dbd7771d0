"""A clean stop on SIGTERM or SIGINT for the long jobs (training, evaluations).

A session ends or someone stops a job by hand: finishing the unit of work in flight
(a training epoch, the evaluation chunks already running) and saving beats losing it.
A second signal stops at once.

A session's end signals the whole process group, the job's worker processes with it. The
stop is the parent's to run (it needs its workers to finish the work in flight), so a
worker is started inside ``stop_signals_blocked`` and calls ``leave_stop_to_parent`` first
thing: a worker that died of the signal broke the job instead (an evaluation's process pool,
a training run's env workers: both measured, ``tests/test_twins.py``,
``tests/test_train_smoke.py``). A local Ray instance's processes start blocked and stay so
(``trainer.backends.init_ray``): Ray stops them at ``ray.shutdown``.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType, TracebackType

log = logging.getLogger(__name__)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_signals_blocked() -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread while inside: a process started here
    inherits the mask through fork and exec, so a stop signal that reaches it before it
    can ignore one waits, pending, instead of killing it. One sent to this process
    meanwhile is handled on the way out."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def leave_stop_to_parent() -> None:
    """In a worker started inside ``stop_signals_blocked``: ignore SIGINT and SIGTERM, then
    unblock them (one pending is dropped). Its parent stops it: by closing its pipe or
    queue, or, if it does not answer, with SIGKILL."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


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
            for sig in STOP_SIGNALS:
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
