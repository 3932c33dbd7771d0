"""``/episode``'s ``perturbation`` over real HTTP (``python -m service`` on 127.0.0.1)."""

from __future__ import annotations

import httpx
import pytest

from service.schemas import PerturbationBody
from service.testing import serve, write_models
from trainer.hand.perturbation import FIELD_NAMES, field_specs

# make test-fast leaves this module out: a real server running perturbed episodes (~7 s)
pytestmark = pytest.mark.slow

BODY = {"rotation": {"euler": {"sequence": "zyz", "angles": [0.4, 0.6, -0.3]}},
        "steps_per_stage": 6, "seed": 11}


def test_schema_is_the_trainers_spec():
    specs = field_specs()
    assert tuple(PerturbationBody.model_fields) == FIELD_NAMES
    schema = PerturbationBody.model_json_schema()["properties"]
    for name, spec in specs.items():
        assert PerturbationBody.model_fields[name].default == spec["default"], name
        assert (schema[name]["minimum"], schema[name]["maximum"]) == (spec["min"], spec["max"])
        assert schema[name]["type"] == spec["type"], name


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    models = write_models(tmp_path_factory.mktemp("perturb-http"), end_to_end=False)
    with serve({"MODELS_DIR": str(models), "POOL_THREADS": "1"}, nice=19) as srv:
        yield srv


def test_a_perturbation_changes_the_episode_and_a_bad_one_is_a_422(server):
    with httpx.Client(base_url=server.url, timeout=120, trust_env=False) as c:
        def episode(**extra: object) -> httpx.Response:
            return c.post("/episode", json={**BODY, **extra})

        nominal = episode().json()
        stated = episode(perturbation={}).json()
        delayed = episode(perturbation={"delay_steps": 1, "kp_scale": 0.8}).json()
        again = episode(perturbation={"delay_steps": 1, "kp_scale": 0.8}).json()
        for r in (nominal, stated, delayed, again):
            r.pop("elapsed_s")
        assert stated == nominal  # all fields at their identity: the nominal episode
        assert delayed["trajectory"] != nominal["trajectory"]
        assert again == delayed  # the same body and seed, the same episode
        for bad, field in (({"obs_qpos_std": -0.1}, "perturbation.obs_qpos_std"),
                           ({"latency": 1}, "perturbation.latency"),
                           ({"delay_substeps": 20}, "perturbation.delay_substeps"),
                           ({"mass_scale": "heavy"}, "perturbation.mass_scale")):
            response = episode(perturbation=bad)
            assert response.status_code == 422, response.text
            error = response.json()["error"]
            assert error["field"] == field and field.split(".")[1] in error["message"]
