"""Run the paper-tables evaluation against a service: an episode runner that posts to /episode.

``trainer.evaluation.paper_tables`` takes any callable ``list[EpisodeRequest] -> list[dict]``;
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

PASSED_FIELDS = ("sequence", "policy", "mode", "split_large", "steps_per_stage", "budget",
                 "seed", "record", "tilted_stages", "perturbation", "rules")
"""The request's fields the body carries (``None`` left out: the server's default). A field
missing here runs remotely as the server's default while the local run honours it, so every
field that changes an episode is listed (``tests/test_service_e2e.py`` checks perturbation
and rules against the local record)."""


def request_body(request: Any) -> Json:
    """The /episode body for an ``EpisodeRequest`` (quaternions sent as quaternion objects)."""
    is_instance = dataclasses.is_dataclass(request) and not isinstance(request, type)
    values = dataclasses.asdict(request) if is_instance else dict(vars(request))
    fields: dict[str, Any] = {k: values.get(k) for k in PASSED_FIELDS}
    return episode_body(target=values.get("target"), rotation=values.get("rotation"),
                        initial=values.get("initial"), axes=values.get("axes"), **fields)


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


# ------------------------------------------------------------------ python -m service paper-tables
def remote_models(client: Client) -> dict[str, dict[str, Any]]:
    """What the server can run, in the form ``trainer.evaluation.paper_tables`` plans with.

    ``env_steps`` is the lineage's budget, as from local manifests; the server names no
    runs, so a row's "trained" sums its models' budgets (``lineage``: errs high).
    """
    return {m["name"]: {"task": m["task"], "sha256": m["sha256"], "untrained": m["untrained"],
                        "env_steps": m.get("budget_env_steps")}
            for m in client.models()}


def paper_tables_main(argv: Sequence[str]) -> int:
    """``python -m service paper-tables --url URL [the trainer's paper-tables options]``.

    The trainer's own parser and evaluation core are reused; only the runner
    (HTTP, one request in flight per ``--workers``) and the model list (the
    server's ``/models``, not a local directory) differ. ``--backend``,
    ``--address`` and ``--models`` do not apply and are refused.
    """
    import argparse
    import os

    from trainer.evaluation.paper_args import (
        add_parser,
        command_line,
        exit_status,
        parse_sequences,
        parse_suite,
    )
    from trainer.evaluation.paper_tables import run_paper_tables
    from trainer.evaluation.variants import variants_from_args
    from trainer.stopping import StopRequest

    holder = argparse.ArgumentParser(prog="python -m service")
    parser = add_parser(holder.add_subparsers())
    parser.prog = "python -m service paper-tables"
    parser.description = ("The paper's Tables II and III with every episode run by the "
                          "service at --url (see `python -m trainer paper-tables`).")
    parser.add_argument("--url", required=True, help="service base URL, e.g. http://host:8000")
    parser.add_argument("--api-key", default=os.environ.get("API_KEY") or None,
                        help="bearer key (default: $API_KEY)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per request")
    args = parser.parse_args(list(argv))
    for flag, value, default in (("--backend", args.backend, "local"),
                                 ("--address", args.address, None),
                                 ("--models", args.models, "models"),
                                 ("--only", args.only, None),
                                 ("--recipe-seed", args.recipe_seed, None)):
        if value != default:
            parser.error(f"{flag} does not apply with --url (the server runs the episodes)")
    if args.limit is not None and args.limit < 1:
        parser.error("--limit must be positive")
    if args.workers < 1 or args.chunk < 1:
        parser.error("--workers and --chunk must be positive")
    try:
        sequences = parse_sequences(args.sequences)
        variants = variants_from_args(args)
    except ValueError as exc:
        parser.error(str(exc))
    runner = HttpEpisodeRunner(args.url, api_key=args.api_key, concurrency=1,
                               timeout=args.timeout, retry_deadline=args.timeout)
    try:
        models = remote_models(runner.client)
        with StopRequest("keeping the episodes in flight, then writing what ran") as stop:
            doc = run_paper_tables(
                models, runner, args.out, parallel=args.workers, testset=args.testset,
                limit=args.limit, variants=variants, sequences=sequences,
                suites=parse_suite(args.suite), steps_per_stage=args.steps_per_stage,
                chunk=args.chunk,
                progress=not args.no_progress, resume=not args.fresh, stop=stop,
                extra_meta={"backend": "http", "url": args.url, "workers": args.workers,
                            "command": command_line("service", ["paper-tables", *argv])})
    finally:
        runner.close()
    meta = doc["meta"]
    print(f"{meta['episodes']} episodes, {meta['env_steps']} env steps in {meta['wall_s']} s "
          f"on {args.url}; wrote {args.out}/paper_tables.md, .json, .png")
    return exit_status(meta)
