"""``POST /act``: one model's deterministic action(s) for observation(s) and goal(s)."""

from __future__ import annotations

import time

from fastapi import APIRouter

from service.body import JsonBodyRoute
from service.deps import ServiceDep
from service.errors import ApiError, responses
from service.schemas import ActRequest, ActResponse

router = APIRouter(tags=["act"], route_class=JsonBodyRoute)


@router.post("/act", response_model=ActResponse,
             responses=responses(400, 401, 408, 413, 415, 422, 503, 504))
async def act(body: ActRequest, state: ServiceDep) -> ActResponse:
    """A single row gives a single action; a batch of B rows gives B actions."""
    start = time.perf_counter()
    policy = state.registry.models.get(body.model)
    if policy is None:
        known = ", ".join(sorted(state.registry.models)) or "none loaded"
        raise ApiError(422, "unknown_model", f"model {body.model!r} is not loaded; known: {known}",
                       "model")
    batched = isinstance(body.observation[0], list)
    if batched != isinstance(body.desired_goal[0], list):
        raise ApiError(422, "invalid_field", "observation and desired_goal must both be one "
                       "row or both be batches of rows", "desired_goal")
    if batched:
        rows = len(body.observation)
        if len(body.desired_goal) != rows:
            raise ApiError(422, "invalid_field", f"desired_goal has {len(body.desired_goal)} "
                           f"rows but observation has {rows}", "desired_goal")
        if rows > state.settings.max_batch:  # the validation refused it already (guard's limit)
            raise ApiError(422, "batch_too_large", f"batch of {rows} rows exceeds "
                           f"MAX_BATCH={state.settings.max_batch}", "observation")
    # Its own pool: a millisecond of inference never queues behind a video or an episode.
    action = await state.act_pool.run(state.jobs.act, body.model, body.observation,
                                      body.desired_goal)
    return ActResponse(model=body.model, sha256=policy.sha256, action=action,
                       elapsed_s=time.perf_counter() - start)
