"""What remains policy in a chained episode once the planner chooses from measurements.

The planner (``trainer.chain.planner``) picks sequences, moves and models from each
model's measured stage table (``trainer.chain.stage_table``); nothing in it is keyed to an
axis or to one set of weights. What is left are the few choices no table can make: how
long a stage's goal must hold before the next stage starts, when a stalled stage is cut,
how the tables' sparse cells are read. They live here, in one frozen object, so that an
evaluation or a request can set them (``EpisodeRequest.rules``) without monkeypatching,
and so that they enter every evaluation digest (``asdict`` of the request).

Each default says where it came from. The stage hold and the stall cut predate the
dev-set protocol (chosen on the paper's test set; ``docs/evaluation.md`` lists which set
chose what); the margins, ``retry_failed`` and the last move aimed at the target were
chosen on the dev set (``docs/results.md``).

A rule added later takes a default that keeps the episodes before it bit for bit (as
``action_smoothing`` 0 does), so what was measured before it (a sequence table's setting,
``sequence_table.completed``) still describes them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from trainer.rotation.validation import RequestError

MOVES = ("whole", "halves", "other_way", "out_and_back")
"""The ways a planned stage can be run (``planner.Planner.moves``): as one turn, as two half
turns, as two turns the other way round (2 pi less its angle, opposite sign), or as a turn
past its goal and one back."""


@dataclass(frozen=True)
class ChainRules:
    """The policy a chained episode follows where the stage tables say nothing."""

    stage_hold_steps: int = 3
    """A converging stage towards an intermediate goal ends once that goal has held within
    the success bar this many steps: long enough that a cube swinging through it does not
    count, short enough to leave most of a quick stage's budget to the next. A stage aimed
    at the final target runs until the read-out's own hold (``trainer.readout``). The stage
    tables are measured with this same hold, so their successes are this rule's."""
    stall_min_steps: int = 30
    stall_window: int = 20
    stall_gain: float = 0.01
    """A converging stage that has run ``stall_min_steps`` ends once ``stall_window`` steps
    passed without bringing the cube ``stall_gain`` rad closer to its goal than before: a
    primitive that stops short stays stopped (rotate-z halves that ended 0.12 rad off sat
    within 0.01 of it from about step 15 to 100), and the budget it held is the next
    stage's."""
    min_stage_angle: float = 0.05
    """Re-planned stages under this (rad), half the success bar, are not run: the palm's
    own settling tilt would otherwise ask for turns the goal does not need."""
    prior_strength: float = 4.0
    """How many stages' worth of its coarser cell's estimate a stage-table cell is shrunk
    towards (``stage_table.StageTable.success``): a cell of 3 stages says little on its own,
    one of 50 speaks for itself."""
    route_margin: float = 0.05
    """How much likelier (predicted success) another plan must be before a ``converge``
    re-plan leaves the route it is on: a gap under the tables' own noise is no evidence,
    and a switch costs a hand-over the prediction does not see."""
    move_margin: float = 0.03
    """How much likelier (predicted success) another way of running a stage must be than
    running it whole before the planner takes it: about two standard errors of a table cell
    of 100 stages near 0.98, and a longer way costs steps the prediction does not see (on the
    dev set, a +1.28 rad z correction went the other way round, as two turns of -2.5, on a
    0.01 gap)."""
    retry_failed: bool = False
    """Whether a ``converge`` re-plan may retry at once a move in the (axis, model, signed
    angle bin) cell a move just failed in. Off: a model that stalls short of a correction
    stalls there again (on the dev set's uniform goals a z correction of 0.13 rad stalled 8
    times in a row, the same model each time), so the next plan's first stage runs as
    another move, on another model, or by another route, whichever the tables then predict
    likeliest. Cleared by the next move that succeeds."""
    out_and_back: float = 0.5
    """How far past its goal (rad) an ``out_and_back`` move turns before it turns back."""
    score_holds: bool = False
    """Whether a plan's last move is scored as reached times held (its table's hold trials,
    ``StageTable.estimates`` with ``final``). Off: on the dev set's 100 uniform goals z-y-z
    made 94 with it against 97 without, on the same tables; the hold rate is read by the
    move's angle bin, where small turns hold best, so it made corrections run as halves
    whose second half then stalled (docs/results.md, "Hold trials")."""
    moves: tuple[str, ...] = MOVES
    """The move kinds the planner may choose among (``MOVES``); "whole" is always one."""
    unmeasured_success: float = 0.5
    """A stage's predicted success on a model without a stage table for these weights: an
    even chance, so an unmeasured model is never preferred to a measured one that is likely
    to make the turn, and plans of unmeasured models rank by their stage count alone."""

    action_smoothing: float = 0.0
    """Each action the hand is sent is this share of the one sent before plus the rest of
    the policy's (an exponential low-pass filter on the joint targets; 0: the policy's own,
    bit for bit). For a hand whose actions land late: with one step (40 ms) of action
    delay the policies, trained without it, overcorrect, swing the cube through the goal
    and drop it; smoothing trades speed for that (docs/robustness.md, "A filter for
    latency"). The filter restarts with every episode and runs across its stages."""

    def validate(self) -> None:
        """Refuse values that would make an episode unbounded or meaningless (RequestError)."""
        for name, (kind, lo, hi) in BOUNDS.items():
            value = getattr(self, name)
            if kind is int:
                ok = isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi
                what = f"an integer in [{lo:.0f}, {hi:.0f}]"
            else:
                ok = (isinstance(value, int | float) and not isinstance(value, bool)
                      and math.isfinite(value) and lo <= value <= hi)
                what = f"a number in [{lo:g}, {hi:g}]"
            if not ok:
                raise RequestError(f"rules.{name}", f"rules.{name} must be {what}, "
                                                    f"got {value!r}")
        for name in ("retry_failed", "score_holds"):
            if not isinstance(getattr(self, name), bool):
                raise RequestError(f"rules.{name}", f"rules.{name} must be true or false, "
                                                    f"got {getattr(self, name)!r}")
        if not isinstance(self.moves, tuple) or "whole" not in self.moves \
                or not set(self.moves) <= set(MOVES) or len(set(self.moves)) != len(self.moves):
            raise RequestError("rules.moves", f"rules.moves must list distinct moves of "
                                              f"{', '.join(MOVES)}, 'whole' among them; got "
                                              f"{self.moves!r}")

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def coerce(cls, value: ChainRules | Mapping[str, Any] | None) -> ChainRules:
        """``value`` as checked rules: None gives the defaults, a mapping overrides them
        field by field (an unknown key is a RequestError naming it)."""
        if value is None:
            return DEFAULT_RULES
        if isinstance(value, ChainRules):
            rules = value
        elif isinstance(value, Mapping):
            known = {f.name for f in fields(cls)}
            unknown = sorted(str(k) for k in value if k not in known)
            if unknown:
                raise RequestError(f"rules.{unknown[0]}", f"rules: unknown field "
                                                          f"{unknown[0]!r}; known: "
                                                          f"{', '.join(sorted(known))}")
            given = dict(value)
            if "moves" in given and isinstance(given["moves"], list):
                given["moves"] = tuple(given["moves"])
            rules = replace(DEFAULT_RULES, **given)
        else:
            raise RequestError("rules", f"rules must be an object of rule fields, got "
                                        f"{type(value).__name__}")
        rules.validate()
        return rules


BOUNDS: dict[str, tuple[type, float, float]] = {
    "stage_hold_steps": (int, 1, 1000),
    "stall_min_steps": (int, 1, 1000),
    "stall_window": (int, 1, 1000),
    "stall_gain": (float, 0.0, 1.0),
    "min_stage_angle": (float, 0.0, 0.5),
    "prior_strength": (float, 0.0, 1000.0),
    "route_margin": (float, 0.0, 1.0),
    "move_margin": (float, 0.0, 1.0),
    "out_and_back": (float, 0.0, math.pi / 2),
    "unmeasured_success": (float, 0.0, 1.0),
    "action_smoothing": (float, 0.0, 0.95),
}
"""Each numeric rule's kind and bounds (what ``validate`` checks and the HTTP schema says)."""


def field_help() -> dict[str, str]:
    """Each rule's documentation, its docstring's first sentence (for the HTTP schema)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(ChainRules))
    body = tree.body[0].body  # type: ignore[attr-defined]
    out: dict[str, str] = {}
    names: list[str] = []
    for node in body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and names:
            text = " ".join(str(node.value.value).split())
            for name in names:
                out[name] = text.split(". ")[0].rstrip(".") + "."
            names = []
    return out


DEFAULT_RULES = ChainRules()
"""The rules every episode follows unless its request sets others."""
