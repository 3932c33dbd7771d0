"""``GET /metrics`` in the Prometheus text format (see ``service.metrics`` for the series).

Behind ``API_KEY`` like the API unless ``METRICS_PUBLIC`` is set. Rendering reads
every worker's files when ``WORKERS > 1``: a few milliseconds, on the event loop.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from service.errors import responses
from service.metrics import CONTENT_TYPE

router = APIRouter(tags=["metrics"])


@router.get("/metrics", response_class=PlainTextResponse, responses=responses(401))
async def metrics(request: Request) -> PlainTextResponse:
    return PlainTextResponse(request.app.state.metrics.render(), media_type=CONTENT_TYPE)
