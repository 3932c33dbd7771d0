"""Quaternion helpers shared by the tasks, the decomposition and the executor (numpy only).

Quaternions are (w, x, y, z) everywhere, as in MuJoCo's qpos and
gymnasium-robotics' ``utils/rotations.py``.
"""

from __future__ import annotations

import math

import numpy as np

Quat = tuple[float, float, float, float]
"""A quaternion (w, x, y, z) as plain floats, the form records and JSON carry."""
Vec3 = tuple[float, float, float]

SUCCESS_THRESHOLD = 0.1
"""Angle (rad) under which an orientation counts as reached (the paper's bar)."""

AXES: dict[str, np.ndarray] = {
    "x": np.array([1.0, 0.0, 0.0]),
    "y": np.array([0.0, 1.0, 0.0]),
    "z": np.array([0.0, 0.0, 1.0]),
}


def _single(q: object) -> list[float] | None:
    """One quaternion's four floats, for the scalar paths below; None for anything else
    (a batch, another dtype), which takes the vectorised path."""
    if isinstance(q, np.ndarray):
        return q.astype(np.float64, copy=False).tolist() if q.shape == (4,) else None
    if isinstance(q, tuple | list) and len(q) == 4 and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in q):
        return [float(v) for v in q]
    return None


def _sum4(a: float, b: float, c: float, d: float) -> float:
    """a + b + c + d in numpy's order for a reduction of four (((a + b) + c) + d), so the
    scalar paths give the vectorised ones' bits (tests/test_rotation.py checks)."""
    return ((a + b) + c) + d


def _angle_between_single(a: list[float], b: list[float]) -> float | None:
    """``angle_between`` of two single quaternions in plain floats (about 5x numpy's speed
    on four numbers, ``benchmarks/bench_quaternion.py``: the chain checks it every env
    step); None for a zero norm, which the vectorised path answers."""
    na = math.sqrt(_sum4(a[0] * a[0], a[1] * a[1], a[2] * a[2], a[3] * a[3]))
    nb = math.sqrt(_sum4(b[0] * b[0], b[1] * b[1], b[2] * b[2], b[3] * b[3]))
    if na == 0.0 or nb == 0.0:
        return None
    a = [v / na for v in a]
    b = [v / nb for v in b]
    s = -1.0 if _sum4(a[0] * b[0], a[1] * b[1], a[2] * b[2], a[3] * b[3]) < 0 else 1.0
    d = [a[i] - s * b[i] for i in range(4)]
    u = [a[i] + s * b[i] for i in range(4)]
    diff = math.sqrt(_sum4(d[0] * d[0], d[1] * d[1], d[2] * d[2], d[3] * d[3]))
    summ = math.sqrt(_sum4(u[0] * u[0], u[1] * u[1], u[2] * u[2], u[3] * u[3]))
    # numpy's own arctan2 (SVML on some AVX-512 builds, not libm's), so every platform gets
    # its vectorised path's bits; sqrt is correctly rounded everywhere
    return 4.0 * float(np.arctan2(diff, summ))


def angle_between(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Sign-invariant rotation angle between two quaternions, in [0, pi].

    The paper's metric, theta = arccos(2 <q1, q2>^2 - 1). Unlike upstream's
    ``_goal_distance`` (2 arccos <q1, q2>, no abs) it scores q and -q, which are
    one orientation, as 0 rather than 2 pi. Computed as
    4 atan2(|q1 - s q2|, |q1 + s q2|) with s = sign <q1, q2>, which equals the
    formula for unit quaternions but keeps full precision near 0, where arccos
    cannot resolve angles below ~3e-8 (so the decomposition's 1e-9 recomposition
    bound is checked with it too). Inputs of any non-zero norm; (..., 4) arrays.
    """
    a, b = _single(q1), _single(q2)
    if a is not None and b is not None:
        angle = _angle_between_single(a, b)
        if angle is not None:
            return np.float64(angle)  # type: ignore[return-value]
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    q2 = q2 / np.linalg.norm(q2, axis=-1, keepdims=True)
    s = np.where(np.sum(q1 * q2, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    diff = np.linalg.norm(q1 - s * q2, axis=-1)
    summ = np.linalg.norm(q1 + s * q2, axis=-1)
    return 4.0 * np.arctan2(diff, summ)


def tilt(q: np.ndarray) -> float:
    """Angle (rad) from the nearest face-down pose: 0 with a face flat on the palm, at most
    arccos(1/sqrt 3) ~ 0.955 on a corner. The angle between the world vertical and the
    cube's body axis nearest to it (the third row of the rotation matrix holds each body
    axis's world z component)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    row = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    return float(np.arccos(np.clip(np.abs(row).max(), 0.0, 1.0)))


def tipped(q: np.ndarray) -> float:
    """Angle (rad) between the cube's own z axis and the world vertical: 0 upright, pi/2
    flat on a side face, pi upside down. Unlike ``tilt`` it tells the faces apart, which
    is what a primitive trained from upright starts only cares about: flat on another face
    is a start it never saw."""
    _, x, y, _ = np.asarray(q, np.float64) / np.linalg.norm(q)
    return float(np.arccos(np.clip(1 - 2 * (x * x + y * y), -1.0, 1.0)))


_COS_HALF_THRESHOLD = float(np.cos(SUCCESS_THRESHOLD / 2.0))


def within_threshold(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """angle_between(q1, q2) < SUCCESS_THRESHOLD, as |<q1, q2>| / (|q1| |q2|) > cos(thr / 2).

    The same test as the angle, without the trigonometry: success is checked on
    every env step and on every HER-relabelled sample, so it is on the hot path.
    """
    q1 = np.asarray(q1, dtype=np.float64)
    q2 = np.asarray(q2, dtype=np.float64)
    dot = np.abs(np.sum(q1 * q2, axis=-1))
    norms = np.sqrt(np.sum(q1 * q1, axis=-1) * np.sum(q2 * q2, axis=-1))
    return dot > _COS_HALF_THRESHOLD * norms


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions: rotate by b, then by a."""
    one, two = _single(a), _single(b)
    if one is not None and two is not None:  # plain floats: the same bits, ~14x faster
        aw, ax, ay, az = one
        bw, bx, by, bz = two
        return np.array([aw * bw - ax * bx - ay * by - az * bz,
                         aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw])
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_from_axis_angle(axis: str | np.ndarray, angle: float) -> np.ndarray:
    """Unit quaternion for a rotation of ``angle`` rad about ``axis`` (a name or a vector)."""
    vec = AXES[axis] if isinstance(axis, str) else np.asarray(axis, dtype=np.float64)
    vec = vec / np.linalg.norm(vec)
    half = 0.5 * float(angle)
    return np.concatenate([[np.cos(half)], np.sin(half) * vec])


def canonical(q: np.ndarray) -> np.ndarray:
    """The representative of {q, -q} with w >= 0, normalised."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def as_tuple(q: np.ndarray) -> Quat:
    """A (4,) quaternion array as plain Python floats."""
    w, x, y, z = (float(v) for v in q)
    return w, x, y, z


def as_vec3(v: np.ndarray) -> Vec3:
    """A (3,) array as plain Python floats."""
    x, y, z = (float(c) for c in v)
    return x, y, z
