"""The stored test set: Table I's counts, exact rotation counts, parallel angles, reproducible."""

from __future__ import annotations

import collections
import subprocess
import sys

import numpy as np
import pytest

from trainer.evaluation.testset import (
    COUNTS,
    MARGIN,
    _arrays,
    compose,
    generate_testset,
    load_testset,
    read_arrays,
    subset,
)
from trainer.rotation.decompose import PROPER_SEQUENCES, decompose
from trainer.rotation.quaternion import angle_between


@pytest.fixture(scope="module")
def cases():
    return load_testset()


def test_counts_reproduce_table_one(cases):
    cells = collections.Counter(c.cell for c in cases)
    for suite, counts in COUNTS.items():
        for sequence in PROPER_SEQUENCES:
            assert [cells[suite, sequence, n] for n in (1, 2, 3)] == list(counts)
    assert COUNTS == {"xyz": (600, 2000, 4000), "parallel": (200, 1000, 2000)}  # Table I
    assert len(cases) == 6 * (6600 + 3200)
    assert len({c.case_id for c in cases}) == len(cases)
    assert len({c.seed for c in cases}) == len(cases)
    first = [c.case_id for c in cases if c.cell == ("xyz", "zxz", 3)]
    assert first == sorted(first) and first[0] == "xyz-zxz-3-0000"


def _sample(cases, per_cell=40):
    """Every cell's first cases plus a stride through the rest (all 58,800 take ~30 s)."""
    return subset(cases, per_cell) + cases[::97]


def test_each_case_needs_exactly_its_rotations(cases):
    for case in _sample(cases):
        dec = decompose(case.rotation, None, case.sequence)
        assert dec.n_rotations == case.n_rotations, case
        # ... with a margin: no stage is small enough to vanish under a nudge
        assert min(abs(s.angle) for s in dec.stages) >= MARGIN - 1e-9, case
        assert dec.recomposition_error < 1e-9
        # the generating angles are about the sequence's axes, unused ones zero
        assert all(a == 0.0 for a in case.angles[case.n_rotations:])
        assert all(abs(a) >= MARGIN for a in case.angles[:case.n_rotations])


def test_relative_rotation_composes_the_angles(cases):
    for case in cases[::500]:
        q = compose(case.sequence, case.angles)[0]
        assert angle_between(q, case.rotation) < 1e-12


def test_parallel_xy_angles_are_multiples_of_half_pi(cases):
    for case in (c for c in cases if c.suite == "parallel"):
        for axis, angle in zip(case.sequence, case.angles[:case.n_rotations], strict=False):
            if axis in "xy":
                k = angle / (np.pi / 2)
                assert k != 0 and abs(k - round(k)) < 1e-12, case
    # and the executed chain keeps them so (decompose may pick the equivalent triple)
    for case in _sample([c for c in cases if c.suite == "parallel"], 20):
        for stage in decompose(case.rotation, None, case.sequence).stages:
            if stage.axis in "xy":
                k = stage.angle / (np.pi / 2)
                assert abs(k - round(k)) < 1e-9, case


@pytest.mark.slow
def test_regeneration_equals_the_stored_file():
    stored, fresh = read_arrays(), _arrays(0)
    assert sorted(stored) == sorted(fresh)
    for key in stored:
        assert stored[key].dtype == fresh[key].dtype, key
        assert np.array_equal(stored[key], fresh[key]), key
    assert generate_testset(0)[:50] == load_testset()[:50]
    assert generate_testset(1)[0].angles != generate_testset(0)[0].angles


def test_limit_keeps_the_first_cases_of_every_cell(cases):
    small = load_testset(limit=3)
    assert len(small) == 2 * 6 * 3 * 3
    assert collections.Counter(c.cell for c in small) == {c.cell: 3 for c in small}
    by_id = {c.case_id: c for c in cases}
    assert all(by_id[c.case_id] == c and c.case_id.endswith(("0000", "0001", "0002"))
               for c in small)
    with pytest.raises(ValueError, match="limit"):
        subset(cases, 0)


def test_the_command_writes_a_second_draw_with_seeds_of_its_own(tmp_path):
    path = tmp_path / "validation.npz"
    done = subprocess.run([sys.executable, "-m", "trainer.evaluation.testset", str(path),
                           "--seed", "1"], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == str(path)
    other, stored = load_testset(path), load_testset()
    assert [c.case_id for c in other] == [c.case_id for c in stored]
    assert {c.seed for c in other}.isdisjoint(c.seed for c in stored)
    free = [(a, b) for a, b in zip(other, stored, strict=True) if a.suite == "xyz"]
    assert free and all(a.angles != b.angles for a, b in free)
    bad = subprocess.run([sys.executable, "-m", "trainer.evaluation.testset", str(path),
                          "--seed", "-1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--seed" in bad.stderr


def test_named_draws_are_disjoint_and_the_dev_draw_is_written_once(tmp_path, monkeypatch):
    from trainer.evaluation.testset import DEFAULT_PATH, DRAWS, testset_path

    monkeypatch.setenv("DAVENPORT_CACHE", str(tmp_path))
    assert testset_path(None) == testset_path("test") == DEFAULT_PATH
    dev = testset_path("dev")
    assert dev.is_file() and dev.parent == tmp_path / "testsets"
    stamp = dev.stat().st_mtime_ns
    assert testset_path("dev") == dev and dev.stat().st_mtime_ns == stamp  # not redrawn
    test_seeds = {c.seed for c in load_testset()}
    dev_cases = load_testset(dev)
    assert len(dev_cases) == len(test_seeds) and not test_seeds & {c.seed for c in dev_cases}
    assert set(DRAWS) == {"test", "dev", "dev2"}
    assert testset_path(tmp_path / "mine.npz") == tmp_path / "mine.npz"  # a path is a path
