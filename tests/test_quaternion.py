"""The scalar fast paths of ``trainer.rotation.quaternion`` give the vectorised paths' bits."""

from __future__ import annotations

import warnings

import numpy as np

from trainer.rotation.quaternion import angle_between, quat_mul


def _pairs(n: int = 5_000):
    rng = np.random.default_rng(7)
    for i in range(n):
        q1 = rng.normal(size=4) * 10.0 ** rng.uniform(-3, 3)
        q2 = rng.normal(size=4)
        if i % 3 == 0:
            q2 = q1 + rng.normal(size=4) * 1e-7  # the angles near 0 the read-out decides on
        if i % 5 == 0:
            q2 = -q1 + rng.normal(size=4) * 1e-4  # the same orientation, other sign
        yield q1, q2


def test_one_quaternion_gives_the_batch_paths_bits():
    for q1, q2 in _pairs():
        one = angle_between(q1, q2)
        assert one == angle_between(q1[None], q2[None])[0]
        assert one == angle_between(tuple(q1), list(q2))
        assert np.array_equal(quat_mul(q1, q2), quat_mul(q1[None], q2[None])[0])
    assert isinstance(one, np.floating) and quat_mul(q1, q2).shape == (4,)


def test_other_inputs_take_the_vectorised_path():
    q = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    assert angle_between(q, q[::-1]) == angle_between(q[None], q[None, ::-1])[0]
    assert angle_between([1, 0, 0, 0], [0, 1, 0, 0]) == np.pi
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert np.isnan(angle_between(np.zeros(4), np.ones(4)))  # as numpy says it
    assert np.array_equal(quat_mul([1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]), [0.5, 0.5, 0.5, 0.5])
