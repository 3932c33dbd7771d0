"""The state the handlers share, and the ``Annotated`` dependency aliases for it.

Everything lives on ``app.state`` (built by the lifespan from the app's own
settings), never in module globals, so each ``create_app(settings)`` in a test
is fully independent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.config import Settings, get_settings
from service.errors import ApiError
from service.metrics import Metrics
from service.pool import Gate, WorkPool
from service.registry import Registry
from service.worker import Jobs


@dataclass
class ServiceState:
    """What the lifespan built: episodes and videos run in ``pool``, ``/act`` in ``act_pool``."""

    settings: Settings
    registry: Registry
    jobs: Jobs
    pool: WorkPool
    metrics: Metrics
    act_pool: WorkPool
    videos: Gate


def settings_of(app: Any) -> Settings:
    """The app's settings: the ones given to ``create_app``, else the environment's."""
    return getattr(app.state, "settings", None) or get_settings()


def app_settings(request: Request) -> Settings:
    return settings_of(request.app)


def service_state(request: Request) -> ServiceState:
    state = getattr(request.app.state, "service", None)
    if state is None:
        raise ApiError(503, "not_ready", "the service is still starting; retry shortly",
                       headers={"Retry-After": "1"})
    return state


SettingsDep = Annotated[Settings, Depends(app_settings)]
ServiceDep = Annotated[ServiceState, Depends(service_state)]

bearer = HTTPBearer(auto_error=False, description="API_KEY, when the server sets one.")


def documents_bearer(
    _: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)] = None,
) -> None:
    """Declares the bearer scheme in the OpenAPI schema; ``RequestGuard`` does the check.

    The check itself runs as middleware, before any body is read, and also
    covers /docs and unknown paths; this only tells clients about it.
    """
