"""Helpers for testing the service for real: model directories, a uvicorn subprocess, and
the loads and probes the hardening tests and ``benchmarks/bench_hardening.py`` share.

Kept in the package (like ``starlette.testclient``) so the service's tests,
and anyone checking a deployment, start the server exactly as
``python -m service`` does, with settings passed as environment variables.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx

PRIMITIVES = ("rotate-x", "rotate-y", "rotate-z")


def write_models(root: Path, end_to_end: bool = True, broken: bool = False,
                 hidden: int = 16) -> Path:
    """Untrained but real checkpoints: the three primitives, optionally rotate-xyz and a bad one.

    The bad one ('tampered') has weights that no longer match its manifest's
    sha256, which the server must refuse while serving the rest.
    """
    from trainer.policy import WEIGHTS, save_untrained

    root.mkdir(parents=True, exist_ok=True)
    tasks = PRIMITIVES + (("rotate-xyz",) if end_to_end else ())
    for i, task in enumerate(tasks):
        if not (root / task / "manifest.json").is_file():
            save_untrained(root / task, task, hidden=hidden, seed=i)
    if broken:
        bad = root / "tampered"
        if not bad.exists():
            shutil.copytree(root / "rotate-z", bad)
            data = bytearray((bad / WEIGHTS).read_bytes())
            data[-1] ^= 0xFF
            (bad / WEIGHTS).write_bytes(bytes(data))
    return root


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class RunningServer:
    url: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    @property
    def address(self) -> tuple[str, int]:
        """(host, port), for a raw socket (``socket.create_connection``)."""
        host, port = self.url.removeprefix("http://").rsplit(":", 1)
        return host, int(port)


@contextlib.contextmanager
def serve(env: Mapping[str, str], python: str = sys.executable, startup_s: float = 90.0,
          nice: int = 0, cwd: str | Path | None = None) -> Iterator[RunningServer]:
    """``python -m service`` on 127.0.0.1 at a free port, waiting until /healthz answers.

    ``env`` adds settings (MODELS_DIR, POOL_THREADS, ...) to this process's
    environment. The server is terminated (then killed) on exit; its output
    goes to a log file that ``RunningServer.log()`` reads.
    """
    port = free_port()
    full_env = {**os.environ, "HOST": "127.0.0.1", "PORT": str(port), "MUJOCO_GL": "egl",
                **env}
    cmd = [python, "-m", "service", "serve"]
    if nice:
        cmd = ["nice", "-n", str(nice), *cmd]
    with tempfile.NamedTemporaryFile(prefix="service-", suffix=".log") as log_file:
        proc = subprocess.Popen(cmd, env=full_env, stdout=log_file, stderr=subprocess.STDOUT,
                                cwd=cwd)
        server = RunningServer(f"http://127.0.0.1:{port}", proc, Path(log_file.name))
        try:
            _wait_healthy(server, startup_s)
            yield server
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def _wait_healthy(server: RunningServer, startup_s: float) -> None:
    deadline = time.monotonic() + startup_s
    while True:
        if server.process.poll() is not None:
            raise RuntimeError(f"server exited with {server.process.returncode}:\n{server.log()}")
        try:
            response = httpx.get(server.url + "/healthz", timeout=1.0, trust_env=False)
            if response.status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"server did not answer /healthz in {startup_s} s:\n{server.log()}")
        time.sleep(0.2)


NUMERIC_GOAL = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]


def numeric_act_body(rng: random.Random, rows: int = 1550) -> bytes:
    """A large ``/act`` body of plain floats: ``rows`` observations of 61 (1,550: over
    MAX_BATCH, about 1.9 MB), the load of issue 40's numeric-body finding."""
    observation = [[rng.random() for _ in range(61)] for _ in range(rows)]
    return json.dumps({"model": "rotate-z", "observation": observation,
                       "desired_goal": NUMERIC_GOAL}).encode()


def other_address() -> str | None:
    """This machine's first non-loopback IPv4 address (what another machine would reach);
    None where it has none (or ``hostname -I`` does not answer)."""
    try:
        names = subprocess.run(["hostname", "-I"], capture_output=True, text=True,
                               timeout=5).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return None
    return next((a for a in names if "." in a and not a.startswith("127.")), None)


def proc_status_mb(pid: int, field: str) -> float:
    """A ``/proc/<pid>/status`` memory field (``VmRSS``, ``VmHWM``) in MB (Linux only)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1e3
    raise KeyError(field)


def healthz_while(server: RunningServer, threads: Sequence[threading.Thread],
                  pause_s: float = 0.02,
                  each: Callable[[int], None] | None = None) -> list[float]:
    """The seconds of each ``GET /healthz``, polled every ``pause_s`` while any of
    ``threads`` is alive, then the threads joined.

    One kept-alive connection, set up (and asked once) before the measurement; the threads
    not yet started are started after that. Every answer must be 200 (an AssertionError
    otherwise). ``each(i)`` runs before the i-th poll (to sample a metric meanwhile).
    """
    latencies: list[float] = []
    with httpx.Client(base_url=server.url, timeout=60, trust_env=False) as client:
        client.get("/healthz")
        for t in threads:
            if t.ident is None:
                t.start()
        while any(t.is_alive() for t in threads):
            if each is not None:
                each(len(latencies))
            start = time.perf_counter()
            status = client.get("/healthz").status_code
            if status != 200:
                raise AssertionError(f"/healthz answered {status} under load")
            latencies.append(time.perf_counter() - start)
            time.sleep(pause_s)
    for t in threads:
        t.join()
    return latencies


LONG_EPISODE = {"rotation": {"euler": {"sequence": "zyz", "angles": [0.4, 1.0, -0.3]}},
                "sequence": "zyz", "mode": "open_loop", "steps_per_stage": 200,
                "record": "summary"}
"""An ``/episode`` body of 600 steps (three open-loop stages of 200)."""


def abandon_episodes(server: RunningServer, n: int = 10, give_up_s: float = 0.3) -> list[str]:
    """``n`` long episodes (``LONG_EPISODE``) posted at once by clients that give up after
    ``give_up_s``: what each got, its status code (a 503 from a full queue) or "gave up"."""
    outcomes: list[str] = []

    def give_up(seed: int) -> None:
        try:
            with httpx.Client(base_url=server.url, timeout=give_up_s, trust_env=False) as c:
                outcomes.append(str(c.post("/episode",
                                           json={**LONG_EPISODE, "seed": seed}).status_code))
        except httpx.TimeoutException:
            outcomes.append("gave up")

    threads = [threading.Thread(target=give_up, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outcomes
