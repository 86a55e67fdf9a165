"""Bounded reads on the API's HTTP doors: a slow or silent client cannot hold a connection.

uvicorn bounds the idle time between two requests of a kept-alive connection
(``timeout_keep_alive``) but not the time a client takes to send a request: a connection that
sends its headers one byte a second stays open for ever (a slow-loris). Two bounds close that:

- **headers**: ``TimedHttpToolsProtocol`` (uvicorn's httptools protocol with one timer) gives
  every request ``header_timeout`` seconds from its first byte (from the connection's opening
  for the first one) to its last header line; then the client gets ``408 Request Timeout`` with
  ``Connection: close`` and the socket is closed. Counted per phase in ``timeouts``.
- **body**: ``BodyLimitMiddleware`` (``server.api.main``) reads every body within
  ``body_timeout`` seconds of its start, or answers 408 the same way.

The deadlines are absolute (not renewed per byte), so trickling bytes does not extend them.
"""

from __future__ import annotations

import json
from collections import Counter

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

#: Defaults, seconds (settings ``api_header_timeout_s`` / ``api_body_timeout_s``).
HEADER_TIMEOUT_S = 10.0
BODY_TIMEOUT_S = 20.0


def timeout_response(what: str, seconds: float) -> bytes:
    """A complete ``408`` HTTP/1.1 response with a JSON ``detail`` and ``Connection: close``."""
    body = json.dumps({"detail": f"request {what} not received within {seconds:g} s"}).encode()
    head = (
        b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
        b"content-length: " + str(len(body)).encode() + b"\r\n\r\n"
    )
    return head + body


def timed_protocol(header_timeout: float, timeouts: Counter) -> type:
    """uvicorn's httptools protocol class with the header deadline; ``timeouts["headers"]`` counts."""

    class TimedHttpToolsProtocol(HttpToolsProtocol):
        _read_timer = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self._read_timer is None and (self.cycle is None or self.cycle.response_complete):
                self._arm()  # the first bytes of the next request of a kept-alive connection
            super().data_received(data)

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def handle_websocket_upgrade(self) -> None:
            self._disarm()
            super().handle_websocket_upgrade()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _arm(self) -> None:
            self._read_timer = self.loop.call_later(header_timeout, self._headers_too_slow)

        def _disarm(self) -> None:
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def _headers_too_slow(self) -> None:
            self._read_timer = None
            if self.transport is None or self.transport.is_closing():
                return
            timeouts["headers"] += 1
            self.transport.write(timeout_response("headers", header_timeout))
            self.transport.close()

    return TimedHttpToolsProtocol
