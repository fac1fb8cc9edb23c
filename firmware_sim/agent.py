"""The agent loop: fly the verified map locally, publish telemetry.

Each agent knows only the map (from :class:`firmware_sim.zlink.MapReceiver`) and its own
reference position X_i.  Every control tick (50 Hz by default) it

1. advances its vehicle model from the previous tick under the previous setpoint (with the
   mean of the two ticks' map accelerations as feed-forward),
2. evaluates its new setpoint x_i(t), v_i(t), a_i(t) with the onboard evaluator,
3. makes its telemetry sample: time, position, velocity, command, setpoint, tracking error,
   state; at each telemetry tick (20 Hz by default) the process publishes one batch of all its
   agents' samples (:func:`firmware_sim.wire.build_telemetry_batch`).

The rule: **no agent ever moves except along a certified map.**  States
(:data:`firmware_sim.wire.AGENT_STATES`):

- ``idle`` (no map) and ``waiting`` (a map whose start is ahead): hold where it is.  The map is
  not evaluated before t = 0, and the agent never flies to its reference on its own.
- At the first tick at or after t = 0 (or at the first map seen after t = 0) the agent *joins*
  only if it is within its tracking budget (``tracking_budget_m`` plus ``join_slack_m``) of its
  setpoint x_i(t); otherwise it is ``missed_start`` for the rest of that mission: it holds where
  it is and the mission goes on without it (dropout invariance).
- ``flying``, then ``at_goal`` (after the end: the evaluator holds the final pose); a later plan
  version of a joined mission is flown on.
- ``stopping``, then ``paused`` (a pause) or ``stopped`` (an abort): a signed stop of the map
  held (:attr:`firmware_sim.zlink.VerifiedMap.stop`).  From its common mission time t_h on, a
  joined agent flies the stop's setpoints, ``plan_stop(map, t_h).setpoint(t, X_i)``
  (:mod:`firmware_sim.stop`): it slows to rest on its own certified path, then holds the stop's
  rest pose.  The stop is a function of time, so an agent that receives it late (after t_h)
  flies it at the current time: it is already on the braking curve the server certified.  A
  later map version of the mission (a resume, a replan around a pop-up obstacle, a landing) is
  joined again as at a start (within its budget of the new setpoint, else ``missed_start``);
  until that version's t = 0 (its hand-over, once the swarm rests) the agent keeps flying the
  stop of the map it joined, even when the new version arrives mid-brake.
- ``expired`` (the map's validity ended with no renewal): the agent performs the same certified
  stop by itself, ``plan_stop(map, t_expiry)`` with t_expiry the validity end in mission time
  (or the signed stop's t_h, if earlier), flying its stop setpoints to rest on its path instead
  of holding where it was (an unproven step from speed).
- ``withdrawn`` (aborted): hold where it was.
- ``unsynced``: the agent's offset to the server's clock is unknown, or its offset or
  uncertainty is beyond ``max_clock_offset_s`` (:func:`firmware_sim.clock.clock_refusal`): it
  does not join and holds where it is, and says why in its log.  Mission time is
  t = (local clock + offset) - start time, and telemetry is stamped on the server's clock
  (local + offset; the local clock while the offset is unknown).  An agent already flying a
  mission keeps flying it on its last estimate (the checker's ``clock`` check watches it):
  stopping mid-flight would be an uncertified move of its own.  While flying, a new estimate
  is slewed in at most :data:`firmware_sim.clock.SLEW_RATE` (1 ms a second), never stepped:
  a step of the mission time would be a step of every setpoint.  The vehicles are driven along
  the warped map with its derivatives in agent time, so the warp does not make them lag.

:class:`AgentBlock` is the logic of K agents that share their decisions, without I/O (tests
drive it with a fake clock): one evaluation of the map for all K per tick (the onboard evaluator
on arrays of reference coordinates, the same arithmetic as for one agent) and the K vehicle
models integrated as arrays, so a process hosts hundreds of agents for the cost of a few.
:class:`AgentCore` is a block of one.  :class:`AgentRunner` runs the blocks of one process
against one Zenoh session, a liveliness token per agent; their telemetry goes out as one batch
per telemetry tick on the process's identity's key
(``fleet/<fleet>/batches/<identity>/telemetry``), rejected-map notices on each agent's own
telemetry key.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from firmware_sim import wire
from firmware_sim.clock import (
    DEFAULT_MAX_OFFSET_S,
    EXACT,
    SLEW_RATE,
    ClockEstimate,
    clock_refusal,
    slewed,
)
from firmware_sim.evaluator import evaluate
from firmware_sim.stop import Stop, plan_stop
from firmware_sim.vehicles import VehicleModel, VehicleState
from firmware_sim.zlink import ClockSync, MapReceiver, Rejection, VerifiedMap, stop_in_force

log = logging.getLogger("continuum_fleet.agent")

DEFAULT_RATE_HZ = 50.0
"""Default control rate, Hz."""

DEFAULT_TELEMETRY_RATE_HZ = 20.0
"""Default telemetry rate, Hz: one batch of all the process's agents per telemetry tick (the
checker's speed bound covers the time between two samples)."""

MAX_WARP_RATE = 2.0 * SLEW_RATE
"""Largest rate of the clock offset between two ticks (s per s) flown as a warp of the mission
time (:meth:`AgentBlock.advance`); a faster change is a step (the slewed clock never makes one
while the agents fly; the factor leaves room for rounding and a tick's jitter)."""

MAX_STEP_S = 1.0
"""Longest gap simulated after a stall (a descheduled or suspended process), s; longer gaps are
clipped (the simulated vehicle loses that time)."""

SUBSTEP_S = 0.025
"""Longest piece a late tick is simulated in, s (a 50 Hz tick is one piece)."""


_MAP_STATES = wire.MAP_STATES
"""States whose setpoints come from the map or its stop, known at any time (pieces between two
of them get a mean feed-forward)."""


DEFAULT_JOIN_SLACK_M = 0.005
"""Slack on the tracking budget when deciding whether an agent joins at t = 0, m (the
checker's tracking slack: a budget of 0 means perfect tracking to the planner)."""


class AgentConfigError(ValueError):
    """An agent's arguments are invalid; the message names the argument and the fix."""


@dataclass(frozen=True)
class AgentSpec:
    """Who one agent is."""

    agent_id: str
    """The agent's id (one key-expression chunk)."""
    reference_position: tuple[float, ...]
    """Its reference position X_i, m, ENU, length dim."""
    initial_position: tuple[float, ...] | None = None
    """Where the simulated vehicle starts, m; None: at the reference position."""

    def __post_init__(self) -> None:
        wire.check_name(self.agent_id, "agent_id")
        ref = self.reference_position
        if len(ref) not in (2, 3) or not all(math.isfinite(v) for v in ref):
            raise AgentConfigError(
                f"reference_position: expected 2 or 3 finite numbers (m), got {ref!r}"
            )
        if self.initial_position is not None and len(self.initial_position) != len(ref):
            raise AgentConfigError(
                "initial_position: must have the same length as reference_position"
            )


Columns = tuple[Any, ...]
"""K agents' vectors by coordinate: dim arrays of shape (K,), or dim floats in a block of
one."""

Setpoints = tuple[Columns, Columns, Columns]
"""K agents' setpoints: (position m, velocity m/s, acceleration m/s^2), each :data:`Columns`."""


class _Split(Exception):  # noqa: N818 (control flow inside AgentBlock, never raised out of it)
    """Some agents of a block are within their budget at a join and others are not."""

    def __init__(self, missed: np.ndarray) -> None:
        super().__init__()
        self.missed = missed


def _names(ids: Sequence[str]) -> str:
    """Agent ids for a log line: all of a few, the ends of many."""
    return ",".join(ids) if len(ids) <= 4 else f"{ids[0]}..{ids[-1]} ({len(ids)} agents)"


class AgentBlock:
    """K agents' decisions, no I/O: one vectorised evaluation and vehicle step per tick.

    The agents of a block share every decision (which map, which state, when to join, the
    stop they fly); only their reference positions and vehicles differ.  So a tick evaluates
    the map once for all K (:func:`firmware_sim.evaluator.evaluate` on coordinate arrays: the
    same arithmetic as for one agent, bit for bit) and integrates the K vehicles as arrays
    (:meth:`firmware_sim.vehicles.VehicleModel.step_columns`).  The one decision that can
    differ is a join (each agent within its budget of its own setpoint, or not): when it does,
    the block splits into the agents that join and those that miss the start, and each part
    redoes the tick from where the block stood (:meth:`advance` returns the parts).  A
    single agent is a block of one (:class:`AgentCore`).

    specs: the agents (K >= 1, one dimension, ids unique).
    model: their vehicle model (the dimension of the reference positions; it must integrate as
        arrays, :attr:`firmware_sim.vehicles.VehicleModel.array_command`, or loop over its
        step).
    start_time_unix_s: when the simulated vehicles' state is first valid, s since the epoch
        (agent clock).
    tracking_budget_m: the plan's tracking budget (scenario limits.tracking_error_m), m, >= 0:
        how far from its setpoint an agent may be at t = 0 and still join.
    join_slack_m: slack added to that budget, m, >= 0.
    max_clock_offset_s: the bound on the clock offset and its uncertainty, s, > 0.
    """

    def __init__(
        self,
        specs: Sequence[AgentSpec],
        model: VehicleModel,
        start_time_unix_s: float,
        *,
        tracking_budget_m: float = 0.0,
        join_slack_m: float = DEFAULT_JOIN_SLACK_M,
        max_clock_offset_s: float = DEFAULT_MAX_OFFSET_S,
    ) -> None:
        if not specs:
            raise AgentConfigError("specs: a block holds at least one agent")
        ids = [s.agent_id for s in specs]
        if len(set(ids)) != len(ids):
            raise AgentConfigError(f"agent ids must be unique, got {ids}")
        for s in specs:
            if model.dim != len(s.reference_position):
                raise AgentConfigError(
                    f"reference_position of {s.agent_id}: length {len(s.reference_position)} "
                    f"does not match the {model.dim}-D vehicle model; give {model.dim} "
                    "coordinates"
                )
        for name, value in (
            ("tracking_budget_m", tracking_budget_m),
            ("join_slack_m", join_slack_m),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise AgentConfigError(f"{name}: must be a finite number >= 0 (m), got {value!r}")
        if not (math.isfinite(max_clock_offset_s) and max_clock_offset_s > 0):
            raise AgentConfigError(
                f"max_clock_offset_s: must be a finite number > 0 (s), got {max_clock_offset_s!r}"
            )
        self.agent_ids: tuple[str, ...] = tuple(ids)
        """The agents' ids, length K."""
        self.model = model
        self.tracking_budget_m = float(tracking_budget_m)
        self.join_slack_m = float(join_slack_m)
        self.max_clock_offset_s = float(max_clock_offset_s)
        dim = model.dim
        ref = np.array([s.reference_position for s in specs], dtype=float).reshape(-1, dim)
        start = np.array(
            [s.initial_position or s.reference_position for s in specs], dtype=float
        ).reshape(-1, dim)
        # a block of one flies plain floats (the evaluator's and the vehicle's scalar path, a
        # few microseconds a tick); a block of many, arrays of shape (K,): the same code and
        # the same arithmetic either way
        self._one = len(ids) == 1
        self.references: Columns = self._columns(ref.T)
        """The reference positions X_i by coordinate, m: dim arrays of shape (K,) (floats for
        a block of one)."""
        rest = model.at_rest(tuple(0.0 for _ in range(dim))).command
        self.position: Columns = self._columns(start.T)
        """The vehicles' positions, m, ENU, by coordinate, as :attr:`references`."""
        self.velocity: Columns = self._zeros()
        """Their velocities, m/s, by coordinate."""
        self.command: Columns = self._columns(np.repeat([rest], len(ids), axis=0).T)
        """Their last commands (force 2-D, thrust 3-D), N, by coordinate."""
        self.setpoint: Setpoints = (self.position, self._zeros(), self._zeros())
        """The setpoints of the last tick, by coordinate."""
        self.command_kind = wire.COMMAND_THRUST if dim == 3 else wire.COMMAND_FORCE
        self.joined: str | None = None
        """The mission these agents joined (fly), or None."""
        self.missed: set[str] = set()
        """Missions whose start these agents missed (they never join them)."""
        self.refusal: str | None = None
        """Why the agents may not join now (their clock), or None."""
        self.mode = wire.STATE_IDLE
        """The agents' state (:data:`firmware_sim.wire.AGENT_STATES`) at the last tick."""
        self.t_unix_s = float(start_time_unix_s)
        """The time the vehicles' state is at, s since the epoch (agent clock)."""
        self._state_t: float | None = None
        self._offset_flown: float | None = None
        """The clock offset (s) the last tick flew on, or None before the first tick."""
        self._hold: Columns | None = self.position
        self._hold_for: tuple[str, int, str] | None = None
        self._stop: tuple[tuple[str, int, float], Stop] | None = None
        self._decided: tuple[float, float | None] | None = None
        """(mission time t s, t_h s or None) of the last setpoint taken from the map or its
        stop; None when the last decision was a hold."""
        self._stopped: tuple[str, int] | None = None
        """(mission, map version) of the last stop these agents flew: a later map version of
        that mission (a resume) is joined again as at a start."""
        self._flown: VerifiedMap | None = None
        """The map whose setpoints these agents last flew (kept while a later version of the
        same mission waits for its t = 0)."""

    def __len__(self) -> int:
        return len(self.agent_ids)

    def _columns(self, rows: Any) -> Columns:
        """values by coordinate (dim sequences of K numbers) as this block holds them."""
        if self._one:
            return tuple(float(np.ravel(c)[0]) for c in rows)
        return tuple(np.array(c, dtype=float).reshape(len(self)) for c in rows)

    def _zeros(self) -> Columns:
        return self._columns(np.zeros((self.model.dim, len(self))))

    @property
    def dim(self) -> int:
        """Space dimension, 2 or 3."""
        return self.model.dim

    # -- splitting -------------------------------------------------------------------------

    def _take(self, rows: np.ndarray) -> AgentBlock:
        """A copy of this block holding only the agents at rows (integer positions)."""
        part = copy.copy(self)
        part.agent_ids = tuple(self.agent_ids[i] for i in rows.tolist())

        def cols(c: Columns | None) -> Any:
            return None if c is None else tuple(a[rows] for a in c)

        part.references = cols(self.references)
        part.position = cols(self.position)
        part.velocity = cols(self.velocity)
        part.command = cols(self.command)
        part.setpoint = (cols(self.setpoint[0]), cols(self.setpoint[1]), cols(self.setpoint[2]))
        part._hold = cols(self._hold)
        part.missed = set(self.missed)
        return part

    def _may_join(self, vm: VerifiedMap | None) -> bool:
        """Whether a tick on vm may decide a join (then :meth:`advance` keeps a copy to split
        from)."""
        return (
            len(self) > 1
            and vm is not None
            and (self.joined != vm.mission_id or vm is not self._flown)
        )

    # -- the map's setpoints ---------------------------------------------------------------

    def _plan_stop(self, vm: VerifiedMap, t_h: float) -> Stop:
        """plan_stop(vm's map, t_h), computed once per (mission, version, t_h)."""
        key = (vm.mission_id, vm.plan_version, t_h)
        if self._stop is None or self._stop[0] != key:
            assert vm.motion_map is not None
            self._stop = (key, plan_stop(vm.motion_map, t_h))
        return self._stop[1]

    def _right_limit(
        self,
        vm: VerifiedMap | None,
        before: tuple[float, float | None] | None,
        a0: Columns,
    ) -> Columns:
        """The acceleration a piece starts from: a0, the previous setpoint's, unless the stop
        switched on between that setpoint (at mission time before[0]) and this one; then the
        stop's at t_h from the right (its acceleration steps there, within the limits; the
        mean with the left value would bias the feed-forward by half the step)."""
        now = self._decided
        if vm is None or before is None or now is None or now[1] is None:
            return a0
        t_prev, t_h = before[0], now[1]
        if not t_prev <= t_h < now[0]:
            return a0
        return self._setpoint(vm, math.nextafter(t_h, math.inf), t_h)[2]

    def _switch_local(
        self, vm: VerifiedMap | None, now_server_s: float, offset_s: float
    ) -> float | None:
        """Just before the stop in force switches on (its t_h), on the agents' clock, s; None
        without a stop.  1 us early, so that deciding there (server time = agent time +
        offset_s) still reads the map's setpoint and acceleration (the left limit)."""
        if vm is None or vm.motion_map is None:
            return None
        t_h, _ = stop_in_force(vm, now_server_s)
        if t_h is None:
            return None
        return vm.start_time_unix_s + t_h - 1e-6 - offset_s

    def _setpoint(self, vm: VerifiedMap, t: float, t_h: float | None) -> Setpoints:
        """The agents' setpoints at mission time t, s: the map's, or its stop's from t_h (s)
        on (the onboard evaluator on the reference coordinates as arrays)."""
        assert vm.motion_map is not None
        X = self.references
        if t_h is None:
            out = evaluate(vm.motion_map, t, X)
        else:
            out = self._plan_stop(vm, t_h).setpoint(vm.motion_map, t, X)
        return out

    def _hold_here(self, key: tuple[str, int, str]) -> Columns:
        if self._hold_for != key or self._hold is None:
            self._hold = self.position
            self._hold_for = key
        return self._hold

    # -- deciding --------------------------------------------------------------------------

    def decide(
        self, vm: VerifiedMap | None, now_unix_s: float, refusal: str | None = None
    ) -> tuple[str, Setpoints]:
        """The agents' state name and setpoints (m, m/s, m/s^2, by coordinate) at now_unix_s
        (s, the server's clock).

        refusal: why the agents' clock does not allow them to join (None: it does).  Deciding
        may join the agents to vm's mission, or mark that mission missed (module doc).
        """
        zero = self._zeros()

        def hold(state: str, key: tuple[str, int, str]) -> tuple[str, Setpoints]:
            return state, (self._hold_here(key), zero, zero)

        if vm is None:
            if refusal is not None:
                return hold(wire.STATE_UNSYNCED, ("", 0, "unsynced"))
            return hold(wire.STATE_IDLE, ("", 0, "idle"))
        mission, version = vm.mission_id, vm.plan_version
        if vm.withdrawn:
            return hold(wire.STATE_WITHDRAWN, (mission, version, "withdrawn"))
        t_h, expired = stop_in_force(vm, now_unix_s)
        m = vm.motion_map
        if m is None or m.dim != self.dim:  # a map for another dimension is never flown
            if expired:
                return hold(wire.STATE_EXPIRED, (mission, version, "expired"))
            return hold(wire.STATE_IDLE, (mission, version, "dim"))
        t = now_unix_s - vm.start_time_unix_s
        prev = self._flown
        if (
            prev is not None
            and prev is not vm
            and prev.mission_id == mission
            and version > prev.plan_version
            and prev.stop is not None
            and self.joined == mission
            and t < 0.0
        ):
            # a later plan version handed over at its t = 0 (a replan around a pop-up
            # obstacle, a landing): until then these agents fly the certified stop of the map
            # they joined, which comes to rest where the new map starts; holding "here"
            # instead would be an uncertified step from speed
            return self.decide(prev, now_unix_s, refusal)
        if (
            self.joined == mission
            and self._stopped is not None
            and self._stopped[0] == mission
            and version > self._stopped[1]
        ):
            # a newer map after a stop (a resume): joined again only from where the stop left
            # the vehicles, each within its budget of the new map's setpoint
            self.joined = None
            self._stopped = None
        if self.joined != mission:
            if expired:
                return hold(wire.STATE_EXPIRED, (mission, version, "expired"))
            if mission in self.missed:
                return hold(wire.STATE_MISSED_START, (mission, 0, "missed"))
            if refusal is not None:
                return hold(wire.STATE_UNSYNCED, (mission, 0, "unsynced"))
            if t < 0.0:
                return hold(wire.STATE_WAITING, (mission, 0, "waiting"))
            sp = self._setpoint(vm, t, t_h)
            # each vehicle's position is compared with its setpoint at the same instant
            # (within a late tick, the state is one piece behind the time decided for)
            t_pos = t if self._state_t is None else self._state_t - vm.start_time_unix_s
            then = sp[0] if t_pos == t else self._setpoint(vm, t_pos, t_h)[0]
            off = np.sqrt(sum((p - q) ** 2 for p, q in zip(self.position, then, strict=True)))
            far = np.logical_not(off <= self.tracking_budget_m + self.join_slack_m)  # NaN: far
            if far.any() and not far.all():
                raise _Split(far)
            if far.all():
                self.missed.add(mission)
                log.warning(
                    "%s: missed the start of mission %s: %.3f m (worst) from the setpoint at "
                    "t = %.3f s (budget %.3g m + slack %.3g m); holding, the mission goes on "
                    "without them",
                    _names(self.agent_ids),
                    mission,
                    float(np.max(off)),
                    t,
                    self.tracking_budget_m,
                    self.join_slack_m,
                )
                return hold(wire.STATE_MISSED_START, (mission, 0, "missed"))
            self.joined = mission
            log.info("%s: joined mission %s at t = %.3f s", _names(self.agent_ids), mission, t)
        else:
            sp = self._setpoint(vm, t, t_h)
        self._hold_for = None
        self._decided = (t, t_h)
        self._flown = vm
        if t_h is not None and t > t_h:
            if self._stopped != (mission, version):
                self._stopped = (mission, version)
                log.info(
                    "%s: %s mission %s at t_h = %.3f s (now t = %.3f s)",
                    _names(self.agent_ids),
                    "expired: stopping" if expired else "stopping",
                    mission,
                    t_h,
                    t,
                )
            if expired:
                return wire.STATE_EXPIRED, sp
            if t < self._plan_stop(vm, t_h).t_rest_s:
                return wire.STATE_STOPPING, sp
            assert vm.stop is not None
            return (
                wire.STATE_PAUSED if vm.stop.kind == wire.STOP_PAUSE else wire.STATE_STOPPED
            ), sp
        if t < m.duration_s:
            return wire.STATE_FLYING, sp
        return wire.STATE_AT_GOAL, sp

    def place_on_map(
        self, vm: VerifiedMap, now_unix_s: float, clock: ClockEstimate = EXACT
    ) -> None:
        """Put the simulated vehicles on their setpoints at now_unix_s (s, agent clock; the map
        is evaluated on the server's, now_unix_s + clock.offset_s).

        For a late start: a restarted process whose vehicles are already flying the map (they
        then join at the next tick, being on their setpoints); a stopped or expired map places
        them on its stop's setpoints.
        """
        if vm.motion_map is None or vm.motion_map.dim != self.dim:
            return
        t = now_unix_s + clock.offset_s - vm.start_time_unix_s
        t_h, _ = stop_in_force(vm, now_unix_s + clock.offset_s)
        p, v, a = self._setpoint(vm, t, t_h)
        rest = self.model.at_rest(tuple(0.0 for _ in range(self.dim))).command
        self.position = self._columns(p)
        self.velocity = self._columns(v)
        self.command = self._columns(np.repeat([rest], len(self), axis=0).T)
        self.setpoint = (self.position, self._columns(v), self._columns(a))
        self.mode = wire.STATE_FLYING
        self.t_unix_s = now_unix_s

    # -- ticking ---------------------------------------------------------------------------

    def advance(
        self,
        vm: VerifiedMap | None,
        now_unix_s: float,
        clock: ClockEstimate | None = EXACT,
    ) -> list[AgentBlock]:
        """Advance to now_unix_s (s since the epoch, agent clock): this block, or the parts it
        split into at a join (each advanced to now_unix_s, and in the order of its agents:
        the ones that joined first).

        clock: the agents' estimate of the server's clock (None: unknown, so they do not join);
            the default :data:`firmware_sim.clock.EXACT` says now_unix_s already is the
            server's time (a simulation on one clock).
        """
        before = self._take(np.arange(len(self))) if self._may_join(vm) else None
        try:
            self._advance(vm, now_unix_s, clock)
        except _Split as split:
            assert before is not None
            parts: list[AgentBlock] = []
            for rows in (np.flatnonzero(~split.missed), np.flatnonzero(split.missed)):
                parts.extend(before._take(rows).advance(vm, now_unix_s, clock))
            return parts
        return [self]

    def _advance(
        self, vm: VerifiedMap | None, now_unix_s: float, clock: ClockEstimate | None
    ) -> None:
        offset = 0.0 if clock is None else clock.offset_s
        offset_before, self._offset_flown = self._offset_flown, offset
        refusal = clock_refusal(clock, self.max_clock_offset_s)
        if refusal != self.refusal:
            if refusal is not None:
                log.warning("%s: not flying: %s", _names(self.agent_ids), refusal)
            elif self.refusal is not None:
                log.info(
                    "%s: clock synchronised (offset %+.1f ms)",
                    _names(self.agent_ids),
                    offset * 1e3,
                )
            self.refusal = refusal
        dt = now_unix_s - self.t_unix_s
        if dt > 0.0:
            # A late tick (the process was descheduled) is simulated in pieces of at most
            # SUBSTEP_S, each driven by the map at its own time, as a controller that had kept
            # running would have; gaps beyond MAX_STEP_S are clipped.
            dt_sim = min(dt, MAX_STEP_S)
            # A slewed clock (firmware_sim.clock.slewed) warps the mission time flown:
            # tau(t) = t + offset(t), the offset moving at rate r since the last tick.  The
            # vehicles are driven along the map at tau, with its derivatives in agent time
            # (velocity x (1 + r), acceleration x (1 + r)^2), and the offset moves linearly
            # within the tick: fed the map's own derivatives, a vehicle lags a warped map by
            # about kd r v / kp (4 cm at 1 % and 8 m/s, measured), and the checker rightly
            # calls that a tracking error.  A step (a rate beyond MAX_WARP_RATE, or a first
            # clock) is not a warp: the tick flies the new offset throughout, as before.
            rate = 0.0 if offset_before is None else (offset - offset_before) / dt
            if not (abs(rate) <= MAX_WARP_RATE and self.mode in _MAP_STATES):
                rate = 0.0
            n = max(1, math.ceil(dt_sim / SUBSTEP_S - 1e-9))
            t_from = now_unix_s - dt_sim
            ends = [t_from + dt_sim * k / n for k in range(1, n)] + [now_unix_s]
            # a stop's acceleration steps in at t_h: a piece straddling it is split there, so
            # the vehicles fly the map's feed-forward up to t_h and the stop's after it
            switch = self._switch_local(vm, now_unix_s + offset, offset)
            if switch is not None and t_from < switch < now_unix_s:
                ends = sorted([*ends, switch])
            t_prev = t_from
            for t_k in ends:
                self._state_t = t_prev + offset - rate * (now_unix_s - t_prev)
                before = self._decided
                self._decided = None
                mode, setpoint = self.decide(vm, t_k + offset - rate * (now_unix_s - t_k), refusal)
                drive = self.setpoint
                if self.mode in _MAP_STATES and mode in _MAP_STATES:
                    # The map is known at any time, so the piece's feed-forward is the mean of
                    # its end accelerations: no jerk x dt / 2 bias, as a held one would have.
                    p, v, a0 = self.setpoint
                    a1 = setpoint[2]
                    a0 = self._right_limit(vm, before, a0)
                    if rate == 0.0:
                        drive = (p, v, tuple(0.5 * (x + y) for x, y in zip(a0, a1, strict=True)))
                    else:  # warped (see above); exact for r = 0, which keeps that path as is
                        w, w2 = 1.0 + rate, (1.0 + rate) ** 2
                        drive = (
                            p,
                            tuple(x * w for x in v),
                            tuple(0.5 * (x + y) * w2 for x, y in zip(a0, a1, strict=True)),
                        )
                self.position, self.velocity, self.command = self.model.step_columns(
                    self.position, self.velocity, self.command, drive, t_k - t_prev
                )
                self.mode, self.setpoint = mode, setpoint
                t_prev = t_k
            self.t_unix_s = now_unix_s
        else:
            self._state_t = now_unix_s + offset
            self._decided = None
            self.mode, self.setpoint = self.decide(vm, now_unix_s + offset, refusal)
        self._state_t = None

    def columns(
        self,
        vm: VerifiedMap | None,
        now_unix_s: float,
        clock: ClockEstimate | None = EXACT,
    ) -> wire.TelemetryColumns:
        """The agents' telemetry samples at the last tick (which ran at now_unix_s, s, agent
        clock, on vm with clock) as columns: stamped on the server's clock."""
        return block_columns(self, vm, now_unix_s, clock)


def block_columns(
    block: Any, source: Any, now_unix_s: float, clock: ClockEstimate | None
) -> wire.TelemetryColumns:
    """A block's telemetry at its last tick as columns, stamped on the server's clock.

    block: an :class:`AgentBlock` or a :class:`firmware_sim.follower.FollowerBlock` (its
        ``agent_ids``, ``mode``, ``command_kind``, and ``position``, ``velocity``, ``command``,
        ``setpoint`` by coordinate).
    source: what it flew: a verified map or a leader view (its ``mission_id`` and
        ``plan_version``), or None.
    now_unix_s: the tick's time, s (agent clock); clock: its estimate of the server's clock.
    """
    k_n = len(block.agent_ids)
    offset = 0.0 if clock is None else clock.offset_s
    pos = np.column_stack(block.position)
    sp = [np.column_stack(np.broadcast_arrays(*part, subok=False)) for part in block.setpoint]
    cmd = np.column_stack(block.command)
    return wire.TelemetryColumns(
        agent_ids=block.agent_ids,
        maps=(
            (
                None if source is None else source.mission_id,
                None if source is None else source.plan_version,
            ),
        ),
        map_index=np.zeros(k_n, dtype=np.intp),
        state_codes=np.full(k_n, wire.STATE_CODES[block.mode], dtype=np.int8),
        kind_codes=np.full(k_n, wire.COMMAND_KINDS.index(block.command_kind), dtype=np.int8),
        t_unix_s=np.full(k_n, now_unix_s + offset),
        clock_offset_s=np.full(k_n, np.nan if clock is None else clock.offset_s),
        clock_uncertainty_s=np.full(k_n, np.nan if clock is None else clock.uncertainty_s),
        command_N=np.sqrt(np.sum(cmd * cmd, axis=1)),
        tracking_error_m=np.sqrt(np.sum((pos - sp[0]) ** 2, axis=1)),
        position=pos,
        velocity=np.column_stack(block.velocity),
        command=cmd,
        setpoint_position=sp[0],
        setpoint_velocity=sp[1],
        setpoint_acceleration=sp[2],
    )


class AgentCore(AgentBlock):
    """One agent's decisions, no I/O: a block of one (:class:`AgentBlock`), whose tick returns
    its telemetry sample.

    spec: the agent's id and reference position.
    model: its vehicle model (dimension must match the reference position).
    start_time_unix_s, tracking_budget_m, join_slack_m, max_clock_offset_s: as for
        :class:`AgentBlock`.
    """

    def __init__(
        self,
        spec: AgentSpec,
        model: VehicleModel,
        start_time_unix_s: float,
        *,
        tracking_budget_m: float = 0.0,
        join_slack_m: float = DEFAULT_JOIN_SLACK_M,
        max_clock_offset_s: float = DEFAULT_MAX_OFFSET_S,
    ) -> None:
        super().__init__(
            [spec],
            model,
            start_time_unix_s,
            tracking_budget_m=tracking_budget_m,
            join_slack_m=join_slack_m,
            max_clock_offset_s=max_clock_offset_s,
        )
        self.spec = spec

    @property
    def state(self) -> VehicleState:
        """The vehicle's state now (position m, velocity m/s, command N)."""
        return VehicleState(
            position=tuple(float(c) for c in self.position),
            velocity=tuple(float(c) for c in self.velocity),
            command=tuple(float(c) for c in self.command),
        )

    def tick(
        self,
        vm: VerifiedMap | None,
        now_unix_s: float,
        clock: ClockEstimate | None = EXACT,
    ) -> wire.TelemetrySample:
        """Advance to now_unix_s (s since the epoch, agent clock) and return this tick's
        telemetry sample (see :meth:`AgentBlock.advance`; one agent never splits)."""
        (part,) = self.advance(vm, now_unix_s, clock)
        assert part is self
        return self.columns(vm, now_unix_s, clock).sample(0)


class AgentRunner:
    """K agents in one process, sharing one session and one :class:`MapReceiver`.

    session: an open Zenoh client session.
    fleet: the fleet name.
    specs: the agents hosted here (K >= 1), each with its own reference position.
    model_factory: makes the agents' vehicle model (called once: the agents of a process share
        one model, integrated as arrays).
    receiver: the map receiver (not yet started; :meth:`run` starts it).
    rate_hz: control rate, Hz (default 50).
    telemetry_rate_hz: telemetry rate, Hz (default 20, at most rate_hz): at each telemetry tick
        one batch (:func:`firmware_sim.wire.build_telemetry_batch`) of every hosted agent's
        sample is put on :func:`firmware_sim.wire.batch_key` of identity.
    identity: the process's enrolled identity name (its credentials' ``identity.json``);
        None: ``agent-<first agent>`` (an open bus).
    clock: wall clock, s since the Unix epoch (the agent's own; the offset to the server's is
        estimated by clock_sync).
    sleep: sleeps for a number of seconds.
    join_on_map: place each vehicle on its setpoint when the first map arrives (late start).
    clock_sync: the clock offset estimate (default: a :class:`firmware_sim.zlink.ClockSync` on
        session, reading clock; :meth:`run` starts and closes it).
    tracking_budget_m: the plan's tracking budget, m (see :class:`AgentCore`).
    max_clock_offset_s: the bound on the clock offset and its uncertainty, s.
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        specs: Sequence[AgentSpec],
        model_factory: Callable[[], VehicleModel],
        receiver: MapReceiver,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        telemetry_rate_hz: float = DEFAULT_TELEMETRY_RATE_HZ,
        identity: str | None = None,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
        join_on_map: bool = False,
        clock_sync: ClockSync | None = None,
        tracking_budget_m: float = 0.0,
        max_clock_offset_s: float = DEFAULT_MAX_OFFSET_S,
        briefs: Any = None,
        leader_lie_m: Sequence[float] | None = None,
    ) -> None:
        if not specs:
            raise AgentConfigError("specs: host at least one agent")
        if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= 1000.0):
            raise AgentConfigError(f"rate_hz: must be in (0, 1000] Hz, got {rate_hz!r}")
        if not (math.isfinite(telemetry_rate_hz) and 0.0 < telemetry_rate_hz <= rate_hz):
            raise AgentConfigError(
                f"telemetry_rate_hz: must be in (0, rate_hz = {rate_hz:g}] Hz, got "
                f"{telemetry_rate_hz!r} (--telemetry-rate at most --rate)"
            )
        ids = [s.agent_id for s in specs]
        if len(set(ids)) != len(ids):
            raise AgentConfigError(f"agent ids must be unique, got {ids}")
        self.identity = wire.check_name(identity or f"agent-{ids[0]}", "identity")
        self.telemetry_rate_hz = float(telemetry_rate_hz)
        self._telemetry_slot: int | None = None
        self._clock_flown: ClockEstimate | None = None
        """The clock estimate the last tick flew on (:func:`firmware_sim.clock.slewed`)."""
        self._clock_at = -math.inf
        self.batches_sent = 0
        """Telemetry batches put so far."""
        self.session = session
        self.fleet = wire.check_name(fleet, "fleet")
        self.rate_hz = float(rate_hz)
        self.clock = clock
        self.sleep = sleep
        self.blocks: list[AgentBlock] = [
            AgentBlock(
                specs,
                model_factory(),
                clock(),
                tracking_budget_m=tracking_budget_m,
                max_clock_offset_s=max_clock_offset_s,
            )
        ]
        """The hosted agents in blocks that share their decisions (one at first; a join that
        some agents miss splits one, :meth:`AgentBlock.advance`)."""
        self.agent_ids: tuple[str, ...] = tuple(ids)
        """The hosted agents' ids, in the order given."""
        self.clock_sync = clock_sync or ClockSync(session, self.fleet, clock=clock)
        self.receiver = receiver
        self._rejections: list[Rejection] = []
        self._rej_lock = threading.Lock()
        previous = receiver.on_reject

        def on_reject(r: Rejection) -> None:
            with self._rej_lock:
                self._rejections.append(r)
            if previous is not None:
                previous(r)

        receiver.on_reject = on_reject
        self.ticks = 0
        """Ticks run so far."""
        self.join_on_map = join_on_map
        self._joined = False
        self.briefs = briefs
        """Leaders mode: a :class:`firmware_sim.follower.LeaderFeed` (None: never lead).  A hosted
        agent whose reference position is a leader's in the brief of the mission it flies
        streams its setpoint state every stream period (:mod:`firmware_sim.leader_wire`)."""
        self._leads: dict[tuple[str, int, int], list[tuple[int, int, int]]] = {}
        self._lead_slot: int | None = None
        self.leader_states_sent = 0
        """Leader states put so far."""
        self.leader_lie_m = None if leader_lie_m is None else tuple(float(x) for x in leader_lie_m)
        """TEST AID: added to every streamed leader position from t = 1 s on, m (a lying leader,
        for the checker to catch); None: the truth."""

    def run(
        self,
        *,
        stop: threading.Event | None = None,
        duration_s: float | None = None,
        max_ticks: int | None = None,
        query_timeout_s: float = 2.0,
    ) -> int:
        """Fly until stop is set, duration_s (s) has passed or max_ticks ticks ran.

        At least one bound is required.  Returns the number of ticks run.
        """
        if stop is None and duration_s is None and max_ticks is None:
            raise AgentConfigError("run: give stop, duration_s or max_ticks so the loop ends")
        pubs: list[Any] = []
        tokens: list[Any] = []
        try:
            pubs.append(self.session.declare_publisher(wire.batch_key(self.fleet, self.identity)))
            for aid in self.agent_ids:
                tokens.append(
                    self.session.liveliness().declare_token(wire.alive_key(self.fleet, aid))
                )
            self.clock_sync.start()
            if self.briefs is not None:
                self.briefs.start()
            self.receiver.start(query_timeout_s)
            period = 1.0 / self.rate_hz
            t_begin = self.clock()
            due = grid_instant(t_begin, period, 0.0, math.ceil)
            end = math.inf if duration_s is None else t_begin + float(duration_s)
            while True:
                if stop is not None and stop.is_set():
                    break
                if max_ticks is not None and self.ticks >= max_ticks:
                    break
                now = self.clock()
                if now >= end:
                    break
                if now < due:
                    self.sleep(min(due - now, period))
                    continue
                clock = self._clock_to_fly(now)
                offset = 0.0 if clock is None else clock.offset_s
                # on the grid of the clock flown now (a first or newer estimate moves it)
                snapped = grid_instant(due, period, offset, round)
                if snapped > now:
                    due = snapped
                    continue
                due = snapped
                if now - due > period:  # fell behind (a stall): the newest instant, no burst
                    due = grid_instant(now, period, offset, math.floor)
                # the vehicles are simulated to the grid instant (the sample goes out a little
                # after it, as any sample does): every process of the fleet samples in step
                self._tick(pubs, due, clock)
                self.ticks += 1
                following = grid_instant(due + period, period, offset, round)
                due = following if following > due + 0.5 * period else following + period
        finally:
            for tok in tokens:
                _undeclare(tok)
            for pub in pubs:
                _undeclare(pub)
            self.receiver.close()
            if self.briefs is not None:
                self.briefs.close()
            self.clock_sync.close()
        return self.ticks

    def _clock_to_fly(self, now: float) -> ClockEstimate | None:
        """The clock estimate to fly on at now (s, agent clock): the newest, but slewed in
        (:func:`firmware_sim.clock.slewed`) while any hosted agent flies a map (a step of the
        mission time would be a step of every setpoint, an uncertified jump)."""
        estimate = self.clock_sync.estimate(now)
        if any(b.mode in _MAP_STATES for b in self.blocks):
            estimate = slewed(self._clock_flown, estimate, now - self._clock_at)
        self._clock_flown, self._clock_at = estimate, now
        return estimate

    def _tick(self, pubs: list[Any], now: float, estimate: ClockEstimate | None) -> None:
        vm = self.receiver.current()
        if (
            self.join_on_map
            and not self._joined
            and vm is not None
            and not vm.withdrawn
            and estimate is not None
        ):
            self._joined = True
            for block in self.blocks:
                block.place_on_map(vm, now, estimate)

        with self._rej_lock:
            rejections, self._rejections = self._rejections, []
        for aid in self.agent_ids if rejections else ():
            for r in rejections:  # rare: on each agent's own key, as a bridge sends them
                self.session.put(
                    wire.telemetry_key(self.fleet, aid),
                    wire.build_map_rejected(
                        wire.MapRejected(
                            agent_id=aid,
                            t_unix_s=r.t_unix_s,
                            mission_id=r.mission_id,
                            plan_version=r.plan_version,
                            reason=r.reason,
                            detail=r.detail,
                        )
                    ),
                )
        blocks: list[AgentBlock] = []
        for block in self.blocks:
            blocks.extend(block.advance(vm, now, estimate))
        self.blocks = blocks
        if self.briefs is not None and vm is not None and estimate is not None:
            self._lead(vm, now + estimate.offset_s)
        # one batch in each telemetry period of the server's clock (the first control tick in
        # it), so every process reports the same instants; after a stall, the current period
        offset = 0.0 if estimate is None else estimate.offset_s
        slot = math.floor((now + offset) * self.telemetry_rate_hz + 1e-6)
        if slot != self._telemetry_slot:
            self._telemetry_slot = slot
            columns = wire.TelemetryColumns.concat(
                [block.columns(vm, now, estimate) for block in blocks]
            )
            pubs[0].put(wire.build_telemetry_batch(columns, self.identity))
            self.batches_sent += 1

    def _leaders_here(self, brief: Any) -> list[tuple[int, int, int]]:
        """(block, row, leader index) of every hosted leader of brief (computed once)."""
        from firmware_sim.leader_wire import leader_index

        key = (brief.mission_id, brief.plan_version, len(self.blocks))  # a join may split
        if key not in self._leads:
            found = []
            for b, block in enumerate(self.blocks):
                for row in range(len(block)):
                    ref = [float(np.ravel(c)[row]) for c in block.references]
                    k = leader_index(brief, ref)
                    if k is not None:
                        found.append((b, row, k))
            self._leads = {key: found}
            if found:
                log.info(
                    "leading mission %s as leader(s) %s",
                    brief.mission_id,
                    sorted(k for _, _, k in found),
                )
        return self._leads[key]

    def _lead(self, vm: VerifiedMap, now_server_s: float) -> None:
        """Stream each hosted leader's setpoint state, once per stream period (server clock)."""
        from firmware_sim.leader_wire import (
            briefed,
            build_leader_state,
            leader_key,
            leader_state,
            stream_slot,
        )

        brief = briefed(self.briefs.current(), vm)
        if brief is None:
            return
        slot = stream_slot(brief, now_server_s)
        if slot == self._lead_slot:
            return
        self._lead_slot = slot
        t_h, _ = stop_in_force(vm, now_server_s)
        for b, row, k in self._leaders_here(brief):
            if b >= len(self.blocks):
                continue
            block = self.blocks[b]
            waiting = block.mode == wire.STATE_WAITING
            if not waiting and (block.joined != vm.mission_id or block.mode not in _MAP_STATES):
                continue  # a leader that missed its start, or holds, does not lead
            X = tuple(float(np.ravel(c)[row]) for c in block.references)
            stop = None if t_h is None else block._plan_stop(vm, t_h)
            msg = leader_state(vm, brief, k, now_server_s, stop, X, block.mode, self.leader_lie_m)
            self.session.put(leader_key(self.fleet, vm.mission_id, k), build_leader_state(msg))
            self.leader_states_sent += 1


def grid_instant(
    local_s: float, period_s: float, offset_s: float, to_int: Callable[[float], int]
) -> float:
    """An instant of the fleet's tick grid, on this agent's clock, s: k period_s on the
    server's clock (local = server - offset_s), k = to_int((local_s + offset_s) / period_s)
    (math.ceil: the first at or after local_s; math.floor: the last at or before it; round:
    the nearest).  period_s: the control period, s, > 0; offset_s: the server's clock minus
    the agent's, s."""
    k = to_int((local_s + offset_s) / period_s)
    return k * period_s - offset_s


def _undeclare(entity: Any) -> None:
    with contextlib.suppress(zenoh.ZError):
        entity.undeclare()
