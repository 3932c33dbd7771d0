"""The one check of request quaternions and axes, and the error that names the field.

``/decompose``, ``/episode`` (through the executor) and in-process callers all check
quaternions and Davenport axes here, so a bad value gets the same verdict and the same
words wherever it arrives. A refusal is a :class:`RequestError`: a ``ValueError`` that
carries the request field it is about, which the service turns into its 422 as is.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from trainer.rotation.quaternion import AXES

MIN_NORM = 1e-12
"""A quaternion or axis whose norm is below this is treated as zero (it has no direction)."""
ORTHO_TOL = 1e-9
"""Largest ``|a1 . a2|`` / ``|a2 . a3|`` (unit axes) accepted as orthogonal.

The decomposition relies on exact orthogonality; any skew shows up one-to-one as
recomposition error, so it is kept at the precision the decomposition promises.
"""


class RequestError(ValueError):
    """A request that cannot be run, and the field to blame (None: the request as a whole).

    ``str(error)`` is the whole message; by convention it starts with the field's name
    (``"axes: no primitive for axis x; ..."``), so it reads on its own in a log.
    """

    def __init__(self, field: str | None, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


def check_quaternion(value: Any, field: str | None) -> np.ndarray:
    """``value`` as a float64 (4,) array, finite and of non-zero norm (not normalised).

    The caller normalises (or canonicalises) it: returning the array as given keeps every
    caller's arithmetic what it was. ``field`` None words the message for a caller that
    adds the field itself (the service's schema).
    """
    name = f"{field} quaternion" if field else "quaternion"
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RequestError(field, f"{name} must be 4 numbers (w, x, y, z), got {value!r}") from None
    if arr.shape != (4,):
        raise RequestError(field, f"{name} must have shape (4,) (w, x, y, z), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RequestError(field, f"{name} has non-finite values: {arr.tolist()}")
    if np.linalg.norm(arr) < MIN_NORM:
        raise RequestError(field, f"{name} has zero norm: {arr.tolist()}")
    return arr


def unit_axis(value: Any, where: str, field: str | None = "axes") -> np.ndarray:
    """An axis ('x', 'y', 'z' or a finite non-zero 3-vector) as a unit vector.

    A basis name gives the exact basis vector; a vector is divided by its norm once.
    ``where`` names the axis in the message (e.g. ``"axes[1] (a2)"``).
    """
    if isinstance(value, str):
        if value not in AXES:
            raise RequestError(field, f"{where} must be 'x', 'y', 'z' or a 3-vector, "
                                      f"not {value!r}")
        return AXES[value]
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RequestError(field, f"{where} must be 'x', 'y', 'z' or a 3-vector") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise RequestError(field, f"{where} must be a finite 3-vector, got {value!r}")
    norm = np.linalg.norm(arr)
    if norm < MIN_NORM:
        raise RequestError(field, f"{where} has zero length")
    return arr / norm


def davenport_axes(axes: Sequence[Any] | None, field: str | None = "axes"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit axes (a1, a2, a3) with a2 orthogonal to a1 and a3, or a RequestError.

    Orthogonality is what makes three extrinsic rotations reach every orientation, and
    what the decomposition's reduction needs.
    """
    prefix = f"{field}: " if field else ""
    if axes is None or isinstance(axes, str) or len(axes) != 3:
        raise RequestError(field, f"{prefix}a Davenport triple needs three axes (a1, a2, a3)")
    a1, a2, a3 = (unit_axis(v, f"{prefix}Davenport axis a{i + 1}", field)
                  for i, v in enumerate(axes))
    for name, other in (("a1", a1), ("a3", a3)):
        dot = abs(float(np.dot(other, a2)))
        if dot > ORTHO_TOL:
            raise RequestError(field, f"{prefix}Davenport axes must have the middle axis a2 "
                                      f"orthogonal to {name}: |{name} . a2| = {dot:.3g} > "
                                      f"{ORTHO_TOL:g}")
    return a1, a2, a3
