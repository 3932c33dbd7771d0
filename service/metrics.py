"""The service's Prometheus series, on prometheus-client.

One ``Metrics`` per app (``create_app``), in one of two modes fixed per process:

- **plain** (``WORKERS=1``): the series live in this object's own registry, so every
  ``create_app`` in a test starts from zero; process, platform and GC metrics are
  added as the library's default registry would.
- **multiprocess** (``WORKERS > 1``; ``python -m service`` exports
  ``PROMETHEUS_MULTIPROC_DIR``, see ``service.metrics_dir``): every worker writes its
  values to mmap files in that directory, and a scrape, whichever worker accepts it,
  merges all files. Without this, each worker kept its own counts behind one port and a
  counter jumped, even backwards, between scrapes. Counters and histograms keep a dead
  worker's counts (they never go down); gauges are ``live*`` modes, whose files
  ``mark_process_dead`` removes: a worker does it for itself at shutdown, and a scrape
  does it for any worker that died without one (uvicorn replaces such a worker).
  Process metrics come for every live worker, labelled ``pid``: one worker answers the
  scrape, so it reads the others' ``/proc`` entries.

Every label comes from a fixed set: methods from ``HTTP_METHODS`` or ``other``,
routes from the app's templates or ``unmatched`` (``RequestMetrics`` resolves them),
policies from the loaded models, modes and axes from the API's literals. No request,
however odd, adds a series. The series are listed in ``service/README.md``.
"""

from __future__ import annotations

import contextlib
import glob
import logging
import os
import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from prometheus_client import (
    GC_COLLECTOR,
    PLATFORM_COLLECTOR,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
    values,
)
from prometheus_client.metrics_core import Metric
from prometheus_client.multiprocess import MultiProcessCollector, mark_process_dead
from prometheus_client.registry import Collector
from starlette.routing import compile_path

from service.metrics_dir import MULTIPROC_ENV
from trainer.chain.request import MODES
from trainer.rotation.quaternion import SUCCESS_THRESHOLD

log = logging.getLogger("service.metrics")

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE",
                          "CONNECT"})
"""RFC 9110's methods (and PATCH): the only method labels besides ``other``."""
OTHER = "other"
UNMATCHED = "unmatched"
"""The route label of a path that is no route template."""
CHAINED = "chained"
AXES = ("x", "y", "z")

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
ANGLE_ERROR_BUCKETS = (0.025, 0.05, SUCCESS_THRESHOLD, 0.25, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
"""Radians, 0 to pi; one bound is the success threshold, so ``le="0.1"`` counts the successes."""


def route_templates(routes: Iterable[Any], prefix: str = "") -> set[str]:
    """Every path template of an app's routes, through included routers and mounts.

    FastAPI >= 0.16x keeps an included router as one entry whose own routes sit on
    ``original_router``; a Starlette ``Mount`` has ``routes``. Read defensively: a
    template missed here only makes requests refused before routing count as unmatched.
    """
    out: set[str] = set()
    for route in routes:
        path = getattr(route, "path", None)
        if isinstance(path, str):
            out.add(prefix + path)
        inner = getattr(route, "original_router", None)
        if inner is not None:
            include_prefix = getattr(getattr(route, "include_context", None), "prefix", "") or ""
            out |= route_templates(getattr(inner, "routes", ()), prefix + include_prefix)
        elif isinstance(path, str) and getattr(route, "routes", None):
            out |= route_templates(route.routes, prefix + path)
    return out


class RouteLabels:
    """Raw path -> route template or ``unmatched``, for requests answered before routing.

    A matched request's template comes from ``scope["route"]``; a request refused by the
    middleware (401, 413, 415, 408) never reached the router, so its path is matched
    here against the templates (``/ui/{name}`` included).
    """

    def __init__(self, templates: Iterable[str]) -> None:
        self.exact = frozenset(t for t in templates if "{" not in t)
        self.patterns = [(t, compile_path(t)[0]) for t in sorted(set(templates) - self.exact)]

    def __call__(self, path: str) -> str:
        if path in self.exact:
            return path
        for template, regex in self.patterns:
            if regex.match(path):
                return template
        return UNMATCHED


def _pid_alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not: its worker is gone, only not yet reaped)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            state = stat.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except FileNotFoundError:
        return False
    except (OSError, IndexError):  # no /proc here: ask the kernel
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True


_LIVE_FILE = re.compile(r"gauge_live[a-z]+_(\d+)\.db$")


def _constant(pid: int) -> Callable[[], int]:
    """``ProcessCollector``'s pid argument for one fixed process."""
    return lambda: pid


class _LiveWorkers(Collector):
    """``process_*`` for every live worker, labelled ``pid``, after dropping dead workers.

    A worker is known by its ``live*`` gauge files (``Metrics`` creates them at
    import); one whose process is gone gets ``mark_process_dead``, so its in-flight
    and pool gauges stop counting while its counters stay.
    """

    def __init__(self, path: str) -> None:
        self.path = path

    def describe(self) -> list[Metric]:
        return []  # nothing to check at registration; names never clash with the series

    def live_pids(self) -> list[int]:
        pids = set()
        for f in glob.glob(os.path.join(self.path, "gauge_live*_*.db")):
            m = _LIVE_FILE.search(os.path.basename(f))
            if m:
                pids.add(int(m.group(1)))
        alive = []
        for pid in sorted(pids):
            if _pid_alive(pid):
                alive.append(pid)
            else:
                # Another worker's scrape may be removing the same files right now.
                with contextlib.suppress(FileNotFoundError):
                    mark_process_dead(pid, self.path)
                    log.info("metrics: worker %d is gone; dropped its live gauges", pid)
        return alive

    def collect(self) -> Iterable[Metric]:
        families: dict[str, Metric] = {}
        for pid in self.live_pids():
            for family in ProcessCollector(pid=_constant(pid), registry=None).collect():
                out = families.setdefault(
                    family.name, Metric(family.name, family.documentation, family.type))
                for s in family.samples:
                    out.add_sample(s.name, {**s.labels, "pid": str(pid)}, s.value)
        return list(families.values())


class _WithoutCreated(Collector):
    """A collector's series without the ``*_created`` samples the library adds in plain mode.

    The multiprocess mode has none, nor had the exposition before this library, so the
    text does not change with ``WORKERS``; the library's own ``disable_created_metrics``
    would do it for every registry in the process.
    """

    def __init__(self, inner: Collector) -> None:
        self.inner = inner

    def describe(self) -> list[Metric]:
        return []

    def collect(self) -> Iterable[Metric]:
        for family in self.inner.collect():
            family.samples = [s for s in family.samples if not s.name.endswith("_created")]
            yield family


class Metrics:
    """The service's series; safe across threads (the library locks each value)."""

    def __init__(self) -> None:
        self.multiprocess_path = os.environ.get(MULTIPROC_ENV) or None
        # The library fixes its mode at import (values.ValueClass); a mismatch would mean
        # files without a merge, or a merge of nothing. Checked only where it can be told.
        plain_class = getattr(values, "MutexValue", None)
        library_multiprocess = plain_class is not None and values.ValueClass is not plain_class
        if plain_class is not None and bool(self.multiprocess_path) != library_multiprocess:
            raise RuntimeError(
                f"{MULTIPROC_ENV} was {'set' if self.multiprocess_path else 'unset'} after "
                "prometheus_client was imported; set it before the process starts "
                "(`python -m service` does)")
        r = self._registry = CollectorRegistry()
        self.requests = Counter("service_requests_total", "HTTP requests by method, route and "
                                "status.", ("method", "route", "status"), registry=r)
        self.latency = Histogram("service_request_duration_seconds", "HTTP request latency by "
                                 "route, to the response's last byte.", ("route",),
                                 buckets=LATENCY_BUCKETS, registry=r)
        self.episodes = Counter("service_episodes_total", "Episodes run, by policy and mode.",
                                ("policy", "mode"), registry=r)
        self.successes = Counter("service_episode_successes_total", "Episodes that succeeded, "
                                 "by policy and mode.", ("policy", "mode"), registry=r)
        self.angle_error = Histogram("service_episode_angle_error_radians", "Final "
                                     "sign-invariant angle to the target (rad), by policy and "
                                     "mode.", ("policy", "mode"), buckets=ANGLE_ERROR_BUCKETS,
                                     registry=r)
        self.stages = Counter("service_stages_total", "Chained stages run, by the primitive's "
                              "axis (converge's re-plans included).", ("axis",), registry=r)
        self.stage_successes = Counter("service_stage_successes_total", "Chained stages that "
                                       "reached their own goal, by axis.", ("axis",), registry=r)
        self.rejected = Counter("service_rejected_total", "Jobs refused with 503 (a queue or the "
                                "video slots full).",
                                registry=r)
        self.deadline_exceeded = Counter("service_deadline_exceeded_total",
                                         "Jobs cut off at the deadline.", registry=r)
        self.in_flight = Gauge("service_in_flight_requests", "HTTP requests being handled.",
                               registry=r, multiprocess_mode="livesum")
        self.pool_jobs = Gauge("service_pool_jobs", "Jobs running or queued in the work pools.",
                               registry=r, multiprocess_mode="livesum")
        # Every worker loads the same models: the most, not the sum, is the service's count.
        self._models_loaded = Gauge("service_models_loaded", "Models that passed their checks.",
                                    registry=r, multiprocess_mode="livemax")
        self._models_refused = Gauge("service_models_refused", "Model directories refused at "
                                     "start-up.", registry=r, multiprocess_mode="livemax")
        self._scalars: dict[str, Counter | Gauge] = {
            "rejected": self.rejected, "deadline_exceeded": self.deadline_exceeded,
            "in_flight_requests": self.in_flight, "jobs_in_pool": self.pool_jobs}
        self._policies: frozenset[str] = frozenset({CHAINED})
        self._live: _LiveWorkers | None = None
        self._exposed = CollectorRegistry()
        if self.multiprocess_path:
            self._live = _LiveWorkers(self.multiprocess_path)
            self._exposed.register(self._live)
            MultiProcessCollector(self._exposed, path=self.multiprocess_path)
            self._exposed.register(PLATFORM_COLLECTOR)
        else:
            self._exposed.register(_WithoutCreated(self._registry))
            ProcessCollector(registry=self._exposed)
            self._exposed.register(PLATFORM_COLLECTOR)
            self._exposed.register(GC_COLLECTOR)
        self._initialise(self._policies, AXES)

    # ----------------------------------------------------------------- recording
    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        """One answered request; ``route`` must already be a template or ``unmatched``."""
        label = method if method in HTTP_METHODS else OTHER
        self.requests.labels(label, route, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def observe_episode(self, policy: str, mode: str,
                        record: Mapping[str, Any] | bool) -> None:
        """A finished episode: counts, final angle error, and each chained stage by axis.

        ``policy`` is the request's; an end-to-end one is labelled by the model that ran
        (``record["models"]``), so an alias (a task name) does not make a second series.
        A bare bool (success only) is still taken, for callers that have no record.
        """
        if isinstance(record, bool):
            record = {"success": record}
        if policy != CHAINED:
            used = list(record.get("models") or ())
            policy = used[0] if len(used) == 1 else policy
        p = policy if policy in self._policies else OTHER
        m = mode if mode in MODES else OTHER
        success = bool(record.get("success"))
        self.episodes.labels(p, m).inc()
        self.successes.labels(p, m).inc(int(success))
        if record.get("angle_error") is not None:
            self.angle_error.labels(p, m).observe(float(record["angle_error"]))
        for stage in record.get("stages") or ():
            axis = stage.get("axis")
            if axis is None:  # an end-to-end model's one stage: the episode itself
                continue
            a = axis if axis in AXES else OTHER
            self.stages.labels(a).inc()
            self.stage_successes.labels(a).inc(int(bool(stage.get("success"))))

    def add(self, name: str, delta: int) -> None:
        """Move a plain counter or gauge: ``add('rejected', 1)``, ``add('jobs_in_pool', -1)``."""
        self._scalars[name].inc(delta)

    def set_models(self, loaded: Mapping[str, Any], refused: Mapping[str, Any]) -> None:
        """What start-up loaded: the model gauges, and the policy labels episodes may use.

        The zero series of every policy x mode and axis are created here, so a
        dashboard's rate() has a series from the first scrape on.
        """
        self._models_loaded.set(len(loaded))
        self._models_refused.set(len(refused))
        self._policies = frozenset({CHAINED, *loaded})
        end_to_end = {n for n, p in loaded.items() if getattr(p, "axis", None) is None}
        axes = {str(a) for p in loaded.values() if (a := getattr(p, "axis", None)) in AXES}
        self._initialise({CHAINED, *end_to_end}, sorted(axes))

    def _initialise(self, policies: Iterable[str], axes: Iterable[str]) -> None:
        for p in sorted(policies):
            for m in MODES:
                self.episodes.labels(p, m)
                self.successes.labels(p, m)
                self.angle_error.labels(p, m)
        for a in axes:
            self.stages.labels(a)
            self.stage_successes.labels(a)

    # ----------------------------------------------------------------- exposition
    def render(self) -> str:
        """The exposition text (format 0.0.4): this process's series, or every worker's."""
        return generate_latest(self._exposed).decode()

    def close(self) -> None:
        """At shutdown: a worker's live gauges stop counting (its counters stay)."""
        if self.multiprocess_path:
            mark_process_dead(os.getpid(), self.multiprocess_path)

    @property
    def multiprocess(self) -> bool:
        return self.multiprocess_path is not None


__all__ = ["CONTENT_TYPE", "HTTP_METHODS", "OTHER", "UNMATCHED", "Metrics", "RouteLabels",
           "route_templates"]

