"""Helpers for testing the service for real: model directories and a uvicorn subprocess.

Kept in the package (like ``starlette.testclient``) so the service's tests,
and anyone checking a deployment, start the server exactly as
``python -m service`` does, with settings passed as environment variables.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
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
