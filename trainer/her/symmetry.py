"""The cube's 24 rotational symmetries, and the networks' inputs in the symmetry frame.

The block is a uniform cube: relabelling its body axes by one of the 24 rotations that
map it onto itself (``CUBE_ROTATIONS``) changes its quaternion, not the physics. A policy
fed raw quaternions has to learn the same motion once per relabelling it meets (a flat
cube at yaw 10 degrees and at 100 degrees is one physical state, two inputs). With
``symmetric`` on, ``symmetric_inputs`` rewrites each (observation, goal) in the relabelling
whose body frame is closest to the world's, so every physical pose has one input:

- the cube's quaternion q becomes q * s, the goal's g * s (the same relabelling, so the
  rotation still to go, and the success angle, are unchanged), both signed so that
  w >= 0 and <q, g> >= 0;
- the body-frame angular velocity becomes R(s)^T omega; positions, linear velocity and
  the hand's joints are world or hand quantities and stay.

It is a feature map of the current (observation, goal) only, so a policy stays
stateless (``/act`` works as before) and the replay buffer keeps raw episodes.
"""

from __future__ import annotations

import itertools

import numpy as np

from trainer.rotation.quaternion import quat_mul

CUBE_QUAT = slice(57, 61)  # observation: the cube's orientation (w, x, y, z)
CUBE_OMEGA = slice(51, 54)  # observation: its angular velocity, body frame
GOAL_QUAT = slice(3, 7)  # goal: (position, quaternion)


def _cube_rotations() -> np.ndarray:
    """The 24 rotations of the cube group as unit quaternions with w > 0 (or w = 0 and
    the first non-zero component > 0): the binary octahedral group's 48, one of each +-q.

    1, i, j, k; (+-1 +-i +-j +-k) / 2; and (+-a +-b) / sqrt 2 for every pair of 1, i, j, k.
    """
    cands = [np.eye(4)[i] for i in range(4)]
    cands += [np.array(signs) / 2 for signs in itertools.product((1.0, -1.0), repeat=4)]
    for a, b in itertools.combinations(range(4), 2):
        for sa, sb in itertools.product((1.0, -1.0), repeat=2):
            v = np.zeros(4)
            v[a], v[b] = sa / np.sqrt(2), sb / np.sqrt(2)
            cands.append(v)
    out = []
    for q in cands:
        lead = q[np.flatnonzero(np.abs(q) > 1e-12)[0]]
        if lead > 0:
            out.append(q)
    return np.array(out)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


CUBE_ROTATIONS = _cube_rotations()
_CUBE_MATRICES = rotation_matrix(CUBE_ROTATIONS)
_W_OF_PRODUCT = (CUBE_ROTATIONS * np.array([1.0, -1.0, -1.0, -1.0])).T
"""q @ this is w of q * s for every s: the cosine of half the angle from q * s to the world."""


def symmetric_inputs(o: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(o, g) with the cube's pose in the relabelling closest to the world frame.

    ``o`` (..., 61) and ``g`` (..., 7) broadcast as the networks' inputs do; new arrays
    of the inputs' dtype come back, the inputs are not changed.
    """
    o = np.array(o, copy=True)
    g = np.array(g, copy=True)
    q = o[..., CUBE_QUAT].astype(np.float64)
    k = np.argmax(np.abs(q @ _W_OF_PRODUCT), axis=-1)  # the largest |w|: the nearest frame
    s = CUBE_ROTATIONS[k]
    q2 = quat_mul(q, s)
    q2 *= np.where(q2[..., :1] < 0, -1.0, 1.0)
    g2 = quat_mul(g[..., GOAL_QUAT], s)
    g2 *= np.where(np.sum(g2 * q2, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    omega = np.einsum("...ji,...j->...i", _CUBE_MATRICES[k], o[..., CUBE_OMEGA])
    o[..., CUBE_QUAT] = q2
    o[..., CUBE_OMEGA] = omega
    g[..., GOAL_QUAT] = g2
    return o, g
