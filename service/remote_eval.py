"""Run the paper-tables evaluation against a service: an episode runner that posts to /episode.

``trainer.paper_tables`` takes any callable ``list[EpisodeRequest] -> list[dict]``;
this one sends each request over HTTP (a few at a time; the server's pool
bounds the real parallelism and 503s are retried) and returns exactly what
the in-process executor's ``EpisodeRecord.to_dict()`` gives: the server's
``elapsed_s`` is dropped and a summary's ``trajectory`` is ``{}`` again, so a
table computed remotely is bit for bit the local one.

Requests are read by field name only, so this module needs the trainer for
nothing and works with any object that has EpisodeRequest's fields.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from service.client import Client, Json, episode_body

ROTATION_FIELDS = ("target", "rotation", "initial")
PASSED_FIELDS = ("sequence", "policy", "mode", "split_large", "steps_per_stage", "budget",
                 "seed", "record")


def request_body(request: Any) -> Json:
    """The /episode body for an ``EpisodeRequest`` (quaternions sent as quaternion objects)."""
    values = (dataclasses.asdict(request) if dataclasses.is_dataclass(request)
              else dict(vars(request)))
    fields: dict[str, Any] = {k: values.get(k) for k in PASSED_FIELDS}
    rotations = {k: values.get(k) for k in ROTATION_FIELDS}
    return episode_body(**rotations, axes=values.get("axes"), **fields)


def local_record(response: Json) -> Json:
    """Undo the two differences between a response and ``EpisodeRecord.to_dict()``."""
    out = dict(response)
    out.pop("elapsed_s", None)
    if out.get("trajectory") is None:
        out["trajectory"] = {}
    return out


class HttpEpisodeRunner:
    """``runner(requests) -> records``, in request order, via ``POST /episode``."""

    def __init__(self, url: str, *, api_key: str | None = None, concurrency: int = 2,
                 timeout: float = 600.0, retry_deadline: float = 600.0,
                 client: Client | None = None) -> None:
        if concurrency < 1:
            raise ValueError("concurrency must be at least 1")
        self.client = client or Client(url, api_key=api_key, timeout=timeout,
                                       retry_deadline=retry_deadline)
        self.concurrency = concurrency

    def run_one(self, request: Any) -> Json:
        return local_record(dict(self.client.post_episode(request_body(request))))

    def __call__(self, requests: Sequence[Any]) -> list[Json]:
        if self.concurrency == 1 or len(requests) <= 1:
            return [self.run_one(r) for r in requests]
        with ThreadPoolExecutor(self.concurrency, thread_name_prefix="remote-eval") as pool:
            return list(pool.map(self.run_one, requests))

    def close(self) -> None:
        self.client.close()
