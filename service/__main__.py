"""``python -m service [serve | openapi | paper-tables]``.

- ``serve`` (the default): uvicorn on ``HOST:PORT`` with ``WORKERS`` processes,
  every setting from the environment (see ``service.config.Settings``), including
  the ones uvicorn owns (TIMEOUT_KEEP_ALIVE, GRACEFUL_SHUTDOWN_S, HEADER_TIMEOUT_S
  through ``service.protocol``), and no ``server`` header.
- ``openapi [--check]``: regenerate (or check) the committed ``openapi.yaml``.
- ``paper-tables --url URL ...``: the trainer's paper-tables evaluation with
  every episode run by the service at URL (``service.remote_eval``); the
  trainer itself never imports the service.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import logging
import os
import resource
import sys
from pathlib import Path
from typing import Any


def log_config(level: str) -> dict[str, Any]:
    """uvicorn's logging plus the service's loggers.

    uvicorn applies this in every worker process it spawns, so the service's
    own lines (a refused model, the pool size) reach the log with WORKERS > 1 too.
    """
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["formatters"]["service"] = {"format": "%(asctime)s %(levelname)s %(name)s %(message)s"}
    config["handlers"]["service"] = {"class": "logging.StreamHandler", "formatter": "service",
                                     "stream": "ext://sys.stderr"}
    config["loggers"]["service"] = {"handlers": ["service"], "level": level.upper(),
                                    "propagate": False}
    config["loggers"]["OpenGL"] = {"level": "WARNING"}  # PyOpenGL's import-time notice
    return config


def _raise_open_files_limit() -> None:
    """The soft limit on open files up to the hard one: each connection is a descriptor, and
    a low soft limit (1024 on many hosts) would stop accepting well before the hard one."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        with contextlib.suppress(ValueError, OSError):  # not allowed here: keep the soft one
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))


def serve(_: argparse.Namespace) -> int:
    """uvicorn with the environment's settings; exit 2, naming the problem, on a bad one."""
    import uvicorn
    from pydantic import ValidationError

    from service.config import get_settings
    from service.metrics_dir import multiprocess_dir

    try:
        settings = get_settings()  # fail here, before forking workers, on a bad setting
    except ValidationError as exc:
        # Each problem on its own line, without the input values (API_KEY is one of them).
        for err in exc.errors(include_input=False, include_url=False):
            where = ".".join(str(p) for p in err["loc"]).upper()
            message = str(err["msg"]).removeprefix("Value error, ")
            print(f"service: refusing to start: {where + ': ' if where else ''}{message}",
                  file=sys.stderr)
        return 2
    from service.config import LAUNCHER_ENV
    from service.protocol import ServiceH11Protocol

    _raise_open_files_limit()
    os.environ[LAUNCHER_ENV] = "python -m service"  # the app: every setting is applied
    # WORKERS > 1: the workers (spawned, so they inherit it) share metrics through a
    # directory exported before anything imports prometheus_client (service.metrics_dir).
    # LIMIT_CONCURRENCY is the app's (RequestGuard: requests in flight, with Retry-After);
    # uvicorn's own limit, which counted idle connections, stays off.
    with multiprocess_dir(settings.workers, settings.metrics_dir):
        uvicorn.run("service.app:app", host=settings.host, port=settings.port,
                    workers=settings.workers, log_level=settings.log_level.lower(),
                    log_config=log_config(settings.log_level), proxy_headers=True,
                    http=ServiceH11Protocol, server_header=False,
                    timeout_keep_alive=settings.timeout_keep_alive,
                    timeout_graceful_shutdown=settings.graceful_shutdown_s)
    return 0


def openapi(args: argparse.Namespace) -> int:
    from service import openapi as spec

    path = Path(args.out)
    if args.check:
        current = spec.load(path) if path.exists() else None
        if current != spec.openapi_schema():
            print(f"{path} is out of date: run `python -m service openapi`", file=sys.stderr)
            return 1
        print(f"{path} is up to date")
        return 0
    changed = spec.write(path)
    print(f"{'wrote' if changed else 'unchanged'} {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from service.openapi import DEFAULT_PATH

    parser = argparse.ArgumentParser(prog="python -m service", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("serve", help="run the HTTP service (settings from the environment)")
    o = sub.add_parser("openapi", help="regenerate openapi.yaml from the app")
    o.add_argument("--out", default=str(DEFAULT_PATH))
    o.add_argument("--check", action="store_true", help="exit 1 if the file is out of date")
    sub.add_parser("paper-tables", add_help=False,
                   help="the trainer's paper tables, episodes run by the service at --url "
                        "(`python -m service paper-tables -h`)")
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["paper-tables"]:
        from service.remote_eval import paper_tables_main

        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        logging.getLogger("OpenGL").setLevel(logging.WARNING)
        return paper_tables_main(argv[1:])
    args = parser.parse_args(argv)
    if args.command == "openapi":
        return openapi(args)
    return serve(args)


if __name__ == "__main__":
    raise SystemExit(main())
