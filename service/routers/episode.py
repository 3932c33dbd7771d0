"""``POST /episode`` and ``POST /episode/video``: a whole chained (or end-to-end) episode.

The body is checked against the settings' caps and the loaded models on the
event loop (cheap), so a bad request never takes a pool slot; only then is
the episode queued. The same body and seed give the same record bit for bit:
the executor resets its env with the seed and nothing else is random.
"""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.responses import Response

from service.body import JsonBodyRoute
from service.deps import ServiceDep, ServiceState, SettingsDep
from service.errors import ApiError, responses
from service.render import RenderUnavailable
from service.routers.common import invalid
from service.schemas import EpisodeBody, EpisodeResponse, axis_vectors
from trainer.chain.request import CHAIN_LENGTH, EpisodeRequest

router = APIRouter(tags=["episode"], route_class=JsonBodyRoute)

DEFAULT_SIZE = 240
DEFAULT_FRAMES = 100


def to_request(body: EpisodeBody, state: ServiceState, record: str | None = None
               ) -> EpisodeRequest:
    """The trainer's request for a body, or a 422 naming the field that breaks a cap."""
    cap = state.settings.max_steps_per_stage
    if body.steps_per_stage > cap:
        raise ApiError(422, "steps_too_large", f"steps_per_stage={body.steps_per_stage} exceeds "
                       f"MAX_STEPS_PER_STAGE={cap}", "steps_per_stage")
    if body.budget is not None and body.budget > CHAIN_LENGTH * cap:
        raise ApiError(422, "steps_too_large", f"budget={body.budget} exceeds {CHAIN_LENGTH} x "
                       f"MAX_STEPS_PER_STAGE={CHAIN_LENGTH * cap}", "budget")

    def quat(rot: Any) -> list[float] | None:
        return None if rot is None else rot.to_quaternion().tolist()

    request = EpisodeRequest(
        target=quat(body.target), rotation=quat(body.rotation), initial=quat(body.initial),
        sequence=body.resolved_sequence,
        axes=axis_vectors(body.axes) if body.axes is not None else None,
        policy=body.policy, mode=body.mode, split_large=body.split_large,
        steps_per_stage=body.steps_per_stage, seed=body.seed,
        record=record or body.record, budget=body.budget, tilted_stages=body.tilted_stages,
        perturbation=None if body.perturbation is None else body.perturbation.model_dump(),
        rules=None if body.rules is None else body.rules.model_dump(exclude_unset=True),
    )
    try:  # the executor's check: among others, a one-axis model is no end-to-end ``policy``
        state.jobs.check(request)
    except ValueError as exc:
        raise _invalid(exc, state) from None
    return request


def _invalid(exc: ValueError, state: ServiceState) -> ApiError:
    """The trainer's 422, plus why an axis it lacks has no primitive when the registry knows."""
    error = invalid(exc)
    if "primitive" in error.message and state.registry.unresolved:
        error.message += "; unresolved: " + "; ".join(
            f"{axis}: {why}" for axis, why in sorted(state.registry.unresolved.items()))
    return error


async def _run(state: ServiceState, fn: Any, *args: Any, **kwargs: Any) -> Any:
    try:
        return await state.pool.run(fn, *args, **kwargs)
    except ValueError as exc:  # a plan the start pose rules out (found after the reset)
        raise _invalid(exc, state) from None


@router.post("/episode", response_model=EpisodeResponse,
             responses=responses(400, 401, 408, 413, 415, 422, 503, 504))
async def episode(body: EpisodeBody, state: ServiceDep) -> EpisodeResponse:
    """Decompose the target, run every stage with its primitive, report how it went."""
    start = time.perf_counter()
    request = to_request(body, state)
    record = await _run(state, state.jobs.episode, request)
    state.metrics.observe_episode(body.policy, body.mode, record)
    record["trajectory"] = record["trajectory"] or None
    return EpisodeResponse(**record, elapsed_s=time.perf_counter() - start)


@router.post(
    "/episode/video",
    response_class=Response,
    responses={200: {"content": {"image/gif": {"schema": {"type": "string",
                                                          "format": "binary"}}},
                     "description": "Looping GIF of the rollout, captioned by stage."},
               **responses(400, 401, 408, 413, 415, 422, 503, 504)},
)
async def episode_video(
    body: EpisodeBody,
    state: ServiceDep,
    settings: SettingsDep,
    size: Annotated[int | None, Query(
        ge=32, le=1024, description=f"Frame side (px), at most VIDEO_MAX_SIZE; default "
                                    f"{DEFAULT_SIZE} or that cap.")] = None,
    max_frames: Annotated[int | None, Query(
        ge=2, le=2000, description=f"Frames at most, at most VIDEO_MAX_FRAMES; default "
                                   f"{DEFAULT_FRAMES} or that cap.")] = None,
) -> Response:
    """The same episode as ``/episode`` for this body, rendered with cube and goal marker."""
    size = min(DEFAULT_SIZE, settings.video_max_size) if size is None else size
    if max_frames is None:
        max_frames = min(DEFAULT_FRAMES, settings.video_max_frames)
    if size > settings.video_max_size:
        raise ApiError(422, "invalid_field", f"size={size} exceeds VIDEO_MAX_SIZE="
                       f"{settings.video_max_size}", "size")
    if max_frames > settings.video_max_frames:
        raise ApiError(422, "invalid_field", f"max_frames={max_frames} exceeds VIDEO_MAX_FRAMES="
                       f"{settings.video_max_frames}", "max_frames")
    request = to_request(body, state, record="full")
    try:
        gif, record = await _run(state, state.jobs.video, request, size, max_frames,
                                 gate=state.videos)
    except RenderUnavailable as exc:
        raise ApiError(503, "rendering_unavailable", str(exc)) from None
    state.metrics.observe_episode(body.policy, body.mode, record)
    headers = {"X-Episode-Success": str(record["success"]).lower(),
               "X-Episode-Angle-Error": repr(record["angle_error"]),
               "X-Episode-Steps": str(record["steps"])}
    return Response(gif, media_type="image/gif", headers=headers)
