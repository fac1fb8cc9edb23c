"""The web viewer: its files at ``/`` and ``/static/...``, and live telemetry (server-sent events).

``GET /missions/{id}/live`` streams ``text/event-stream`` events, one per message of the
mission's telemetry source (event name = the message's ``kind``):

- ``telemetry``: ``{"kind", "agent", "t_unix_s", "mission", "state", "pos", "sp_pos", "err_m",
  "cmd_N"}`` (one agent's reported and planned position, m, at one tick);
- ``violation``: the checker's violation (:meth:`firmware_sim.wire.Violation.to_dict` plus
  ``kind``);
- ``alive``: ``{"kind", "agent", "alive": bool, "t_unix_s"}`` (the agent's liveliness token
  appeared or vanished);
- ``hello`` once at the start: ``{"kind", "mission", "source"}``.

A *telemetry source* is anything with ``subscribe(mission_id) -> subscription``, where the
subscription has ``get(timeout_s) -> dict | None`` and ``close()`` (:class:`TelemetrySource`).
The app's source is ``app.state.telemetry_source`` when set; otherwise, when the app's publisher
holds an open Zenoh session (``publisher.distributor.session``, as ``fleet serve`` sets it up),
a :class:`ZenohTelemetrySource` on that session and fleet is created on first use.  Without
either, the live endpoint answers 503.

The routes are left out of the OpenAPI document: they serve a browser, not API clients.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any, Protocol

from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse

from service.api.deps import ReadAuth, StoreDep

log = logging.getLogger("continuum_fleet.viewer")

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
"""The viewer's files (``service/static``)."""

_MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".json": "application/json",
}

SUBSCRIBER_QUEUE = 10_000
"""Messages buffered per live client; the oldest are dropped beyond (a slow browser)."""
KEEPALIVE_S = 10.0
"""Seconds between keep-alive comments on an idle live stream."""
POLL_S = 0.25
"""How long one wait for the next message lasts, s (bounds the reaction to a disconnect)."""
MAX_BATCH = 500
"""Most messages sent in one write of the live stream."""


class TelemetrySubscription(Protocol):
    """One live client's view of a mission's telemetry."""

    def get(self, timeout_s: float) -> dict[str, Any] | None:
        """The next message, waiting at most timeout_s seconds; None when none came."""
        ...

    def close(self) -> None:
        """Stop receiving (idempotent)."""
        ...


class TelemetrySource(Protocol):
    """Where the live view's messages come from."""

    def subscribe(self, mission_id: str) -> TelemetrySubscription:
        """A new subscription to the mission's messages."""
        ...


class _QueueSubscription:
    def __init__(self, hub: TelemetryHub, mission_id: str) -> None:
        self.hub = hub
        self.mission_id = mission_id
        self.queue: queue.Queue[dict[str, Any]] = queue.Queue(SUBSCRIBER_QUEUE)
        self.dropped = 0
        """Messages dropped because the client was too slow."""

    def offer(self, message: dict[str, Any]) -> None:
        while True:
            try:
                self.queue.put_nowait(message)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self.queue.get_nowait()
                    self.dropped += 1

    def get(self, timeout_s: float) -> dict[str, Any] | None:
        try:
            return self.queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None

    def close(self) -> None:
        self.hub._remove(self)


class TelemetryHub:
    """An in-process telemetry source: :meth:`publish` fans each message out to the
    subscriptions of its mission (``message["mission"]`` or ``["mission_id"]``); a message
    without a mission (liveliness) goes to every subscription.  Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[_QueueSubscription] = []

    def subscribe(self, mission_id: str) -> _QueueSubscription:
        """A new subscription to mission_id's messages."""
        sub = _QueueSubscription(self, mission_id)
        with self._lock:
            self._subs.append(sub)
        return sub

    def _remove(self, sub: _QueueSubscription) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._subs.remove(sub)

    @property
    def subscribers(self) -> int:
        """How many subscriptions are open."""
        with self._lock:
            return len(self._subs)

    def publish(self, message: dict[str, Any]) -> None:
        """Deliver one message (a JSON-able dict with a ``kind``)."""
        mission = message.get("mission", message.get("mission_id"))
        with self._lock:
            subs = list(self._subs)
        for sub in subs:
            if mission is None or sub.mission_id == mission:
                sub.offer(message)


def telemetry_message(sample: Any) -> dict[str, Any]:
    """The live view's dict of a :class:`firmware_sim.wire.TelemetrySample`."""
    return {
        "kind": "telemetry",
        "agent": sample.agent_id,
        "t_unix_s": sample.t_unix_s,
        "mission": sample.mission_id,
        "state": sample.state,
        "pos": list(sample.position),
        "sp_pos": list(sample.setpoint_position),
        "err_m": sample.tracking_error_m,
        "cmd_N": sample.command_N,
    }


class ZenohTelemetrySource(TelemetryHub):
    """The fleet's Zenoh telemetry, violations and liveliness as a :class:`TelemetryHub`.

    session: an open Zenoh session (the server's router session, or a client); fleet: the fleet
    name; clock: Unix time, s (stamps liveliness changes).  Subscribes on first
    :meth:`subscribe`; :meth:`close` undeclares.
    """

    def __init__(self, session: Any, fleet: str, clock: Callable[[], float] = time.time) -> None:
        super().__init__()
        from firmware_sim import wire

        self.session = session
        self.fleet = wire.check_name(fleet, "fleet")
        self.clock = clock
        self.malformed = 0
        """Messages that did not parse."""
        self._entities: list[Any] = []
        self._started = False
        self._start_lock = threading.Lock()

    def subscribe(self, mission_id: str) -> _QueueSubscription:
        """Start listening (once), then subscribe to mission_id's messages."""
        self.start()
        return super().subscribe(mission_id)

    def start(self) -> None:
        """Declare the Zenoh subscribers (idempotent)."""
        from firmware_sim import wire

        with self._start_lock:
            if self._started:
                return
            s = self.session
            self._entities = [
                s.declare_subscriber(wire.all_telemetry_key(self.fleet), self._on_telemetry),
                s.declare_subscriber(wire.all_batches_key(self.fleet), self._on_batch),
                s.declare_subscriber(wire.violations_key(self.fleet), self._on_violation),
                s.liveliness().declare_subscriber(
                    wire.all_alive_key(self.fleet), self._on_alive, history=True
                ),
            ]
            self._started = True

    def _on_telemetry(self, sample: Any) -> None:
        from firmware_sim import wire

        try:
            msg = wire.parse_agent_message(sample.payload.to_bytes())
        except wire.WireFormatError:
            self.malformed += 1
            return
        if isinstance(msg, wire.TelemetrySample):
            self.publish(telemetry_message(msg))
        else:
            self.publish(
                {
                    "kind": "map_rejected",
                    "agent": msg.agent_id,
                    "t_unix_s": msg.t_unix_s,
                    "mission": msg.mission_id,
                    "reason": msg.reason,
                    "detail": msg.detail,
                }
            )

    def _on_batch(self, sample: Any) -> None:
        """A telemetry batch: each of its samples as the viewer's telemetry message."""
        from firmware_sim import wire

        try:
            cols = wire.parse_telemetry_batch(sample.payload.to_bytes())
        except wire.WireFormatError:
            self.malformed += 1
            return
        for msg in cols.samples():
            self.publish(telemetry_message(msg))

    def _on_violation(self, sample: Any) -> None:
        from firmware_sim import wire

        try:
            v = wire.parse_violation(sample.payload.to_bytes())
        except wire.WireFormatError:
            self.malformed += 1
            return
        self.publish({"kind": "violation", **v.to_dict()})

    def _on_alive(self, sample: Any) -> None:
        from firmware_sim import wire

        try:
            aid = wire.agent_from_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        alive = str(sample.kind).upper().endswith("PUT")
        self.publish({"kind": "alive", "agent": aid, "alive": alive, "t_unix_s": self.clock()})

    def close(self) -> None:
        """Undeclare the subscribers (the session stays open; it is not ours)."""
        with self._start_lock:
            for e in self._entities:
                with contextlib.suppress(Exception):
                    e.undeclare()
            self._entities = []
            self._started = False


def telemetry_source(app: FastAPI) -> TelemetrySource | None:
    """The app's telemetry source (module doc), or None when it has none."""
    source = getattr(app.state, "telemetry_source", None)
    if source is not None:
        return source
    publisher = getattr(app.state, "publisher", None)
    dist = getattr(publisher, "distributor", None)
    session = getattr(dist, "session", None)
    fleet = getattr(getattr(dist, "settings", None), "fleet", None)
    if session is None or not isinstance(fleet, str):
        return None
    source = ZenohTelemetrySource(session, fleet)
    app.state.telemetry_source = source
    return source


viewer_router = APIRouter(include_in_schema=False)
"""Include in the app (``app.include_router(viewer_router)``)."""


@viewer_router.get("/")
def index() -> FileResponse:
    """The viewer's page."""
    return FileResponse(
        STATIC_DIR / "index.html",
        media_type=_MEDIA_TYPES[".html"],
        headers={"Cache-Control": "no-cache"},
    )


def static_files(root: Path = STATIC_DIR) -> dict[str, Path]:
    """The files served under ``/static/``: every file below root with a known suffix, by its
    path relative to root (``/``-separated)."""
    return {
        p.relative_to(root).as_posix(): p
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.suffix in _MEDIA_TYPES
    }


_STATIC_FILES = static_files()


@viewer_router.get("/static/{name:path}")
def static_file(name: str) -> FileResponse:
    """One of the viewer's files; 404 for any other name.

    The name is looked up among the files listed when the server started, never joined to a
    path: a NUL byte, a name too long for the file system, ``..`` or an absolute path cannot
    reach the file system (each was a 500 or a risk)."""
    path = _STATIC_FILES.get(name)
    if path is None:
        shown = name if len(name) <= 80 else name[:80] + "..."
        raise HTTPException(404, f"no viewer file {shown!r}")
    return FileResponse(
        path, media_type=_MEDIA_TYPES[path.suffix], headers={"Cache-Control": "no-cache"}
    )


def _event(message: dict[str, Any]) -> str:
    kind = str(message.get("kind") or "message")
    return f"event: {kind}\ndata: {json.dumps(message, separators=(',', ':'))}\n\n"


@viewer_router.get("/missions/{mission_id}/live", dependencies=[ReadAuth])
async def live(mission_id: str, request: Request, store: StoreDep) -> StreamingResponse:
    """The mission's live telemetry as server-sent events (module doc)."""
    store.get(mission_id)  # 404 for an unknown mission
    source = telemetry_source(request.app)
    if source is None:
        raise HTTPException(
            503,
            "no telemetry source: this server runs without Zenoh (start it with its "
            "router, or give the app a telemetry_source)",
        )
    sub = source.subscribe(mission_id)

    async def events() -> AsyncIterator[str]:
        try:
            hello = {"kind": "hello", "mission": mission_id, "source": type(source).__name__}
            yield "retry: 2000\n\n" + _event(hello)
            idle = 0.0
            while not await request.is_disconnected():
                msg = await run_in_threadpool(sub.get, POLL_S)
                if msg is None:
                    idle += POLL_S
                    if idle >= KEEPALIVE_S:
                        idle = 0.0
                        yield ": keep-alive\n\n"
                    continue
                idle = 0.0
                chunk = [_event(msg)]
                while len(chunk) < MAX_BATCH:
                    more = sub.get(0.0)
                    if more is None:
                        break
                    chunk.append(_event(more))
                yield "".join(chunk)
        except asyncio.CancelledError:
            raise
        finally:
            sub.close()

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
