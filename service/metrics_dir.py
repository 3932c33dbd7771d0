"""The directory that uvicorn's workers share their metrics through (WORKERS > 1).

prometheus-client picks its mode once, when it is first imported: with
``PROMETHEUS_MULTIPROC_DIR`` set, every metric value lives in an mmap file there
(one per process and kind), and a scrape merges them all. So ``python -m service``
must set (or, with one worker, remove) the variable *before* anything imports the
library; this module therefore imports nothing of it, and ``service.metrics``
refuses to start when the variable and the library's mode disagree.

The directory must be empty when the workers start: files left by an earlier
start would be merged in, and the service's counters would resume from the old
run's values (the library documents wiping it between runs).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
"""The library's variable; worker processes inherit it from ``python -m service``."""

log = logging.getLogger("service.metrics")


@contextlib.contextmanager
def multiprocess_dir(workers: int, configured: Path | None = None) -> Iterator[Path | None]:
    """Export this start's metrics directory while the block (uvicorn) runs; None for 1 worker.

    - ``workers == 1``: no directory, and ``PROMETHEUS_MULTIPROC_DIR`` is removed, so
      the single process keeps a plain in-memory registry (no files, no merging).
    - ``configured`` (``METRICS_DIR``, else an operator's ``PROMETHEUS_MULTIPROC_DIR``):
      created if missing and its ``*.db`` files deleted; other files and the directory
      itself are left alone (it may be a mounted tmpfs).
    - otherwise: a fresh temporary directory, deleted when the block ends.

    The variable's previous value is restored on exit.
    """
    previous = os.environ.pop(MULTIPROC_ENV, None)
    created: Path | None = None
    try:
        if workers <= 1:
            yield None
            return
        configured = configured or (Path(previous) if previous else None)
        if configured is not None:
            path = configured
            path.mkdir(parents=True, exist_ok=True)
            stale = sorted(path.glob("*.db"))
            for f in stale:
                f.unlink()
            if stale:
                log.info("metrics: removed %d file(s) of an earlier start from %s",
                         len(stale), path)
        else:
            path = created = Path(tempfile.mkdtemp(prefix="service-metrics-"))
        os.environ[MULTIPROC_ENV] = str(path)
        yield path
    finally:
        os.environ.pop(MULTIPROC_ENV, None)
        if previous is not None:
            os.environ[MULTIPROC_ENV] = previous
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
