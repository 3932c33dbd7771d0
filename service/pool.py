"""A bounded work pool that keeps simulation and inference off the event loop.

Threads, not processes: MuJoCo's ``mj_step`` and torch's kernels release the
GIL, and models are loaded once and shared read-only. Admission is counted on
the event loop: at most ``threads + queue_size`` jobs may be running or
waiting, and one more is refused at once with 503 + ``Retry-After`` rather
than piling up behind the others.

A thread cannot be killed, so the deadline is cooperative: a job's deadline
is kept thread-locally and ``check_deadline()`` (called by every policy call,
see ``service.worker``) raises once it has passed. The request is answered 504
at the deadline; its thread stops at its next step and only then frees its
slot, so admission never counts a still-running job as free. A request that is
cancelled (its client disconnected, ``service.middleware``) drops its job if it
is still queued, and a running one stops at its next step the same way.

The service runs two pools: one for episodes and videos (POOL_THREADS), and
one for ``/act`` (ACT_THREADS), whose calls take a millisecond and must not
wait behind a video that holds a thread for tens of seconds; videos are
further capped by a ``Gate`` (VIDEO_CONCURRENCY).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

from service.errors import ApiError
from service.metrics import Metrics

T = TypeVar("T")

_local = threading.local()


class DeadlineExceeded(Exception):
    """Raised inside a job whose request deadline has passed."""


class JobCancelled(DeadlineExceeded):
    """Raised inside a job whose request was cancelled (its client went away)."""


class _Job:
    """A queued or running job's deadline, and whether its request was cancelled."""

    __slots__ = ("cancelled", "deadline")

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline
        self.cancelled = False


def check_deadline() -> None:
    """Raise ``DeadlineExceeded`` if the current job is past its deadline, ``JobCancelled`` if
    its request was cancelled (no-op outside jobs)."""
    job: _Job | None = getattr(_local, "job", None)
    if job is not None:
        if job.cancelled:
            raise JobCancelled
        if time.monotonic() > job.deadline:
            raise DeadlineExceeded


def _call(job: _Job, fn: Callable[..., T], args: tuple[Any, ...]) -> T:
    _local.job = job
    try:
        check_deadline()  # it may have waited in the queue past its deadline
        return fn(*args)
    finally:
        _local.job = None


def _busy(metrics: Metrics, retry_after_s: int, what: str) -> ApiError:
    """The 503 for a full pool or gate, counted, with when to come back."""
    metrics.add("rejected", 1)
    return ApiError(503, "busy", f"{what}; retry after {retry_after_s} s",
                    headers={"Retry-After": str(retry_after_s)})


class Gate:
    """At most ``limit`` jobs of one kind in a pool at once (running or queued); more get 503.

    Videos hold a thread for tens of seconds and hundreds of MB each, so they
    get a cap of their own (VIDEO_CONCURRENCY) inside the episode pool. Counted
    on the event loop only, like the pool's admission.
    """

    def __init__(self, limit: int, what: str, retry_after_s: int, metrics: Metrics) -> None:
        self.limit = limit
        self.what = what
        self.retry_after_s = retry_after_s
        self.metrics = metrics
        self.held = 0

    def admit(self) -> None:
        """Raise the 503 if the gate is full; the pool counts the job in once it is queued."""
        if self.held >= self.limit:
            raise _busy(self.metrics, self.retry_after_s,
                        f"{self.held} {self.what} already running or queued "
                        f"(at most {self.limit})")


class WorkPool:
    """``await pool.run(fn, *args)``: run ``fn`` on a worker thread, bounded and with a deadline."""

    def __init__(self, threads: int, queue_size: int, deadline_s: float, retry_after_s: int,
                 metrics: Metrics) -> None:
        self.threads = threads
        self.queue_size = queue_size
        self.deadline_s = deadline_s
        self.retry_after_s = retry_after_s
        self.metrics = metrics
        self._executor = ThreadPoolExecutor(threads, thread_name_prefix="service-work")
        self._pending = 0

    @property
    def pending(self) -> int:
        """Jobs running or queued now."""
        return self._pending

    def _release(self) -> None:
        self._pending -= 1
        self.metrics.add("jobs_in_pool", -1)

    async def run(self, fn: Callable[..., T], *args: Any, gate: Gate | None = None) -> T:
        """``fn(*args)`` on a pool thread; ``gate`` bounds one kind of job (videos) further.

        A gate's place, like the pool's, is freed only when the job's thread is
        done, so a job cut off at its deadline still counts until it stops.
        """
        if gate is not None:
            gate.admit()
        if self._pending >= self.threads + self.queue_size:
            raise _busy(self.metrics, self.retry_after_s,
                        f"the service is busy ({self.threads} jobs running, "
                        f"{self.queue_size} queued)")
        loop = asyncio.get_running_loop()
        deadline = time.monotonic() + self.deadline_s
        self._pending += 1
        self.metrics.add("jobs_in_pool", 1)
        if gate is not None:
            gate.held += 1

        def release() -> None:
            self._release()
            if gate is not None:
                gate.held -= 1

        def done(_: Future[T]) -> None:
            # The loop may have closed during shutdown; then nothing is left to count.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(release)

        job = _Job(deadline)
        future = self._executor.submit(_call, job, fn, args)
        future.add_done_callback(done)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), timeout=self.deadline_s)
        except asyncio.CancelledError:
            # The request was cancelled: a queued job was just dropped with it (its future
            # cancelled, its slot freed by ``done``); a running one stops at its next step.
            job.cancelled = True
            raise
        except (TimeoutError, DeadlineExceeded):
            self.metrics.add("deadline_exceeded", 1)
            raise ApiError(
                504, "deadline_exceeded",
                f"the job ran past the request deadline ({self.deadline_s:g} s) and was cut off; "
                "ask for fewer steps or raise REQUEST_DEADLINE_S",
            ) from None

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
