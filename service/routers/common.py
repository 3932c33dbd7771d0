"""Helpers the compute routers share: trainer errors to 422s, and timing."""

from __future__ import annotations

import re

from service.errors import ApiError

_KNOWN = ("target", "rotation", "initial", "sequence", "axes", "policy", "mode", "split_large",
          "steps_per_stage", "budget", "seed", "record", "model", "observation", "desired_goal")
_LEAD = re.compile(r"^(?P<name>[a-z_]+)(?:\[\d+\])?\b")


def field_of(message: str) -> str | None:
    """The request field a trainer ValueError is about (its messages lead with the name)."""
    match = _LEAD.match(message)
    if match and match.group("name") in _KNOWN:
        return match.group("name")
    if "Davenport" in message or "axes" in message:
        return "axes"
    if "sequence" in message:
        return "sequence"
    return None


def invalid(exc: ValueError) -> ApiError:
    """A 422 carrying the trainer's own message (they say what to do)."""
    message = str(exc) or "invalid request"
    return ApiError(422, "invalid_field", message, field_of(message))
