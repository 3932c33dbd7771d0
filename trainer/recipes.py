"""One recipe per model, from scratch: what ``python -m trainer recipe NAME --seed K`` trains.

Every shipped model before these recipes was one seed reached by a lineage chosen as it
went (a fine-tune of a snapshot of a run stopped early, ...), so nobody could train it
again or say how much of its figure was the seed. A recipe names everything instead: the
task, the preset and every setting beyond it, the schedule (a learning-rate drop at a
fixed step, a chain-aware variant's start from its parent's finished run of the same
seed) and the step budget, which is what the model is charged. Seeds 0, 1 and 2 of each
recipe are separate runs in ``models/<name>/seed-<k>/``; a run stopped anywhere
(``SIGTERM``, a lost machine) resumes with the same command.

The recipes restate, from scratch, the lineages the shipped models came from
(``docs/training.md``, "Recipes"):

- ``rotate-z``: ``fast40-sym`` for 3M steps. The shipped rotate-z was 2.08M of plain
  ``fast40`` then 1M on symmetric inputs (3.08M); symmetric inputs from the start are the
  default for new primitives (``presets``).
- ``rotate-y``: ``fast40-sym`` at the default learning rates to 3.5M, then both at 2.5e-4
  to 4M: the shipped rotate-y was a 480k fine-tune at 2.5e-4 of a run from scratch at 3.48M.
- ``rotate-x``: ``fast40-sym`` from yaw starts for 4M (the shipped one: a 3.92M candidate).
- ``rotate-z-tilted``: 1M on tilted starts from the same seed's finished ``rotate-z``
  learner (buffer refilled first), as the shipped one was from the shipped rotate-z.
- ``rotate-xyz``, ``rotate-parallel``: ``fast40-sym`` for 10M, the paper's budget.

All run in fp32 (``bf16`` off): these machines have no native bfloat16, where it costs 23x
(``trainer.her.ddpg.BF16_FLAGS``), and one precision keeps every seed the same recipe. The
checkpoint each seed ships is ``trainer ship``'s: the best of its candidate and last
snapshots on the selection seeds, its figure then measured on the report seeds.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from trainer.her.config import TrainConfig
from trainer.her.presets import preset_config
from trainer.her.run_dir import STATE_JSON, RunDir

log = logging.getLogger("trainer")

SEEDS = (0, 1, 2)
"""The seeds every recipe of the served chain, rotate-x and rotate-xyz is trained for."""
SHIP_SNAPSHOTS = 2
"""``ship --snapshots``: a seed's candidate competes with its last two snapshots."""


def _frozen(d: Mapping[str, Any] | None = None) -> Mapping[str, Any]:
    return MappingProxyType(dict(d or {}))


@dataclass(frozen=True)
class Phase:
    """Train until ``until`` env steps with these settings over the recipe's."""

    until: int
    settings: Mapping[str, Any] = field(default_factory=_frozen)


@dataclass(frozen=True)
class Recipe:
    name: str
    task: str
    preset: str
    phases: tuple[Phase, ...]
    settings: Mapping[str, Any] = field(default_factory=_frozen)
    parent: str | None = None
    """A recipe whose finished run of the same seed this one starts from (``init_from``)."""
    seeds: tuple[int, ...] = SEEDS
    why: str = ""

    @property
    def own_steps(self) -> int:
        return self.phases[-1].until

    def budget(self) -> int:
        """Env steps the model is charged: its own and its parent's, recursively."""
        return self.own_steps + (RECIPES[self.parent].budget() if self.parent else 0)

    def config(self, seed: int, phase: Phase) -> TrainConfig:
        return preset_config(self.preset, task=self.task, seed=seed, total_steps=phase.until,
                             **{**self.settings, **phase.settings})

    def run_dir(self, seed: int, root: str | Path = "models") -> Path:
        return Path(root) / self.name / f"seed-{seed}"


FP32 = {"bf16": False}
LOW_LR = {"lr_actor": 2.5e-4, "lr_critic": 2.5e-4}

RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("rotate-z", "rotate-z", "fast40-sym", (Phase(3_000_000),), _frozen(FP32),
           why="symmetric inputs from the start; the shipped one spent 3.08M"),
    Recipe("rotate-y", "rotate-y", "fast40-sym",
           (Phase(3_500_000), Phase(4_000_000, _frozen(LOW_LR))), _frozen(FP32),
           why="the shipped one's 480k at lr 2.5e-4 after 3.48M, as a fixed schedule"),
    Recipe("rotate-x", "rotate-x", "fast40-sym", (Phase(4_000_000),),
           _frozen({**FP32, "start": "yaw"}), why="the shipped one: a 3.92M candidate"),
    Recipe("rotate-z-tilted", "rotate-z-tilted", "fast40-sym", (Phase(1_000_000),),
           _frozen(FP32), parent="rotate-z",
           why="chain-aware: tilted starts, from the same seed's finished rotate-z"),
    Recipe("rotate-xyz", "rotate-xyz", "fast40-sym", (Phase(10_000_000),), _frozen(FP32),
           why="end to end at the paper's 10M"),
    Recipe("rotate-parallel", "rotate-parallel", "fast40-sym", (Phase(10_000_000),),
           _frozen(FP32), seeds=(0,), why="end to end at the paper's 10M; one seed"),
)}
"""The recipes, in the training queue's order: the served chain's models first."""


def saved_steps(out: Path) -> int:
    """Env steps a run directory has reached: its resume state's, else its progress log's
    last row (a finished run keeps no resume state in git: docs/training.md); 0: no run
    there yet."""
    run = RunDir(out)
    state = run.state_dir / STATE_JSON
    if state.is_file():
        return int(json.loads(state.read_text())["env_steps"])
    rows = run.progress() if run.holds_run() else []
    return int(rows[-1]["env_steps"]) if rows else 0


def has_resume_state(out: Path) -> bool:
    return (RunDir(out).state_dir / STATE_JSON).is_file()


def _saved_config(out: Path) -> dict[str, Any]:
    return dict(json.loads((RunDir(out).state_dir / STATE_JSON).read_text())["config"])


def check_matches(recipe: Recipe, seed: int, out: Path) -> None:
    """Refuse to go on with a run that is not this recipe's (another preset, seed, task...).

    Bookkeeping fields (how long, how often to save, threads) may differ; what the run
    learns may not, save the phase's own settings.
    """
    saved = _saved_config(out)
    ignored = {"total_steps", "checkpoint_every_s", "snapshot_every", "torch_threads",
               "learner_threads", *(k for p in recipe.phases for k in p.settings)}
    want = recipe.config(seed, recipe.phases[0]).to_dict()
    diff = sorted(k for k in want if k not in ignored and saved.get(k, want[k]) != want[k])
    if diff:
        raise ValueError(f"{out} holds a run that is not recipe {recipe.name} seed {seed}: "
                         + ", ".join(f"{k} {saved.get(k)!r} (recipe {want[k]!r})" for k in diff))


def train_recipe(name: str, seed: int, root: str | Path = "models", progress: bool = True,
                 backend: str = "local", address: str | None = None) -> dict[str, Any]:
    """Train (or resume) one seed of a recipe to its budget, phase by phase.

    Returns ``{"finished": bool, "trained": bool, "env_steps": int, ...}``; not finished
    means a signal stopped it with everything saved, and the same call goes on from there;
    not ``trained``, that the run had finished before this call.

    A child recipe (``parent``) starts from its parent's finished learner, so the parent's
    resume state must be here when the child starts; once the child has a run of its own,
    the parent is not read again.
    """
    from trainer.her.train import train

    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")
    recipe = RECIPES[name]
    out = recipe.run_dir(seed, root)
    parent_out = None
    if recipe.parent is not None and not RunDir(out).holds_run():
        parent = RECIPES[recipe.parent]
        parent_out = parent.run_dir(seed, root)
        if saved_steps(parent_out) < parent.own_steps:
            raise ValueError(f"{name} seed {seed} starts from {parent_out}, which has not "
                             f"finished its {parent.own_steps} steps: train recipe "
                             f"{parent.name} --seed {seed} first")
        if not has_resume_state(parent_out):
            raise ValueError(f"{name} seed {seed} starts from {parent_out}'s learner, whose "
                             f"resume state is not here (a finished run drops it from git): "
                             f"unpack that run from the run store first (trainer unpack)")
    if has_resume_state(out):
        check_matches(recipe, seed, out)
    result: dict[str, Any] = {"env_steps": saved_steps(out), "trained": False}
    for phase in recipe.phases:
        steps = saved_steps(out)
        if steps >= phase.until:
            continue
        result["trained"] = True
        if steps and not has_resume_state(out):
            raise ValueError(f"{out} has trained {steps} of {phase.until} steps but holds no "
                             f"resume state to go on from (resume/): unpack the run from "
                             f"the run store (trainer unpack) or move it aside")
        if steps == 0 and not RunDir(out).holds_run():
            cfg = recipe.config(seed, phase)
            log.info("recipe %s seed %d: from scratch to %d steps", name, seed, phase.until)
            result = train(cfg, out, progress=progress, backend=backend, address=address,
                           init_from=parent_out)
        else:
            cfg = TrainConfig.from_dict({**_saved_config(out), "total_steps": phase.until,
                                         **recipe.settings, **phase.settings})
            log.info("recipe %s seed %d: %d -> %d steps", name, seed, steps, phase.until)
            result = train(cfg, out, resume=True, progress=progress, backend=backend,
                           address=address)
        result = {**result, "trained": True}
        if result["env_steps"] < phase.until:
            return {**result, "finished": False, "run": str(out)}
    return {**result, "finished": True, "run": str(out)}


def markdown() -> str:
    """The recipe table of ``docs/training.md``, from ``RECIPES`` (tested equal)."""
    lines = ["| model | task | preset | settings | schedule | parent | budget | seeds |",
             "|---|---|---|---|---|---|---|---|"]
    for r in RECIPES.values():
        settings = ", ".join(f"{k} {v}" for k, v in r.settings.items()) or "-"
        schedule = "; ".join(
            f"to {p.until / 1e6:g}M" + (" with " + ", ".join(f"{k} {v}" for k, v in
                                                          p.settings.items())
                                        if p.settings else "")
            for p in r.phases)
        parent = f"{r.parent} (same seed, finished)" if r.parent else "-"
        lines.append(f"| `{r.name}` | {r.task} | `{r.preset}` | {settings} | {schedule} "
                     f"| {parent} | {r.budget() / 1e6:g}M | {', '.join(map(str, r.seeds))} |")
    return "\n".join(lines)

