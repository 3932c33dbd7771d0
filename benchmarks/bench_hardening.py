"""Issue 40's findings, replayed against real servers on this machine; prints what each shows.

Each scenario starts its own ``python -m service`` (``service.testing.serve``) on
127.0.0.1 with untrained checkpoints, except ``peer``, which starts
``uvicorn service.app:app --host 0.0.0.0`` and asks from this machine's first
non-loopback address. Run it before and after a change: the numbers are the
before/after of docs/service.md's Hardening table.

- ``idle``: 300 TCP connections that send nothing, held 15 s (LIMIT_CONCURRENCY=256);
  /healthz polled meanwhile (a fresh connection each time): its statuses and worst latency,
  and how many idle sockets the server had closed by the end.
- ``numeric``: 30 concurrent 1.9 MB ``/act`` bodies of plain floats (1,550 rows of 61, over
  MAX_BATCH); their statuses, /healthz's worst latency meanwhile, and the server's RSS
  (/proc) before, at its peak and after.
- ``abandoned``: one pool thread; ten 600-step episodes whose clients give up after 0.3 s,
  then a 1-step episode through ``service.client`` (which retries 503 + Retry-After):
  its status and latency.
- ``host``: a keyless loopback service asked with ``Host: attacker.example``, ``127.0.0.1``
  and ``localhost``.
- ``peer``: ``uvicorn service.app:app --host 0.0.0.0``, no key: GET /models from a
  non-loopback address of this machine.
- ``parse``: in this process, no server: the event loop's worst lag (a 5 ms ticker) while
  30 such bodies are validated as FastAPI did (``json.loads`` + ``model_validate``, on the
  loop) and as ``service.body.BodyParser`` does; and the CPU per body of each. Both sides
  every round, whatever ``--baseline`` says.
- ``small``: the ``server`` header; the 503 beyond LIMIT_CONCURRENCY (4 requests whose
  bodies stall) and its Retry-After.

With ``--baseline DIR`` (a checkout of the code before a change, e.g. ``git worktree add
/tmp/before HEAD``), each scenario runs ``--rounds`` times against servers started from DIR
and from this tree, interleaved, and the medians of its numbers are printed for each side.

    python benchmarks/bench_hardening.py [--baseline DIR] [--rounds 3] [idle numeric ...]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Awaitable, Callable
from contextlib import AbstractContextManager, ExitStack, suppress
from pathlib import Path

import httpx

warnings.filterwarnings("ignore")
from service.client import Client, ServiceError  # noqa: E402
from service.testing import (  # noqa: E402
    RunningServer,
    abandon_episodes,
    free_port,
    numeric_act_body,
    other_address,
    proc_status_mb,
    serve,
    write_models,
)

CODE: Path | None = None
"""The checkout the servers run from (None: this tree, as installed)."""
Result = tuple[str, dict[str, float]]


def code_env() -> dict[str, str]:
    return {} if CODE is None else {"PYTHONPATH": str(CODE)}


def launch(env: dict[str, str]) -> AbstractContextManager[RunningServer]:
    return serve({**env, **code_env()}, cwd=CODE)


class Probe:
    """GET /healthz in a loop in a process of its own (so the load this script makes does
    not delay it): (status, seconds) per call, read when the block ends."""

    def __init__(self, url: str, fresh: bool = False, pause_s: float = 0.05) -> None:
        self.args = [sys.executable, __file__, "_probe", url, str(int(fresh)), str(pause_s)]
        self.results: list[tuple[int, float]] = []

    def __enter__(self) -> Probe:
        self._proc = subprocess.Popen(self.args, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert self._proc.stdout is not None
        self._proc.stdout.readline()  # "ready": its interpreter and first call are done
        return self

    def __exit__(self, *_: object) -> None:
        out = self._proc.communicate(b"", timeout=60)[0]  # its stdin closes: it stops
        self.results = [(int(code), float(t)) for code, t in json.loads(out.splitlines()[-1])]

    def worst(self) -> float:
        return max((t for _, t in self.results), default=float("nan"))

    def ok_share(self) -> float:
        return sum(code == 200 for code, _ in self.results) / max(1, len(self.results))

    def summary(self) -> str:
        codes: dict[int, int] = {}
        for code, _ in self.results:
            codes[code] = codes.get(code, 0) + 1
        worst = max((t for _, t in self.results), default=float("nan"))
        return f"/healthz statuses {codes}, worst {worst * 1e3:.0f} ms over {len(self.results)}"


def _probe(url: str, fresh: str, pause_s: str) -> int:
    """The probe process: polls until its stdin closes, then prints its results as JSON."""
    stop = threading.Event()

    def wait_for_eof() -> None:
        sys.stdin.read()
        stop.set()

    threading.Thread(target=wait_for_eof, daemon=True).start()
    results: list[tuple[int, float]] = []

    def once(client: httpx.Client) -> None:
        start = time.perf_counter()
        try:
            code = client.get("/healthz").status_code
        except httpx.HTTPError:
            code = 0
        results.append((code, time.perf_counter() - start))

    with httpx.Client(base_url=url, timeout=60, trust_env=False) as kept:
        kept.get("/healthz")
        print("ready", flush=True)
        while not stop.is_set():
            if fresh == "1":
                with httpx.Client(base_url=url, timeout=60, trust_env=False) as c:
                    once(c)
            else:
                once(kept)
            time.sleep(float(pause_s))
    print(json.dumps(results))
    return 0


def idle(models: Path) -> Result:
    with launch({"MODELS_DIR": str(models), "LOG_LEVEL": "error"}) as srv, ExitStack() as stack:
        socks = [stack.enter_context(socket.create_connection(srv.address, timeout=5))
                 for _ in range(300)]
        with Probe(srv.url, fresh=True, pause_s=0.25) as probe:
            time.sleep(15)
        closed = 0
        for s in socks:
            s.setblocking(False)
            try:
                closed += s.recv(1) == b""
            except BlockingIOError:
                pass
            except OSError:
                closed += 1
        return (f"idle: 300 silent sockets held 15 s: {probe.summary()}; "
                f"{closed} closed by the server"), {"healthz 200 share": probe.ok_share(),
                                                    "closed": closed}


def numeric(models: Path) -> Result:
    rng = random.Random(0)
    bodies = [numeric_act_body(rng) for _ in range(30)]
    with launch({"MODELS_DIR": str(models), "LOG_LEVEL": "error"}) as srv:
        before = proc_status_mb(srv.process.pid, "VmRSS")
        statuses: list[int] = []

        def post(body: bytes) -> None:
            with httpx.Client(base_url=srv.url, timeout=120, trust_env=False) as c:
                r = c.post("/act", content=body, headers={"content-type": "application/json"})
                statuses.append(r.status_code)

        threads = [threading.Thread(target=post, args=(b,)) for b in bodies]
        with Probe(srv.url, pause_s=0.02) as probe:
            start = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            took = time.perf_counter() - start
            time.sleep(0.3)
        time.sleep(1.0)
        after = proc_status_mb(srv.process.pid, "VmRSS")
        peak = proc_status_mb(srv.process.pid, "VmHWM")
        return (f"numeric: 30 x {len(bodies[0]) / 1e6:.2f} MB in {took:.1f} s, statuses "
                f"{sorted(set(statuses))}; {probe.summary()}; RSS {before:.0f} MB -> peak "
                f"{peak:.0f} MB (+{peak - before:.0f}), after {after:.0f} MB"), {
            "healthz worst ms": probe.worst() * 1e3, "rss peak growth MB": peak - before,
            "rss growth after MB": after - before, "seconds": took}


def abandoned(models: Path) -> Result:
    env = {"MODELS_DIR": str(models), "POOL_THREADS": "1", "LOG_LEVEL": "error"}
    with launch(env) as srv:
        codes = abandon_episodes(srv, 10)
        start = time.perf_counter()
        with Client(srv.url, retry_deadline=60) as c:
            try:
                rec = c.episode(rotation={"rotvec": [0.0, 0.0, 0.3]}, steps_per_stage=1,
                                sequence="zyz", record="summary")
                result = f"200 ({rec['steps']} steps)"
            except ServiceError as exc:
                result = str(exc)[:80]
        took = time.perf_counter() - start
        return (f"abandoned: 10 x 600-step episodes ({sorted(set(codes))}), then a 1-step "
                f"episode: {result} after {took:.1f} s"), {"1-step episode s": took}


def host(models: Path) -> Result:
    with launch({"MODELS_DIR": str(models), "LOG_LEVEL": "error"}) as srv:
        port = srv.address[1]
        out = []
        for name in ("attacker.example", f"attacker.example:{port}", "127.0.0.1",
                     f"127.0.0.1:{port}", "localhost", f"localhost:{port}"):
            r = httpx.get(srv.url + "/models", headers={"Host": name}, trust_env=False)
            out.append(f"{name}: {r.status_code}")
        return "host: keyless loopback service, GET /models with Host " + ", ".join(out), {}


def peer(models: Path) -> Result:
    ip = other_address()
    if ip is None:
        return "peer: no non-loopback address on this machine; skipped", {}
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("API_KEY", "ALLOW_NO_AUTH", "HOST")}
    env.pop("SERVICE_LAUNCHED_BY", None)
    env.update(MODELS_DIR=str(models), **code_env())
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.app:app", "--host",
                                 "0.0.0.0", "--port", str(port)], env=env, stdout=log,
                                stderr=subprocess.STDOUT, cwd=CODE)
        try:
            deadline = time.monotonic() + 90
            status: int | str = "did not start"
            while time.monotonic() < deadline and proc.poll() is None:
                try:
                    status = httpx.get(f"http://{ip}:{port}/models", timeout=2,
                                       trust_env=False).status_code
                    break
                except httpx.TransportError:
                    time.sleep(0.3)
            if proc.poll() is not None:
                status = f"start refused (exit {proc.returncode})"
            log.seek(0)
            warned = [line for line in log.read().decode(errors="replace").splitlines()
                      if "not applied" in line or "refus" in line]
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    return (f"peer: uvicorn service.app:app --host 0.0.0.0, no key; GET /models from {ip}: "
            f"{status}; start-up log: {warned[:2]}"), {}


def small(models: Path) -> Result:
    env = {"MODELS_DIR": str(models), "LOG_LEVEL": "error", "LIMIT_CONCURRENCY": "4",
           "BODY_TIMEOUT_S": "3"}
    with launch(env) as srv, ExitStack() as stack:
        r = httpx.get(srv.url + "/healthz", trust_env=False)
        server = r.headers.get("server")
        for _ in range(4):
            s = stack.enter_context(socket.create_connection(srv.address, timeout=5))
            s.sendall(b"POST /decompose HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                      b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{")
        time.sleep(1.0)
        busy = httpx.get(srv.url + "/readyz", trust_env=False)
        return (f"small: server header {server!r}; with 4 requests in flight "
                f"(LIMIT_CONCURRENCY=4) /readyz {busy.status_code}, Retry-After "
                f"{busy.headers.get('retry-after')!r}"), {}


def parse(_: Path) -> Result:
    import asyncio

    from fastapi.exceptions import RequestValidationError
    from pydantic import ValidationError

    from service.body import BodyParser
    from service.schemas import ActRequest, max_batch_rows

    body = numeric_act_body(random.Random(0))
    max_batch_rows.set(1024)

    async def lagged(work: Callable[[], Awaitable[None]]) -> tuple[float, float]:
        lags: list[float] = []
        done = asyncio.Event()

        async def tick() -> None:
            while not done.is_set():
                t0 = time.perf_counter()
                await asyncio.sleep(0.005)
                lags.append(time.perf_counter() - t0 - 0.005)

        ticker = asyncio.create_task(tick())
        await asyncio.sleep(0.05)
        cpu = time.process_time()
        await work()
        cpu = time.process_time() - cpu
        done.set()
        await ticker
        return max(lags), cpu / 30

    async def on_loop() -> None:  # FastAPI's way: each request's task parses on the loop
        async def one() -> None:
            await asyncio.sleep(0)
            with suppress(ValidationError):
                ActRequest.model_validate(json.loads(body))
        await asyncio.gather(*(one() for _ in range(30)))

    parser = BodyParser()

    async def off_loop() -> None:
        async def one() -> None:
            with suppress(RequestValidationError):
                await parser.parse(ActRequest, body)
        await asyncio.gather(*(one() for _ in range(30)))

    (lag_a, cpu_a), (lag_b, cpu_b) = asyncio.run(lagged(on_loop)), asyncio.run(lagged(off_loop))
    parser.shutdown()
    return (f"parse: 30 x {len(body) / 1e6:.2f} MB /act bodies: loop lag worst "
            f"{lag_a * 1e3:.0f} ms (json.loads + model_validate on the loop) vs "
            f"{lag_b * 1e3:.0f} ms (BodyParser); CPU per body {cpu_a * 1e3:.0f} vs "
            f"{cpu_b * 1e3:.0f} ms"), {"on-loop lag ms": lag_a * 1e3,
                                       "BodyParser lag ms": lag_b * 1e3,
                                       "on-loop cpu ms": cpu_a * 1e3,
                                       "BodyParser cpu ms": cpu_b * 1e3}


SCENARIOS = {"idle": idle, "numeric": numeric, "parse": parse, "abandoned": abandoned,
             "host": host, "peer": peer, "small": small}


def main(argv: list[str]) -> int:
    global CODE
    if argv[:1] == ["_probe"]:
        return _probe(*argv[1:4])
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenarios", nargs="*", help=f"of {', '.join(SCENARIOS)} (all)")
    parser.add_argument("--baseline", type=Path, help="checkout of the code before the change")
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args(argv)
    unknown = set(args.scenarios) - set(SCENARIOS)
    if unknown:
        parser.error(f"unknown scenarios {sorted(unknown)}; known: {', '.join(SCENARIOS)}")
    sides: list[tuple[str, Path | None]] = [("after", None)]
    if args.baseline is not None:
        sides.insert(0, ("before", args.baseline.resolve()))
    with tempfile.TemporaryDirectory() as tmp:
        models = write_models(Path(tmp) / "models", end_to_end=False)
        for name in args.scenarios or list(SCENARIOS):
            numbers: dict[str, dict[str, list[float]]] = {side: {} for side, _ in sides}
            for _ in range(args.rounds):
                for side, code in sides:
                    CODE = code
                    line, values = SCENARIOS[name](models)
                    print(f"[{side}] {line}", flush=True)
                    for key, value in values.items():
                        numbers[side].setdefault(key, []).append(value)
            if args.rounds > 1 or len(sides) > 1:
                for side, _ in sides:
                    medians = ", ".join(f"{k} {statistics.median(v):.3g}"
                                        for k, v in numbers[side].items())
                    print(f"{name} [{side}] medians of {args.rounds}: {medians}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
