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
  stopping mid-flight would be an uncertified move of its own.

:class:`AgentCore` is one agent's logic without I/O (tests drive it with a fake clock);
:class:`AgentRunner` runs K cores in one process against one Zenoh session, each with its own
liveliness token; their telemetry goes out as one batch per telemetry tick on the process's
identity's key (``fleet/<fleet>/batches/<identity>/telemetry``), rejected-map notices on each
agent's own telemetry key.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from firmware_sim import wire
from firmware_sim.clock import DEFAULT_MAX_OFFSET_S, EXACT, ClockEstimate, clock_refusal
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

MAX_STEP_S = 1.0
"""Longest gap simulated after a stall (a descheduled or suspended process), s; longer gaps are
clipped (the simulated vehicle loses that time)."""

SUBSTEP_S = 0.025
"""Longest piece a late tick is simulated in, s (a 50 Hz tick is one piece)."""


_MAP_STATES = (
    wire.STATE_FLYING,
    wire.STATE_AT_GOAL,
    wire.STATE_STOPPING,
    wire.STATE_PAUSED,
    wire.STATE_STOPPED,
    wire.STATE_EXPIRED,
)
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


class AgentCore:
    """One agent's decisions, no I/O: which setpoint, which state, which telemetry.

    spec: the agent's id and reference position.
    model: its vehicle model (dimension must match the reference position).
    start_time_unix_s: when the simulated vehicle's state is first valid, s since the epoch
        (agent clock).
    tracking_budget_m: the plan's tracking budget (scenario limits.tracking_error_m), m, >= 0:
        how far from its setpoint the agent may be at t = 0 and still join.
    join_slack_m: slack added to that budget, m, >= 0.
    max_clock_offset_s: the bound on the clock offset and its uncertainty, s, > 0.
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
        if model.dim != len(spec.reference_position):
            raise AgentConfigError(
                f"reference_position: length {len(spec.reference_position)} does not match the "
                f"{model.dim}-D vehicle model; give {model.dim} coordinates"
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
        self.spec = spec
        self.model = model
        self.tracking_budget_m = float(tracking_budget_m)
        self.join_slack_m = float(join_slack_m)
        self.max_clock_offset_s = float(max_clock_offset_s)
        self.joined: str | None = None
        """The mission this agent joined (flies), or None."""
        self.missed: set[str] = set()
        """Missions whose start this agent missed (it never joins them)."""
        self.refusal: str | None = None
        """Why the agent may not join now (its clock), or None."""
        self._state_t: float | None = None
        self.command_kind = wire.COMMAND_THRUST if model.dim == 3 else wire.COMMAND_FORCE
        self.state: VehicleState = model.at_rest(spec.initial_position or spec.reference_position)
        self.t_unix_s = float(start_time_unix_s)
        zero = tuple(0.0 for _ in spec.reference_position)
        self.setpoint: tuple[Sequence[float], Sequence[float], Sequence[float]] = (
            self.state.position,
            zero,
            zero,
        )
        self.mode = wire.STATE_IDLE
        self._hold: tuple[float, ...] | None = self.state.position
        self._hold_for: tuple[str, int, str] | None = None
        self._stop: tuple[tuple[str, int, float], Stop] | None = None
        self._decided: tuple[float, float | None] | None = None
        """(mission time t s, t_h s or None) of the last setpoint taken from the map or its
        stop; None when the last decision was a hold."""
        self._stopped: tuple[str, int] | None = None
        """(mission, map version) of the last stop this agent flew: a later map version of
        that mission (a resume) is joined again as at a start."""
        self._flown: VerifiedMap | None = None
        """The map whose setpoints this agent last flew (kept while a later version of the
        same mission waits for its t = 0)."""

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
        a0: Sequence[float],
    ) -> Sequence[float]:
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
        """Just before the stop in force switches on (its t_h), on the agent's clock, s; None
        without a stop.  1 us early, so that deciding there (server time = agent time +
        offset_s) still reads the map's setpoint and acceleration (the left limit)."""
        if vm is None or vm.motion_map is None:
            return None
        t_h, _ = stop_in_force(vm, now_server_s)
        if t_h is None:
            return None
        return vm.start_time_unix_s + t_h - 1e-6 - offset_s

    def _setpoint(
        self, vm: VerifiedMap, t: float, t_h: float | None
    ) -> tuple[Sequence[float], Sequence[float], Sequence[float]]:
        """The setpoint at mission time t, s: the map's, or its stop's from t_h (s) on."""
        assert vm.motion_map is not None
        if t_h is None:
            return evaluate(vm.motion_map, t, self.spec.reference_position)
        return self._plan_stop(vm, t_h).setpoint(vm.motion_map, t, self.spec.reference_position)

    def _hold_here(self, key: tuple[str, int, str]) -> tuple[float, ...]:
        if self._hold_for != key or self._hold is None:
            self._hold = self.state.position
            self._hold_for = key
        return self._hold

    def decide(
        self, vm: VerifiedMap | None, now_unix_s: float, refusal: str | None = None
    ) -> tuple[str, tuple[Sequence[float], Sequence[float], Sequence[float]]]:
        """The state name and setpoint (m, m/s, m/s^2, each length dim) at now_unix_s (s,
        the server's clock).

        refusal: why the agent's clock does not allow it to join (None: it does).  Deciding
        may join the agent to vm's mission, or mark that mission missed (module doc).
        """
        dim = self.model.dim
        zero = tuple(0.0 for _ in range(dim))

        def hold(state: str, key: tuple[str, int, str]) -> tuple[str, Any]:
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
        if m is None or m.dim != dim:  # a map for another dimension is never flown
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
            # obstacle, a landing): until then this agent flies the certified stop of the map
            # it joined, which comes to rest where the new map starts; holding "here" instead
            # would be an uncertified step from speed
            return self.decide(prev, now_unix_s, refusal)
        if (
            self.joined == mission
            and self._stopped is not None
            and self._stopped[0] == mission
            and version > self._stopped[1]
        ):
            # a newer map after a stop (a resume): joined again only from where the stop left
            # the vehicle, within its budget of the new map's setpoint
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
            # the vehicle's position is compared with its setpoint at the same instant (within
            # a late tick, the state is one piece behind the time decided for)
            t_pos = t if self._state_t is None else self._state_t - vm.start_time_unix_s
            then = sp[0] if t_pos == t else self._setpoint(vm, t_pos, t_h)[0]
            off = math.dist(self.state.position, then)
            if off > self.tracking_budget_m + self.join_slack_m:
                self.missed.add(mission)
                log.warning(
                    "%s: missed the start of mission %s: %.3f m from its setpoint at t = %.3f s "
                    "(budget %.3g m + slack %.3g m); holding, the mission goes on without it",
                    self.spec.agent_id,
                    mission,
                    off,
                    t,
                    self.tracking_budget_m,
                    self.join_slack_m,
                )
                return hold(wire.STATE_MISSED_START, (mission, 0, "missed"))
            self.joined = mission
            log.info("%s: joined mission %s at t = %.3f s", self.spec.agent_id, mission, t)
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
                    self.spec.agent_id,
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
        """Put the simulated vehicle on its setpoint at now_unix_s (s, agent clock; the map is
        evaluated on the server's, now_unix_s + clock.offset_s).

        For a late start: a restarted process whose vehicle is already flying the map (the
        vehicle then joins at its next tick, being on its setpoint); a stopped or expired map
        places it on its stop's setpoint.
        """
        if vm.motion_map is None or vm.motion_map.dim != self.model.dim:
            return
        t = now_unix_s + clock.offset_s - vm.start_time_unix_s
        t_h, _ = stop_in_force(vm, now_unix_s + clock.offset_s)
        p, v, a = self._setpoint(vm, t, t_h)
        rest = self.model.at_rest(p)
        self.state = VehicleState(position=tuple(p), velocity=tuple(v), command=rest.command)
        self.setpoint = (p, v, a)
        self.mode = wire.STATE_FLYING
        self.t_unix_s = now_unix_s

    def tick(
        self,
        vm: VerifiedMap | None,
        now_unix_s: float,
        clock: ClockEstimate | None = EXACT,
    ) -> wire.TelemetrySample:
        """Advance to now_unix_s (s since the epoch, agent clock) and return this tick's
        telemetry sample.

        clock: the agent's estimate of the server's clock (None: unknown, so the agent does not
            join); the default :data:`firmware_sim.clock.EXACT` says now_unix_s already is the
            server's time (a simulation on one clock).
        """
        offset = 0.0 if clock is None else clock.offset_s
        refusal = clock_refusal(clock, self.max_clock_offset_s)
        if refusal != self.refusal:
            if refusal is not None:
                log.warning("%s: not flying: %s", self.spec.agent_id, refusal)
            elif self.refusal is not None:
                log.info(
                    "%s: clock synchronised (offset %+.1f ms)", self.spec.agent_id, offset * 1e3
                )
            self.refusal = refusal
        dt = now_unix_s - self.t_unix_s
        if dt > 0.0:
            # A late tick (the process was descheduled) is simulated in pieces of at most
            # SUBSTEP_S, each driven by the map at its own time, as a controller that had kept
            # running would have; gaps beyond MAX_STEP_S are clipped.
            dt_sim = min(dt, MAX_STEP_S)
            n = max(1, math.ceil(dt_sim / SUBSTEP_S - 1e-9))
            t_from = now_unix_s - dt_sim
            ends = [t_from + dt_sim * k / n for k in range(1, n)] + [now_unix_s]
            # a stop's acceleration steps in at t_h: a piece straddling it is split there, so
            # the vehicle flies the map's feed-forward up to t_h and the stop's after it
            switch = self._switch_local(vm, now_unix_s + offset, offset)
            if switch is not None and t_from < switch < now_unix_s:
                ends = sorted([*ends, switch])
            t_prev = t_from
            for t_k in ends:
                self._state_t = t_prev + offset
                before = self._decided
                self._decided = None
                mode, setpoint = self.decide(vm, t_k + offset, refusal)
                drive = self.setpoint
                if self.mode in _MAP_STATES and mode in _MAP_STATES:
                    # The map is known at any time, so the piece's feed-forward is the mean of
                    # its end accelerations: no jerk x dt / 2 bias, as a held one would have.
                    p, v, a0 = self.setpoint
                    a1 = setpoint[2]
                    a0 = self._right_limit(vm, before, a0)
                    drive = (p, v, tuple(0.5 * (x + y) for x, y in zip(a0, a1, strict=True)))
                self.state = self.model.step(self.state, drive, t_k - t_prev)
                self.mode, self.setpoint = mode, setpoint
                t_prev = t_k
            self.t_unix_s = now_unix_s
        else:
            self._state_t = now_unix_s + offset
            self._decided = None
            self.mode, self.setpoint = self.decide(vm, now_unix_s + offset, refusal)
        self._state_t = None

        pos = self.state.position
        sp_pos = tuple(self.setpoint[0])
        err = math.sqrt(sum((a - b) ** 2 for a, b in zip(pos, sp_pos, strict=True)))
        return wire.TelemetrySample(
            agent_id=self.spec.agent_id,
            t_unix_s=now_unix_s + offset,
            mission_id=None if vm is None else vm.mission_id,
            plan_version=None if vm is None else vm.plan_version,
            state=self.mode,
            position=pos,
            velocity=self.state.velocity,
            command=self.state.command,
            command_N=self.model.command_magnitude_N(self.state),
            command_kind=self.command_kind,
            setpoint_position=sp_pos,
            setpoint_velocity=tuple(self.setpoint[1]),
            setpoint_acceleration=tuple(self.setpoint[2]),
            tracking_error_m=err,
            clock_offset_s=None if clock is None else clock.offset_s,
            clock_uncertainty_s=None if clock is None else clock.uncertainty_s,
        )


class AgentRunner:
    """K agents in one process, sharing one session and one :class:`MapReceiver`.

    session: an open Zenoh client session.
    fleet: the fleet name.
    specs: the agents hosted here (K >= 1), each with its own reference position.
    model_factory: makes one vehicle model per agent.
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
        self._next_telemetry = -math.inf
        self.batches_sent = 0
        """Telemetry batches put so far."""
        self.session = session
        self.fleet = wire.check_name(fleet, "fleet")
        self.rate_hz = float(rate_hz)
        self.clock = clock
        self.sleep = sleep
        now = clock()
        self.cores = [
            AgentCore(
                s,
                model_factory(),
                now,
                tracking_budget_m=tracking_budget_m,
                max_clock_offset_s=max_clock_offset_s,
            )
            for s in specs
        ]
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
            for core in self.cores:
                aid = core.spec.agent_id
                tokens.append(
                    self.session.liveliness().declare_token(wire.alive_key(self.fleet, aid))
                )
            self.clock_sync.start()
            self.receiver.start(query_timeout_s)
            period = 1.0 / self.rate_hz
            t_begin = self.clock()
            next_tick = t_begin
            end = math.inf if duration_s is None else t_begin + float(duration_s)
            while True:
                if stop is not None and stop.is_set():
                    break
                if max_ticks is not None and self.ticks >= max_ticks:
                    break
                now = self.clock()
                if now >= end:
                    break
                if now < next_tick:
                    self.sleep(min(next_tick - now, period))
                    continue
                self._tick(pubs, now)
                self.ticks += 1
                next_tick += period
                if next_tick < now - period:  # fell behind (stall): skip, do not burst
                    next_tick = now + period
        finally:
            for tok in tokens:
                _undeclare(tok)
            for pub in pubs:
                _undeclare(pub)
            self.receiver.close()
            self.clock_sync.close()
        return self.ticks

    def _tick(self, pubs: list[Any], now: float) -> None:
        vm = self.receiver.current()
        estimate = self.clock_sync.estimate(now)
        if (
            self.join_on_map
            and not self._joined
            and vm is not None
            and not vm.withdrawn
            and estimate is not None
        ):
            self._joined = True
            for core in self.cores:
                core.place_on_map(vm, now, estimate)

        with self._rej_lock:
            rejections, self._rejections = self._rejections, []
        for core in self.cores:
            for r in rejections:  # rare: on each agent's own key, as a bridge sends them
                self.session.put(
                    wire.telemetry_key(self.fleet, core.spec.agent_id),
                    wire.build_map_rejected(
                        wire.MapRejected(
                            agent_id=core.spec.agent_id,
                            t_unix_s=r.t_unix_s,
                            mission_id=r.mission_id,
                            plan_version=r.plan_version,
                            reason=r.reason,
                            detail=r.detail,
                        )
                    ),
                )
        samples = [core.tick(vm, now, estimate) for core in self.cores]
        if now >= self._next_telemetry:
            period = 1.0 / self.telemetry_rate_hz
            # on the telemetry grid; after a stall, from now (no burst)
            self._next_telemetry = max(self._next_telemetry + period, now + 0.5 * period)
            pubs[0].put(wire.build_telemetry_batch(samples, self.identity))
            self.batches_sent += 1


def _undeclare(entity: Any) -> None:
    with contextlib.suppress(zenoh.ZError):
        entity.undeclare()
