"""What runs on the pool threads: inference, episodes and videos.

Each thread gets its own ``Executor`` (and so its own envs, reused episode
after episode: MuJoCo data is allocated once per thread, never per request)
and its own render envs. The policies themselves are shared; every call goes
through ``DeadlinePolicy`` so a job past its deadline stops at its next step.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from service.pool import check_deadline
from service.render import Renderer
from trainer.chain.executor import Executor
from trainer.chain.request import EpisodeRequest
from trainer.policy import Policy


class DeadlinePolicy:
    """A ``Policy`` whose ``act`` first checks the current job's deadline.

    The executor calls ``act`` once per env step, which makes it the natural
    place to cut a long episode off; everything else is the wrapped policy's.
    """

    def __init__(self, policy: Policy) -> None:
        self._policy = policy

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)

    def act(self, observation: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        check_deadline()
        return self._policy.act(observation, desired_goal)


class Jobs:
    """The job functions the pool threads run, over one set of loaded models; safe to call
    from many threads at once. (Not to be confused with ``Settings.workers``, the number
    of uvicorn processes: each process has one ``Jobs``.)"""

    def __init__(self, models: dict[str, Policy],
                 primitives: Mapping[str, str] | None = None) -> None:
        """``primitives``: axis -> model name for chaining (``registry.choose_primitives``)."""
        self._wrapped: dict[str, Any] = {k: DeadlinePolicy(p) for k, p in models.items()}
        self._primitives = None if primitives is None else dict(primitives)
        self._local = threading.local()
        self.renderer = Renderer()
        # An executor holds no env until it runs, so one for validation costs nothing.
        self.checker = self._new_executor()

    def _new_executor(self) -> Executor:
        return Executor(self._wrapped, max_batch=1, primitives=self._primitives)

    def executor(self) -> Executor:
        """This thread's executor (built on first use)."""
        ex = getattr(self._local, "executor", None)
        if ex is None:
            ex = self._local.executor = self._new_executor()
        return ex

    def check(self, request: EpisodeRequest) -> None:
        """Validate against the loaded models without running: cheap, so done on the loop."""
        self.checker.check(request)

    def act(self, model: str, observation: list[Any], desired_goal: list[Any]) -> list[Any]:
        action = self._wrapped[model].act(np.asarray(observation, dtype=np.float64),
                                          np.asarray(desired_goal, dtype=np.float64))
        return action.tolist()

    def episode(self, request: EpisodeRequest) -> dict[str, Any]:
        return self.executor().run(request).to_dict()

    def video(self, request: EpisodeRequest, size: int, max_frames: int
              ) -> tuple[bytes, dict[str, Any]]:
        """The GIF and the episode's record without its trajectory (for headers and metrics)."""
        record = self.executor().run(request).to_dict()
        check_deadline()
        gif = self.renderer.gif(record, size, max_frames)
        record.pop("trajectory")
        return gif, record
