"""Request and response bodies, split by endpoint; the OpenAPI schema is generated from these.

Limits that depend on settings (batch size, steps per stage) are checked in
the handlers (MAX_BATCH: in the validation, see ``max_batch_rows``), so the
committed ``openapi.yaml`` does not change with them.
"""

from __future__ import annotations

from contextvars import ContextVar
from typing import Annotated, Any, Literal, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    FiniteFloat,
    Tag,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic.json_schema import SkipJsonSchema
from pydantic_core import PydanticCustomError

from service.rotation import PASS_THROUGH, Bounded, Rotation, Vec3, Vec4
from trainer.chain.request import AWARE_TILTED, MODES, REMOVED_MODES
from trainer.chain.rules import BOUNDS as RULE_BOUNDS
from trainer.chain.rules import DEFAULT_RULES, MOVES, field_help
from trainer.chain.stage_table import TIPPED_EDGES
from trainer.hand.constants import ACTION_DIM, GOAL_DIM, OBS_DIM
from trainer.hand.perturbation import field_specs
from trainer.rotation.validation import RequestError, davenport_axes

SequenceName = Literal["zxz", "zyz", "xyx", "xzx", "yxy", "yzy",
                       "xyz", "xzy", "yxz", "yzx", "zxy", "zyx", "auto", "davenport"]
"""``decompose.SEQUENCES``, "auto" and "davenport", written out (``tests/test_openapi.py``
checks they stay the trainer's list)."""
DEFAULT_EPISODE_SEQUENCE: SequenceName = "zyz"
"""``/episode``'s first plan when a request names none: z-y-z, whose chain (y and z
primitives, ``converge``, ``aware``) is the best measured on the whole test set
(``results/zyz-yz``, #12). A goal that needs ``rotate-x`` names its sequence (z-x-z, x-y-x)
or "auto"."""
AxisName = Literal["x", "y", "z"]
Axis = AxisName | Vec3
AxesTriple = Annotated[list[Axis], Field(min_length=3, max_length=3)]
BASIS = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


class Strict(Bounded):
    """Unknown fields are refused (a typo such as 'seeed' must not silently use a default),
    and values are not coerced ("yes" is no bool, 3.0 no step count)."""

    model_config = ConfigDict(extra="forbid", strict=True)


def axis_vectors(axes: list[Any]) -> list[list[float]]:
    """Axis names to vectors the trainer can normalise without under- or overflow.

    Like quaternions (``rotation.scaled_quaternion``), ordinary vectors pass
    bit for bit and extreme ones are divided by their largest entry.
    """
    out = []
    for a in axes:
        if isinstance(a, str):
            out.append(list(BASIS[a]))
            continue
        scale = max(abs(float(v)) for v in a)
        inside = PASS_THROUGH[0] <= scale <= PASS_THROUGH[1] or scale == 0.0
        out.append([float(v) for v in a] if inside else [float(v) / scale for v in a])
    return out


def _check_axes(axes: list[Any] | None) -> list[Any] | None:
    """Non-zero axes with a2 orthogonal to a1 and a3: the trainer's own check of a triple
    (``trainer.rotation.validation``), on the vectors the trainer will be given."""
    if axes is not None:
        try:
            davenport_axes(axis_vectors(axes), field=None)
        except RequestError as exc:  # pydantic names the field: the message alone
            raise ValueError(exc.message) from None
    return axes


# --------------------------------------------------------------------------- /decompose
class DecomposeRequest(Strict):
    target: Rotation = Field(description="Goal orientation (world frame).")
    initial: Rotation | SkipJsonSchema[None] = Field(
        None, description="Start orientation; default identity.")
    sequence: SequenceName = Field(
        "zxz", description="Extrinsic axis sequence, 'auto' (fewest stages), or 'davenport' "
                           "(with axes).")
    axes: AxesTriple | SkipJsonSchema[None] = Field(
        None, description="Davenport triple (names or vectors); a2 orthogonal to a1 and a3.")
    split_large: bool = Field(False, description="Run |angle| > pi/2 as a pi/2 step + the rest.")

    @field_validator("axes")
    @classmethod
    def _axes_orthogonal(cls, value: list[Any] | None) -> list[Any] | None:
        return _check_axes(value)

    @model_validator(mode="after")
    def _sequence_matches_axes(self) -> Self:
        if self.axes is not None and self.sequence not in ("davenport",) \
                and "sequence" in self.model_fields_set:
            raise ValueError(f"give either sequence={self.sequence!r} or axes, not both")
        if self.axes is None and self.sequence == "davenport":
            raise ValueError("sequence 'davenport' needs axes: three axes a1, a2, a3")
        return self


class StageOut(BaseModel):
    axis: str = Field(description="'x', 'y', 'z', or the axis coordinates for other axes.")
    axis_vector: list[float]
    angle: float = Field(description="Radians, extrinsic (about the world axis).")
    goal: list[float] = Field(description="Absolute orientation after the stage, [w, x, y, z].")


class DecomposeResponse(BaseModel):
    sequence: str = Field(description="The sequence used ('auto' resolved).")
    axes: list[list[float]]
    angles: list[float] = Field(description="The three angles, first applied first.")
    initial: list[float]
    target: list[float]
    relative: list[float] = Field(description="target * initial^-1, [w, x, y, z].")
    n_rotations: int
    stages: list[StageOut]
    recomposition_error: float = Field(description="Angle (rad) from the last goal to target.")
    elapsed_s: float


# --------------------------------------------------------------------------- /act
MAX_BATCH_LIMIT = 100_000
"""The largest MAX_BATCH a deployment may set; the schema's bound on a batch's rows."""

max_batch_rows: ContextVar[int] = ContextVar("max_batch_rows", default=MAX_BATCH_LIMIT)
"""This request's MAX_BATCH, set by ``RequestGuard`` before the body is validated.

The committed schema cannot carry a deployment setting, yet a batch over
MAX_BATCH must be refused before its numbers are looked at; the guard runs in
the request's own task, so the value it sets is the one this validation sees.
"""


def _row(width: int) -> Any:
    """Exactly ``width`` finite numbers; the first bad element ends the validation."""
    return Field(min_length=width, max_length=width, fail_fast=True)


_BATCH = Field(min_length=1, max_length=MAX_BATCH_LIMIT, fail_fast=True)


def _row_or_batch(value: Any) -> str:
    """Which union member to validate: only one, so a bad body reports one member's errors."""
    return "Batch" if isinstance(value, list) and value and isinstance(value[0], list) else "Row"


def _rows_schema(width: int) -> dict[str, Any]:
    """One row of ``width`` numbers, or a non-empty batch of such rows (validated as such)."""
    row = {"type": "array", "items": {"type": "number"}, "minItems": width, "maxItems": width}
    return {"anyOf": [row, {"type": "array", "items": row, "minItems": 1}]}


# One row of OBS_DIM (GOAL_DIM) numbers, or a non-empty batch of such rows. Bounded
# everywhere and fail-fast, with an explicit discriminator instead of a plain union: a
# plain ``list[float] | list[list[float]]`` tried both members and collected an error per
# element, so a 1.9 MB body of strings held the event loop for seconds and hundreds of MB
# before its 422.
ObsRow = Annotated[list[FiniteFloat], _row(OBS_DIM)]
GoalRow = Annotated[list[FiniteFloat], _row(GOAL_DIM)]
ObsRows = Annotated[
    Annotated[ObsRow, Tag("Row")] | Annotated[list[ObsRow], _BATCH, Tag("Batch")],
    Discriminator(_row_or_batch), WithJsonSchema(_rows_schema(OBS_DIM))]
GoalRows = Annotated[
    Annotated[GoalRow, Tag("Row")] | Annotated[list[GoalRow], _BATCH, Tag("Batch")],
    Discriminator(_row_or_batch), WithJsonSchema(_rows_schema(GOAL_DIM))]


def _rows(value: Any, width: int, name: str) -> Any:
    """Shape first, in O(rows): the count and width of every row, with messages that say so.

    Runs before the element validation, so a body of the wrong shape is refused
    without looking at its numbers; a batch over MAX_BATCH_LIMIT rows likewise
    or over this deployment's MAX_BATCH (``max_batch_rows``).
    """
    if not isinstance(value, list):
        return value  # the type validation names it
    rows = value if value and isinstance(value[0], list) else [value]
    limit = min(max_batch_rows.get(), MAX_BATCH_LIMIT)
    if rows is value and len(rows) > limit:
        raise PydanticCustomError("batch_too_large",
                                  "batch of {rows} rows exceeds MAX_BATCH={limit}",
                                  {"rows": len(rows), "limit": limit})
    for i, row in enumerate(rows):
        if not isinstance(row, list):
            raise ValueError(f"{name} row {i} is not a list of {width} numbers")
        if len(row) != width:
            where = f"row {i} has" if rows is value else "has"
            raise ValueError(f"{name} {where} {len(row)} values; expected {width}")
    return value


class ActRequest(Strict):
    model: str = Field(min_length=1, max_length=200, description="A name from GET /models.",
                       examples=["rotate-z"])
    observation: ObsRows = Field(
        description=f"[{OBS_DIM}] or [B][{OBS_DIM}], B up to MAX_BATCH.")
    desired_goal: GoalRows = Field(
        description=f"[{GOAL_DIM}] or [B][{GOAL_DIM}].")

    @field_validator("observation", mode="before")
    @classmethod
    def _obs_width(cls, value: Any) -> Any:
        return _rows(value, OBS_DIM, "observation")

    @field_validator("desired_goal", mode="before")
    @classmethod
    def _goal_width(cls, value: Any) -> Any:
        return _rows(value, GOAL_DIM, "desired_goal")


class ActResponse(BaseModel):
    model: str
    sha256: str
    action: list[float] | list[list[float]] = Field(
        description=f"[{ACTION_DIM}] or [B][{ACTION_DIM}].")
    elapsed_s: float


# --------------------------------------------------------------------------- /episode
_PERTURBATION = field_specs()


def _perturbation_field(name: str) -> Any:
    """A ``PerturbationBody`` field with the trainer's default, bounds and help."""
    spec = _PERTURBATION[name]
    unit = f" ({spec['unit']})" if spec["unit"] else ""
    return Field(spec["default"], ge=spec["min"], le=spec["max"],
                 description=spec["help"] + unit)


class PerturbationBody(Strict):
    """Latency, noise and physics off nominal for one episode; an absent field keeps its
    nominal value (docs/robustness.md)."""

    # the trainer's ``Perturbation`` fields, bounds and help (tests/test_perturbation_service)

    delay_steps: int = _perturbation_field("delay_steps")
    delay_substeps: int = _perturbation_field("delay_substeps")
    obs_qpos_std: float = _perturbation_field("obs_qpos_std")
    obs_qvel_std: float = _perturbation_field("obs_qvel_std")
    obs_cube_pos_std: float = _perturbation_field("obs_cube_pos_std")
    obs_cube_quat_std: float = _perturbation_field("obs_cube_quat_std")
    action_std: float = _perturbation_field("action_std")
    friction_scale: float = _perturbation_field("friction_scale")
    mass_scale: float = _perturbation_field("mass_scale")
    damping_scale: float = _perturbation_field("damping_scale")
    kp_scale: float = _perturbation_field("kp_scale")


_RULE_HELP = field_help()


def _rule_field(name: str) -> Any:
    """A ``RulesBody`` field with the trainer's default, bounds and help."""
    _, lo, hi = RULE_BOUNDS[name]
    return Field(getattr(DEFAULT_RULES, name), ge=lo, le=hi,
                 description=_RULE_HELP.get(name, ""))


MoveName = Literal[MOVES]  # type: ignore[valid-type]


class RulesBody(Strict):
    """The chain's policy where the models' stage tables say nothing; an absent field keeps
    its default (``trainer.chain.rules``, docs/chain.md)."""

    # the trainer's ``ChainRules`` fields, bounds and help (tests/test_service_api)

    stage_hold_steps: int = _rule_field("stage_hold_steps")
    stall_min_steps: int = _rule_field("stall_min_steps")
    stall_window: int = _rule_field("stall_window")
    stall_gain: float = _rule_field("stall_gain")
    min_stage_angle: float = _rule_field("min_stage_angle")
    prior_strength: float = _rule_field("prior_strength")
    route_margin: float = _rule_field("route_margin")
    move_margin: float = _rule_field("move_margin")
    retry_failed: bool = Field(DEFAULT_RULES.retry_failed,
                               description=_RULE_HELP.get("retry_failed", ""))
    out_and_back: float = _rule_field("out_and_back")
    score_holds: bool = Field(DEFAULT_RULES.score_holds,
                              description=_RULE_HELP.get("score_holds", ""))
    unmeasured_success: float = _rule_field("unmeasured_success")
    action_smoothing: float = _rule_field("action_smoothing")
    moves: list[MoveName] = Field(list(DEFAULT_RULES.moves), min_length=1,
                                  max_length=len(MOVES),
                                  description=_RULE_HELP.get("moves", ""))


class EpisodeBody(Strict):
    # Exactly one of target and rotation, said in the schema too.
    model_config = ConfigDict(json_schema_extra={"oneOf": [{"required": ["target"]},
                                                           {"required": ["rotation"]}]})

    target: Rotation | SkipJsonSchema[None] = Field(
        None, description="Absolute world-frame goal.")
    rotation: Rotation | SkipJsonSchema[None] = Field(
        None, description="Or a rotation relative to the settled start: target = rotation * start.")
    initial: Rotation | SkipJsonSchema[None] = Field(
        None, description="Start orientation; default the RotateZ task's seeded random start.")
    sequence: SequenceName = Field(
        DEFAULT_EPISODE_SEQUENCE, description=(
            "Extrinsic axis sequence of the first plan (converge re-plans choose again among "
            "every sequence of the loaded primitives), 'auto' (the plan the models' stage "
            "tables predict likeliest, over every proper and Tait-Bryan sequence), or "
            "'davenport' with axes (the default when axes are given). Default z-y-z: the "
            "best measured chain (docs/chain.md)."))
    axes: AxesTriple | SkipJsonSchema[None] = None
    policy: str = Field("chained", min_length=1, max_length=200,
                        description="'chained' or the name of an end-to-end model.",
                        examples=["chained", "rotate-xyz"])
    mode: Literal["open_loop", "converge"] = Field(
        "converge", description=(
            "converge (default), the closed loop: re-plan from the cube's pose after every "
            "stage until the target holds, each stage run whole, in halves, the other way "
            "round or out and back, whichever the models' stage tables predict likeliest, a "
            "stalled stage cut short; open_loop: the paper's method, every stage its whole "
            "steps_per_stage. (closed_loop, served until #36, is refused: converge is the "
            "closed loop.)"))
    split_large: bool = False
    steps_per_stage: int = Field(100, ge=1, description="Capped by MAX_STEPS_PER_STAGE.")
    budget: Annotated[int, Field(ge=1)] | SkipJsonSchema[None] = Field(
        None, description="Total steps for converge and end-to-end; default 3 stages.")
    seed: int = Field(0, ge=0, le=2**63 - 1)
    record: Literal["summary", "trajectory", "full"] = "trajectory"
    tilted_stages: str = Field(
        AWARE_TILTED, min_length=1, max_length=200,
        examples=["aware", "auto", "plain", "rotate-xyz"],
        description=("Which models may run a chained stage beside its axis's primitive; of "
                     "those, the one its stage table predicts likeliest from the stage's "
                     "start runs it. 'aware' (default): the axis's chain-aware variants "
                     "(/models 'handover' and 'tilted'), never an end-to-end model; 'auto': "
                     "also rotate-xyz where its table measured the axis; 'plain': the "
                     "primitive only, as in the paper; or an end-to-end model's name: it "
                     f"runs every stage that starts tilted (the cube's own z axis "
                     f"{TIPPED_EDGES[0]} rad or more from upright), the others stay on the "
                     "primitives."))
    perturbation: PerturbationBody | SkipJsonSchema[None] = Field(
        None, description=("Stress-test the served controller: action latency, observation "
                           "and action noise, the cube's friction and mass, the hand's damping "
                           "and gains off nominal (docs/robustness.md). Noises are seeded by "
                           "the episode's seed. Default: the nominal simulator."))
    rules: RulesBody | SkipJsonSchema[None] = Field(
        None, description=("The chain's policy where the models' stage tables say nothing: "
                           "hold steps, the stall cut, how sparse table cells are read, the "
                           "moves a stage may run as. Default: the trainer's DEFAULT_RULES."))

    @field_validator("axes")
    @classmethod
    def _axes_orthogonal(cls, value: list[Any] | None) -> list[Any] | None:
        return _check_axes(value)

    @field_validator("mode", mode="before")
    @classmethod
    def _mode_not_removed(cls, value: Any) -> Any:
        """A mode served once and removed (``closed_loop``) is told what to ask for instead;
        any other value is the Literal's to refuse."""
        if isinstance(value, str) and value in REMOVED_MODES:
            allowed = " or ".join(repr(m) for m in MODES)
            raise ValueError(f"Input should be {allowed}: {value!r} was {REMOVED_MODES[value]}")
        return value

    @model_validator(mode="after")
    def _one_goal(self) -> Self:
        if (self.target is None) == (self.rotation is None):
            raise ValueError("give exactly one of target (absolute) and rotation (relative)")
        return self

    @property
    def resolved_sequence(self) -> str:
        """The sequence asked for: with axes and no sequence given, 'davenport' (the default
        z-y-z names axes of its own)."""
        if self.axes is not None and "sequence" not in self.model_fields_set:
            return "davenport"
        return self.sequence


class EpisodeStage(BaseModel):
    axis: str | None = Field(description="None for an end-to-end model's single stage.")
    angle: float
    goal: list[float]
    model: str
    steps: int
    success: bool
    angle_error: float
    attempt: int = Field(description="converge's round this stage ran in (0: the first "
                                     "plan's; each re-plan starts the next); 0 in open loop "
                                     "and end to end.")
    move: Literal["whole", "halves", "other_way", "out_and_back", "hold"] = Field(
        description="How the planned turn this stage belongs to ran: whole, as two halves, "
                    "the other way round (two turns summing to 2 pi less its angle), out "
                    "past its goal and back, or 'hold': the target held by the last model.")
    part: int = Field(description="Which turn of its move this is: 0, or 1 for the second "
                                  "of two (the two halves of one turn share attempt and "
                                  "angle).")


class Trajectory(BaseModel):
    quaternion: list[list[float]] = Field(description="[T][4] cube orientation, T = steps + 1.")
    position: list[list[float]] = Field(description="[T][3] cube position.")
    action: list[list[float]] | None = Field(
        None, description=f"[T-1][{ACTION_DIM}] when record='full'.")
    observation: list[list[float]] | None = Field(
        None, description=f"[T][{OBS_DIM}] when record='full'.")


class EpisodeResponse(BaseModel):
    success: bool = Field(description="Within 0.1 rad of the target, not dropped, and held "
                                      "there for the episode's last 25 steps (see readout).")
    readout: str = Field(description="How success was read: 'held-25', the project's one "
                                     "read-out for every mode and evaluation.")
    held_steps: int = Field(description="Steps in a row at the end within 0.1 rad of the "
                                        "target.")
    paper_success: bool = Field(description="The paper's read-out, for comparison only: the "
                                            "angle alone at the last step, drops not checked.")
    angle_error: float = Field(description="Final sign-invariant angle to target (rad).")
    steps: int
    dropped: bool
    seed: int
    sequence: str
    target: list[float]
    initial: list[float] = Field(description="The settled start orientation.")
    stages: list[EpisodeStage]
    trajectory: Trajectory | None = Field(description="None when record='summary'.")
    models: dict[str, str] = Field(description="Model name -> sha256 of the weights used.")
    reason: str | None = Field(
        None, description="Why a converge episode stopped early (a re-plan needed a stage "
                          "no loaded primitive runs); null when it ran its course.")
    elapsed_s: float


# --------------------------------------------------------------------------- /models, health
class StageTableInfo(BaseModel):
    digest: str = Field(description="sha256 of the table's cells: part of every evaluation "
                                    "digest of an episode that may run this model.")
    stages: int = Field(description="Stages measured.")
    success: float = Field(description="Their pooled success (goal held, undropped).")
    dropped: int
    probes: int | None = Field(None, description="Two-stage probes the measurement ran.")
    seed_base: int | None = Field(None, description="Env seed of probe 0 (dev seeds).")


class ModelInfo(BaseModel):
    name: str
    task: str
    axis: str | None
    env_steps: int | None = Field(description="Env steps this model's own run trained.")
    budget_env_steps: int | None = Field(
        None, description="Env steps its whole lineage trained: a model fine-tuned from "
                          "another's learner counts its parent's steps too (its training "
                          "budget); null if not recorded.")
    success: float | None = Field(description="Measured success on its own task; null if none.")
    evaluated_episodes: int | None
    untrained: bool
    sha256: str
    versions: dict[str, str]
    stage_table: StageTableInfo | None = Field(
        None, description="The measured stage table the planner scores this model's stages "
                          "from (trainer stage-table); null: unmeasured, its stages are "
                          "predicted at the rules' unmeasured_success.")


class SequenceRowInfo(BaseModel):
    episodes: int
    succeeded: int
    dropped: int
    predicted: float = Field(description="The mean open-loop score of its first plans.")
    shift: float = Field(description="The logit shift 'auto' adds to its first plans' scores.")


class SequenceTableInfo(BaseModel):
    digest: str = Field(description="sha256 of what the planner reads of it: part of every "
                                    "evaluation digest of an episode that may use it.")
    applies: bool = Field(description="Whether it measured exactly the models the chain "
                                      "runs now (by weights hash); if not, 'auto' ranks "
                                      "first plans uncalibrated.")
    setting: dict[str, Any] = Field(description="The episode setting it measured (mode, "
                                                "tilted_stages, steps, budget, rules): a "
                                                "request of another setting is uncalibrated.")
    seed: int | None = Field(None, description="The robustness goal stream it measured (dev).")
    goals: int | None = None
    sequences: dict[str, SequenceRowInfo]


class ModelsResponse(BaseModel):
    models: list[ModelInfo]
    primitives: dict[str, str] = Field(
        description="Axis -> the model chained episodes use for it.")
    unresolved: dict[str, str] = Field(
        description="Axis -> why no model chains it (e.g. two claim it and PRIMITIVES names "
                    "neither); chained episodes that need it are refused.")
    tilted: dict[str, str] = Field(
        default_factory=dict,
        description="Axis -> the chain-aware variant (e.g. rotate-z-tilted) that may run the "
                    "axis's stages beside the primitive, where its stage table predicts it "
                    "likelier. An end-to-end model here may run them only under "
                    "tilted_stages 'auto'. Each stage's record in /episode names the model "
                    "that ran it.")
    handover: dict[str, str] = Field(
        default_factory=dict,
        description="Axis -> the chain-aware variant (e.g. rotate-y-handover) that may run "
                    "the axis's stages beside the primitive, where its stage table predicts "
                    "it likelier: it trained from where chained stages leave the hand.")
    sequence_table: SequenceTableInfo | None = Field(
        None, description="How each sequence's first plans fared as whole converge "
                          "episodes on dev goals (trainer sequence-table): 'auto' ranks a "
                          "converge episode's first plans by it. null: none measured.")


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    status: Literal["ready"] = "ready"
    models: int
    pool_threads: int


__all__ = [
    "ActRequest", "ActResponse", "DecomposeRequest", "DecomposeResponse", "EpisodeBody",
    "EpisodeResponse", "Health", "ModelInfo", "ModelsResponse", "Ready", "Rotation", "Vec4",
]
