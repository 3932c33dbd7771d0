"""The per-case row: what one test-set episode of an evaluation keeps, as a typed record.

Every episode ``paper-tables`` or ``budget-curves`` runs ends as one row: the case, the
row family, the outcome, each stage's outcome, the models that ran and the digest that
decides it. Rows outlive the run: they go to the journals (``journal.Journal``) as they
finish and into the committed ``paper_tables.cases.jsonl.gz`` files, and later runs
(resume, ``--reuse``), ``stage-angles`` and the tables read them back. So the record is
a frozen dataclass that the code building, reusing and tallying rows names field by
field, and ``CaseRow.to_json``/``CaseRow.from_json`` are the one place its on-disk form is
spelled: the same keys, in the order the files have always had them, so a committed file
reads and writes again byte for byte.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from trainer.evaluation.testset import Case

STAGE_KEYS = ("axis", "angle", "steps", "success", "angle_error", "attempt")
"""What a row keeps of each stage of the episode record (its goal follows from the case)."""
ROW_KEYS = ("variant", "case_id", "suite", "sequence", "n_rotations", "seed", "success",
            "paper_success", "held_steps", "angle_error", "steps", "dropped", "stages",
            "models", "digest")
"""A row's JSON keys, in the files' order."""
OPTIONAL_KEYS = frozenset({"paper_success", "held_steps"})
"""Keys that rows written before the read-out carried them (most committed ones) lack."""


@dataclass(frozen=True, slots=True)
class StageRow:
    """One stage of an episode as its row keeps it, in the order the stages ran."""

    axis: str | None
    """The primitive's axis; None for an end-to-end episode's single stage."""
    angle: float
    steps: int
    success: bool
    """Whether the stage ended within 0.1 rad of its own goal."""
    angle_error: float
    attempt: int

    def to_json(self) -> dict[str, Any]:
        return {"axis": self.axis, "angle": self.angle, "steps": self.steps,
                "success": self.success, "angle_error": self.angle_error,
                "attempt": self.attempt}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> StageRow:
        """A stage of an episode record or of a row's JSON (further keys, a record's goal
        and model, are left out)."""
        return cls(axis=data["axis"], angle=data["angle"], steps=data["steps"],
                   success=data["success"], angle_error=data["angle_error"],
                   attempt=data["attempt"])


@dataclass(frozen=True, slots=True)
class CaseRow:
    """One episode of one row family on one test-set case: its outcome and provenance.

    Values are kept as the episode record gave them (no conversion), so a row written
    again is the row that was read.
    """

    variant: str
    """The row family's name (``variants.Variant.name``)."""
    case_id: str
    suite: str
    sequence: str
    """The case's sequence (the cell it belongs to), whatever sequence the plan ran."""
    n_rotations: int
    seed: int
    success: bool
    """The read-out's (``trainer.readout``): within 0.1 rad, not dropped, held."""
    paper_success: bool | None
    """The paper's read-out (the angle alone at the last step); None in rows written
    before it was kept, which leave the key out."""
    held_steps: int | None
    """Steps in a row at the end within 0.1 rad; None where the key is absent, as above."""
    angle_error: float
    steps: int
    dropped: bool
    stages: tuple[StageRow, ...]
    models: dict[str, str]
    """Model name -> sha256 of every model the episode ran."""
    digest: str
    """What decided the episode, hashed (``journal.job_digest``): equal digests, equal rows."""

    @property
    def key(self) -> tuple[str, str]:
        """(variant, case_id): what a run's rows are unique by and sorted on."""
        return self.variant, self.case_id

    @classmethod
    def from_record(cls, record: Mapping[str, Any], *, variant: str, case: Case,
                    digest: str) -> CaseRow:
        """The row of an episode record (``EpisodeRecord.to_dict``, a runner's output) of
        ``case`` run as row family ``variant``."""
        return cls(variant=variant, case_id=case.case_id, suite=case.suite,
                   sequence=case.sequence, n_rotations=case.n_rotations, seed=case.seed,
                   success=record["success"], paper_success=record.get("paper_success"),
                   held_steps=record.get("held_steps"), angle_error=record["angle_error"],
                   steps=record["steps"], dropped=record["dropped"],
                   stages=tuple(StageRow.from_json(s) for s in record["stages"]),
                   models=dict(record["models"]), digest=digest)

    def to_json(self) -> dict[str, Any]:
        """The row as the journals and cases files hold it (``ROW_KEYS``' order; an
        optional key that is None is left out)."""
        out: dict[str, Any] = {
            "variant": self.variant, "case_id": self.case_id, "suite": self.suite,
            "sequence": self.sequence, "n_rotations": self.n_rotations, "seed": self.seed,
            "success": self.success}
        if self.paper_success is not None:
            out["paper_success"] = self.paper_success
        if self.held_steps is not None:
            out["held_steps"] = self.held_steps
        out.update(angle_error=self.angle_error, steps=self.steps, dropped=self.dropped,
                   stages=[s.to_json() for s in self.stages], models=dict(self.models),
                   digest=self.digest)
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> CaseRow:
        """A row read back from a journal or cases file; a key it does not know, or a
        missing one other than ``OPTIONAL_KEYS``, is a ``ValueError``."""
        unknown = data.keys() - ROW_KEYS
        missing = set(ROW_KEYS) - data.keys() - OPTIONAL_KEYS
        if unknown or missing:
            raise ValueError(f"not a per-case row: unknown keys {sorted(unknown)}, missing "
                             f"{sorted(missing)} (case {data.get('case_id')!r})")
        return cls(variant=data["variant"], case_id=data["case_id"], suite=data["suite"],
                   sequence=data["sequence"], n_rotations=data["n_rotations"],
                   seed=data["seed"], success=data["success"],
                   paper_success=data.get("paper_success"),
                   held_steps=data.get("held_steps"), angle_error=data["angle_error"],
                   steps=data["steps"], dropped=data["dropped"],
                   stages=tuple(StageRow.from_json(s) for s in data["stages"]),
                   models=dict(data["models"]), digest=data["digest"])


def rows_for(found: Mapping[str, Mapping[str, Any]], digests: Iterable[str]
             ) -> dict[str, CaseRow]:
    """digest -> row, for those of ``digests`` that ``found`` holds (``Journal.load``'s
    digest -> JSON row): only the rows a run reuses are read into records."""
    return {d: CaseRow.from_json(found[d]) for d in digests if d in found}
