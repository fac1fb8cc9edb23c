"""The agent side of Zenoh: the client session and the verified current map.

An agent is a Zenoh *client*: it connects to one or more routers (the fleet server hosts one by
default) and never talks to other agents.  :class:`MapReceiver` keeps the one map the agent may
fly: at start it asks the fleet's queryable for the current map (so an agent that starts or
restarts late gets it at once), then follows the map key expression.  Every envelope is checked
before it is used, in this order: its outer layer (format, version 2), the Ed25519 signature
over the body's bytes as received (under the fleet's public key), and only then the body
itself, the fleet name, the key it arrived on (the map key of the mission it names), and a
plan version strictly newer than the one held and than any withdraw of its mission seen (held
or not: a withdraw is final).  A map is adopted only while its validity window is current on
the receiver's clock: one whose ``valid_until`` has passed is refused as ``expired``, one whose
start lies more than :data:`MAX_START_AHEAD_S` ahead as ``too_early`` (a recorded map of an
ended mission, replayed by a rogue queryable, is never flown).  A refused envelope is logged
and handed to ``on_reject`` (the agent loop publishes it in its telemetry); the map held so far
stays.  The query's replies are verified, then offered oldest version first, so that
whichever order they arrive in the newest wins.

A signed stop (:func:`firmware_sim.wire.build_stop_envelope`: pause or abort, (mission, version,
t_h)) travels on the same key and queryable as maps and withdraws.  It is accepted only for the
map held: same mission, ``stops_plan_version`` equal to the held map's version, its own version
newer than anything held; then :attr:`VerifiedMap.stop` carries it and the agent flies
``plan_stop(map, t_h)`` from t_h on.  A stop for another mission or map version (a replay of an
ended mission, say) is refused as ``wrong_plan``, an older or equal one as ``stale_version``; a
stop while no map is held is ignored (there is nothing to stop).  A later stop of a stopped map
(a pause, then an abort) changes the kind and version but keeps the earlier t_h: the agents are
already on its braking curve.  A map version newer than the stop (a resume) replaces both.

The MAVLink bridge reuses :class:`MapReceiver` unchanged.

:class:`ClockSync` is the agent's side of the fleet's one clock: a thread that asks the server's
time queryable (``fleet/<fleet>/time``) what time it is, a burst at start and then every
``refresh_s``, and keeps a :class:`firmware_sim.clock.ClockEstimator` of the offset.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from firmware_sim import wire
from firmware_sim.clock import ClockEstimate, ClockEstimator, ClockSample, ClockSampleError
from firmware_sim.motion_map import MotionMap
from firmware_sim.zenoh_tls import (
    CredentialsError,
    ZenohCredentials,
    check_insecure_endpoints,
    check_tls_endpoints,
)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
"""The router endpoint a fleet server hosts by default."""

DEFAULT_LEASE_MS = 1000
"""Agent-side transport lease, ms: a frozen agent's liveliness token vanishes after about this
long (Zenoh's default is 10 s; setting it on the router has no effect)."""

log = logging.getLogger("continuum_fleet.zlink")

MAX_START_AHEAD_S = 3600.0
"""A map whose t = 0 lies more than this after now (the receiver's clock) is refused as
``too_early``, s: the server starts a mission ``start_lead_s`` (3 s) ahead by default, and a
map signed for an hour or more ahead is a recording or a mistake, not a mission to wait for."""

WITHDRAWS_KEPT = 1024
"""How many missions' withdraw versions a receiver remembers (the oldest are forgotten)."""


class LinkError(ConnectionError):
    """A Zenoh session could not be opened; the message names the endpoint and the fix."""


def client_config(
    connect: Sequence[str] = (DEFAULT_ROUTER,),
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    credentials: ZenohCredentials | None = None,
) -> zenoh.Config:
    """A client-mode session config: connect to routers, multicast scouting off.

    connect: router endpoints, e.g. ``["tls/127.0.0.1:7447"]``; at least one.
    lease_ms: transport lease, ms, > 0 (how soon a frozen client's liveliness token vanishes).
    credentials: this client's fleet identity (mutual TLS; every endpoint must then be
        ``tls/``), or None for a plain session (``--insecure-zenoh``: loopback ``tcp/`` only).
    """
    endpoints = [str(e) for e in connect]
    if not endpoints:
        raise LinkError("connect: give at least one router endpoint, e.g. tls/127.0.0.1:7447")
    if int(lease_ms) <= 0:
        raise LinkError(f"lease_ms: must be > 0, got {lease_ms!r}")
    try:
        if credentials is None:
            check_insecure_endpoints(endpoints, "--router")
        else:
            check_tls_endpoints(endpoints, "--router")
    except CredentialsError as exc:
        raise LinkError(str(exc)) from None
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    for key, value in (credentials.client_entries() if credentials else {}).items():
        conf.insert_json5(key, value)
    return conf


def open_client(
    connect: Sequence[str] = (DEFAULT_ROUTER,),
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    credentials: ZenohCredentials | None = None,
    retry_for_s: float = 0.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> zenoh.Session:
    """Open a client session, retrying for up to retry_for_s seconds while no router answers.

    credentials: see :func:`client_config`.
    retry_for_s: how long to keep retrying, s (0: one attempt).
    Raises :class:`LinkError` naming the endpoints when no router could be reached (or, with
    credentials, when the router refused them).
    """
    conf = client_config(connect, lease_ms=lease_ms, credentials=credentials)
    deadline = clock() + max(0.0, float(retry_for_s))
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if clock() >= deadline:
                hint = (
                    "; check that these credentials were issued by this fleet's CA "
                    "(fleet enroll on its server) and that the router is a TLS one"
                    if credentials is not None
                    else ""
                )
                raise LinkError(
                    f"router: cannot connect to {list(connect)} ({exc}); start the fleet server "
                    f"(fleet serve) or a router (fleet router), or pass the right --router{hint}"
                ) from None
            sleep(0.2)


@dataclass(frozen=True)
class VerifiedMap:
    """A map envelope that passed every check, with its parsed map."""

    envelope: wire.MapEnvelope
    """The envelope (signature verified)."""
    motion_map: MotionMap | None
    """The parsed map; None for a withdraw."""
    received_unix_s: float
    """When it was accepted, s since the Unix epoch (agent clock)."""
    stop: wire.StopEnvelope | None = None
    """The signed stop (pause or abort) of this map the agent must obey, or None."""
    stop_t_h_s: float | None = None
    """The stop's switching time t_h, s of mission time (the earliest of the stops of this map
    accepted), or None without a stop."""

    @property
    def held_version(self) -> int:
        """The newest plan version held: the stop's when stopped, else the map's."""
        return self.plan_version if self.stop is None else self.stop.plan_version

    @property
    def mission_id(self) -> str:
        """The mission id."""
        return self.envelope.mission_id

    @property
    def plan_version(self) -> int:
        """The plan version."""
        return self.envelope.plan_version

    @property
    def start_time_unix_s(self) -> float:
        """The map's t = 0, s since the Unix epoch."""
        return self.envelope.start_time_unix_s

    @property
    def valid_until_unix_s(self) -> float:
        """Validity end, s since the Unix epoch."""
        return self.envelope.valid_until_unix_s

    @property
    def withdrawn(self) -> bool:
        """True when this is a withdraw (abort) notice."""
        return self.envelope.kind == wire.KIND_WITHDRAW


def stop_in_force(vm: VerifiedMap, now_unix_s: float) -> tuple[float | None, bool]:
    """The stop an agent holding vm obeys at now_unix_s (s, the server's clock).

    Returns (t_h, expired): t_h the stop's switching time, s of mission time, or None when the
    map is flown as it is; expired True once the validity has ended, t_h then being the validity
    end in mission time (or the signed stop's t_h, if earlier): an agent whose map expires
    performs the same certified stop by itself.  The agent and the bridge both decide by it.
    """
    # a map-like object without the stop fields (a simulation's plain map) has no signed stop
    t_h = getattr(vm, "stop_t_h_s", None)
    if now_unix_s > vm.valid_until_unix_s:
        t_exp = vm.valid_until_unix_s - vm.start_time_unix_s
        return (t_exp if t_h is None else min(t_h, t_exp)), True
    return t_h, False


@dataclass(frozen=True)
class Rejection:
    """Why an envelope was refused (the agent turns it into a :class:`wire.MapRejected`)."""

    t_unix_s: float
    """When, s since the Unix epoch."""
    mission_id: str | None
    """The mission the refused envelope claims (unverified), when readable."""
    plan_version: int | None
    """The plan version the refused envelope claims (unverified), when readable."""
    reason: str
    """``unsigned``, ``wrong_key``, ``bad_signature``, ``stale_version`` (not newer than the
    version held, or than its mission's withdraw), ``wrong_fleet``, ``wrong_plan`` (a stop of a
    map not held), ``misaddressed`` (on another mission's key), ``expired`` (a map whose
    validity has ended), ``too_early`` (a map starting more than :data:`MAX_START_AHEAD_S`
    ahead) or ``malformed``."""
    detail: str
    """Explanation for people."""


class MapReceiver:
    """Holds the newest verified map of one fleet; thread-safe.

    session: an open Zenoh session (client mode for agents).
    fleet: the fleet name.
    public_key: the fleet server's Ed25519 public key.
    clock: wall clock, s since the Unix epoch: the fleet's clock as this agent reads it (its
        time is synchronised to the server's within the agent's clock bound, or it does not
        fly); a map's validity window is judged on it.
    on_change: called with the new :class:`VerifiedMap` after each accepted envelope.
    on_reject: called with a :class:`Rejection` after each refused one.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        fleet: str,
        public_key: Ed25519PublicKey,
        *,
        clock: Callable[[], float] = time.time,
        on_change: Callable[[VerifiedMap], None] | None = None,
        on_reject: Callable[[Rejection], None] | None = None,
    ) -> None:
        self.session = session
        self.fleet = wire.check_name(fleet, "fleet")
        self.public_key = public_key
        self.clock = clock
        self.on_change = on_change
        self.on_reject = on_reject
        self._lock = threading.Lock()
        self._current: VerifiedMap | None = None
        self._withdrawn: dict[str, int] = {}
        """The newest verified withdraw version per mission, held or not (at most
        :data:`WITHDRAWS_KEPT` missions)."""
        self._subscriber: Any = None
        self._watcher: threading.Thread | None = None
        self._stop = threading.Event()
        self.accepted = 0
        """How many envelopes were accepted."""
        self.rejected = 0
        """How many envelopes were refused."""

    def current(self) -> VerifiedMap | None:
        """The newest verified map (or withdraw), or None before the first one."""
        return self._current

    def start(
        self,
        query_timeout_s: float = 2.0,
        *,
        refresh_on_reconnect: bool = True,
        link_poll_s: float = 0.25,
    ) -> VerifiedMap | None:
        """Subscribe to the fleet's map key, then fetch the current map from the queryable.

        query_timeout_s: how long to wait for queryable replies, s.
        refresh_on_reconnect: watch the link (every link_poll_s seconds) and ask the queryable
            again whenever the router comes back, so a map published during an outage is not
            missed.
        Returns the current map after the query (None when no server answered with one).
        """
        if self.session is None:
            raise LinkError("MapReceiver.start: no session; pass an open Zenoh session")
        key = wire.all_maps_key(self.fleet)
        self._subscriber = self.session.declare_subscriber(
            key,
            lambda sample: self.offer(
                sample.payload.to_bytes(), source="subscriber", key_expr=str(sample.key_expr)
            ),
        )
        self.refresh(query_timeout_s)
        if refresh_on_reconnect and self._watcher is None:
            self._stop.clear()
            self._watcher = threading.Thread(
                target=self._watch_link,
                args=(float(link_poll_s), float(query_timeout_s)),
                name="map-link-watch",
                daemon=True,
            )
            self._watcher.start()
        return self.current()

    def _watch_link(self, poll_s: float, query_timeout_s: float) -> None:
        """Refresh when the router comes back, or when another router (a restart, which has a
        new Zenoh id) answers between two polls; and once more a second later."""
        last: set[str] = set()
        again_at: float | None = None
        session = self.session
        if session is not None:
            with contextlib.suppress(zenoh.ZError):
                last = {str(z) for z in session.info.routers_zid()}
        while not self._stop.wait(poll_s):
            session = self.session
            if session is None:
                return
            try:
                now = {str(z) for z in session.info.routers_zid()}
            except zenoh.ZError:
                return
            again = again_at is not None and time.monotonic() >= again_at
            if now and (now != last or again):
                if not again:
                    log.info("router %s; asking for the current map", "changed" if last else "back")
                # ask once more a second later: the server may declare its queryable after
                # its router is up
                again_at = None if again else time.monotonic() + 1.0
                try:
                    self.refresh(query_timeout_s)
                except zenoh.ZError:
                    now = set()
            elif last and not now:
                log.warning("lost the router; flying the map held")
            last = now

    def refresh(self, query_timeout_s: float = 2.0) -> None:
        """Ask the queryable for the current map(s) and offer the replies
        (:meth:`offer_replies`).

        Replies older than the map held are skipped quietly: they are history, not replays.
        """
        if self.session is None:
            return
        replies: list[tuple[bytes, str | None]] = []
        # no consolidation: a stopped mission's key answers with two envelopes (the map and its
        # stop), and the default (latest per key) would drop one of them; several queryables
        # (a rogue one among them) may answer on the same key
        for reply in self.session.get(
            wire.all_maps_key(self.fleet),
            timeout=query_timeout_s,
            consolidation=zenoh.ConsolidationMode.NONE,
        ):
            if reply.ok is None:
                continue
            replies.append((reply.ok.payload.to_bytes(), str(reply.ok.key_expr)))
        self.offer_replies(replies)

    def offer_replies(self, replies: Sequence[tuple[bytes, str | None]]) -> None:
        """Offer one query's replies, each (envelope bytes, the key it came on or None), so
        that the newest wins whatever order they came in, and nothing in between is ever
        held: every verified withdraw is noted first (a map of its mission that is not newer
        is then refused, even while this agent holds nothing), then the envelopes are offered
        oldest version first (each verified by :meth:`offer`) to a scratch copy of this
        receiver, and only the outcome (a map with its stop, say) becomes :meth:`current`, in
        one step, with one ``on_change``."""
        scratch = MapReceiver(None, self.fleet, self.public_key, clock=self.clock)
        refused: list[Rejection] = []
        scratch.on_reject = refused.append
        with self._lock:
            before = self._current
            scratch._current = before
            scratch._withdrawn = dict(self._withdrawn)
        for data, _key in replies:
            if wire.envelope_format(data) != wire.ENVELOPE_FORMAT:
                continue
            try:
                env = wire.open_map_envelope(data, self.public_key)
            except (wire.SignatureError, wire.WireFormatError):
                continue  # offer() refuses it, naming why
            if env.kind == wire.KIND_WITHDRAW and env.fleet == self.fleet:
                scratch._note_withdraw(env)
        # the claimed (unverified) version only orders the offers; offer() verifies each
        ordered = sorted(replies, key=lambda r: wire.envelope_ids(r[0])[1] or 0)
        for data, key in ordered:
            scratch.offer(data, source="query", key_expr=key)
        after = scratch._current
        with self._lock:
            for mission_id, version in scratch._withdrawn.items():
                if version > self._withdrawn.get(mission_id, 0):
                    self._withdrawn[mission_id] = version
            raced = self._current is not before  # an envelope on the topic meanwhile
            if after is not before and not raced:
                self._current = after
                self.accepted += scratch.accepted
        for r in [] if raced else refused:  # logged by the scratch receiver already
            self.rejected += 1
            if self.on_reject is not None:
                self.on_reject(r)
        if raced:  # rare: offer them one by one, each against what is held now
            for data, key in ordered:
                self.offer(data, source="query", key_expr=key)
        elif after is not before and after is not None and self.on_change is not None:
            self.on_change(after)

    def _note_withdraw(self, env: wire.MapEnvelope) -> None:
        """Remember a verified withdraw's version for its mission (caller holds the lock)."""
        have = self._withdrawn.pop(env.mission_id, 0)
        self._withdrawn[env.mission_id] = max(have, env.plan_version)
        while len(self._withdrawn) > WITHDRAWS_KEPT:
            del self._withdrawn[next(iter(self._withdrawn))]

    def close(self) -> None:
        """Stop the link watch and undeclare the subscriber (the caller owns the session)."""
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(5.0)
            self._watcher = None
        if self._subscriber is not None:
            with contextlib.suppress(zenoh.ZError):
                self._subscriber.undeclare()
            self._subscriber = None

    def offer(
        self, payload: bytes, *, source: str = "direct", key_expr: str | None = None
    ) -> VerifiedMap | Rejection | None:
        """Check one envelope and adopt it if it passes.

        payload: the envelope's bytes.
        source: where it came from (``subscriber``, ``query``), for the log.
        key_expr: the key it arrived on; it must be the map key of the mission the envelope
            names (None: not checked, an envelope handed over directly).

        The validity window (``expired``, ``too_early``) is judged for what arrives over Zenoh
        (source ``subscriber`` or ``query``); an envelope the program hands over itself
        (``direct``: a simulation on its own clock, a test) is taken on its word for its
        timing, every other check applies.
        Returns the new :class:`VerifiedMap`, a :class:`Rejection`, or None for a duplicate of
        the map held (or an old reply to a query, or a withdraw of a mission not flown).
        """
        now = self.clock()
        if wire.envelope_format(payload) == wire.STOP_ENVELOPE_FORMAT:
            return self._offer_stop(payload, now, source, key_expr)
        try:
            env = wire.open_map_envelope(payload, self.public_key)
        except (wire.SignatureError, wire.WireFormatError) as exc:
            # the notice names what the envelope claims to be, read without trusting it
            mission_id, plan_version = wire.envelope_ids(payload)
            reason = exc.reason if isinstance(exc, wire.SignatureError) else "malformed"
            return self._reject(Rejection(now, mission_id, plan_version, reason, str(exc)), source)
        if env.fleet != self.fleet:
            return self._reject(
                Rejection(
                    now,
                    env.mission_id,
                    env.plan_version,
                    "wrong_fleet",
                    f"map is for fleet {env.fleet!r}, this agent flies in {self.fleet!r}",
                ),
                source,
            )
        misaddressed = self._misaddressed(env.mission_id, env.plan_version, key_expr, now)
        if misaddressed is not None:
            return self._reject(misaddressed, source)
        with self._lock:
            cur = self._current
            withdrawn = self._withdrawn.get(env.mission_id, 0)
            if cur is not None and env.plan_version <= cur.held_version:
                if env.plan_version == cur.plan_version and env == cur.envelope:
                    return None
                if source == "query":
                    return None
                stale = Rejection(
                    now,
                    env.mission_id,
                    env.plan_version,
                    "stale_version",
                    f"plan version {env.plan_version} (mission {env.mission_id}) is not newer "
                    f"than the version held, {cur.held_version} (mission {cur.mission_id}); "
                    "a replayed or out-of-date map is never flown",
                )
            elif env.kind == wire.KIND_MAP and env.plan_version <= withdrawn:
                if source == "query":
                    return None
                stale = Rejection(
                    now,
                    env.mission_id,
                    env.plan_version,
                    "stale_version",
                    f"plan version {env.plan_version} of mission {env.mission_id} is not newer "
                    f"than its withdraw, version {withdrawn}; a withdrawn mission's map is "
                    "never flown",
                )
            elif (
                env.kind == wire.KIND_MAP
                and source != "direct"
                and not (env.start_time_unix_s - MAX_START_AHEAD_S <= now <= env.valid_until_unix_s)
            ):
                late = now > env.valid_until_unix_s
                stale = Rejection(
                    now,
                    env.mission_id,
                    env.plan_version,
                    "expired" if late else "too_early",
                    (
                        f"map of mission {env.mission_id} (plan version {env.plan_version}) "
                        f"was valid until {env.valid_until_unix_s:.3f}, "
                        f"{now - env.valid_until_unix_s:.3f} s ago on this agent's clock; an "
                        "ended mission's map is never flown"
                    )
                    if late
                    else (
                        f"map of mission {env.mission_id} (plan version {env.plan_version}) "
                        f"starts at {env.start_time_unix_s:.3f}, "
                        f"{env.start_time_unix_s - now:.3f} s ahead on this agent's clock, "
                        f"beyond the bound of {MAX_START_AHEAD_S:g} s; check the clocks, or "
                        "start the mission closer to now"
                    ),
                )
            else:
                stale = None
                if env.kind == wire.KIND_WITHDRAW:
                    self._note_withdraw(env)
                    if cur is None or cur.mission_id != env.mission_id:
                        return None  # a withdraw of a mission this agent does not fly
                vm = VerifiedMap(
                    envelope=env,
                    motion_map=env.motion_map() if env.kind == wire.KIND_MAP else None,
                    received_unix_s=now,
                )
                self._current = vm
                self.accepted += 1
        if stale is not None:
            return self._reject(stale, source)
        log.info(
            "accepted %s of mission %s, plan version %d (from %s)",
            env.kind,
            env.mission_id,
            env.plan_version,
            source,
        )
        if self.on_change is not None:
            self.on_change(vm)
        return vm

    def _misaddressed(
        self, mission_id: str, plan_version: int, key_expr: str | None, now: float
    ) -> Rejection | None:
        """A rejection when key_expr is given and is not the map key of mission_id, else
        None: an envelope is taken only from its own mission's map key (topic or queryable)."""
        if key_expr is None:
            return None
        want = wire.map_key(self.fleet, mission_id)
        if key_expr == want:
            return None
        return Rejection(
            now,
            mission_id,
            plan_version,
            "misaddressed",
            f"envelope of mission {mission_id} arrived on {key_expr}, not on its map key {want}",
        )

    def _offer_stop(
        self, payload: bytes, now: float, source: str, key_expr: str | None = None
    ) -> VerifiedMap | Rejection | None:
        """Check one stop envelope and attach it to the map held if it stops that map."""
        try:
            stop = wire.open_stop_envelope(payload, self.public_key)
        except (wire.SignatureError, wire.WireFormatError) as exc:
            mission_id, plan_version = wire.envelope_ids(payload)
            reason = exc.reason if isinstance(exc, wire.SignatureError) else "malformed"
            return self._reject(Rejection(now, mission_id, plan_version, reason, str(exc)), source)
        if stop.fleet != self.fleet:
            return self._reject(
                Rejection(
                    now,
                    stop.mission_id,
                    stop.plan_version,
                    "wrong_fleet",
                    f"stop is for fleet {stop.fleet!r}, this agent flies in {self.fleet!r}",
                ),
                source,
            )
        misaddressed = self._misaddressed(stop.mission_id, stop.plan_version, key_expr, now)
        if misaddressed is not None:
            return self._reject(misaddressed, source)
        refusal: Rejection | None = None
        with self._lock:
            cur = self._current
            if cur is None:
                return None  # no map held: nothing to stop, the agent holds anyway
            if cur.stop == stop:
                return None
            if stop.plan_version <= cur.held_version:
                if source == "query":
                    return None
                refusal = Rejection(
                    now,
                    stop.mission_id,
                    stop.plan_version,
                    "stale_version",
                    f"stop version {stop.plan_version} (mission {stop.mission_id}) is not newer "
                    f"than the version held, {cur.held_version} (mission {cur.mission_id}); a "
                    "replayed or out-of-date stop is never obeyed",
                )
            elif (
                cur.withdrawn
                or stop.mission_id != cur.mission_id
                or stop.stops_plan_version != cur.plan_version
            ):
                refusal = Rejection(
                    now,
                    stop.mission_id,
                    stop.plan_version,
                    "wrong_plan",
                    f"stop of mission {stop.mission_id} plan version {stop.stops_plan_version} "
                    f"does not stop the map held (mission {cur.mission_id}, plan version "
                    f"{cur.plan_version}{', withdrawn' if cur.withdrawn else ''})",
                )
            else:
                t_h = stop.t_h_s if cur.stop_t_h_s is None else min(cur.stop_t_h_s, stop.t_h_s)
                vm = replace(cur, stop=stop, stop_t_h_s=t_h)
                self._current = vm
                self.accepted += 1
        if refusal is not None:
            return self._reject(refusal, source)
        log.info(
            "accepted %s of mission %s plan version %d at t_h = %.3f s (stop version %d, from %s)",
            stop.kind,
            stop.mission_id,
            stop.stops_plan_version,
            t_h,
            stop.plan_version,
            source,
        )
        if self.on_change is not None:
            self.on_change(vm)
        return vm

    def _reject(self, rejection: Rejection, source: str) -> Rejection:
        self.rejected += 1
        log.warning(
            "rejected map (mission %s, version %s, from %s): %s: %s",
            rejection.mission_id,
            rejection.plan_version,
            source,
            rejection.reason,
            rejection.detail,
        )
        if self.on_reject is not None:
            self.on_reject(rejection)
        return rejection


class ClockSync:
    """The agent's clock offset to the server's, kept fresh by a thread; thread-safe.

    session: an open Zenoh session (None: no exchanges; the estimate stays unknown).
    fleet: the fleet name.
    clock: the agent's wall clock, s since the Unix epoch (the one its control loop reads).
    estimator: where exchanges go (default: a :class:`ClockEstimator` with its defaults).
    burst: exchanges at start (and after a failed one), spaced burst_gap_s (s) apart.
    query_timeout_s: how long one exchange may wait for its answer, s.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        fleet: str,
        *,
        clock: Callable[[], float] = time.time,
        estimator: ClockEstimator | None = None,
        burst: int = 4,
        burst_gap_s: float = 0.05,
        query_timeout_s: float = 0.5,
    ) -> None:
        self.session = session
        self.fleet = wire.check_name(fleet, "fleet")
        self.clock = clock
        self.estimator = estimator or ClockEstimator()
        self.burst = max(1, int(burst))
        self.burst_gap_s = float(burst_gap_s)
        self.query_timeout_s = float(query_timeout_s)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.exchanges = 0
        """Exchanges answered."""
        self.failures = 0
        """Exchanges not answered (timeout, malformed answer, backwards clock)."""

    def exchange(self) -> ClockSample | None:
        """One request/answer with the time queryable; the sample is also kept.

        Returns None (and counts a failure) when nobody answered in time, the answer was
        malformed, or the agent's clock went backwards meanwhile.
        """
        session = self.session
        if session is None:
            return None
        t_send = self.clock()
        sample: ClockSample | None = None
        try:
            for reply in session.get(wire.time_key(self.fleet), timeout=self.query_timeout_s):
                t_recv = self.clock()
                if reply.ok is None:
                    continue
                t_server = wire.parse_time_reply(reply.ok.payload.to_bytes())
                sample = ClockSample(t_send, t_server, t_recv)
                break
        except (zenoh.ZError, wire.WireFormatError, ClockSampleError) as exc:
            log.warning("time exchange with %s failed: %s", wire.time_key(self.fleet), exc)
            sample = None
        with self._lock:
            self.estimator.attempted(t_send)
            if sample is None:
                self.failures += 1
            else:
                self.estimator.add(sample)
                self.exchanges += 1
        return sample

    def estimate(self, now_local_s: float | None = None) -> ClockEstimate | None:
        """The offset estimate at agent time now_local_s (s; default: now), or None."""
        now = self.clock() if now_local_s is None else now_local_s
        with self._lock:
            return self.estimator.estimate(now)

    def start(self) -> None:
        """Start the refresh thread (a burst first)."""
        if self._thread is not None or self.session is None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="clock-sync", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        # a burst first; until an answer comes, ask again every burst gap (a server that is
        # not up yet); then one exchange every refresh_s
        pending = self.burst
        while not self._stop.is_set():
            with self._lock:
                due = self.estimator.due(self.clock())
            if pending > 0 or due:
                if self.exchange() is not None:
                    pending -= 1
                elif self.exchanges == 0:
                    pending = max(pending, 1)
                else:
                    pending = 0
                if pending > 0:
                    # no answer yet: a server that is not up; ask a little less often
                    self._stop.wait(self.burst_gap_s if self.exchanges else 0.2)
                    continue

            self._stop.wait(0.05)

    def close(self) -> None:
        """Stop the refresh thread (the caller owns the session)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
