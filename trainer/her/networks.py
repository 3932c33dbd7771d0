"""Actor and critic MLPs and the input preprocessing every consumer of a policy shares.

Training workers, the learner, ``Policy.act`` and the service all go through
``preprocess`` so a checkpoint acts the same wherever it is loaded.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from trainer.hand.constants import ACTION_DIM, GOAL_DIM, OBS_DIM
from trainer.her.normalizer import normalize
from trainer.her.symmetry import symmetric_inputs


def mlp(n_in: int, n_out: int, hidden: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    width = n_in
    for _ in range(layers):
        mods += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    mods.append(nn.Linear(width, n_out))
    return nn.Sequential(*mods)


class Actor(nn.Module):
    """pi(o, g) in [-1, 1]^20 (tanh output, max_u = 1)."""

    def __init__(self, hidden: int = 256, layers: int = 3, obs_dim: int = OBS_DIM,
                 goal_dim: int = GOAL_DIM, act_dim: int = ACTION_DIM) -> None:
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, act_dim, hidden, layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(x))


class Critic(nn.Module):
    """Q(o, g, u); the learner clips its targets to [-1/(1-gamma), 0]."""

    def __init__(self, hidden: int = 256, layers: int = 3, obs_dim: int = OBS_DIM,
                 goal_dim: int = GOAL_DIM, act_dim: int = ACTION_DIM) -> None:
        super().__init__()
        self.net = mlp(obs_dim + goal_dim + act_dim, 1, hidden, layers)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, u], dim=-1)).squeeze(-1)


def network_inputs(o: np.ndarray, g: np.ndarray, clip_obs: float, symmetric: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
    """o and g as the networks see them before normalisation: in the cube's symmetry frame
    nearest the world's when ``symmetric`` (``trainer.her.symmetry``), then clipped.

    The one place that says so, for the normaliser's updates and for every forward pass:
    stats of other inputs than the networks get would normalise the wrong thing.
    """
    if symmetric:
        o, g = symmetric_inputs(o, g)
    return np.clip(o, -clip_obs, clip_obs), np.clip(g, -clip_obs, clip_obs)


def preprocess(
    o: np.ndarray, g: np.ndarray, stats: dict[str, np.ndarray], clip_obs: float, clip_norm: float,
    symmetric: bool = False,
) -> np.ndarray:
    """``network_inputs``, normalised by o's and g's own stats, concatenated (float32)."""
    o, g = network_inputs(o, g, clip_obs, symmetric)
    on = normalize(o, stats["o_mean"], stats["o_std"], clip_norm)
    gn = normalize(g, stats["g_mean"], stats["g_std"], clip_norm)
    return np.concatenate([on, gn], axis=-1).astype(np.float32)
