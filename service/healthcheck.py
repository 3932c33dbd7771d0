"""``python -m service.healthcheck [--live]``: exit 0 when this host's service is ready.

The container's HEALTHCHECK runs it. By default it asks ``/readyz`` (start-up
done, at least one model loaded), so an orchestrator never routes to a
process that would refuse every episode; ``--live`` asks ``/healthz`` only.
It uses only the standard library and reads ``PORT`` like the server, so it
starts in milliseconds and needs no curl.
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request


def main(argv: list[str] | None = None) -> int:
    """0 if the probe answers 200, else 1 with the reason on stderr."""
    args = sys.argv[1:] if argv is None else argv
    path = "/healthz" if "--live" in args else "/readyz"
    url = f"http://127.0.0.1:{os.environ.get('PORT', '8000')}{path}"
    timeout = float(os.environ.get("HEALTHCHECK_TIMEOUT", "4"))
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return 0 if response.status == 200 else 1
    except urllib.error.HTTPError as exc:  # 503 from /readyz: alive but not ready
        print(f"unhealthy: {url}: {exc.code} {exc.read()[:300].decode(errors='replace')}",
              file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"unhealthy: {url}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
