"""Server-side Zenoh: the router, the signing key, map publishing and the map queryable.

By default the fleet server *is* the fleet's Zenoh router: :class:`Distributor` opens a
pure-Python session in router mode listening on ``tcp/127.0.0.1:7447`` (multicast scouting off),
so nothing else must be installed.  For fleets that span machines, set ``connect`` to external
routers instead: the server then opens a client session to them and hosts no router.

Maps are signed with the server's Ed25519 key, generated on first run and kept in the data dir
(``fleet_ed25519.key``, mode 0600; the public half in ``fleet_ed25519.pub``, which agents are
given); each envelope (``firmware_sim.wire``, version 2) carries the body's bytes as sent and
a detached signature over exactly those bytes.  :meth:`Distributor.publish` is what
``POST /missions/{id}/start`` calls; :meth:`Distributor.stop` is what pause and abort call (a
signed stop of the held map at a common mission time t_h, flown by every agent as the certified
``plan_stop(map, t_h)``); :meth:`Distributor.withdraw` signs a withdraw the same way.  A
queryable on ``fleet/<fleet>/missions/*/map`` serves each mission's newest map envelope and,
once stopped, its stop (two replies on one key), so a late agent gets both at once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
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
from firmware_sim.zenoh_tls import (
    CredentialsError,
    ZenohCredentials,
    check_insecure_endpoints,
    check_tls_endpoints,
)
from service.schemas.plan import PlanDocument
from service.time_service import declare_time_queryable

if TYPE_CHECKING:
    from service.checker import AgentNotReady
    from service.storage import ServedMap, ServedMission

log = logging.getLogger("continuum_fleet.distribution")

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)
"""The endpoint of a plain router (``--insecure-zenoh``; the library's default)."""
SECURE_LISTEN = ("tls/127.0.0.1:7447",)
"""The endpoint ``fleet serve`` hosts its router on by default: mutual TLS with the ACL."""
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


_MISSION_AGENT = re.compile(re.escape(AGENT_ID_PREFIX) + r"[0-9]{2,6}")
"""The names :func:`mission_agent_ids` gives (up to a million agents)."""

READINESS_AGENTS_KEPT = 10_000
"""How many agents the server's readiness watch keeps the newest telemetry and token of (and
how many identities' newest telemetry batch)."""

READINESS_BATCH_BYTES = 2_000_000
"""The largest telemetry batch the readiness watch keeps, bytes (about 13,000 agents' samples in
2-D): what it holds stays bounded by this times the identities it keeps."""


DEFAULT_REACTION = {"on_violation": "pause", "on_agent_lost": "report", "on_leader_lost": "pause"}
"""A mission's reaction policy unless its start says otherwise: a violation pauses the fleet;
a lost agent is reported only (the others are unaffected); a lost leader (leaders mode, whose
followers fly from its stream) pauses the fleet: the remaining leaders fly the certified stop,
and the followers with them."""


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
    secure: bool = False
    """Close the bus (``fleet serve``'s default): the hosted router listens on ``tls/`` only,
    with mutual TLS under the fleet CA of ``<data_dir>/zenoh`` and its ACL
    (:mod:`service.zenoh_security`); False: a plain router (``--insecure-zenoh``, loopback
    only)."""
    credentials: ZenohCredentials | None = None
    """The server's own identity (role server) when it connects to an external secured router;
    None otherwise."""
    validity_margin_s: float = 600.0
    """How long after the map's end its validity lasts, s (agents hold where they are after
    that unless the map is renewed)."""
    stop_lead_s: float = 0.3
    """How far ahead of now a pause or abort puts its switching time t_h, s: at least the
    fan-out latency (its p99, see docs/benchmarks.md) plus a margin, so every agent holds the
    stop before t_h."""
    reaction_lead_s: float = 0.1
    """The same for a stop the reaction policy publishes on a violation, s: shorter, since
    every 10 ms counts there; still above the fan-out p99 of 16 to 64 agents on loopback
    (10 to 60 ms, docs/benchmarks.md)."""

    def __post_init__(self) -> None:
        wire.check_name(self.fleet, "fleet")
        if not self.connect and not self.listen:
            raise DistributionError(
                "listen: give at least one endpoint to host a router, or set connect to "
                "external routers"
            )
        try:
            if self.connect:
                if self.credentials is None:
                    check_insecure_endpoints(self.connect, "--zenoh-connect")
                else:
                    check_tls_endpoints(self.connect, "--zenoh-connect")
            elif self.secure:
                check_tls_endpoints(self.listen, "--zenoh-listen")
            else:
                check_insecure_endpoints(self.listen, "--zenoh-listen")
        except CredentialsError as exc:
            raise DistributionError(str(exc)) from None
        if not self.validity_margin_s >= 0.0:
            raise DistributionError(
                f"validity_margin_s: must be >= 0 s, got {self.validity_margin_s!r}"
            )
        for name in ("stop_lead_s", "reaction_lead_s"):
            lead = getattr(self, name)
            if not (math.isfinite(lead) and lead > 0.0):
                raise DistributionError(
                    f"{name}: must be a finite lead > 0 s (e.g. 0.3), got {lead!r}"
                )


def router_config(
    listen: Sequence[str] = DEFAULT_LISTEN, security: Mapping[str, str] | None = None
) -> zenoh.Config:
    """A router-mode session config: listen on the endpoints, multicast scouting off, no delay.

    listen: endpoints such as ``["tls/127.0.0.1:7447"]``.
    security: extra config entries (key -> JSON5 value): the TLS listener and the ACL of
        :meth:`service.zenoh_security.FleetPki.router_entries`; None for a plain router.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([str(e) for e in listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    for key, value in (security or {}).items():
        conf.insert_json5(key, value)
    return conf


def open_router(
    listen: Sequence[str] = DEFAULT_LISTEN, security: Mapping[str, str] | None = None
) -> zenoh.Session:
    """Open a pure-Python Zenoh router session; raises :class:`DistributionError` naming the
    endpoint when it cannot listen (for example, the port is taken).

    security: see :func:`router_config`.
    """
    try:
        return zenoh.open(router_config(listen, security))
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
    cost per telemetry message is one dictionary store.  Only agents named as the server names
    a mission's agents (:func:`mission_agent_ids`: ``a`` and 2 to 6 digits) are kept, at most
    :data:`READINESS_AGENTS_KEPT` of them (a flood of invented agents, issue 15, grows nothing
    else; ``ignored`` counts what was left out), and a message whose body names another agent
    than its key is not that agent's.  Telemetry batches (one per agent process and tick) are
    kept the same way, the newest per identity key, and read when asked; with a roster, a
    batch's sample of an agent that is not its identity's is not that agent's state.

    session: an open Zenoh session; fleet: the fleet name; clock: wall clock, s since the epoch;
    roster: each agent identity's name and its agents (None: batches bound to nothing).
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        clock: Callable[[], float],
        roster: Mapping[str, frozenset[str]] | None = None,
    ) -> None:
        self.clock = clock
        self.roster = roster
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, float]] = {}
        self._batches: dict[str, tuple[bytes, float]] = {}
        self._batch_seen: dict[str, float] = {}
        self._last_sample: dict[str, tuple[wire.TelemetrySample, float]] = {}
        self._alive: set[str] = set()
        self.ignored = 0
        """Telemetry messages and tokens of agents left out (not a mission agent's name, or
        beyond :data:`READINESS_AGENTS_KEPT`)."""
        self._sub = session.declare_subscriber(wire.all_telemetry_key(fleet), self._on_sample)
        self._bsub = session.declare_subscriber(wire.all_batches_key(fleet), self._on_batch)
        self._live = session.liveliness().declare_subscriber(
            wire.all_alive_key(fleet), self._on_live, history=True
        )

    def _kept(self, aid: str, have: Any) -> bool:
        """Whether aid is an agent this watch keeps (have: what it keeps already)."""
        ok = _MISSION_AGENT.fullmatch(aid) is not None and (
            aid in have or len(have) < READINESS_AGENTS_KEPT
        )
        if not ok:
            self.ignored += 1
        return ok

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            aid = wire.agent_from_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        if self._kept(aid, self._latest):
            self._latest[aid] = (sample.payload.to_bytes(), self.clock())

    def _on_batch(self, sample: zenoh.Sample) -> None:
        try:
            identity = wire.identity_from_batch_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        if self.roster is not None and identity not in self.roster:
            self.ignored += 1
            return
        data = sample.payload.to_bytes()
        if len(data) > READINESS_BATCH_BYTES:
            self.ignored += 1
            return
        if identity in self._batches or len(self._batches) < READINESS_AGENTS_KEPT:
            self._batches[identity] = (data, self.clock())
        else:
            self.ignored += 1

    def _on_live(self, sample: zenoh.Sample) -> None:
        try:
            aid = wire.agent_from_key(str(sample.key_expr))
        except wire.KeyExprError:
            return
        with self._lock:
            if sample.kind != zenoh.SampleKind.PUT:
                self._alive.discard(aid)
            elif self._kept(aid, self._alive):
                self._alive.add(aid)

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
            # a map-rejected notice keeps the last; a body naming another agent is not aid's
            if isinstance(msg, wire.TelemetrySample) and msg.agent_id == aid:
                self._last_sample[aid] = (msg, rx)
        for identity, (data, rx) in dict(self._batches).items():
            if self._batch_seen.get(identity, -math.inf) >= rx:
                continue
            self._batch_seen[identity] = rx
            try:
                cols = wire.parse_telemetry_batch(data)
            except wire.WireFormatError:
                continue
            if cols.identity != identity:
                continue
            allowed = None if self.roster is None else self.roster.get(identity, frozenset())
            for i, aid in enumerate(cols.agent_ids):
                if allowed is not None and aid not in allowed:
                    continue  # not this identity's agent
                have = self._last_sample.get(aid)
                if have is not None and have[1] >= rx:
                    continue
                if not self._kept(aid, self._last_sample):
                    continue
                self._last_sample[aid] = (cols.sample(i), rx)
        with self._lock:
            alive = set(self._alive)
        return dict(self._last_sample), alive

    def alive(self) -> set[str]:
        """The agents whose liveliness token is present (of those this watch keeps: at most
        :data:`READINESS_AGENTS_KEPT`, named as mission agents are)."""
        with self._lock:
            return set(self._alive)

    def close(self) -> None:
        """Undeclare the subscriptions."""
        for entity in (self._sub, self._bsub, self._live):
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
    stop: bytes | None = None
    """The signed stop of this map (a paused or aborted mission), or None."""
    stop_t_h_s: float | None = None
    """Its switching time t_h, s of mission time."""
    stop_kind: str | None = None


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
        self.roster: dict[str, frozenset[str]] | None = None
        """Each enrolled agent identity's agents, read at :meth:`open` on a closed bus (the
        checker binds a telemetry batch's samples to them); None: bound to nothing."""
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
        self.roster = None
        if self.settings.secure:
            from service.monitor import agent_roster
            from service.zenoh_security import FleetPki

            # the enrolled agent identities: a batch's samples are bound to its identity's
            # agents (None on an open bus, or without a roster here: bound to nothing)
            self.roster = agent_roster(FleetPki(self.settings.data_dir).roster()) or None
        if self.hosts_router:
            security = None
            if self.settings.secure:
                from service.zenoh_security import FleetPki

                pki = FleetPki(self.settings.data_dir)
                security = pki.router_entries(self.settings.fleet, self.settings.listen)
            self.session = open_router(self.settings.listen, security)
        else:
            self.session = zlink.open_client(
                self.settings.connect, credentials=self.settings.credentials, retry_for_s=5.0
            )
        self._queryable = self.session.declare_queryable(
            wire.all_maps_key(self.settings.fleet), self._on_query
        )
        # the fleet's one clock: agents estimate their offset to this session's clock
        self._time_queryable = declare_time_queryable(self.session, self.settings.fleet, self.clock)
        # from start-up on, so a start's readiness check sees every agent's newest state
        self._watch = ReadinessWatch(
            self.session, self.settings.fleet, self.clock, roster=self.roster
        )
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
        if cur.stop is not None:
            # a renewed map would be a new version its stop does not name: agents would fly on
            raise DistributionError(
                f"mission_id: {mission_id!r} is stopped ({cur.stop_kind}); a stopped mission's "
                "map is not renewed"
            )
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
        leaders = None if plan_doc is None else plan_doc.leaders
        if leaders is not None:  # leaders mode: the followers' brief, of the same version
            from firmware_sim.leader_wire import LeaderBrief, brief_key, build_brief

            brief = build_brief(
                LeaderBrief(
                    fleet=self.settings.fleet,
                    mission_id=mission_id,
                    plan_version=version,
                    start_time_unix_s=start,
                    valid_until_unix_s=until,
                    leader_references=tuple(tuple(r) for r in leaders.references),
                    horizon_s=leaders.horizon_s,
                    stream_period_s=leaders.stream_period_s,
                    follower_budget_m=leaders.follower_budget_m,
                ),
                self.private_key,
            )
            session.put(brief_key(self.settings.fleet, mission_id), brief)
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

    def stop(self, mission_id: str, kind: str, *, lead_s: float | None = None) -> dict[str, Any]:
        """Publish a signed stop (``"pause"`` or ``"abort"``) of the mission's held map: every
        agent switches at the common mission time t_h = now + lead_s - start to the
        certified stop ``plan_stop(map, t_h)``, comes to rest on its path, and holds.

        lead_s: how far ahead of now t_h is, s (default ``stop_lead_s``).

        A second stop of the same map (a pause, then an abort) is published with the new kind
        and a new version but keeps the earlier t_h, as the agents do.
        Returns ``{"fleet", "mission_id", "key_expr", "kind", "plan_version",
        "stops_plan_version", "t_h_s", "t_h_unix_s", "issued_unix_s", "t_rest_s",
        "t_rest_unix_s", "stop_kind", "rest_pose", "stop_bytes"}`` (times: t_h_s and t_rest_s
        s of mission time, the others s since the Unix epoch; rest_pose the containment box's
        pose at rest: center m, yaw rad, scale).
        Raises :class:`DistributionError` naming mission_id when it has no published map.
        """
        from firmware_sim.stop import plan_stop, stop_pose

        session = self._require_session()
        now = float(self.clock())
        with self._lock:
            cur = self._missions.get(mission_id)
            if cur is None or cur.motion_map is None:
                raise DistributionError(
                    f"mission_id: {mission_id!r} has no published map to stop; start it first"
                )
            lead = self.settings.stop_lead_s if lead_s is None else float(lead_s)
            t_h = now + lead - cur.start_time_unix_s
            if cur.stop_t_h_s is not None:
                t_h = min(t_h, cur.stop_t_h_s)
            version = self._next_version()
            data = wire.build_stop_envelope(
                kind=kind,
                fleet=self.settings.fleet,
                mission_id=mission_id,
                plan_version=version,
                stops_plan_version=cur.plan_version,
                t_h_s=t_h,
                issued_unix_s=now,
                private_key=self.private_key,
            )
            cur.stop, cur.stop_t_h_s, cur.stop_kind = data, t_h, kind
            m, start, map_version = cur.motion_map, cur.start_time_unix_s, cur.plan_version
        key = wire.map_key(self.settings.fleet, mission_id)
        session.put(key, data)
        stop = plan_stop(m, t_h)
        log.info(
            "%s of mission %s (map version %d) published as version %d: t_h = %.3f s, at rest "
            "at t = %.3f s",
            kind,
            mission_id,
            map_version,
            version,
            t_h,
            stop.t_rest_s,
        )
        return {
            "fleet": self.settings.fleet,
            "mission_id": mission_id,
            "key_expr": key,
            "kind": kind,
            "plan_version": version,
            "stops_plan_version": map_version,
            "t_h_s": t_h,
            "t_h_unix_s": start + t_h,
            "issued_unix_s": now,
            "t_rest_s": stop.t_rest_s,
            "t_rest_unix_s": start + stop.t_rest_s,
            "stop_kind": stop.kind,
            "rest_pose": stop_pose(m, t_h).to_dict(),
            "stop_bytes": len(data),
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

    def alive_agents(self) -> set[str]:
        """The agents whose liveliness token is present, as the server's watch holds them
        (:meth:`ReadinessWatch.alive`)."""
        self._require_session()
        assert self._watch is not None
        return self._watch.alive()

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
        stop: bytes | None = None,
        stop_t_h_s: float | None = None,
    ) -> None:
        """Serve an envelope signed by an earlier run again (a restart): the queryable answers
        with it and it is put once more on the mission's key; later versions stay above it.

        envelope: the signed bytes as published; plan_version: its version;
        start_time_unix_s, valid_until_unix_s: its start and validity end, s since the epoch;
        plan_doc: the mission's plan (None for a withdraw);
        stop: the map's signed stop, if it was stopped (served and put after the map);
        stop_t_h_s: that stop's switching time t_h, s of mission time.
        """
        session = self._require_session()
        m = None if plan_doc is None else motion_map_of(plan_doc)
        opened = (
            None if stop is None else wire.open_stop_envelope(stop, self.private_key.public_key())
        )
        with self._lock:
            self._last_version = max(self._last_version, int(plan_version))
            if opened is not None:
                self._last_version = max(self._last_version, opened.plan_version)
            self._missions[mission_id] = _Mission(
                bytes(envelope),
                int(plan_version),
                m,
                float(start_time_unix_s),
                float(valid_until_unix_s),
                plan_doc,
                None if stop is None else bytes(stop),
                None if stop_t_h_s is None else float(stop_t_h_s),
                None if opened is None else opened.kind,
            )
        key = wire.map_key(self.settings.fleet, mission_id)
        session.put(key, bytes(envelope))
        if stop is not None:
            session.put(key, bytes(stop))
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
            cur.stop,
            cur.stop_t_h_s,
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
            items = [(mid, m.envelope, m.stop) for mid, m in self._missions.items()]
        for mission_id, data, stop in items:
            key = wire.map_key(self.settings.fleet, mission_id)
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, data)
                if stop is not None:  # after its map, on the same key
                    query.reply(key, stop)


REPORT_DUTY = 0.05
"""The largest share of the time the reports so far of a mission may take to store."""


class _LatestWriter:
    """Stores a mission's reports so far from a thread of its own, the newest only: the JSON
    encoding and the SQLite write (about 75 ms at 10,000 agents) off the checker's loop, whose
    lag they would otherwise add to every second.

    The encoding still holds the interpreter's lock while it runs (json's C encoder does), so
    :meth:`due` keeps the writer's share of the time small: a report so far is due once
    :data:`REPORT_DUTY` ^-1 times the last one's cost has passed (at 10,000 agents a 1.4 MB
    report costs 0.1 to 0.15 s: one every 2 to 3 s instead of every second).

    sink: ``report_sink(mission_id, report)``; mission_id: the mission; clock: s (monotonic
    enough to time a store).
    """

    def __init__(
        self,
        sink: Callable[[str, dict[str, Any]], None],
        mission_id: str,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._sink = sink
        self._mission_id = mission_id
        self._clock = clock
        self.cost_s = 0.0
        """How long the last store took, s (encoding and writing)."""
        self._pending: dict[str, Any] | None = None
        self._closed = False
        self._cv = threading.Condition()
        self._thread = threading.Thread(
            target=self._run, name=f"report-writer-{mission_id[:8]}", daemon=True
        )
        self._thread.start()

    def due(self, since_last_s: float, every_s: float) -> bool:
        """Whether a report so far is due, since_last_s (s) after the last was submitted:
        every every_s (s), but never more than :data:`REPORT_DUTY` of the time storing."""
        return since_last_s >= max(every_s, self.cost_s / REPORT_DUTY)

    def submit(self, report: dict[str, Any]) -> None:
        """Store report soon (replacing one still waiting)."""
        with self._cv:
            self._pending = report
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                report, self._pending = self._pending, None
            if report is None:
                return
            began = self._clock()
            try:
                self._sink(self._mission_id, report)
                self.cost_s = max(0.0, self._clock() - began)
            except Exception:
                log.exception("could not store the report so far of mission %s", self._mission_id)

    def close(self, timeout_s: float = 30.0) -> None:
        """Store what waits, then stop (at most timeout_s, s)."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout_s)


class ZenohPublisher:
    """The publisher object the REST server's start/abort routes call.

    ``publish(mission_id, plan_doc, start_time_unix_s) -> dict`` and ``withdraw(mission_id)``;
    wraps a :class:`Distributor` (opened on first use, closed by :meth:`close`).  With a
    ``report_sink`` it also runs the telemetry checker for each started mission, on the
    distributor's own session, until the map's end plus ``settle_s``, and hands the final report
    to ``report_sink(mission_id, report)`` (the server stores it for ``GET /missions/{id}/report``).

    settle_s: how long after the map's end the checker keeps watching, s.
    land_window_s: after a map whose ``end`` is ``"land"``, how much longer it watches, at most,
        for every vehicle the autopilot lands (``landing``, then ``landed``), s; it stops as soon
        as every agent it has seen is ``landed``.
    checker_options: extra keyword arguments for :class:`service.checker.TelemetryChecker`.
    report_every_s: how often a flying mission's report so far is stored (``"final": false``,
        ``"checked_until_unix_s"``), s, so that a restarted server resumes it
        (:meth:`resume`); less often when storing it would take more than
        :data:`REPORT_DUTY` of the time (large fleets).
    stop_sink: called as ``stop_sink(mission_id, kind, stop result, served map)`` after the
        reaction policy published a stop, so the server records the mission as paused or
        aborted (as ``POST /missions/{id}/pause`` would).

    The reaction policy of each mission (``publish(..., reaction=...)``): ``on_violation``
    (``report``, ``pause`` or ``abort``) and ``on_agent_lost`` (``report`` or ``pause``).  The
    mission's checker calls it on the first violation (or lost agent); a policy other than
    ``report`` publishes the stop at once, once per mission.
    """

    def __init__(
        self,
        distributor: Distributor,
        *,
        report_sink: Callable[[str, dict[str, Any]], None] | None = None,
        settle_s: float = 1.0,
        checker_options: dict[str, Any] | None = None,
        report_every_s: float = 1.0,
        stop_sink: Callable[[str, str, dict[str, Any], ServedMap | None], None] | None = None,
        land_window_s: float = 30.0,
    ) -> None:
        self.distributor = distributor
        self.land_window_s = float(land_window_s)
        self.stop_sink = stop_sink
        self.report_sink = report_sink
        self.settle_s = float(settle_s)
        self.report_every_s = float(report_every_s)
        self.checker_options = dict(checker_options or {})
        self._checkers: dict[str, tuple[threading.Thread, threading.Event]] = {}
        self._superseded: set[threading.Thread] = set()
        """Checker threads a later plan version's checker replaced (they report to the
        history, not as the mission's report)."""
        self._checker_objs: dict[str, Any] = {}
        self._closing = False
        self.reports: dict[str, dict[str, Any]] = {}
        """The final report of each mission checked here."""
        self._policies: dict[str, dict[str, str]] = {}
        self.reactions: dict[str, list[dict[str, Any]]] = {}
        """What the reaction policy did per mission, one entry per event (see :meth:`_react`):
        ``event``, ``check``, ``agents``, ``policy``, ``detected_unix_s``, ``stop`` (the stop
        published, or None) and ``published_unix_s``."""

    def publish(
        self,
        mission_id: str,
        plan_doc: PlanDocument,
        start_time_unix_s: float,
        *,
        reaction: dict[str, str] | None = None,
    ) -> dict[str, Any]:
        """See :meth:`Distributor.publish` (start_time_unix_s: s since the Unix epoch).

        reaction: the mission's reaction policy, ``{"on_violation": ..., "on_agent_lost":
        ...}`` (default :data:`DEFAULT_REACTION`).
        """
        self.distributor.open()
        self._policies[mission_id] = DEFAULT_REACTION | dict(reaction or {})
        self.reactions.pop(mission_id, None)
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

    def stop(self, mission_id: str, kind: str, *, lead_s: float | None = None) -> dict[str, Any]:
        """See :meth:`Distributor.stop` (kind: ``"pause"`` or ``"abort"``; lead_s: t_h's lead,
        s); the mission's checker judges every sample after t_h against the stop from then
        on, and finishes its report once the fleet is at rest plus ``settle_s``."""
        self.distributor.open()
        result = self.distributor.stop(mission_id, kind, lead_s=lead_s)
        self._checker_stop(mission_id, result["t_h_s"], result["t_rest_unix_s"])
        return result

    def _react(self, mission_id: str, event: str, violation: Any) -> None:
        """The checker's first violation (event ``"violation"``) or lost agent
        (``"agent_lost"``): apply the mission's policy (see the class doc)."""
        detected = self.distributor.clock()
        policy = self._policies.get(mission_id, DEFAULT_REACTION)
        kind = policy[
            {"violation": "on_violation", "leader_lost": "on_leader_lost"}.get(
                event, "on_agent_lost"
            )
        ]
        record: dict[str, Any] = {
            "event": event,
            "check": violation.check,
            "agents": list(violation.agents),
            "policy": kind,
            "detected_unix_s": detected,
        }
        with self.distributor._lock:
            cur = self.distributor._missions.get(mission_id)
            already = cur is not None and cur.stop is not None
        self.reactions.setdefault(mission_id, []).append(record)
        record["stop"] = None
        if kind == "report" or already:  # reported only (or the mission is stopped already)
            return
        result = self.stop(mission_id, kind, lead_s=self.distributor.settings.reaction_lead_s)
        record["published_unix_s"] = self.distributor.clock()  # signed and put by now
        record["stop"] = result
        log.warning(
            "mission %s: %s (%s) -> %s published %.1f ms after detection, t_h = %.3f s",
            mission_id,
            event,
            violation.check,
            kind,
            1000.0 * (self.distributor.clock() - detected),
            result["t_h_s"],
        )
        if self.stop_sink is not None:
            try:
                self.stop_sink(mission_id, kind, result, self.served_map(mission_id))
            except Exception:
                log.exception("mission %s: could not record the %s", mission_id, kind)

    def _checker_stop(self, mission_id: str, t_h_s: float, t_rest_unix_s: float) -> None:
        checker = self._checker_objs.get(mission_id)
        entry = self._checkers.get(mission_id)
        if checker is None or entry is None:
            return
        try:
            checker.stop(t_h_s)
        except Exception:  # the stop is published: judging it must not undo the reply
            log.exception("mission %s: the checker could not take up its stop", mission_id)
        delay = max(0.0, t_rest_unix_s + self.settle_s - self.distributor.clock())
        timer = threading.Timer(delay, entry[1].set)  # the run ends once the fleet rests
        timer.daemon = True
        timer.start()

    def withdraw(self, mission_id: str) -> dict[str, Any]:
        """See :meth:`Distributor.withdraw`; also ends that mission's checker early."""
        self.distributor.open()
        result = self.distributor.withdraw(mission_id)
        entry = self._checkers.get(mission_id)
        if entry is not None:
            entry[1].set()
        return result

    def resume(self, missions: Sequence[ServedMission]) -> None:
        """On start-up: serve every started mission's map, every paused or aborted one's map
        and stop (or an aborted one's withdraw) again (as stored by the earlier run), sign and
        serve a withdraw of every completed mission whose map is still valid, and resume the
        checkers from their stored reports (the time in between is an outage of the report).

        A completed mission's map stays valid ``validity_margin_s`` (600 s) after its end and
        nothing served it after a restart: a recording of it, replayed by a rogue queryable,
        was adopted by a fresh agent.  The withdraw's version is newer than the map's, so an
        agent that hears both holds the withdraw (:class:`firmware_sim.zlink.MapReceiver`)."""
        from service.checker import CheckLimits, TelemetryChecker
        from service.storage import ServedMission

        self.distributor.open()
        for sm in missions:
            assert isinstance(sm, ServedMission)
            served, state, plan_doc = sm.served, sm.record.state, sm.plan
            reaction = (sm.record.publication or {}).get("reaction")
            self._policies[sm.record.id] = DEFAULT_REACTION | dict(reaction or {})
            if state in ("started", "paused", "aborted"):
                self.distributor.restore(
                    sm.record.id,
                    served.envelope,
                    plan_version=served.plan_version,
                    start_time_unix_s=served.start_unix_s,
                    valid_until_unix_s=served.valid_until_unix_s,
                    plan_doc=None if served.withdrawn else plan_doc,
                    stop=served.stop_envelope,
                    stop_t_h_s=served.stop_t_h_s,
                )
            elif (
                state == "completed"
                and not served.withdrawn
                and served.valid_until_unix_s > self.distributor.clock()
            ):
                self.distributor.withdraw(sm.record.id)  # no replay of an ended mission
            previous = sm.report
            if plan_doc is None or served.withdrawn or self.report_sink is None:
                continue
            landing = "landing" in (sm.record.publication or {})
            if state == "aborted" and served.stop_envelope is None and not landing:
                continue  # an old abort's withdraw: nothing flies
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
            if served.stop_t_h_s is not None:
                from firmware_sim.stop import plan_stop

                t_rest = plan_stop(motion_map_of(plan_doc), served.stop_t_h_s).t_rest_s
                self._checker_stop(sm.record.id, served.stop_t_h_s, served.start_unix_s + t_rest)

    def _start_checker(
        self,
        mission_id: str,
        plan_doc: PlanDocument,
        result: dict[str, Any],
        resume_from: tuple[dict[str, Any], float, float] | None = None,
    ) -> None:
        from service.checker import CheckLimits, TelemetryChecker
        from service.commands.common import reference_positions
        from service.monitor import Monitor

        old = self._checkers.pop(mission_id, None)
        if old is not None:
            self._superseded.add(old[0])  # before it can end: it must not report as current
            old[1].set()
        X = reference_positions(plan_doc)
        checker = TelemetryChecker(
            CheckLimits.from_plan(plan_doc),
            mission_id=mission_id,
            start_time_unix_s=result["start_time_unix_s"],
            # so that a stop is judged against plan_stop(map, t_h) (see TelemetryChecker.stop)
            motion_map=motion_map_of(plan_doc),
            references=dict(zip(mission_agent_ids(len(X)), map(tuple, X.tolist()), strict=True)),
            on_reaction=lambda event, v: self._react(mission_id, event, v),
            leaders=frozenset(
                ()
                if plan_doc.leaders is None
                else (mission_agent_ids(len(X))[i] for i in plan_doc.leaders.agents)
            ),
            leader_references=(
                {}
                if plan_doc.leaders is None
                else {
                    k: (mission_agent_ids(len(X))[i], tuple(X[i].tolist()))
                    for k, i in enumerate(plan_doc.leaders.agents)
                }
            ),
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
            roster=self.distributor.roster,
            # the tokens present come from the server's own watch, not from a history query
            # (10,000 tokens at once stalled the router hosted in this process past the
            # agents' 1 s lease); a mission larger than the watch keeps asks for the history
            alive_now=(self.distributor.alive_agents if len(X) <= READINESS_AGENTS_KEPT else None),
        )
        stop = threading.Event()
        map_end = result["start_time_unix_s"] + result["duration_s"] + self.settle_s
        lands = plan_doc.motion_map.end == "land"
        until = map_end + (self.land_window_s if lands else 0.0)

        saved_at = [-math.inf]
        writer = None if self.report_sink is None else _LatestWriter(self.report_sink, mission_id)

        def save_so_far(chk: TelemetryChecker, now: float) -> None:
            if lands and now >= map_end and chk.all_landed():
                stop.set()  # every vehicle is down: the report is complete
            # the report so far, stored now and then: a restarted server resumes from it
            if self.report_sink is None or writer is None:
                return
            if not writer.due(now - saved_at[0], self.report_every_s):
                return
            if threading.current_thread() in self._superseded:
                return  # superseded (see run)
            saved_at[0] = now
            report = chk.report() | {
                "plan_version": result["plan_version"],
                "final": False,
                "checked_until_unix_s": now,
            }
            writer.submit(report)  # stored from the writer's thread, off the checker's loop

        def run() -> None:
            try:
                report = monitor.run(until, stop=stop, on_tick=save_so_far)
            except Exception:  # the checker must never take the server down
                log.exception("telemetry checker of mission %s failed", mission_id)
                return
            finally:
                if writer is not None:
                    writer.close()  # the last report so far is stored before the final one
            if stop.is_set() and self._closing:
                # the server is shutting down mid-flight: what was checked so far, to resume
                report["final"] = False
                report["checked_until_unix_s"] = self.distributor.clock()
            else:
                report["final"] = True
            report["plan_version"] = result["plan_version"]
            if threading.current_thread() in self._superseded:
                self._superseded.discard(threading.current_thread())
                # superseded by the checker of a later plan version (a resume, a replan, a
                # landing), which reports from now on: this one's final report would
                # overwrite it (the store keeps the report up to the hand-over)
                log.info(
                    "mission %s: checker of plan version %d superseded (%d violations)",
                    mission_id,
                    result["plan_version"],
                    len(report["violations"]),
                )
                if self.report_sink is not None:
                    try:  # kept in the mission's history, not as its report
                        self.report_sink(mission_id, report | {"superseded": True})
                    except Exception:
                        log.exception("could not store the superseded report of %s", mission_id)
                return
            if mission_id in self.reactions:
                report["reactions"] = self.reactions[mission_id]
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
        self._checker_objs[mission_id] = checker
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


def publisher_from_args(
    args: Any,
    data_dir: Path,
    db_path: Path,
    *,
    stop_lead_s: float = 0.3,
    reaction_lead_s: float = 0.1,
) -> ZenohPublisher | None:
    """The ``fleet serve`` publisher from its flags (or ``FLEET_ZENOH_*``), opened; None with
    ``--no-zenoh``.  Reports go into the mission store at db_path.

    stop_lead_s: how far ahead of now a pause or abort puts its t_h, s;
    reaction_lead_s: the same for the reaction policy's stops, s.
    """
    if getattr(args, "no_zenoh", False):
        return None
    insecure = getattr(args, "insecure_zenoh", None)
    if insecure is None:
        insecure = os.environ.get("FLEET_ZENOH_INSECURE", "").strip().lower() in ("1", "true")
    listen = _endpoints(getattr(args, "zenoh_listen", None), "FLEET_ZENOH_LISTEN") or (
        DEFAULT_LISTEN if insecure else SECURE_LISTEN
    )
    connect = _endpoints(getattr(args, "zenoh_connect", None), "FLEET_ZENOH_CONNECT")
    fleet = getattr(args, "fleet", None) or os.environ.get("FLEET_FLEET") or "default"
    credentials = None
    creds_dir = getattr(args, "zenoh_credentials", None) or os.environ.get(
        "FLEET_ZENOH_CREDENTIALS"
    )
    if connect and not insecure:
        if not creds_dir:
            raise DistributionError(
                "--zenoh-credentials: the server connects to a secured router "
                "(--zenoh-connect); enroll it where the router's data dir is (fleet enroll "
                "server) and pass that directory, or --insecure-zenoh on loopback"
            )
        try:
            credentials = ZenohCredentials.from_dir(creds_dir)
        except CredentialsError as exc:
            raise DistributionError(str(exc)) from None
    settings = DistributionSettings(
        data_dir=data_dir,
        fleet=fleet,
        listen=listen,
        connect=connect,
        secure=not insecure,
        credentials=credentials,
        stop_lead_s=stop_lead_s,
        reaction_lead_s=reaction_lead_s,
    )
    if insecure:
        from firmware_sim.zenoh_tls import INSECURE_WARNING

        print(f"fleet serve: WARNING: {INSECURE_WARNING}", file=sys.stderr, flush=True)
    elif not connect:
        from service.zenoh_security import FleetPki

        enrolled = FleetPki(data_dir).roster()
        if not enrolled:
            print(
                f"fleet serve: no Zenoh identity enrolled in {data_dir}: no agent can join "
                f"until you run 'fleet enroll agent ... --data-dir {data_dir}' and restart",
                file=sys.stderr,
                flush=True,
            )

    def save_report(mission_id: str, report: dict[str, Any]) -> None:
        from service.storage import MissionStore

        store = MissionStore(db_path, clock=time.time)
        try:
            store.save_report(mission_id, report)
        finally:
            store.close()

    def record_stop(
        mission_id: str, kind: str, result: dict[str, Any], served: ServedMap | None
    ) -> None:
        # the reaction policy's stop is published already: record it as the route would
        from service.storage import MissionStore

        store = MissionStore(db_path, clock=time.time)
        try:
            method = store.pause if kind == "pause" else store.abort
            method(mission_id, publish=lambda _plan: result, served=lambda: served)
            if kind == "abort":  # a 3-D fleet lands, as after the API's abort
                from service.mission_flow import land_after_abort

                landing, why = land_after_abort(
                    store, pub, mission_id, clock=time.time, lead_s=stop_lead_s
                )
                if landing is None and why:
                    log.warning("mission %s holds: %s", mission_id, "; ".join(map(str, why)))
        finally:
            store.close()

    sink = None if getattr(args, "no_checker", False) else save_report
    pub = ZenohPublisher(Distributor(settings), report_sink=sink, stop_sink=record_stop)
    dist = pub.distributor.open()
    print(
        f"fleet serve: zenoh {'router on' if dist.hosts_router else 'client of'} "
        f"{','.join(dist.endpoints)}, fleet {fleet}; agents need --public-key "
        f"{dist.public_key_text} (also in {data_dir / PUBLIC_KEY_FILE})",
        file=sys.stderr,
        flush=True,
    )
    return pub
