"""Prometheus text-format metrics, hand-rolled (no dependency for a dozen series).

Counts are per process: with ``WORKERS > 1`` each uvicorn worker exposes its
own, and Prometheus sums them by instance as usual.
"""

from __future__ import annotations

import threading
from collections import defaultdict

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)

Labels = tuple[tuple[str, str], ...]


def _fmt_labels(labels: Labels, extra: tuple[tuple[str, str], ...] = ()) -> str:
    items = labels + extra
    if not items:
        return ""
    esc = [(k, v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")) for k, v in items]
    return "{" + ",".join(f'{k}="{v}"' for k, v in esc) + "}"


class Metrics:
    """The service's counters, gauges and one latency histogram; safe across threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.requests: dict[Labels, int] = defaultdict(int)
        self.latency_counts: dict[Labels, list[int]] = {}
        self.latency_sum: dict[Labels, float] = defaultdict(float)
        self.episodes: dict[Labels, int] = defaultdict(int)
        self.successes: dict[Labels, int] = defaultdict(int)
        self.rejected = 0
        self.deadline_exceeded = 0
        self.in_flight_requests = 0
        self.jobs_in_pool = 0
        self.models_loaded = 0
        self.models_refused = 0

    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        key = (("method", method), ("route", route), ("status", str(status)))
        lat = (("route", route),)
        with self._lock:
            self.requests[key] += 1
            counts = self.latency_counts.setdefault(lat, [0] * (len(LATENCY_BUCKETS) + 1))
            for i, bound in enumerate(LATENCY_BUCKETS):
                if seconds <= bound:
                    counts[i] += 1
            counts[-1] += 1
            self.latency_sum[lat] += seconds

    def observe_episode(self, policy: str, mode: str, success: bool) -> None:
        key = (("policy", policy), ("mode", mode))
        with self._lock:
            self.episodes[key] += 1
            self.successes[key] += int(success)

    def add(self, name: str, delta: int) -> None:
        """Move a plain counter or gauge attribute, e.g. ``add('rejected', 1)``."""
        with self._lock:
            setattr(self, name, getattr(self, name) + delta)

    def render(self) -> str:
        """The exposition text (format 0.0.4)."""
        out: list[str] = []

        def family(name: str, kind: str, help_: str) -> None:
            out.append(f"# HELP {name} {help_}")
            out.append(f"# TYPE {name} {kind}")

        with self._lock:
            family("service_requests_total", "counter", "HTTP requests by route and status.")
            for labels, n in sorted(self.requests.items()):
                out.append(f"service_requests_total{_fmt_labels(labels)} {n}")
            family("service_request_duration_seconds", "histogram", "HTTP request latency.")
            for labels, counts in sorted(self.latency_counts.items()):
                for bound, n in zip(LATENCY_BUCKETS, counts, strict=False):
                    le = (("le", repr(bound)),)
                    out.append(f"service_request_duration_seconds_bucket"
                               f"{_fmt_labels(labels, le)} {n}")
                out.append(f"service_request_duration_seconds_bucket"
                           f"{_fmt_labels(labels, (('le', '+Inf'),))} {counts[-1]}")
                out.append(f"service_request_duration_seconds_sum{_fmt_labels(labels)} "
                           f"{self.latency_sum[labels]!r}")
                out.append(f"service_request_duration_seconds_count{_fmt_labels(labels)} "
                           f"{counts[-1]}")
            family("service_episodes_total", "counter", "Episodes run.")
            for labels, n in sorted(self.episodes.items()):
                out.append(f"service_episodes_total{_fmt_labels(labels)} {n}")
            family("service_episode_successes_total", "counter", "Episodes that succeeded.")
            for labels, n in sorted(self.successes.items()):
                out.append(f"service_episode_successes_total{_fmt_labels(labels)} {n}")
            scalars = (
                ("service_rejected_total", "counter", "Jobs refused with 503 (queue full).",
                 self.rejected),
                ("service_deadline_exceeded_total", "counter", "Jobs cut off at the deadline.",
                 self.deadline_exceeded),
                ("service_in_flight_requests", "gauge", "HTTP requests being handled.",
                 self.in_flight_requests),
                ("service_pool_jobs", "gauge", "Jobs running or queued in the work pool.",
                 self.jobs_in_pool),
                ("service_models_loaded", "gauge", "Models that passed their checks.",
                 self.models_loaded),
                ("service_models_refused", "gauge", "Model directories refused at start-up.",
                 self.models_refused),
            )
            for name, kind, help_, value in scalars:
                family(name, kind, help_)
                out.append(f"{name} {value}")
        return "\n".join(out) + "\n"
