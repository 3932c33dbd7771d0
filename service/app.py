"""The ASGI app: ``create_app(settings)`` builds it; ``app`` is the one uvicorn serves.

Models are loaded and the pool started in the lifespan, not at import, so
importing this module reads no settings and loads no model, and a test's
``create_app(Settings(...))`` owns all its state (``with TestClient(app)`` runs
the lifespan).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import torch
from fastapi import Depends, FastAPI

from service.config import Settings, get_settings
from service.deps import ServiceState, documents_bearer, settings_of
from service.errors import install_error_handlers
from service.metrics import Metrics
from service.middleware import RequestGuard, RequestMetrics
from service.pool import WorkPool
from service.registry import load_models
from service.routers import act, decompose, episode, health, metrics, models
from service.worker import Workers

log = logging.getLogger("service")

JSON_PATHS = ("/decompose", "/act", "/episode", "/episode/video")
API_VERSION = "1.0.0"


def create_app(settings: Settings | None = None) -> FastAPI:
    """A fresh app; ``settings=None`` reads the environment (``get_settings()``) at start-up."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        cfg: Settings = app.state.settings or get_settings()
        app.state.settings = cfg
        torch_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.torch_threads)
        registry = load_models(cfg.models_dir)
        metrics_ = app.state.metrics
        metrics_.models_loaded = len(registry.models)
        metrics_.models_refused = len(registry.refused)
        pool = WorkPool(cfg.pool_threads, cfg.queue_size, cfg.request_deadline_s,
                        cfg.retry_after_s, metrics_)
        app.state.service = ServiceState(cfg, registry, Workers(registry.models), pool, metrics_)
        log.info("serving %d model(s) from %s with %d pool threads (queue %d)",
                 len(registry.models), cfg.models_dir, cfg.pool_threads, cfg.queue_size)
        try:
            yield
        finally:
            app.state.service = None
            pool.shutdown()
            torch.set_num_threads(torch_threads)  # process-wide: give back what we found

    app = FastAPI(
        title="Davenport chained rotations",
        version=API_VERSION,
        summary="Decompose cube rotations into one-axis stages and run them on the Shadow Hand.",
        description="Quaternions are [w, x, y, z]. Errors are "
                    '`{"error": {"code", "message", "field"}}`.',
        lifespan=lifespan,
        generate_unique_id_function=lambda route: route.name,  # operationId = handler name
    )
    app.state.settings = settings
    app.state.service = None
    app.state.metrics = Metrics()
    install_error_handlers(app)
    app.include_router(health.router)
    protected = [Depends(documents_bearer)]
    for module in (models, decompose, act, episode, metrics):
        app.include_router(module.router, dependencies=protected)
    _document_optional_auth(app)
    app.add_middleware(RequestGuard, settings=lambda: settings_of(app), json_paths=JSON_PATHS)
    paths = [getattr(route, "path", "") for route in app.routes]
    app.add_middleware(RequestMetrics, metrics=app.state.metrics, paths=paths)
    return app


def _document_optional_auth(app: FastAPI) -> None:
    """Mark the bearer scheme optional in the schema (``security: [{}, {HTTPBearer: []}]``).

    Whether a key is needed is a deployment setting (API_KEY), not part of the
    API, so the schema must accept requests both with and without one.
    """
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            for path in schema.get("paths", {}).values():
                for operation in path.values():
                    security = operation.get("security")
                    if security and {} not in security:
                        operation["security"] = [{}, *security]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


app = create_app()
