"""Pure ASGI middleware: request metrics, then who may ask, load, auth, content type and
body size, and the client's disconnect.

These run before FastAPI reads a body, so an unauthenticated or oversize
request costs no parsing, and every refusal uses the same error body as the
handlers. Pure ASGI (not ``BaseHTTPMiddleware``) so streaming and background
tasks are untouched.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import time
from collections.abc import Callable, Iterable
from typing import Any

import anyio
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.config import Settings, is_loopback
from service.errors import ErrorBody, ErrorDetail
from service.metrics import Metrics, RouteLabels
from service.schemas import max_batch_rows
from service.ui import UI_PATHS

LIVENESS_PATH = "/healthz"
"""Never refused for load (LIMIT_CONCURRENCY): answered from the event loop in microseconds,
and a liveness probe that failed under load would get a busy service restarted."""
PUBLIC_PATHS = frozenset({LIVENESS_PATH, "/readyz"}) | UI_PATHS
"""Reachable without the API key: orchestrators probe these and hold no secret, and the
browser page's static files hold no data (its API calls carry the key; see ``service.ui``)."""
CLIENT_GONE = "service.client_gone"
"""Set in the scope of a request cancelled because its client disconnected (counted 499)."""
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


def _networked(scope: Scope) -> bool:
    """The request came over an IP socket (uvicorn puts the bound address in ``server``);
    an in-process ASGI client (``TestClient``: 'testserver') or a Unix socket did not."""
    server = scope.get("server")
    if not server:
        return False
    try:
        ipaddress.ip_address(str(server[0]))
    except ValueError:
        return False
    return True


def _loopback_peer(scope: Scope) -> bool:
    """The request's client address (uvicorn's, or a trusted proxy's X-Forwarded-For) is
    this machine's."""
    client = scope.get("client")
    return client is not None and is_loopback(str(client[0]))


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
            if scope.get(CLIENT_GONE) and status == 500:
                status = 499  # nginx's "client closed request": nobody was answered
            finish()  # no complete response (an exception, a disconnect): counted as it stands


class RequestGuard:
    """In this order: 403 for a peer from another machine when the service has no key (and
    no ALLOW_NO_AUTH), 400 for a Host header it does not answer to (ALLOWED_HOSTS; DNS
    rebinding), 503 + Retry-After beyond LIMIT_CONCURRENCY requests in flight, 401 without
    the key (when one is set), 415 for non-JSON posts, 413 over the size limit, 408 for a
    body that does not arrive within BODY_TIMEOUT_S.

    Only the JSON routes' bodies are read; a body sent anywhere else is never
    waited for, and a refusal sent before an announced body was read closes
    the connection, so a client that announces a body and stalls holds nothing.
    Once a JSON body is read, the client's disconnect is watched: a client that
    gives up cancels its request (a queued job is dropped, a running one stops at
    its next step, ``service.pool``).

    The peer and Host checks apply to requests that came over an IP socket, so they
    hold whichever way the app was started (``python -m service`` or ``uvicorn
    service.app:app --host ...``); an in-process test client has no peer.
    """

    def __init__(self, app: ASGIApp, settings: Any, json_paths: Iterable[str]) -> None:
        self.app = app
        self._settings = settings  # a callable: the app's settings are fixed only at start-up
        self.json_paths = frozenset(json_paths)
        self.in_flight = 0
        """Requests being handled by this process (the event loop's count; /healthz not)."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        settings: Settings = self._settings()
        path = scope["path"]
        reply = _closing(send) if _announces_body(scope) else send
        if _networked(scope):
            if settings.loopback_only and not _loopback_peer(scope):
                await _send_error(reply, 403, "forbidden",
                                  "this service has no API_KEY and answers this machine only; "
                                  "the operator may set API_KEY (or ALLOW_NO_AUTH=1)")
                return
            host = _header(scope, b"host")
            if host is not None and not settings.host_allowed(host):
                await _send_error(reply, 400, "invalid_host",
                                  "the Host header names no host this service answers to "
                                  "(ALLOWED_HOSTS)")
                return
        counted = path != LIVENESS_PATH
        limit = settings.limit_concurrency
        if counted and limit is not None and self.in_flight >= limit:
            retry = str(settings.retry_after_s)
            await _send_error(reply, 503, "busy",
                              f"the service is busy ({self.in_flight} requests in flight, "
                              f"LIMIT_CONCURRENCY={limit}); retry after {retry} s",
                              {"Retry-After": retry})
            return
        token = max_batch_rows.set(settings.max_batch)  # read by ActRequest's validation
        self.in_flight += counted
        try:
            await self._guard(scope, receive, send, settings, path)
        finally:
            self.in_flight -= counted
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
        del chunks  # one copy of the body from here on
        await _run_watching(self.app, scope, receive, send, body)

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


async def _run_watching(app: ASGIApp, scope: Scope, receive: Receive, send: Send,
                        body: bytes) -> None:
    """``app`` with ``body`` replayed, cancelled if the client disconnects before its answer.

    After a complete body the next ``receive()`` returns only at a disconnect (or once the
    response is complete), so one task waits on it; the app's own ``receive`` gets the body,
    then waits on that task's finding. A cancelled app sends nothing: there is nobody to
    send to.
    """
    disconnected = asyncio.Event()
    answered = False
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        await disconnected.wait()
        return {"type": "http.disconnect"}

    async def tracking(message: Message) -> None:
        nonlocal answered
        if message["type"] == "http.response.body" and not message.get("more_body", False):
            answered = True
        await send(message)

    with anyio.CancelScope() as scope_:
        async def watch() -> None:
            while (await receive())["type"] != "http.disconnect":
                pass
            disconnected.set()
            if not answered:
                scope[CLIENT_GONE] = True
                scope_.cancel()

        watcher = asyncio.create_task(watch())
        try:
            await app(scope, replay, tracking)
        finally:
            watcher.cancel()
