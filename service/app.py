"""The ASGI app: ``create_app(settings)`` builds it; ``app`` is the one uvicorn serves.

Models are loaded and the pool started in the lifespan, not at import, so
importing this module reads no settings and loads no model, and a test's
``create_app(Settings(...))`` owns all its state (``with TestClient(app)`` runs
the lifespan).
"""

from __future__ import annotations

import logging
import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import torch
from fastapi import Depends, FastAPI, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.body import BodyParser
from service.config import LAUNCHER_ENV, Settings, get_settings, is_loopback
from service.deps import ServiceState, documents_bearer, settings_of
from service.errors import install_error_handlers
from service.metrics import Metrics, route_templates
from service.middleware import RequestGuard, RequestMetrics
from service.pool import Gate, WorkPool
from service.registry import load_models
from service.routers import act, decompose, episode, health, metrics, models
from service.ui import router as ui_router
from service.worker import Jobs

log = logging.getLogger("service")

JSON_PATHS = ("/decompose", "/act", "/episode", "/episode/video")
API_VERSION = "1.0.0"
DOCS_CSP = ("default-src 'none'; script-src 'unsafe-inline' https://cdn.jsdelivr.net; "
            "style-src https://cdn.jsdelivr.net; img-src data: https://fastapi.tiangolo.com "
            "https://cdn.redoc.ly; font-src https://fonts.gstatic.com; connect-src 'self'; "
            "worker-src blob:")
"""With DOCS=1: what the Swagger UI and ReDoc pages may load (their CDN), nothing else."""


def _warn_if_not_launched_by_main(cfg: Settings) -> None:
    """``uvicorn service.app:app`` by hand: say which settings uvicorn, not the app, owns."""
    if os.environ.get(LAUNCHER_ENV) == "python -m service":
        return
    log.warning(
        "not started by `python -m service`: TIMEOUT_KEEP_ALIVE=%d, GRACEFUL_SHUTDOWN_S=%d and "
        "HEADER_TIMEOUT_S=%g are not applied (uvicorn's own --timeout-keep-alive and "
        "--timeout-graceful-shutdown are; it has no deadline for a request's headers, so "
        "idle connections stay open), nor WORKERS, and replies carry uvicorn's server "
        "header (--no-server-header); LIMIT_CONCURRENCY, the body limits, and the peer and "
        "Host checks are the app's and apply", cfg.timeout_keep_alive,
        cfg.graceful_shutdown_s, cfg.header_timeout_s)


def create_app(settings: Settings | None = None) -> FastAPI:
    """A fresh app; ``settings=None`` reads the environment (``get_settings()``) at start-up."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        cfg: Settings = app.state.settings or get_settings()
        app.state.settings = cfg
        torch_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.torch_threads)
        registry = load_models(cfg.models_dir, cfg.primitives)
        metrics_ = app.state.metrics
        metrics_.set_models(registry.models, registry.refused)
        pool = WorkPool(cfg.pool_threads, cfg.queue_size, cfg.request_deadline_s,
                        cfg.retry_after_s, metrics_)
        act_pool = WorkPool(cfg.act_threads, cfg.queue_size, cfg.request_deadline_s,
                            cfg.retry_after_s, metrics_)
        videos = Gate(cfg.video_concurrency, "videos", cfg.retry_after_s, metrics_)
        jobs = Jobs(registry.models, registry.primitives)
        app.state.service = ServiceState(cfg, registry, jobs, pool, metrics_, act_pool, videos)
        log.info("serving %d model(s) from %s with %d pool threads (queue %d), %d for /act, "
                 "%d video(s) at once", len(registry.models), cfg.models_dir, cfg.pool_threads,
                 cfg.queue_size, cfg.act_threads, cfg.video_concurrency)
        if cfg.allow_no_auth and cfg.api_key is None and not is_loopback(cfg.host):
            log.warning("serving on %s without API_KEY (ALLOW_NO_AUTH=1): anyone who can reach "
                        "it can use it", cfg.host)
        elif cfg.loopback_only:
            log.info("no API_KEY: answering this machine's clients only (loopback peers, %s)",
                     "Host " + ",".join(cfg.allowed_hosts) if cfg.allowed_hosts
                     else "loopback Host names")
        if from_environment:
            _warn_if_not_launched_by_main(cfg)
        try:
            yield
        finally:
            app.state.service = None
            pool.shutdown()
            act_pool.shutdown()
            app.state.body_parser.shutdown()
            metrics_.close()  # WORKERS > 1: this worker's gauges stop counting
            torch.set_num_threads(torch_threads)  # process-wide: give back what we found

    from_environment = settings is None
    app = _App(
        title="Davenport chained rotations",
        version=API_VERSION,
        summary="Decompose cube rotations into one-axis stages and run them on the Shadow Hand.",
        description="Quaternions are [w, x, y, z]. Errors are "
                    '`{"error": {"code", "message", "field"}}`.',
        lifespan=lifespan,
        generate_unique_id_function=lambda route: route.name,  # operationId = handler name
        docs_url=None, redoc_url=None,  # served by _add_docs, only with DOCS=1
    )
    app.state.settings = settings
    app.state.service = None
    app.state.metrics = Metrics()
    app.state.body_parser = BodyParser()
    install_error_handlers(app)
    _add_docs(app)
    app.include_router(health.router)
    app.include_router(ui_router)  # the browser page (service/ui): not in the schema
    protected = [Depends(documents_bearer)]
    for module in (models, decompose, act, episode, metrics):
        app.include_router(module.router, dependencies=protected)
    app.add_middleware(RequestGuard, settings=lambda: settings_of(app), json_paths=JSON_PATHS)
    # Read at the first request, so every route included by then has its template.
    app.add_middleware(RequestMetrics, metrics=app.state.metrics,
                       templates=lambda: route_templates(app.routes))
    return app


def _add_docs(app: FastAPI) -> None:
    """/docs and /redoc, 404 unless DOCS=1: their pages load scripts from a CDN into the
    service's origin, so they are off by default and, when on, sent with a CSP that allows
    that CDN and nothing else."""

    def page(request: Request, html: HTMLResponse) -> HTMLResponse:
        if not settings_of(request.app).docs:
            raise StarletteHTTPException(404, "Not Found")
        html.headers["Content-Security-Policy"] = DOCS_CSP
        return html

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        return page(request, get_swagger_ui_html(
            openapi_url="/openapi.json", title=f"{app.title} - Swagger UI",
            oauth2_redirect_url="/docs/oauth2-redirect"))

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    async def swagger_ui_redirect(request: Request) -> HTMLResponse:
        return page(request, get_swagger_ui_oauth2_redirect_html())

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        return page(request, get_redoc_html(openapi_url="/openapi.json",
                                            title=f"{app.title} - ReDoc"))


class _App(FastAPI):
    """FastAPI, with the bearer scheme marked optional in the schema
    (``security: [{}, {HTTPBearer: []}]``).

    Whether a key is needed is a deployment setting (API_KEY), not part of the
    API, so the schema must accept requests both with and without one.
    """

    def openapi(self) -> dict[str, Any]:
        if self.openapi_schema is None:
            schema = super().openapi()
            for path in schema.get("paths", {}).values():
                for operation in path.values():
                    security = operation.get("security")
                    if security and {} not in security:
                        operation["security"] = [{}, *security]
            self.openapi_schema = schema
        return self.openapi_schema


app = create_app()
