"""The DDPG learner for HER, faithful to OpenAI baselines' ``her/ddpg.py``.

One update: y = clip(r + gamma Q'(o2, g, pi'(o2, g)), -1/(1-gamma), 0);
critic loss (Q(o, g, u) - y)^2; actor loss -Q(o, g, pi(o, g)) + l2 * pi^2.
Targets move by polyak averaging once per cycle, not per batch.
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from trainer.files import cpuinfo_field
from trainer.hand.constants import ACTION_DIM, GOAL_DIM, OBS_DIM
from trainer.her.config import TrainConfig
from trainer.her.networks import Actor, Critic, preprocess
from trainer.her.normalizer import Normalizer


def _adam(params: Iterable[torch.nn.Parameter], lr: float, impl: str) -> torch.optim.Adam:
    """Adam with the chosen kernel: the update maths is the same, only its speed differs.

    'single' is torch's per-tensor loop; 'foreach' batches the 8 small tensors of a
    3x256 net into a few multi-tensor ops; 'fused' is one kernel per step.
    """
    if impl == "fused":
        return torch.optim.Adam(params, lr=lr, fused=True)
    if impl == "foreach":
        return torch.optim.Adam(params, lr=lr, foreach=True)
    if impl == "single":
        return torch.optim.Adam(params, lr=lr, foreach=False)
    raise ValueError(f"unknown Adam kernel {impl!r}")


BF16_FLAGS = ("avx512_bf16", "amx_bf16")
"""CPU flags (``/proc/cpuinfo``) of a native bfloat16 matrix unit. Without one, torch's bf16
autocast falls back to converting loops: an update of the fast presets (batch 1024) took
23x its fp32 time on an AVX2-only AMD EPYC (``benchmarks/bench_update.py``, 2.8 s vs 0.12 s);
on the AMX machine the presets were measured on it took 0.65x."""


def native_bf16(cpuinfo: str | Path = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU multiplies bfloat16 natively; None where it cannot be told."""
    flags = cpuinfo_field("flags", cpuinfo)
    return None if flags is None else any(f in flags.split() for f in BF16_FLAGS)


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
KEEP_FREED_BYTES = 32 << 20
"""glibc's largest mmap threshold. An fp32 update at batch 1024 allocates dozens of 1 MB
activations; under glibc's defaults each comes from a fresh mmap and is returned on free, about
1,000 page faults an update. Kept in the heap instead, an update measured 0.89x its CPU time
(``benchmarks/bench_update.py --malloc``)."""


def keep_freed_memory() -> bool:
    """Let glibc keep the learner's freed activations for the next update (``KEEP_FREED_BYTES``).
    Process-wide and for good (glibc's dynamic threshold stays off); False where the C library
    is not glibc."""
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return (bool(mallopt(M_MMAP_THRESHOLD, KEEP_FREED_BYTES))
            and bool(mallopt(M_TRIM_THRESHOLD, 16 * KEEP_FREED_BYTES)))


class DDPGLearner:
    """Actor, critic, their targets and optimisers, and the o/g normalisers of one run."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        self.actor = Actor(cfg.hidden, cfg.layers)
        self.critic = Critic(cfg.hidden, cfg.layers)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        for p in (*self.actor_target.parameters(), *self.critic_target.parameters()):
            p.requires_grad_(False)
        self.actor_opt = _adam(self.actor.parameters(), cfg.lr_actor, cfg.adam)
        self.critic_opt = _adam(self.critic.parameters(), cfg.lr_critic, cfg.adam)
        self.o_norm = Normalizer(OBS_DIM, cfg.norm_eps, cfg.norm_clip)
        self.g_norm = Normalizer(GOAL_DIM, cfg.norm_eps, cfg.norm_clip)
        gamma = cfg.discount
        self.gamma = gamma
        self.clip_return = 1.0 / (1.0 - gamma) if cfg.clip_return else np.inf
        self._frozen_critics = [copy.deepcopy(self.critic) for _ in range(2)]
        for p in (*self._frozen_critics[0].parameters(), *self._frozen_critics[1].parameters()):
            p.requires_grad_(False)
        self._pool: ThreadPoolExecutor | None = None

    def _autocast(self) -> contextlib.AbstractContextManager[object]:
        """bf16 runs the matrix products in bfloat16 (AMX on recent x86); weights, Adam's
        moments, targets and losses stay float32. Off, nothing changes."""
        if self.cfg.bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def norm_stats(self) -> dict[str, np.ndarray]:
        return {"o_mean": self.o_norm.mean, "o_std": self.o_norm.std,
                "g_mean": self.g_norm.mean, "g_std": self.g_norm.std}

    def _inputs(self, o: np.ndarray, g: np.ndarray, stats: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.from_numpy(preprocess(o, g, stats, self.cfg.clip_obs, self.cfg.norm_clip,
                                           self.cfg.symmetric))

    def update(self, batch: dict[str, np.ndarray]) -> tuple[float, float]:
        """One gradient step of the critic, then one of the actor against the stepped critic."""
        return self.update_many([batch])[0]

    def update_many(self, batches: Iterable[dict[str, np.ndarray]]) -> list[tuple[float, float]]:
        """A cycle's gradient steps, in order: (critic loss, actor loss) per batch.

        Step k is the critic's step on batch k, then the actor's against that stepped
        critic. The critic's step k+1 reads only the critic and the target nets (fixed
        within a cycle), never the actor, so with ``learner_threads`` 2 the actor's step k
        runs on a second thread beside the critic's step k+1, against a copy of the
        critic as step k left it. Each step computes exactly what it computes in turn
        (``tests/test_learner.py`` checks the weights bit for bit); on two cores the
        learner, which sets the pace in fp32, nearly halves its wall time
        (``benchmarks/bench_update.py``). ``batches`` may be a generator: each batch is
        drawn on this thread just before its critic step, in the same order as ever.
        """
        if self.cfg.learner_threads == 1:
            out = []
            for batch in batches:
                c, x = self._critic_step(batch)
                out.append((c, self._actor_step(self._snapshot_critic(0), x)))
            return out
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="actor-step")
        critic_losses: list[float] = []
        actor_steps: list[Future[float]] = []
        for k, batch in enumerate(batches):
            c, x = self._critic_step(batch)
            critic_losses.append(c)
            if k >= 2:  # the copy this step writes was read by the actor's step k-2
                actor_steps[k - 2].result()
            critic = self._snapshot_critic(k % 2)
            actor_steps.append(self._pool.submit(self._actor_step, critic, x))
        return [(c, a.result()) for c, a in zip(critic_losses, actor_steps, strict=True)]

    def _critic_step(self, batch: dict[str, np.ndarray]) -> tuple[float, torch.Tensor]:
        """Fit Q(o, g, u) to the clipped one-step target: its loss, and the batch's inputs."""
        stats = self.norm_stats()
        x = self._inputs(batch["o"], batch["g"], stats)
        x2 = self._inputs(batch["o2"], batch["g"], stats)
        u = torch.from_numpy(batch["u"])
        r = torch.from_numpy(batch["r"])
        with torch.no_grad(), self._autocast():
            q2 = self.critic_target(x2, self.actor_target(x2)).float()
        y = torch.clamp(r + self.gamma * q2, -self.clip_return, 0.0)
        with self._autocast():
            q = self.critic(x, u).float()
        critic_loss = torch.mean(torch.square(q - y))
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        return float(critic_loss.detach()), x

    def _snapshot_critic(self, slot: int) -> Critic:
        """The critic as it is now, in a frozen copy (no weight grads) the actor's step reads."""
        frozen = self._frozen_critics[slot]
        with torch.no_grad():
            for p, q in zip(self.critic.parameters(), frozen.parameters(), strict=True):
                q.copy_(p)
        return frozen

    def _actor_step(self, critic: Critic, x: torch.Tensor) -> float:
        """Move pi(o, g) up the given critic's Q, with the L2 penalty on its actions."""
        with self._autocast():
            pi = self.actor(x)
            q_pi = critic(x, pi)
        pi = pi.float()
        actor_loss = -q_pi.float().mean() + self.cfg.action_l2 * torch.mean(torch.square(pi))
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        return float(actor_loss.detach())

    @torch.no_grad()
    def update_targets(self) -> None:
        tau = self.cfg.polyak
        for net, tgt in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                pt.mul_(tau).add_(p, alpha=1.0 - tau)

    def actor_weights(self) -> dict[str, np.ndarray]:
        return {k: v.detach().numpy().copy() for k, v in self.actor.state_dict().items()}

    # --------------------------------------------------------------- resume state
    def state_tensors(self) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        for prefix, mod in (("actor", self.actor), ("critic", self.critic),
                            ("actor_target", self.actor_target),
                            ("critic_target", self.critic_target)):
            for k, v in mod.state_dict().items():
                out[f"{prefix}.{k}"] = v.detach().clone().contiguous()
        for prefix, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt)):
            for idx, st in opt.state_dict()["state"].items():
                for k, v in st.items():
                    v = torch.as_tensor(v).detach().clone()
                    out[f"{prefix}.{idx}.{k}"] = (v.reshape(1) if k == "step" else v).contiguous()
        for prefix, norm in (("o_norm", self.o_norm), ("g_norm", self.g_norm)):
            for k, v in norm.state().items():
                out[f"{prefix}.{k}"] = torch.from_numpy(np.ascontiguousarray(v))
        return out

    def load_state_tensors(self, t: dict[str, torch.Tensor]) -> None:
        for prefix, mod in (("actor", self.actor), ("critic", self.critic),
                            ("actor_target", self.actor_target),
                            ("critic_target", self.critic_target)):
            mod.load_state_dict({k[len(prefix) + 1:]: v for k, v in t.items()
                                 if k.startswith(prefix + ".")})
        for prefix, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt)):
            sd = opt.state_dict()
            state: dict[int, dict[str, torch.Tensor]] = {}
            for k, v in t.items():
                if k.startswith(prefix + "."):
                    _, idx, name = k.split(".")
                    state.setdefault(int(idx), {})[name] = v.reshape(()) if name == "step" else v
            sd["state"] = state
            opt.load_state_dict(sd)
        for prefix, norm in (("o_norm", self.o_norm), ("g_norm", self.g_norm)):
            norm.load_state({k: t[f"{prefix}.{k}"].numpy() for k in ("sum", "sumsq", "count")})


def synthetic_batch(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A replay batch of the learner's shapes with random contents (70% reward -1).

    For timing and checking an update without an env or a buffer: the cost of an update
    does not depend on what the numbers are.
    """
    rng = np.random.default_rng(seed)
    f = np.float32
    return {"o": rng.standard_normal((n, OBS_DIM)).astype(f),
            "o2": rng.standard_normal((n, OBS_DIM)).astype(f),
            "g": rng.standard_normal((n, GOAL_DIM)).astype(f),
            "u": rng.uniform(-1, 1, (n, ACTION_DIM)).astype(f),
            "r": -(rng.uniform(size=n) < 0.7).astype(f)}
