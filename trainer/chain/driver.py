"""Many episodes stepped side by side, one batched ``Policy.act`` per policy and step.

Each episode is a generator that yields (policy, observation, goal) and is sent its
action back; the driver answers all episodes waiting on one policy with a single
batched call. ``Policy.act`` pads to fixed blocks, so an episode's actions do not
depend on which other episodes share its batch: a batch gives exactly what its
episodes give one by one (``tests/test_executor.py`` checks it).
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from typing import TYPE_CHECKING

import numpy as np

from trainer.chain.request import EpisodeRecord

if TYPE_CHECKING:
    from trainer.policy import Policy

StepRequest = tuple["Policy", np.ndarray, np.ndarray]
"""What an episode waits on: the policy to ask, its observation and its goal."""
EpisodeGen = Generator[StepRequest, np.ndarray, EpisodeRecord]


def drive(episodes: Sequence[EpisodeGen]) -> list[EpisodeRecord]:
    """Run every episode to its end, in lockstep; their records in the given order."""
    results: list[EpisodeRecord | None] = [None] * len(episodes)
    live: dict[int, EpisodeGen] = dict(enumerate(episodes))
    waiting: dict[int, StepRequest] = {}

    def advance(i: int, action: np.ndarray | None) -> None:
        try:
            waiting[i] = live[i].send(action) if action is not None else next(live[i])
        except StopIteration as stop:
            results[i] = stop.value
            waiting.pop(i, None)
            del live[i]

    for i in range(len(episodes)):
        advance(i, None)
    while waiting:
        groups: dict[int, list[int]] = {}
        for i in sorted(waiting):
            groups.setdefault(id(waiting[i][0]), []).append(i)
        for idx in groups.values():
            policy = waiting[idx[0]][0]
            actions = policy.act(np.stack([waiting[i][1] for i in idx]),
                                 np.stack([waiting[i][2] for i in idx]))
            for i, action in zip(idx, actions, strict=True):
                advance(i, action)
    done = [r for r in results if r is not None]
    if len(done) != len(results):
        raise RuntimeError("an episode generator stopped without returning its record")
    return done
