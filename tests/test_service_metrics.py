"""``/metrics`` as Prometheus sees it: exact across uvicorn workers, bounded labels, episode series.

The first tests start ``python -m service`` with ``WORKERS=2`` on loopback (one server for the
module: each worker imports torch and MuJoCo) and talk to it over fresh TCP connections, so
requests and scrapes land on both workers the way a real scrape does. The rest use the app in
process (its own plain registry per ``create_app``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading
import time
import uuid
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from fastapi.testclient import TestClient
from prometheus_client.mmap_dict import MmapedDict, mmap_key
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.parser import text_string_to_metric_families

from service.app import create_app
from service.config import Settings
from service.testing import serve, write_models

# make test-fast leaves this module out: its server starts in ~6 s, each test reads /metrics
pytestmark = pytest.mark.slow

ROT = {"euler": {"sequence": "zxz", "angles": [0.4, 0.6, -0.3]}}
KEY = "metrics-test-key-8e3a61c5"  # random-looking: Settings refuses low-entropy keys
METHODS = {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE", "CONNECT", "other"}
STALE_PID = 4242424  # beyond any real pid: the files of an earlier start, to be wiped
DECOMPOSE_200 = {"method": "POST", "route": "/decompose", "status": "200"}

Series = dict[tuple[str, frozenset[tuple[str, str]]], float]


# --------------------------------------------------------------------------- helpers
def parse(text: str) -> Series:
    """Every sample of an exposition, keyed by (sample name, labels)."""
    out: Series = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def value(series: Series, name: str, **labels: str) -> float:
    """The sample with exactly these labels; 0 when the series does not exist (yet)."""
    return series.get((name, frozenset(labels.items())), 0.0)


def label_values(series: Series, name: str, label: str) -> set[str]:
    return {dict(lab)[label] for (n, lab) in series if n == name and label in dict(lab)}


def scrape(url: str, headers: dict[str, str] | None = None) -> tuple[Series, str]:
    """One scrape on a new connection (so it may land on any worker)."""
    r = httpx.get(url + "/metrics", headers=headers, timeout=30, trust_env=False)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    return parse(r.text), r.text


def post_decompose(url: str, n: int) -> None:
    """n concurrent POST /decompose, each on its own connection."""
    codes: list[int] = []

    def one() -> None:
        r = httpx.post(url + "/decompose", json={"target": ROT}, timeout=60, trust_env=False)
        codes.append(r.status_code)

    threads = [threading.Thread(target=one) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes == [200] * n, codes


def per_worker(metrics_dir: Path, name: str, labels: dict[str, str],
               prefix: str = "counter") -> dict[int, float]:
    """A series' value in each worker's own file (what that worker alone counted)."""
    out: dict[int, float] = {}
    for path in sorted(metrics_dir.glob(f"{prefix}_*.db")):
        pid = int(path.stem.rsplit("_", 1)[1])
        for family in MultiProcessCollector.merge([str(path)]):
            for s in family.samples:
                own = {k: v for k, v in s.labels.items() if k != "pid"}
                if s.name == name and own == labels:
                    out[pid] = out.get(pid, 0.0) + s.value
    return out


def worker_pids(series: Series) -> set[int]:
    return {int(p) for p in label_values(series, "process_start_time_seconds", "pid")}


def raw_request(url: str, method: str, path: str) -> bytes:
    """A request line no HTTP client library would send, over a plain socket."""
    parts = urlsplit(url)
    with socket.create_connection((parts.hostname, parts.port), timeout=30) as sock:
        sock.sendall(f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n"
                     "Content-Length: 0\r\n\r\n".encode())
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


# --------------------------------------------------------------------------- WORKERS=2
@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("metrics-models"))


@pytest.fixture(scope="module")
def metrics_dir(tmp_path_factory):
    """METRICS_DIR with a previous start's counter file in it, counting 1000 /decompose."""
    root = tmp_path_factory.mktemp("metrics-dir")
    stale = MmapedDict(str(root / f"counter_{STALE_PID}.db"))
    key = mmap_key("service_requests", "service_requests_total", list(DECOMPOSE_200),
                   list(DECOMPOSE_200.values()), "HTTP requests by method, route and status.")
    stale.write_value(key, 1000.0, 0.0)
    stale.close()
    (root / "keep.txt").write_text("not a metrics file: left alone")
    return root


@pytest.fixture(scope="module")
def server(models_dir, metrics_dir):
    env = {"MODELS_DIR": str(models_dir), "WORKERS": "2", "POOL_THREADS": "1",
           "QUEUE_SIZE": "8", "METRICS_DIR": str(metrics_dir), "LOG_LEVEL": "info"}
    with serve(env, startup_s=300) as srv:
        yield srv


@pytest.mark.slow
def test_request_counts_are_exact_and_never_decrease_across_workers(server, metrics_dir):
    sent, reads = 0, []
    deadline = time.monotonic() + 240
    while True:
        post_decompose(server.url, 12)
        sent += 12
        for _ in range(4):
            series, _ = scrape(server.url)
            count = value(series, "service_requests_total", **DECOMPOSE_200)
            assert count == sent, f"scrape {len(reads)}: {count} /decompose counted, {sent} sent"
            assert value(series, "service_request_duration_seconds_count",
                         route="/decompose") == sent
            reads.append(count)
        served = per_worker(metrics_dir, "service_requests_total", DECOMPOSE_200)
        if sent >= 36 and sum(1 for n in served.values() if n > 0) >= 2:
            break
        assert time.monotonic() < deadline, f"one worker took every request: {served}"
    assert reads == sorted(reads), reads
    assert sum(served.values()) == sent
    assert not (metrics_dir / f"counter_{STALE_PID}.db").exists(), "stale file not wiped"
    assert (metrics_dir / "keep.txt").exists(), "a file that is not ours was deleted"
    # process metrics for each live worker, told apart by pid
    series, _ = scrape(server.url)
    pids = worker_pids(series)
    assert len(pids) == 2, pids
    for pid in pids:
        assert value(series, "process_resident_memory_bytes", pid=str(pid)) > 10e6
        assert value(series, "process_open_fds", pid=str(pid)) > 0
    assert value(series, "service_models_loaded") == 4  # each worker loads 4: not summed


def test_odd_methods_and_random_paths_add_no_series(server):
    templates = {"/act", "/decompose", "/episode", "/episode/video", "/healthz", "/readyz",
                 "/models", "/metrics", "/docs", "/docs/oauth2-redirect", "/redoc",
                 "/openapi.json", "unmatched"}
    # one of each kind first: the 'other' method and 'unmatched' route may appear once
    for method, path in (("XMETHODwarm", "/nope"), ("XMETHODwarm", "/healthz"),
                         ("XMETHODwarm", "/decompose"), ("GET", "/nope"), ("POST", "/nope"),
                         ("get", "/healthz")):
        assert raw_request(server.url, method, path).startswith(b"HTTP/1.1 4")
    for _ in range(4):  # both workers have scraped and been scraped
        scrape(server.url)
    before, text_before = scrape(server.url)
    for i in range(40):
        tag = uuid.uuid4().hex
        raw_request(server.url, f"X{tag}", f"/nope/{tag}")
        raw_request(server.url, f"PROP{tag[:i % 8]}FIND", "/healthz")
        raw_request(server.url, "GET", f"/{tag}?q={tag}")
        raw_request(server.url, "POST", f"/models/{tag}")
    long_method = "X" * 8000
    assert raw_request(server.url, long_method, "/decompose").startswith(b"HTTP/1.1 4")
    after, text_after = scrape(server.url)
    assert set(after) == set(before), sorted(set(after) ^ set(before))[:5]
    assert len(text_after) < len(text_before) + 2000  # values grew, nothing else
    assert long_method not in text_after
    assert label_values(after, "service_requests_total", "method") <= METHODS
    assert label_values(after, "service_requests_total", "route") <= templates
    assert label_values(after, "service_request_duration_seconds_count", "route") <= templates


@pytest.mark.slow
def test_a_killed_worker_keeps_its_counts_and_leaves_no_live_gauges(server, metrics_dir):
    """SIGKILL a worker mid-episode: its counts stay, its in-flight and pool gauges go."""
    post_decompose(server.url, 6)
    before, _ = scrape(server.url)
    counted = value(before, "service_requests_total", **DECOMPOSE_200)
    assert counted >= 6
    body = {"rotation": ROT, "steps_per_stage": 200, "record": "summary"}

    def run(seed: int) -> None:
        with contextlib.suppress(httpx.HTTPError):  # the killed worker's connections drop
            httpx.post(server.url + "/episode", json={**body, "seed": seed}, timeout=120,
                       trust_env=False)

    threads = [threading.Thread(target=run, args=(s,), daemon=True) for s in range(6)]
    for t in threads:
        t.start()
    victim = None
    deadline = time.monotonic() + 60
    while victim is None and time.monotonic() < deadline:
        busy = per_worker(metrics_dir, "service_pool_jobs", {}, prefix="gauge_livesum")
        victim = next((pid for pid, n in busy.items() if n > 0), None)
        time.sleep(0.05)
    assert victim is not None, "no worker was ever running an episode"
    os.kill(victim, signal.SIGKILL)
    deadline = time.monotonic() + 240
    while True:
        series, _ = scrape(server.url)
        assert value(series, "service_requests_total", **DECOMPOSE_200) == counted
        gone = (victim not in worker_pids(series)
                and not list(metrics_dir.glob(f"gauge_live*_{victim}.db")))
        if gone and all(not t.is_alive() for t in threads):
            break
        assert time.monotonic() < deadline, "the dead worker's live gauges were never dropped"
        time.sleep(0.2)
    series, _ = scrape(server.url)
    assert value(series, "service_in_flight_requests") == 1  # this scrape, nothing stale
    assert value(series, "service_pool_jobs") == 0
    assert value(series, "service_requests_total", **DECOMPOSE_200) == counted


# --------------------------------------------------------------------------- in process
@pytest.fixture(scope="module")
def inproc_models(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("metrics-inproc"))


def app_for(models_dir: Path, **overrides: object):
    base: dict[str, object] = dict(models_dir=models_dir, pool_threads=1, queue_size=4,
                                   max_steps_per_stage=20)
    return create_app(Settings(**{**base, **overrides}))


def test_episode_series_by_policy_mode_axis_and_angle_error(inproc_models):
    with TestClient(app_for(inproc_models)) as c:
        records = []
        for body in ({"rotation": ROT, "steps_per_stage": 4, "seed": 1},
                     {"rotation": ROT, "steps_per_stage": 4, "seed": 2, "mode": "open_loop"},
                     {"rotation": ROT, "steps_per_stage": 4, "seed": 3, "policy": "rotate-xyz"}):
            r = c.post("/episode", json={**body, "record": "summary"})
            assert r.status_code == 200, r.text
            records.append((body.get("policy", "chained"), body.get("mode", "converge"),
                            r.json()))
        series = parse(c.get("/metrics").text)
    for policy, mode, rec in records:
        assert value(series, "service_episodes_total", policy=policy, mode=mode) == 1
        assert value(series, "service_episode_successes_total", policy=policy,
                     mode=mode) == int(rec["success"])
        assert value(series, "service_episode_angle_error_radians_count", policy=policy,
                     mode=mode) == 1
        assert value(series, "service_episode_angle_error_radians_sum", policy=policy,
                     mode=mode) == pytest.approx(rec["angle_error"])
        below = value(series, "service_episode_angle_error_radians_bucket", policy=policy,
                      mode=mode, le="0.1")
        assert below == int(rec["angle_error"] <= 0.1)
    chained = [s for _, _, rec in records[:2] for s in rec["stages"]]
    for axis in ("x", "y", "z"):
        mine = [s for s in chained if s["axis"] == axis]
        assert value(series, "service_stages_total", axis=axis) == len(mine)
        assert value(series, "service_stage_successes_total", axis=axis) == sum(
            s["success"] for s in mine)
    assert label_values(series, "service_stages_total", "axis") <= {"x", "y", "z"}


def test_unknown_policy_mode_and_axis_map_to_other(inproc_models):
    with TestClient(app_for(inproc_models)) as c:
        metrics = c.app.state.metrics
        metrics.observe_episode("no-such-model", "sideways", {
            "success": True, "angle_error": 0.01, "stages": [{"axis": "w", "success": True}]})
        series = parse(c.get("/metrics").text)
    assert value(series, "service_episodes_total", policy="other", mode="other") == 1
    assert value(series, "service_stages_total", axis="other") == 1
    assert value(series, "service_stage_successes_total", axis="other") == 1
    assert label_values(series, "service_episodes_total", "policy") == {
        "chained", "rotate-xyz", "other"}  # the zero series of start-up, and this one


def test_plain_registry_has_process_metrics(inproc_models):
    with TestClient(app_for(inproc_models)) as c:
        series = parse(c.get("/metrics").text)
    assert value(series, "process_resident_memory_bytes") > 10e6
    assert value(series, "process_cpu_seconds_total") > 0
    assert value(series, "process_open_fds") > 0
    assert value(series, "process_start_time_seconds") > 0
    assert not [n for n, _ in series if n.endswith("_created")]  # same series as before


def test_refused_requests_are_labelled_by_route_template(inproc_models):
    with TestClient(app_for(inproc_models, api_key=KEY)) as c:
        assert c.post("/episode", json={}).status_code == 401
        assert c.get(f"/nope/{uuid.uuid4().hex}").status_code == 401
        series = parse(c.get("/metrics", headers={"Authorization": f"Bearer {KEY}"}).text)
    assert value(series, "service_requests_total", method="POST", route="/episode",
                 status="401") == 1
    assert value(series, "service_requests_total", method="GET", route="unmatched",
                 status="401") == 1


@pytest.mark.parametrize("public", [False, True])
def test_metrics_auth_is_a_setting(inproc_models, public):
    with TestClient(app_for(inproc_models, api_key=KEY, metrics_public=public)) as c:
        r = c.get("/metrics")
        assert r.status_code == (200 if public else 401)
        assert c.get("/metrics", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
        assert c.get("/models").status_code == 401  # only /metrics is opened


def test_multiprocess_dir_is_per_start_and_wiped(tmp_path, monkeypatch):
    from service.metrics_dir import MULTIPROC_ENV, multiprocess_dir

    monkeypatch.delenv(MULTIPROC_ENV, raising=False)
    with multiprocess_dir(1, None) as path:
        assert path is None and MULTIPROC_ENV not in os.environ
    with multiprocess_dir(2, None) as path:
        assert path is not None and path.is_dir() and not list(path.iterdir())
        assert os.environ[MULTIPROC_ENV] == str(path)
        (path / "counter_1.db").write_bytes(b"x")
    assert not path.exists() and MULTIPROC_ENV not in os.environ  # a temporary one goes
    given = tmp_path / "mp"
    given.mkdir()
    for name in ("counter_7.db", "gauge_livesum_7.db", "histogram_7.db", "notes.txt"):
        (given / name).write_bytes(b"x")
    with multiprocess_dir(3, given) as path:
        assert path == given and sorted(p.name for p in given.iterdir()) == ["notes.txt"]
    assert given.is_dir()  # an operator's directory stays
    monkeypatch.setenv(MULTIPROC_ENV, str(given))
    with multiprocess_dir(1, None) as path:  # one worker: plain registry, whatever was set
        assert path is None and MULTIPROC_ENV not in os.environ

