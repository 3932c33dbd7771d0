"""The paper's test set (Table I), stored beside this module in ``testset.npz`` (package data).

Layout. For each of the six proper sequences a-b-a and each suite, poses that
need 1, 2 or 3 extrinsic rotations of that sequence (1 = about a; 2 = a then
b; 3 = a, b, a), with ``COUNTS`` per sequence:

- ``xyz`` (comparable to RotateXYZ): 600 / 2000 / 4000, free angles;
- ``parallel`` (comparable to RotateParallel): 200 / 1000 / 2000, every
  rotation about x or y a non-zero multiple of pi/2, rotations about z free.

That is 9,800 cases per sequence, 58,800 in all.

Choices the paper leaves open, and what this module does:

- **Targets are relative.** A case's start is the RotateZ task's random start
  for the case's ``seed``; it is only known after the env's reset and settle
  (the palm tilts the cube), so a case stores the *rotation*
  R = R_a3(t3) R_a2(t2) R_a1(t1) (extrinsic, first angle applied first) and an
  episode uses ``EpisodeRequest(rotation=R, seed=seed)``: the executor applies
  R to the settled start, so the target is exactly n rotations of the sequence
  away from where the cube really is.
- **Angles.** A free angle is uniform on (-pi, pi] restricted to
  ``|t| >= MARGIN`` (0.2 rad, twice the success bar): a smaller rotation would
  be within reach of doing nothing and the cell's count would not be what the
  pose needs. In 3-rotation cases every angle is also kept ``|t| <= pi - MARGIN``:
  a middle angle near pi makes a-b-a collapse to two rotations
  (R_a(c) R_b(pi) R_a(a) = R_b(pi) R_a(a - c)), and an outer angle near pi makes
  the equivalent triple (a + pi, -b, c + pi) start or end with a near-zero
  rotation. So every case needs exactly its count under ``decompose`` with a
  margin, not just by float tolerance (``tests/test_testset.py`` checks it).
- **Parallel angles** about x or y are drawn uniformly from {-pi/2, pi/2, pi};
  in 3-rotation cases from {-pi/2, pi/2} (pi would collapse the count, as
  above). A sequence with x/y outer axes therefore has few distinct relative
  rotations in this suite (e.g. x-y-x with 3 rotations: 8); the starts differ.
- **Seeds.** Every case has its own env seed, ``SEED_BASE + 100_000 * seed +
  index`` in the file's order, far from the seeds training (small integers) and
  ``trainer.evaluation.held_out`` (1,000,000 on) use.
- **Random streams.** Each (suite, sequence, n) cell draws from its own
  ``default_rng([seed, suite, sequence, n])``, so a cell's cases do not depend
  on the other cells' counts.
- **Case ids** read ``<suite>-<sequence>-<n>-<k>``, k zero-padded to 4 digits,
  so ids sort like the cases within a cell; results are keyed and sorted by id.
- **Subsets** (``--limit N``): the first N cases of every (suite, sequence, n)
  cell, so a subset keeps every cell of Tables II and III.

The file holds the inputs only (codes, angles, seeds); rotations are computed
from them on load by the same function that generated them, and
``generate_testset(0)`` reproduces the stored arrays bit for bit.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trainer.files import cache_root
from trainer.rotation.decompose import PROPER_SEQUENCES as PROPER
from trainer.rotation.quaternion import AXES, Quat, as_tuple, quat_mul

SUITES = ("xyz", "parallel")
COUNTS: dict[str, tuple[int, int, int]] = {"xyz": (600, 2000, 4000), "parallel": (200, 1000, 2000)}
"""Cases per sequence needing 1, 2, 3 rotations (Table I)."""
MARGIN = 0.2
SEED_BASE = 2_000_000
SEED_STRIDE = 100_000
FORMAT = 1
DEFAULT_PATH = Path(__file__).resolve().parent / "testset.npz"


@dataclass(frozen=True)
class Case:
    """One test pose: ``rotation`` applied to the settled start of env seed ``seed``."""

    case_id: str
    suite: str
    sequence: str
    n_rotations: int
    angles: tuple[float, float, float]
    """The generating angles (rad) about sequence[0], [1], [2]; unused ones are 0."""
    seed: int
    rotation: Quat
    """R_a3(t3) R_a2(t2) R_a1(t1), (w, x, y, z): the target relative to the start."""

    @property
    def cell(self) -> tuple[str, str, int]:
        return self.suite, self.sequence, self.n_rotations


def _draw_angles(rng: np.random.Generator, suite: str, sequence: str, n: int,
                 count: int) -> np.ndarray:
    """(count, 3) angles for one cell, following the rules in the module docstring."""
    out = np.zeros((count, 3))
    hi = np.pi - MARGIN if n == 3 else np.pi
    for k in range(n):
        if suite == "parallel" and sequence[k] in "xy":
            values = np.array([-np.pi / 2, np.pi / 2] if n == 3 else [-np.pi / 2, np.pi / 2, np.pi])
            out[:, k] = values[rng.integers(len(values), size=count)]
        else:
            magnitude = rng.uniform(MARGIN, hi, size=count)
            out[:, k] = np.where(rng.integers(2, size=count) == 1, magnitude, -magnitude)
    return out


def compose(sequence: str, angles: np.ndarray) -> np.ndarray:
    """R_a3(t3) R_a2(t2) R_a1(t1) for rows of angles (world axes; the first applies first)."""
    angles = np.atleast_2d(np.asarray(angles, np.float64))
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(angles), 1))
    for k, axis in enumerate(sequence):
        half = 0.5 * angles[:, k:k + 1]
        q = quat_mul(np.concatenate([np.cos(half), np.sin(half) * AXES[axis]], axis=1), q)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _arrays(seed: int) -> dict[str, np.ndarray]:
    suites, seqs, ns, ks, angles = [], [], [], [], []
    for si, suite in enumerate(SUITES):
        for qi, sequence in enumerate(PROPER):
            for n, count in enumerate(COUNTS[suite], start=1):
                rng = np.random.default_rng([seed, si, qi, n])
                angles.append(_draw_angles(rng, suite, sequence, n, count))
                suites.append(np.full(count, si, np.int8))
                seqs.append(np.full(count, qi, np.int8))
                ns.append(np.full(count, n, np.int8))
                ks.append(np.arange(count, dtype=np.int32))
    total = sum(len(k) for k in ks)
    meta = {"format": FORMAT, "seed": seed, "margin": MARGIN, "suites": SUITES,
            "sequences": PROPER, "counts": COUNTS}
    return {
        "suite": np.concatenate(suites), "sequence": np.concatenate(seqs),
        "n_rotations": np.concatenate(ns), "index": np.concatenate(ks),
        "angles": np.concatenate(angles),
        "seed": SEED_BASE + SEED_STRIDE * seed + np.arange(total, dtype=np.int64),
        "meta": np.array(json.dumps(meta, sort_keys=True)),
    }


def _cases(arrays: dict[str, np.ndarray]) -> list[Case]:
    meta = json.loads(str(arrays["meta"]))
    suites, sequences = meta["suites"], meta["sequences"]
    cases = []
    rotations = np.empty((len(arrays["seed"]), 4))
    for qi, sequence in enumerate(sequences):
        rows = arrays["sequence"] == qi
        rotations[rows] = compose(sequence, arrays["angles"][rows])
    for i in range(len(arrays["seed"])):
        suite, sequence = suites[arrays["suite"][i]], sequences[arrays["sequence"][i]]
        n = int(arrays["n_rotations"][i])
        a1, a2, a3 = arrays["angles"][i]
        cases.append(Case(
            case_id=f"{suite}-{sequence}-{n}-{int(arrays['index'][i]):04d}", suite=suite,
            sequence=sequence, n_rotations=n,
            angles=(float(a1), float(a2), float(a3)),
            seed=int(arrays["seed"][i]),
            rotation=as_tuple(rotations[i]),
        ))
    return cases


def generate_testset(seed: int = 0) -> list[Case]:
    """The test set drawn from ``seed`` (0 gives the stored file's cases)."""
    return _cases(_arrays(seed))


def save_testset(path: str | Path = DEFAULT_PATH, seed: int = 0) -> Path:
    """Write the inputs of ``generate_testset(seed)`` as compressed .npz (no pickle)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, allow_pickle=False, **_arrays(seed))
    return path


def read_arrays(path: str | Path | None = None) -> dict[str, np.ndarray]:
    """The stored arrays, checked for format; ``allow_pickle=False`` always."""
    path = Path(path) if path is not None else DEFAULT_PATH
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no test set "
                                "(python -m trainer.evaluation.testset writes it)")
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays.get("meta", "{}")))
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: test set format {meta.get('format')!r}, expected {FORMAT}")
    return arrays


def subset(cases: list[Case], limit: int | None) -> list[Case]:
    """The first ``limit`` cases of every (suite, sequence, n) cell, in order (None: all)."""
    if limit is None:
        return list(cases)
    if limit < 1:
        raise ValueError(f"limit must be positive, got {limit}")
    seen: dict[tuple[str, str, int], int] = {}
    out = []
    for case in cases:
        k = seen.get(case.cell, 0)
        if k < limit:
            out.append(case)
        seen[case.cell] = k + 1
    return out


DRAWS = {"test": 0, "dev": 1, "dev2": 2}
"""The named draws of Table I's construction, and what each may be used for.

- ``test`` (seed 0, ``testset.npz``): the paper's test set. Run once per released
  configuration, with the code frozen; nothing is chosen on it from now on.
- ``dev`` (seed 1): the second set, drawn part-way through the converge rules and used as
  their gate several times, so it is dev data: rules, thresholds, checkpoints and defaults
  are chosen on it.
- ``dev2`` (seed 2): a fresh draw no choice has seen, for a choice that must be confirmed
  on dev data it was not tuned on.
"""


def testset_path(name_or_path: str | Path | None) -> Path:
    """The file of a named draw (``DRAWS``; a dev draw is written once to the cache) or a path.

    None and "test" are the stored test set.
    """
    if name_or_path is None or str(name_or_path) == "test":
        return DEFAULT_PATH
    name = str(name_or_path)
    if name not in DRAWS:
        return Path(name)
    path = cache_root() / "testsets" / f"{name}-seed{DRAWS[name]}.npz"
    if not path.is_file():
        save_testset(path, DRAWS[name])
    return path


def load_testset(path: str | Path | None = None, limit: int | None = None) -> list[Case]:
    """The stored test set (``testset.npz`` here by default), optionally its ``limit`` subset."""
    return subset(_cases(read_arrays(path)), limit)


def main(argv: list[str] | None = None) -> int:
    """``python -m trainer.evaluation.testset [path] [--seed N]``: write a test set.

    Seed 0 (re)writes the stored file. Another seed draws a second set of the same layout
    with seeds of its own (``SEED_BASE + SEED_STRIDE * seed``), for checking on cases no
    choice was tuned on: ``paper-tables --testset PATH``.
    """
    import argparse

    p = argparse.ArgumentParser(prog="python -m trainer.evaluation.testset",
                                description="write the Table I test set drawn from a seed")
    p.add_argument("path", nargs="?", default=str(DEFAULT_PATH), help="where to write it")
    p.add_argument("--seed", type=int, default=0, help="the draw (0: the stored test set)")
    args = p.parse_args(argv)
    if args.seed < 0:
        p.error("--seed must be non-negative")
    print(save_testset(args.path, args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
