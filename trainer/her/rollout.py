"""Env workers: each steps its envs in lockstep and batches the actor.

The learner never waits on physics it does not need: with ``overlap`` it
sends the next cycle's rollout request before doing its gradient steps, and a
worker answers requests strictly in order, so the run stays deterministic for
a seed and worker count.

One worker implementation, ``EnvWorker``, runs behind every backend: a spawned
process and a pipe here (``WorkerPool``, the default), or a Ray actor
(``trainer.her.ray_pool.RayWorkerPool``, ``--backend ray``). Both pools take the same
commands through ``EnvWorker.handle``, so a seed and worker count give the same
episodes whatever the backend (``tests/test_train_ray.py``). ``trainer.her.pools.make_pool``
picks one; it lives there because the Ray pool imports this module.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from trainer.hand.constants import ACTION_DIM, GOAL_DIM, GOAL_QUAT
from trainer.readout import held_success
from trainer.rotation.quaternion import angle_between
from trainer.stopping import leave_stop_to_parent, stop_signals_blocked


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
    symmetric: bool = False
    perturb: bool = False
    """Each exploring episode under a drawn perturbation (``TrainConfig.perturb``)."""


Actor = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A batch policy: (observations (B, 61), goals (B, 7)) -> actions (B, 20)."""


def run_episodes(envs: Sequence[Any], actor_fn: Actor, T: int,
                 explore_fn: Callable[[np.ndarray], np.ndarray] | None = None,
                 seeds: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    """Run one episode per env side by side; actions for all envs come from one batch call."""
    n = len(envs)
    obs = [env.reset(seed=None if seeds is None else int(seeds[i]))[0]
           for i, env in enumerate(envs)]
    o = np.zeros((n, T + 1, obs[0]["observation"].shape[0]), np.float64)
    ag = np.zeros((n, T + 1, GOAL_DIM), np.float64)
    g = np.zeros((n, T, GOAL_DIM), np.float64)
    u = np.zeros((n, T, ACTION_DIM), np.float64)
    success = np.zeros(n)  # the env's is_success at the last step: the paper's read-out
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
    # the error after every step; success is the project's read-out (trainer.readout): within
    # the bar at the end, held over the last HOLD_STEPS steps, not dropped
    errors = angle_between(ag[:, 1:, GOAL_QUAT], goals[:, None, GOAL_QUAT])
    err = errors[:, -1]
    # the rotation the episode asked for, from the settled start to the goal
    goal_angle = angle_between(ag[:, 0, GOAL_QUAT], goals[:, GOAL_QUAT])
    dropped = np.array([bool(getattr(env, "cube_dropped", lambda: False)()) for env in envs])
    return {"o": o.astype(np.float32), "ag": ag.astype(np.float32), "g": g.astype(np.float32),
            "u": u.astype(np.float32), "success": held_success(errors, dropped).astype(float),
            "paper_success": success, "angle_error": err, "goal_angle": goal_angle,
            "dropped": dropped}


def worker_spec(spec: RolloutSpec, n_workers: int) -> RolloutSpec:
    """One worker's share of a run's spec: ``n_envs / n_workers`` envs each."""
    return replace(spec, n_envs=spec.n_envs // n_workers)


class EnvWorker:
    """One env worker: its envs (train and test), exploration RNG and a copy of the actor.

    Worker ``index`` of a seed always builds the same envs and RNGs, whichever
    backend hosts it. Between requests its whole state is ``get_rng()`` (the
    weights come with every request): every episode starts with a reset that
    puts qpos/qvel back to the XML's and settles from there, drawing only on the
    env's RNG, so the episodes before it leave no trace and a fresh worker given
    those states collects bit for bit what this one would have
    (``tests/test_train_ray.py``). ``--resume`` relies on that, and so does the
    Ray backend when it replaces a dead actor and re-collects its cycle.
    """

    def __init__(self, spec: RolloutSpec, index: int) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        import torch

        from trainer.hand.env import make_env
        from trainer.her.networks import Actor

        torch.set_num_threads(1)
        self.spec = spec
        kwargs = {} if spec.start is None else {"start": spec.start}
        self.envs = [make_env(spec.task, **kwargs) for _ in range(spec.n_envs)]
        for i, env in enumerate(self.envs):
            env.reset(seed=spec.seed * 10_007 + index * 101 + i)
        self.test_envs = [make_env(spec.task, **kwargs) for _ in range(spec.n_envs)]
        for i, env in enumerate(self.test_envs):
            env.reset(seed=spec.seed * 10_007 + 5_003 + index * 101 + i)
        self.rng = np.random.default_rng([spec.seed, 77, index])
        # its own stream: exploration draws what it draws with or without --perturb
        self.perturb_rng = np.random.default_rng([spec.seed, 41, index])
        self.actor = Actor(spec.hidden, spec.layers)

    def policy(self, weights: dict[str, np.ndarray], stats: dict[str, np.ndarray]) -> Actor:
        """The actor with these weights and normaliser stats, as a batch (o, g) -> u."""
        import torch

        from trainer.her.networks import preprocess

        spec = self.spec
        self.actor.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})

        @torch.no_grad()
        def act(o: np.ndarray, g: np.ndarray) -> np.ndarray:
            x = preprocess(o, g, stats, spec.clip_obs, spec.norm_clip, spec.symmetric)
            return self.actor(torch.from_numpy(x)).numpy().astype(np.float64)

        return act

    def explore(self, u: np.ndarray) -> np.ndarray:
        """Baselines' exploration: Gaussian noise, then a random action with random_eps."""
        spec, rng = self.spec, self.rng
        u = np.clip(u + spec.noise_eps * rng.standard_normal(u.shape), -1.0, 1.0)
        random_u = rng.uniform(-1.0, 1.0, size=u.shape)
        pick = rng.binomial(1, spec.random_eps, size=(u.shape[0], 1))
        return u + pick * (random_u - u)

    def rollout(self, weights: dict[str, np.ndarray],
                stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One exploring episode per train env: a cycle's share of episodes."""
        if self.spec.perturb:
            self.perturb_envs()
        return run_episodes(self.envs, self.policy(weights, stats), self.spec.T, self.explore)

    def test(self, weights: dict[str, np.ndarray], stats: dict[str, np.ndarray],
             n: int) -> dict[str, np.ndarray]:
        """``n`` deterministic episodes on the test envs: success and final angle error."""
        act = self.policy(weights, stats)
        rounds = -(-n // self.spec.n_envs)
        results = [run_episodes(self.test_envs, act, self.spec.T) for _ in range(rounds)]
        return {k: np.concatenate([r[k] for r in results])[:n]
                for k in ("success", "angle_error")}

    def perturb_envs(self) -> None:
        """A drawn perturbation (``trainer.hand.perturbation.draw_training``) and noise seed
        for each train env's next episode, from ``perturb_rng`` alone: the worker's state
        stays its RNGs'."""
        from trainer.hand.perturbation import draw_training

        for env in self.envs:
            spec = draw_training(self.perturb_rng)
            env.set_perturbation(spec, noise_seed=int(self.perturb_rng.integers(2**62)))

    def get_rng(self) -> dict[str, Any]:
        """Every RNG state of the worker (JSON-able): its whole state between requests."""
        state = {"rng": self.rng.bit_generator.state,
                 "envs": [e.np_random.bit_generator.state for e in self.envs],
                 "test_envs": [e.np_random.bit_generator.state for e in self.test_envs]}
        if self.spec.perturb:
            state["perturb"] = self.perturb_rng.bit_generator.state
        return state

    def set_rng(self, state: dict[str, Any]) -> bool:
        """Put the worker back into a state ``get_rng`` returned."""
        self.rng.bit_generator.state = state["rng"]
        if "perturb" in state:
            self.perturb_rng.bit_generator.state = state["perturb"]
        for e, st in zip(self.envs, state["envs"], strict=True):
            e.np_random.bit_generator.state = st
        for e, st in zip(self.test_envs, state["test_envs"], strict=True):
            e.np_random.bit_generator.state = st
        return True

    def handle(self, cmd: str, payload: Any = None) -> Any:
        """Answer one pool command; every backend goes through here."""
        if cmd == "rollout":
            return self.rollout(*payload)
        if cmd == "test":
            return self.test(*payload)
        if cmd == "get_rng":
            return self.get_rng()
        if cmd == "set_rng":
            return self.set_rng(payload)
        raise ValueError(f"unknown worker command {cmd!r}")


def _worker_main(conn: Connection, spec: RolloutSpec, index: int) -> None:
    leave_stop_to_parent()  # the trainer stops on SIGTERM after an epoch it needs us for
    worker = EnvWorker(spec, index)
    while True:
        try:
            cmd, payload = conn.recv()
        except EOFError:  # the trainer is gone without a "close"
            return
        if cmd == "close":
            conn.send(True)
            return
        conn.send(worker.handle(cmd, payload))


REPLY_TIMEOUT_S = 600
"""How long a pool waits for one worker's reply before calling the run stuck."""
POLL_SLICE_S = 5.0
"""The slices ``await_reply`` waits in (s)."""


def await_reply(conn: Connection, timeout_s: float = REPLY_TIMEOUT_S,
                slice_s: float = POLL_SLICE_S) -> bool:
    """Whether ``conn`` has a reply within ``timeout_s`` of this process's own waiting.

    The wait runs in slices, and a slice whose deadline passed while the whole run was
    stopped (SIGSTOP to its group, to lend the cores to an evaluation for a while) costs
    one slice, not the stop's length. One ``poll(600)`` woke after a 35-minute pause with
    its deadline gone, before the continued worker could answer, and ended the run.
    """
    return any(conn.poll(slice_s) for _ in range(max(1, math.ceil(timeout_s / slice_s))))


class Pool:
    """A fixed set of env workers, each answering its requests in order: what the trainer drives.

    ``send`` queues one request per worker, ``gather`` returns the oldest
    unanswered reply of each, in worker order; a backend implements those two
    and ``close``.
    """

    n_workers: int

    def send(self, cmd: str, payloads: list[Any]) -> None:
        raise NotImplementedError

    def gather(self) -> list[Any]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def broadcast(self, cmd: str, payload: Any = None) -> None:
        self.send(cmd, [payload] * self.n_workers)

    def gather_episodes(self) -> dict[str, np.ndarray]:
        parts = self.gather()
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


class WorkerPool(Pool):
    """Env worker processes (spawned, one pipe each): the default, local backend.

    They ignore SIGINT and SIGTERM (``trainer.stopping``): a session's end signals the
    whole group, and a worker that died of it took the trainer's last epoch and its save
    with it. ``close`` ends them, with SIGKILL for one that does not answer.
    """

    def __init__(self, spec: RolloutSpec, n_workers: int) -> None:
        ctx = mp.get_context("spawn")
        self.conns: list[Connection] = []
        self.procs: list[Any] = []
        self.n_workers = n_workers
        per = worker_spec(spec, n_workers)
        try:
            with stop_signals_blocked():
                for i in range(n_workers):
                    parent, child = ctx.Pipe()
                    p = ctx.Process(target=_worker_main, args=(child, per, i), daemon=True)
                    p.start()
                    self.conns.append(parent)
                    self.procs.append(p)
        except BaseException:
            self.close()  # a daemon that ignores SIGTERM would hang the interpreter's exit
            raise

    def send(self, cmd: str, payloads: list[Any]) -> None:
        for conn, payload in zip(self.conns, payloads, strict=True):
            conn.send((cmd, payload))

    def gather(self) -> list[Any]:
        out = []
        for conn, proc in zip(self.conns, self.procs, strict=True):
            if not await_reply(conn):
                raise RuntimeError(
                    f"env worker {proc.pid} did not answer within {REPLY_TIMEOUT_S} s")
            out.append(conn.recv())
        return out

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
                p.kill()  # it ignores SIGTERM
                p.join()
