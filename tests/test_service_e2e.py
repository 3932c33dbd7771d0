"""The service as deployed: ``python -m service`` in its own process on 127.0.0.1.

One server for the module (start-up imports torch and MuJoCo: seconds), with a
small pool (2 threads, 1 queued job) so saturation and 503s are easy to reach.
"""

from __future__ import annotations

import json
import statistics
import threading
from dataclasses import replace

import httpx
import numpy as np
import pytest

from service.client import Client, ServiceError, quaternion
from service.remote_eval import HttpEpisodeRunner, local_record
from service.testing import healthz_while, serve, write_models
from trainer.chain.executor import Executor
from trainer.chain.request import EpisodeRequest
from trainer.policy import Policy

ROT = {"euler": {"sequence": "zxz", "angles": [0.4, 0.6, -0.3]}}
Q = [0.8, 0.1, -0.3, 0.5]
NAMES = ("rotate-x", "rotate-y", "rotate-z", "rotate-xyz")


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("e2e-models"), broken=True)


@pytest.fixture(scope="module")
def server(models_dir):
    env = {"MODELS_DIR": str(models_dir), "POOL_THREADS": "2", "QUEUE_SIZE": "1",
           "RETRY_AFTER_S": "1", "LOG_LEVEL": "info"}
    with serve(env) as srv:
        yield srv


@pytest.fixture(scope="module")
def executor(models_dir):
    return Executor({n: Policy.load(models_dir / n) for n in NAMES})


def http(server) -> httpx.Client:
    return httpx.Client(base_url=server.url, timeout=60, trust_env=False)


@pytest.mark.slow
def test_decompose_act_episode_over_http(server):
    with http(server) as c:
        assert c.get("/readyz").json()["models"] == 4
        dec = c.post("/decompose", json={"target": ROT}).json()
        assert dec["n_rotations"] == 3 and dec["recomposition_error"] < 1e-9
        act = c.post("/act", json={"model": "rotate-y", "observation": [[0.0] * 61] * 2,
                                   "desired_goal": [[0, 0, 0, 1, 0, 0, 0]] * 2}).json()
        assert np.shape(act["action"]) == (2, 20)
        body = {"rotation": ROT, "steps_per_stage": 6, "seed": 11}
        first = c.post("/episode", json=body).json()
        again = c.post("/episode", json=body).json()
        first.pop("elapsed_s"), again.pop("elapsed_s")
        assert first == again and len(first["trajectory"]["quaternion"]) == first["steps"] + 1
        bad = c.post("/episode", json={**body, "policy": "nope"})
        assert bad.status_code == 422 and bad.json()["error"]["field"] == "policy"


def test_tampered_model_refused_with_a_log_line(server):
    with http(server) as c:
        names = [m["name"] for m in c.get("/models").json()["models"]]
    assert "tampered" not in names and len(names) == 4
    assert "refusing model tampered" in server.log()


def test_client_episode_equals_in_process_executor(server, executor):
    with Client(server.url) as client:
        served = client.episode(rotation=quaternion(*Q), seed=5, steps_per_stage=8,
                                record="full", sequence="zyz")
        with pytest.raises(ServiceError) as info:
            client.episode(rotation=Q, steps_per_stage=10_000)
    assert info.value.status == 422 and info.value.field == "steps_per_stage"
    # the client leaves mode to the server, whose default is converge (the trainer's
    # EpisodeRequest keeps the paper's open loop)
    local = executor.run(EpisodeRequest(rotation=Q, seed=5, steps_per_stage=8, record="full",
                                        sequence="zyz", mode="converge"))
    assert local_record(dict(served)) == local.to_dict()


def test_remote_runner_retries_through_503_and_matches_run_batch(server, executor):
    requests = [EpisodeRequest(rotation=Q, seed=s, steps_per_stage=15, record="summary")
                for s in range(6)]
    before = _metric(server, "service_rejected_total")
    runner = HttpEpisodeRunner(server.url, concurrency=6, retry_deadline=120)
    try:
        remote = runner(requests)
    finally:
        runner.close()
    assert _metric(server, "service_rejected_total") > before, "no 503 was provoked"
    assert remote == [r.to_dict() for r in executor.run_batch(requests)]


def test_perturbation_and_rules_travel_over_http(server, executor):
    """A perturbed request with its own rules gives over HTTP (the runner, and the client's
    own keywords) the record the executor gives in process, and not the nominal one."""
    req = EpisodeRequest(rotation=Q, seed=4, steps_per_stage=12, record="summary",
                         mode="converge", perturbation={"delay_steps": 1, "action_std": 0.1},
                         rules={"stage_hold_steps": 2})
    local = executor.run(req).to_dict()
    assert local != executor.run(replace(req, perturbation=None, rules=None)).to_dict()
    runner = HttpEpisodeRunner(server.url, concurrency=1, retry_deadline=120)
    try:
        assert runner([req]) == [local]
    finally:
        runner.close()
    with Client(server.url, retry_deadline=120) as client:
        got = client.episode(rotation=quaternion(*Q), seed=4, steps_per_stage=12,
                             record="summary", mode="converge", sequence="auto",
                             tilted_stages="auto",
                             perturbation={"delay_steps": 1, "action_std": 0.1},
                             rules={"stage_hold_steps": 2})
    assert local_record(dict(got)) == local


@pytest.mark.slow
def test_paper_tables_over_http_equal_the_local_run(server, executor, tmp_path):
    from service.__main__ import main
    from service.remote_eval import remote_models
    from trainer.evaluation.journal import read_rows
    from trainer.evaluation.paper_tables import CASES, run_paper_tables

    out = tmp_path / "remote"
    rc = main(["paper-tables", "--url", server.url, "--limit", "1", "--steps-per-stage", "2",
               "--workers", "3", "--chunk", "4", "--out", str(out), "--no-progress"])
    assert rc == 0
    remote = json.loads((out / "paper_tables.json").read_text())
    remote["cases"] = read_rows(out / CASES)
    assert remote["meta"]["backend"] == "http" and "tampered" not in remote["meta"]["models"]
    with Client(server.url) as client:
        models = remote_models(client)
    local = run_paper_tables(models, lambda reqs: [r.to_dict() for r in executor.run_batch(reqs)],
                             tmp_path / "local", limit=1, steps_per_stage=2, progress=False)
    assert remote["cases"] == local["cases"] and remote["tables"] == local["tables"]


def test_remote_paper_tables_refuse_an_unknown_row_before_any_request(capsys):
    from service.__main__ import main

    with pytest.raises(SystemExit) as exc:  # no server: refused while parsing
        main(["paper-tables", "--url", "http://127.0.0.1:9", "--rows", "open,best"])
    assert exc.value.code == 2
    assert "--rows takes some of" in capsys.readouterr().err


@pytest.mark.slow
def test_healthz_is_fast_while_the_pool_is_saturated(server):
    body = {"rotation": ROT, "steps_per_stage": 150, "record": "summary"}
    codes: list[int] = []

    def run(seed: int) -> None:
        with http(server) as c:
            codes.append(c.post("/episode", json={**body, "seed": seed}).status_code)

    busy: list[float] = []

    def sample(i: int) -> None:
        if i % 5 == 0:
            busy.append(_metric(server, "service_pool_jobs"))

    latencies = healthz_while(server, [threading.Thread(target=run, args=(s,)) for s in range(3)],
                              each=sample)
    assert codes == [200, 200, 200]
    assert max(busy) >= 2, "the pool was never saturated during the measurement"
    latencies.sort()
    p90 = latencies[int(0.9 * (len(latencies) - 1))]
    assert len(latencies) >= 10
    summary = (f"/healthz while saturated: median {statistics.median(latencies) * 1e3:.1f} ms, "
               f"p90 {p90 * 1e3:.1f} ms, max {latencies[-1] * 1e3:.1f} ms")
    # p90, not max: on a shared 2-core box the OS may preempt the server for a slice;
    # an episode on the event loop instead would hold /healthz for whole seconds.
    assert p90 < 0.05, summary
    assert latencies[-1] < 0.25, summary


def _metric(server, name: str) -> float:
    text = httpx.get(server.url + "/metrics", trust_env=False, timeout=10).text
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"{name} not in /metrics")
