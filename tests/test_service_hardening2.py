"""Issue 40's review, replayed: each finding as what a misbehaving client (or a start-up by
hand) does, against real servers on 127.0.0.1 where the connection matters.

``python -m service`` runs through ``service.testing.serve``; the bind check also under a
hand-started ``uvicorn service.app:app --host 0.0.0.0``; the request-level checks against
``create_app`` in process (``TestClient``, or ``httpx.ASGITransport`` to set the peer).
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from service.app import create_app
from service.client import Client, InvalidRequest, ServiceTimeout
from service.config import Settings
from service.metrics import Metrics
from service.pool import WorkPool, check_deadline
from service.testing import (
    abandon_episodes,
    free_port,
    healthz_while,
    numeric_act_body,
    other_address,
    proc_status_mb,
    serve,
    write_models,
)

# make test-fast leaves this module out: real uvicorn servers, slow clients and timeouts (~25 s)
pytestmark = pytest.mark.slow

GOAL = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
YAW = {"rotvec": [0.0, 0.0, 0.6]}
KEY = "hardening-40-key-7c1e93d0"
LIMIT = 40


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("hardening2-models"))


@pytest.fixture(scope="module")
def server(models_dir):
    """Keyless on loopback, one pool thread, a small LIMIT_CONCURRENCY (above the 30 bodies of
    the numeric test) and short timeouts."""
    env = {"MODELS_DIR": str(models_dir), "API_KEY": "", "POOL_THREADS": "1",
           "LIMIT_CONCURRENCY": str(LIMIT), "HEADER_TIMEOUT_S": "1", "BODY_TIMEOUT_S": "2",
           "TIMEOUT_KEEP_ALIVE": "5", "LOG_LEVEL": "warning"}
    with serve(env) as srv:
        yield srv


def _closed_by_server(sock: socket.socket, within_s: float) -> bool:
    """Whether the server closes the connection within ``within_s`` (what it sends first, the
    rest of a response, is read and dropped)."""
    deadline = time.monotonic() + within_s
    while (left := deadline - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            if sock.recv(65536) == b"":
                return True
        except TimeoutError:
            return False
        except OSError:  # reset
            return True
    return False


def load_factor() -> float:
    """How many times over this machine's cores are asked for (1 when idle): a wall-clock
    limit set for an idle machine, times this, still tells a stalled loop from a busy host.
    The stalls these tests catch grow with the load too (the loop blocked for every body's
    parse in a row), so the factor keeps the before and after apart on a shared machine."""
    return max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


# --------------------------------------------------------------------------- 1: idle connections
def test_idle_connections_neither_count_nor_stay(server):
    """60 silent sockets (LIMIT_CONCURRENCY=40) and one that stalls in its headers: every
    request is still served, and all of them are closed after HEADER_TIMEOUT_S=1."""
    with ExitStack() as stack:
        idle = [stack.enter_context(socket.create_connection(server.address, timeout=5))
                for _ in range(LIMIT + 20)]
        partial = stack.enter_context(socket.create_connection(server.address, timeout=5))
        partial.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # no blank line
        time.sleep(0.3)
        with httpx.Client(base_url=server.url, timeout=10, trust_env=False) as c:
            assert c.get("/healthz").status_code == 200
            assert c.get("/readyz").status_code == 200
        start = time.monotonic()
        assert _closed_by_server(partial, 5.0), "a connection stalled in its headers was kept"
        assert all(_closed_by_server(s, 5.0) for s in idle), "silent connections were kept"
        assert time.monotonic() - start < 4.0


def test_a_kept_alive_connection_that_starts_a_head_and_stalls_is_closed(server):
    with socket.create_connection(server.address, timeout=5) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        sock.settimeout(5)
        reply = b""
        while not reply.endswith(b'{"status":"ok"}'):
            reply += sock.recv(65536)
        assert reply.startswith(b"HTTP/1.1 200")
        sock.sendall(b"GET /healthz HTTP/1.1\r\n")  # the keep-alive timer stops here
        assert _closed_by_server(sock, 3.5)  # HEADER_TIMEOUT_S=1, not TIMEOUT_KEEP_ALIVE=5


# --------------------------------------------------------------------------- 2: numeric bodies
def test_thirty_numeric_bodies_at_once_keep_the_loop_and_the_memory(server):
    body = numeric_act_body(random.Random(0))  # over MAX_BATCH
    assert 1_800_000 < len(body) < 2_000_000
    head = (b"POST /act HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n")
    pid = server.process.pid
    start_rss = proc_status_mb(pid, "VmRSS")
    statuses: list[bytes] = []

    def post() -> None:  # raw sockets: the sending costs this process next to nothing
        with socket.create_connection(server.address, timeout=60) as sock:
            sock.sendall(head + body)
            sock.settimeout(60)
            statuses.append(sock.recv(65536)[:12])

    latencies = healthz_while(server, [threading.Thread(target=post) for _ in range(30)])
    assert len(statuses) == 30 and all(s.startswith(b"HTTP/1.1 4") for s in statuses), statuses
    limit = 1.0 * load_factor()  # the 1 s on an idle machine
    assert max(latencies) < limit, f"/healthz waited {max(latencies):.2f} s (limit {limit:.1f})"
    grown = proc_status_mb(pid, "VmHWM") - start_rss
    assert grown < 400, f"RSS peaked {grown:.0f} MB above where it started"


def test_bodies_that_are_not_json_are_malformed_json():
    with TestClient(create_app(Settings(models_dir=Path("/nonexistent")))) as c:
        for raw in (b'{"target": "\xff"}', b"[" * 100_000 + b"]" * 100_000, b"{} x"):
            r = c.post("/decompose", content=raw, headers={"content-type": "application/json"})
            assert r.status_code == 400, r.text[:200]
            assert r.json()["error"]["code"] == "malformed_json", r.text[:200]


def test_large_bodies_are_validated_off_the_event_loop():
    """A body over INLINE_BYTES is parsed on the parser thread, not the loop's."""
    from service.body import INLINE_BYTES, BodyParser
    from service.schemas import DecomposeRequest

    seen: list[str] = []

    class Probe(DecomposeRequest):
        @classmethod
        def model_validate_json(cls, *args, **kwargs):  # type: ignore[override]
            seen.append(threading.current_thread().name)
            return super().model_validate_json(*args, **kwargs)

    parser = BodyParser()
    small = json.dumps({"target": YAW}).encode()
    large = small + b" " * INLINE_BYTES  # whitespace after the value is still JSON

    async def both() -> None:
        await parser.parse(Probe, small)
        await parser.parse(Probe, large)

    try:
        asyncio.run(both())
    finally:
        parser.shutdown()
    assert seen[0] == threading.current_thread().name
    assert seen[1].startswith("service-parse")


# --------------------------------------------------------------------------- 3: abandoned requests
def test_abandoned_episodes_give_their_slots_back(server):
    """Ten 600-step episodes whose clients give up after 0.3 s, on one pool thread: a 1-step
    episode after them is answered within 5 s (their jobs are dropped or stopped)."""
    outcomes = abandon_episodes(server, 10)
    # one pool thread and QUEUE_SIZE 8: the ones past the queue may get their 503 in time
    assert "gave up" in outcomes and set(outcomes) <= {"gave up", "503"}, outcomes
    start = time.monotonic()
    with Client(server.url, retry_deadline=30) as c:
        rec = c.episode(rotation=YAW, sequence="zyz", steps_per_stage=1, record="summary")
    took = time.monotonic() - start
    assert rec["steps"] >= 1
    limit = 5.0 * load_factor()  # the 5 s on an idle machine
    assert took < limit, f"the 1-step episode waited {took:.1f} s behind abandoned ones"


def test_a_cancelled_job_is_dropped_queued_and_stopped_running():
    ran: list[str] = []

    def long_job(name: str) -> None:
        ran.append(name)
        while True:  # the executor's policy calls check this once per step
            check_deadline()
            time.sleep(0.005)

    async def scenario() -> tuple[float, int]:
        pool = WorkPool(1, 4, 60.0, 1, Metrics())
        try:
            running = asyncio.ensure_future(pool.run(long_job, "running"))
            await asyncio.sleep(0.1)
            queued = asyncio.ensure_future(pool.run(long_job, "queued"))
            await asyncio.sleep(0.05)
            assert pool.pending == 2
            start = time.monotonic()
            running.cancel()
            queued.cancel()
            while pool.pending and time.monotonic() - start < 5:
                await asyncio.sleep(0.005)
            return time.monotonic() - start, pool.pending
        finally:
            pool.shutdown()

    took, pending = asyncio.run(scenario())
    assert pending == 0 and took < 0.5, (took, pending)
    assert ran == ["running"], "a cancelled queued job still ran"


# --------------------------------------------------------------------------- 4: peer check
def _async_get(settings: Settings, client: str, path: str, headers: dict | None = None,
               host: str = "127.0.0.1") -> httpx.Response:
    async def go() -> httpx.Response:
        transport = httpx.ASGITransport(app=create_app(settings), client=(client, 40000))
        async with httpx.AsyncClient(transport=transport, base_url=f"http://{host}:8000") as c:
            return await c.get(path, headers=headers)

    return asyncio.run(go())


@pytest.mark.parametrize(("client", "status"), [("192.0.2.7", 403), ("10.1.2.3", 403),
                                                ("127.0.0.1", 200), ("::1", 200)])
def test_keyless_service_answers_loopback_peers_only(client, status):
    # as under `uvicorn service.app:app --host 0.0.0.0`: HOST unset, no key
    r = _async_get(Settings(), client, "/healthz")
    assert r.status_code == status, r.text
    if status == 403:
        assert r.json()["error"]["code"] == "forbidden" and "API_KEY" in r.text


def test_a_key_or_allow_no_auth_opens_other_peers():
    r = _async_get(Settings(api_key=KEY), "192.0.2.7", "/models",
                   {"Authorization": f"Bearer {KEY}"}, host="192.0.2.2")
    assert r.status_code != 403  # 503 here: no lifespan ran, but past the peer check
    assert _async_get(Settings(host="0.0.0.0", allow_no_auth=True), "192.0.2.7",
                      "/healthz", host="192.0.2.2").status_code == 200


def test_uvicorn_by_hand_on_all_interfaces_answers_this_machine_only(models_dir):
    """``uvicorn service.app:app --host 0.0.0.0`` without a key: a request from another of the
    machine's addresses gets 403, loopback 200; the start-up log says which settings uvicorn
    owns there."""
    ip = other_address()
    if ip is None:
        pytest.skip("no non-loopback address on this machine")
    port = free_port()
    env = {k: v for k, v in os.environ.items()
           if k not in ("API_KEY", "ALLOW_NO_AUTH", "HOST", "SERVICE_LAUNCHED_BY")}
    env.update(MODELS_DIR=str(models_dir), POOL_THREADS="1")
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.app:app", "--host",
                                 "0.0.0.0", "--port", str(port)], env=env, stdout=log,
                                stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 90
            while True:
                assert proc.poll() is None, "uvicorn exited"
                try:
                    local = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2,
                                      trust_env=False)
                    break
                except httpx.TransportError:
                    assert time.monotonic() < deadline, "uvicorn did not start"
                    time.sleep(0.3)
            remote = httpx.get(f"http://{ip}:{port}/models", timeout=10, trust_env=False)
            health = httpx.get(f"http://{ip}:{port}/healthz", timeout=10, trust_env=False)
        finally:
            proc.terminate()
            proc.wait(timeout=20)
        log.seek(0)
        text = log.read().decode(errors="replace")
    assert local.status_code == 200
    assert remote.status_code == 403 and health.status_code == 403, remote.text
    assert "not started by `python -m service`" in text and "TIMEOUT_KEEP_ALIVE" in text


# --------------------------------------------------------------------------- 5: Host check
def test_keyless_loopback_service_refuses_other_host_names(server):
    port = server.address[1]
    for host, status in (("attacker.example", 400), (f"attacker.example:{port}", 400),
                         ("127.0.0.1", 200), (f"localhost:{port}", 200), ("localhost", 200),
                         (f"[::1]:{port}", 200), ("127.0.0.2", 200)):
        r = httpx.get(server.url + "/models", headers={"Host": host}, trust_env=False)
        assert r.status_code == status, (host, r.text)
        if status == 400:
            assert r.json()["error"]["code"] == "invalid_host"


@pytest.mark.parametrize(("settings", "host", "status"), [
    ({}, "attacker.example", 400),
    ({"allowed_hosts": "svc.example, other.example"}, "svc.example:8000", 200),
    ({"allowed_hosts": "svc.example"}, "localhost", 400),
    ({"allowed_hosts": "*"}, "attacker.example", 200),
    ({"api_key": KEY}, "svc.example", 200),  # a key: the Host check is ALLOWED_HOSTS' alone
    ({"api_key": KEY, "allowed_hosts": "svc.example"}, "attacker.example", 400),
])
def test_host_check_is_configurable(settings, host, status):
    headers = {"Host": host, "Authorization": f"Bearer {KEY}"}
    r = _async_get(Settings(**settings), "127.0.0.1", "/healthz", headers)
    assert r.status_code == status, r.text


# --------------------------------------------------------------------------- 6: the smaller ones
def test_one_axis_model_is_no_end_to_end_policy(models_dir):
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        for name in ("rotate-z", "rotate-x"):
            r = c.post("/episode", json={"rotation": YAW, "policy": name, "steps_per_stage": 2})
            assert r.status_code == 422, r.text
            error = r.json()["error"]
            assert error["field"] == "policy" and "one-axis" in error["message"]
            assert "rotate-xyz" in error["message"]
        ok = c.post("/episode", json={"rotation": YAW, "policy": "rotate-xyz",
                                      "steps_per_stage": 2, "record": "summary"})
        assert ok.status_code == 200, ok.text


def test_docs_are_off_by_default_and_sent_with_a_csp_when_on(models_dir):
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        for path in ("/docs", "/redoc", "/docs/oauth2-redirect"):
            assert c.get(path).status_code == 404, path
        assert c.get("/openapi.json").status_code == 200
    with TestClient(create_app(Settings(models_dir=models_dir, docs=True))) as c:
        r = c.get("/docs")
        assert r.status_code == 200
        assert "script-src" in r.headers["content-security-policy"]


@pytest.mark.parametrize("key", ["aaaaaaaaaaaaaaaa", "abababababababab", "abcabcabcabcabcabc",
                                 "0000000000000000000000000000", "aaaaaaaaaaaaaaab"])
def test_low_entropy_keys_are_refused(key):
    with pytest.raises(ValidationError, match="entropy") as info:
        Settings(api_key=key)
    assert key not in str(info.value)


def test_random_keys_are_accepted():
    import secrets

    for _ in range(200):
        Settings(api_key=secrets.token_hex(8))
        Settings(api_key=secrets.token_urlsafe(12))
    Settings(api_key=KEY)


@pytest.mark.parametrize(("body", "more"), [
    ({"target": {"quaternion": [1, 0, 0]}}, None),               # one problem, union-of-None
    ({"target": {"rotvec": [0, 0], "x": 1}}, "(and 1 more problem)"),
    ({"target": {"quaternion": [1, 0, 0, 0]}, "seeed": 1, "sequense": "zxz"},
     "(and 1 more problem)"),
])
def test_more_problems_counts_real_ones(models_dir, body, more):
    with TestClient(create_app(Settings(models_dir=models_dir))) as c:
        message = c.post("/decompose", json=body).json()["error"]["message"]
    if more is None:
        assert "more problem" not in message, message
    else:
        assert message.endswith(more), message


def test_limit_concurrency_503_carries_retry_after_and_spares_healthz(server):
    """LIMIT_CONCURRENCY requests in flight (their bodies stall): the next gets 503 +
    Retry-After, /healthz still 200; once they are answered (408), all is served again."""
    with ExitStack() as stack:
        for _ in range(LIMIT):
            s = stack.enter_context(socket.create_connection(server.address, timeout=5))
            s.sendall(b"POST /decompose HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                      b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{")
        time.sleep(0.5)
        with httpx.Client(base_url=server.url, timeout=10, trust_env=False) as c:
            busy = c.get("/readyz")
            assert c.get("/healthz").status_code == 200
    assert busy.status_code == 503 and busy.json()["error"]["code"] == "busy", busy.text
    assert busy.headers["retry-after"] == "1"
    time.sleep(2.5)  # BODY_TIMEOUT_S=2: the stalled ones are answered 408 and leave
    assert httpx.get(server.url + "/readyz", trust_env=False).status_code == 200


def test_no_server_header(server):
    r = httpx.get(server.url + "/healthz", trust_env=False)
    assert r.status_code == 200 and "server" not in r.headers, r.headers


def test_client_raises_its_own_errors(server):
    with Client(server.url, timeout=0.2, retry_deadline=1) as c, \
            pytest.raises(ServiceTimeout) as info:
        c.episode(rotation=YAW, steps_per_stage=200, mode="open_loop", sequence="zyz")
    assert info.value.status == 0 and info.value.code == "timeout"
    sent: list[httpx.Request] = []
    transport = httpx.MockTransport(lambda r: sent.append(r) or httpx.Response(200, json={}))
    with Client("http://svc", transport=transport) as c, pytest.raises(InvalidRequest):
        c.act("rotate-z", [float("nan")] * 61, GOAL)
    assert sent == [], "a body with NaN was sent"
    with pytest.raises(InvalidRequest) as bad_key:
        Client("http://svc", api_key="ключ-сервиса-0123456789")
    assert isinstance(bad_key.value, ValueError) and bad_key.value.field == "api_key"
