"""Issue 9's review, replayed: each finding as a request (or a start-up) that must be refused
cheaply, and the service left responsive.

The transport findings run against ``python -m service`` on 127.0.0.1 (uvicorn for real,
raw sockets where a client must misbehave); the start-up and registry findings against
``Settings`` and ``create_app`` with real (untrained) checkpoints.
"""

from __future__ import annotations

import json
import logging
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from stage_tables import TILTED_SURE, measure_as

from service import config as service_config
from service.app import create_app
from service.config import Settings
from service.testing import free_port, serve, write_models
from trainer.policy import save_untrained

# make test-fast leaves this module out: real uvicorn servers, stalled bodies and timeouts (~15 s)
pytestmark = pytest.mark.slow

KEY = "hardening-key-0123456789"
AUTH = {"Authorization": f"Bearer {KEY}"}
GOAL = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
YAW = {"rotvec": [0.0, 0.0, 0.6]}


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("hardening-models"), end_to_end=False)


@pytest.fixture(scope="module")
def server(models_dir):
    """One pool thread and one queued job, so a single video fills the episode pool."""
    env = {"MODELS_DIR": str(models_dir), "API_KEY": KEY, "POOL_THREADS": "1",
           "QUEUE_SIZE": "1", "VIDEO_CONCURRENCY": "1", "BODY_TIMEOUT_S": "1",
           "TIMEOUT_KEEP_ALIVE": "2", "LIMIT_CONCURRENCY": "12", "LOG_LEVEL": "warning"}
    with serve(env) as srv:
        yield srv


def http(server) -> httpx.Client:
    return httpx.Client(base_url=server.url, headers=AUTH, timeout=60, trust_env=False)


def _address(server) -> tuple[str, int]:
    host, port = server.url.removeprefix("http://").rsplit(":", 1)
    return host, int(port)


def _read_reply(sock: socket.socket, limit_s: float) -> tuple[bytes, bool]:
    """What the server sends within ``limit_s``, and whether it then closed the connection."""
    sock.settimeout(0.2)
    data, deadline = b"", time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            return data, True
        data += chunk
    return data, False


class HealthProbe:
    """Polls /healthz from its own thread; ``latencies`` are the round trips (s)."""

    def __init__(self, server) -> None:
        self.server = server
        self.latencies: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(base_url=self.server.url, timeout=10, trust_env=False) as c:
            c.get("/healthz")  # connection set up outside the measurement
            while not self._stop.is_set():
                start = time.perf_counter()
                assert c.get("/healthz").status_code == 200
                self.latencies.append(time.perf_counter() - start)
                time.sleep(0.02)

    def __enter__(self) -> HealthProbe:
        self._thread.start()
        time.sleep(0.1)
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=15)


# --------------------------------------------------------------------------- 1: junk bodies
def _act(observation: list) -> dict:
    return {"model": "rotate-z", "observation": observation, "desired_goal": GOAL}


MANY_KEYS = {f"k{i}": 0 for i in range(150_000)}
JUNK = [
    ("act: 470k strings", "/act", _act(["a"] * 470_000), "observation"),
    ("act: 950k zeros", "/act", _act([0] * 950_000), "observation"),
    ("act: 7.7k rows of strings", "/act", _act([["a"] * 61] * 7_700), "observation"),
    ("act: 15k rows of zeros, over MAX_BATCH", "/act", _act([[0] * 61] * 15_000), "observation"),
    ("decompose: 150k unknown keys", "/decompose", {"target": YAW, **MANY_KEYS}, None),
    ("episode: 150k unknown keys", "/episode", {"rotation": YAW, **MANY_KEYS}, None),
]


@pytest.mark.slow
@pytest.mark.parametrize(("what", "path", "payload", "field"), JUNK, ids=[j[0] for j in JUNK])
def test_junk_body_is_refused_fast_and_healthz_stays_fast(server, what, path, payload, field):
    body = json.dumps(payload, separators=(",", ":")).encode()
    assert 1_600_000 < len(body) < 2_000_000, len(body)
    with http(server) as c, HealthProbe(server) as probe:
        c.get("/healthz")
        start = time.perf_counter()
        r = c.post(path, content=body, headers={"content-type": "application/json"})
        took = time.perf_counter() - start
        time.sleep(0.1)
    assert r.status_code == 422, r.text[:300]
    error = r.json()["error"]
    assert error["field"] == field or error["field"].startswith(field), error
    assert len(r.content) < 1000  # one problem reported, not one per element
    assert took < 1.0, f"{what}: refused after {took:.2f} s"
    worst = max(probe.latencies)
    assert worst < 0.3, f"{what}: /healthz took {worst * 1e3:.0f} ms meanwhile"


def test_a_few_unknown_fields_are_still_named():
    from service.schemas import DecomposeRequest

    with pytest.raises(ValidationError) as info:
        DecomposeRequest.model_validate({"target": YAW, "seeed": 1, "sequense": "zxz"})
    assert [e["loc"] for e in info.value.errors()] == [("seeed",), ("sequense",)]


# --------------------------------------------------------------------------- 3: stalled bodies
def test_stalled_body_on_a_path_that_takes_none_is_answered_at_once(server):
    """POST /healthz announcing 2 MB (with API_KEY set, /healthz needs no key): 405, closed."""
    with socket.create_connection(_address(server), timeout=5) as sock:
        sock.sendall(b"POST /healthz HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 2000000\r\n\r\n{")
        data, closed = _read_reply(sock, 3.0)
    assert data.startswith(b"HTTP/1.1 405"), data[:200]
    assert closed, "the connection (and its buffer) was kept for a body nobody reads"


def test_stalled_body_times_out_with_408(server):
    with socket.create_connection(_address(server), timeout=5) as sock:
        sock.sendall(b"POST /act HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                     b"Authorization: Bearer " + KEY.encode() + b"\r\n"
                     b"Content-Length: 1000\r\n\r\n{\"model\": ")
        start = time.monotonic()
        data, closed = _read_reply(sock, 4.0)
    assert data.startswith(b"HTTP/1.1 408"), data[:200]
    assert b"BODY_TIMEOUT_S" in data and closed
    assert 0.8 < time.monotonic() - start < 3.5


def test_oversize_announced_body_is_refused_unread_and_closed(server):
    with socket.create_connection(_address(server), timeout=5) as sock:
        sock.sendall(b"POST /act HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                     b"Authorization: Bearer " + KEY.encode() + b"\r\n"
                     b"Content-Length: 5000000\r\n\r\n")
        data, closed = _read_reply(sock, 3.0)
    assert data.startswith(b"HTTP/1.1 413") and closed, data[:200]


def test_idle_keep_alive_connection_is_closed_after_timeout_keep_alive(server):
    with socket.create_connection(_address(server), timeout=5) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
        start = time.monotonic()
        data, closed = _read_reply(sock, 4.0)
    assert data.startswith(b"HTTP/1.1 200") and closed
    assert time.monotonic() - start < 3.5  # TIMEOUT_KEEP_ALIVE=2, not uvicorn's default 5


def test_limit_concurrency_counts_requests_not_idle_connections(server):
    """LIMIT_CONCURRENCY=12 idle connections refuse nobody (issue 40 found that uvicorn's
    own limit counted them); 12 requests in flight do, with Retry-After."""
    with ExitStack() as stack:
        for _ in range(12):
            stack.enter_context(socket.create_connection(_address(server), timeout=5))
        time.sleep(0.2)
        with httpx.Client(base_url=server.url, timeout=10, trust_env=False) as c:
            assert c.get("/healthz").status_code == 200
            assert c.get("/readyz").status_code == 200
        for _ in range(12):  # bodies that stall: in flight until BODY_TIMEOUT_S=1
            sock = stack.enter_context(socket.create_connection(_address(server), timeout=5))
            sock.sendall(b"POST /act HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                         b"Authorization: Bearer " + KEY.encode() + b"\r\n"
                         b"Content-Length: 1000\r\n\r\n{")
        time.sleep(0.3)
        with httpx.Client(base_url=server.url, timeout=10, trust_env=False) as c:
            busy = c.get("/readyz")
    assert busy.status_code == 503 and "Retry-After" in busy.headers, busy.text
    time.sleep(1.2)
    with httpx.Client(base_url=server.url, timeout=10, trust_env=False) as c:
        assert c.get("/readyz").status_code == 200


# --------------------------------------------------------------------------- 4: /act vs videos
@pytest.mark.slow
def test_act_is_served_while_a_video_holds_the_only_pool_thread(server):
    video_body = {"rotation": {"euler": {"sequence": "zxz", "angles": [0.4, 0.6, -0.3]}},
                  "sequence": "zxz", "steps_per_stage": 100, "seed": 3}
    params = {"size": 240, "max_frames": 100}
    result: dict[str, object] = {}

    def render() -> None:
        with http(server) as c:
            start = time.monotonic()
            r = c.post("/episode/video", params=params, json=video_body)
            result.update(status=r.status_code, text=r.text[:300], end=time.monotonic(),
                          took=time.monotonic() - start)

    act = {"model": "rotate-z", "observation": [0.0] * 61, "desired_goal": GOAL}
    with http(server) as c:
        assert c.post("/act", json=act).status_code == 200
        worker = threading.Thread(target=render)
        worker.start()
        time.sleep(0.5)  # the video is running now (it takes seconds)
        second = c.post("/episode/video", params=params, json=video_body)
        acts: list[tuple[float, float, int]] = []  # (ended at, took, status)
        while worker.is_alive() and len(acts) < 40:
            start = time.monotonic()
            code = c.post("/act", json=act).status_code
            acts.append((time.monotonic(), time.monotonic() - start, code))
            time.sleep(0.05)
        worker.join(timeout=120)
    if result.get("status") == 503 and "rendering" in str(result.get("text")):
        pytest.skip("EGL cannot render here")
    assert result.get("status") == 200, result
    assert second.status_code == 503 and second.json()["error"]["code"] == "busy", second.text
    assert "Retry-After" in second.headers
    # only the calls that ended while the video still rendered say anything about it
    during = [(took, code) for ended, took, code in acts if ended < float(result["end"])]
    assert len(during) >= 3, "the video ended before /act was measured"
    codes = [code for _, code in during]
    assert set(codes) == {200}, codes
    latencies = sorted(took for took, _ in during)
    assert latencies[len(latencies) // 2] < 0.1, latencies


# --------------------------------------------------------------------------- 5, 6, 7: settings
def test_default_pool_threads_fit_a_128_core_host(monkeypatch, tmp_path):
    monkeypatch.setattr(service_config.os, "sched_getaffinity", lambda _: set(range(128)))
    monkeypatch.setattr(service_config, "CGROUP_ROOT", tmp_path)  # no quota
    assert Settings().pool_threads == 64
    assert Settings(workers=4).pool_threads == 32


@pytest.mark.parametrize(("files", "threads"), [
    ({"cpu.max": "150000 100000\n"}, 1),                  # cgroup v2, --cpus 1.5
    ({"cpu.max": "400000 100000\n"}, 4),
    ({"cpu.max": "max 100000\n"}, 16),                    # no quota: the cores
    ({"cpu/cpu.cfs_quota_us": "200000\n", "cpu/cpu.cfs_period_us": "100000\n"}, 2),  # v1
    ({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}, 16),
])
def test_default_pool_threads_follow_the_container_cpu_quota(monkeypatch, tmp_path, files,
                                                              threads):
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    monkeypatch.setattr(service_config.os, "sched_getaffinity", lambda _: set(range(16)))
    monkeypatch.setattr(service_config, "CGROUP_ROOT", tmp_path)
    assert Settings().pool_threads == threads


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.7", "service.example"])
def test_open_bind_without_api_key_is_refused(host):
    with pytest.raises(ValidationError, match="API_KEY") as info:
        Settings(host=host)
    assert "ALLOW_NO_AUTH" in str(info.value)
    assert Settings(host=host, api_key=KEY).host == host
    assert Settings(host=host, allow_no_auth=True).api_key is None


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_loopback_bind_needs_no_key(host):
    assert Settings(host=host).api_key is None


@pytest.mark.slow
def test_open_bind_refused_at_start_up_and_allowed_when_said(models_dir):
    env = {**_clean_env(), "MODELS_DIR": str(models_dir), "HOST": "0.0.0.0",
           "PORT": str(free_port())}
    try:
        done = subprocess.run([sys.executable, "-m", "service", "serve"], env=env,
                              capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail("the service started on 0.0.0.0 without API_KEY")
    assert done.returncode == 2, done.stderr
    assert "API_KEY" in done.stderr and "ALLOW_NO_AUTH" in done.stderr
    assert "Traceback" not in done.stderr
    with serve({"MODELS_DIR": str(models_dir), "HOST": "0.0.0.0", "ALLOW_NO_AUTH": "1",
                "API_KEY": ""}) as srv:
        assert httpx.get(srv.url + "/readyz", trust_env=False, timeout=10).status_code == 200
        time.sleep(0.2)
        assert "without API_KEY" in srv.log()


def _clean_env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k not in ("API_KEY", "ALLOW_NO_AUTH")}


@pytest.mark.parametrize("key", ["ключ-сервиса-0123456789", "caf\u00e9-0123456789abcdef",
                                 "spaced key 0123456789", "tab\tkey-0123456789"])
def test_api_key_that_no_header_can_carry_is_refused(key):
    with pytest.raises(ValidationError, match="ASCII"):
        Settings(api_key=key)


# --------------------------------------------------------------------------- 8: /readyz
def test_readyz_does_not_tell_the_models_path(tmp_path, caplog):
    secret = tmp_path / "private-models-location"
    with caplog.at_level(logging.WARNING, logger="service"), \
            TestClient(create_app(Settings(models_dir=secret))) as c:
        r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["error"]["code"] == "no_models"
    assert "private-models-location" not in r.text and str(tmp_path) not in r.text
    assert any("private-models-location" in rec.getMessage() for rec in caplog.records)


# --------------------------------------------------------------------------- 9: two for one axis
@pytest.fixture(scope="module")
def two_z_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("two-z")
    save_untrained(root / "rotate-x", "rotate-x", hidden=16, seed=0)
    save_untrained(root / "rotate-z-v1", "rotate-z", hidden=16, seed=1)
    save_untrained(root / "rotate-z-v2", "rotate-z", hidden=16, seed=2)
    return root


def test_two_folders_for_one_axis_serve_everything_else(two_z_dir):
    with TestClient(create_app(Settings(models_dir=two_z_dir))) as c:
        assert c.get("/readyz").status_code == 200
        listing = c.get("/models").json()
        assert [m["name"] for m in listing["models"]] == ["rotate-x", "rotate-z-v1",
                                                          "rotate-z-v2"]
        assert listing["primitives"] == {"x": "rotate-x"}
        assert "rotate-z-v1" in listing["unresolved"]["z"]
        assert "PRIMITIVES" in listing["unresolved"]["z"]
        act = {"model": "rotate-z-v2", "observation": [0.0] * 61, "desired_goal": GOAL}
        assert c.post("/act", json=act).status_code == 200
        yaw = c.post("/episode", json={"rotation": YAW, "steps_per_stage": 3})
        assert yaw.status_code == 422, yaw.text
        assert "PRIMITIVES" in yaw.json()["error"]["message"]
        about_x = c.post("/episode", json={"rotation": {"rotvec": [0.5, 0.0, 0.0]},
                                           "sequence": "xyx", "steps_per_stage": 3})
        assert about_x.status_code == 200, about_x.text
        assert {s["model"] for s in about_x.json()["stages"]} == {"rotate-x"}


def test_primitives_setting_picks_the_folder(two_z_dir, monkeypatch):
    monkeypatch.setenv("PRIMITIVES", "z=rotate-z-v2")
    settings = Settings(models_dir=two_z_dir)
    assert settings.primitives == {"z": "rotate-z-v2"}
    with TestClient(create_app(settings)) as c:
        listing = c.get("/models").json()
        assert listing["primitives"] == {"x": "rotate-x", "z": "rotate-z-v2"}
        assert listing["unresolved"] == {}
        yaw = c.post("/episode", json={"rotation": YAW, "steps_per_stage": 3})
        assert yaw.status_code == 200, yaw.text
        assert {s["model"] for s in yaw.json()["stages"]} == {"rotate-z-v2"}
    with TestClient(create_app(Settings(models_dir=two_z_dir,
                                        primitives={"z": "rotate-x"}))) as c:
        listing = c.get("/models").json()
        assert listing["primitives"] == {"x": "rotate-x"}
        assert "not a loaded primitive" in listing["unresolved"]["z"]


def test_models_names_the_chain_aware_variant_and_episodes_use_it(tmp_path):
    """/models says which model takes each axis's tilted stages; a chained episode that
    starts on an edge runs its z stage on it, and says so in the stage's record."""
    for name, seed in (("rotate-x", 0), ("rotate-z", 1), ("rotate-z-tilted", 2)):
        save_untrained(tmp_path / name, name, hidden=16, seed=seed)
    # measured surer than the (unmeasured) plain rotate-z from a tilted start: it runs those
    measure_as(tmp_path / "rotate-z-tilted", "z", TILTED_SURE)
    on_edge = {"rotvec": [0.8, 0.0, 0.0]}  # placed on an edge: the first z stage is tilted
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        listing = c.get("/models").json()
        assert listing["primitives"] == {"x": "rotate-x", "z": "rotate-z"}
        assert listing["tilted"] == {"z": "rotate-z-tilted"}
        r = c.post("/episode", json={"rotation": YAW, "initial": on_edge, "sequence": "zxz",
                                     "steps_per_stage": 3, "record": "summary"})
        assert r.status_code == 200, r.text
        assert r.json()["stages"][0]["model"] == "rotate-z-tilted"
    (tmp_path / "rotate-z" / "manifest.json").unlink()  # no plain z: the variant chains nothing
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        listing = c.get("/models").json()
        assert listing["primitives"] == {"x": "rotate-x"} and listing["tilted"] == {}
    # an end-to-end rotate-xyz takes the tilted stages of every axis without a variant
    save_untrained(tmp_path / "rotate-xyz", "rotate-xyz", hidden=16, seed=3)
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        assert c.get("/models").json()["tilted"] == {"x": "rotate-xyz"}


def test_models_names_the_hand_over_variant_and_later_stages_use_it(tmp_path):
    for name, seed in (("rotate-y", 0), ("rotate-z", 1), ("rotate-y-handover", 2)):
        save_untrained(tmp_path / name, name, hidden=16, seed=seed)
    # measured surer than the (unmeasured) plain rotate-y after a first stage: it runs those
    measure_as(tmp_path / "rotate-y-handover", "y",
               lambda ctx, tip, angle: 0.9 if ctx == "handover" else 0.3)
    zyz = {"euler": {"sequence": "zyz", "angles": [0.4, 1.0, -0.3]}}
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        listing = c.get("/models").json()
        assert listing["primitives"] == {"y": "rotate-y", "z": "rotate-z"}
        assert listing["handover"] == {"y": "rotate-y-handover"} and listing["tilted"] == {}
        for mode, y_model in (("auto", "rotate-y-handover"), ("plain", "rotate-y")):
            r = c.post("/episode", json={"rotation": zyz, "sequence": "zyz", "mode": "open_loop",
                                         "steps_per_stage": 3, "record": "summary",
                                         "tilted_stages": mode})
            assert r.status_code == 200, r.text
            assert [s["model"] for s in r.json()["stages"]] == ["rotate-z", y_model, "rotate-z"]
    (tmp_path / "rotate-y" / "manifest.json").unlink()  # no plain y: the variant chains nothing
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        assert c.get("/models").json()["handover"] == {}


# --------------------------------------------------------------------------- 11: the closed loop
def test_converge_with_one_primitive_fails_with_a_reason_not_a_422(tmp_path):
    save_untrained(tmp_path / "rotate-z", "rotate-z", hidden=16, seed=0)
    with TestClient(create_app(Settings(models_dir=tmp_path))) as c:
        # seed 0: after the first stage the re-plan needs an x stage over the tolerance
        r = c.post("/episode", json={"rotation": YAW, "mode": "converge",
                                     "steps_per_stage": 10, "seed": 0, "record": "summary"})
    assert r.status_code == 200, r.text
    record = r.json()
    assert not record["success"] and record["steps"] == 10 and len(record["stages"]) == 1
    assert record["reason"].startswith("re-plan after stage 1") and "primitive" in record["reason"]


# --------------------------------------------------------------------------- 12: the image's probes
@pytest.mark.slow
def test_healthcheck_asks_for_readiness_not_only_liveness(tmp_path):
    with serve({"MODELS_DIR": str(tmp_path / "no-models")}) as srv:
        env = {**_clean_env(), "PORT": srv.url.rsplit(":", 1)[1]}
        ready = subprocess.run([sys.executable, "-m", "service.healthcheck"], env=env,
                               capture_output=True, text=True, timeout=30)
        live = subprocess.run([sys.executable, "-m", "service.healthcheck", "--live"], env=env,
                              capture_output=True, text=True, timeout=30)
    assert ready.returncode == 1 and "503" in ready.stderr, ready.stderr
    assert live.returncode == 0, live.stderr


@pytest.mark.slow
def test_sigterm_stops_within_docker_stops_ten_seconds(models_dir):
    """A request still in flight (its body stalled) must not hold the shutdown past 10 s."""
    assert Settings().graceful_shutdown_s < 10
    with serve({"MODELS_DIR": str(models_dir), "BODY_TIMEOUT_S": "60"}) as srv, \
            socket.create_connection(_address(srv), timeout=5) as sock:
        sock.sendall(b"POST /decompose HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                     b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{")
        time.sleep(0.5)
        start = time.monotonic()
        srv.process.terminate()
        try:
            srv.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pytest.fail("still running 10 s after SIGTERM: docker stop would SIGKILL it")
        took = time.monotonic() - start
    # uvicorn re-raises the SIGTERM it handled once it has shut down: -15 is the clean exit
    assert srv.process.returncode in (0, -15) and took < 10, took
