"""Followers: agents that fly from the leaders' stream, never from the map (docs/leaders.md).

A follower knows its reference position X_i and the signed leader brief
(:mod:`firmware_sim.leader_wire`): the leaders' reference positions and the horizon H.  From
them it computes its fixed weights for every leader set it may follow
(:func:`firmware_sim.leaders.weight_sets`, exactly as the server did when it certified the
bound), and each control tick its setpoint is sum_k alpha_ik p_k, each leader's newest setpoint
state extrapolated to the follower's own mission time (:func:`firmware_sim.leaders.follow`).

States, as an agent's (:data:`firmware_sim.wire.AGENT_STATES`):

- ``idle`` (no brief), ``waiting`` (t < 0): hold where it is.
- At the first tick at or after t = 0 with every leader heard, the follower joins if within its
  budget (the brief's follower budget plus ``join_slack_m``) of its setpoint, else it is
  ``missed_start`` for that mission and holds.
- Joined, it mirrors its leaders' state (``flying``, ``at_goal``, ``stopping``, ``paused``,
  ``stopped``: the leaders fly the map or its certified stop, and the follower follows).
- A leader whose newest state is older than H is silent.  With r + 2 leaders the follower
  follows the other r + 1 (exact: they fly the same map), and the server's checker sees the
  silent leader and applies the reaction policy (a pause: the remaining leaders fly the
  certified stop, and the followers with them).  With no complete set left (two silent, the
  stream lost, or r + 1 leaders and one silent) it is ``leaders_lost``: it never extrapolates
  beyond H, so it brakes on the straight line of its last setpoint velocity at ``brake_mps2``
  and holds.  That brake is **not** certified (a follower has no map to prove it with); the
  checker judges it against the plan like any flight.

:class:`FollowerBlock` is the logic of K followers, without I/O (tests drive it with a fake
clock and hand-made leader states); :class:`FollowerRunner` runs blocks against a Zenoh session,
with the agent runner's tick grid, clock sync, liveliness and telemetry batches.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from firmware_sim import wire
from firmware_sim.agent import (
    DEFAULT_JOIN_SLACK_M,
    DEFAULT_RATE_HZ,
    DEFAULT_TELEMETRY_RATE_HZ,
    MAX_STEP_S,
    SUBSTEP_S,
    AgentConfigError,
    AgentRunner,
    AgentSpec,
    block_columns,
)
from firmware_sim.clock import ClockEstimate
from firmware_sim.leader_wire import (
    LeaderBrief,
    LeaderStateMessage,
    all_briefs_key,
    open_brief,
    parse_leader_state,
)
from firmware_sim.leaders import LeaderState, follow, leader_setpoint, weight_sets
from firmware_sim.vehicles import VehicleModel

log = logging.getLogger("continuum_fleet.follower")

STATES_KEPT = 16
"""Leader states kept per leader: enough to span the horizon ahead and behind at 50 Hz."""

DEFAULT_BRAKE_MPS2 = 2.0
"""How hard a follower that lost its leaders brakes, m/s^2 (uncertified; module doc)."""

_MIRRORED = wire.MAP_STATES
"""Leader states a joined follower mirrors (its leaders fly the map or its certified stop)."""


@dataclass
class LeaderView:
    """What a follower knows of its mission at one instant: the brief and the newest state of
    each leader (by index); the ``current()`` of :class:`LeaderFeed`."""

    brief: LeaderBrief
    states: dict[int, list[LeaderStateMessage]] = field(default_factory=dict)
    """Per leader index, its latest states in time order (at most :data:`STATES_KEPT`)."""

    @property
    def mission_id(self) -> str:
        return self.brief.mission_id

    @property
    def plan_version(self) -> int:
        return self.brief.plan_version

    @property
    def start_time_unix_s(self) -> float:
        """The mission's t = 0, s since the epoch (the brief's)."""
        return self.brief.start_time_unix_s

    withdrawn = False
    """A brief is never a withdraw (the map receiver's view has this)."""
    motion_map = None
    """A follower holds no map."""


def _state(msg: LeaderStateMessage | None) -> LeaderState | None:
    if msg is None:
        return None
    return LeaderState(
        msg.t_s, np.asarray(msg.position), np.asarray(msg.velocity), np.asarray(msg.acceleration)
    )


def _columns(a: np.ndarray) -> tuple[np.ndarray, ...]:
    """(K, dim) -> dim arrays of shape (K,)."""
    return tuple(np.ascontiguousarray(a[:, j]) for j in range(a.shape[1]))


class FollowerLogic:
    """The decisions of K followers that share them (module doc), without I/O or vehicles:
    which state, and which setpoint, from the brief and the leaders' states.  Used by
    :class:`FollowerBlock` (simulated vehicles) and by the MAVLink bridge's follower core
    (:class:`firmware_sim.bridge.FollowerBridgeCore`).

    references: the followers' reference positions X_i, m, shape (K, dim).  ids: their ids
    (for the log).  join_slack_m: slack on the brief's budget at the join, m.  brake_mps2: the
    uncertified brake's deceleration when the leaders are lost, m/s^2, > 0.
    """

    def __init__(
        self,
        references: np.ndarray,
        ids: Sequence[str],
        *,
        join_slack_m: float = DEFAULT_JOIN_SLACK_M,
        brake_mps2: float = DEFAULT_BRAKE_MPS2,
    ) -> None:
        if not (math.isfinite(brake_mps2) and brake_mps2 > 0):
            raise AgentConfigError(f"brake_mps2: a finite number > 0 (m/s^2), got {brake_mps2!r}")
        if not (math.isfinite(join_slack_m) and join_slack_m >= 0):
            raise AgentConfigError(f"join_slack_m: a finite number >= 0 (m), got {join_slack_m!r}")
        self.references = np.atleast_2d(np.asarray(references, dtype=float))
        self.ids = tuple(ids)
        self.join_slack_m = float(join_slack_m)
        self.brake_mps2 = float(brake_mps2)
        self.joined: str | None = None
        """The mission these followers joined, or None."""
        self.missed: set[str] = set()
        """Missions whose start they missed."""
        self.weight_set: int | None = None
        """The leader set followed at the last decision (0: all leaders; j: all but j - 1)."""
        self._weights: tuple[LeaderBrief, np.ndarray] | None = None
        self._lost: tuple[float, np.ndarray, np.ndarray, float] | None = None

    def weights(self, brief: LeaderBrief) -> np.ndarray:
        """The followers' weights for brief's leaders, 1, shape (S, K, L) (computed once)."""
        if self._weights is None or self._weights[0] is not brief:
            W = weight_sets(np.array(brief.leader_references), self.references)
            self._weights = (brief, W)
        return self._weights[1]

    def decide(
        self,
        view: LeaderView | None,
        now_server_s: float,
        position: np.ndarray,
        last_setpoint: tuple[np.ndarray, np.ndarray],
    ) -> tuple[str, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
        """(state, setpoint) at now_server_s (s, the server's clock).

        position: the vehicles' positions, m, shape (K, dim) (for the join).
        last_setpoint: the last setpoint's position (m) and velocity (m/s), each (K, dim) (where
            the uncertified brake starts when the leaders are lost).
        setpoint: (p m, v m/s, a m/s^2), each (K, dim); None: hold where they are.
        """
        if view is None:
            return wire.STATE_IDLE, None
        brief = view.brief
        mission = brief.mission_id
        t = now_server_s - brief.start_time_unix_s
        if mission in self.missed:
            return wire.STATE_MISSED_START, None
        if self.joined != mission and t < 0.0:
            return wire.STATE_WAITING, None
        if self.joined != mission and now_server_s > brief.valid_until_unix_s:
            return wire.STATE_EXPIRED, None
        L = len(brief.leader_references)
        states: list[tuple[LeaderState | None, LeaderState | None]] = [(None, None)] * L
        names: list[str | None] = [None] * L
        for k, msgs in view.states.items():
            if not 0 <= k < L:
                continue
            past: LeaderStateMessage | None = None
            nxt: LeaderStateMessage | None = None
            for msg in msgs:  # time order: the last at or before t, the first after it
                if msg.plan_version != brief.plan_version:
                    continue
                if msg.t_s <= t:
                    past = msg
                elif nxt is None:
                    nxt = msg
            if past is not None:
                names[k] = past.state
            states[k] = (_state(past), _state(nxt))
        W = self.weights(brief)
        got = follow(W[:, 0, :], states, t, brief.horizon_s)  # which set: shared by all K
        if self._lost is not None and self.joined == mission:
            # once lost, never back: returning to the leaders from where the brake left the
            # vehicles would be a step to the plan, an uncertified move of its own
            return wire.STATE_LEADERS_LOST, self._brake(now_server_s, last_setpoint)
        if got is None:
            self.weight_set = None
            if self.joined != mission:
                return wire.STATE_WAITING, None
            return wire.STATE_LEADERS_LOST, self._brake(now_server_s, last_setpoint)
        use = got[0]
        self.weight_set = use
        p = np.zeros(self.references.shape)
        v = np.zeros_like(p)
        a = np.zeros_like(p)
        leader_state = wire.STATE_FLYING
        for k in range(L):
            before, after = states[k]
            if before is None or not np.any(W[use, :, k]):
                continue
            pk, vk, ak = leader_setpoint(before, after, t)
            w = W[use, :, k][:, None]
            p += w * pk
            v += w * vk
            a += w * ak
            name = names[k]
            if name is not None and name in _MIRRORED and name != wire.STATE_FLYING:
                leader_state = name  # a stopping or resting leader outranks a flying one
        if self.joined != mission:
            off = np.linalg.norm(np.asarray(position, dtype=float) - p, axis=1)
            if not np.all(off <= brief.follower_budget_m + self.join_slack_m):
                self.missed.add(mission)
                log.warning(
                    "%s: missed the start of mission %s: %.3f m from the setpoint (budget "
                    "%.3g m + slack %.3g m); holding",
                    ",".join(self.ids),
                    mission,
                    float(np.nanmax(off)),
                    brief.follower_budget_m,
                    self.join_slack_m,
                )
                return wire.STATE_MISSED_START, None
            self.joined = mission
            log.info("%s: joined mission %s at t = %.3f s", ",".join(self.ids), mission, t)
        return leader_state, (p, v, a)

    def _brake(
        self, now_s: float, last: tuple[np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The uncertified brake from the last setpoint: along its velocity v0, slowing at
        brake_mps2 (the fastest follower's rate for all, so the K stay an affine image),
        s(u) = T_b (1 - (1 - u)^3) / 3, then hold."""
        if self._lost is None:
            p0 = np.asarray(last[0], dtype=float).copy()
            v0 = np.asarray(last[1], dtype=float).copy()
            vmax = float(np.max(np.linalg.norm(v0, axis=1), initial=0.0))
            self._lost = (now_s, p0, v0, 2.0 * vmax / self.brake_mps2)
            log.warning(
                "%s: leaders lost: braking on its own (uncertified) within %.2f s",
                ",".join(self.ids),
                self._lost[3],
            )
        t0, p0, v0, Tb = self._lost
        if Tb <= 0.0:
            z = np.zeros_like(p0)
            return p0, z, z
        u = min(max((now_s - t0) / Tb, 0.0), 1.0)
        p = p0 + v0 * (Tb * (1.0 - (1.0 - u) ** 3) / 3.0)
        v = v0 * (1.0 - u) ** 2
        a = v0 * (-2.0 * (1.0 - u) / Tb) if u < 1.0 else np.zeros_like(v0)
        return p, v, a


class FollowerBlock:
    """K followers with simulated vehicles, no I/O: :class:`FollowerLogic` decides, the vehicle
    model (integrated as arrays) flies.

    specs: the followers (K >= 1, one dimension).  model: their vehicle model.
    start_time_unix_s: when the simulated vehicles' state is first valid, s (agent clock).
    join_slack_m, brake_mps2: as for :class:`FollowerLogic`.
    """

    def __init__(
        self,
        specs: Sequence[AgentSpec],
        model: VehicleModel,
        start_time_unix_s: float,
        *,
        join_slack_m: float = DEFAULT_JOIN_SLACK_M,
        brake_mps2: float = DEFAULT_BRAKE_MPS2,
    ) -> None:
        if not specs:
            raise AgentConfigError("specs: a block holds at least one follower")
        self.agent_ids = tuple(s.agent_id for s in specs)
        self.model = model
        dim = model.dim
        for s in specs:
            if len(s.reference_position) != dim:
                raise AgentConfigError(
                    f"reference_position of {s.agent_id}: give {dim} coordinates for the "
                    f"{dim}-D vehicle model"
                )
        self.references = np.array([s.reference_position for s in specs], dtype=float)
        self.logic = FollowerLogic(
            self.references, self.agent_ids, join_slack_m=join_slack_m, brake_mps2=brake_mps2
        )
        start = np.array(
            [s.initial_position or s.reference_position for s in specs], dtype=float
        ).reshape(-1, dim)
        k = len(specs)
        self.position = _columns(start)
        self.velocity = _columns(np.zeros((k, dim)))
        rest = model.at_rest(tuple(0.0 for _ in range(dim))).command
        self.command = _columns(np.repeat([rest], k, axis=0))
        self.setpoint: tuple[tuple[np.ndarray, ...], ...] = (
            self.position,
            self.velocity,
            self.velocity,
        )
        self.command_kind = wire.COMMAND_THRUST if dim == 3 else wire.COMMAND_FORCE
        self.t_unix_s = float(start_time_unix_s)
        self.mode = wire.STATE_IDLE
        self._hold: tuple[np.ndarray, ...] | None = None

    def __len__(self) -> int:
        return len(self.agent_ids)

    @property
    def joined(self) -> str | None:
        """The mission these followers joined, or None."""
        return self.logic.joined

    @property
    def weight_set(self) -> int | None:
        """The leader set followed at the last tick (:attr:`FollowerLogic.weight_set`)."""
        return self.logic.weight_set

    def decide(
        self, view: LeaderView | None, now_server_s: float
    ) -> tuple[str, tuple[tuple[np.ndarray, ...], ...]]:
        """The followers' state and setpoints (m, m/s, m/s^2 by coordinate) at now_server_s (s,
        the server's clock)."""
        state, sp = self.logic.decide(
            view,
            now_server_s,
            np.column_stack(self.position),
            (np.column_stack(self.setpoint[0]), np.column_stack(self.setpoint[1])),
        )
        if sp is None:
            if self._hold is None:
                self._hold = tuple(np.array(c) for c in self.position)
            zero = tuple(np.zeros(len(self)) for _ in range(self.model.dim))
            return state, (self._hold, zero, zero)
        self._hold = None
        return state, (_columns(sp[0]), _columns(sp[1]), _columns(sp[2]))

    def advance(
        self, view: LeaderView | None, now_unix_s: float, clock: ClockEstimate | None
    ) -> list[FollowerBlock]:
        """Advance to now_unix_s (s, agent clock) on view, the server's clock being
        now_unix_s + clock.offset_s; a late tick is simulated in pieces of SUBSTEP_S."""
        offset = 0.0 if clock is None else clock.offset_s
        if clock is None:
            view = None  # not synchronised: never join a mission
        dt = min(now_unix_s - self.t_unix_s, MAX_STEP_S)
        if dt <= 0.0:
            self.mode, self.setpoint = self.decide(view, now_unix_s + offset)
            return [self]
        n = max(1, math.ceil(dt / SUBSTEP_S - 1e-9))
        t_prev = now_unix_s - dt
        for j in range(1, n + 1):
            t_k = t_prev + dt / n if j < n else now_unix_s
            mode, sp = self.decide(view, t_k + offset)
            p, v, a0 = self.setpoint
            drive = (p, v, tuple(0.5 * (x + y) for x, y in zip(a0, sp[2], strict=True)))
            self.position, self.velocity, self.command = self.model.step_columns(
                self.position, self.velocity, self.command, drive, t_k - t_prev
            )
            self.mode, self.setpoint = mode, sp
            t_prev = t_k
        self.t_unix_s = now_unix_s
        return [self]

    def columns(
        self, view: LeaderView | None, now_unix_s: float, clock: ClockEstimate | None
    ) -> wire.TelemetryColumns:
        """The followers' telemetry at the last tick, stamped on the server's clock."""
        return block_columns(self, view, now_unix_s, clock)


class LeaderFeed:
    """The newest verified leader brief of a fleet and its leaders' newest states; thread-safe.
    Stands where an agent runner's map receiver does (``start``, ``current``, ``close``).

    session: an open Zenoh session.  fleet: the fleet name.  public_key: the fleet server's.
    clock: wall clock, s (for the log only).  states: also take the leaders' states.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        fleet: str,
        public_key: Ed25519PublicKey,
        *,
        clock: Callable[[], float] = time.time,
        states: bool = True,
    ) -> None:
        self.session = session
        self.fleet = wire.check_name(fleet, "fleet")
        self.public_key = public_key
        self.clock = clock
        self.states = states
        """Subscribe to the leaders' streams too (a follower); False: the briefs only (what a
        map-flying agent needs to know whether it leads)."""
        self.on_reject: Callable[[Any], None] | None = None
        self._lock = threading.Lock()
        self._view: LeaderView | None = None
        self._subs: list[Any] = []
        self.rejected = 0
        """Briefs and states refused (bad signature, malformed)."""

    def offer_brief(self, payload: bytes) -> bool:
        """Take a brief (verified); True when it became the current one."""
        try:
            brief = open_brief(payload, self.public_key)
        except ValueError as exc:
            self.rejected += 1
            log.warning("leader brief refused: %s", exc)
            return False
        if brief.fleet != self.fleet:
            self.rejected += 1
            return False
        with self._lock:
            cur = self._view
            if cur is not None and brief.plan_version <= cur.brief.plan_version:
                return False
            self._view = LeaderView(brief)
        log.info("leader brief: mission %s version %d", brief.mission_id, brief.plan_version)
        return True

    def offer_state(self, payload: bytes) -> None:
        """Take a leader state: kept when it is its mission's and newer than the one held."""
        try:
            msg = parse_leader_state(payload)
        except ValueError:
            self.rejected += 1
            return
        with self._lock:
            view = self._view
            if view is None or msg.mission_id != view.brief.mission_id:
                return
            kept = view.states.setdefault(msg.index, [])
            if kept and (msg.plan_version, msg.t_s) <= (kept[-1].plan_version, kept[-1].t_s):
                return  # out of order or repeated: the stream is in time order
            kept.append(msg)
            del kept[:-STATES_KEPT]

    def current(self) -> LeaderView | None:
        """A snapshot: the brief and the leaders' newest states."""
        with self._lock:
            v = self._view
            return (
                None
                if v is None
                else LeaderView(v.brief, {k: list(m) for k, m in v.states.items()})
            )

    def start(self, query_timeout_s: float = 2.0) -> LeaderView | None:
        """Subscribe to the fleet's briefs and leader streams."""
        if self.session is None:
            raise AgentConfigError("LeaderFeed.start: no session")
        self._subs.append(
            self.session.declare_subscriber(
                all_briefs_key(self.fleet), lambda s: self.offer_brief(s.payload.to_bytes())
            )
        )
        if self.states:
            self._subs.append(
                self.session.declare_subscriber(
                    f"{wire.fleet_prefix(self.fleet)}/leaders/**",
                    lambda s: self.offer_state(s.payload.to_bytes()),
                )
            )
        return self.current()

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subs.clear()


class FollowerRunner(AgentRunner):
    """K followers in one process: the agent runner's loop (tick grid, clock sync, liveliness,
    one telemetry batch per telemetry tick) with a :class:`LeaderFeed` for the map receiver
    and :class:`FollowerBlock` for the agents."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        specs: Sequence[AgentSpec],
        model_factory: Callable[[], VehicleModel],
        feed: LeaderFeed,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        telemetry_rate_hz: float = DEFAULT_TELEMETRY_RATE_HZ,
        identity: str | None = None,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
        clock_sync: Any = None,
        brake_mps2: float = DEFAULT_BRAKE_MPS2,
    ) -> None:
        super().__init__(
            session,
            fleet,
            specs,
            model_factory,
            feed,  # type: ignore[arg-type]  # the same start/current/close
            rate_hz=rate_hz,
            telemetry_rate_hz=telemetry_rate_hz,
            identity=identity,
            clock=clock,
            sleep=sleep,
            clock_sync=clock_sync,
        )
        self.blocks = [  # the same advance/columns/mode
            FollowerBlock(specs, model_factory(), clock(), brake_mps2=brake_mps2)  # type: ignore[list-item]
        ]
