"""Training's Ray backend: the env workers as Ray actors, the learner in this process.

Each actor hosts an ``EnvWorker`` (``trainer.her.rollout``), the same one the local
process pool runs, so a seed and worker count give the same run on either
backend. Weights and normaliser stats go into the object store once per
broadcast (every actor reads the one copy); episodes come back as numpy arrays.

Faults: every reply carries the worker's RNG states after that request, which
is its whole state between requests (``EnvWorker``). The pool keeps, per actor,
the state after its last *answered* request and the requests not answered yet.
When an actor dies (killed, its process or node lost, its reply lost), a new
actor is built, put back into that state, and sent the unanswered requests
again, in order; it collects exactly the episodes the dead one would have, and
only answered requests ever reach the learner, so no episode is lost and none
is counted twice. The resumable state is the same as with the local pool.

Ray is optional (``pip install '.[ray]'``); this module is imported only for
``--backend ray``. ``trainer`` reaches the workers as a ``py_modules`` entry
(``trainer.backends.init_ray``), as for the evaluation.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from dataclasses import dataclass
from typing import Any

from trainer.backends import RAY_LOCAL_CPUS, connect_ray
from trainer.her.rollout import REPLY_TIMEOUT_S, EnvWorker, Pool, RolloutSpec, worker_spec

log = logging.getLogger("trainer")

MAX_RESTARTS = 3
"""Replacements one request may cost before the run gives up: an actor that dies
every time (out of memory, say) must stop the run, not loop."""


class _RayEnvWorker:
    """The body of a Ray actor: an ``EnvWorker`` whose replies carry its state.

    ``state`` (from an earlier reply) builds a replacement in that state; a
    failure to restore it then fails the actor, never a later request silently.
    """

    def __init__(self, spec: RolloutSpec, index: int,
                 state: dict[str, Any] | None = None) -> None:
        self.worker = EnvWorker(spec, index)
        if state is not None:
            self.worker.set_rng(state)

    def call(self, cmd: str, payload: Any = None) -> tuple[Any, dict[str, Any]]:
        return self.worker.handle(cmd, payload), self.worker.get_rng()

    def pid(self) -> int:
        return os.getpid()


@dataclass
class _Request:
    cmd: str
    payload: Any  # kept (an object ref for broadcasts) to re-send after a restart
    ref: Any = None


class RayWorkerPool(Pool):
    """``n_workers`` Ray actors of one CPU each; a dead actor is replaced, its work re-done.

    ``address`` None starts a local Ray instance (``max(n_workers, 2)`` CPUs) unless
    Ray is already initialised; an address joins that cluster. ``close`` shuts
    down only an instance this pool started.
    """

    def __init__(self, spec: RolloutSpec, n_workers: int, address: str | None = None) -> None:
        self.ray, self.started = connect_ray(address, n_workers,
                                             num_cpus=max(n_workers, RAY_LOCAL_CPUS))
        self.n_workers = n_workers
        self.spec = worker_spec(spec, n_workers)
        self._actor_cls = self.ray.remote(num_cpus=1)(_RayEnvWorker)
        self.actors = [self._actor_cls.remote(self.spec, i) for i in range(n_workers)]
        # per actor: its state after the last answered request (None: as built)
        self.states: list[dict[str, Any] | None] = [None] * n_workers
        self.pending: list[deque[_Request]] = [deque() for _ in range(n_workers)]
        self.restarts = 0

    def send(self, cmd: str, payloads: list[Any]) -> None:
        if len(payloads) != self.n_workers:
            raise ValueError(f"{len(payloads)} payloads for {self.n_workers} workers")
        for i, payload in enumerate(payloads):
            req = _Request(cmd, payload)
            req.ref = self.actors[i].call.remote(cmd, payload)
            self.pending[i].append(req)

    def broadcast(self, cmd: str, payload: Any = None) -> None:
        """One copy of the payload (the weights) in the object store for all actors."""
        self.send(cmd, [None if payload is None else self.ray.put(payload)] * self.n_workers)

    def gather(self) -> list[Any]:
        return [self._answer(i) for i in range(self.n_workers)]

    def pid(self, i: int) -> int:
        """The process id of actor ``i`` (to watch it, or to kill it in a test)."""
        return int(self.ray.get(self.actors[i].pid.remote(), timeout=REPLY_TIMEOUT_S))

    def _answer(self, i: int) -> Any:
        """Actor ``i``'s oldest unanswered reply, replacing the actor while it fails."""
        from ray.exceptions import GetTimeoutError, ObjectLostError, RayActorError

        if not self.pending[i]:
            raise RuntimeError(f"env worker {i}: gather without a request")
        failures = 0
        while True:
            req = self.pending[i][0]
            try:
                reply, state = self.ray.get(req.ref, timeout=REPLY_TIMEOUT_S)
            except GetTimeoutError:
                raise RuntimeError(f"env worker {i} (Ray actor) did not answer "
                                   f"within {REPLY_TIMEOUT_S} s") from None
            except (RayActorError, ObjectLostError) as exc:
                failures += 1
                if failures > MAX_RESTARTS:
                    raise RuntimeError(f"env worker {i} died {failures} times on one "
                                       f"{req.cmd!r} request") from exc
                log.warning("env worker %d lost (%s); restarting it and re-sending its %d "
                            "unanswered request(s)", i, type(exc).__name__, len(self.pending[i]))
                self._replace(i)
                continue
            self.pending[i].popleft()
            self.states[i] = state
            return reply

    def _replace(self, i: int) -> None:
        """A new actor ``i`` in the state after its last answered request, sent the rest again
        (an actor runs one caller's calls in the order they were sent)."""
        self.ray.kill(self.actors[i])  # it may be half alive (its reply lost): make sure
        self.actors[i] = self._actor_cls.remote(self.spec, i, self.states[i])
        self.restarts += 1
        for req in self.pending[i]:
            req.ref = self.actors[i].call.remote(req.cmd, req.payload)

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)
        if self.started:
            self.ray.shutdown()
