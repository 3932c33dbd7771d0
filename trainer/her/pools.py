"""The env workers of a run, by backend: ``make_pool``.

Above both pools: ``trainer.her.ray_pool`` imports ``trainer.her.rollout`` (the
``EnvWorker`` its actors host), so the choice between them cannot live in
``rollout`` without an import cycle.
"""

from __future__ import annotations

from trainer.backends import check_backend
from trainer.her.rollout import Pool, RolloutSpec, WorkerPool


def make_pool(spec: RolloutSpec, n_workers: int, backend: str = "local",
              address: str | None = None) -> Pool:
    """The env workers of a run: local processes (default) or Ray actors (``address``:
    join that cluster; None starts a local Ray instance unless Ray is already up)."""
    check_backend(backend, address)
    if backend == "ray":
        from trainer.her.ray_pool import RayWorkerPool  # Ray is optional: only for this backend

        return RayWorkerPool(spec, n_workers, address)
    return WorkerPool(spec, n_workers)
