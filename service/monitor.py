"""The telemetry checker's Zenoh loop: feeds a flying fleet's telemetry to the checker.

:class:`Monitor` subscribes to the fleet's telemetry and liveliness, drains them into a
:class:`service.checker.TelemetryChecker` (the rules, without I/O) every ``poll_s``, logs each
violation and publishes it on ``fleet/<fleet>/violations``, and returns the checker's final JSON
report (:meth:`TelemetryChecker.report`).  A message is taken only as the agent whose key it
arrived on: one whose body names another agent is refused and counted with the checker's other
refusals (the report's ``refused.misaddressed``, :meth:`TelemetryChecker.note_misaddressed`), and
one on the key of an agent outside the mission is refused before its body is parsed
(``refused.unknown_agent``).  Telemetry batches (``fleet/<fleet>/batches/<identity>/telemetry``,
one per agent process and tick) are taken as the identity of their key: with a roster
(identity name -> its agents, from the fleet's enrolled.json), a sample of an agent that is not
one of that identity's is refused as ``misaddressed``, and so is a batch of an identity the
roster does not know or whose body names another identity; without one (an open bus), a batch's
agents are bound to nothing.  A drain's batches and single samples are checked as one
(:meth:`TelemetryChecker.check_batches`).  The inbox holds at most :data:`MAX_INBOX` messages
between two drains (``refused.overload`` counts the rest).
Each message is stamped with its receive time on ``clock``: the checker judges silence from
those, never from the stamps a sender chose.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
import zenoh

from firmware_sim import wire
from service.checker import TelemetryChecker

__all__ = ["CheckingStats", "Monitor", "agent_roster", "load_agent_roster"]
"""The Zenoh loop; the checker and its types live in :mod:`service.checker`."""

log = logging.getLogger("continuum_fleet.monitor")

MAX_INBOX = 100_000
"""Messages the loop holds between two drains at most; beyond, new ones are dropped unread and
counted (the report's ``refused.overload``): about 10 s of the measured 49,600-message flood,
while 16 agents at 50 Hz send 16 messages per 20 ms poll."""


HOLD_S = 0.25
"""Longest a telemetry batch waits for the other processes' batches of its instant, s
(:class:`Monitor`'s ``hold_s``)."""
INSTANT_S = 0.002
"""Batches stamped within this of each other (s) are of one instant of the fleet's grid."""
MAX_HELD = 20_000
"""Batches held at most; beyond, the oldest are checked at once."""

LAG_BIN_S = 0.001
"""Width of a bin of :class:`CheckingStats`' lag histogram, s."""
LAG_BINS = 10_000
"""Bins of that histogram (lags from 0 to 10 s; longer ones fall in the last)."""


class CheckingStats:
    """How far behind the fleet the checker judges, and how often it hears each agent.

    lag: for every sample checked, the checking time minus the sample's stamp, s (transport,
    the inbox's wait for the next drain, and the checker's own backlog), kept as a histogram
    of 1 ms bins (bounded memory, whatever the fleet's size and the flight's length).
    rate: per agent, samples checked over the span between its first and last stamp.
    flight_start_unix_s: the mission's t = 0, s since the epoch: the lag of the samples from
    then on is also kept apart (the flight's, without the start-up's: 10,000 liveliness tokens
    and the first maps arrive together there).
    """

    def __init__(self, flight_start_unix_s: float | None = None) -> None:
        self.flight_start_unix_s = flight_start_unix_s
        self._hist = np.zeros(LAG_BINS + 1, dtype=np.int64)
        self._flight_hist = np.zeros(LAG_BINS + 1, dtype=np.int64)
        self.flight_lag_max_s = 0.0
        """The largest lag of a sample of the flight (stamped at or after its start), s."""
        self.lag_max_s = 0.0
        """The largest lag seen, s."""
        self.lag_max_t_unix_s: float | None = None
        """The stamp of the sample that had it, s since the epoch."""
        self._slot: dict[str, int] = {}
        self._rows_of: dict[int, tuple[tuple[str, ...], np.ndarray]] = {}
        self._count = np.zeros(0, dtype=np.int64)
        self._first = np.zeros(0)
        self._last = np.zeros(0)

    def add(self, cols: wire.TelemetryColumns, now: float) -> None:
        """Count cols' samples, checked at now (s, the monitor's clock)."""
        lag = now - np.asarray(cols.t_unix_s, dtype=float)
        ok = np.isfinite(lag)
        if not ok.any():
            return
        lag = np.maximum(lag[ok], 0.0)
        worst = int(np.argmax(lag))
        if float(lag[worst]) > self.lag_max_s or self.lag_max_t_unix_s is None:
            self.lag_max_s = float(lag[worst])
            self.lag_max_t_unix_s = float(np.asarray(cols.t_unix_s, dtype=float)[ok][worst])
        idx = np.minimum((lag / LAG_BIN_S).astype(np.int64), LAG_BINS)
        self._hist += np.bincount(idx, minlength=LAG_BINS + 1)
        if self.flight_start_unix_s is not None:
            flying = np.asarray(cols.t_unix_s, dtype=float)[ok] >= self.flight_start_unix_s
            if flying.any():
                self._flight_hist += np.bincount(idx[flying], minlength=LAG_BINS + 1)
                self.flight_lag_max_s = max(self.flight_lag_max_s, float(lag[flying].max()))
        rows = self._rows(cols.agent_ids)
        if not ok.all():
            rows = rows[ok]
        if len(self._slot) > self._count.size:
            grow = max(len(self._slot), 2 * self._count.size) - self._count.size
            self._count = np.concatenate([self._count, np.zeros(grow, dtype=np.int64)])
            self._first = np.concatenate([self._first, np.full(grow, np.inf)])
            self._last = np.concatenate([self._last, np.full(grow, -np.inf)])
        t = np.asarray(cols.t_unix_s, dtype=float)[ok]
        np.add.at(self._count, rows, 1)
        np.minimum.at(self._first, rows, t)
        np.maximum.at(self._last, rows, t)

    def _rows(self, ids: tuple[str, ...]) -> np.ndarray:
        """Each agent's row in the rate table, as an array (kept for the last few id tuples:
        a process's batches repeat theirs)."""
        hit = self._rows_of.get(id(ids))
        if hit is not None and hit[0] is ids:
            return hit[1]
        slot = self._slot
        rows = np.fromiter((slot.setdefault(a, len(slot)) for a in ids), np.intp, len(ids))
        if len(self._rows_of) >= 1024:
            self._rows_of.clear()
        self._rows_of[id(ids)] = (ids, rows)
        return rows

    def lag_quantile_s(self, q: float, flight: bool = False) -> float:
        """The q-quantile of the lag (q in [0, 1]), s, to the bin's upper edge (NaN: none);
        flight: of the flight's samples only."""
        hist = self._flight_hist if flight else self._hist
        top = self.flight_lag_max_s if flight else self.lag_max_s
        total = int(hist.sum())
        if total == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(hist), q * total, side="left"))
        return min((k + 1) * LAG_BIN_S, top)

    def report(self) -> dict[str, Any]:
        """``{"samples", "lag_p50_s", "lag_p99_s", "lag_max_s", "lag_max_t_unix_s",
        "flight_samples", "flight_lag_p50_s", "flight_lag_p99_s", "flight_lag_max_s", "agents",
        "min_agent_rate_hz", "min_rate_agent"}``: the lag's quantiles (s), when the largest
        was (its sample's stamp, s since the epoch), the same over the flight's samples and,
        over the agents heard for at least a second, the lowest mean sample rate (Hz) and
        whose."""
        n = len(self._slot)
        count, span = self._count[:n], self._last[:n] - self._first[:n]
        heard = span >= 1.0
        rate = np.where(heard, (count - 1) / np.where(heard, span, 1.0), np.inf)
        k = int(np.argmin(rate)) if heard.any() else -1
        names = list(self._slot)
        return {
            "samples": int(self._hist.sum()),
            "lag_p50_s": self.lag_quantile_s(0.5),
            "lag_p99_s": self.lag_quantile_s(0.99),
            "lag_max_s": self.lag_max_s,
            "lag_max_t_unix_s": self.lag_max_t_unix_s,
            "flight_samples": int(self._flight_hist.sum()),
            "flight_lag_p50_s": self.lag_quantile_s(0.5, flight=True),
            "flight_lag_p99_s": self.lag_quantile_s(0.99, flight=True),
            "flight_lag_max_s": self.flight_lag_max_s,
            "agents": n,
            "min_agent_rate_hz": float(rate[k]) if k >= 0 else None,
            "min_rate_agent": names[k] if k >= 0 else None,
        }


class Monitor:
    """The checker's Zenoh loop.

    session: an open Zenoh session (a client, or the server's router session).
    fleet: the fleet name.
    checker: the :class:`TelemetryChecker` to feed.
    clock: wall clock, s since the epoch.
    sleep: sleeps a number of seconds.
    publish_violations: put each violation on ``fleet/<fleet>/violations``.
    on_violation: called with each new violation (after logging), e.g. to print it.
    roster: each enrolled agent identity's name and its agents (:func:`agent_roster`); None:
        a batch's agents are bound to nothing (an open bus without a roster).
    hold_s: how long a batch may wait for the other processes' batches of its instant, s
        (>= 0; 0: checked as it comes).  The agent processes sample on one grid of the
        server's clock, and the checker's separation rule compares the agents' positions at
        one instant: a batch is checked once every process heard within hold_s has reported
        that instant (the watermark: the oldest of their newest stamps), or once it has waited
        hold_s.  Without it, an agent whose process's batch of the instant is still on the way
        is judged from its sample before, extrapolated over a telemetry period or, under a
        backlog, over much longer.
    alive_now: the agents whose liveliness token is present now, from a watch the caller
        already holds (the server's); None: asked of the router (a liveliness history
        query).  Given, the loop subscribes to the changes only and takes the tokens present
        from it once subscribed: a history query delivers every token at once, one callback
        each (0.86 s for 10,000 agents, measured, during which telemetry waits, and the
        router hosted in the server's process stalled past the agents' 1 s lease).
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        checker: TelemetryChecker,
        *,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
        publish_violations: bool = True,
        on_violation: Callable[[wire.Violation], None] | None = None,
        watch_router: bool = True,
        roster: Mapping[str, frozenset[str]] | None = None,
        hold_s: float = HOLD_S,
        alive_now: Callable[[], Iterable[str]] | None = None,
    ) -> None:
        if not (hold_s >= 0.0 and hold_s < 10.0):
            raise ValueError(f"hold_s: must be in [0, 10) s, got {hold_s!r}")
        self.hold_s = float(hold_s)
        self.alive_now = alive_now
        self._held: list[tuple[float, float, wire.TelemetryColumns]] = []
        """(newest stamp s, receive time s, columns) of the batches waiting for their instant."""
        self._sources: dict[str, tuple[float, float]] = {}
        self._bound: dict[str, tuple[str, ...]] = {}
        """Per identity, the agent ids of its last batch that the roster allowed all of (the
        header cache gives a repeated header's very tuple)."""
        """Per batch identity: (its newest stamp s, when its newest batch arrived s)."""
        self.session = session
        self.roster = roster
        self.fleet = wire.check_name(fleet, "fleet")
        self.checker = checker
        self.clock = clock
        self.sleep = sleep
        self.publish_violations = publish_violations
        self.on_violation = on_violation
        self.watch_router = watch_router
        self._inbox: deque[tuple[str, bytes, float]] = deque()
        """(key, payload, receive time s on self.clock) per telemetry message."""
        self._live: deque[tuple[str, bool, float]] = deque()
        self._leader_inbox: deque[tuple[bytes, float]] = deque(maxlen=MAX_INBOX)
        """(payload, receive time s) per leader state (leaders mode)."""
        self.malformed = 0
        """Telemetry messages that did not parse."""
        self.overflow = 0
        """Messages dropped unread because the inbox held :data:`MAX_INBOX` already."""
        self._overflow_noted = 0
        self.stats = CheckingStats(getattr(checker, "start_time_unix_s", None))
        """The checking lag and each agent's sample rate (the report's ``checking``)."""

    def run(
        self,
        until_unix_s: float,
        *,
        stop: threading.Event | None = None,
        poll_s: float = 0.02,
        on_tick: Callable[[TelemetryChecker, float], None] | None = None,
    ) -> dict[str, Any]:
        """Check until until_unix_s (s since the epoch) or until stop is set; return the report.

        poll_s: how often the inbox is drained and checked, s.
        on_tick: called after each check with (checker, now), e.g. to show progress.
        """
        sub = self.session.declare_subscriber(wire.all_telemetry_key(self.fleet), self._on_sample)
        bsub = self.session.declare_subscriber(wire.all_batches_key(self.fleet), self._on_sample)
        live = self.session.liveliness().declare_subscriber(
            wire.all_alive_key(self.fleet), self._on_live, history=self.alive_now is None
        )
        if self.alive_now is not None:
            # after subscribing: a token that comes or goes from now on is also a change
            # heard, and the changes heard are applied after these
            now = self.clock()
            present = [(aid, True, now) for aid in self.alive_now()]
            self._live.extendleft(reversed(present))
        lsub = None
        mission = getattr(self.checker, "mission_id", None)
        if getattr(self.checker, "leader_references", None) and mission is not None:
            # leaders mode: the leaders' stream itself is judged against the plan
            from firmware_sim.leader_wire import mission_leaders_key

            lsub = self.session.declare_subscriber(
                mission_leaders_key(self.fleet, mission),
                lambda s: self._leader_inbox.append((s.payload.to_bytes(), self.clock())),
            )
        pub = self.session.declare_publisher(wire.violations_key(self.fleet))
        try:
            while True:
                now = self.clock()
                self.step(now, pub)
                if on_tick is not None:
                    on_tick(self.checker, now)
                if now >= until_unix_s or (stop is not None and stop.is_set()):
                    break
                self.sleep(min(poll_s, max(0.0, until_unix_s - now)))
            self.step(self.clock(), pub, flush=True)
        finally:
            for entity in (sub, bsub, live, pub, lsub):
                if entity is not None:
                    with contextlib.suppress(zenoh.ZError):
                        entity.undeclare()
        return self.report()

    def report(self) -> dict[str, Any]:
        """The checker's report (:meth:`TelemetryChecker.report`) with ``checking``: how far
        behind the fleet it judged and the lowest sample rate of an agent
        (:meth:`CheckingStats.report`)."""
        report = self.checker.report()
        report["checking"] = self.stats.report()
        return report

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if len(self._inbox) >= MAX_INBOX:  # a flood: bounded memory, counted
            self.overflow += 1
            return
        self._inbox.append((str(sample.key_expr), sample.payload.to_bytes(), self.clock()))

    def _on_live(self, sample: zenoh.Sample) -> None:
        try:
            aid = wire.agent_from_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        self._live.append((aid, sample.kind == zenoh.SampleKind.PUT, self.clock()))

    def step(self, now: float, pub: Any = None, flush: bool = False) -> list[wire.Violation]:
        """Drain the inbox, check what may be checked (every held batch when flush), judge
        silence; returns the new violations."""
        if self.watch_router:
            try:
                connected = bool(list(self.session.info.routers_zid())) or (
                    bool(list(self.session.info.peers_zid()))
                )
            except zenoh.ZError:
                connected = False
            self.checker.set_connected(connected, now)
        while self._live:
            aid, up, t = self._live.popleft()
            if up:
                self.checker.agent_alive(aid, t)
            else:
                self.checker.agent_gone(aid, t)
        overflow = self.overflow
        self.checker.note_overload(overflow - self._overflow_noted)
        self._overflow_noted = overflow
        batch: list[wire.TelemetrySample] = []
        received: list[float] = []
        fresh: list[tuple[str, wire.TelemetryColumns, float]] = []
        while self._inbox:
            key, data, rx = self._inbox.popleft()
            if key.count("/") == 4 and key.split("/", 3)[2] == "batches":
                self._take_batch(key, data, rx, fresh)
                continue
            try:
                key_agent = wire.agent_from_key(key)
            except wire.KeyExprError:
                self.malformed += 1
                continue
            if not self.checker.knows(key_agent):
                continue  # not the mission's: refused (counted) before its body is parsed
            try:
                msg = wire.parse_agent_message(data)
            except wire.WireFormatError:
                self.malformed += 1
                continue
            if msg.agent_id != key_agent:
                # an agent speaks only on its own key: a body naming another agent is refused,
                # whoever sent it (issue 15: a sample on a04's key naming a03 was taken as a03)
                self.checker.note_misaddressed(key_agent, msg.agent_id, rx)
                continue
            if isinstance(msg, wire.MapRejected):
                self.checker.note_rejection(msg)
            elif msg.dim == self.checker.limits.dim:
                batch.append(msg)
                received.append(rx)
        # one check per instant, in time order: the batches of one instant together (a drain
        # that holds several ticks of the fleet, after a stall, is checked tick by tick at a
        # cost linear in its size), then the single samples with the last
        groups: list[tuple[list[wire.TelemetryColumns], list[float | np.ndarray]]] = []
        t_group = -math.inf
        for t, rx, cols in self._release(fresh, now, flush):
            if not groups or t - t_group > INSTANT_S:
                groups.append(([], []))
                t_group = t
            groups[-1][0].append(cols)
            groups[-1][1].append(rx)
        if batch:
            if not groups:
                groups.append(([], []))
            groups[-1][0].append(wire.TelemetryColumns.from_samples(batch))
            groups[-1][1].append(np.asarray(received, dtype=float))
        new: list[wire.Violation] = []
        for parts, parts_rx in groups or [([], [])]:
            new += self.checker.check_batches(parts, parts_rx)
            checked = self.clock()
            for cols in parts:
                self.stats.add(cols, checked)
        if self._leader_inbox:
            from firmware_sim.leader_wire import parse_leader_state

            while self._leader_inbox:
                data, rx = self._leader_inbox.popleft()
                try:
                    state = parse_leader_state(data)
                except ValueError:
                    self.malformed += 1
                    continue
                new += self.checker.check_leader_state(state, rx)
        # silence is judged from arrivals: a batch still held arrived, so its agents are not
        # silent; judged as of the oldest arrival held (at most hold_s late)
        held_rx = min((h[1] for h in self._held), default=now)
        new += self.checker.check_silence(min(now, held_rx))

        for v in new:
            log.warning("violation: %s %s: %s", v.check, ",".join(v.agents), v.message)
            if pub is not None and self.publish_violations:
                pub.put(wire.build_violation(v))
            if self.on_violation is not None:
                self.on_violation(v)
        return new

    def _release(
        self,
        fresh: list[tuple[str, wire.TelemetryColumns, float]],
        now: float,
        flush: bool = False,
    ) -> list[tuple[float, float, wire.TelemetryColumns]]:
        """The batches to check now, oldest first: of the held ones and fresh (identity,
        columns, receive time s), those at or before the watermark and those that waited
        hold_s (now: s, the monitor's clock); all of them when flush."""
        for identity, cols, rx in fresh:
            t = float(np.max(cols.t_unix_s))
            old = self._sources.get(identity)
            self._sources[identity] = (t if old is None else max(old[0], t), rx)
            self._held.append((t, rx, cols))
        if not self._held:
            return []
        if self.hold_s <= 0.0 or flush:
            everything, self._held = self._held, []
            return sorted(everything, key=lambda h: h[0])
        live = [t for t, last in self._sources.values() if now - last <= self.hold_s]
        mark = min(live) if live else float("inf")
        out: list[tuple[float, float, wire.TelemetryColumns]] = []
        keep: list[tuple[float, float, wire.TelemetryColumns]] = []
        for h in self._held:  # at the watermark, or waited long enough
            (out if h[0] <= mark or now - h[1] >= self.hold_s else keep).append(h)
        if len(keep) > MAX_HELD:  # bounded: the oldest go now
            keep.sort(key=lambda h: h[0])
            out.extend(keep[: len(keep) - MAX_HELD])
            keep = keep[len(keep) - MAX_HELD :]
        self._held = keep
        if len(self._sources) > 4 * len(live) + 64:  # forget identities long silent
            self._sources = {
                k: v for k, v in self._sources.items() if now - v[1] <= 10.0 * self.hold_s
            }
        return sorted(out, key=lambda h: h[0])

    def _take_batch(
        self,
        key: str,
        data: bytes,
        rx: float,
        fresh: list[tuple[str, wire.TelemetryColumns, float]],
    ) -> None:
        """Parse one telemetry batch (received at rx, s) and keep the samples its key's
        identity may report (the roster's binding); refusals are counted as misaddressed."""
        try:
            identity = wire.identity_from_batch_key(key)
        except wire.KeyExprError:
            self.malformed += 1
            return
        allowed = None
        if self.roster is not None:
            allowed = self.roster.get(identity)
            if allowed is None:  # no enrolled agent identity of that name: nothing it says counts
                self.checker.note_misaddressed(identity, "(batch)", rx)
                return
        try:
            cols = wire.parse_telemetry_batch(data)
        except wire.WireFormatError:
            self.malformed += 1
            return
        if cols.identity != identity:
            self.checker.note_misaddressed(identity, f"(batch of {cols.identity})", rx)
            return
        if allowed is not None:
            ids = cols.agent_ids
            known = self._bound.get(identity)
            if known is not None and known is ids:  # the same header as before: checked
                mine = [True]
            else:
                mine = [a in allowed for a in ids]
                if all(mine):
                    self._bound[identity] = ids
            if not all(mine):
                for a, ok in zip(ids, mine, strict=True):
                    if not ok:
                        self.checker.note_misaddressed(identity, a, rx)
                cols = cols.take([i for i, ok in enumerate(mine) if ok])
        if len(cols) and cols.dim == self.checker.limits.dim:
            fresh.append((identity, cols, rx))


def agent_roster(identities: Any) -> dict[str, frozenset[str]]:
    """Each agent identity's name and its agents, from
    :meth:`service.zenoh_security.FleetPki.roster` (identities of other roles are left out)."""
    return {i.name: frozenset(i.agents) for i in identities if i.role == "agent"}


def load_agent_roster(path: Any) -> dict[str, frozenset[str]]:
    """:func:`agent_roster` of an enrolled.json file (``{"identities": [{"name", "role",
    "agents", ...}]}``); raises ValueError naming the file and the field."""
    import json
    from pathlib import Path

    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        entries = doc["identities"]
        return {
            str(e["name"]): frozenset(str(a) for a in e.get("agents", ()))
            for e in entries
            if e.get("role") == "agent"
        }
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(
            f"{p}: not a roster ({type(exc).__name__}: {exc}); give the enrolled.json of the "
            "fleet's data dir (<data dir>/zenoh/enrolled.json)"
        ) from None
