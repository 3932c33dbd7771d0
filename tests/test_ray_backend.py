"""The Ray backend gets the same per-case results as the local one (local Ray, 2 CPUs)."""

from __future__ import annotations

import pytest

from trainer.evaluation.paper_tables import run_paper_tables
from trainer.evaluation.runners import InProcessRunner, available_models, make_runner
from trainer.evaluation.variants import CONVERGE, E2E_FULL, OPEN
from trainer.policy import save_untrained

try:
    import ray  # noqa: F401
except ImportError:  # pragma: no cover - depends on the install
    pytest.skip("ray is not installed (optional extra: pip install '.[ray]')",
                allow_module_level=True)


@pytest.mark.slow
def test_ray_actors_match_the_local_backend(tmp_path):
    models_dir = tmp_path / "models"
    for i, task in enumerate(("rotate-x", "rotate-y", "rotate-z", "rotate-xyz")):
        save_untrained(models_dir / task, task, hidden=32, seed=i)
    models = available_models(models_dir)
    kwargs = {"limit": 1, "variants": [OPEN, CONVERGE, E2E_FULL], "steps_per_stage": 10,
              "progress": False, "chunk": 8}
    local = run_paper_tables(models, InProcessRunner(models_dir), tmp_path / "local", **kwargs)
    with make_runner("ray", models_dir, workers=2) as (runner, parallel):
        assert parallel == 2
        remote = run_paper_tables(models, runner, tmp_path / "ray", parallel=parallel, **kwargs)
    assert remote["cases"] == local["cases"] and len(local["cases"]) > 0
    assert remote["tables"] == local["tables"]
