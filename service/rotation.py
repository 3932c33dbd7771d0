"""The request's rotation object: exactly one of quaternion, euler, rotvec or matrix.

Every form is checked here, in the schema, so a bad value is refused with the
name of its field before any work is queued; the conversion to a (w, x, y, z)
unit quaternion is scipy's, the convention the API documents.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, field_validator, model_validator
from pydantic.json_schema import SkipJsonSchema
from pydantic_core import PydanticCustomError
from scipy.spatial.transform import Rotation as ScipyRotation

from trainer.rotation.validation import RequestError, check_quaternion

MATRIX_TOL = 1e-6
"""Largest |M^T M - I| entry (and |det M - 1|) accepted as a rotation matrix."""
MAX_ANGLE = 1e6
"""Largest |angle| accepted (rad; degrees for Euler in degrees): beyond, floats lose the turn."""

Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
Matrix3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]
Angle = Annotated[FiniteFloat, Field(ge=-MAX_ANGLE, le=MAX_ANGLE)]
Angles3 = Annotated[list[Angle], Field(min_length=3, max_length=3)]
EulerSequence = Literal[
    "xyx", "xyz", "xzx", "xzy", "yxy", "yxz", "yzx", "yzy", "zxy", "zxz", "zyx", "zyz",
    "XYX", "XYZ", "XZX", "XZY", "YXY", "YXZ", "YZX", "YZY", "ZXY", "ZXZ", "ZYX", "ZYZ",
]
"""scipy's sequences: every axis triple whose neighbours differ, extrinsic then intrinsic."""


MAX_UNKNOWN_FIELDS = 8
"""More unknown keys than this in one object are refused with a single error."""


class Bounded(BaseModel):
    """An object whose unknown keys cost one error, however many there are.

    ``extra="forbid"`` reports an error per unknown key, and turning 150,000 of
    them (a 1.7 MB body) into the 422 held the event loop for a second; a few
    are still reported one by one, with their names as the field.
    """

    @model_validator(mode="before")
    @classmethod
    def _few_unknown_fields(cls, data: Any) -> Any:
        if isinstance(data, dict) and len(data) > len(cls.model_fields):
            unknown = [k for k in data if k not in cls.model_fields]
            if len(unknown) > MAX_UNKNOWN_FIELDS:
                names = ", ".join(repr(str(k))[:40] for k in unknown[:3])
                raise PydanticCustomError(
                    "too_many_unknown_fields",
                    "{count} unknown fields ({names}, ...): not part of the request schema",
                    {"count": len(unknown), "names": names})
        return data


PASS_THROUGH = (1e-3, 1e3)
"""Quaternions whose largest entry lies in this range reach the trainer as sent."""


def scaled_quaternion(values: list[float]) -> np.ndarray:
    """A non-zero 4-vector that the trainer can normalise without under- or overflow.

    A quaternion of ordinary size is passed on bit for bit, so the trainer
    normalises it exactly as it does in process (``service.remote_eval``
    relies on that); only extreme ones are first divided by their largest entry.
    Then the trainer's own check (``trainer.rotation.validation``) has its say.
    """
    q = np.asarray(values, dtype=np.float64)
    scale = float(np.max(np.abs(q)))
    if scale != 0.0 and not PASS_THROUGH[0] <= scale <= PASS_THROUGH[1]:
        q = q / scale
    try:
        return check_quaternion(q, None)
    except RequestError as exc:  # pydantic names the field: the message alone
        raise ValueError(exc.message) from None


class Euler(Bounded):
    """Three angles about the axes of ``sequence`` (scipy's convention)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    sequence: EulerSequence = Field(
        description="Lower case: extrinsic (world) axes; upper case: intrinsic (body) axes. "
                    "Neighbouring axes differ.",
        examples=["zxz", "XYZ"],
    )
    angles: Angles3
    degrees: bool = False


class Rotation(Bounded):
    """An orientation or rotation; give exactly one of the four forms."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        # Exactly one form, said in the schema too (so generated clients and fuzzers know).
        json_schema_extra={"minProperties": 1, "maxProperties": 1,
                           "examples": [{"quaternion": [1.0, 0.0, 0.0, 0.0]},
                                        {"euler": {"sequence": "zxz", "angles": [0.5, 1.0, 0.0]}}]},
    )

    # SkipJsonSchema: null is the absent default, never a value a client should send.
    quaternion: Vec4 | SkipJsonSchema[None] = Field(
        None, description="[w, x, y, z], any non-zero norm.")
    euler: Euler | SkipJsonSchema[None] = None
    rotvec: Angles3 | SkipJsonSchema[None] = Field(None, description="Axis times angle, radians.")
    matrix: Matrix3 | SkipJsonSchema[None] = Field(
        None, description="Row-major 3x3, orthonormal, det +1.")

    @field_validator("quaternion")
    @classmethod
    def _nonzero(cls, value: list[float] | None) -> list[float] | None:
        if value is not None:
            scaled_quaternion(value)
        return value

    @field_validator("matrix")
    @classmethod
    def _orthonormal(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return value
        m = np.asarray(value, dtype=np.float64)
        with np.errstate(all="ignore"):
            off = np.abs(m.T @ m - np.eye(3))
            det = float(np.linalg.det(m)) if np.all(np.isfinite(off)) else float("nan")
        if not np.all(off <= MATRIX_TOL):
            worst = float(np.nanmax(off)) if np.any(np.isfinite(off)) else float("inf")
            raise ValueError(f"matrix is not orthonormal: max |M^T M - I| = {worst:.3g} "
                             f"> {MATRIX_TOL:g}")
        if not abs(det - 1.0) <= MATRIX_TOL:
            raise ValueError(f"matrix has determinant {det:.6g}; a rotation needs +1")
        return value

    @model_validator(mode="after")
    def _exactly_one(self) -> Self:
        forms = ("quaternion", "euler", "rotvec", "matrix")
        given = [k for k in forms if getattr(self, k) is not None]
        if len(given) != 1:
            what = ", ".join(given) if given else "none"
            raise ValueError(f"give exactly one of quaternion, euler, rotvec, matrix (got {what})")
        return self

    def to_quaternion(self) -> np.ndarray:
        """Quaternion (w, x, y, z), sign as given; the trainer normalises it (see above)."""
        if self.quaternion is not None:
            return scaled_quaternion(self.quaternion)
        if self.euler is not None:
            rot = ScipyRotation.from_euler(self.euler.sequence, self.euler.angles,
                                           degrees=self.euler.degrees)
        elif self.rotvec is not None:
            rot = ScipyRotation.from_rotvec(self.rotvec)
        else:
            rot = ScipyRotation.from_matrix(self.matrix)
        return np.asarray(rot.as_quat(scalar_first=True), dtype=np.float64)
