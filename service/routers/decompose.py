"""``POST /decompose``: pure math, no model needed.

It runs on the event loop: a decomposition (even 'auto', six candidates)
takes well under a millisecond, so queueing it behind episodes in the pool
would only make it fail with 503 when the service is busy.
"""

from __future__ import annotations

import time

from fastapi import APIRouter

from service.body import JsonBodyRoute
from service.errors import responses
from service.routers.common import invalid
from service.schemas import DecomposeRequest, DecomposeResponse, axis_vectors
from trainer.rotation import decompose as dec_lib

router = APIRouter(tags=["decompose"], route_class=JsonBodyRoute)


@router.post("/decompose", response_model=DecomposeResponse,
             responses=responses(400, 401, 408, 413, 415, 422))
async def decompose(body: DecomposeRequest) -> DecomposeResponse:
    """Split target (from initial) into extrinsic one-axis stages, first applied first."""
    start = time.perf_counter()
    target = body.target.to_quaternion()
    initial = body.initial.to_quaternion() if body.initial is not None else None
    sequence = "davenport" if body.axes is not None else body.sequence
    axes = axis_vectors(body.axes) if body.axes is not None else None
    try:
        dec = dec_lib.decompose(target, initial, sequence, axes=axes, split_large=body.split_large)
    except ValueError as exc:
        raise invalid(exc) from None
    return DecomposeResponse(**dec.to_dict(), elapsed_s=time.perf_counter() - start)
