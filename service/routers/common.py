"""What the compute routers share: the trainer's refusals as 422s."""

from __future__ import annotations

from service.errors import ApiError
from trainer.rotation.validation import RequestError


def invalid(exc: ValueError) -> ApiError:
    """A 422 carrying the trainer's own message (they say what to do) and, for a
    ``RequestError``, the request field it names."""
    message = str(exc) or "invalid request"
    field = exc.field if isinstance(exc, RequestError) else None
    return ApiError(422, "invalid_field", message, field)
