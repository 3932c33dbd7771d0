"""The shipped models: every one loads with its hash checked, rotate-z still succeeds,
and the service comes up ready on them.

The success figure is measured here on 20 fixed evaluation seeds (the first 20
of ``trainer.evaluation.held_out``'s held-out range), never read from a manifest.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from trainer.evaluation.held_out import evaluate_policy
from trainer.policy import Policy, read_manifest

MODELS = Path(__file__).resolve().parents[1] / "models"
SHIPPED = sorted(p.parent for p in MODELS.glob("*/manifest.json"))
ROTATE_Z = MODELS / "rotate-z"


@pytest.mark.parametrize("model_dir", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_model_loads_with_its_hash(model_dir):
    policy = Policy.load(model_dir)  # raises on a hash or shape mismatch
    manifest = read_manifest(model_dir)
    assert policy.sha256 == manifest["sha256"]
    assert manifest["versions"]["mujoco"] == "3.11.0"
    assert manifest["versions"]["gymnasium-robotics"] == "1.4.2"
    assert manifest["versions"]["torch"].startswith("2.13.0")
    assert (model_dir / "progress.csv").is_file() and (model_dir / "curve.png").is_file()


RELEASE_BAR = 0.85
SLACK = 0.25
"""A 20-episode estimate under the 200-episode one by more than this: p < 1% by chance."""


@pytest.mark.slow
@pytest.mark.skipif(not (ROTATE_Z / "manifest.json").is_file(), reason="no shipped rotate-z")
def test_rotate_z_succeeds_on_20_fixed_seeds():
    """85% once its run is complete; while it trains, no worse than its own recorded evaluation."""
    manifest = read_manifest(ROTATE_Z)
    recorded = manifest.get("evaluations", {}).get("rotate-z")
    assert recorded is not None and recorded["sha256"] == manifest["sha256"], (
        "shipped rotate-z lacks a measured evaluation: "
        "python -m trainer evaluate --model models/rotate-z --episodes 200 --record")
    complete = manifest.get("run", {}).get("finished", False)
    bar = RELEASE_BAR if complete else recorded["success_rate"] - SLACK
    result = evaluate_policy(ROTATE_Z, episodes=20, workers=1)
    assert result["success_rate"] >= bar, (result, recorded)


@pytest.mark.skipif(not SHIPPED, reason="no shipped models")
def test_service_is_ready_on_the_shipped_models():
    app = create_app(Settings(models_dir=MODELS))
    with TestClient(app) as client:
        assert client.get("/readyz").status_code == 200
        models = {m["name"]: m for m in client.get("/models").json()["models"]}
        assert set(models) == {p.name for p in SHIPPED}
    for path in SHIPPED:  # a fine-tuned model's budget holds its parent's steps as well
        manifest = read_manifest(path)
        m = models[path.name]
        assert m["env_steps"] == manifest["env_steps"]
        assert m["budget_env_steps"] == manifest.get("budget_env_steps", m["env_steps"])
        if manifest.get("init_from"):
            assert m["budget_env_steps"] == m["env_steps"] + \
                manifest["init_from"]["budget_env_steps"]
