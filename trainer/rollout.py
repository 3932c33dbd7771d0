"""Env workers: each process steps its envs in lockstep and batches the actor.

The learner never waits on physics it does not need: with ``overlap`` it
sends the next cycle's rollout request before doing its gradient steps, and a
worker answers requests strictly in order, so the run stays deterministic for
a seed and worker count.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from trainer.rotations import angle_between


@dataclass
class RolloutSpec:
    task: str
    start: str | None
    n_envs: int
    seed: int
    T: int
    hidden: int
    layers: int
    clip_obs: float
    norm_clip: float
    noise_eps: float
    random_eps: float


def run_episodes(envs: list, actor_fn, T: int, explore_fn=None,
                 seeds=None) -> dict[str, np.ndarray]:
    """Run one episode per env side by side; actions for all envs come from one batch call."""
    n = len(envs)
    obs = [env.reset(seed=None if seeds is None else int(seeds[i]))[0]
           for i, env in enumerate(envs)]
    o = np.zeros((n, T + 1, obs[0]["observation"].shape[0]), np.float64)
    ag = np.zeros((n, T + 1, 7), np.float64)
    g = np.zeros((n, T, 7), np.float64)
    u = np.zeros((n, T, 20), np.float64)
    success = np.zeros(n)
    for i, ob in enumerate(obs):
        o[i, 0], ag[i, 0] = ob["observation"], ob["achieved_goal"]
    goals = np.stack([ob["desired_goal"] for ob in obs])
    for t in range(T):
        act = actor_fn(o[:, t], goals)
        if explore_fn is not None:
            act = explore_fn(act)
        for i, env in enumerate(envs):
            ob, _, _, _, info = env.step(act[i])
            o[i, t + 1], ag[i, t + 1] = ob["observation"], ob["achieved_goal"]
            success[i] = info["is_success"]
        g[:, t] = goals
        u[:, t] = act
    err = angle_between(ag[:, T, 3:], goals[:, 3:])
    return {"o": o.astype(np.float32), "ag": ag.astype(np.float32), "g": g.astype(np.float32),
            "u": u.astype(np.float32), "success": success, "angle_error": err}


def _worker_main(conn, spec: RolloutSpec, index: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    from trainer.networks import Actor, preprocess
    from trainer.tasks import make_env

    torch.set_num_threads(1)
    kwargs = {} if spec.start is None else {"start": spec.start}
    envs = [make_env(spec.task, **kwargs) for _ in range(spec.n_envs)]
    for i, env in enumerate(envs):
        env.reset(seed=spec.seed * 10_007 + index * 101 + i)
    test_envs = [make_env(spec.task, **kwargs) for _ in range(spec.n_envs)]
    for i, env in enumerate(test_envs):
        env.reset(seed=spec.seed * 10_007 + 5_003 + index * 101 + i)
    rng = np.random.default_rng([spec.seed, 77, index])
    actor = Actor(spec.hidden, spec.layers)

    def set_policy(weights: dict[str, np.ndarray], stats: dict[str, np.ndarray]):
        actor.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})

        @torch.no_grad()
        def act(o, g):
            x = preprocess(o, g, stats, spec.clip_obs, spec.norm_clip)
            return actor(torch.from_numpy(x)).numpy().astype(np.float64)

        return act

    def explore(u: np.ndarray) -> np.ndarray:
        u = np.clip(u + spec.noise_eps * rng.standard_normal(u.shape), -1.0, 1.0)
        random_u = rng.uniform(-1.0, 1.0, size=u.shape)
        pick = rng.binomial(1, spec.random_eps, size=(u.shape[0], 1))
        return u + pick * (random_u - u)

    while True:
        cmd, payload = conn.recv()
        if cmd == "rollout":
            conn.send(run_episodes(envs, set_policy(*payload), spec.T, explore))
        elif cmd == "test":
            weights, stats, n = payload
            act = set_policy(weights, stats)
            rounds = -(-n // spec.n_envs)
            results = [run_episodes(test_envs, act, spec.T) for _ in range(rounds)]
            conn.send({k: np.concatenate([r[k] for r in results])[:n]
                       for k in ("success", "angle_error")})
        elif cmd == "get_rng":
            conn.send({"rng": rng.bit_generator.state,
                       "envs": [e.np_random.bit_generator.state for e in envs],
                       "test_envs": [e.np_random.bit_generator.state for e in test_envs]})
        elif cmd == "set_rng":
            rng.bit_generator.state = payload["rng"]
            for e, st in zip(envs, payload["envs"], strict=True):
                e.np_random.bit_generator.state = st
            for e, st in zip(test_envs, payload["test_envs"], strict=True):
                e.np_random.bit_generator.state = st
            conn.send(True)
        elif cmd == "close":
            conn.send(True)
            return
        else:  # pragma: no cover - programming error
            raise ValueError(f"unknown worker command {cmd!r}")


class WorkerPool:
    """A fixed set of env worker processes; requests are broadcast, replies gathered in order."""

    def __init__(self, spec: RolloutSpec, n_workers: int) -> None:
        ctx = mp.get_context("spawn")
        self.conns = []
        self.procs = []
        per = RolloutSpec(**{**spec.__dict__, "n_envs": spec.n_envs // n_workers})
        for i in range(n_workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker_main, args=(child, per, i), daemon=True)
            p.start()
            self.conns.append(parent)
            self.procs.append(p)
        self.n_workers = n_workers

    def send(self, cmd: str, payloads: list[Any]) -> None:
        for conn, payload in zip(self.conns, payloads, strict=True):
            conn.send((cmd, payload))

    def broadcast(self, cmd: str, payload: Any = None) -> None:
        self.send(cmd, [payload] * self.n_workers)

    def gather(self) -> list[Any]:
        out = []
        for conn, proc in zip(self.conns, self.procs, strict=True):
            if not conn.poll(600):
                raise RuntimeError(f"env worker {proc.pid} did not answer within 600 s")
            out.append(conn.recv())
        return out

    def gather_episodes(self) -> dict[str, np.ndarray]:
        parts = self.gather()
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
                conn.poll(5) and conn.recv()
            except (BrokenPipeError, EOFError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
