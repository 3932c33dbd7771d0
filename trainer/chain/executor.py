"""The chained executor: runs episode requests with the primitives and end-to-end models it holds.

Every episode runs in a ``rotate-z`` env (the test set's starts are RotateZ's seeded
random starts). What an episode does is ``trainer.chain.episodes``; which stages it
runs, ``trainer.chain.planner``; how a batch is stepped, ``trainer.chain.driver``.
Here: the models, the check of a request before anything runs, and the envs, pooled
and reused (a reset restores all a trajectory depends on); each call takes its own,
so one executor may serve several threads.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import TYPE_CHECKING

from trainer.chain.driver import EpisodeGen, drive
from trainer.chain.episodes import episode
from trainer.chain.planner import Planner, select_handover, select_primitives, select_tilted
from trainer.chain.request import (
    AUTO_TILTED,
    AWARE_TILTED,
    CHAINED,
    PLAIN_TILTED,
    EpisodeRecord,
    EpisodeRequest,
)
from trainer.chain.sequence_table import SequenceTable, SequenceTableError, load_sequence_table
from trainer.hand.constants import CHAIN_ENV_TASK, TASKS
from trainer.hand.env import HandRotateEnv, make_env
from trainer.rotation.decompose import SequenceRule
from trainer.rotation.validation import RequestError

if TYPE_CHECKING:
    from trainer.policy import Policy

log = logging.getLogger(__name__)


def one_axis(policy: Policy) -> str | None:
    """The axis a one-axis model (a primitive, a chain-aware variant) learned its goals
    about: its manifest's, else its task's (a manifest from before ``axis`` was recorded);
    None for an end-to-end model, the only kind that may run a whole episode."""
    if policy.axis is not None:
        return policy.axis
    spec = TASKS.get(policy.task)
    return None if spec is None else spec.axis


def _sequence_table(models: Mapping[str, Policy]) -> SequenceTable | None:
    """The models' sequence table; a malformed one is logged and left out (the episodes
    then rank first plans uncalibrated, as a server keeps serving past a bad model), while
    an evaluation's digest (``available_models``) refuses it loudly."""
    try:
        return load_sequence_table(getattr(p, "path", None) for p in models.values())
    except SequenceTableError as exc:
        log.error("sequence table left out: %s", exc)
        return None


class Executor:
    """Runs episode requests with the primitives and end-to-end models it was given.

    Primitives are the models whose task is rotate-x/-y/-z, found by ``policy.axis``;
    end-to-end models are found by their key in ``models`` (or their task name, e.g.
    "rotate-xyz").
    """

    def __init__(self, models: Mapping[str, Policy], max_batch: int = 64,
                 primitives: Mapping[str, str] | None = None,
                 rule: SequenceRule | None = None) -> None:
        """``primitives`` (axis -> model name), when given, says which models chain which
        axes, and no other model does; else each axis's primitive is found by its task.
        ``rule`` is the "auto" sequence rule (the default one when None). The models'
        sequence table, when their folders share a directory that holds one, calibrates
        "auto"'s first ``converge`` plans (``trainer.chain.sequence_table``)."""
        if max_batch < 1:
            raise ValueError("max_batch must be positive")
        self.models = dict(models)
        self.max_batch = max_batch
        self.planner = Planner(select_primitives(self.models, primitives), rule,
                               select_tilted(self.models), select_handover(self.models),
                               _sequence_table(self.models))
        self._free_envs: list[HandRotateEnv] = []
        self._lock = threading.Lock()

    @property
    def primitives(self) -> dict[str, Policy]:
        """axis -> the model that chains it."""
        return self.planner.primitives

    @property
    def candidates(self) -> tuple[str, ...]:
        """The proper sequences "auto" prefers: those whose every axis has a primitive."""
        return self.planner.candidates

    # ------------------------------------------------------------------ public
    def run(self, request: EpisodeRequest) -> EpisodeRecord:
        """One episode (the same as ``run_batch([request])[0]``)."""
        return self.run_batch([request])[0]

    def run_batch(self, requests: list[EpisodeRequest]) -> list[EpisodeRecord]:
        """Many episodes in lockstep, one ``Policy.act`` per policy and step, bitwise as ``run``.

        All requests are checked before any runs, so a bad one costs nothing.
        """
        for req in requests:
            self.check(req)
        out: list[EpisodeRecord] = []
        for i in range(0, len(requests), self.max_batch):
            chunk = requests[i:i + self.max_batch]
            envs = self._take_envs(len(chunk))
            try:
                out += drive([self._episode(env, req)
                              for env, req in zip(envs, chunk, strict=True)])
            finally:
                with self._lock:
                    self._free_envs += envs
        return out

    def check(self, request: EpisodeRequest) -> None:
        """Check a request against this executor's models (RequestError names the field)."""
        request.validate()
        self.tilted_policy(request.tilted_stages)  # an end-to-end episode ignores it, but
        if request.policy != CHAINED:              # a bad one is refused all the same
            self.end_to_end(request.policy)
            return
        self.planner.check(request)

    def tilted_policy(self, name: str) -> Policy | str:
        """A request's ``tilted_stages`` resolved: "auto", "aware", "plain", or the model it
        names.

        A named model runs the tilted stages of every axis, so it must pursue any
        orientation goal: an end-to-end model. A one-axis model (a primitive or a
        chain-aware variant, which "auto" already uses for its own axis) learned goals
        about that axis only, so it is refused.
        """
        if name in (AUTO_TILTED, AWARE_TILTED, PLAIN_TILTED):
            return name
        policy = self._find(name)
        if policy is None or one_axis(policy) is not None:
            why = "a one-axis model" if policy is not None else "not a loaded model"
            raise RequestError("tilted_stages", f"tilted_stages: {name!r} is {why}; "
                               f"'{AUTO_TILTED}', '{AWARE_TILTED}', '{PLAIN_TILTED}' or one of: "
                               f"{', '.join(self._end_to_end_names()) or '(none loaded)'}")
        return policy

    def end_to_end(self, name: str) -> Policy:
        """The end-to-end model a request's ``policy`` names (its key, task or name).

        That model runs the whole episode, so it must pursue any orientation goal, as for
        ``tilted_stages``: a one-axis model (a primitive, a chain-aware variant) learned
        goals about its axis only, and is refused. The service's 422 for such a ``policy``
        is this RequestError (``check``, on the event loop).
        """
        policy = self._find(name)
        listed = ", ".join(self._end_to_end_names()) or "(no end-to-end models loaded)"
        if policy is None:
            raise RequestError("policy", f"policy: unknown model {name!r}; 'chained' or one "
                                         f"of: {listed}")
        axis = one_axis(policy)
        if axis is not None:
            raise RequestError("policy", f"policy: {name!r} is a one-axis model (axis {axis}); "
                                         f"'chained' or one of: {listed}")
        return policy

    # ---------------------------------------------------------------- plumbing
    def _end_to_end_names(self) -> list[str]:
        """The keys of the models a ``policy`` or ``tilted_stages`` may name, sorted."""
        return sorted(n for n, p in self.models.items() if one_axis(p) is None)

    def _find(self, name: str) -> Policy | None:
        """The model ``name`` names: its key here, else the one model with that task or name."""
        policy = self.models.get(name)
        if policy is None:
            hits = [p for p in self.models.values() if name in (p.task, p.name)]
            policy = hits[0] if len(hits) == 1 else None
        return policy

    def _episode(self, env: HandRotateEnv, request: EpisodeRequest) -> EpisodeGen:
        """The episode's generator, its env set to the request's perturbation first (a
        pooled env keeps no earlier request's): the reset, at the first step, settles
        under it."""
        env.set_perturbation(request.perturbation_spec())
        return episode(env, request, self.planner, self._model_for(request),
                       self.tilted_policy(request.tilted_stages))

    def _model_for(self, request: EpisodeRequest) -> Policy | None:
        return None if request.policy == CHAINED else self.end_to_end(request.policy)

    def _take_envs(self, n: int) -> list[HandRotateEnv]:
        """Envs for one batch, reused across calls; concurrent calls (threads) get their own.

        Reuse is safe: a reset restores everything a trajectory depends on
        (``tests/test_executor.py`` runs a request before and after another).
        """
        with self._lock:
            k = min(n, len(self._free_envs))
            envs = [self._free_envs.pop() for _ in range(k)]
        return envs + [make_env(CHAIN_ENV_TASK) for _ in range(n - k)]


__all__ = ["Executor", "one_axis"]
