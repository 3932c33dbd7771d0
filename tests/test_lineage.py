"""A row's training cost: lineages shared through ``init_from`` count once, unknowns err high."""

from __future__ import annotations

from trainer.evaluation.lineage import spent_env_steps


def model(run: str | None, budget: int, own: int, parent: tuple[str, int, int] | None = None):
    return {"task": "rotate-z", "sha256": f"{run}-{budget}", "env_steps": budget,
            "run_id": run, "own_env_steps": own,
            "parent": None if parent is None else dict(
                zip(("run_id", "env_steps", "budget_env_steps"), parent, strict=True))}


def test_siblings_forked_from_one_run_share_its_steps_up_to_the_later_fork():
    # run P trained 3M; A forked from it at 1M (then 2M of its own), B at 3M (then 0.5M)
    models = {"a": model("A", 3_000_000, 2_000_000, ("P", 1_000_000, 1_000_000)),
              "b": model("B", 3_500_000, 500_000, ("P", 3_000_000, 3_000_000))}
    assert spent_env_steps(models, ["a"]) == 3_000_000
    assert spent_env_steps(models, ["a", "b"]) == 2_000_000 + 500_000 + 3_000_000
    # the parent loaded too, at 3M, adds nothing the forks did not already hold
    models["p"] = model("P", 3_000_000, 3_000_000)
    assert spent_env_steps(models, ["p", "a", "b"]) == 5_500_000
    # one model twice is one cost; order does not matter
    assert spent_env_steps(models, ["b", "a", "b"]) == 5_500_000


def test_models_without_run_records_sum_their_budgets_and_an_unknown_name_is_none():
    models = {"x": model(None, 4_000_000, 4_000_000), "y": model(None, 4_000_000, 4_000_000),
              "z": {"task": "rotate-z", "sha256": "z", "env_steps": None}}
    assert spent_env_steps(models, ["x", "y"]) == 8_000_000
    assert spent_env_steps(models, []) == 0
    assert spent_env_steps(models, ["x", "z"]) is None  # no count: no claim
    assert spent_env_steps(models, ["x", "missing"]) is None
