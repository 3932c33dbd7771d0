"""Every endpoint through FastAPI's TestClient, with every class of bad input.

The models are real (untrained) checkpoints; one tampered copy must be refused
at start-up while the others serve. Episodes use a handful of steps per stage.
"""

from __future__ import annotations

import io
import json
import logging
import math

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from stage_tables import TILTED_SURE, measure_as

from service.app import create_app
from service.config import Settings
from service.rotation import Rotation
from service.testing import write_models
from trainer.chain.executor import Executor
from trainer.chain.request import EpisodeRequest
from trainer.evaluation.held_out import record_evaluation
from trainer.policy import Policy, read_manifest

STEPS = 5
KEY = "api-test-key-4f9c2e7b1d"  # random-looking: Settings refuses low-entropy keys
ROT = {"euler": {"sequence": "zxz", "angles": [0.4, 0.6, -0.3]}}


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    root = write_models(tmp_path_factory.mktemp("service-models"), broken=True)
    sha = read_manifest(root / "rotate-x")["sha256"]
    record_evaluation(root / "rotate-x", {"task": "rotate-x", "success_rate": 0.25,
                                          "episodes": 4, "sha256": sha})
    measure_as(root / "rotate-xyz", "xyz", TILTED_SURE)  # "auto" may run tilted stages on it
    return root


def settings_for(models_dir, **overrides) -> Settings:
    base = dict(models_dir=models_dir, pool_threads=2, queue_size=8, max_batch=8,
                max_steps_per_stage=20, max_body_bytes=64_000, video_max_size=128,
                video_max_frames=12)
    return Settings(**{**base, **overrides})


@pytest.fixture(scope="module")
def client(models_dir):
    with TestClient(create_app(settings_for(models_dir))) as c:
        yield c


def err(response) -> dict:
    body = response.json()
    assert set(body) == {"error"}, body
    assert set(body["error"]) == {"code", "message", "field"}, body
    assert "Traceback" not in response.text
    return body["error"]


def episode_body(**kw) -> dict:
    return {"rotation": ROT, "steps_per_stage": STEPS, "seed": 7, **kw}


# --------------------------------------------------------------------------- health, models
def test_health_and_ready(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready == {"status": "ready", "models": 4, "pool_threads": 2}


def test_not_ready_without_models(tmp_path):
    with TestClient(create_app(settings_for(tmp_path / "none"))) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and err(r)["code"] == "no_models"
        assert "Retry-After" in r.headers
        assert c.get("/healthz").status_code == 200


def test_models_lists_good_ones_and_refuses_tampered(models_dir, caplog):
    with caplog.at_level(logging.ERROR, logger="service.models"), \
            TestClient(create_app(settings_for(models_dir))) as c:
        models = {m["name"]: m for m in c.get("/models").json()["models"]}
    assert sorted(models) == ["rotate-x", "rotate-xyz", "rotate-y", "rotate-z"]
    assert any("refusing model tampered" in r.getMessage() and "sha256" in r.getMessage()
               for r in caplog.records)
    x = models["rotate-x"]
    assert x["task"] == "rotate-x" and x["axis"] == "x" and x["env_steps"] == 0
    assert x["success"] == 0.25 and x["evaluated_episodes"] == 4 and x["untrained"]
    assert x["sha256"] == read_manifest(models_dir / "rotate-x")["sha256"]
    assert {"mujoco", "torch"} <= set(x["versions"])
    assert models["rotate-z"]["success"] is None


# --------------------------------------------------------------------------- /decompose
def test_decompose_euler(client):
    r = client.post("/decompose", json={"target": ROT})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["sequence"] == "zxz" and out["n_rotations"] == 3
    assert np.allclose(out["angles"], [0.4, 0.6, -0.3])
    assert [s["axis"] for s in out["stages"]] == ["z", "x", "z"]
    assert out["recomposition_error"] < 1e-9 and out["elapsed_s"] >= 0
    assert np.allclose(np.abs(out["stages"][-1]["goal"]), np.abs(out["target"]))


def test_decompose_every_rotation_form_agrees(client):
    from scipy.spatial.transform import Rotation as R

    rot = R.from_euler("zxz", [0.4, 0.6, -0.3])
    forms = [
        ROT,
        {"euler": {"sequence": "zxz", "angles": np.degrees([0.4, 0.6, -0.3]).tolist(),
                   "degrees": True}},
        {"quaternion": (3.0 * rot.as_quat(scalar_first=True)).tolist()},  # normalised by server
        {"rotvec": rot.as_rotvec().tolist()},
        {"matrix": rot.as_matrix().tolist()},
    ]
    angles = [client.post("/decompose", json={"target": f}).json()["angles"] for f in forms]
    for a in angles[1:]:
        assert np.allclose(a, angles[0], atol=1e-9)


def test_decompose_davenport_auto_split(client):
    dav = client.post("/decompose", json={"target": ROT, "axes": ["z", [1, 0, 0], "z"]}).json()
    assert dav["sequence"] == "davenport" and dav["recomposition_error"] < 1e-9
    auto = client.post("/decompose", json={"target": {"rotvec": [0, 0, 0.5]},
                                           "sequence": "auto"}).json()
    assert auto["n_rotations"] == 1 and auto["sequence"] in ("zxz", "zyz")
    big = {"target": {"rotvec": [0, 0, 2.5]}, "split_large": True}
    split = client.post("/decompose", json=big).json()
    assert [round(s["angle"], 6) for s in split["stages"]] == [round(math.pi / 2, 6),
                                                                round(2.5 - math.pi / 2, 6)]
    rel = client.post("/decompose", json={"target": ROT, "initial": ROT}).json()
    assert rel["n_rotations"] == 0 and rel["stages"] == []


BAD_DECOMPOSE = [
    ({"target": {"quaternion": [0, 0, 0, 0]}}, "target.quaternion", "zero"),
    ({"target": {"quaternion": [1, 0, 0]}}, "target.quaternion", "4"),
    ({"target": {"quaternion": [1, 0, 0, 0, 0]}}, "target.quaternion", "4"),
    ({"target": {"quaternion": [1, "a", 0, 0]}}, "target.quaternion[1]", "number"),
    ({"target": {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}}, "target.matrix", "orthonormal"),
    ({"target": {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}, "target.matrix", "determinant"),
    ({"target": {"matrix": [[1, 0, 0], [0, 1, 0]]}}, "target.matrix", "3"),
    ({"target": {"euler": {"sequence": "abc", "angles": [0, 0, 0]}}}, "target.euler.sequence",
     "'zxz'"),
    ({"target": {"euler": {"sequence": "xxy", "angles": [0, 0, 0]}}}, "target.euler.sequence",
     "'zxz'"),
    ({"target": {"euler": {"sequence": "xYz", "angles": [0, 0, 0]}}}, "target.euler.sequence",
     "'XYZ'"),
    ({"target": {"euler": {"sequence": "xyz", "angles": [0, 0]}}}, "target.euler.angles", "3"),
    ({"target": {"rotvec": [0, 0, 1e9]}}, "target.rotvec[2]", "less than or equal"),
    ({"target": {"rotvec": [0, 0, 1], "quaternion": [1, 0, 0, 0]}}, "target", "exactly one"),
    ({"target": {}}, "target", "exactly one"),
    ({"target": {"quat": [1, 0, 0, 0]}}, "target.quat", "unknown"),
    ({}, "target", "required"),
    ({"target": ROT, "sequence": "abc"}, "sequence", "zxz"),
    ({"target": ROT, "sequence": "ZXZ"}, "sequence", "zxz"),
    ({"target": ROT, "axes": [[1, 0, 0], [1, 1, 0], [0, 0, 1]]}, "axes", "orthogonal"),
    ({"target": ROT, "axes": [[0, 0, 0], [0, 1, 0], [1, 0, 0]]}, "axes", "zero"),
    ({"target": ROT, "axes": [[1, 0, 0], [0, 1, 0]]}, "axes", "3"),
    ({"target": ROT, "sequence": "davenport"}, None, "needs axes"),
    ({"target": ROT, "sequence": "zxz", "axes": ["z", "x", "z"]}, None, "either"),
    ({"target": ROT, "split_large": "yes"}, "split_large", "boolean"),
    ({"target": ROT, "seeed": 1}, "seeed", "unknown"),
]


@pytest.mark.parametrize(("body", "field", "words"), BAD_DECOMPOSE)
def test_decompose_bad_input(client, body, field, words):
    r = client.post("/decompose", json=body)
    assert r.status_code == 422, r.text
    e = err(r)
    assert e["field"] == field
    assert words.lower() in e["message"].lower(), e["message"]


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_numbers_refused(client, literal):
    raw = '{"target": {"quaternion": [' + literal + ', 0, 0, 1]}}'
    r = client.post("/decompose", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and err(r)["field"] == "target.quaternion[0]"


# --------------------------------------------------------------------------- transport-level
def test_malformed_json(client):
    r = client.post("/episode", content=b'{"rotation": ', headers={"content-type":
                                                                   "application/json"})
    assert r.status_code == 400 and err(r)["code"] == "malformed_json"


@pytest.mark.parametrize("content_type", [None, "text/plain", "application/x-www-form-urlencoded"])
def test_wrong_content_type(client, content_type):
    headers = {"content-type": content_type} if content_type else {}
    r = client.post("/decompose", content=json.dumps({"target": ROT}), headers=headers)
    assert r.status_code == 415 and err(r)["code"] == "unsupported_media_type"


def test_body_too_large(client):
    big = {"target": ROT, "pad": "x" * 70_000}
    r = client.post("/decompose", json=big)
    assert r.status_code == 413 and err(r)["code"] == "body_too_large"

    def chunks():  # no Content-Length: the limit is counted while reading
        for _ in range(20):
            yield b" " * 4000
        yield json.dumps({"target": ROT}).encode()

    r = client.post("/decompose", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_unknown_path_and_method(client):
    r = client.get("/nope")
    assert r.status_code == 404 and err(r)["code"] == "not_found"
    r = client.get("/decompose")
    assert r.status_code == 405 and err(r)["code"] == "method_not_allowed"


# --------------------------------------------------------------------------- /act
def test_act_single_and_batch_match_policy(client, models_dir):
    policy = Policy.load(models_dir / "rotate-z")
    rng = np.random.default_rng(0)
    obs, goal = rng.normal(size=(3, 61)), rng.normal(size=(3, 7))
    one = client.post("/act", json={"model": "rotate-z", "observation": obs[0].tolist(),
                                    "desired_goal": goal[0].tolist()}).json()
    assert one["model"] == "rotate-z" and one["sha256"] == policy.sha256
    assert one["action"] == policy.act(obs[0], goal[0]).tolist()
    batch = client.post("/act", json={"model": "rotate-z", "observation": obs.tolist(),
                                      "desired_goal": goal.tolist()}).json()
    assert np.shape(batch["action"]) == (3, 20)
    assert batch["action"] == policy.act(obs, goal).tolist()


OBS, GOAL = [0.0] * 61, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
BAD_ACT = [
    ({"model": "rotate-q", "observation": OBS, "desired_goal": GOAL}, "model", "not loaded"),
    ({"model": "tampered", "observation": OBS, "desired_goal": GOAL}, "model", "not loaded"),
    ({"model": "rotate-z", "observation": OBS[:60], "desired_goal": GOAL}, "observation", "61"),
    ({"model": "rotate-z", "observation": OBS, "desired_goal": GOAL[:4]}, "desired_goal", "7"),
    ({"model": "rotate-z", "observation": [], "desired_goal": GOAL}, "observation", "61"),
    ({"model": "rotate-z", "observation": [OBS, OBS[:3]], "desired_goal": [GOAL, GOAL]},
     "observation", "row 1"),
    ({"model": "rotate-z", "observation": [OBS] * 3, "desired_goal": [GOAL] * 2},
     "desired_goal", "rows"),
    ({"model": "rotate-z", "observation": [OBS] * 2, "desired_goal": GOAL}, "desired_goal",
     "both"),
    ({"model": "rotate-z", "observation": [OBS] * 9, "desired_goal": [GOAL] * 9}, "observation",
     "MAX_BATCH"),
    ({"model": "rotate-z", "observation": OBS}, "desired_goal", "required"),
]


@pytest.mark.parametrize(("body", "field", "words"), BAD_ACT)
def test_act_bad_input(client, body, field, words):
    r = client.post("/act", json=body)
    assert r.status_code == 422, r.text
    e = err(r)
    assert e["field"] == field and words.lower() in e["message"].lower(), e


# --------------------------------------------------------------------------- /episode
def test_episode_runs_and_is_deterministic(client):
    a = client.post("/episode", json=episode_body()).json()
    b = client.post("/episode", json=episode_body()).json()
    assert a.pop("elapsed_s") >= 0 and b.pop("elapsed_s") >= 0
    assert a == b  # bit for bit, trajectory included
    assert a["seed"] == 7 and a["steps"] <= 3 * STEPS
    # the default is converge, the best measured; the paper's open loop on request
    explicit = client.post("/episode", json=episode_body(mode="converge")).json()
    assert {**explicit, "elapsed_s": 0} == {**a, "elapsed_s": 0}
    paper = client.post("/episode", json=episode_body(mode="open_loop")).json()
    assert paper["steps"] == STEPS * len(paper["stages"]) and paper["stages"] != a["stages"]
    assert len(a["trajectory"]["quaternion"]) == a["steps"] + 1
    assert np.shape(a["trajectory"]["position"]) == (a["steps"] + 1, 3)
    assert set(a["models"]) == {s["model"] for s in a["stages"]}
    other = client.post("/episode", json=episode_body(seed=8)).json()
    assert other["trajectory"] != a["trajectory"]


def test_episode_matches_in_process_executor(client, models_dir):
    names = ("rotate-x", "rotate-y", "rotate-z", "rotate-xyz")
    executor = Executor({n: Policy.load(models_dir / n) for n in names})
    body = episode_body(sequence="zyz", record="full", split_large=True)
    served = client.post("/episode", json=body).json()
    served.pop("elapsed_s")
    quat = Rotation.model_validate(ROT).to_quaternion().tolist()  # what the server runs
    local = executor.run(EpisodeRequest(rotation=quat, sequence="zyz", record="full",
                                        split_large=True, steps_per_stage=STEPS, seed=7,
                                        mode="converge", tilted_stages="aware"))  # defaults
    assert served == local.to_dict()


def test_episode_defaults_to_the_best_measured_chain(client):
    """No sequence, no tilted_stages: z-y-z, its tilted stages off the end-to-end model
    though rotate-xyz is loaded and measured surer of them; each default still yields to a
    request that names another."""
    on_edge = {"rotvec": [0.8, 0.0, 0.0]}  # a tilted start: "auto" hands it to rotate-xyz
    body = episode_body(initial=on_edge, budget=12 * STEPS, record="summary")
    served = client.post("/episode", json=body).json()
    assert served["sequence"] == "zyz" and len(served["stages"]) > 3
    assert "rotate-z" in served["models"] and "rotate-xyz" not in served["models"]
    assert client.get("/models").json()["tilted"].get("z") == "rotate-xyz"
    auto = client.post("/episode", json={**body, "tilted_stages": "auto"}).json()
    assert auto["stages"][0]["model"] == "rotate-xyz"
    assert client.post("/episode", json={**body, "sequence": "zxz"}).json()["sequence"] == "zxz"


def test_episode_records_and_policies(client):
    summary = client.post("/episode", json=episode_body(record="summary")).json()
    assert summary["trajectory"] is None
    full = client.post("/episode", json=episode_body(record="full")).json()
    t = full["steps"] + 1
    assert np.shape(full["trajectory"]["observation"]) == (t, 61)
    assert np.shape(full["trajectory"]["action"]) == (t - 1, 20)
    e2e = client.post("/episode", json=episode_body(policy="rotate-xyz", budget=6)).json()
    assert e2e["sequence"] == "end-to-end" and e2e["steps"] <= 6
    assert [s["model"] for s in e2e["stages"]] == ["rotate-xyz"]
    converged = client.post("/episode", json=episode_body(mode="converge")).json()
    assert converged["steps"] <= 3 * STEPS
    absolute = client.post("/episode", json={"target": ROT, "steps_per_stage": STEPS,
                                             "initial": {"quaternion": [1, 0, 0, 0]}}).json()
    assert absolute["stages"] and absolute["sequence"] in ("zxz", "zyz", "xyx", "xzx", "yxy",
                                                           "yzy")
    dav = client.post("/episode", json=episode_body(axes=["z", "x", "z"])).json()
    assert dav["sequence"] == "davenport"
    # accepted; which stages start tilted is the executor's
    for who in ("plain", "aware", "rotate-xyz"):
        assert client.post("/episode", json=episode_body(tilted_stages=who)).status_code == 200


BAD_EPISODE = [
    (episode_body(policy="nope"), "policy", "unknown model"),
    (episode_body(steps_per_stage=21), "steps_per_stage", "MAX_STEPS_PER_STAGE"),
    (episode_body(steps_per_stage=0), "steps_per_stage", "greater than"),
    (episode_body(steps_per_stage=5.0), "steps_per_stage", "integer"),
    (episode_body(budget=61), "budget", "MAX_STEPS_PER_STAGE"),
    (episode_body(seed=-1), "seed", "greater than"),
    (episode_body(seed=True), "seed", "integer"),
    (episode_body(mode="sideways"), "mode", "open_loop"),
    (episode_body(record="all"), "record", "summary"),
    (episode_body(tilted_stages="nope"), "tilted_stages", "not a loaded model"),
    (episode_body(tilted_stages="rotate-z"), "tilted_stages", "one-axis model"),
    (episode_body(tilted_stages=""), "tilted_stages", "at least 1"),
    (episode_body(sequence="abc"), "sequence", "zxz"),
    (episode_body(sequence="davenport"), "sequence", "auto"),
    (episode_body(sequence="zyz", axes=["z", "x", "z"]), "sequence", "davenport"),
    (episode_body(axes=[[1, 0, 0], [1, 1, 0], [0, 0, 1]]), "axes", "orthogonal"),
    (episode_body(axes=[[0, 0, 1], [1, 1, 0], [0, 0, 1]]), "axes", "no primitive"),
    (episode_body(target=ROT), None, "exactly one"),
    ({"steps_per_stage": STEPS}, None, "exactly one"),
    (episode_body(initial={"quaternion": [0, 0, 0, 0]}), "initial.quaternion", "zero"),
    (episode_body(rotation={"matrix": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}), "rotation.matrix",
     "orthonormal"),
]


@pytest.mark.parametrize(("body", "field", "words"), BAD_EPISODE)
def test_episode_bad_input(client, body, field, words):
    r = client.post("/episode", json=body)
    assert r.status_code == 422, r.text
    e = err(r)
    assert e["field"] == field and words.lower() in e["message"].lower(), e


def test_the_removed_closed_loop_mode_is_refused_naming_the_modes(client):
    """An old client's ``mode: closed_loop`` (removed in #36) gets a 422 that names the field,
    the modes served and what became of it, before any work."""
    for path in ("/episode", "/episode/video"):
        r = client.post(path, json=episode_body(mode="closed_loop"))
        assert r.status_code == 422, r.text
        e = err(r)
        assert e["field"] == "mode" and e["code"] == "invalid_field", e
        assert e["message"] == ("mode: Input should be 'open_loop' or 'converge': "
                                "'closed_loop' was removed in #36; converge is the closed loop")


# --------------------------------------------------------------------------- /episode/video
def test_episode_video(client):
    from PIL import Image

    r = client.post("/episode/video", params={"size": 96, "max_frames": 8},
                    json=episode_body(steps_per_stage=4))
    if r.status_code == 503 and err(r)["code"] == "rendering_unavailable":
        pytest.skip(f"EGL cannot render here: {err(r)['message']}")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/gif"
    assert r.headers["x-episode-success"] in ("true", "false")
    gif = Image.open(io.BytesIO(r.content))
    assert gif.size == (96, 96) and 2 <= gif.n_frames <= 8
    for params, field in (({"size": 129}, "size"), ({"size": 96, "max_frames": 13}, "max_frames"),
                          ({"size": 8}, "size")):
        bad = client.post("/episode/video", params=params, json=episode_body())
        assert bad.status_code == 422 and err(bad)["field"] == field
    bad = client.post("/episode/video", params={"size": 96}, json=episode_body(policy="nope"))
    assert bad.status_code == 422 and err(bad)["field"] == "policy"


# --------------------------------------------------------------------------- auth, settings
def test_api_key(models_dir):
    with TestClient(create_app(settings_for(models_dir, api_key=KEY))) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200
        for path in ("/models", "/metrics", "/docs", "/openapi.json"):
            r = c.get(path)
            assert r.status_code == 401 and err(r)["code"] == "unauthorized", path
            assert r.headers["www-authenticate"] == "Bearer"
        wrong = {"Authorization": "Bearer " + "x" * 32}
        assert c.get("/models", headers=wrong).status_code == 401
        assert c.get("/models", headers={"Authorization": KEY}).status_code == 401
        # refused before the body is even read: no 400/415 leaks through
        r = c.post("/decompose", content=b"{", headers={"content-type": "text/plain"})
        assert r.status_code == 401
        ok = {"Authorization": f"Bearer {KEY}"}
        assert c.get("/models", headers=ok).status_code == 200
        assert c.post("/decompose", json={"target": ROT}, headers=ok).status_code == 200


@pytest.mark.parametrize("key", ["short", "changethis", "CHANGEME"])
def test_weak_api_key_refused(key):
    with pytest.raises(ValidationError, match="API_KEY"):
        Settings(api_key=key)


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MODELS_DIR", str(tmp_path))
    monkeypatch.setenv("MAX_BATCH", "3")
    monkeypatch.setenv("API_KEY", "")
    s = Settings()
    assert s.models_dir == tmp_path and s.max_batch == 3 and s.api_key is None


# --------------------------------------------------------------------------- metrics, 500s
def test_metrics(client):
    client.post("/episode", json=episode_body())
    client.post("/decompose", json={})
    text = client.get("/metrics")
    assert text.headers["content-type"].startswith("text/plain")
    body = text.text
    assert 'service_requests_total{method="POST",route="/episode",status="200"}' in body
    assert 'service_requests_total{method="POST",route="/decompose",status="422"}' in body
    # prometheus-client writes each sample's labels sorted by name
    assert 'service_request_duration_seconds_bucket{le="+Inf",route="/episode"}' in body
    assert 'service_episodes_total{mode="open_loop",policy="chained"}' in body
    assert "service_episode_successes_total" in body
    assert "service_in_flight_requests 1" in body  # this very request
    assert "service_models_loaded 4" in body and "service_models_refused 1" in body


def test_unexpected_error_is_a_bare_500_and_the_service_lives_on(models_dir, monkeypatch):
    app = create_app(settings_for(models_dir))
    with TestClient(app, raise_server_exceptions=False) as c:
        workers = app.state.service.jobs

        def boom(request):
            raise RuntimeError("secret internal detail")

        monkeypatch.setattr(workers, "episode", boom)
        r = c.post("/episode", json=episode_body())
        assert r.status_code == 500
        e = err(r)
        assert e["code"] == "internal_error" and "secret" not in r.text
        monkeypatch.undo()
        assert c.post("/episode", json=episode_body()).status_code == 200


def test_episode_rules_are_set_per_request_and_a_bad_one_is_a_422(client):
    body = episode_body(record="summary")
    # the stall cut and hold asked for change the episode; the defaults spelled out do not
    default = client.post("/episode", json=body).json()
    spelled = client.post("/episode", json={**body, "rules": {"stage_hold_steps": 3}}).json()
    assert {**spelled, "elapsed_s": 0} == {**default, "elapsed_s": 0}
    quick = client.post("/episode", json={**body, "rules": {"stall_min_steps": 1,
                                                            "stall_window": 1}}).json()
    assert quick["stages"] != default["stages"]
    for rules, field in [({"stage_hold_steps": 0}, "rules.stage_hold_steps"),
                         ({"moves": ["halves"]}, "rules.moves"),
                         ({"moves": ["whole", "sideways"]}, "rules.moves[1]"),
                         ({"hold": 3}, "rules.hold"),
                         ({"route_margin": "x"}, "rules.route_margin")]:
        r = client.post("/episode", json={**body, "rules": rules})
        assert r.status_code == 422, (rules, r.text)
        assert r.json()["error"]["field"] == field, (rules, r.json())


def test_models_show_each_model_s_stage_table(client, models_dir):
    from trainer.chain.stage_table import load_stage_table

    models = {m["name"]: m for m in client.get("/models").json()["models"]}
    table = load_stage_table(models_dir / "rotate-xyz", models["rotate-xyz"]["sha256"])
    assert table is not None
    shown = models["rotate-xyz"]["stage_table"]
    assert shown["digest"] == table.digest and shown["stages"] > 0
    assert 0.0 < shown["success"] < 1.0
    assert models["rotate-z"]["stage_table"] is None  # unmeasured


def test_models_show_the_sequence_table_and_refuse_a_broken_one(tmp_path, caplog):
    from trainer.chain.sequence_table import TABLE_FILE, fit_table, write_sequence_table

    root = write_models(tmp_path / "models", end_to_end=False)  # the chain runs all three
    chained = {n: read_manifest(root / n)["sha256"] for n in ("rotate-x", "rotate-y", "rotate-z")}
    rows = {"zyz": [(0.8, True, False)] * 9 + [(0.8, False, True)]}
    for measured, applies in ((chained, True), ({"rotate-z": "f" * 64}, False)):
        table = fit_table(rows, measured, {"mode": "converge"}, prior=2.0, meta={"seed": 2})
        write_sequence_table(root, table)
        with TestClient(create_app(settings_for(root))) as c:
            shown = c.get("/models").json()["sequence_table"]
        assert shown["digest"] == table.digest and shown["applies"] is applies
        assert shown["seed"] == 2 and shown["sequences"]["zyz"]["episodes"] == 10
        assert shown["sequences"]["zyz"]["shift"] == table.rows["zyz"].shift
    (root / TABLE_FILE).write_text('{"format": 1, "kind": "sequence-table"}')
    with caplog.at_level(logging.ERROR), TestClient(create_app(settings_for(root))) as c:
        got = c.get("/models")
        ep = c.post("/episode", json={"rotation": ROT, "steps_per_stage": STEPS,
                                      "sequence": "auto", "record": "summary"})
    assert got.status_code == 200 and got.json()["sequence_table"] is None
    assert ep.status_code == 200  # a broken table is left out, never a 500
    assert any("sequence table" in r.getMessage() for r in caplog.records)
