"""``service.client`` without a server (httpx.MockTransport), and its import footprint."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import httpx
import numpy as np
import pytest

from service.client import (
    Client,
    ServiceError,
    ServiceUnavailable,
    ServiceUnreachable,
    episode_body,
    euler,
    matrix,
    quaternion,
    rotvec,
)
from service.remote_eval import HttpEpisodeRunner, local_record, request_body


def test_import_pulls_in_no_numerics():
    code = ("import sys, service.client, service.remote_eval; "
            "print(sorted(m for m in ('torch', 'mujoco', 'numpy', 'scipy', 'trainer', "
            "'gymnasium', 'fastapi') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def error(status: int, code: str, message: str, field: str | None = None,
          headers: dict | None = None) -> httpx.Response:
    return httpx.Response(status, json={"error": {"code": code, "message": message,
                                                  "field": field}}, headers=headers)


def mock_client(handler, **kw) -> Client:
    return Client("http://svc", transport=httpx.MockTransport(handler), **kw)


def test_requests_and_rotation_helpers():
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json={"ok": True})

    with mock_client(handler, api_key="k" * 20) as c:
        c.decompose(euler("zxz", [1, 2, 3]), initial=[1, 0, 0, 0], axes=["z", "x", "z"])
        c.act("rotate-z", np.zeros(61), np.zeros(7))
        c.episode(rotation=rotvec([0, 0, 1]), initial=matrix(np.eye(3)), seed=3, budget=None)
    dec, act, ep = (json.loads(r.content) for r in seen)
    assert seen[0].headers["authorization"] == "Bearer " + "k" * 20
    assert dec == {"target": {"euler": {"sequence": "zxz", "angles": [1.0, 2.0, 3.0],
                                        "degrees": False}},
                   "initial": {"quaternion": [1.0, 0.0, 0.0, 0.0]},
                   "axes": ["z", "x", "z"], "split_large": False}
    assert act["observation"] == [0.0] * 61 and act["desired_goal"] == [0.0] * 7
    assert ep["rotation"] == {"rotvec": [0.0, 0.0, 1.0]} and ep["seed"] == 3
    assert ep["initial"]["matrix"][0] == [1.0, 0.0, 0.0] and "budget" not in ep
    assert quaternion(1, 0, 0, 0) == {"quaternion": [1.0, 0.0, 0.0, 0.0]}


def test_error_carries_the_server_message():
    def handler(request):
        return error(422, "invalid_field", "steps_per_stage=5000 exceeds 200", "steps_per_stage")

    with mock_client(handler) as c, pytest.raises(ServiceError) as info:
        c.episode(rotation=[1, 0, 0, 0], steps_per_stage=5000)
    e = info.value
    assert (e.status, e.code, e.field) == (422, "invalid_field", "steps_per_stage")
    assert "exceeds 200" in str(e) and not isinstance(e, ServiceUnavailable)


def test_non_json_error():
    with mock_client(lambda r: httpx.Response(502, text="bad gateway")) as c, \
            pytest.raises(ServiceError, match="bad gateway") as info:
        c.healthz()
    assert info.value.code == "http_error"


def test_retries_503_honouring_retry_after():
    calls = []

    def handler(request):
        calls.append(request)
        if len(calls) < 3:
            return error(503, "busy", "busy", headers={"Retry-After": "0"})
        return httpx.Response(200, json={"status": "ok"})

    with mock_client(handler, retry_deadline=5) as c:
        assert c.healthz() == {"status": "ok"}
    assert len(calls) == 3


def test_gives_up_at_the_retry_deadline():
    calls = []

    def handler(request):
        calls.append(request)
        return error(503, "busy", "the service is busy", headers={"Retry-After": "1"})

    with mock_client(handler, retry_deadline=0.5) as c, \
            pytest.raises(ServiceUnavailable, match="busy"):
        c.readyz()
    assert len(calls) == 1  # a 1 s wait would pass the 0.5 s deadline: no sleep, no retry


def test_permanent_503_is_not_retried():
    calls = []

    def handler(request):
        calls.append(request)
        return error(503, "rendering_unavailable", "no EGL")  # no Retry-After

    with mock_client(handler, retry_deadline=5) as c, \
            pytest.raises(ServiceUnavailable, match="no EGL"):
        c.episode_video({"rotation": {"quaternion": [1, 0, 0, 0]}})
    assert len(calls) == 1


def test_unreachable_server():
    def handler(request):
        raise httpx.ConnectError("connection refused", request=request)

    with mock_client(handler, retry_deadline=0.3) as c, pytest.raises(ServiceUnreachable):
        c.models()


def test_video_returns_bytes_and_sends_caps():
    def handler(request):
        assert request.url.params["size"] == "64"
        return httpx.Response(200, content=b"GIF89a...", headers={"content-type": "image/gif"})

    with mock_client(handler) as c:
        assert c.episode_video(episode_body(rotation=[1, 0, 0, 0]), size=64) == b"GIF89a..."


@dataclasses.dataclass
class FakeRequest:  # the fields of trainer.chain.request.EpisodeRequest
    target: object = None
    rotation: object = None
    initial: object = None
    sequence: str = "auto"
    axes: object = None
    policy: str = "chained"
    mode: str = "open_loop"
    split_large: bool = False
    steps_per_stage: int = 100
    seed: int = 0
    record: str = "trajectory"
    budget: int | None = None
    tilted_stages: str = "auto"


def test_remote_runner_bodies_and_records():
    req = FakeRequest(rotation=(0.5, 0.5, 0.5, 0.5), seed=9, record="summary")
    body = request_body(req)
    assert body["rotation"] == {"quaternion": [0.5, 0.5, 0.5, 0.5]}
    assert "target" not in body and "budget" not in body and body["seed"] == 9
    assert local_record({"success": True, "trajectory": None, "elapsed_s": 1.0}) == \
        {"success": True, "trajectory": {}}
    seeds = []

    def handler(request):
        sent = json.loads(request.content)
        seeds.append(sent["seed"])
        return httpx.Response(200, json={"seed": sent["seed"], "trajectory": None,
                                         "elapsed_s": 0.1})

    runner = HttpEpisodeRunner("http://svc", concurrency=3,
                               client=mock_client(handler))
    out = runner([FakeRequest(rotation=(1, 0, 0, 0), seed=s) for s in range(7)])
    assert [r["seed"] for r in out] == list(range(7)) and sorted(seeds) == list(range(7))
    assert all(r["trajectory"] == {} and "elapsed_s" not in r for r in out)
