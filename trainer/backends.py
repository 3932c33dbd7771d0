"""Where work runs: this machine's processes, or Ray (a local instance or a cluster).

Training's env workers (``trainer.her.rollout``, ``trainer.her.ray_pool``) and the
evaluation's episode runners (``trainer.evaluation.runners``) both choose a backend
here and, for Ray, connect through ``connect_ray``.

Ray is optional (``pip install .[ray]``) and imported only when a Ray backend is used.
``trainer`` itself travels to the Ray workers as a ``py_modules`` entry, so neither a
remote cluster nor a local worker needs it installed or on its path.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from trainer.stopping import stop_signals_blocked

BACKENDS = ("local", "ray")
RAY_LOCAL_CPUS = 2


def init_ray(address: str | None = None, num_cpus: int = RAY_LOCAL_CPUS) -> bool:
    """Join ``address``, or start a local instance of ``num_cpus``; True if one was started.

    The ``trainer`` package travels to the workers as a py_module, so neither a
    remote cluster nor a local worker needs it installed or on its path.

    A local instance's processes (GCS, raylet, and the workers the raylet starts) are
    this job's process group, so a session's end signals them too. They start with the
    stop signals blocked and never see one: the job stops them (``ray.shutdown``) once it
    has finished its work in flight and saved. Unblocked, the raylet died of the signal
    and took the job with it, exit 1 and nothing saved (``tests/test_train_ray.py``).
    """
    import ray

    package = str(Path(__file__).resolve().parent)
    kwargs: dict[str, Any] = {
        "include_dashboard": False, "log_to_driver": False,
        "runtime_env": {"py_modules": [package], "env_vars": {"OMP_NUM_THREADS": "1"}},
    }
    if address is not None:
        ray.init(address=address, **kwargs)
        return False
    with stop_signals_blocked():
        ray.init(num_cpus=num_cpus, **kwargs)
    return True


def check_backend(backend: str, address: str | None = None) -> None:
    """Refuse an unknown backend, or an address without Ray, before any work starts."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, not {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("address is only used with --backend ray")


def connect_ray(address: str | None, workers: int,
                num_cpus: int = RAY_LOCAL_CPUS) -> tuple[Any, bool]:
    """(the ray module, initialised; whether this call started a local instance).

    Unless Ray is already initialised, ``address`` None starts a local instance
    of ``num_cpus`` (no dashboard) and an address joins that cluster. A cluster
    with fewer CPUs than ``workers`` one-CPU actors is refused: the extra actors
    would wait for a CPU forever.
    """
    try:
        import ray
    except ImportError as exc:
        raise ValueError("the ray backend needs Ray: pip install '.[ray]' "
                         "(ray[default]==2.60.0)") from exc
    started = not ray.is_initialized() and init_ray(address, num_cpus)
    cpus = ray.cluster_resources().get("CPU", 0)
    if workers > cpus:
        if started:
            ray.shutdown()
        raise ValueError(f"workers ({workers}) exceed the Ray cluster's {cpus:g} CPUs")
    return ray, started


def default_workers() -> int:
    """One worker per core this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else os.cpu_count() or 1)
