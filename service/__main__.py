"""``python -m service [serve | openapi | paper-tables]``.

- ``serve`` (the default): uvicorn on ``HOST:PORT`` with ``WORKERS`` processes,
  every setting from the environment (see ``service.config.Settings``).
- ``openapi [--check]``: regenerate (or check) the committed ``openapi.yaml``.
- ``paper-tables --url URL ...``: the trainer's paper-tables evaluation with
  every episode run by the service at URL (``service.remote_eval``); the
  trainer itself never imports the service.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path


def serve(_: argparse.Namespace) -> int:
    import uvicorn

    from service.config import get_settings

    settings = get_settings()  # fail here, before forking workers, on a bad setting
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s %(message)s")
    uvicorn.run("service.app:app", host=settings.host, port=settings.port,
                workers=settings.workers, log_level=settings.log_level.lower(),
                proxy_headers=True, timeout_graceful_shutdown=30)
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


def paper_tables(args: argparse.Namespace, extra: list[str]) -> int:
    from service.remote_eval import HttpEpisodeRunner

    try:
        from trainer import paper_tables as tables
    except ImportError:
        print("error: trainer.paper_tables is not available in this installation",
              file=sys.stderr)
        return 2
    runner = HttpEpisodeRunner(args.url, api_key=args.api_key, concurrency=args.concurrency)
    try:
        return int(tables.main(extra, runner=runner))
    finally:
        runner.close()


def main(argv: list[str] | None = None) -> int:
    from service.openapi import DEFAULT_PATH

    parser = argparse.ArgumentParser(prog="python -m service", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("serve", help="run the HTTP service (settings from the environment)")
    o = sub.add_parser("openapi", help="regenerate openapi.yaml from the app")
    o.add_argument("--out", default=str(DEFAULT_PATH))
    o.add_argument("--check", action="store_true", help="exit 1 if the file is out of date")
    t = sub.add_parser("paper-tables", help="paper tables with episodes run by a service; "
                                            "other options go to the trainer's command")
    t.add_argument("--url", required=True, help="service base URL, e.g. http://127.0.0.1:8000")
    t.add_argument("--api-key", default=None)
    t.add_argument("--concurrency", type=int, default=2, help="episodes in flight at once")
    args, extra = parser.parse_known_args(argv)
    if args.command == "paper-tables":
        return paper_tables(args, extra)
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    if args.command == "openapi":
        return openapi(args)
    return serve(args)


if __name__ == "__main__":
    raise SystemExit(main())
