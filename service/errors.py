"""One error body for every failure: ``{"error": {"code", "message", "field"}}``.

Clients (and ``service.client``) read the same three keys whatever went
wrong, and no traceback ever leaves the process: unexpected exceptions are
logged here and answered with a bare 500.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("service")


class ErrorDetail(BaseModel):
    code: str = Field(description="Stable machine-readable reason, e.g. 'invalid_field'.")
    message: str = Field(description="What was wrong and, where it helps, what to do.")
    field: str | None = Field(None, description="Dotted path of the offending request field.")


class ErrorBody(BaseModel):
    error: ErrorDetail


class ApiError(Exception):
    """Raised by handlers and the pool; turned into an ``ErrorBody`` response."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = headers


def error_response(status: int, code: str, message: str, field: str | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    body = ErrorBody(error=ErrorDetail(code=code, message=message, field=field))
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


def _field_path(loc: tuple[Any, ...] | list[Any]) -> str | None:
    """('body', 'target', 'quaternion', 2) -> 'target.quaternion[2]'; union tags dropped."""
    parts: list[str] = []
    for item in loc:
        if item in ("body", "query", "path", "header"):
            continue
        if isinstance(item, int):
            if parts:
                parts[-1] += f"[{item}]"
            continue
        if _is_tag(item):
            continue  # pydantic's tags for union members ('list[float]', 'Euler'): no field
        parts.append(str(item))
    return ".".join(parts) or None


def _is_tag(item: Any) -> bool:
    """A union member's tag in a location ('list[float]', 'none', 'function-after[...]',
    'Euler'), not a field name."""
    text = str(item)
    return not isinstance(item, int) and (
        "[" in text or text.startswith("function-") or text[:1].isupper() or text == "none")


def _problem(err: dict[str, Any]) -> tuple[Any, ...]:
    """Where a problem is: the location up to its first union tag, so the errors of every
    member of one failed union (``T | None`` says 'Input should be None' too) are one."""
    loc = tuple(err.get("loc", ()))
    for i, item in enumerate(loc):
        if _is_tag(item):
            return loc[:i]
    return loc


def _first_and_count(errors: list[dict[str, Any]]) -> tuple[dict[str, Any], int]:
    """The error to report (a union member's 'should be None' only if nothing else) and how
    many distinct problems there are."""
    problems = {_problem(e) for e in errors}
    telling = [e for e in errors if e.get("type") != "none_required"]
    return (telling or errors)[0], len(problems)


def _validation_message(err: dict[str, Any]) -> tuple[int, str, str]:
    kind = err.get("type", "")
    if kind == "json_invalid":
        detail = err.get("ctx", {}).get("error", "JSON decode error")
        return 400, "malformed_json", f"request body is not valid JSON: {detail}"
    msg = str(err.get("msg", "invalid value"))
    msg = msg.removeprefix("Value error, ")
    if kind == "missing":
        return 422, "missing_field", "field required"
    if kind == "extra_forbidden":
        return 422, "unknown_field", "unknown field (not part of the request schema)"
    if kind == "batch_too_large":
        return 422, "batch_too_large", msg
    if kind == "too_many_unknown_fields":
        return 422, "unknown_field", msg
    return 422, "invalid_field", msg


async def _on_validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
    errors = list(exc.errors())
    if not errors:
        return error_response(422, "invalid_request", "invalid request")
    first, problems = _first_and_count(errors)
    status, code, msg = _validation_message(first)
    field = None if code == "malformed_json" else _field_path(first.get("loc", ()))
    if problems > 1:
        msg += f" (and {problems - 1} more problem{'s' if problems > 2 else ''})"
    if field and code != "malformed_json":
        msg = f"{field}: {msg}"
    return error_response(status, code, msg, field)


async def _on_api_error(_: Request, exc: ApiError) -> JSONResponse:
    return error_response(exc.status, exc.code, exc.message, exc.field, exc.headers)


BODY_PARSE_FAILED = "There was an error parsing the body"
"""FastAPI's 400 for a body it could not read as JSON (not a ``json.JSONDecodeError``)."""


async def _on_http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
    codes = {404: "not_found", 405: "method_not_allowed", 401: "unauthorized"}
    code = codes.get(exc.status_code, "http_error")
    if exc.status_code == 400 and exc.detail == BODY_PARSE_FAILED:
        return error_response(400, "malformed_json", "request body is not valid JSON")
    message = exc.detail if isinstance(exc.detail, str) else "request refused"
    return error_response(exc.status_code, code, message, None, getattr(exc, "headers", None))


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal_error", "internal server error; the log has details")


E = TypeVar("E", bound=Exception)
Handler = Callable[[Request, Exception], Awaitable[JSONResponse]]


def _for(kind: type[E], handle: Callable[[Request, E], Awaitable[JSONResponse]]) -> Handler:
    """``handle`` as Starlette types a handler (any exception): it only ever gets ``kind``."""
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        if not isinstance(exc, kind):
            raise exc
        return await handle(request, exc)

    return handler


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError,
                              _for(RequestValidationError, _on_validation_error))
    app.add_exception_handler(ApiError, _for(ApiError, _on_api_error))
    app.add_exception_handler(StarletteHTTPException,
                              _for(StarletteHTTPException, _on_http_error))
    app.add_exception_handler(Exception, _on_unexpected)


def responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries: these statuses carry an ``ErrorBody``."""
    text = {
        400: "Malformed JSON.",
        401: "Missing or wrong API key (when API_KEY is set).",
        408: "The request body did not arrive within BODY_TIMEOUT_S.",
        413: "Request body over MAX_BODY_BYTES.",
        415: "Content type is not application/json.",
        422: "A field is invalid; `field` names it.",
        503: "Queue full or not ready; retry after `Retry-After` seconds.",
        504: "The job ran past REQUEST_DEADLINE_S.",
    }
    return {s: {"model": ErrorBody, "description": text.get(s, "Error.")} for s in statuses}
