"""Running mean/std normaliser, as baselines': separate stats for o and g, clip 5."""

from __future__ import annotations

import numpy as np


def normalize(x: np.ndarray, mean: np.ndarray, std: np.ndarray, clip: float) -> np.ndarray:
    """(x - mean) / std, clipped to +-clip: how every consumer of a policy scales its inputs."""
    return np.clip((x - mean) / std, -clip, clip)


class Normalizer:
    """Accumulates sums in float64 so millions of updates lose no precision."""

    def __init__(self, size: int, eps: float = 0.01, clip: float = 5.0) -> None:
        self.size, self.eps, self.clip = size, eps, clip
        self.sum = np.zeros(size, np.float64)
        self.sumsq = np.zeros(size, np.float64)
        self.count = 0
        self.mean = np.zeros(size, np.float64)
        self.std = np.ones(size, np.float64)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, self.size)
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += x.shape[0]
        self._derive()

    def _derive(self) -> None:
        """Mean and std from the sums (the std floored at eps)."""
        self.mean = self.sum / self.count
        var = self.sumsq / self.count - np.square(self.mean)
        self.std = np.sqrt(np.maximum(self.eps**2, var))

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """``x`` scaled by the running stats, as ``networks.preprocess`` does with saved ones."""
        return normalize(x, self.mean, self.std, self.clip)

    def state(self) -> dict[str, np.ndarray]:
        return {"sum": self.sum, "sumsq": self.sumsq, "count": np.array([self.count], np.int64)}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self.sum = np.asarray(state["sum"], np.float64).copy()
        self.sumsq = np.asarray(state["sumsq"], np.float64).copy()
        self.count = int(np.asarray(state["count"]).reshape(-1)[0])
        if self.count:
            self._derive()
