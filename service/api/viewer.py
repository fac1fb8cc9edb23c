"""The web viewer: its files at ``/`` and ``/static/...``, and live telemetry (server-sent events).

``GET /missions/{id}/live?rate_hz=R`` streams ``text/event-stream`` events (event name = the
message's ``kind``):

- ``hello`` once at the start: ``{"kind", "mission", "source", "rate_hz", "max_agents", "dim",
  "states"}`` (``states``: the state names that frames give by code, :data:`AGENT_STATES`);
- ``frame``: at most ``rate_hz`` a second (default :data:`FRAME_RATE_HZ`, 0.1 to
  :data:`MAX_FRAME_RATE_HZ`), the newest sample of every agent that reported since the previous
  frame, as compact columns (:meth:`LatestSamples.take`); a frame is sent only when some agent
  reported;
- ``violation``: the checker's violation (:meth:`firmware_sim.wire.Violation.to_dict` plus
  ``kind``), each one as it comes (never decimated);
- ``alive``: ``{"kind", "agent", "alive": bool, "t_unix_s"}`` (the agent's liveliness token
  appeared or vanished), each one;
- ``map_rejected``: an agent refused the mission's map, each one.

Telemetry is decimated per client: each stream keeps the newest sample of each agent (a
:class:`FrameDecimator`, at most the mission's roster size of agents, O(agents) memory) and
sends them as one frame per period, however many telemetry messages came meanwhile.  There is
no per-agent telemetry event: one format for every fleet size.

A *telemetry source* is anything with ``subscribe(mission_id) -> subscription``, where the
subscription has ``get(timeout_s) -> dict | None`` and ``close()`` (:class:`TelemetrySource`);
its ``telemetry`` messages (one agent, :func:`telemetry_message`) and ``samples`` messages
(several, :class:`LiveSamples`) feed the stream's frames, any other message is sent as it is.
The app's source is ``app.state.telemetry_source`` when set; otherwise, when the app's publisher
holds an open Zenoh session (``publisher.distributor.session``, as ``fleet serve`` sets it up),
a :class:`ZenohTelemetrySource` on that session and fleet is created on first use.  Without
either, the live endpoint answers 503.  A :class:`TelemetryHub` (and so the Zenoh source)
hands each stream's samples to its decimator on the publishing thread, never through the
stream's queue: a fleet's telemetry cannot fill the queue and push out its violations.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Protocol

import numpy as np
from fastapi import APIRouter, FastAPI, HTTPException, Query, Request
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
"""Messages other than telemetry (violations, liveliness, refused maps) buffered per live
client; the oldest are dropped beyond (a slow browser).  Telemetry never enters this queue
when the source is a :class:`TelemetryHub`: it goes to the client's :class:`FrameDecimator`."""
FRAME_RATE_HZ = 5.0
"""Default frames per second of a live stream (``rate_hz``)."""
MIN_FRAME_RATE_HZ = 0.1
"""Fewest frames per second a client may ask for."""
MAX_FRAME_RATE_HZ = 20.0
"""Most frames per second a client may ask for (the agents report at 20 Hz)."""
KEEPALIVE_S = 10.0
"""Seconds between keep-alive comments on an idle live stream."""
POLL_S = 0.25
"""How long one wait for the next message lasts, s (bounds the reaction to a disconnect)."""
MAX_BATCH = 500
"""Most messages taken from the queue in one write of the live stream."""

AGENT_STATES: tuple[str, ...] = (
    "idle",
    "waiting",
    "flying",
    "at_goal",
    "expired",
    "withdrawn",
    "unsynced",
    "missed_start",
    "stopping",
    "paused",
    "stopped",
    "landing",
    "landed",
    "leaders_lost",
)
"""The states a frame's ``state`` codes index: ``firmware_sim.wire.AGENT_STATES`` (checked
equal by the tests; spelled here so that importing the app does not import the wire module)."""
_STATE_CODES = {name: code for code, name in enumerate(AGENT_STATES)}


@dataclass(frozen=True, eq=False)
class LiveSamples:
    """n agents' samples of one mission, as columns: what a stream's frames are made of.

    agent_ids: n distinct ids; t_unix_s: sample times, s since the epoch, (n,); state_codes:
    each state's index in :data:`AGENT_STATES`, (n,); position and setpoint_position: m,
    (n, dim); tracking_error_m: m, (n,).  Arrays may be read-only views (a parsed batch's).
    """

    agent_ids: tuple[str, ...]
    t_unix_s: np.ndarray
    state_codes: np.ndarray
    position: np.ndarray
    setpoint_position: np.ndarray
    tracking_error_m: np.ndarray

    def __len__(self) -> int:
        return len(self.agent_ids)


def samples_message(mission_id: str | None, samples: LiveSamples) -> dict[str, Any]:
    """The hub message of several agents' samples: ``{"kind": "samples", "mission",
    "samples"}`` (in-process only: the samples are arrays, not JSON; mission None: every
    subscription's)."""
    return {"kind": "samples", "mission": mission_id, "samples": samples}


class LatestSamples:
    """The newest sample of each agent of one live client, bounded: at most max_agents agents
    (the mission's roster size); samples of further agents are counted in :attr:`refused`.

    dim: the mission's space dimension (2 or 3); samples of another dimension are refused too.
    Memory grows with the agents seen, to about 60 bytes an agent at dim 2 (arrays double as
    needed, never beyond max_agents).  Thread-safe: :meth:`put` on a publisher's thread,
    :meth:`take` on the stream's.
    """

    def __init__(self, max_agents: int, dim: int) -> None:
        if max_agents < 1:
            raise ValueError(f"max_agents: expected at least 1, got {max_agents}")
        if dim not in (2, 3):
            raise ValueError(f"dim: expected 2 or 3, got {dim}")
        self.max_agents = int(max_agents)
        self.dim = int(dim)
        self.refused = 0
        """Samples dropped: their agent beyond max_agents, or another dimension."""
        self._lock = threading.Lock()
        self._ids: list[str] = []
        self._index: dict[str, int] = {}
        self._sent_ids = 0  # ids already named in a frame
        cap = min(self.max_agents, 64)
        self._t = np.full(cap, -np.inf)
        self._state = np.zeros(cap, np.int8)
        self._pos = np.zeros((cap, dim))
        self._sp = np.zeros((cap, dim))
        self._err = np.zeros(cap)
        self._fresh = np.zeros(cap, bool)
        self._any_fresh = False

    def __len__(self) -> int:
        """Agents held."""
        return len(self._ids)

    @property
    def capacity(self) -> int:
        """Rows allocated (<= max_agents)."""
        return len(self._t)

    @property
    def has_fresh(self) -> bool:
        """Whether some agent reported since the last :meth:`take`."""
        return self._any_fresh

    def _grow(self, need: int) -> None:
        cap = len(self._t)
        if need <= cap:
            return
        new = min(self.max_agents, max(need, 2 * cap))

        def grow(a: np.ndarray, fill: Any) -> np.ndarray:
            out = np.full((new, *a.shape[1:]), fill, dtype=a.dtype)
            out[:cap] = a
            return out

        self._t = grow(self._t, -np.inf)
        self._state = grow(self._state, 0)
        self._pos = grow(self._pos, 0.0)
        self._sp = grow(self._sp, 0.0)
        self._err = grow(self._err, 0.0)
        self._fresh = grow(self._fresh, False)

    def put(self, samples: LiveSamples) -> None:
        """Keep each agent's sample when it is not older than the one held."""
        n = len(samples)
        if n == 0:
            return
        if samples.position.shape != (n, self.dim) or samples.setpoint_position.shape != (
            n,
            self.dim,
        ):
            with self._lock:
                self.refused += n
            return
        with self._lock:
            index, ids = self._index, self._ids
            rows = np.empty(n, np.intp)
            refused = 0
            for k, aid in enumerate(samples.agent_ids):
                i = index.get(aid)
                if i is None:
                    if len(ids) >= self.max_agents:
                        rows[k] = -1
                        refused += 1
                        continue
                    i = index[aid] = len(ids)
                    ids.append(aid)
                rows[k] = i
            self.refused += refused
            self._grow(len(ids))
            t = np.asarray(samples.t_unix_s, dtype=float)
            keep = rows >= 0
            if refused:
                rows, t = rows[keep], t[keep]
            newer = t >= self._t[rows]
            if not newer.all():
                keep = keep.copy()
                keep[np.flatnonzero(keep)[~newer]] = False
                rows, t = rows[newer], t[newer]
            if not len(rows):
                return
            self._t[rows] = t
            self._state[rows] = np.asarray(samples.state_codes)[keep]
            self._pos[rows] = samples.position[keep]
            self._sp[rows] = samples.setpoint_position[keep]
            self._err[rows] = np.asarray(samples.tracking_error_m)[keep]
            self._fresh[rows] = True
            self._any_fresh = True

    def take(self) -> dict[str, Any] | None:
        """The samples that came since the last take, as a frame's columns; None when none came.

        ``{"agents": int (agents held), "new_ids": [ids not named before, in index order],
        "runs": [start, count, start, count, ...]: the samples' agent indices (an agent's index
        is its place among all ids named so far) as runs of consecutive indices, ascending
        (``[0, 10000]``: agents 0 to 9,999), "t_unix_s":
        the newest sample's time, s, "t_ms": [each sample's time minus t_unix_s, ms, <= 0,
        integer], "state": [codes into AGENT_STATES], "pos_mm": [x0, y0, x1, y1, ...
        (dim numbers an agent), mm, integer, ENU], "dsp_mm": [setpoint minus position, the
        same way, mm], "err_mm": [tracking error, mm, integer], "refused": int}``.
        Positions are rounded to the millimetre (``dsp_mm`` is the difference of the rounded
        setpoint and position, so the setpoint is ``pos_mm + dsp_mm`` to the millimetre).
        """
        with self._lock:
            if not self._any_fresh:
                return None
            n = len(self._ids)
            sel = np.flatnonzero(self._fresh[:n])
            self._fresh[sel] = False
            self._any_fresh = False
            new_ids = self._ids[self._sent_ids :]
            self._sent_ids = n
            t = self._t[sel]
            pos = np.rint(self._pos[sel] * 1000.0).astype(np.int64)
            sp = np.rint(self._sp[sel] * 1000.0).astype(np.int64)
            err = np.rint(self._err[sel] * 1000.0).astype(np.int64)
            state = self._state[sel]
            refused = self.refused
        t_ref = float(t.max())
        return {
            "agents": n,
            "new_ids": new_ids,
            "runs": _runs(sel),
            "t_unix_s": t_ref,
            "t_ms": np.rint((t - t_ref) * 1000.0).astype(np.int64).tolist(),
            "state": state.tolist(),
            "pos_mm": pos.ravel().tolist(),
            "dsp_mm": (sp - pos).ravel().tolist(),
            "err_mm": err.tolist(),
            "refused": refused,
        }


def _runs(indices: np.ndarray) -> list[int]:
    """Ascending integers as runs of consecutive ones: ``[start, count, ...]``."""
    if not len(indices):
        return []
    cuts = np.flatnonzero(np.diff(indices) != 1) + 1
    starts = np.concatenate([[0], cuts])
    counts = np.diff(np.concatenate([starts, [len(indices)]]))
    return np.column_stack([indices[starts], counts]).ravel().tolist()


def _samples_of_message(message: dict[str, Any]) -> LiveSamples | None:
    """The samples of a ``samples`` or ``telemetry`` message; None when it is malformed."""
    if message.get("kind") == "samples":
        s = message.get("samples")
        return s if isinstance(s, LiveSamples) else None
    try:
        code = _STATE_CODES[message["state"]]
        pos = np.asarray(message["pos"], dtype=float).reshape(1, -1)
        sp = np.asarray(message["sp_pos"], dtype=float).reshape(1, -1)
        return LiveSamples(
            agent_ids=(str(message["agent"]),),
            t_unix_s=np.array([float(message["t_unix_s"])]),
            state_codes=np.array([code], np.int8),
            position=pos,
            setpoint_position=sp,
            tracking_error_m=np.array([float(message.get("err_m") or 0.0)]),
        )
    except (KeyError, TypeError, ValueError):
        return None


class FrameDecimator:
    """One live client's frames: the newest sample of each agent (a :class:`LatestSamples`),
    sent at most rate_hz times a second.

    mission_id: the mission streamed; max_agents: its roster size (the bound on agents held);
    dim: 2 or 3; rate_hz: most frames a second (> 0); clock: monotonic time, s (injected for
    tests).  :meth:`put` takes ``telemetry`` and ``samples`` messages (any thread);
    :meth:`frame` gives the next frame when one is due and some agent reported.
    """

    def __init__(
        self,
        mission_id: str,
        max_agents: int,
        dim: int,
        rate_hz: float = FRAME_RATE_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz: expected a number of frames a second > 0, got {rate_hz}")
        self.mission_id = mission_id
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        """Least time between two frames, s."""
        self.clock = clock
        self.latest = LatestSamples(max_agents, dim)
        self.frames = 0
        """Frames made so far."""
        self.malformed = 0
        """Telemetry messages that could not be read."""
        self._next_s = -np.inf  # the clock's time from which the next frame may go

    def put(self, message: dict[str, Any]) -> None:
        """Keep a ``telemetry`` or ``samples`` message's samples for the next frame."""
        samples = _samples_of_message(message)
        if samples is None:
            self.malformed += 1
            return
        self.latest.put(samples)

    def wait_s(self) -> float:
        """Seconds until a frame may go (0 when one may go now), by the clock."""
        return max(0.0, self._next_s - self.clock())

    def frame(self) -> dict[str, Any] | None:
        """The next ``frame`` message when one is due and some agent reported since the last
        one; otherwise None.  The frame's columns are :meth:`LatestSamples.take`'s, with
        ``kind``, ``mission`` and ``seq`` (0, 1, ... per client)."""
        now = self.clock()
        if now < self._next_s or not self.latest.has_fresh:
            return None
        cols = self.latest.take()
        if cols is None:
            return None
        self._next_s = now + self.period_s
        msg = {"kind": "frame", "mission": self.mission_id, "seq": self.frames, **cols}
        self.frames += 1
        return msg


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


_TELEMETRY_KINDS = frozenset({"telemetry", "samples"})


class _QueueSubscription:
    def __init__(self, hub: TelemetryHub, mission_id: str, sink: FrameDecimator | None) -> None:
        self.hub = hub
        self.mission_id = mission_id
        self.sink = sink
        self.queue: queue.Queue[dict[str, Any]] = queue.Queue(SUBSCRIBER_QUEUE)
        self.dropped = 0
        """Messages dropped because the client was too slow."""

    def offer(self, message: dict[str, Any]) -> None:
        if self.sink is not None and message.get("kind") in _TELEMETRY_KINDS:
            self.sink.put(message)
            return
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
    without a mission (liveliness) goes to every subscription.  A subscription made with a
    sink hands its ``telemetry`` and ``samples`` messages to the sink at once (on the
    publishing thread) and queues only the others.  Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[_QueueSubscription] = []

    def subscribe(self, mission_id: str, sink: FrameDecimator | None = None) -> _QueueSubscription:
        """A new subscription to mission_id's messages (telemetry to sink, when given)."""
        sub = _QueueSubscription(self, mission_id, sink)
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
        """Deliver one message (a dict with a ``kind``: JSON-able, but for ``samples``)."""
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

    def subscribe(self, mission_id: str, sink: FrameDecimator | None = None) -> _QueueSubscription:
        """Start listening (once), then subscribe to mission_id's messages."""
        self.start()
        return super().subscribe(mission_id, sink)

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
        """A telemetry batch: one ``samples`` message per mission it holds (mostly one)."""
        from firmware_sim import wire

        try:
            cols = wire.parse_telemetry_batch(sample.payload.to_bytes())
        except wire.WireFormatError:
            self.malformed += 1
            return
        for k, (mission, _version) in enumerate(cols.maps):
            # (an idle agent's samples, mission None, go to every stream, as its single
            # telemetry messages and its liveliness do)
            pick: slice | np.ndarray
            if len(cols.maps) == 1:
                ids, pick = cols.agent_ids, slice(None)
            else:
                rows = np.flatnonzero(cols.map_index == k)
                ids, pick = tuple(cols.agent_ids[i] for i in rows.tolist()), rows
            live = LiveSamples(
                agent_ids=ids,
                t_unix_s=cols.t_unix_s[pick],
                state_codes=cols.state_codes[pick],
                position=cols.position[pick],
                setpoint_position=cols.setpoint_position[pick],
                tracking_error_m=cols.tracking_error_m[pick],
            )
            self.publish(samples_message(mission, live))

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


class LiveStream:
    """The blocking half of one live client: its subscription and its frames.

    :meth:`step` waits (at most timeout_s, s) for the next queued message or the next frame's
    time and returns the text to send: every queued non-telemetry message as an event (up to
    :data:`MAX_BATCH`), then a frame when one is due.  Telemetry that arrives through
    :meth:`TelemetrySubscription.get` (a source that is not a :class:`TelemetryHub`) feeds the
    frames like the hub's does.
    """

    def __init__(self, sub: TelemetrySubscription, frames: FrameDecimator) -> None:
        self.sub = sub
        self.frames = frames

    def _take(self, message: dict[str, Any] | None, out: list[str]) -> None:
        if message is None:
            return
        if message.get("kind") in _TELEMETRY_KINDS:
            self.frames.put(message)
        else:
            out.append(_event(message))

    def step(self, timeout_s: float) -> str:
        """The next text to send ("" when nothing is due), waiting at most timeout_s."""
        wait = self.frames.wait_s()
        if wait <= 0.0:  # a frame may go: wait only for reports, not beyond a period
            wait = self.frames.period_s
        out: list[str] = []
        self._take(self.sub.get(min(timeout_s, wait)), out)
        for _ in range(MAX_BATCH - 1):
            more = self.sub.get(0.0)
            if more is None:
                break
            self._take(more, out)
        frame = self.frames.frame()
        if frame is not None:
            out.append(_event(frame))
        return "".join(out)


@viewer_router.get("/missions/{mission_id}/live", dependencies=[ReadAuth])
async def live(
    mission_id: str,
    request: Request,
    store: StoreDep,
    rate_hz: Annotated[
        float,
        Query(
            ge=MIN_FRAME_RATE_HZ,
            le=MAX_FRAME_RATE_HZ,
            description="most frames a second (telemetry is decimated to this rate)",
        ),
    ] = FRAME_RATE_HZ,
) -> StreamingResponse:
    """The mission's live telemetry as server-sent events (module doc)."""
    record = store.get(mission_id)  # 404 for an unknown mission
    source = telemetry_source(request.app)
    if source is None:
        raise HTTPException(
            503,
            "no telemetry source: this server runs without Zenoh (start it with its "
            "router, or give the app a telemetry_source)",
        )
    frames = FrameDecimator(mission_id, max(1, record.n_agents), record.dim, rate_hz)
    if isinstance(source, TelemetryHub):
        sub: TelemetrySubscription = source.subscribe(mission_id, sink=frames)
    else:
        sub = source.subscribe(mission_id)
    stream = LiveStream(sub, frames)

    async def events() -> AsyncIterator[str]:
        try:
            hello = {
                "kind": "hello",
                "mission": mission_id,
                "source": type(source).__name__,
                "rate_hz": frames.rate_hz,
                "max_agents": frames.latest.max_agents,
                "dim": record.dim,
                "states": list(AGENT_STATES),
            }
            yield "retry: 2000\n\n" + _event(hello)
            last_write = time.monotonic()
            while not await request.is_disconnected():
                text = await run_in_threadpool(stream.step, POLL_S)
                if text:
                    last_write = time.monotonic()
                    yield text
                elif time.monotonic() - last_write >= KEEPALIVE_S:
                    last_write = time.monotonic()
                    yield ": keep-alive\n\n"
        except asyncio.CancelledError:
            raise
        finally:
            sub.close()

    return StreamingResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
