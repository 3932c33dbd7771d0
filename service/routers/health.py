"""Liveness and readiness, the two endpoints reachable without the API key."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import ServiceDep
from service.errors import ApiError, responses
from service.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
async def healthz() -> Health:
    """Answers from the event loop alone, so it stays fast while the pool is saturated."""
    return Health()


@router.get("/readyz", response_model=Ready, responses=responses(503),
            summary="Ready: at least one model loaded and the pool running")
async def readyz(state: ServiceDep) -> Ready:
    """Ready means: start-up finished and at least one model passed its checks."""
    if not state.registry.models:
        refused = len(state.registry.refused)
        # No path here: this answers without auth, and the start-up log names the directory.
        raise ApiError(503, "no_models",
                       f"no model loaded ({refused} refused); the server log says where "
                       "it looked and why",
                       headers={"Retry-After": str(state.settings.retry_after_s)})
    return Ready(models=len(state.registry.models), pool_threads=state.pool.threads)
