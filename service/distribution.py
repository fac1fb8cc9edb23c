"""Server-side Zenoh: the router, the signing key, map publishing and the map queryable.

By default the fleet server *is* the fleet's Zenoh router: :class:`Distributor` opens a
pure-Python session in router mode listening on ``tcp/127.0.0.1:7447`` (multicast scouting off),
so nothing else must be installed.  For fleets that span machines, set ``connect`` to external
routers instead: the server then opens a client session to them and hosts no router.

Maps are signed with the server's Ed25519 key, generated on first run and kept in the data dir
(``fleet_ed25519.key``, mode 0600; the public half in ``fleet_ed25519.pub``, which agents are
given); each envelope (``firmware_sim.wire``, version 2) carries the body's bytes as sent and
a detached signature over exactly those bytes.  :meth:`Distributor.publish` is what
``POST /missions/{id}/start`` calls; :meth:`Distributor.withdraw` is what abort calls (a
withdraw is signed the same way).  A queryable on
``fleet/<fleet>/missions/*/map`` serves each mission's newest envelope, so a late agent gets the
current map at once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import (
    Encoding,
    NoEncryption,
    PrivateFormat,
    load_pem_private_key,
)

from firmware_sim import wire, zlink
from firmware_sim.motion_map import MapFormatError, MotionMap
from service.schemas.plan import PlanDocument
from service.time_service import declare_time_queryable

if TYPE_CHECKING:
    from service.checker import AgentNotReady
    from service.storage import ServedMap, ServedMission

log = logging.getLogger("continuum_fleet.distribution")

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
"""Where the hosted router listens by default."""

KEY_FILE = "fleet_ed25519.key"
"""The signing key's file name in the data dir (PKCS#8 PEM, mode 0600)."""

PUBLIC_KEY_FILE = "fleet_ed25519.pub"
"""The public key's file name in the data dir (base64 of the raw 32 bytes, one line)."""

AGENT_ID_PREFIX = "a"
"""Agents are named by plan index: ``a00``, ``a01``, ... (as ``fleet agent`` and ``fleet
bridge`` name them), so the server knows a mission's agents before its start."""


def mission_agent_ids(n_agents: int) -> list[str]:
    """The ids of a mission's agents by plan index (n_agents: N, count)."""
    return [f"{AGENT_ID_PREFIX}{i:02d}" for i in range(n_agents)]


class DistributionError(RuntimeError):
    """Publishing failed; the message names the field or setting and the fix."""


class PlanDocumentError(DistributionError, ValueError):
    """A plan document handed to :meth:`Distributor.publish` is malformed."""


@dataclass(frozen=True)
class DistributionSettings:
    """How the server talks Zenoh."""

    data_dir: Path
    """Where the signing key lives (created if missing)."""
    fleet: str = "default"
    """The fleet name: every key starts with ``fleet/<fleet>/``."""
    listen: tuple[str, ...] = DEFAULT_LISTEN
    """Endpoints the hosted router listens on (ignored when :attr:`connect` is set)."""
    connect: tuple[str, ...] = ()
    """External router endpoints; when non-empty, no router is hosted and the server is a
    client of these."""
    validity_margin_s: float = 600.0
    """How long after the map's end its validity lasts, s (agents hold where they are after
    that unless the map is renewed)."""

    def __post_init__(self) -> None:
        wire.check_name(self.fleet, "fleet")
        if not self.connect and not self.listen:
            raise DistributionError(
                "listen: give at least one endpoint to host a router, or set connect to "
                "external routers"
            )
        if not self.validity_margin_s >= 0.0:
            raise DistributionError(
                f"validity_margin_s: must be >= 0 s, got {self.validity_margin_s!r}"
            )


def router_config(listen: Sequence[str] = DEFAULT_LISTEN) -> zenoh.Config:
    """A router-mode session config: listen on the endpoints, multicast scouting off, no delay.

    listen: endpoints such as ``["tcp/127.0.0.1:7447"]``.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([str(e) for e in listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    return conf


def open_router(listen: Sequence[str] = DEFAULT_LISTEN) -> zenoh.Session:
    """Open a pure-Python Zenoh router session; raises :class:`DistributionError` naming the
    endpoint when it cannot listen (for example, the port is taken)."""
    try:
        return zenoh.open(router_config(listen))
    except zenoh.ZError as exc:
        raise DistributionError(
            f"listen: cannot host a Zenoh router on {list(listen)} ({exc}); pick a free port or "
            "connect to an external router instead"
        ) from None


def load_or_create_signing_key(data_dir: Path) -> Ed25519PrivateKey:
    """The server's Ed25519 key from data_dir, generated (and saved, mode 0600) on first run.

    Also (re)writes the public key file :data:`PUBLIC_KEY_FILE` next to it.
    """
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / KEY_FILE
    if path.exists():
        try:
            key = load_pem_private_key(path.read_bytes(), password=None)
        except ValueError:
            raise DistributionError(
                f"{KEY_FILE}: not a PEM private key; move it away to generate a new key "
                "(agents then need the new public key)"
            ) from None
        if not isinstance(key, Ed25519PrivateKey):
            raise DistributionError(f"{KEY_FILE}: expected an Ed25519 key")
    else:
        key = Ed25519PrivateKey.generate()
        pem = key.private_bytes(Encoding.PEM, PrivateFormat.PKCS8, NoEncryption())
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(pem)
        log.info("generated the fleet signing key (key id %s)", wire.key_id(key))
    pub = data_dir / PUBLIC_KEY_FILE
    text = wire.encode_public_key(key) + "\n"
    if not pub.exists() or pub.read_text() != text:
        pub.write_text(text)
    return key


def motion_map_of(plan: PlanDocument) -> MotionMap:
    """The :class:`MotionMap` a plan document carries (its ``motion_map``).

    Raises :class:`PlanDocumentError` naming the field when the map breaks a rule the schema
    does not state (contiguous phases, poses of the right length, a known profile, ...).
    """
    try:
        return MotionMap.from_dict(plan.motion_map.to_wire())
    except MapFormatError as exc:
        raise PlanDocumentError(f"plan.motion_map: {exc}") from None


class ReadinessWatch:
    """The newest telemetry and the liveliness of every agent of the fleet, kept from the
    server's start-up on, so a start can check that the mission's agents are ready.

    Only the raw payload of each agent's newest message is kept (parsed when asked), so the
    cost per telemetry message is one dictionary store.

    session: an open Zenoh session; fleet: the fleet name; clock: wall clock, s since the epoch.
    """

    def __init__(self, session: zenoh.Session, fleet: str, clock: Callable[[], float]) -> None:
        self.clock = clock
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, float]] = {}
        self._last_sample: dict[str, tuple[wire.TelemetrySample, float]] = {}
        self._alive: set[str] = set()
        self._sub = session.declare_subscriber(wire.all_telemetry_key(fleet), self._on_sample)
        self._live = session.liveliness().declare_subscriber(
            wire.all_alive_key(fleet), self._on_live, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            aid = wire.agent_from_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        self._latest[aid] = (sample.payload.to_bytes(), self.clock())

    def _on_live(self, sample: zenoh.Sample) -> None:
        try:
            aid = wire.agent_from_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(aid)
            else:
                self._alive.discard(aid)

    def snapshot(self) -> tuple[dict[str, tuple[wire.TelemetrySample, float]], set[str]]:
        """Each agent's newest telemetry sample with its receive time (s), and the agents
        whose liveliness token is present."""
        raw = dict(self._latest)
        for aid, (data, rx) in raw.items():
            have = self._last_sample.get(aid)
            if have is not None and have[1] >= rx:
                continue
            try:
                msg = wire.parse_agent_message(data)
            except wire.WireFormatError:
                continue
            if isinstance(msg, wire.TelemetrySample):  # a map-rejected notice keeps the last
                self._last_sample[aid] = (msg, rx)
        with self._lock:
            alive = set(self._alive)
        return dict(self._last_sample), alive

    def close(self) -> None:
        """Undeclare the subscriptions."""
        for entity in (self._sub, self._live):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()


@dataclass
class _Mission:
    envelope: bytes
    plan_version: int
    motion_map: MotionMap | None
    start_time_unix_s: float
    valid_until_unix_s: float
    plan_doc: PlanDocument | None = field(default=None, repr=False)


class Distributor:
    """The server's Zenoh side and its mission publisher.

    settings: where to listen or connect, the fleet, the data dir.
    clock: wall clock, s since the Unix epoch.
    private_key: the signing key; default: :func:`load_or_create_signing_key` in the data dir.
    on_publish: called with (mission_id, plan_doc, publish result) after each publish, e.g. to
        start a telemetry checker.

    Use as a context manager, or call :meth:`open` and :meth:`close`.
    """

    def __init__(
        self,
        settings: DistributionSettings,
        *,
        clock: Callable[[], float] = time.time,
        private_key: Ed25519PrivateKey | None = None,
        on_publish: Callable[[str, PlanDocument, dict[str, Any]], None] | None = None,
    ) -> None:
        self.settings = settings
        self.clock = clock
        self.private_key = private_key or load_or_create_signing_key(settings.data_dir)
        self.on_publish = on_publish
        self.session: zenoh.Session | None = None
        self._queryable: Any = None
        self._time_queryable: Any = None
        self._watch: ReadinessWatch | None = None
        self._setpoints: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._missions: dict[str, _Mission] = {}
        self._last_version = 0

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def hosts_router(self) -> bool:
        """True when this process is the fleet's router (no external routers configured)."""
        return not self.settings.connect

    @property
    def endpoints(self) -> tuple[str, ...]:
        """The endpoints agents should connect to."""
        return self.settings.connect or self.settings.listen

    @property
    def public_key_text(self) -> str:
        """The public key agents are given (base64 of the raw 32 bytes)."""
        return wire.encode_public_key(self.private_key)

    def open(self) -> Distributor:
        """Host the router (or connect to the external ones) and declare the map and time
        queryables."""
        if self.session is not None:
            return self
        if self.hosts_router:
            self.session = open_router(self.settings.listen)
        else:
            self.session = zlink.open_client(self.settings.connect, retry_for_s=5.0)
        self._queryable = self.session.declare_queryable(
            wire.all_maps_key(self.settings.fleet), self._on_query
        )
        # the fleet's one clock: agents estimate their offset to this session's clock
        self._time_queryable = declare_time_queryable(self.session, self.settings.fleet, self.clock)
        # from start-up on, so a start's readiness check sees every agent's newest state
        self._watch = ReadinessWatch(self.session, self.settings.fleet, self.clock)
        log.info(
            "zenoh %s on %s, fleet %s, key id %s",
            "router" if self.hosts_router else "client",
            list(self.endpoints),
            self.settings.fleet,
            wire.key_id(self.private_key),
        )
        return self

    def close(self) -> None:
        """Undeclare the queryables and close the session (stops the hosted router)."""
        session, self.session = self.session, None
        if session is None:
            return
        for entity in (self._queryable, self._time_queryable):
            try:
                if entity is not None:
                    entity.undeclare()
            except zenoh.ZError:
                pass
        self._queryable = self._time_queryable = None
        watch, self._watch = self._watch, None
        if watch is not None:
            watch.close()
        session.close()

    def __enter__(self) -> Distributor:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- publishing -----------------------------------------------------------------------

    def _next_version(self) -> int:
        """Strictly increasing, and above any earlier run's: max(last + 1, now in ms)."""
        self._last_version = max(self._last_version + 1, int(self.clock() * 1000.0))
        return self._last_version

    def publish(
        self, mission_id: str, plan_doc: PlanDocument, start_time_unix_s: float
    ) -> dict[str, Any]:
        """Sign and publish a mission's map; the queryable serves it from now on.

        mission_id: the mission's id (one key-expression chunk).
        plan_doc: the plan document (its ``motion_map`` is sent; nothing per agent is).
        start_time_unix_s: the map's t = 0, s since the Unix epoch.
        Returns ``{"fleet", "mission_id", "key_expr", "plan_version", "start_time_unix_s",
        "valid_until_unix_s", "duration_s", "map_bytes", "key_id", "public_key"}``.
        """
        m = motion_map_of(plan_doc)
        start = float(start_time_unix_s)
        until = start + m.duration_s + self.settings.validity_margin_s
        result = self._put(mission_id, m, start, until, plan_doc)
        self._setpoints.pop(mission_id, None)  # its readiness check is over
        if self.on_publish is not None:
            self.on_publish(mission_id, plan_doc, result)
        return result

    def renew(self, mission_id: str, valid_until_unix_s: float) -> dict[str, Any]:
        """Re-sign a mission's map with a later validity end and a new plan version.

        valid_until_unix_s: the new validity end, s since the Unix epoch.
        """
        with self._lock:
            cur = self._missions.get(mission_id)
        if cur is None or cur.motion_map is None:
            raise DistributionError(f"mission_id: {mission_id!r} has no published map to renew")
        return self._put(
            mission_id,
            cur.motion_map,
            cur.start_time_unix_s,
            float(valid_until_unix_s),
            cur.plan_doc,
        )

    def _put(
        self,
        mission_id: str,
        m: MotionMap,
        start: float,
        until: float,
        plan_doc: PlanDocument | None,
    ) -> dict[str, Any]:
        session = self._require_session()
        with self._lock:
            version = self._next_version()
            data = wire.build_map_envelope(
                m,
                fleet=self.settings.fleet,
                mission_id=mission_id,
                plan_version=version,
                start_time_unix_s=start,
                valid_until_unix_s=until,
                private_key=self.private_key,
            )
            self._missions[mission_id] = _Mission(data, version, m, start, until, plan_doc)
        key = wire.map_key(self.settings.fleet, mission_id)
        session.put(key, data)
        log.info(
            "published mission %s, plan version %d, %d bytes, start %.3f, valid until %.3f",
            mission_id,
            version,
            len(data),
            start,
            until,
        )
        return {
            "fleet": self.settings.fleet,
            "mission_id": mission_id,
            "key_expr": key,
            "plan_version": version,
            "start_time_unix_s": start,
            "valid_until_unix_s": until,
            "duration_s": m.duration_s,
            "map_bytes": len(data),
            "key_id": wire.key_id(self.private_key),
            "public_key": self.public_key_text,
        }

    def withdraw(self, mission_id: str) -> dict[str, Any]:
        """Publish a signed withdraw: agents flying the mission hold where they are.

        Returns ``{"fleet", "mission_id", "key_expr", "plan_version", "withdrawn_unix_s"}``.
        """
        session = self._require_session()
        now = float(self.clock())
        with self._lock:
            version = self._next_version()
            data = wire.build_withdraw_envelope(
                fleet=self.settings.fleet,
                mission_id=mission_id,
                plan_version=version,
                issued_unix_s=now,
                private_key=self.private_key,
            )
            self._missions[mission_id] = _Mission(data, version, None, now, now)
        key = wire.map_key(self.settings.fleet, mission_id)
        session.put(key, data)
        log.info("withdrew mission %s with plan version %d", mission_id, version)
        return {
            "fleet": self.settings.fleet,
            "mission_id": mission_id,
            "key_expr": key,
            "plan_version": version,
            "withdrawn_unix_s": now,
        }

    def readiness(
        self, mission_id: str, plan_doc: PlanDocument, *, fresh_s: float = 1.0
    ) -> list[AgentNotReady]:
        """Every agent of the mission a start now could not count on (empty: all ready):
        see :func:`service.checker.readiness_problems`.

        fresh_s: telemetry older than this (s) does not count.
        """
        from firmware_sim.evaluator import evaluate_swarm
        from service.checker import CheckLimits, readiness_problems
        from service.commands.common import reference_positions

        self._require_session()
        assert self._watch is not None
        setpoints = self._setpoints.get(mission_id)
        if setpoints is None:
            X = reference_positions(plan_doc)
            setpoints = evaluate_swarm(motion_map_of(plan_doc), 0.0, X)[0]
            self._setpoints[mission_id] = setpoints
        latest, alive = self._watch.snapshot()
        return readiness_problems(
            mission_agent_ids(len(setpoints)),
            setpoints,
            latest,
            alive,
            mission_id=mission_id,
            now_unix_s=self.clock(),
            budget_m=CheckLimits.from_plan(plan_doc).tracking_limit_m,
            fresh_s=fresh_s,
        )

    def restore(
        self,
        mission_id: str,
        envelope: bytes,
        *,
        plan_version: int,
        start_time_unix_s: float,
        valid_until_unix_s: float,
        plan_doc: PlanDocument | None = None,
    ) -> None:
        """Serve an envelope signed by an earlier run again (a restart): the queryable answers
        with it and it is put once more on the mission's key; later versions stay above it.

        envelope: the signed bytes as published; plan_version: its version;
        start_time_unix_s, valid_until_unix_s: its start and validity end, s since the epoch;
        plan_doc: the mission's plan (None for a withdraw).
        """
        session = self._require_session()
        m = None if plan_doc is None else motion_map_of(plan_doc)
        with self._lock:
            self._last_version = max(self._last_version, int(plan_version))
            self._missions[mission_id] = _Mission(
                bytes(envelope),
                int(plan_version),
                m,
                float(start_time_unix_s),
                float(valid_until_unix_s),
                plan_doc,
            )
        session.put(wire.map_key(self.settings.fleet, mission_id), bytes(envelope))
        log.info("serving mission %s again, plan version %d", mission_id, plan_version)

    def served_map(self, mission_id: str) -> ServedMap | None:
        """What the queryable serves for a mission (to store for a restart), or None."""
        from service.storage import ServedMap

        with self._lock:
            cur = self._missions.get(mission_id)
        if cur is None:
            return None
        return ServedMap(
            mission_id,
            cur.envelope,
            cur.plan_version,
            cur.start_time_unix_s,
            cur.valid_until_unix_s,
            cur.motion_map is None,
        )

    def current_envelope(self, mission_id: str) -> bytes | None:
        """The newest envelope bytes of a mission, or None."""
        with self._lock:
            cur = self._missions.get(mission_id)
        return None if cur is None else cur.envelope

    def _require_session(self) -> zenoh.Session:
        if self.session is None:
            raise DistributionError("Distributor is not open; call open() (or use `with`)")
        return self.session

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            items = [(mid, m.envelope) for mid, m in self._missions.items()]
        for mission_id, data in items:
            key = wire.map_key(self.settings.fleet, mission_id)
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, data)


class ZenohPublisher:
    """The publisher object the REST server's start/abort routes call.

    ``publish(mission_id, plan_doc, start_time_unix_s) -> dict`` and ``withdraw(mission_id)``;
    wraps a :class:`Distributor` (opened on first use, closed by :meth:`close`).  With a
    ``report_sink`` it also runs the telemetry checker for each started mission, on the
    distributor's own session, until the map's end plus ``settle_s``, and hands the final report
    to ``report_sink(mission_id, report)`` (the server stores it for ``GET /missions/{id}/report``).

    settle_s: how long after the map's end the checker keeps watching, s.
    checker_options: extra keyword arguments for :class:`service.checker.TelemetryChecker`.
    report_every_s: how often a flying mission's report so far is stored (``"final": false``,
        ``"checked_until_unix_s"``), s, so that a restarted server resumes it
        (:meth:`resume`).
    """

    def __init__(
        self,
        distributor: Distributor,
        *,
        report_sink: Callable[[str, dict[str, Any]], None] | None = None,
        settle_s: float = 1.0,
        checker_options: dict[str, Any] | None = None,
        report_every_s: float = 1.0,
    ) -> None:
        self.distributor = distributor
        self.report_sink = report_sink
        self.settle_s = float(settle_s)
        self.report_every_s = float(report_every_s)
        self.checker_options = dict(checker_options or {})
        self._checkers: dict[str, tuple[threading.Thread, threading.Event]] = {}
        self._closing = False
        self.reports: dict[str, dict[str, Any]] = {}
        """The final report of each mission checked here."""

    def publish(
        self, mission_id: str, plan_doc: PlanDocument, start_time_unix_s: float
    ) -> dict[str, Any]:
        """See :meth:`Distributor.publish` (start_time_unix_s: s since the Unix epoch)."""
        self.distributor.open()
        if self.report_sink is not None:
            from service.checker import CheckLimits

            CheckLimits.from_plan(plan_doc)  # refuse before publishing if it cannot be checked
        result = self.distributor.publish(mission_id, plan_doc, start_time_unix_s)
        if self.report_sink is not None:
            self._start_checker(mission_id, plan_doc, result)
        return result

    def readiness(
        self, mission_id: str, plan_doc: PlanDocument, *, fresh_s: float = 1.0
    ) -> list[AgentNotReady]:
        """See :meth:`Distributor.readiness` (fresh_s: telemetry age limit, s)."""
        self.distributor.open()
        return self.distributor.readiness(mission_id, plan_doc, fresh_s=fresh_s)

    def served_map(self, mission_id: str) -> ServedMap | None:
        """See :meth:`Distributor.served_map`."""
        return self.distributor.served_map(mission_id)

    def withdraw(self, mission_id: str) -> dict[str, Any]:
        """See :meth:`Distributor.withdraw`; also ends that mission's checker early."""
        self.distributor.open()
        result = self.distributor.withdraw(mission_id)
        entry = self._checkers.get(mission_id)
        if entry is not None:
            entry[1].set()
        return result

    def resume(self, missions: Sequence[ServedMission]) -> None:
        """On start-up: serve every started mission's map and every aborted one's withdraw
        again (as stored by the earlier run), and resume the started missions' checkers from
        their stored reports (the time in between is an outage of the report)."""
        from service.checker import CheckLimits, TelemetryChecker
        from service.storage import ServedMission

        self.distributor.open()
        for sm in missions:
            assert isinstance(sm, ServedMission)
            served, state, plan_doc = sm.served, sm.record.state, sm.plan
            if state in ("started", "aborted"):
                self.distributor.restore(
                    sm.record.id,
                    served.envelope,
                    plan_version=served.plan_version,
                    start_time_unix_s=served.start_unix_s,
                    valid_until_unix_s=served.valid_until_unix_s,
                    plan_doc=plan_doc if state == "started" else None,
                )
            previous = sm.report
            if plan_doc is None or self.report_sink is None or state == "aborted":
                continue
            if previous is not None and previous.get("final", True):
                continue  # its checker finished before the restart
            now = self.distributor.clock()
            gap_start = served.start_unix_s
            if previous is not None:
                gap_start = float(previous.get("checked_until_unix_s", gap_start))
            resume_from = (previous or {}, gap_start, now)
            log.warning(
                "mission %s: taking up its checker after a restart (nothing checked from %.3f "
                "to %.3f)",
                sm.record.id,
                gap_start,
                now,
            )
            if state == "completed":  # it ended while the server was down: finish its report
                checker = TelemetryChecker(
                    CheckLimits.from_plan(plan_doc),
                    mission_id=sm.record.id,
                    start_time_unix_s=served.start_unix_s,
                    **self.checker_options,
                )
                checker.resume(*resume_from)
                report = checker.report() | {"final": True, "plan_version": served.plan_version}
                self.reports[sm.record.id] = report
                self.report_sink(sm.record.id, report)
                continue
            result = {
                "start_time_unix_s": served.start_unix_s,
                "duration_s": plan_doc.duration_s,
                "plan_version": served.plan_version,
            }
            self._start_checker(sm.record.id, plan_doc, result, resume_from=resume_from)

    def _start_checker(
        self,
        mission_id: str,
        plan_doc: PlanDocument,
        result: dict[str, Any],
        resume_from: tuple[dict[str, Any], float, float] | None = None,
    ) -> None:
        from service.checker import CheckLimits, TelemetryChecker
        from service.monitor import Monitor

        old = self._checkers.pop(mission_id, None)
        if old is not None:
            old[1].set()
        checker = TelemetryChecker(
            CheckLimits.from_plan(plan_doc),
            mission_id=mission_id,
            start_time_unix_s=result["start_time_unix_s"],
            **self.checker_options,
        )
        if resume_from is not None:
            checker.resume(*resume_from)
        session = self.distributor.session
        assert session is not None
        monitor = Monitor(
            session,
            self.distributor.settings.fleet,
            checker,
            clock=self.distributor.clock,
            watch_router=not self.distributor.hosts_router,
        )
        stop = threading.Event()
        until = result["start_time_unix_s"] + result["duration_s"] + self.settle_s

        saved_at = [-math.inf]

        def save_so_far(chk: TelemetryChecker, now: float) -> None:
            # the report so far, stored now and then: a restarted server resumes from it
            if self.report_sink is None or now - saved_at[0] < self.report_every_s:
                return
            saved_at[0] = now
            report = chk.report() | {
                "plan_version": result["plan_version"],
                "final": False,
                "checked_until_unix_s": now,
            }
            try:
                self.report_sink(mission_id, report)
            except Exception:
                log.exception("could not store the report so far of mission %s", mission_id)

        def run() -> None:
            try:
                report = monitor.run(until, stop=stop, on_tick=save_so_far)
            except Exception:  # the checker must never take the server down
                log.exception("telemetry checker of mission %s failed", mission_id)
                return
            if stop.is_set() and self._closing:
                # the server is shutting down mid-flight: what was checked so far, to resume
                report["final"] = False
                report["checked_until_unix_s"] = self.distributor.clock()
            else:
                report["final"] = True
            report["plan_version"] = result["plan_version"]
            self.reports[mission_id] = report
            log.info(
                "mission %s checked: %d agents, %d samples, %d violations, lost %s",
                mission_id,
                report["agents_seen"],
                report["samples_checked"],
                len(report["violations"]),
                report["lost_agents"],
            )
            if self.report_sink is not None:
                try:
                    self.report_sink(mission_id, report)
                except Exception:
                    log.exception("could not store the report of mission %s", mission_id)

        thread = threading.Thread(target=run, name=f"checker-{mission_id}", daemon=True)
        self._checkers[mission_id] = (thread, stop)
        thread.start()

    def join_checkers(self, timeout_s: float = 30.0) -> None:
        """Wait (at most timeout_s seconds each) for the running checkers to finish."""
        for thread, _stop in list(self._checkers.values()):
            thread.join(timeout_s)

    def close(self) -> None:
        """Stop the checkers (each writes its report so far, ``"final": false`` for a mission
        still flying, so the next start-up resumes it) and close the distributor."""
        self._closing = True
        for _thread, stop in self._checkers.values():
            stop.set()
        self.join_checkers(5.0)
        self.distributor.close()


# -- fleet serve integration ---------------------------------------------------------------------


def _endpoints(flag: list[str] | None, env: str) -> tuple[str, ...]:
    if flag:
        return tuple(e for f in flag for e in f.split(",") if e.strip())
    text = os.environ.get(env, "")
    return tuple(e.strip() for e in text.split(",") if e.strip())


def publisher_from_args(args: Any, data_dir: Path, db_path: Path) -> ZenohPublisher | None:
    """The ``fleet serve`` publisher from its flags (or ``FLEET_ZENOH_*``), opened; None with
    ``--no-zenoh``.  Reports go into the mission store at db_path."""
    if getattr(args, "no_zenoh", False):
        return None
    listen = _endpoints(getattr(args, "zenoh_listen", None), "FLEET_ZENOH_LISTEN") or DEFAULT_LISTEN
    connect = _endpoints(getattr(args, "zenoh_connect", None), "FLEET_ZENOH_CONNECT")
    fleet = getattr(args, "fleet", None) or os.environ.get("FLEET_FLEET") or "default"
    settings = DistributionSettings(data_dir=data_dir, fleet=fleet, listen=listen, connect=connect)

    def save_report(mission_id: str, report: dict[str, Any]) -> None:
        from service.storage import MissionStore

        store = MissionStore(db_path, clock=time.time)
        try:
            store.save_report(mission_id, report)
        finally:
            store.close()

    sink = None if getattr(args, "no_checker", False) else save_report
    pub = ZenohPublisher(Distributor(settings), report_sink=sink)
    dist = pub.distributor.open()
    print(
        f"fleet serve: zenoh {'router on' if dist.hosts_router else 'client of'} "
        f"{','.join(dist.endpoints)}, fleet {fleet}; agents need --public-key "
        f"{dist.public_key_text} (also in {data_dir / PUBLIC_KEY_FILE})",
        file=sys.stderr,
        flush=True,
    )
    return pub
