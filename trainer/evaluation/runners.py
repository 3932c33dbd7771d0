"""Episode runners: where an evaluation's episodes run (this process, worker processes, Ray).

A runner is any callable ``list[EpisodeRequest] -> list[dict]`` (``EpisodeRecord.to_dict()``
per request, in order). The evaluation core (``trainer.evaluation.paper_tables``) only ever calls a
runner from several threads at once, so the same core drives:

- ``InProcessRunner``: an ``Executor`` here (one worker);
- ``ProcessRunner``: a ``ProcessPoolExecutor`` whose workers each load the models once;
- ``RayRunner``: Ray actors, each loading the models once from the manifest-checked
  files, on a local Ray instance or an existing cluster (``address``; through
  ``trainer.backends.connect_ray``, which training's Ray backend shares);
- an HTTP runner on the service side, which ``trainer`` never imports.

Every worker runs torch with one thread and ``Executor.run_batch``; since
``Policy.act`` pads to fixed blocks, a record does not depend on which worker ran it
or with which neighbours, so results are identical whatever the backend and number
of workers (``tests/test_ray_backend.py``, ``tests/test_paper_tables.py``).

Which models a runner loads is its ``models`` argument (``ModelSet``): a directory of
model directories (every one that holds a manifest), or the chosen ones as data, name ->
model directory (``paper-tables --only``, a budget curve's point), so choosing a subset
makes no directory of links.

Ray is optional (``pip install .[ray]``) and imported only when a Ray runner is made.
Models reach Ray actors as file bytes through the object store, not as paths, so a
remote cluster needs no copy of ``models/``; ``Policy.load`` then checks each file's
sha256 and shapes against its manifest on the worker, as it does here.
"""

from __future__ import annotations

import logging
import queue
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from trainer.backends import check_backend, connect_ray
from trainer.evaluation.lineage import manifest_lineage
from trainer.policy import MANIFEST, read_manifest
from trainer.stopping import leave_stop_to_parent, stop_signals_blocked

log = logging.getLogger(__name__)

Runner = Callable[[list[Any]], list[dict[str, Any]]]

ModelSet = str | Path | Mapping[str, str | Path]
"""The models a runner loads: a directory of model directories, or name -> model directory."""


class Stopped(Exception):
    """``run_requests`` was asked to stop: the chunks in flight finished and reached
    ``on_chunk``; the rest never ran."""

    def __init__(self, finished: int, total: int) -> None:
        super().__init__(f"stopped after {finished} of {total} episodes")
        self.finished, self.total = finished, total


PROGRESS_LOG_S = 300.0
"""Without a progress bar (``--no-progress``, a log file), a progress line this often."""


def run_requests(requests: Sequence[Any], runner: Runner, parallel: int = 1, chunk: int = 16,
                 progress: bool = True, desc: str = "episodes",
                 on_chunk: Callable[[int, list[dict[str, Any]]], None] | None = None,
                 stop: Callable[[], bool] | None = None) -> list[dict[str, Any]]:
    """Every request through ``runner``, ``parallel`` chunks at a time; records in order.

    A runner answers one call at a time per worker, so ``parallel`` (the runner's
    worker count) calls in flight keep every worker busy. ``on_chunk(start, records)``
    hears of each chunk as it finishes (``start``: its first request's index), from
    this thread, so an evaluation can keep what is done before the rest is.

    Once ``stop()`` is true (``trainer.stopping.StopRequest``: a SIGTERM), no chunk
    starts; those running finish and reach ``on_chunk``, then ``Stopped`` is raised, so
    a stopped evaluation loses no episode it ran.
    """
    from tqdm import tqdm

    if requests and stop is not None and stop():
        raise Stopped(0, len(requests))
    starts = range(0, len(requests), chunk)
    out: list[list[dict[str, Any]]] = [[] for _ in starts]
    bar = tqdm(total=len(requests), unit="ep", disable=not progress, desc=desc)
    finished, stopping = 0, False
    t0 = last_log = time.monotonic()
    with ThreadPoolExecutor(max(1, parallel)) as pool:
        futures = {pool.submit(runner, list(requests[i:i + chunk])): k
                   for k, i in enumerate(starts)}
        try:
            for future in as_completed(futures):
                if future.cancelled():
                    continue
                k = futures[future]
                records = future.result()
                expected = len(requests[k * chunk:(k + 1) * chunk])
                if len(records) != expected:
                    raise RuntimeError(f"runner returned {len(records)} records "
                                       f"for {expected} requests")
                out[k] = records
                if on_chunk is not None:
                    on_chunk(k * chunk, records)
                bar.update(expected)
                finished += expected
                now = time.monotonic()
                if not progress and now - last_log >= PROGRESS_LOG_S:
                    last_log = now
                    rate = finished / (now - t0)
                    log.info("%s: %d of %d episodes (%.1f%%), %.2f episodes/s, about %.0f min "
                             "left", desc, finished, len(requests),
                             100.0 * finished / len(requests), rate,
                             (len(requests) - finished) / rate / 60.0)
                if not stopping and stop is not None and stop():
                    stopping = True
                    for f in futures:
                        f.cancel()  # the running ones still finish and are kept
        finally:
            for f in futures:
                f.cancel()
            bar.close()
    if stopping and finished < len(requests):
        raise Stopped(finished, len(requests))
    return [r for part in out for r in part]


def model_dirs(models: ModelSet) -> dict[str, Path]:
    """name -> model directory, sorted by name: every sub-directory of a directory that
    holds a manifest, or a mapping's own entries (each must hold one)."""
    if isinstance(models, Mapping):
        chosen = {str(name): Path(d) for name, d in sorted(models.items())}
        missing = [f"{name} ({d})" for name, d in chosen.items() if not (d / MANIFEST).is_file()]
        if missing:
            raise FileNotFoundError(f"no {MANIFEST} for {', '.join(missing)}")
        return chosen
    root = Path(models)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no models directory")
    return {d.name: d for d in sorted(root.iterdir()) if (d / MANIFEST).is_file()}


def available_models(models: ModelSet) -> dict[str, dict[str, Any]]:
    """name -> {task, sha256, digest_key, untrained, env_steps, run_id, own_env_steps,
    parent} from the manifests only (no torch).

    ``digest_key`` is what an evaluation digest names the model by: its weights' sha256 and,
    when it has one, its stage table's digest, since the planner's choices read the table
    (a re-measured table re-runs the rows that may use the model); and, for a model of the
    set the models' sequence table measured, that table's digest
    (``trainer.chain.sequence_table``: it calibrates "auto"'s first plans).

    ``env_steps`` is what the model's whole lineage trained (``budget_env_steps``); the
    rest place it on its run, so ``lineage.spent_env_steps`` counts a shared ancestor once.
    """
    from trainer.chain.sequence_table import SEQUENCES_KEY, load_sequence_table
    from trainer.chain.stage_table import load_stage_table

    out = {}
    dirs = model_dirs(models)
    for name, d in dirs.items():
        m = read_manifest(d)
        table = load_stage_table(d, m["sha256"])
        out[name] = {"task": m["task"], "sha256": m["sha256"],
                     "digest_key": m["sha256"] if table is None
                     else f"{m['sha256']}+table:{table.digest}",
                     "untrained": bool(m.get("untrained", False)), **manifest_lineage(m)}
    sequences = load_sequence_table(dirs.values())
    measured = set() if sequences is None else set(sequences.models.values())
    if sequences is not None and measured <= {m["sha256"] for m in out.values()}:
        for m in out.values():
            if m["sha256"] in measured:
                m["digest_key"] += f"{SEQUENCES_KEY}{sequences.digest}"
    return out


def load_models(models: ModelSet) -> dict[str, Any]:
    """Every model of ``models`` through ``Policy.load`` (hash and shapes checked)."""
    from trainer.policy import Policy

    return {name: Policy.load(d) for name, d in model_dirs(models).items()}


def _single_thread_torch() -> None:
    """One torch thread per worker: two workers on two cores, no oversubscription."""
    import torch

    torch.set_num_threads(1)


class InProcessRunner:
    """Runs requests with an ``Executor`` in this process (the one-worker backend)."""

    def __init__(self, models: ModelSet) -> None:
        from trainer.chain.executor import Executor

        _single_thread_torch()
        self.executor = Executor(load_models(models))

    def __call__(self, requests: list[Any]) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self.executor.run_batch(requests)]


_WORKER_EXECUTOR: Any = None


def _init_worker(models: dict[str, str]) -> None:
    global _WORKER_EXECUTOR
    from trainer.chain.executor import Executor

    # a stop signal to the whole process group is the parent's to handle: it lets the
    # chunks in flight finish (``run_requests``), so the workers must not die of it
    leave_stop_to_parent()
    _single_thread_torch()
    _WORKER_EXECUTOR = Executor(load_models(models))


def _run_in_worker(requests: list[Any]) -> list[dict[str, Any]]:
    return [r.to_dict() for r in _WORKER_EXECUTOR.run_batch(requests)]


def _ready() -> None:
    """A no-op task: submitting one starts a worker while none is idle."""


class ProcessRunner:
    """``workers`` spawned processes, each loading the models once (its initializer).

    They are all started here, inside ``stopping.stop_signals_blocked``. Started lazily (the
    pool's default), a worker born while a session's SIGTERM went to the whole group died
    of it before its initializer could ignore it, the pool broke, and a stop that should
    have kept the chunks in flight exited 1 (a flaky CI run).
    """

    def __init__(self, models: ModelSet, workers: int) -> None:
        import multiprocessing as mp

        # the chosen directories, resolved here: a worker loads exactly these
        chosen = {name: str(d) for name, d in model_dirs(models).items()}
        self.pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                        initializer=_init_worker, initargs=(chosen,))
        with stop_signals_blocked():
            started = [self.pool.submit(_ready) for _ in range(workers)]
        self.pids = sorted(self.pool._processes)  # the pool has no public list of them
        try:
            for future in started:
                future.result()  # a worker that cannot load the models says so here
        except BaseException:
            self.close()
            raise

    def __call__(self, requests: list[Any]) -> list[dict[str, Any]]:
        return self.pool.submit(_run_in_worker, requests).result()

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)


def model_files(models: ModelSet) -> dict[str, dict[str, bytes]]:
    """name -> {file name: bytes} of each model's manifest and weights, to ship to workers."""
    out = {}
    for name, d in model_dirs(models).items():
        weights = read_manifest(d)["weights"]
        out[name] = {MANIFEST: (d / MANIFEST).read_bytes(), weights: (d / weights).read_bytes()}
    return out


class _RayWorker:
    """The body of a Ray actor: models from shipped bytes, then an ``Executor``."""

    def __init__(self, files: dict[str, dict[str, bytes]]) -> None:
        from trainer.chain.executor import Executor

        _single_thread_torch()
        self._dir = tempfile.TemporaryDirectory(prefix="davenport-models-")
        for name, parts in files.items():
            d = Path(self._dir.name) / name
            d.mkdir()
            for filename, data in parts.items():
                if Path(filename).name != filename:
                    raise ValueError(f"model {name}: bad file name {filename!r}")
                (d / filename).write_bytes(data)
        self.executor = Executor(load_models(self._dir.name))

    def run(self, requests: list[Any]) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self.executor.run_batch(requests)]


class RayRunner:
    """``workers`` Ray actors; each call takes an idle actor, so calls run side by side.

    Unless Ray is already initialised, ``address`` None starts a local instance
    (``num_cpus=2``, no dashboard) that ``close`` shuts down; an address joins that
    cluster and leaves it up. Each actor asks for one CPU.
    """

    def __init__(self, models: ModelSet, workers: int, address: str | None = None) -> None:
        self.ray, self.started = connect_ray(address, workers)
        ray = self.ray
        files = ray.put(model_files(models))
        actor = ray.remote(num_cpus=1)(_RayWorker)
        self.actors = [actor.remote(files) for _ in range(workers)]
        self.idle: queue.Queue = queue.Queue()
        for a in self.actors:
            self.idle.put(a)

    def __call__(self, requests: list[Any]) -> list[dict[str, Any]]:
        actor = self.idle.get()
        try:
            return self.ray.get(actor.run.remote(requests))
        finally:
            self.idle.put(actor)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        if self.started:
            self.ray.shutdown()


@contextmanager
def make_runner(backend: str, models: ModelSet, workers: int = 1,
                address: str | None = None) -> Iterator[tuple[Runner, int]]:
    """(runner, how many calls it can run at once), closed on exit; it loads ``models``
    (a directory of model directories, or name -> model directory)."""
    check_backend(backend, address)
    if workers < 1:
        raise ValueError(f"workers must be positive, got {workers}")
    runner: Any
    if backend == "ray":
        runner = RayRunner(models, workers, address)
    elif workers == 1:
        runner = InProcessRunner(models)
    else:
        runner = ProcessRunner(models, workers)
    try:
        yield runner, workers
    finally:
        close = getattr(runner, "close", None)
        if close is not None:
            close()
