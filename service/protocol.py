"""uvicorn's h11 protocol with a deadline for the request head, for ``python -m service``.

uvicorn starts its keep-alive timer only after a response, so a connection
that never sends a request (or never finishes its headers) is held for ever,
and its ``limit_concurrency`` counts such connections: a few hundred silent
sockets made every request a 503. Here:

- a connection must send a complete request head within ``HEADER_TIMEOUT_S``
  of being opened, or of the first byte of its next request on a kept-alive
  connection (idle between requests, ``TIMEOUT_KEEP_ALIVE`` applies); else it is
  closed. The head's size is bounded by h11 (16 KiB);
- uvicorn's own connection count is off: the app counts requests in flight
  (``LIMIT_CONCURRENCY``, ``service.middleware.RequestGuard``) and answers 503 with
  ``Retry-After``, so idle connections never refuse anyone.

The settings come from the environment (``get_settings()``), as every worker
process reads them. ``uvicorn service.app:app`` run by hand uses uvicorn's own
protocol: the app says so at start-up (``service.app``).
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.config import get_settings


class ServiceH11Protocol(H11Protocol):
    """``H11Protocol`` plus ``HEADER_TIMEOUT_S``, without uvicorn's connection limit."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.limit_concurrency = None  # the app's RequestGuard counts requests instead
        self.header_timeout_s = get_settings().header_timeout_s
        self._head_timer: asyncio.TimerHandle | None = None

    def _awaiting_head(self) -> bool:
        return self.conn.their_state is h11.IDLE and self.conn.our_state is h11.IDLE

    def _arm(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timeout)

    def _disarm(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self._awaiting_head() and not self.transport.is_closing():
            self._arm()  # part of a head: the clock runs from its first byte, never reset
        else:
            self._disarm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self._awaiting_head() and not self.transport.is_closing():
            self.transport.close()
