"""Davenport decomposition: recomposition, stage counts, goal chaining, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from trainer.rotation import decompose as dmod
from trainer.rotation.decompose import (
    ANGLE_TOL,
    PROPER_SEQUENCES,
    SEQUENCES,
    TAIT_BRYAN_SEQUENCES,
    choose_sequence,
    decompose,
    split_large_stages,
    stage_goals,
)
from trainer.rotation.quaternion import AXES, quat_from_axis_angle, quat_mul

PI = np.pi
EXACT = 1e-9
FAST = settings(max_examples=150, deadline=None)


def err(q1, q2) -> float:
    """Sign-invariant angle, exact near 0 (unlike arccos-based metrics)."""
    rel = quat_mul(np.asarray(q1) * [1, -1, -1, -1], np.asarray(q2))
    return float(2 * np.arctan2(np.linalg.norm(rel[1:]), abs(rel[0])))


def compose(axes, angles, initial):
    """R_a3(c) R_a2(b) R_a1(a) initial, via scipy (an independent implementation)."""
    rot = Rotation.from_davenport(np.asarray(axes, float), "extrinsic", angles)
    init = Rotation.from_quat(initial, scalar_first=True)
    return (rot * init).as_quat(scalar_first=True)


def tol_for(dec) -> float:
    """1e-9, or 3 ANGLE_TOL where an angle under ANGLE_TOL was dropped (documented).

    Dropping the middle of a-b-a can also merge the outer pair into a stage
    under ANGLE_TOL that is dropped in turn, hence the bound and not the sum.
    """
    tiny = any(0 < abs(a) < ANGLE_TOL for a in dec.angles)
    rests = any(0 < abs(abs(s.angle) - PI / 2) < ANGLE_TOL for s in dec.stages)
    return EXACT + (3 * ANGLE_TOL if tiny or rests else 0.0)


def check_chain(dec) -> None:
    prev = np.asarray(dec.initial)
    for stage in dec.stages:
        step = quat_mul(quat_from_axis_angle(np.asarray(stage.axis_vector), stage.angle), prev)
        assert err(stage.goal, step) < 1e-12
        assert stage.goal[0] >= 0
        assert -PI < stage.angle <= PI
        prev = np.asarray(stage.goal)
    assert err(prev, dec.target) == pytest.approx(dec.recomposition_error, abs=1e-15)


# ---------------------------------------------------------------- strategies

quats = (
    st.lists(st.floats(-1, 1), min_size=4, max_size=4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: q / np.linalg.norm(q))
)
specials = st.sampled_from([0.0, PI, -PI, PI / 2, -PI / 2])
outer = st.one_of(st.floats(-PI, PI), specials)
near_gimbal = st.builds(
    lambda base, eps: base + eps,
    st.sampled_from([0.0, PI, -PI, PI / 2, -PI / 2]),
    st.one_of(st.just(0.0), st.floats(-1e-8, 1e-8)),
)
middle = st.one_of(st.floats(-PI, PI), specials, near_gimbal)
triples = st.tuples(outer, middle, outer)
sequences = st.sampled_from(SEQUENCES)
signed = st.builds(
    lambda mag, sign: sign * mag,
    st.one_of(st.floats(0.05, PI - 1e-3), st.just(PI)),
    st.sampled_from([1.0, -1.0]),
)


def seq_axes(seq):
    return [AXES[c] for c in seq]


# ---------------------------------------------------------------- recomposition


@FAST
@given(seq=sequences, angles=triples, initial=quats)
def test_angle_triples_recompose(seq, angles, initial):
    """Built from a triple (gimbal lock, near it, exact pi): stages reach the target."""
    target = compose(seq_axes(seq), angles, initial)
    dec = decompose(target, initial, seq)
    assert dec.sequence == seq
    assert dec.recomposition_error <= tol_for(dec)
    assert err(compose(seq_axes(seq), dec.angles, initial), target) < EXACT
    assert all(-PI < a <= PI for a in dec.angles)
    check_chain(dec)


@FAST
@given(target=quats, initial=st.one_of(st.none(), quats))
def test_random_rotations_recompose_every_sequence(target, initial):
    for seq in SEQUENCES:
        dec = decompose(target, initial, seq)
        assert dec.recomposition_error <= tol_for(dec), seq
        check_chain(dec)


def test_gimbal_lock_is_deterministic_and_exact():
    for seq in SEQUENCES:
        lock = 0.0 if seq in PROPER_SEQUENCES else PI / 2
        for mid in (lock, lock + PI, -lock):
            target = compose(seq_axes(seq), (0.7, mid, -0.4), [1, 0, 0, 0])
            dec = decompose(target, None, seq)
            assert dec.angles[2] == 0.0, (seq, mid, dec.angles)
            assert dec.recomposition_error < EXACT
            assert dec == decompose(target, None, seq)


def test_examples_from_the_brief():
    target = quat_mul(quat_from_axis_angle("x", -2.0), quat_from_axis_angle("z", 0.5))
    dec = decompose(target, None, "zxz")
    assert [(s.axis, s.angle) for s in dec.stages] == [
        ("z", pytest.approx(0.5, abs=1e-12)),
        ("x", pytest.approx(-2.0, abs=1e-12)),
    ]
    dec = decompose(quat_from_axis_angle("z", 3.0))
    assert dec.n_rotations == 1 and dec.stages[0].angle == pytest.approx(3.0, abs=1e-12)
    for angle in (PI, -PI):
        dec = decompose(quat_from_axis_angle("z", angle))
        assert dec.n_rotations == 1 and dec.stages[0].angle == PI
    assert decompose([1, 0, 0, 0]).n_rotations == 0
    json.dumps(dec.to_dict())


# ---------------------------------------------------------------- stage counts


def equivalent(got, want, lam) -> bool:
    """(a, b, c) ~ (a + pi, 2 lam - b, c + pi), all mod 2 pi."""

    def close(x, y):
        return abs((x - y + PI) % (2 * PI) - PI) < 1e-7

    a, b, c = want
    return any(
        all(close(g, w) for g, w in zip(got, alt, strict=True))
        for alt in ((a, b, c), (a + PI, 2 * lam - b, c + PI))
    )


@FAST
@given(
    seq=sequences,
    n=st.sampled_from([1, 2, 3]),
    angles=st.tuples(signed, signed, signed),
    initial=quats,
)
def test_n_elementary_rotations_give_n_stages(seq, n, angles, initial):
    """First n rotations of the sequence -> n stages, the same angles up to the equivalence.

    Fewer only where the other triple (a + pi, 2 lam - b, c + pi) has more zeros,
    e.g. R_z(c) R_x(b) R_z(pi) = R_z(c + pi) R_x(-b), or for Tait-Bryan
    R_y(pi) R_x(pi) = R_z(pi); at gimbal lock with n = 3 (proper middle pi,
    Tait-Bryan middle +-pi/2) the outer angles merge, so only <= n is checked.
    """
    a1, a2, a3 = seq_axes(seq)
    lam = float(np.arctan2(-np.cross(a1, a2) @ a3, a1 @ a3))
    triple = tuple(list(angles[:n]) + [0.0] * (3 - n))
    target = compose(seq_axes(seq), triple, initial)
    dec = decompose(target, initial, seq)
    a, b, c = triple
    alt = (a + PI, 2 * lam - b, c + PI)
    nonzero = [sum(abs((x + PI) % (2 * PI) - PI) > 1e-9 for x in t) for t in (triple, alt)]
    lock = abs(abs(b - lam) % PI) < 1e-3 or abs(abs(b - lam) % PI - PI) < 1e-3
    if not (n == 3 and lock):
        assert dec.n_rotations == min(nonzero), (triple, dec.angles)
        assert equivalent(dec.angles, triple, lam), (triple, dec.angles)
    assert dec.n_rotations <= n
    assert dec.recomposition_error < EXACT
    check_chain(dec)


# ---------------------------------------------------------------- split_large


@FAST
@given(seq=sequences, target=quats, initial=quats)
def test_split_large_keeps_quarter_turns(seq, target, initial):
    plain = decompose(target, initial, seq)
    dec = decompose(target, initial, seq, split_large=True)
    assert dec == split_large_stages(plain)
    assert all(abs(s.angle) <= PI / 2 + 1e-12 for s in dec.stages)
    # a stage within ANGLE_TOL of pi/2 leaves a remainder that is dropped, not a new stage
    big = sum(abs(s.angle) > PI / 2 + ANGLE_TOL for s in plain.stages)
    edge = sum(PI / 2 < abs(s.angle) <= PI / 2 + ANGLE_TOL for s in plain.stages)
    assert plain.n_rotations + big <= dec.n_rotations <= plain.n_rotations + big + edge
    assert dec.recomposition_error <= tol_for(plain)
    check_chain(dec)
    assert split_large_stages(dec) == dec


def test_split_large_example():
    dec = decompose(quat_from_axis_angle("z", -3.0), split_large=True)
    assert [s.angle for s in dec.stages] == pytest.approx([-PI / 2, -3.0 + PI / 2])


# ---------------------------------------------------------------- auto


@pytest.mark.slow
@FAST
@given(target=quats, initial=quats)
def test_auto_is_never_worse_than_a_fixed_sequence(target, initial):
    for candidates in (PROPER_SEQUENCES, SEQUENCES):
        fixed = [decompose(target, initial, s) for s in candidates]
        auto = decompose(target, initial, "auto", candidates=candidates)
        assert auto.sequence in candidates
        fewest = min(d.n_rotations for d in fixed)
        assert auto.n_rotations == fewest
        least = min(sum(abs(s.angle) for s in d.stages) for d in fixed if d.n_rotations == fewest)
        assert sum(abs(s.angle) for s in auto.stages) <= least + 1e-12


def test_auto_picks_the_one_stage_sequence_and_rule_is_swappable(monkeypatch):
    target = quat_from_axis_angle("y", 1.0)
    # zyz (a = c = 0) is the first candidate with one stage.
    assert choose_sequence(target) == "zyz"
    assert decompose(target, sequence="auto").sequence == "zyz"
    assert choose_sequence(target, candidates=("xzx", "yxy")) == "yxy"
    assert choose_sequence(target, rule=lambda t, i, c: c[-1]) == "yzy"
    monkeypatch.setattr(dmod, "DEFAULT_RULE", lambda t, i, c: "xyx")
    assert decompose(target, sequence="auto").sequence == "xyx"
    with pytest.raises(ValueError, match="rule returned"):
        choose_sequence(target, rule=lambda t, i, c: "nope")


# ---------------------------------------------------------------- Davenport


@FAST
@given(frame=quats, tilt=st.one_of(st.floats(-PI, PI), specials), angles=triples, initial=quats)
def test_general_orthogonal_axes_recompose(frame, tilt, angles, initial):
    basis = Rotation.from_quat(frame, scalar_first=True).as_matrix().T  # rows: orthonormal
    a1, a2, n = basis
    a3 = np.cos(tilt) * a1 + np.sin(tilt) * n
    target = compose([a1, a2, a3], angles, initial)
    dec = decompose(target, initial, "davenport", axes=(a1, a2, a3))
    assert dec.sequence == "davenport"
    assert dec.recomposition_error <= tol_for(dec)
    assert err(compose([a1, a2, a3], dec.angles, initial), target) < EXACT
    check_chain(dec)


def test_davenport_named_axes_match_named_sequence():
    target = Rotation.from_euler("zxz", [0.3, -1.2, 2.9]).as_quat(scalar_first=True)
    named = decompose(target, None, "zxz")
    dav = decompose(target, None, "davenport", axes=seq_axes("zxz"))
    assert dav.angles == pytest.approx(named.angles, abs=1e-12)
    assert [s.axis for s in dav.stages] == ["z", "x", "z"]
    tilted = decompose(target, None, "davenport", axes=([0, 0, 1], [1, 0, 0], [0, 1, 1]))
    assert tilted.stages[-1].axis == "[0.0, 0.707107, 0.707107]"


@pytest.mark.parametrize(
    "axes",
    [
        ([1, 0, 0], [1, 1, 0], [1, 0, 0]),
        ([0, 0, 1], [1, 0, 0], [1, 0, 1e-6]),
        ([1, 0, 0], [0, 1, 0], [0, 1, 0]),
    ],
)
def test_non_orthogonal_axes_raise(axes):
    with pytest.raises(ValueError, match="orthogonal"):
        decompose([1, 0, 0, 0], None, "davenport", axes=axes)


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target": [np.nan, 0, 0, 1]}, "target quaternion has non-finite"),
        ({"target": [1, 0, 0, 0], "initial": [0, np.inf, 0, 0]}, "initial quaternion has non-fin"),
        ({"target": [0, 0, 0, 0]}, "target quaternion has zero norm"),
        ({"target": [1, 0, 0]}, "shape"),
        ({"target": [1, 0, 0, 0], "sequence": "zzz"}, "unknown sequence 'zzz'"),
        ({"target": [1, 0, 0, 0], "sequence": "ZXZ"}, "intrinsic"),
        ({"target": [1, 0, 0, 0], "sequence": "davenport"}, "needs axes"),
        ({"target": [1, 0, 0, 0], "axes": ([1, 0, 0],) * 3}, "only used with"),
        ({"target": [1, 0, 0, 0], "sequence": "davenport", "axes": ([0, 0, 0],) * 3}, "zero len"),
        ({"target": [1, 0, 0, 0], "sequence": "auto", "candidates": ("zxz", "abc")}, "'abc'"),
    ],
)
def test_bad_input_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        decompose(**kwargs)


def test_stage_goals_chain_in_world_frame():
    goals = stage_goals([1, 0, 0, 0], [AXES["z"], AXES["x"]], [PI / 2, PI / 2])
    # Extrinsic: z first then x about the world x axis.
    want = Rotation.from_euler("zx", [PI / 2, PI / 2]).as_quat(scalar_first=True)
    assert err(goals[-1], want) < 1e-12
    assert len(stage_goals([1, 0, 0, 0], [], [])) == 0
    assert TAIT_BRYAN_SEQUENCES == ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")
