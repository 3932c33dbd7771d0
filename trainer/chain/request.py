"""What an episode request asks for, how it is checked, and what a finished episode records.

Light: numpy and the rotation core only, so a planner of evaluations (the paper
tables, an HTTP client) builds and checks requests without MuJoCo or torch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from trainer.chain.rules import ChainRules
from trainer.hand.perturbation import Perturbation, PerturbationError
from trainer.rotation.decompose import SEQUENCES
from trainer.rotation.quaternion import Quat
from trainer.rotation.validation import RequestError, check_quaternion, davenport_axes

AUTO_TILTED = "auto"
"""``tilted_stages``: as "aware", and the end-to-end ``rotate-xyz`` a candidate too for the
axes its stage table measured."""
PLAIN_TILTED = "plain"
"""``tilted_stages``: every stage runs on its axis's plain primitive (the paper's chain)."""
AWARE_TILTED = "aware"
"""``tilted_stages``: a stage runs on its axis's plain primitive or on a loaded chain-aware
variant of that axis, whichever the stage tables predict likelier from its start; never on
an end-to-end model, so a row of chain-aware primitives is charged their budget only (#12)."""
MODES = ("open_loop", "converge")
"""Chained modes: the paper's open loop and ``converge``, the closed loop. A mode named
``closed_loop`` (re-plan after every stage, retry in passes) was served until #36, where
it lost to both in every cell (43 / 20 / 3% on fresh z-y-z goals with ``split_large``);
it is refused now."""
REMOVED_MODES = {"closed_loop": "removed in #36; converge is the closed loop"}
"""Modes once served, and what a request naming one is told."""
RECORDS = ("summary", "trajectory", "full")
CHAINED = "chained"
DAVENPORT = "davenport"
END_TO_END = "end-to-end"
"""``EpisodeRecord.sequence`` of an episode run by an end-to-end model."""

CHAIN_LENGTH = 3
"""Stages of a full Davenport chain; converge and end-to-end get this many stage budgets."""
MAX_STEPS_PER_STAGE = 1000
MAX_BUDGET = CHAIN_LENGTH * MAX_STEPS_PER_STAGE
MAX_SEED = 2**63 - 1


def unit_quaternion(value: Any, field: str) -> np.ndarray:
    """A request field's quaternion, checked (RequestError names the field) and normalised."""
    q = check_quaternion(value, field)
    return q / np.linalg.norm(q)


def _integer(value: Any, name: str, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise RequestError(name, f"{name} must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise RequestError(name, f"{name} must be in {lo}..{hi}, got {value}")


@dataclass
class EpisodeRequest:
    """One episode to run; every field is checked by ``validate`` (errors name the field)."""

    target: Sequence[float] | None = None
    """Absolute world-frame target quaternion (w, x, y, z)."""
    rotation: Sequence[float] | None = None
    """Or a rotation relative to the settled start: target = rotation * start."""
    initial: Sequence[float] | None = None
    """Start orientation; None keeps the RotateZ task's seeded random start."""
    sequence: str = "auto"
    """A name in ``decompose.SEQUENCES`` or "auto" (or "davenport" with ``axes``)."""
    axes: Sequence[Any] | None = None
    """Davenport axes triple (names or vectors); then the sequence is "davenport"."""
    policy: str = CHAINED
    """"chained", or the name of an end-to-end model the executor holds."""
    mode: str = "open_loop"
    split_large: bool = False
    steps_per_stage: int = 100
    seed: int = 0
    record: str = "trajectory"
    """"summary" (no trajectory), "trajectory" (cube poses) or "full" (+ actions, observations)."""
    budget: int | None = None
    """Total steps for converge and end-to-end; None = CHAIN_LENGTH * steps_per_stage."""
    tilted_stages: str = AUTO_TILTED
    """Which models may run a chained stage beside its axis's plain primitive; of those the
    planner runs the one its stage table predicts likeliest from the stage's start
    (``planner.Planner.choose``). "aware": the axis's chain-aware variants
    (``select_handover``, ``select_tilted``); "auto": also the end-to-end ``rotate-xyz``
    where its table measured the axis; "plain": the primitive only, the paper's chain; or
    the name of a loaded end-to-end model, which then runs every stage that starts tilted
    (``planner.starts_tilted``; the others stay on the primitives)."""
    perturbation: Perturbation | Mapping[str, Any] | None = None
    """Latency, noise and physics off nominal for this episode (``trainer.hand.perturbation``:
    a spec or a mapping of its fields); None, the nominal simulator."""
    rules: ChainRules | Mapping[str, Any] | None = None
    """The chain's policy where the stage tables say nothing (``trainer.chain.rules``: hold
    steps, the stall cut, how sparse table cells are read; a mapping overrides the defaults
    field by field); None, ``DEFAULT_RULES``."""

    def validate(self) -> None:
        """Refuse anything that would be unbounded work or an ambiguous episode."""
        if (self.target is None) == (self.rotation is None):
            raise RequestError(None, "give exactly one of target and rotation")
        for name in ("target", "rotation", "initial"):
            value = getattr(self, name)
            if value is not None:
                check_quaternion(value, name)
        _integer(self.steps_per_stage, "steps_per_stage", 1, MAX_STEPS_PER_STAGE)
        if self.budget is not None:
            _integer(self.budget, "budget", 1, MAX_BUDGET)
        _integer(self.seed, "seed", 0, MAX_SEED)
        if self.mode not in MODES:
            why = REMOVED_MODES.get(self.mode) if isinstance(self.mode, str) else None
            raise RequestError("mode", f"mode must be one of {', '.join(MODES)}, "
                                       f"not {self.mode!r}" + (f" ({why})" if why else ""))
        if self.record not in RECORDS:
            raise RequestError("record", f"record must be one of {', '.join(RECORDS)}, "
                                         f"not {self.record!r}")
        if not isinstance(self.split_large, bool):
            raise RequestError("split_large", f"split_large must be true or false, "
                                              f"got {self.split_large!r}")
        if self.axes is not None:
            if self.sequence not in ("auto", DAVENPORT):
                raise RequestError("sequence", f"sequence must be 'davenport' (or 'auto') when "
                                               f"axes are given, not {self.sequence!r}")
            davenport_axes(self.axes)  # names, vectors and orthogonality, before any step
        elif self.sequence not in (*SEQUENCES, "auto"):
            raise RequestError("sequence", f"sequence must be 'auto' or one of "
                                           f"{', '.join(SEQUENCES)}, not {self.sequence!r}")
        if not isinstance(self.policy, str) or not self.policy:
            raise RequestError("policy", "policy must be 'chained' or the name of an "
                                         "end-to-end model")
        if not isinstance(self.tilted_stages, str) or not self.tilted_stages:
            raise RequestError("tilted_stages", f"tilted_stages must be '{AUTO_TILTED}', "
                                                f"'{AWARE_TILTED}', '{PLAIN_TILTED}' or a "
                                                f"model's name")
        self.perturbation_spec()
        _ = self.chain_rules

    def perturbation_spec(self) -> Perturbation | None:
        """``perturbation`` as a checked spec (RequestError names the key at fault)."""
        try:
            return Perturbation.coerce(self.perturbation)
        except PerturbationError as exc:
            name = "perturbation" if exc.field is None else f"perturbation.{exc.field}"
            raise RequestError(name, f"perturbation: {exc.message}") from None
        except TypeError as exc:  # e.g. a mapping given as a list of pairs
            raise RequestError("perturbation", f"perturbation: {exc}") from None

    @property
    def chain_rules(self) -> ChainRules:
        """``rules`` as checked rules (RequestError names the field at fault)."""
        return ChainRules.coerce(self.rules)

    @property
    def total_budget(self) -> int:
        """Steps a converge or end-to-end episode may use."""
        return self.budget if self.budget is not None else CHAIN_LENGTH * self.steps_per_stage

    @property
    def resolved_sequence(self) -> str:
        return DAVENPORT if self.axes is not None else self.sequence

    def axis_vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The Davenport triple as unit vectors (None without ``axes``)."""
        return None if self.axes is None else davenport_axes(self.axes)


@dataclass
class StageRecord:
    """One stage as it ran: what it aimed at, with which model, and where it ended."""

    axis: str | None
    """The primitive's axis; None for an end-to-end model's single stage."""
    angle: float
    goal: Quat
    model: str
    steps: int
    success: bool
    """theta < SUCCESS_THRESHOLD to this stage's goal at the stage's end."""
    angle_error: float
    attempt: int
    """``converge``'s round this stage ran in (0: the first plan's; each re-plan, or hold
    of the target, starts the next); 0 in open loop and end to end."""
    move: str = "whole"
    """How the planned stage this belongs to ran (``rules.MOVES``: "whole", "halves",
    "other_way", "out_and_back"), or "hold": the target held by the last move's model."""
    part: int = 0
    """Which of its move's turns this is (0, or 1 for the second of two): the two halves
    of one turn share an attempt and a planned angle, and this tells them apart."""


@dataclass
class EpisodeRecord:
    """A finished episode; ``to_dict`` is JSON-ready."""

    success: bool
    """``trainer.readout``'s: within 0.1 rad, held for the last 25 steps, not dropped."""
    angle_error: float
    steps: int
    dropped: bool
    seed: int
    sequence: str
    target: Quat
    initial: Quat
    """The settled start orientation the decomposition started from."""
    stages: list[StageRecord] = field(default_factory=list)
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)
    models: dict[str, str] = field(default_factory=dict)
    reason: str | None = None
    """Why the episode stopped before its plan or budget did: a ``converge`` re-plan asked
    for a stage that no loaded primitive can run. None when it ran its course."""
    readout: str = ""
    """How ``success`` was read (``trainer.readout.READOUT``: within the bar of the target,
    not dropped, held for the last ``HOLD_STEPS`` steps of the episode)."""
    held_steps: int = 0
    """Steps in a row at the episode's end within the bar of the target."""
    paper_success: bool = False
    """The paper's read-out, for comparison only: the angle alone at the last step
    (``trainer.readout.PAPER_READOUT``), drops not checked."""

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["target"], out["initial"] = list(self.target), list(self.initial)
        out["stages"] = [{**asdict(s), "goal": list(s.goal)} for s in self.stages]
        out["trajectory"] = {k: v.tolist() for k, v in self.trajectory.items()}
        out["models"] = dict(self.models)
        return out
