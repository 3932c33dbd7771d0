"""The work pool under load, in process: 503 + Retry-After when full, 504 at the deadline,
and flat memory over many episodes (envs are reused per thread, never made per request)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator

import httpx
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.testing import write_models

ROT = {"euler": {"sequence": "zxz", "angles": [0.4, 0.6, -0.3]}}


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return write_models(tmp_path_factory.mktemp("pool-models"), end_to_end=False)


@contextlib.asynccontextmanager
async def serving(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """The app with its lifespan started, behind an in-process async client."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://service") as client:
            yield client


def episode(steps: int, seed: int = 0) -> dict:
    return {"rotation": ROT, "steps_per_stage": steps, "seed": seed, "record": "summary"}


@pytest.mark.slow
def test_full_queue_answers_503_with_retry_after(models_dir):
    app = create_app(Settings(models_dir=models_dir, pool_threads=1, queue_size=1,
                              retry_after_s=2))

    async def main() -> list[httpx.Response]:
        async with serving(app) as c:
            return list(await asyncio.gather(*(c.post("/episode", json=episode(30, i))
                                               for i in range(4))))

    responses = asyncio.run(main())
    codes = sorted(r.status_code for r in responses)
    assert codes == [200, 200, 503, 503], codes
    busy = [r for r in responses if r.status_code == 503]
    for r in busy:
        assert r.headers["retry-after"] == "2"
        assert r.json()["error"]["code"] == "busy"
    assert "rejected_total 2" in app.state.metrics.render()


def test_deadline_cuts_a_long_episode_off(models_dir):
    app = create_app(Settings(models_dir=models_dir, pool_threads=1, request_deadline_s=0.3))

    async def main() -> tuple[httpx.Response, float, httpx.Response]:
        async with serving(app) as c:
            await c.post("/episode", json=episode(2))  # builds the thread's env first
            started = time.monotonic()
            slow = await c.post("/episode", json=episode(200))  # ~600 steps: seconds
            pool = app.state.service.pool
            while pool.pending and time.monotonic() - started < 10:
                await asyncio.sleep(0.01)
            freed = time.monotonic() - started
            after = await c.post("/episode", json=episode(2))
            return slow, freed, after

    slow, freed, after = asyncio.run(main())
    assert slow.status_code == 504, slow.text
    error = slow.json()["error"]
    assert error["code"] == "deadline_exceeded" and "REQUEST_DEADLINE_S" in error["message"]
    assert freed < 1.5, f"the job kept its thread {freed:.2f} s (cooperative stop failed)"
    assert after.status_code == 200  # the worker thread is alive and serving


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.mark.slow
def test_memory_stays_flat_over_many_episodes(models_dir):
    app = create_app(Settings(models_dir=models_dir, pool_threads=1))
    with TestClient(app) as c:
        body = {"rotation": ROT, "steps_per_stage": 5, "record": "full"}
        for seed in range(5):
            assert c.post("/episode", json={**body, "seed": seed}).status_code == 200
        before = _rss_mb()
        for seed in range(40):
            assert c.post("/episode", json={**body, "seed": seed}).status_code == 200
        growth = _rss_mb() - before
    # Measured: under 1 MB over 160 such episodes; a new env per request would cost ~16 MB each.
    assert growth < 10, f"RSS grew {growth:.1f} MB over 40 episodes"
