"""Listeners a demo (or a test) opens on a fleet's router to follow a flight from outside.

Each is a :class:`FleetListener`: one Zenoh client session, the subscriptions it declared, a lock
for what the callbacks collect, and :meth:`FleetListener.close` that undeclares them all.

- :class:`AliveWatch`: which agents are alive (liveliness tokens) and the violations published.
- :class:`TelemetryRecorder`: every agent's telemetry at a reduced rate (for the flight figure),
  as one JSON line per sample whether it came alone or in a telemetry batch.
- :class:`SettleWatch`: every agent's latest telemetry, to tell when vehicles hold their
  references (the MAVLink demo's take-off).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from firmware_sim import wire, zlink
from firmware_sim.zenoh_tls import ZenohCredentials


class FleetListener:
    """A client session on a fleet's router and the subscriptions declared on it.

    endpoint: the router; fleet: the fleet name; credentials: the listener's identity on a
    secured bus (a checker's: :attr:`service.commands.demo_harness.DemoRun.checker_credentials`),
    None on an insecure one; connect_timeout_s: how long to keep retrying the router, s.
    """

    def __init__(
        self,
        endpoint: str,
        fleet: str,
        *,
        credentials: ZenohCredentials | None = None,
        connect_timeout_s: float = 10.0,
    ) -> None:
        self.fleet = fleet
        self.session = zlink.open_client(
            [endpoint], credentials=credentials, retry_for_s=connect_timeout_s
        )
        self._lock = threading.Lock()
        self._subs: list[Any] = []

    def _subscribe(self, key: str, callback: Callable[[Any], None]) -> None:
        self._subs.append(self.session.declare_subscriber(key, callback))

    def _subscribe_telemetry(
        self, on_sample: Callable[[wire.TelemetrySample, bytes | None], None]
    ) -> None:
        """Call on_sample(sample, payload) under the lock for every agent's telemetry sample,
        from an agent's own key (payload: its message) or from a telemetry batch (payload
        None: :func:`firmware_sim.wire.build_telemetry` gives the same sample's message);
        other agent messages and malformed payloads are skipped."""

        def callback(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            try:
                msg = wire.parse_agent_message(payload)
            except wire.WireFormatError:
                return
            if isinstance(msg, wire.TelemetrySample):
                with self._lock:
                    on_sample(msg, payload)

        def on_batch(sample: Any) -> None:
            try:
                cols = wire.parse_telemetry_batch(sample.payload.to_bytes())
            except wire.WireFormatError:
                return
            samples = cols.samples()
            with self._lock:
                for s in samples:
                    on_sample(s, None)

        self._subscribe(wire.all_telemetry_key(self.fleet), callback)
        self._subscribe(wire.all_batches_key(self.fleet), on_batch)

    def close(self) -> None:
        """Undeclare every subscription and close the session."""
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self.session.close()


class AliveWatch(FleetListener):
    """Counts live agents (liveliness) and collects the violations published on the fleet."""

    def __init__(
        self, endpoint: str, fleet: str, *, credentials: ZenohCredentials | None = None
    ) -> None:
        super().__init__(endpoint, fleet, credentials=credentials)
        self.alive: set[str] = set()
        self.violations: list[wire.Violation] = []

        def on_live(sample: Any) -> None:
            aid = wire.agent_from_key(str(sample.key_expr))
            with self._lock:
                if "PUT" in str(sample.kind):
                    self.alive.add(aid)
                else:
                    self.alive.discard(aid)

        def on_violation(sample: Any) -> None:
            v = wire.parse_violation(sample.payload.to_bytes())
            with self._lock:
                self.violations.append(v)

        self._subs.append(
            self.session.liveliness().declare_subscriber(
                wire.all_alive_key(fleet), on_live, history=True
            )
        )
        self._subscribe(wire.violations_key(fleet), on_violation)

    def count(self) -> int:
        """Agents alive now."""
        with self._lock:
            return len(self.alive)

    def wait_alive(self, n: int, timeout_s: float) -> bool:
        """Wait (at most timeout_s, s) until at least n agents are alive; True if they are."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.count() >= n:
                return True
            time.sleep(0.05)
        return self.count() >= n


class TelemetryRecorder(FleetListener):
    """Keeps every agent's telemetry at a reduced rate (for the flight figure).

    every_s: keep one sample per agent per this many seconds of the agent's clock, s.
    """

    def __init__(
        self,
        endpoint: str,
        fleet: str,
        every_s: float = 0.1,
        *,
        credentials: ZenohCredentials | None = None,
    ) -> None:
        super().__init__(endpoint, fleet, credentials=credentials)
        self.every_s = every_s
        self.lines: list[bytes] = []
        self._last: dict[str, float] = {}
        self._subscribe_telemetry(self._keep)

    def _keep(self, msg: wire.TelemetrySample, payload: bytes | None) -> None:
        if msg.t_unix_s - self._last.get(msg.agent_id, -math.inf) >= self.every_s:
            self._last[msg.agent_id] = msg.t_unix_s
            # one JSON line per sample, whether it came alone or in a batch
            self.lines.append(wire.build_telemetry(msg) if payload is None else payload)

    def snapshot(self) -> list[bytes]:
        """A copy, taken under the lock, of the samples kept so far: one telemetry message
        (:func:`firmware_sim.wire.build_telemetry`'s JSON, no newline) per sample, in arrival
        order; the recorder keeps recording into its own list."""
        with self._lock:
            return list(self.lines)

    def write(self, path: Path) -> int:
        """Write the kept samples (:meth:`snapshot`) as JSON lines; returns how many."""
        lines = self.snapshot()
        path.write_bytes(b"\n".join(lines) + (b"\n" if lines else b""))
        return len(lines)


class SettleWatch(FleetListener):
    """The latest telemetry of each agent, to tell when every vehicle holds its reference."""

    def __init__(
        self, endpoint: str, fleet: str, *, credentials: ZenohCredentials | None = None
    ) -> None:
        super().__init__(endpoint, fleet, credentials=credentials)
        self.latest: dict[str, wire.TelemetrySample] = {}
        self._subscribe_telemetry(self._keep)

    def _keep(self, msg: wire.TelemetrySample, payload: bytes | None) -> None:
        self.latest[msg.agent_id] = msg

    def settled(
        self, references: dict[str, Any], tolerance_m: float, speed_mps: float = 0.05
    ) -> list[str]:
        """The agents (of references: id -> X_i, m) holding their reference position: idle,
        within tolerance_m (m) of it, slower than speed_mps (m/s)."""
        with self._lock:
            latest = dict(self.latest)
        ok = []
        for aid, ref in references.items():
            s = latest.get(aid)
            if s is None or s.state != wire.STATE_IDLE:
                continue
            speed = sum(v * v for v in s.velocity) ** 0.5
            if math.dist(s.position, ref) <= tolerance_m and speed <= speed_mps:
                ok.append(aid)
        return ok

    def wait_settled(
        self, references: dict[str, Any], tolerance_m: float, timeout_s: float
    ) -> list[str]:
        """Wait (at most timeout_s, s) until every agent holds its reference position; returns
        the ones that do not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if len(self.settled(references, tolerance_m)) == len(references):
                return []
            time.sleep(0.1)
        done = set(self.settled(references, tolerance_m))
        return [a for a in references if a not in done]
