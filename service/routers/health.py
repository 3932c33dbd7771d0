"""Liveness and readiness, the two endpoints reachable without the API key."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.errors import ApiError, responses
from service.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
async def healthz() -> Health:
    """Answers from the event loop alone, so it stays fast while the pool is saturated."""
    return Health()


@router.get("/readyz", response_model=Ready, responses=responses(503),
            summary="Ready: at least one model loaded and the pool running")
async def readyz(request: Request) -> Ready:
    """Ready means: start-up finished and at least one model passed its checks."""
    state = getattr(request.app.state, "service", None)
    if state is None:
        raise ApiError(503, "not_ready", "the service is still starting",
                       headers={"Retry-After": "1"})
    if not state.registry.models:
        refused = len(state.registry.refused)
        raise ApiError(503, "no_models",
                       f"no model loaded from {state.settings.models_dir} "
                       f"({refused} refused; see the server log)",
                       headers={"Retry-After": str(state.settings.retry_after_s)})
    return Ready(models=len(state.registry.models), pool_threads=state.pool.threads)
