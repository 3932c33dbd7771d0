"""JSON bodies parsed and validated in one step, and off the event loop when large.

FastAPI reads a JSON body with ``json.loads`` on the event loop and validates
the Python objects after: a 1.9 MB body of numbers built ~200,000 floats there
and held the loop for a few hundred milliseconds, and thirty such bodies at once
held it for seconds and left the process gigabytes larger. Here a route's body
model validates the raw bytes itself (pydantic's ``model_validate_json``: no
intermediate tree of Python objects for what the model refuses by shape), and

- a body of at most ``INLINE_BYTES`` is validated on the loop (well under a
  millisecond);
- a larger one on one parser thread of its own, one body at a time, so at most
  ``MAX_BODY_BYTES`` + ``INLINE_BYTES`` of bodies are being parsed at any moment and
  the loop waits at most for one body's parse between its turns.

``JsonBodyRoute`` puts the validated model where FastAPI looks for the parsed
body, so the handlers, their ``body: Model`` signatures and the OpenAPI schema are
unchanged; a body that does not validate is FastAPI's ``RequestValidationError``,
answered by ``service.errors`` (bad JSON included: 400 ``malformed_json``).
"""

from __future__ import annotations

import asyncio
import contextvars
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from fastapi import Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError

INLINE_BYTES = 64 * 1024
"""Bodies up to this size are validated on the event loop; larger ones on the parser thread."""

M = TypeVar("M", bound=BaseModel)


class BodyParser:
    """``await parser.parse(Model, raw)``: the validated model, or ``RequestValidationError``."""

    def __init__(self, inline_bytes: int = INLINE_BYTES) -> None:
        self.inline_bytes = inline_bytes
        self._executor: ThreadPoolExecutor | None = None

    async def parse(self, model: type[M], raw: bytes) -> M:
        try:
            if len(raw) <= self.inline_bytes:
                return model.model_validate_json(raw)
            if self._executor is None:
                self._executor = ThreadPoolExecutor(1, thread_name_prefix="service-parse")
            # The context carries this request's MAX_BATCH (schemas.max_batch_rows).
            context = contextvars.copy_context()
            loop = asyncio.get_running_loop()
            return await loop.run_in_executor(self._executor, context.run,
                                              model.model_validate_json, raw)
        except ValidationError as exc:
            errors = [{**err, "loc": ("body", *err["loc"])}
                      for err in exc.errors(include_url=False, include_input=False)]
            raise RequestValidationError(errors) from None

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None


def body_model(route: APIRoute) -> type[BaseModel] | None:
    """The pydantic model of the route's JSON body, if it has exactly that."""
    field = route.body_field
    annotation = getattr(getattr(field, "field_info", None), "annotation", None)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    return None


class JsonBodyRoute(APIRoute):
    """An ``APIRoute`` whose JSON body is validated by ``app.state.body_parser`` first."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        model = body_model(self)
        if model is None:
            return handler

        async def parse_then_handle(request: Request) -> Response:
            raw = await request.body()
            if raw:
                parser: BodyParser = request.app.state.body_parser
                # What FastAPI's handler reads as the parsed JSON: it then takes the
                # validated instance as is (pydantic does not revalidate instances).
                request._json = await parser.parse(model, raw)
            return await handler(request)

        return parse_then_handle
