"""The HTTP/1.1 protocol ``fleet serve`` runs: uvicorn's h11 protocol with read deadlines and a
connection cap, so that slow or idle clients cannot hold the server's sockets.

uvicorn times out only an idle keep-alive connection (``timeout_keep_alive``), and only until its
next byte; a client that connects and sends nothing, or sends its headers or body a byte at a
time, holds a socket (a file descriptor) for ever.  :func:`limited_protocol` makes a protocol
class that:

- closes a connection whose request headers are not complete ``header_timeout_s`` after it
  opened or after its previous response (answering 408 with the API's JSON error body);
- closes a connection whose request body is not complete ``body_timeout_s`` after its headers
  (408 unless the app already answered; the app's ``receive`` then sees a disconnect);
- holds at most ``max_connections`` connections at once, so the file descriptors it holds for
  clients stay bounded: one more closes the connection that has waited longest for a request
  (never sent its headers, or idle between requests) with a 503 (``Retry-After: 1``), or, when
  every other connection has a request in progress, the new one.  Idle connections thus cannot
  crowd out a client that sends its request at once.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


def raw_error(status: int, reason: str, detail: str, retry_after_s: int | None = None) -> bytes:
    """A complete HTTP/1.1 response with the API's error body ``{"detail", "reasons": []}`` and
    ``Connection: close``, as bytes to write to a socket outside any request cycle."""
    body = json.dumps({"detail": detail, "reasons": []}).encode()
    head = [
        f"HTTP/1.1 {status} {reason}",
        "content-type: application/json",
        f"content-length: {len(body)}",
        "connection: close",
    ]
    if retry_after_s is not None:
        head.append(f"retry-after: {retry_after_s}")
    return ("\r\n".join(head) + "\r\n\r\n").encode("ascii") + body


class _LimitedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline, a body deadline and a connection cap (the
    class attributes, set by :func:`limited_protocol`)."""

    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    max_connections: int = 256

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._read_timer: asyncio.TimerHandle | None = None
        self._phase: str | None = None  # "headers", "body" or "done" (the app has the request)
        self._phase_since = 0.0  # the event loop's time when the phase began, s

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            idle = self._oldest_idle()
            (idle or self)._refuse()
            if idle is None:
                return
        self._follow()

    def _oldest_idle(self) -> _LimitedH11Protocol | None:
        """The connection that has waited longest for a request (one that never sent its
        headers, or an idle keep-alive one), other than this one; None when every other
        connection has a request in progress."""
        idle = [
            c
            for c in self.connections
            if c is not self and isinstance(c, _LimitedH11Protocol) and c._phase == "headers"
        ]
        return min(idle, key=lambda c: c._phase_since, default=None)

    def _refuse(self) -> None:
        """Answer 503 (Retry-After: 1) and close: the connection cap is reached."""
        self._cancel_read_timer()
        self._phase = "refused"
        if not self.transport.is_closing():
            detail = f"the server holds its limit of {self.max_connections} connections; retry"
            self.transport.write(raw_error(503, "Service Unavailable", detail, retry_after_s=1))
            self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_read_timer()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        super().handle_events()
        self._follow()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._follow()

    def _cancel_read_timer(self) -> None:
        if self._read_timer is not None:
            self._read_timer.cancel()
            self._read_timer = None

    def _follow(self) -> None:
        """Arm the deadline of the phase the client's side of the connection is in, when it
        enters it (waiting for headers, or for the body); none while the app has the request."""
        state = self.conn.their_state
        phase = "headers" if state is h11.IDLE else "body" if state is h11.SEND_BODY else "done"
        if phase == self._phase or self._phase == "refused" or self.transport.is_closing():
            return
        self._phase, self._phase_since = phase, self.loop.time()
        self._cancel_read_timer()
        if phase == "headers":
            self._read_timer = self.loop.call_later(self.header_timeout_s, self._read_timed_out)
        elif phase == "body":
            self._read_timer = self.loop.call_later(self.body_timeout_s, self._read_timed_out)

    def _read_timed_out(self) -> None:
        self._read_timer = None
        if self.transport.is_closing():
            return
        cycle = self.cycle if self._phase == "body" else None
        if cycle is None or not cycle.response_started:
            what, limit = (
                ("body", self.body_timeout_s) if cycle else ("headers", self.header_timeout_s)
            )
            detail = f"request {what} not received within {limit:g} s"
            self.transport.write(raw_error(408, "Request Timeout", detail))
        if cycle is not None:  # the app's receive() returns http.disconnect; its send is dropped
            cycle.disconnected = True
            cycle.message_event.set()
        self.transport.close()


def limited_protocol(
    header_timeout_s: float, body_timeout_s: float, max_connections: int
) -> type[H11Protocol]:
    """An h11 protocol class for ``uvicorn.run(http=...)`` with these limits (module doc).

    header_timeout_s: longest wait for a request's headers, s (from connect or the previous
        response); body_timeout_s: longest wait for a request's body after its headers, s;
    max_connections: most connections open at once (one more is refused with a 503).
    """
    return type(
        "LimitedH11Protocol",
        (_LimitedH11Protocol,),
        {
            "header_timeout_s": float(header_timeout_s),
            "body_timeout_s": float(body_timeout_s),
            "max_connections": int(max_connections),
        },
    )
