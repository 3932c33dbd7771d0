"""Pure ASGI middleware: request metrics, then auth, content type and body size.

These run before FastAPI reads a body, so an unauthenticated or oversize
request costs no parsing, and every refusal uses the same error body as the
handlers. Pure ASGI (not ``BaseHTTPMiddleware``) so streaming and background
tasks are untouched.
"""

from __future__ import annotations

import hmac
import json
import time
from collections.abc import Iterable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.config import Settings
from service.errors import ErrorBody, ErrorDetail
from service.metrics import Metrics

PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})
"""Reachable without the API key: orchestrators probe these and hold no secret."""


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


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return False
    mime = content_type.split(";", 1)[0].strip().lower()
    return mime == "application/json" or (
        mime.startswith("application/") and mime.endswith("+json"))


class RequestMetrics:
    """Counts every response (refusals included) by route template, status and latency."""

    def __init__(self, app: ASGIApp, metrics: Metrics, paths: Iterable[str] = ()) -> None:
        self.app = app
        self.metrics = metrics
        self.paths = frozenset(paths)  # route templates, to label requests refused before routing

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        start = time.perf_counter()

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        self.metrics.add("in_flight_requests", 1)
        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.add("in_flight_requests", -1)
            template = getattr(scope.get("route"), "path", None)
            if template is None:
                template = scope["path"] if scope["path"] in self.paths else "unmatched"
            self.metrics.observe_request(scope["method"], template, status,
                                         time.perf_counter() - start)


class RequestGuard:
    """401 without the key (when one is set), 415 for non-JSON posts, 413 over the size limit."""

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
        if settings.api_key and path not in PUBLIC_PATHS and not self._authorized(scope, settings):
            await _send_error(send, 401, "unauthorized",
                              "missing or wrong API key: send 'Authorization: Bearer <key>'",
                              {"WWW-Authenticate": "Bearer"})
            return
        if scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        if path in self.json_paths and not _is_json(_header(scope, b"content-type")):
            await _send_error(send, 415, "unsupported_media_type",
                              "send the request body as JSON with "
                              "'Content-Type: application/json'")
            return
        limit = settings.max_body_bytes
        declared = _header(scope, b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _send_error(send, 413, "body_too_large",
                              f"request body of {declared} bytes exceeds {limit} (MAX_BODY_BYTES)")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await _send_error(send, 413, "body_too_large",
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
        return hmac.compare_digest(token.strip().encode(), settings.api_key.encode())
