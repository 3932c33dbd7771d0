"""Episode ring buffer with vectorised HER 'future' relabelling (baselines' sampler).

Episodes are stored whole, so a 'future' goal is one array index away:
for a transition at t, with probability future_p = 1 - 1/(1+k) the goal is
replaced by the achieved goal at t + 1 + floor(U * (T - t)), i.e. one of the
states *after* the action at t, from t+1 to T inclusive. The reward is then
recomputed from ag[t+1] (the achieved goal the action produced) and the new
goal, with the task's own ``compute_reward`` (or ``dropped_fail``'s wrapping of it).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from trainer.hand.constants import DROP_HEIGHT

RewardFn = Callable[[np.ndarray, np.ndarray, dict], np.ndarray]


def dropped_fail(reward_fn: RewardFn) -> RewardFn:
    """``reward_fn``, with -1 for every achieved goal whose cube lies under ``DROP_HEIGHT``.

    Every task ignores the goal's position, so HER's 'future' relabelling, given a cube
    that fell, sets goals to the orientation it came to rest in on the floor and scores
    reaching them 0: the critic can learn that letting go of the cube achieves goals (a
    fine-tune of rotate-y on hand-over starts ended dropping 16% of its half turns; with
    this, 4%). Scored -1, a dropped cube achieves nothing, which is how the evaluation
    counts it.
    """

    def reward(achieved_goal: np.ndarray, goal: np.ndarray, info: dict) -> np.ndarray:
        r = np.asarray(reward_fn(achieved_goal, goal, info), np.float32)
        dropped = achieved_goal[..., 2] < DROP_HEIGHT  # a goal's position comes first: x y z
        return np.where(dropped, np.float32(-1.0), r)

    return reward


class EpisodeBuffer:
    def __init__(self, max_transitions: int, T: int, dims: dict[str, int]) -> None:
        self.T = T
        self.capacity = max(1, max_transitions // T)
        self.o = np.zeros((self.capacity, T + 1, dims["o"]), np.float32)
        self.ag = np.zeros((self.capacity, T + 1, dims["g"]), np.float32)
        self.g = np.zeros((self.capacity, T, dims["g"]), np.float32)
        self.u = np.zeros((self.capacity, T, dims["u"]), np.float32)
        self.n_stored = 0  # episodes ever stored; the ring index is n_stored % capacity

    @property
    def size(self) -> int:
        return min(self.n_stored, self.capacity)

    def store(self, episodes: dict[str, np.ndarray]) -> None:
        """Store a batch of whole episodes: o/ag (B, T+1, .), g/u (B, T, .)."""
        n = episodes["o"].shape[0]
        idx = (self.n_stored + np.arange(n)) % self.capacity
        for key in ("o", "ag", "g", "u"):
            getattr(self, key)[idx] = episodes[key]
        self.n_stored += n

    def sample(
        self, batch_size: int, rng: np.random.Generator, reward_fn: RewardFn, future_p: float
    ) -> dict[str, np.ndarray]:
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return sample_her(
            {"o": self.o, "ag": self.ag, "g": self.g, "u": self.u},
            self.size, batch_size, rng, reward_fn, future_p,
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The stored episodes in ring order, with the counters that place them."""
        n = self.size
        return {"o": self.o[:n], "ag": self.ag[:n], "g": self.g[:n], "u": self.u[:n],
                "n_stored": np.array([self.n_stored]), "capacity": np.array([self.capacity])}

    def load_arrays(self, data: dict[str, np.ndarray]) -> None:
        """Restore saved episodes; a buffer of another capacity keeps the newest that fit.

        Same capacity: the ring is restored slot for slot, so a resumed run samples
        exactly what the uninterrupted run would have. Other capacity: the saved ring is
        unrolled oldest first, the newest ``capacity`` episodes are kept, and the counter
        restarts at their number, so ``size`` never covers a slot that holds no episode.
        """
        n = int(data["o"].shape[0])
        n_stored = int(data["n_stored"][0])
        saved_capacity = int(data["capacity"][0]) if "capacity" in data else n
        if n != min(n_stored, saved_capacity):
            raise ValueError(f"saved buffer holds {n} episodes, its counters say "
                             f"{min(n_stored, saved_capacity)}")
        if saved_capacity == self.capacity:
            for key in ("o", "ag", "g", "u"):
                getattr(self, key)[:n] = data[key]
            self.n_stored = n_stored
            return
        oldest_first = (n_stored - n + np.arange(n)) % saved_capacity
        keep = oldest_first[-self.capacity:]
        for key in ("o", "ag", "g", "u"):
            getattr(self, key)[: len(keep)] = data[key][keep]
        self.n_stored = len(keep)


def sample_her(
    episodes: dict[str, np.ndarray],
    n_episodes: int,
    batch_size: int,
    rng: np.random.Generator,
    reward_fn: RewardFn,
    future_p: float,
) -> dict[str, np.ndarray]:
    """Draw transitions uniformly over stored episodes and steps, relabel a fraction."""
    T = episodes["u"].shape[1]
    ep = rng.integers(0, n_episodes, size=batch_size)
    t = rng.integers(0, T, size=batch_size)
    g = episodes["g"][ep, t].copy()
    her = rng.uniform(size=batch_size) < future_p
    future_t = t + 1 + (rng.uniform(size=batch_size) * (T - t)).astype(np.int64)
    g[her] = episodes["ag"][ep[her], future_t[her]]
    ag2 = episodes["ag"][ep, t + 1]
    return {
        "o": episodes["o"][ep, t],
        "o2": episodes["o"][ep, t + 1],
        "ag": episodes["ag"][ep, t],
        "ag2": ag2,
        "u": episodes["u"][ep, t],
        "g": g,
        "r": np.asarray(reward_fn(ag2, g, {}), np.float32),
        "her": her,
        "ep": ep,
        "t": t,
        "future_t": np.where(her, future_t, -1),
    }
