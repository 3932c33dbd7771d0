"""Seeded ``/episode`` and ``/decompose`` answers, pinned by hash across refactors.

Untrained checkpoints built here from fixed seeds (nothing read from ``models/``), a
handful of episodes that between them take every path of the executor (open loop and
``converge``, split, auto, an explicit Davenport triple, an absolute target from a set start,
end-to-end, and a ``converge`` re-plan that needs a primitive not loaded), each answer
with its ``elapsed_s`` left out, hashed as canonical JSON. The hash was recorded before
``trainer/`` was reorganised by concern (issue 10), so equality proves that the move
changed no bit of any answer. One number is left out: ``/decompose``'s
``recomposition_error``, which that change computes with the one sign-invariant metric
(``angle_between``) instead of a second formula of its own, so its value (~1e-16) moved in
its last digits; ``tests/test_decompose.py`` bounds it. The chained episodes name
``mode`` since ``/episode``'s default became ``converge`` (issue 12): with the mode they
were recorded in, the hash held through that change and the ``tilted_stages`` field; they
are sent with ``RECORDED_DEFAULTS`` since those defaults became z-y-z and ``aware``.

Floating point is only reproducible on the build it was recorded with: torch picks its
CPU kernels by instruction set, and one rounding difference changes a trajectory. The
test therefore runs where a recorded platform matches and says why it skips elsewhere;
re-record ``PINNED`` (``print(_answers_hash(...))``) only for a deliberate change.

Re-recorded on 2026-12-22 for two deliberate changes at once: the measured planner (#37:
``auto`` and every ``converge`` choice read from stage tables; these untrained models have
none, so they are planned as unmeasured) and the removal of ``closed_loop`` (#36: the two
episodes that ran it, the split episode and the z-only re-plan, run ``converge``).
"""

from __future__ import annotations

import hashlib
import json
import math
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings

PLATFORM = {"torch": "2.13.0+cpu", "mujoco": "3.11.0", "numpy": "2.4.6"}
"""What the hashes below were recorded on, bar the CPU's instruction set (``PINNED``'s key)."""
PINNED = {
    "AVX512": "746fa7a2ea4b88fb8a38d838085fbd6698329bec64736f82f0e000bf7be579ff",
}
"""Per instruction set. The AVX-512 hash was re-recorded on 2026-12-22 (session 25, an Intel
Xeon) when the planner stopped offering ways of running a stage with a turn under
``rules.min_stage_angle`` (those turns had scored as done, so these untrained models' plans
halved tiny corrections); the same code with that one check taken out reproduced the hash
before it (``09596324...``, recorded that morning with the measured planner and without
``closed_loop``, itself after the same machine reproduced ``90749de7...``), so the platform
key holds. The AVX2 hash (an AMD EPYC, ``327c2a72...``) is of the code before the
change and cannot be re-made on an AVX-512 machine (``ATEN_CPU_CAPABILITY=avx2`` there gives
the AVX-512 answers: the difference is not torch's dispatch alone), so AVX2 machines skip
this test until one re-records it: ``print(_answers_hash(tmp_path))`` there, twice."""

READOUT_FIELDS = ("readout", "held_steps", "paper_success")
"""What the strict read-out (#36) added to every ``/episode`` answer, left out of the hash:
with them out, the hash recorded before it still holds, so the read-out changed no
trajectory, stage or ``success`` of these episodes (their budgets are too short to hold a
goal 25 steps, as they were too short to reach one)."""
STAGE_FIELDS = ("move", "part")
"""What every stage of an answer gained in #39 (the move it belongs to), left out of the
hash the same way: with them out, the answers were bit for bit the pinned ones."""
EULER = {"euler": {"sequence": "zxz", "angles": [0.4, 0.6, -0.3]}}
RECORDED_DEFAULTS: dict[str, Any] = {"sequence": "auto", "tilted_stages": "auto"}
"""``/episode``'s defaults when the hash was recorded, sent with every episode below that
does not name its own (as each names ``mode``): the later defaults (z-y-z, ``aware``: #12)
leave these answers alone: the trainer's requests are the ones they were."""
EPISODES: list[dict[str, Any]] = [
    {"rotation": EULER, "sequence": "zxz", "steps_per_stage": 6, "seed": 7, "record": "full",
     "mode": "open_loop"},
    {"rotation": {"rotvec": [0.3, -2.0, 0.5]}, "mode": "converge", "split_large": True,
     "steps_per_stage": 5, "seed": 3},
    {"rotation": EULER, "axes": ["z", [0.0, 1.0, 0.0], "x"], "steps_per_stage": 4, "seed": 11,
     "record": "summary", "mode": "open_loop"},
    {"target": {"quaternion": [0.9, 0.1, -0.3, 0.2]}, "initial": {"quaternion": [1, 0, 0, 0]},
     "sequence": "xyx", "steps_per_stage": 4, "seed": 5, "mode": "open_loop"},
    {"rotation": EULER, "policy": "rotate-xyz", "steps_per_stage": 3, "budget": 9, "seed": 2,
     "record": "full"},
]
Z_ONLY_EPISODES: list[dict[str, Any]] = [
    # seed 0: the first re-plan needs an x stage, so the episode ends with a reason
    {"rotation": {"quaternion": [math.cos(0.3), 0.0, 0.0, math.sin(0.3)]},
     "mode": "converge", "steps_per_stage": 10, "seed": 0, "record": "summary"},
]
DECOMPOSITIONS: list[dict[str, Any]] = [
    {"target": EULER, "sequence": "auto", "split_large": True},
    {"target": {"quaternion": [0.2, 0.5, -0.7, 0.1]}, "axes": [[1, 1, 0], [0, 0, 1], "x"]},
]


def _platform() -> dict[str, str]:
    return {"torch": torch.__version__, "mujoco": metadata.version("mujoco"),
            "numpy": metadata.version("numpy")}


def _models(root: Path, tasks: tuple[str, ...], seed: int) -> Path:
    from trainer.policy import save_untrained

    for i, task in enumerate(tasks):
        save_untrained(root / task, task, hidden=16, layers=2, seed=seed + i)
    return root


def _answers(models_dir: Path, episodes: list[dict[str, Any]],
             decompositions: list[dict[str, Any]]) -> list[Any]:
    settings = Settings(models_dir=models_dir, pool_threads=1, max_steps_per_stage=20)
    out: list[Any] = []
    with TestClient(create_app(settings)) as client:
        for path, bodies in (("/episode", episodes), ("/decompose", decompositions)):
            for body in bodies:
                if path == "/episode":
                    body = {**RECORDED_DEFAULTS, **body}
                response = client.post(path, json=body)
                assert response.status_code == 200, response.text
                answer = response.json()
                answer.pop("elapsed_s")
                answer.pop("recomposition_error", None)  # /decompose's: see the docstring
                for name in READOUT_FIELDS:  # added after the hash: tests/test_readout.py
                    answer.pop(name, None)
                for stage in answer["stages"] if path == "/episode" else []:
                    for name in STAGE_FIELDS:
                        stage.pop(name)
                out.append(answer)
    return out


def _answers_hash(tmp_path: Path) -> str:
    full = _models(tmp_path / "all", ("rotate-x", "rotate-y", "rotate-z", "rotate-xyz"),
                   seed=100)
    z_only = _models(tmp_path / "z", ("rotate-z",), seed=0)
    answers = [*_answers(full, EPISODES, DECOMPOSITIONS), *_answers(z_only, Z_ONLY_EPISODES, [])]
    assert answers[-1]["reason"].startswith("re-plan after stage 1")  # the partial path ran
    text = json.dumps(answers, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@pytest.mark.slow
def test_seeded_episode_answers_are_bit_for_bit_the_pinned_ones(tmp_path):
    here, cpu = _platform(), torch.backends.cpu.get_cpu_capability()
    if here != PLATFORM or cpu not in PINNED:
        pytest.skip(f"answers pinned on {PLATFORM} with {', '.join(PINNED)}, "
                    f"this is {here} with {cpu}")
    assert _answers_hash(tmp_path) == PINNED[cpu]
