"""Pure ASGI middleware: request metrics, then auth, content type and body size.

These run before FastAPI reads a body, so an unauthenticated or oversize
request costs no parsing, and every refusal uses the same error body as the
handlers. Pure ASGI (not ``BaseHTTPMiddleware``) so streaming and background
tasks are untouched.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import time
from collections.abc import Callable, Iterable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.config import Settings
from service.errors import ErrorBody, ErrorDetail
from service.metrics import Metrics, RouteLabels
from service.schemas import max_batch_rows
from service.ui import UI_PATHS

PUBLIC_PATHS = frozenset({"/healthz", "/readyz"}) | UI_PATHS
"""Reachable without the API key: orchestrators probe these and hold no secret, and the
browser page's static files hold no data (its API calls carry the key; see ``service.ui``)."""
METRICS_PATH = "/metrics"
"""Behind the key like the API, unless METRICS_PUBLIC says the scraper cannot send one."""


async def _send_error(send: Send, status: int, code: str, message: str,
                      headers: dict[str, str] | None = None) -> None:
    body = ErrorBody(error=ErrorDetail(code=code, message=message)).model_dump()
    payload = json.dumps(body).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": payload})


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


def _announces_body(scope: Scope) -> bool:
    """The request says a body follows (a non-zero Content-Length, or chunked)."""
    length = _header(scope, b"content-length")
    if length is not None:
        return length.strip() not in ("", "0")
    return _header(scope, b"transfer-encoding") is not None


def _closing(send: Send) -> Send:
    """``send`` with ``Connection: close`` added to the response (uvicorn then closes)."""

    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"connection"]
            message = {**message, "headers": [*headers, (b"connection", b"close")]}
        await send(message)

    return wrapped


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return False
    mime = content_type.split(";", 1)[0].strip().lower()
    return mime == "application/json" or (
        mime.startswith("application/") and mime.endswith("+json"))


class RequestMetrics:
    """Counts every response (refusals included) by method, route template, status and latency.

    Labels come from fixed sets: ``Metrics`` maps methods outside ``HTTP_METHODS`` to
    ``other``, and a path is labelled by its route template (``scope["route"]`` once
    routed; else matched against ``templates()``, read at the first request) or
    ``unmatched``, so no request adds a series. The count is taken just before the
    response's last body message goes out: a client holding its answer finds it counted
    in its next scrape, whichever worker serves that.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics,
                 templates: Callable[[], Iterable[str]] = tuple) -> None:
        self.app = app
        self.metrics = metrics
        self._templates = templates
        self._labels: RouteLabels | None = None

    def route(self, scope: Scope) -> str:
        template = getattr(scope.get("route"), "path", None)
        if isinstance(template, str):  # set by the router: a template, never a raw path
            return template
        if self._labels is None:
            self._labels = RouteLabels(self._templates())
        return self._labels(scope["path"])

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        start = time.perf_counter()
        done = False

        def finish() -> None:
            nonlocal done
            if not done:
                done = True
                self.metrics.in_flight.dec()
                self.metrics.observe_request(scope["method"], self.route(scope), status,
                                             time.perf_counter() - start)

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            elif message["type"] == "http.response.body" and not message.get("more_body"):
                finish()
            await send(message)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            finish()  # no complete response (an exception, a disconnect): counted as it stands


class RequestGuard:
    """401 without the key (when one is set), 415 for non-JSON posts, 413 over the size limit,
    408 for a body that does not arrive within BODY_TIMEOUT_S.

    Only the JSON routes' bodies are read; a body sent anywhere else is never
    waited for, and a refusal sent before an announced body was read closes
    the connection, so a client that announces a body and stalls holds nothing.
    """

    def __init__(self, app: ASGIApp, settings: Any, json_paths: Iterable[str]) -> None:
        self.app = app
        self._settings = settings  # a callable: the app's settings are fixed only at start-up
        self.json_paths = frozenset(json_paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        settings: Settings = self._settings()
        path = scope["path"]
        token = max_batch_rows.set(settings.max_batch)  # read by ActRequest's validation
        try:
            await self._guard(scope, receive, send, settings, path)
        finally:
            max_batch_rows.reset(token)

    async def _guard(self, scope: Scope, receive: Receive, send: Send, settings: Settings,
                     path: str) -> None:
        # Any refusal sent before an announced body is read closes the connection: the
        # server would otherwise keep it (and what arrives of the body) until the client
        # finished sending, which a stalled client never does.
        reply = _closing(send) if _announces_body(scope) else send
        public = path in PUBLIC_PATHS or (path == METRICS_PATH and settings.metrics_public)
        if settings.api_key and not public and not self._authorized(scope, settings):
            await _send_error(reply, 401, "unauthorized",
                              "missing or wrong API key: send 'Authorization: Bearer <key>'",
                              {"WWW-Authenticate": "Bearer"})
            return
        if scope["method"] != "POST" or path not in self.json_paths:
            # No route here reads a body (404/405 or a GET): never wait for one.
            await self.app(scope, receive, reply)
            return
        if not _is_json(_header(scope, b"content-type")):
            await _send_error(reply, 415, "unsupported_media_type",
                              "send the request body as JSON with "
                              "'Content-Type: application/json'")
            return
        limit = settings.max_body_bytes
        declared = _header(scope, b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _send_error(reply, 413, "body_too_large",
                              f"request body of {declared} bytes exceeds {limit} (MAX_BODY_BYTES)")
            return
        chunks: list[bytes] = []
        size = 0
        deadline = time.monotonic() + settings.body_timeout_s
        while True:
            try:
                async with asyncio.timeout(max(0.0, deadline - time.monotonic())):
                    message = await receive()
            except TimeoutError:
                await _send_error(reply, 408, "request_timeout",
                                  f"the request body did not arrive within "
                                  f"{settings.body_timeout_s:g} s (BODY_TIMEOUT_S)")
                return
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await _send_error(reply, 413, "body_too_large",
                                  f"request body exceeds {limit} bytes (MAX_BODY_BYTES)")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    def _authorized(scope: Scope, settings: Settings) -> bool:
        header = _header(scope, b"authorization") or ""
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not settings.api_key:
            return False
        # Bytes on both sides, as they came off the wire (latin-1 is the identity on bytes);
        # Settings refuses a key that is not printable ASCII, which no header could carry.
        return hmac.compare_digest(token.strip().encode("latin-1"),
                                   settings.api_key.encode("latin-1"))
