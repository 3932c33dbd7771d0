"""What a set of models cost to train together: the env steps of their lineages, once each.

The issues hold the chain to a training budget (the paper's 10M env steps for its
primitives), and a row of the tables runs several models. Summing their budgets is wrong
when one was fine-tuned from another: ``rotate-z-tilted`` started from ``rotate-z``'s
learner (``init_from``), so its ``budget_env_steps`` already holds every step of the plain
one's run up to the fork, and a row that runs both spent those steps once.

So every model is a point on a *run* (its ``run_id``): the run started from a parent run
at some budget (its inherited steps, ``budget_env_steps - env_steps``) and reached the
model's budget. The runs the used models stand on, parents followed through every model
the directory holds, form a tree; the cost is the sum over its runs of how far each was
taken beyond its start. A parent that no loaded model belongs to still counts whatever
it inherited, as a chunk of its own: an ancestry that cannot be followed is charged, not
assumed shared, so a budget claim errs high, never low. A model without run records (a
remote server's list) counts its whole budget.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any


@dataclass
class _Run:
    base: int
    """Env steps inherited at its start (the parent's budget at the fork)."""
    parent: str | None
    reach: int = 0
    """The largest budget any used model on this run, or any fork from it, reached."""


def manifest_lineage(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The fields of a model manifest that place it on its run (for ``spent_env_steps``)."""
    budget = manifest.get("budget_env_steps", manifest.get("env_steps"))
    parent = manifest.get("init_from") or None
    return {"run_id": manifest.get("run_id"), "own_env_steps": manifest.get("env_steps"),
            "parent": None if parent is None else {
                "run_id": parent.get("run_id"), "env_steps": parent.get("env_steps"),
                "budget_env_steps": parent.get("budget_env_steps", parent.get("env_steps"))},
            "env_steps": budget}


def _count(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) and value >= 0 \
        else None


def spent_env_steps(models: Mapping[str, Mapping[str, Any]], used: Iterable[str]) -> int | None:
    """Env steps the ``used`` models' lineages trained, a shared ancestor counted once.

    ``models`` is name -> the ``available_models`` record (``env_steps`` is the lineage's
    budget; ``run_id``, ``own_env_steps`` and ``parent`` place it on its run), all the
    models loaded, so a parent run is followed through a model that is loaded but unused.
    None when a used model is unknown or has no step count.
    """
    runs: dict[str, _Run] = {}

    def place(key: str, base: int, parent: str | None) -> _Run:
        run = runs.setdefault(key, _Run(base, parent))
        if run.parent is None and parent is not None:  # known from a model of its own
            run.base, run.parent = base, parent
        return run

    def key_of(name: str, m: Mapping[str, Any]) -> tuple[str, int, str | None] | None:
        budget, own = _count(m.get("env_steps")), _count(m.get("own_env_steps"))
        if budget is None:
            return None
        if not m.get("run_id") or own is None or own > budget:
            return f"{name}@{m.get('sha256')}", 0, None
        p = m.get("parent") or {}
        p_budget, p_own = _count(p.get("budget_env_steps")), _count(p.get("env_steps"))
        if p.get("run_id") and p_budget is not None:
            place(p["run_id"], p_budget - p_own if p_own is not None and p_own <= p_budget
                  else p_budget, None)
            return str(m["run_id"]), budget - own, p["run_id"]
        return str(m["run_id"]), budget - own, None

    placed = {name: key_of(name, m) for name, m in models.items()}
    keys = {name: place(*key) for name, key in placed.items() if key is not None}
    chosen = list(used)
    if any(name not in keys for name in chosen):
        return None
    for name in chosen:
        run, reach = keys[name], _count(models[name]["env_steps"]) or 0
        while reach > run.reach:  # up the tree until a run already reached this far
            run.reach = reach
            if run.parent is None:
                break
            reach, run = run.base, runs[run.parent]
    # a run with a known parent adds what it trained beyond the fork; one without adds
    # all it reached, inherited steps included (an ancestry not followed is charged)
    return sum(r.reach - (r.base if r.parent is not None else 0)
               for r in runs.values() if r.reach > 0)
