"""The MAVLink bridge: one autopilot flies the fleet's verified map, and is watched like an agent.

A bridge stands where an agent process would: it holds the fleet's map through
:class:`firmware_sim.zlink.MapReceiver` (signature, key, fleet and version checked exactly as an
agent does), derives its own vehicle's setpoints locally from its reference position X_i with the
onboard evaluator, and hands them to an :class:`~firmware_sim.mavlink.offboard.OffboardClient`,
which converts ENU to LOCAL_NED, streams SET_POSITION_TARGET_LOCAL_NED at ``rate_hz`` (>= 20) and
runs PX4's sequence (stream first, then OFFBOARD, then arm).  Each LOCAL_POSITION_NED the vehicle
sends is relayed to ``fleet/<fleet>/agents/<agent>/telemetry`` as a
:class:`firmware_sim.wire.TelemetrySample`, and the bridge holds the agent's liveliness token, so
the telemetry checker watches a MAVLink vehicle exactly as it watches an agent process.

States follow :meth:`firmware_sim.agent.AgentCore.decide` (no vehicle moves except along a
certified map):

- *Ground start* (issue 14): when the agent's first setpoint (the map's t = 0, known from
  ``start_position`` or from the map held before arming) is within ``ground_tolerance_m`` of the
  ground's height ``ground_z_m``, the plan takes off itself (its first phase climbs from the
  ground configuration).  The vehicle stands disarmed on the ground where the EKF puts it; with
  ``learn_origin`` the bridge takes the mean of its last ``ground_window`` disarmed
  LOCAL_POSITION_NED samples as its ground position (frozen once it is armed) and puts the
  local frame's origin so that the vehicle stands at its first setpoint (plus ``origin_enu``):
  the EKF's ground offset (PX4 SITL: local z -0.66 to +0.55 m, xy 0.2 m off) is learned, not
  flown.  The offboard client streams on the ground and asks for OFFBOARD and arms only
  ``arm_lead_s`` before t = 0 (:meth:`BridgeCore.may_engage`: PX4 disarms a vehicle that does
  not take off within COM_DISARM_PRFLT), and the map is streamed from t = 0; no approach.
- *Landing*: when the stream ends after the end of a map whose ``end`` is ``"land"``
  (:meth:`BridgeCore.end_action`), the client sends MAV_CMD_NAV_LAND instead of HOLD, waits for
  EXTENDED_SYS_STATE ON_GROUND and disarms if PX4 has not; from the LAND's acceptance the
  telemetry says ``landing``, then ``landed`` (setpoint: the final pose's xy on the ground;
  the tracking error horizontal); the landed position (plan frame) is logged, kept in
  :attr:`BridgeStats.landed_position` and named on ``fleet bridge``'s last line.
- ``idle`` (no map) and ``waiting`` (before t = 0): hold where the vehicle is.  The one exception
  is the *take-off* of a vehicle whose map does not start on the ground: at the bridge's first
  engagement (armed, OFFBOARD) it flies an *approach*, a minimum-jerk straight line from where the
  vehicle is to the reference, peak acceleration ``approach_acc_mps2``, and only before the
  mission's start: with a map held, the approach is flown only if it ends before t = 0 (else the
  vehicle stays where it is).  A later engagement (a new mission after the end of one, a restarted
  client) never approaches: the vehicle holds where it is.  The approach's setpoints are the ones
  reported (and the tracking error is measured against them).  (Issue 14 makes the take-off a
  certified leg.)
- At the first instant at or after t = 0 the vehicle joins only within ``tracking_budget_m``
  (plus ``join_slack_m``) of its setpoint; otherwise it is ``missed_start`` for that mission:
  the stream ends and PX4 holds where the vehicle is.
- ``unsynced``: the clock offset to the server's (:class:`firmware_sim.zlink.ClockSync`) is
  unknown or beyond ``max_clock_offset_s``: no take-off, no joining; hold.  Setpoints are
  evaluated, and telemetry stamped, on the server's clock (local + offset).  Once joined, a new
  offset estimate is slewed in (:func:`firmware_sim.clock.slewed`), never stepped, and a lost
  one keeps the offset flown.
- ``flying``: the map's setpoint x_i(t), v_i(t), a_i(t).
- ``stopping``, then ``paused`` or ``stopped``: a signed stop (pause, abort) of the map held.
  From its t_h on the stream carries the stop's setpoints, ``plan_stop(map, t_h)``
  (:mod:`firmware_sim.stop`), to rest on the vehicle's own certified path (a stop received late
  is flown at the current time: it is a function of time); ``end_settle_s`` after rest the
  stream ends and PX4 holds there.  A later map version of the mission (a resume) is joined
  again as at a start.
- ``expired`` (validity over, no renewal): the same certified stop, performed by the bridge
  itself from the validity end (``plan_stop(map, t_expiry)``), then the stream ends as above.
- ``at_goal`` (after the end, once ``end_settle_s`` has passed) and ``withdrawn`` (aborted):
  the stream ends for good (the source returns None), the client asks for HOLD and PX4 holds
  where the vehicle is.  Stale setpoints are never streamed.  Telemetry goes on: ``at_goal``
  reports the map's final pose as its setpoint, a stop its rest pose, ``withdrawn`` the
  position where the vehicle was when it began to hold.

Clocks: setpoints are evaluated, and telemetry stamped, on the fleet's clock (the bridge's clock
plus the offset to the server's, as an agent's).  The vehicle stamps its samples with its own
clock (``time_boot_ms``), which neither starts at the epoch nor runs at wall rate (PX4 SITL's
ran 1.5 % slow): the bridge answers the vehicle's TIMESYNC and PING requests, sends TIMESYNC
requests of its own and fits the vehicle's clock, offset and rate, against its own
(:mod:`firmware_sim.mavlink.timesync`); each sample's time is its ``time_boot_ms`` mapped
through that fit (:func:`sample_time`), never later than its arrival, or its arrival time while
no fit is good to ``max_clock_offset_s``.  Setpoints carry the vehicle's clock of their instant
in ``time_boot_ms`` once the fit is known.

Frames: the plan's frame and the vehicle's local frame are both ENU; ``origin_enu`` is the plan
position of the local frame's origin (the vehicle's home), so ``plan = local + origin``
(:attr:`BridgeCore.origin`, learned on a ground start, above).

Thrust: the relayed thrust is ATTITUDE_TARGET's normalised thrust times the airframe's maximum
(:attr:`firmware_sim.mavlink.offboard.OffboardClient.max_thrust_N`: a vehicle profile's, else
the vehicle's own parameters read with PARAM_REQUEST_READ, PX4 SIH: SIH_T_MAX x CA_ROTOR_COUNT).

Failures: a vehicle that does not answer, refuses arming or OFFBOARD fails the client (after its
own bounded retries); the bridge then starts a new client up to ``max_restarts`` times, but only
when the vehicle never became active: a vehicle that was flying and was disarmed or taken out of
OFFBOARD by someone else beyond the client's re-engagements is left alone (never re-armed).  When
the restarts are used up the bridge stops (its liveliness token goes, the checker reports the
agent vanished).  Every change is logged and kept in :attr:`BridgeRunner.history`.

Sanity (issue 15, item 5): with the plan's domain known (``domain``: ``fleet bridge --plan``
reads it from the scenario), a setpoint outside it is never streamed: the vehicle is held at the
last setpoint streamed inside it (zero velocity and acceleration), for the rest of that map
version, and each one held is counted (:class:`SanityCounters`).  Holding in OFFBOARD, not
stopping the stream, keeps PX4 under the bridge's command: a stopped stream is PX4's
offboard-loss failsafe after COM_OF_LOSS_T, whose action (COM_OBL_RC_ACT: position, hold, land
or return) is whatever that vehicle is set to, and a return flies through the fleet's airspace.
Telemetry is relayed only when finite, within the domain plus ``telemetry_margin_m`` and with
a thrust within :data:`THRUST_SANITY_FACTOR` times the plan's limit; other samples are dropped
and counted, never clamped.

The link (issue 15, item 4): on a ``udpin:`` URL the bridge talks only to the peer it pinned,
the first to send a HEARTBEAT from the configured system (signed with the key, when one is
given: :class:`firmware_sim.mavlink.link.PinnedUdpLink`); with a key every frame sent is signed
and every frame without a good signature is dropped and counted.

:class:`BridgeCore` is the logic without I/O (tests drive it with a fake clock);
:class:`BridgeRunner` is the link loop (MAVLink link, Zenoh publisher and token).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from firmware_sim import wire
from firmware_sim.clock import DEFAULT_MAX_OFFSET_S, EXACT, ClockEstimate, clock_refusal, slewed
from firmware_sim.evaluator import evaluate
from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.frames import ned_to_enu
from firmware_sim.mavlink.link import LinkSecurity, Outbox, open_link, wait_readable
from firmware_sim.mavlink.offboard import (
    ClientState,
    ClientStatus,
    OffboardClient,
    OffboardConfig,
    VehicleTelemetry,
)
from firmware_sim.mavlink.signing import LinkSigning
from firmware_sim.mavlink.timesync import LinkClock, LinkClockCounters, VehicleClockFit
from firmware_sim.stop import Stop, plan_stop
from firmware_sim.vehicle_profile import (
    ARDUPILOT_LIMIT_PARAMS,
    ardupilot_needs,
    controller_limit_problems,
)
from firmware_sim.zlink import ClockSync, MapReceiver, Rejection, VerifiedMap, stop_in_force

log = logging.getLogger("continuum_fleet.bridge")

Vector3 = tuple[float, float, float]
Setpoint = tuple[Vector3, Vector3, Vector3]
"""(position m, velocity m/s, acceleration m/s^2), each ENU, length 3."""

MIN_RATE_HZ = 20.0
"""The fleet's lowest setpoint stream rate, Hz."""

_ZERO: Vector3 = (0.0, 0.0, 0.0)
_MINJERK_PEAK_ACC = 10.0 / math.sqrt(3.0)
"""Peak of |s''| of the minimum-jerk profile 10 u^3 - 15 u^4 + 6 u^5 on [0, 1], 1."""

EXIT_OK = 0
"""The bridge ran until stopped."""
EXIT_VEHICLE_FAILED = 4
"""The vehicle could not be flown within the retry bounds."""


THRUST_SANITY_FACTOR = 2.0
"""A relayed sample's thrust is at most this many times the plan's thrust limit, 1."""

DEFAULT_TELEMETRY_MARGIN_M = 50.0
"""A relayed sample's position is at most this far outside the plan's domain, m."""


class BridgeConfigError(ValueError):
    """A bridge option is invalid; the message names it and the fix."""


@dataclass(frozen=True)
class PlanDomain:
    """The plan's domain in its frame: a polygon in x, y (m, ENU, at least 3 vertices in
    order) and, when given, a z range (m, low <= high)."""

    polygon: tuple[tuple[float, float], ...]
    """Vertices (x, y), m."""
    z_range: tuple[float, float] | None = None
    """(low, high) of z, m; None: z unbounded."""

    def __post_init__(self) -> None:
        try:
            poly = tuple((float(x), float(y)) for x, y in self.polygon)
        except (TypeError, ValueError):
            raise BridgeConfigError(
                f"domain.polygon: expected (x, y) pairs in metres, got {self.polygon!r}"
            ) from None
        if len(poly) < 3 or not all(math.isfinite(c) for v in poly for c in v):
            raise BridgeConfigError(
                f"domain.polygon: expected at least 3 finite (x, y) vertices, got {poly!r}"
            )
        object.__setattr__(self, "polygon", poly)
        if self.z_range is not None:
            lo, hi = (float(v) for v in self.z_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise BridgeConfigError(
                    f"domain.z_range: expected finite low <= high (m), got {self.z_range!r}"
                )
            object.__setattr__(self, "z_range", (lo, hi))

    def distance_outside(self, p: Sequence[float]) -> float:
        """How far a point (m, ENU, length 3) is outside the domain, m (0 inside or on its
        boundary; inf for a non-finite point)."""
        x, y, z = (float(c) for c in p)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return math.inf
        dxy = 0.0 if _inside(self.polygon, x, y) else _edge_distance(self.polygon, x, y)
        dz = 0.0
        if self.z_range is not None:
            dz = max(self.z_range[0] - z, z - self.z_range[1], 0.0)
        return math.hypot(dxy, dz)


def _inside(poly: Sequence[tuple[float, float]], x: float, y: float) -> bool:
    """Even-odd rule; a point on an edge counts as inside."""
    if _edge_distance(poly, x, y) <= 1e-9:
        return True
    inside = False
    n = len(poly)
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


def _edge_distance(poly: Sequence[tuple[float, float]], x: float, y: float) -> float:
    """The distance from (x, y) to the polygon's boundary, m."""
    best = math.inf
    n = len(poly)
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
        dx, dy = x1 - x0, y1 - y0
        L2 = dx * dx + dy * dy
        u = 0.0 if L2 == 0 else min(max(((x - x0) * dx + (y - y0) * dy) / L2, 0.0), 1.0)
        best = min(best, math.hypot(x - (x0 + u * dx), y - (y0 + u * dy)))
    return best


@dataclass
class SanityCounters:
    """What the bridge refused to stream or relay (mutable; in :class:`BridgeStats`)."""

    setpoints_held: int = 0
    """Setpoints outside the plan's domain (or non-finite) replaced by a hold."""
    hold_episodes: int = 0
    """Map versions whose setpoints left the domain (each held from then on)."""
    last_held: str = ""
    """The last setpoint held, in words."""
    samples_nonfinite: int = 0
    """Telemetry samples dropped for a NaN or infinite position, velocity or thrust."""
    samples_outside: int = 0
    """Samples dropped for a position beyond the domain plus the margin."""
    samples_thrust: int = 0
    """Samples dropped for a thrust beyond :data:`THRUST_SANITY_FACTOR` times the limit."""
    last_dropped: str = ""
    """The last sample dropped, in words."""

    @property
    def samples_dropped(self) -> int:
        """Samples dropped for any reason."""
        return self.samples_nonfinite + self.samples_outside + self.samples_thrust


def _vec3(values: Sequence[float], what: str) -> Vector3:
    try:
        v = tuple(float(x) for x in values)
    except (TypeError, ValueError):
        raise BridgeConfigError(f"{what}: expected 3 numbers (m, ENU), got {values!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise BridgeConfigError(f"{what}: expected 3 finite numbers (m, ENU), got {values!r}")
    return v


@dataclass(frozen=True)
class BridgeConfig:
    """Who the bridge's vehicle is and how it is flown (times s, rates Hz, lengths m)."""

    agent_id: str
    """The agent id the vehicle flies and reports as (one key-expression chunk)."""
    reference_position: Vector3
    """Its reference position X_i, m, ENU in the plan's frame, length 3."""
    origin_enu: Vector3 = _ZERO
    """Plan-frame position of the vehicle's local-frame origin (its home), m, ENU, length 3."""
    rate_hz: float = MIN_RATE_HZ
    """Setpoint stream rate, Hz (>= 20)."""
    approach_acc_mps2: float = 1.5
    """Peak acceleration of the approach to the reference position, m/s^2 (> 0)."""
    approach_min_s: float = 1.0
    """Shortest approach, s (>= 0)."""
    end_settle_s: float = 0.0
    """Keep streaming the map's final pose this long after its end before holding, s (>= 0)."""
    max_restarts: int = 2
    """New offboard clients after a failure before the vehicle never became active (>= 0)."""
    restart_delay_s: float = 1.0
    """Pause before such a restart, s (>= 0)."""
    offboard: OffboardConfig = field(default_factory=OffboardConfig)
    """The offboard client's options (its ``rate_hz`` is replaced by :attr:`rate_hz`)."""
    tracking_budget_m: float = 0.0
    """The plan's tracking budget, m (>= 0): how far from its setpoint the vehicle may be at
    the mission's t = 0 and still join."""
    join_slack_m: float = 0.005
    """Slack on that budget, m (>= 0)."""
    max_clock_offset_s: float = DEFAULT_MAX_OFFSET_S
    """The bound on the clock offset to the server's and its uncertainty, s (> 0)."""
    learn_origin: bool = False
    """Learn the local frame's plan position from the vehicle standing on the ground (a
    *ground start*, module doc) instead of ``origin_enu``; ``fleet bridge`` sets it unless
    ``--origin`` is given."""
    ground_z_m: float = 0.0
    """The ground's height in the plan's frame, m (ENU z)."""
    ground_tolerance_m: float = 0.5
    """A reference position within this of the ground's height starts on the ground, m (> 0)."""
    arm_lead_s: float | None = None
    """A ground start arms this long before the map's t = 0, s (> 0; PX4 disarms a vehicle
    that does not take off within COM_DISARM_PRFLT, 10 s by default); None: the autopilot's
    (:attr:`firmware_sim.mavlink.autopilots.Autopilot.arm_lead_s`: PX4 3 s, ArduPilot 6 s)."""
    ground_window: int = 30
    """Disarmed samples averaged for the vehicle's ground position (about 1 s of PX4's)."""
    start_position: Vector3 | None = None
    """The agent's first setpoint (the map's t = 0), m, ENU, plan frame, when known before the
    map arrives (``fleet bridge --plan``); None: the reference position until a map says."""
    domain: PlanDomain | None = None
    """The plan's domain (plan frame): setpoints outside it are never streamed, telemetry
    beyond it plus ``telemetry_margin_m`` is not relayed.  None: unknown (not checked)."""
    telemetry_margin_m: float = DEFAULT_TELEMETRY_MARGIN_M
    """How far outside the domain a relayed position may be, m (>= 0)."""
    thrust_limit_N: float | None = None
    """The plan's thrust limit, N (> 0): a sample whose thrust is above
    :data:`THRUST_SANITY_FACTOR` times it is not relayed; None: the airframe's maximum
    (``offboard.max_thrust_N``) if known, else unchecked."""
    controller_needs: tuple[tuple[str, float], ...] = ()
    """The plan's proven peaks the vehicle's controller must allow, as (PX4 parameter, peak in
    its unit): :data:`firmware_sim.vehicle_profile.CONTROLLER_LIMIT_PARAMS` (``fleet bridge
    --plan`` fills them from the certificate).  A vehicle that reports one below its peak is
    not armed, and misses the mission's start, saying which."""

    def __post_init__(self) -> None:
        wire.check_name(self.agent_id, "agent_id")
        object.__setattr__(
            self, "reference_position", _vec3(self.reference_position, "reference_position")
        )
        object.__setattr__(self, "origin_enu", _vec3(self.origin_enu, "origin_enu"))
        if not (math.isfinite(self.rate_hz) and self.rate_hz >= MIN_RATE_HZ):
            raise BridgeConfigError(
                f"rate_hz: the fleet streams at {MIN_RATE_HZ:g} Hz or more, got {self.rate_hz}"
            )
        if not (math.isfinite(self.approach_acc_mps2) and self.approach_acc_mps2 > 0):
            raise BridgeConfigError(
                f"approach_acc_mps2: must be a finite number > 0 (m/s^2), got "
                f"{self.approach_acc_mps2}"
            )
        for name in ("approach_min_s", "end_settle_s", "restart_delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise BridgeConfigError(f"{name}: must be a finite number >= 0 (s), got {v}")
        for name in ("tracking_budget_m", "join_slack_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise BridgeConfigError(f"{name}: must be a finite number >= 0 (m), got {v}")
        if not (math.isfinite(self.max_clock_offset_s) and self.max_clock_offset_s > 0):
            raise BridgeConfigError(
                f"max_clock_offset_s: must be a finite number > 0 (s), got "
                f"{self.max_clock_offset_s}"
            )
        if self.max_restarts < 0:
            raise BridgeConfigError(f"max_restarts: must be >= 0, got {self.max_restarts}")
        for name in ("ground_tolerance_m", "arm_lead_s"):
            v = getattr(self, name)
            if v is None and name == "arm_lead_s":
                continue
            if not (math.isfinite(v) and v > 0):
                raise BridgeConfigError(f"{name}: must be a finite number > 0, got {v}")
        if not math.isfinite(self.ground_z_m):
            raise BridgeConfigError(f"ground_z_m: must be finite (m), got {self.ground_z_m}")
        if self.ground_window < 1:
            raise BridgeConfigError(f"ground_window: must be >= 1, got {self.ground_window}")
        if self.start_position is not None:
            object.__setattr__(self, "start_position", _vec3(self.start_position, "start_position"))
        if self.offboard.rate_hz != self.rate_hz:
            object.__setattr__(self, "offboard", replace(self.offboard, rate_hz=self.rate_hz))
        if not (math.isfinite(self.telemetry_margin_m) and self.telemetry_margin_m >= 0):
            raise BridgeConfigError(
                f"telemetry_margin_m: must be a finite number >= 0 (m), got "
                f"{self.telemetry_margin_m}"
            )
        if self.thrust_limit_N is not None and not (
            math.isfinite(self.thrust_limit_N) and self.thrust_limit_N > 0
        ):
            raise BridgeConfigError(
                f"thrust_limit_N: must be a finite number > 0 (N), got {self.thrust_limit_N}"
            )

    @property
    def sanity_thrust_N(self) -> float | None:
        """The largest thrust relayed, N: :data:`THRUST_SANITY_FACTOR` times the plan's limit
        (or the airframe's maximum), None when neither is known."""
        limit = (
            self.thrust_limit_N if self.thrust_limit_N is not None else (self.offboard.max_thrust_N)
        )
        return None if limit is None else THRUST_SANITY_FACTOR * limit


# -- pure helpers ----------------------------------------------------------------------------------


def plan_to_local(p: Sequence[float], origin_enu: Sequence[float]) -> Vector3:
    """A plan-frame position (m, ENU, length 3) in the vehicle's local frame (m, ENU)."""
    return (p[0] - origin_enu[0], p[1] - origin_enu[1], p[2] - origin_enu[2])


def local_to_plan(p: Sequence[float], origin_enu: Sequence[float]) -> Vector3:
    """A local-frame position (m, ENU, length 3) in the plan's frame (m, ENU)."""
    return (p[0] + origin_enu[0], p[1] + origin_enu[1], p[2] + origin_enu[2])


def thrust_vector_enu(q: Sequence[float], thrust_N: float) -> Vector3:
    """The thrust vector, N, ENU, length 3, from an attitude and a collective thrust.

    q: attitude quaternion (w, x, y, z), 1, body FRD to NED (ATTITUDE_TARGET.q).
    thrust_N: collective thrust, N, >= 0; it acts along body -z.
    """
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n > 0):
        raise ValueError(f"q: expected a non-zero finite quaternion, got {tuple(q)!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    body_z_ned = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    return ned_to_enu(tuple(-thrust_N * c for c in body_z_ned))


@dataclass(frozen=True)
class Approach:
    """A minimum-jerk straight line from ``start`` to ``end``, at rest at both ends."""

    start: Vector3
    """Where it begins, m, ENU (plan frame)."""
    end: Vector3
    """Where it ends, m, ENU (plan frame)."""
    t0_s: float
    """When it begins, s (the bridge's clock)."""
    duration_s: float
    """How long it takes, s (> 0)."""

    @classmethod
    def plan(
        cls, start: Sequence[float], end: Sequence[float], t0_s: float, acc_mps2: float,
        min_s: float,
    ) -> Approach:  # fmt: skip
        """The approach from start to end (m) beginning at t0_s (s) whose peak acceleration is
        at most acc_mps2 (m/s^2) and which lasts at least min_s (s)."""
        s, e = _vec3(start, "start"), _vec3(end, "end")
        d = math.dist(s, e)
        duration = max(min_s, math.sqrt(_MINJERK_PEAK_ACC * d / acc_mps2), 1e-3)
        return cls(s, e, float(t0_s), duration)

    def done(self, t_s: float) -> bool:
        """True once the approach has ended at t_s (s)."""
        return t_s >= self.t0_s + self.duration_s

    def at(self, t_s: float) -> Setpoint:
        """Position m, velocity m/s, acceleration m/s^2 (ENU, length 3 each) at t_s (s)."""
        T = self.duration_s
        u = min(max((t_s - self.t0_s) / T, 0.0), 1.0)
        s = u**3 * (10 - 15 * u + 6 * u * u)
        s1 = 30 * u * u * (1 - u) ** 2 / T
        s2 = 60 * u * (1 - u) * (1 - 2 * u) / (T * T)
        dv = _triple(b - a for a, b in zip(self.start, self.end, strict=True))
        p = _triple(a + s * d for a, d in zip(self.start, dv, strict=True))
        return p, _triple(s1 * d for d in dv), _triple(s2 * d for d in dv)


def sample_time(
    fit: VehicleClockFit | None, rx_s: float, time_boot_ms: int, max_uncertainty_s: float
) -> float:
    """The bridge-clock time (s) at which a vehicle sample stamped time_boot_ms (ms, the
    vehicle's clock) was taken, given that it arrived at rx_s (s, the bridge's clock).

    fit: the fit of the vehicle's clock (:mod:`firmware_sim.mavlink.timesync`), or None.
    max_uncertainty_s: a fit less certain than this (s) is not used.
    With a usable fit the stamp is mapped through it (offset and drift), and never put after
    the arrival (a sample is not taken after it arrived); without one it is the arrival time,
    an upper bound that errs by the link's latency only (never by the vehicle's drift).
    """
    if fit is None or fit.uncertainty_s > max_uncertainty_s:
        return rx_s
    return min(fit.to_local(time_boot_ms / 1000.0), rx_s)


class BridgeCore:
    """The bridge's decisions without I/O: state, setpoint (plan frame) and telemetry.

    config: the bridge's options.
    """

    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self.reference: Vector3 = config.reference_position
        self.approach: Approach | None = None
        """The approach flown (None before the client became active)."""
        self.vehicle_position: Vector3 | None = None
        """The vehicle's last position, m, ENU, plan frame (None before one)."""
        self._hold: Vector3 | None = None
        self._hold_for: tuple[str, int, str] | None = None
        self.ended: tuple[str, int] | None = None
        """(mission, plan version) whose stream ended (the vehicle holds)."""
        self.clock: ClockEstimate | None = EXACT
        """The estimate of the server's clock (the runner keeps it current; None: unknown).
        The default says the times given are the server's."""
        self.joined: str | None = None
        """The mission the vehicle joined, or None."""
        self.missed: set[str] = set()
        """Missions whose start the vehicle missed."""
        self.took_off = False
        """Whether the take-off was decided (flown or not: it is flown at most once)."""
        self._waiting_for_clock: str | None = None
        self._stop: tuple[tuple[str, int, float], Stop] | None = None
        self._stopped: tuple[str, int] | None = None
        """(mission, map version) of the last stop flown: a later map version of that mission
        (a resume) is joined again as at a start."""
        self._flown: VerifiedMap | None = None
        """The map whose setpoints the vehicle last flew (kept while a later version of the
        same mission waits for its t = 0)."""
        self.start_point: Vector3 = config.start_position or self.reference
        """The agent's first setpoint, m, ENU, plan frame (``start_position``, else the
        reference, until a map held before arming says otherwise)."""
        self.ground_start = False
        """The first setpoint is at ground height: the vehicle starts on the ground, disarmed,
        is armed ``arm_lead_s`` before the map's t = 0 and flies the map from there (its first
        phase climbs); no approach of the bridge's own."""
        self._maps_seen: tuple[str, int] | None = None
        self.origin: Vector3 = config.origin_enu
        """Plan position of the local frame's origin, m, ENU: ``origin_enu``, or, learned on a
        ground start, the first setpoint minus the vehicle's ground position (local), plus
        ``origin_enu``."""
        self.ground_local: Vector3 | None = None
        """The vehicle's ground position in its local frame, m, ENU (the mean of its disarmed
        samples; frozen once armed), None before one or when not learned."""
        self._ground_samples: deque[Vector3] = deque(maxlen=config.ground_window)
        self.armed_once = False
        """Whether the vehicle has been seen armed (the ground position is frozen then)."""
        self.landed: Vector3 | None = None
        """Where the vehicle landed after the map's end, m, ENU, plan frame (None: not)."""
        self.vehicle_problems: list[str] = []
        """Why the vehicle's controller cannot follow the plan (its reported limits below the
        plan's peaks: :func:`firmware_sim.vehicle_profile.controller_limit_problems`); empty:
        none known."""
        self.landing_of: tuple[str, int] | None = None
        """(mission, plan version) whose map's end the autopilot is landing (LAND accepted),
        None before: from then on telemetry says ``landing``, then ``landed``."""
        self.sanity = SanityCounters()
        """Setpoints held and samples dropped (module doc, "Sanity")."""
        self._last_good: Vector3 | None = None
        self._held_for: tuple[str, int] | None = None
        self._held_at: Vector3 | None = None
        self._holding = False
        self._set_start(self.start_point)

    def _set_start(self, p: Vector3) -> None:
        c = self.config
        self.start_point = p
        was = self.ground_start
        self.ground_start = abs(p[2] - c.ground_z_m) <= c.ground_tolerance_m
        if self.ground_start:
            self.took_off = True
        elif was:
            self.took_off = False
        if self.ground_local is not None:
            self._anchor()

    def _note_map(self, vm: VerifiedMap | None) -> None:
        """Before the vehicle was armed, a map held gives the first setpoint (it may start
        elsewhere than the reference: a take-off starts at the ground configuration)."""
        if vm is None or vm.withdrawn or vm.motion_map is None or vm.motion_map.dim != 3:
            return
        key = (vm.mission_id, vm.plan_version)
        if self._maps_seen == key or self.armed_once or self.joined is not None:
            return
        self._maps_seen = key
        p0 = _triple(evaluate(vm.motion_map, 0.0, self.reference)[0])
        if math.dist(p0, self.start_point) > 1e-9:
            log.info(
                "%s: mission %s's first setpoint is %s", self.config.agent_id, vm.mission_id,
                _fmt(p0),
            )  # fmt: skip
            self._set_start(p0)

    def _anchor(self) -> None:
        g = self.ground_local
        assert g is not None
        o = self.config.origin_enu
        self.origin = _triple(a - x + b for a, x, b in zip(self.start_point, g, o, strict=True))

    def _plan_stop(self, vm: VerifiedMap, t_h: float) -> Stop:
        """plan_stop(vm's map, t_h), computed once per (mission, version, t_h)."""
        key = (vm.mission_id, vm.plan_version, t_h)
        if self._stop is None or self._stop[0] != key:
            assert vm.motion_map is not None
            self._stop = (key, plan_stop(vm.motion_map, t_h))
        return self._stop[1]

    def _setpoint(self, vm: VerifiedMap, t: float, t_h: float | None) -> Setpoint:
        """The setpoint at mission time t, s: the map's, or its stop's from t_h (s) on."""
        m = vm.motion_map
        assert m is not None
        if t_h is None:
            return _as_setpoint(evaluate(m, t, self.reference))
        return _as_setpoint(self._plan_stop(vm, t_h).setpoint(m, t, self.reference))

    # -- states and setpoints ---------------------------------------------------------------

    def _hold_here(self, key: tuple[str, int, str]) -> Vector3:
        if self._hold_for != key or self._hold is None:
            self._hold = self.vehicle_position or self.reference
            self._hold_for = key
        return self._hold

    def _before_map(self, t_s: float, key: tuple[str, int, str]) -> Setpoint:
        """Before joining: the take-off approach while it lasts, its end after it, else hold
        where the vehicle is."""
        a = self.approach
        if a is not None:
            return a.at(t_s) if not a.done(t_s) else (a.end, _ZERO, _ZERO)
        return self._hold_here(key), _ZERO, _ZERO

    @property
    def refusal(self) -> str | None:
        """Why the clock does not allow a take-off or joining now, or None."""
        return clock_refusal(self.clock, self.config.max_clock_offset_s)

    def decide(self, vm: VerifiedMap | None, now_s: float) -> tuple[str, Setpoint, bool]:
        """(state, setpoint in the plan frame, stream) at now_s (s since the epoch).

        stream is False when the vehicle must not be sent this setpoint: the map, or its stop,
        has ended (and ``end_settle_s`` has passed), or was withdrawn; the vehicle holds
        instead.
        """
        refusal = self.refusal
        if vm is None:
            if refusal is not None:
                return wire.STATE_UNSYNCED, self._before_map(now_s, ("", 0, "unsynced")), True
            return wire.STATE_IDLE, self._before_map(now_s, ("", 0, "idle")), True
        if vm.withdrawn:
            hold = self._hold_here((vm.mission_id, vm.plan_version, "withdrawn"))
            return wire.STATE_WITHDRAWN, (hold, _ZERO, _ZERO), False
        t_h, expired = stop_in_force(vm, now_s)
        m = vm.motion_map
        assert m is not None
        mission = vm.mission_id
        if expired and (m.dim != 3 or self.joined != mission):
            hold = self._hold_here((vm.mission_id, vm.plan_version, "expired"))
            return wire.STATE_EXPIRED, (hold, _ZERO, _ZERO), False
        if m.dim != 3:
            return wire.STATE_IDLE, self._before_map(now_s, (mission, 0, "dim")), True
        t = now_s - vm.start_time_unix_s
        prev = self._flown
        if (
            prev is not None
            and prev is not vm
            and prev.mission_id == mission
            and vm.plan_version > prev.plan_version
            and prev.stop is not None
            and self.joined == mission
            and t < 0.0
        ):
            # a later plan version handed over at its t = 0 (a replan, a landing): until then
            # the vehicle flies the certified stop of the map it joined, which rests where the
            # new map starts (as firmware_sim.agent.AgentCore.decide); the stream goes on
            # through the rest, so that the vehicle stays in OFFBOARD for the hand-over
            state, sp, _stream = self.decide(prev, now_s)
            return state, sp, True
        stopped = self._stopped
        if (
            self.joined == mission
            and stopped is not None
            and stopped[0] == mission
            and vm.plan_version > stopped[1]
        ):
            # a newer map after a stop (a resume): joined again only from where the vehicle is
            self.joined = None
            self._stopped = None
        if self.joined != mission:
            if mission in self.missed:
                hold = self._hold_here((mission, 0, "missed"))
                return wire.STATE_MISSED_START, (hold, _ZERO, _ZERO), False
            if refusal is not None:
                return wire.STATE_UNSYNCED, self._before_map(now_s, (mission, 0, "unsynced")), True
            if t < 0.0:
                return wire.STATE_WAITING, self._before_map(now_s, (mission, 0, "waiting")), True
            if self.vehicle_problems:
                self.missed.add(mission)
                log.warning(
                    "%s: not joining mission %s: %s; holding, the mission goes on without it",
                    self.config.agent_id,
                    mission,
                    "; ".join(self.vehicle_problems),
                )
                hold = self._hold_here((mission, 0, "missed"))
                return wire.STATE_MISSED_START, (hold, _ZERO, _ZERO), False
            sp = self._setpoint(vm, t, t_h)
            pos = self.vehicle_position
            off = math.inf if pos is None else math.dist(pos, sp[0])
            limit = self.config.tracking_budget_m + self.config.join_slack_m
            if off > limit:
                self.missed.add(mission)
                log.warning(
                    "%s: missed the start of mission %s: %.3f m from its setpoint at t = %.3f s "
                    "(budget %.3g m + slack %.3g m); holding, the mission goes on without it",
                    self.config.agent_id,
                    mission,
                    off,
                    t,
                    self.config.tracking_budget_m,
                    self.config.join_slack_m,
                )
                hold = self._hold_here((mission, 0, "missed"))
                return wire.STATE_MISSED_START, (hold, _ZERO, _ZERO), False
            self.joined = mission
            self.took_off = True  # no take-off approach after a mission was joined
            log.info("%s: joined mission %s at t = %.3f s", self.config.agent_id, mission, t)
        self._hold_for = None
        self._flown = vm
        sp = self._setpoint(vm, t, t_h)
        if t_h is not None and t > t_h:
            if self._stopped != (mission, vm.plan_version):
                self._stopped = (mission, vm.plan_version)
                log.info(
                    "%s: %s mission %s at t_h = %.3f s (now t = %.3f s)",
                    self.config.agent_id,
                    "expired: stopping" if expired else "stopping",
                    mission,
                    t_h,
                    t,
                )
            rest = self._plan_stop(vm, t_h).t_rest_s
            stream = t < rest + self.config.end_settle_s
            if expired:
                return wire.STATE_EXPIRED, sp, stream
            if t < rest:
                return wire.STATE_STOPPING, sp, True
            assert vm.stop is not None
            kind = wire.STATE_PAUSED if vm.stop.kind == wire.STOP_PAUSE else wire.STATE_STOPPED
            return kind, sp, stream
        if t < m.duration_s:
            return wire.STATE_FLYING, sp, True
        return wire.STATE_AT_GOAL, sp, t < m.duration_s + self.config.end_settle_s

    def source(self, vm: VerifiedMap | None, now_s: float) -> Setpoint | None:
        """The setpoint to stream at now_s (s), in the vehicle's local frame; None ends the
        stream (the client then asks for HOLD)."""
        state, sp, stream = self.decide(vm, now_s)
        if not stream:
            if vm is not None:
                self.ended = (vm.mission_id, vm.plan_version)
            return None
        if self.approach is None and state in _HOLD_STATES:
            # not active yet: the setpoints only prime the stream; hold where the vehicle is
            pos = self.vehicle_position or self.reference
            sp = (pos, _ZERO, _ZERO)
            sp = self._within_domain(sp, None, in_place=True)
        else:
            sp = self._within_domain(sp, vm)
        return plan_to_local(sp[0], self.origin), sp[1], sp[2]

    def _within_domain(
        self, sp: Setpoint, vm: VerifiedMap | None, *, in_place: bool = False
    ) -> Setpoint:
        """sp when it is finite and inside the plan's domain; else a hold at the last setpoint
        streamed inside it (where the vehicle is, before one), counted; nothing is clamped.

        A map's setpoint (or the approach's) outside the domain holds the vehicle for the rest
        of that map version (vm).  in_place: sp holds the vehicle where it is (priming the
        stream before it is engaged): it does not move the vehicle, so only a non-finite one is
        refused.
        """
        c = self.config
        key = None if vm is None else (vm.mission_id, vm.plan_version)
        finite = all(math.isfinite(x) for part in sp for x in part)
        latched = key is not None and self._held_for == key
        if not latched:
            outside = (
                not in_place
                and finite
                and c.domain is not None
                and c.domain.distance_outside(sp[0]) > 1e-6
            )
            if finite and not outside:
                if not in_place:
                    self._last_good = sp[0]
                self._holding = False
                return sp
        s = self.sanity
        s.setpoints_held += 1
        if not self._holding or self._held_at is None:
            self._holding = True
            candidates = (self._last_good, self.vehicle_position, self.reference)
            self._held_at = next(
                c for c in candidates if c is not None and all(math.isfinite(x) for x in c)
            )
            self._held_for = key
            s.hold_episodes += 1
            what = "not finite" if not finite else "outside the plan's domain"
            mission = "no map" if key is None else f"mission {key[0]} v{key[1]}"
            s.last_held = (
                f"setpoint {_fmt(sp[0])} (plan frame, {mission}) is {what}; holding at "
                f"{_fmt(self._held_at)}"
            )
            log.warning("%s: %s%s", c.agent_id, s.last_held, "" if key is None else " for this map")
        return self._held_at, _ZERO, _ZERO

    def engaged(self, now_s: float, vm: VerifiedMap | None = None) -> None:
        """The client became active at now_s (s, the server's clock): at the first engagement
        only, plan the take-off approach from the vehicle's position, if it ends before the
        start of the map held (vm) and the clock is good (module doc)."""
        if self.approach is not None or self.took_off:
            return
        c = self.config
        why = self.refusal
        if why is not None:
            # asked again while the client is active: the clock may become good
            if self._waiting_for_clock != why:
                self._waiting_for_clock = why
                log.warning("%s: no take-off yet: %s", c.agent_id, why)
            return
        self.took_off = True
        start = self.vehicle_position or self.reference
        approach = Approach.plan(
            start, self.reference, now_s, c.approach_acc_mps2, c.approach_min_s
        )
        if vm is not None and not vm.withdrawn:
            end = approach.t0_s + approach.duration_s
            if end >= vm.start_time_unix_s:
                log.warning(
                    "%s: no take-off approach: it would end %.2f s after the start of mission "
                    "%s; holding where it is",
                    c.agent_id,
                    end - vm.start_time_unix_s,
                    vm.mission_id,
                )
                return
        self.approach = approach
        log.info(
            "%s: approach from %s to the reference %s in %.2f s",
            c.agent_id,
            _fmt(start),
            _fmt(self.reference),
            self.approach.duration_s,
        )

    def _learn_ground(self, vt: VehicleTelemetry) -> None:
        """On a ground start with ``learn_origin``: while the vehicle is disarmed, its ground
        position is the mean of its last ``ground_window`` samples and the origin puts it at
        its reference; once it is armed both stay as they were."""
        if vt.armed:
            self.armed_once = True
        if not (self.ground_start and self.config.learn_origin) or self.armed_once:
            return
        if vt.armed is None:
            return  # no HEARTBEAT yet: armed or not is unknown
        self._ground_samples.append(vt.position)
        n = len(self._ground_samples)
        g = _triple(sum(p[k] for p in self._ground_samples) / n for k in range(3))
        first = self.ground_local is None
        self.ground_local = g
        self._anchor()
        if first:
            log.info(
                "%s: on the ground at %s (local frame); its first setpoint %s is at ground "
                "height: the local origin is the plan's %s",
                self.config.agent_id,
                _fmt(g),
                _fmt(self.start_point),
                _fmt(self.origin),
            )

    def may_engage(self, vm: VerifiedMap | None, now_s: float, default_lead_s: float = 3.0) -> bool:
        """Whether the offboard client may ask for OFFBOARD and arm at now_s (s, the server's
        clock): always, unless a ground start, which waits for a map that starts within
        ``arm_lead_s`` (else default_lead_s, s: the autopilot's) and a good clock."""
        self._note_map(vm)
        if not self.ground_start:
            return True
        if vm is None or vm.withdrawn or vm.motion_map is None or self.refusal is not None:
            return False
        if self.vehicle_problems:
            return False  # its controller would clamp what the plan asks: never armed for it
        if vm.mission_id in self.missed or self.ended == (vm.mission_id, vm.plan_version):
            return False
        t = now_s - vm.start_time_unix_s
        lead = self.config.arm_lead_s
        lead = default_lead_s if lead is None else lead
        return -lead <= t < vm.motion_map.duration_s

    def end_action(self, vm: VerifiedMap | None, now_s: float) -> str:
        """``"land"`` when the stream ends at the end of a map whose ``end`` is ``"land"``,
        else ``"hold"``."""
        if vm is None or vm.motion_map is None or vm.withdrawn:
            return "hold"
        state, _sp, _stream = self.decide(vm, now_s)
        if state == wire.STATE_AT_GOAL and getattr(vm.motion_map, "end", "hold") == "land":
            return "land"
        return "hold"

    def has_work(self, vm: VerifiedMap | None, now_s: float) -> bool:
        """True when a (new) client should fly: something to stream that has not ended."""
        _state, _sp, stream = self.decide(vm, now_s)
        if not stream:
            return False
        return vm is None or self.ended != (vm.mission_id, vm.plan_version)

    # -- telemetry ------------------------------------------------------------------------------

    def telemetry(
        self,
        vt: VehicleTelemetry,
        t_sample_s: float,
        thrust_enu: Vector3 | None,
        vm: VerifiedMap | None,
    ) -> wire.TelemetrySample | None:
        """The relayed sample for one LOCAL_POSITION_NED; None until the thrust is known.

        vt: the client's telemetry (local frame, ENU).
        t_sample_s: when the vehicle took it, s since the epoch (bridge clock).
        thrust_enu: the commanded thrust vector, N, ENU, length 3 (None before one).
        """
        s = self.sanity
        c = self.config
        values = (*vt.position, *vt.velocity, *(thrust_enu or ()))
        if not all(math.isfinite(x) for x in values):
            s.samples_nonfinite += 1
            s.last_dropped = "a sample with a non-finite position, velocity or thrust"
            return None
        pos = local_to_plan(vt.position, self.origin)
        if c.domain is not None:
            out = c.domain.distance_outside(pos)
            if out > c.telemetry_margin_m:
                s.samples_outside += 1
                s.last_dropped = (
                    f"position {_fmt(pos)} (plan frame) is {out:.3g} m outside the domain "
                    f"(margin {c.telemetry_margin_m:g} m)"
                )
                return None
        limit = c.sanity_thrust_N
        if thrust_enu is not None and limit is not None:
            thrust = math.sqrt(sum(x * x for x in thrust_enu))
            if thrust > limit:
                s.samples_thrust += 1
                s.last_dropped = f"thrust {thrust:.4g} N is above {limit:.4g} N"
                return None
        self._learn_ground(vt)
        pos = local_to_plan(vt.position, self.origin)
        self.vehicle_position = pos
        self._note_map(vm)
        if thrust_enu is None:
            return None
        state, sp, _stream = self.decide(vm, t_sample_s)
        err = math.dist(pos, sp[0])
        if (
            state == wire.STATE_AT_GOAL
            and vm is not None
            and self.landing_of == (vm.mission_id, vm.plan_version)
        ):
            # the autopilot lands straight down from the final pose: the setpoint is that
            # pose's xy on the ground, and only the horizontal error is the vehicle's
            state = wire.STATE_LANDED if self.landed is not None else wire.STATE_LANDING
            ground_z = self.start_point[2] if self.ground_start else sp[0][2]
            sp = ((sp[0][0], sp[0][1], ground_z), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            err = math.hypot(pos[0] - sp[0][0], pos[1] - sp[0][1])
        clock = self.clock
        return wire.TelemetrySample(
            agent_id=self.config.agent_id,
            t_unix_s=t_sample_s,
            mission_id=None if vm is None else vm.mission_id,
            plan_version=None if vm is None else vm.plan_version,
            state=state,
            position=pos,
            velocity=tuple(vt.velocity),
            command=thrust_enu,
            command_N=math.sqrt(sum(c * c for c in thrust_enu)),
            command_kind=wire.COMMAND_THRUST,
            setpoint_position=tuple(sp[0]),
            setpoint_velocity=tuple(sp[1]),
            setpoint_acceleration=tuple(sp[2]),
            tracking_error_m=err,
            clock_offset_s=None if clock is None else clock.offset_s,
            clock_uncertainty_s=None if clock is None else clock.uncertainty_s,
        )


class FollowerBridgeCore(BridgeCore):
    """A follower vehicle's decisions (leaders mode, ``fleet bridge --follow``): the setpoints
    come from the leaders' stream (:class:`firmware_sim.follower.FollowerLogic`, the same as a
    simulated follower's), never from a map; the vehicle is the bridge's, as for a map.

    The decide methods take a :class:`firmware_sim.follower.LeaderView` where the map core
    takes a verified map.  Not for a ground start (its arming waits for a map's start).
    """

    def __init__(self, config: BridgeConfig, *, brake_mps2: float = 2.0) -> None:
        from firmware_sim.follower import FollowerLogic

        super().__init__(config)
        if self.ground_start:
            raise BridgeConfigError(
                "--follow: a follower takes off in the air (its start position is at ground "
                "height, which needs a map's start to arm for); start it above the ground"
            )
        self.logic = FollowerLogic(
            np.array([config.reference_position], dtype=float),
            [config.agent_id],
            join_slack_m=config.join_slack_m,
            brake_mps2=brake_mps2,
        )
        self._last = (np.array([self.reference], dtype=float), np.zeros((1, 3)))

    def _note_map(self, vm: Any) -> None:
        return  # a follower holds no map: its first setpoint is its reference

    def decide(self, vm: Any, now_s: float) -> tuple[str, Setpoint, bool]:
        """(state, setpoint in the plan frame, stream) at now_s (s, the server's clock) from
        the leader view vm (None before a brief)."""
        if self.refusal is not None and self.logic.joined is None:
            return wire.STATE_UNSYNCED, self._before_map(now_s, ("", 0, "unsynced")), True
        key = ("", 0, "idle") if vm is None else (vm.mission_id, vm.plan_version, "follow")
        pos = self.vehicle_position
        at = np.array([pos if pos is not None else (math.nan,) * 3], dtype=float)
        state, sp = self.logic.decide(vm, now_s, at, self._last)
        if sp is None:
            if state in (wire.STATE_IDLE, wire.STATE_WAITING):
                return state, self._before_map(now_s, key), True
            return state, (self._hold_here(key), _ZERO, _ZERO), state != wire.STATE_MISSED_START
        self._hold_for = None
        self.took_off = True  # no take-off approach once following
        self._last = (sp[0], sp[1])
        return state, (_triple(sp[0][0]), _triple(sp[1][0]), _triple(sp[2][0])), True


_HOLD_STATES = (wire.STATE_IDLE, wire.STATE_WAITING, wire.STATE_UNSYNCED)

_LEADING_STATES = wire.MAP_STATES
"""States in which a joined leader streams: it flies the map or its certified stop."""
"""States that hold (or take off) before a map is joined."""


def _triple(values: Iterable[float]) -> Vector3:
    """Exactly three numbers as a vector (unit kept); ValueError for any other count."""
    x, y, z = values
    return x, y, z


def _as_setpoint(sp: tuple[Sequence[float], Sequence[float], Sequence[float]]) -> Setpoint:
    """A 3-D map's evaluated (position m, velocity m/s, acceleration m/s^2) as a Setpoint."""
    p, v, a = sp
    return _triple(p), _triple(v), _triple(a)


def _fmt(p: Sequence[float]) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in p) + ")"


# -- the link loop -------------------------------------------------------------------------------


@dataclass
class BridgeStats:
    """What a bridge run did (mutable; returned when it stops)."""

    samples_published: int = 0
    """Telemetry samples relayed."""
    rejections_published: int = 0
    """Rejected-map notices published."""
    clients: int = 0
    """Offboard clients started (engagements)."""
    restarts: int = 0
    """Of which restarts after a failure."""
    setpoints_sent: int = 0
    """Setpoints streamed, all clients."""
    exit_status: int = EXIT_OK
    """:data:`EXIT_OK` or :data:`EXIT_VEHICLE_FAILED`."""
    reason: str = ""
    """Why the bridge stopped."""
    cpu_s: float = 0.0
    """CPU time of the loop's thread, s."""
    streams_stopped: tuple[str, ...] = ()
    """The message kinds the bridge asked its vehicle to stop streaming (unused here)."""
    wall_s: float = 0.0
    """Wall time, s."""
    vehicle_clock: VehicleClockFit | None = None
    """The last fit of the vehicle's clock against the bridge's (None: no TIMESYNC answer)."""
    link_clock: LinkClockCounters = field(default_factory=LinkClockCounters)
    """TIMESYNC and PING answered and asked."""
    samples_stamped_by_arrival: int = 0
    """Samples stamped with their arrival time: no usable fit of the vehicle's clock yet, or
    the fit put them after their arrival."""
    landed_position: Vector3 | None = None
    """Where the vehicle landed after a map whose end is ``land``, m, ENU, plan frame."""
    landed: str = ""
    """How the landing went, in words ("" when none was asked for)."""
    max_thrust: str = ""
    """Where the maximum thrust behind the relayed thrust came from, in words."""
    sanity: SanityCounters = field(default_factory=SanityCounters)
    """Setpoints held outside the domain, samples dropped (the core's counters)."""
    link: LinkSecurity = field(default_factory=LinkSecurity)
    """The MAVLink link's pinning and signing counters."""


class BridgeRunner:
    """One bridge: a MAVLink link, a map receiver and a Zenoh publisher.

    session: an open Zenoh session (client mode), or None to publish nothing (tests of the
        MAVLink side only).
    fleet: the fleet name.
    config: the bridge's options.
    receiver: the map receiver (not yet started; :meth:`run` starts it).
    clock: wall clock, s since the Unix epoch (the bridge's own; setpoints are evaluated on it
        plus the offset clock_sync estimates).
    on_status: called with each client status change.
    clock_sync: the clock offset estimate (default: a :class:`firmware_sim.zlink.ClockSync` on
        session, reading clock; :meth:`run` starts and closes it).
    signing: the link's MAVLink 2 signing (sign what is sent, take only frames with a good
        signature, pin only an authenticated peer); None: unsigned.
    core: the decisions (default :class:`BridgeCore` of config; a follower's
        :class:`FollowerBridgeCore`, with a :class:`firmware_sim.follower.LeaderFeed` for
        receiver).
    briefs: leaders mode: a :class:`firmware_sim.follower.LeaderFeed` of the briefs only; a
        bridge whose reference is a leader's in the brief of the map it flies streams its
        setpoint state every stream period, as an agent does (None: never lead).
    """

    def __init__(
        self,
        session: Any,
        fleet: str,
        config: BridgeConfig,
        receiver: MapReceiver,
        *,
        clock: Callable[[], float] = time.time,
        on_status: Callable[[ClientStatus], None] | None = None,
        clock_sync: ClockSync | None = None,
        signing: LinkSigning | None = None,
        core: BridgeCore | None = None,
        briefs: Any = None,
    ) -> None:
        self.session = session
        self.signing = signing
        self.fleet = wire.check_name(fleet, "fleet")
        self.config = config
        self.core = core if core is not None else BridgeCore(config)
        self.briefs = briefs
        self._lead_slot: int | None = None
        self.leader_states_sent = 0
        """Leader states put so far."""
        self.clock_sync = clock_sync or ClockSync(session, self.fleet, clock=clock)
        self.core.clock = None  # unknown until the first exchange
        self._clock_at = 0.0
        """When the clock flown was last taken, s (bridge clock)."""
        self.receiver = receiver
        self.clock = clock
        self.on_status = on_status
        self.stats = BridgeStats()
        self.stats.sanity = self.core.sanity
        self.history: list[ClientStatus] = []
        """Every status of every client, in order."""
        self.client: OffboardClient | None = None
        self.link_clock = LinkClock(config.offboard.target_system, config.offboard.target_component)
        """TIMESYNC and PING with the vehicle, and the fit of its clock (module doc of
        :mod:`firmware_sim.mavlink.timesync`)."""
        self.stats.link_clock = self.link_clock.counters
        self._fit: VehicleClockFit | None = None
        self._next_clock_log_s: float | None = None
        self._q: tuple[float, float, float, float] | None = None
        self._thrust_norm: float | None = None
        self._pending_rejections: deque[Rejection] = deque()  # filled on a Zenoh thread
        previous = receiver.on_reject

        def on_reject(r: Rejection) -> None:
            self._pending_rejections.append(r)
            if previous is not None:
                previous(r)

        receiver.on_reject = on_reject
        self._pub: Any = None
        self._was_active = False
        self._sent_before = 0

    # -- callbacks ------------------------------------------------------------------------------

    def _status(self, s: ClientStatus) -> None:
        self.history.append(s)
        client = self.client
        if s.state == ClientState.DONE and client is not None and client.landed is not None:
            _t, local = client.landed
            if local is not None and self.core.landed is None:
                self.core.landed = pos = local_to_plan(local, self.core.origin)
                self.stats.landed_position = pos
                self.stats.landed = f"landed at {_fmt(pos)} (plan frame), {s.reason}"
                log.info("%s: %s", self.config.agent_id, self.stats.landed)
        elif s.state == ClientState.DONE and "LAND" in s.reason:
            self.stats.landed = s.reason
        if s.state == ClientState.LANDING:
            vm = self.receiver.current()
            if vm is not None:
                self.core.landing_of = (vm.mission_id, vm.plan_version)
        level = logging.WARNING if s.state == ClientState.FAILED else logging.INFO
        log.log(level, "%s: vehicle link %s: %s", self.config.agent_id, s.state.value, s.reason)
        if s.state == ClientState.ACTIVE:
            self._was_active = True
            self.core.engaged(self._fleet_time(self.clock()), self.receiver.current())
        if self.on_status is not None:
            self.on_status(s)

    def link_hint(self) -> str:
        """Why no vehicle was pinned, when the link saw one that it refused ("" otherwise)."""
        sec = self.stats.link
        if sec.peer:
            return ""
        refused = sec.by_type.get("HEARTBEAT", 0)
        if sec.signed and refused:
            return (
                f"; {refused} HEARTBEAT(s) refused by signing (last: {sec.last_refused}): the "
                "autopilot does not sign with this --signing-key (it has no key, or another: "
                "load the same key into it, docs/mavlink.md 'Signing')"
            )
        if sec.before_pin:
            return (
                f"; {sec.before_pin} frame(s) arrived, none a HEARTBEAT from system "
                f"{self.config.offboard.target_system}'s autopilot (check --sysid)"
            )
        return ""

    def _clock_to_fly(self, now: float) -> ClockEstimate | None:
        """The clock estimate to fly on at now (s, bridge clock): the newest, but slewed in
        (:func:`firmware_sim.clock.slewed`) once the vehicle has joined a mission: a step of
        the mission time would be a step of the position setpoint streamed to the autopilot
        (v x the step), an uncertified jump.  (The setpoints' velocity and acceleration are the
        map's: the warp is at most 0.1 %, within the autopilot's own tracking.)"""
        estimate = self.clock_sync.estimate(now)
        if self.core.joined is not None:
            estimate = slewed(self.core.clock, estimate, now - self._clock_at)
        self._clock_at = now
        return estimate

    def _fleet_time(self, local_s: float) -> float:
        """The server's time (s) at bridge time local_s (s): local + the estimated offset."""
        c = self.core.clock
        return local_s if c is None else local_s + c.offset_s

    def _note_max_thrust(self) -> None:
        client = self.client
        if client is None or self.stats.max_thrust:
            return
        oc = self.config.offboard
        if oc.max_thrust_N is not None:
            self.stats.max_thrust = f"max thrust {oc.max_thrust_N:g} N (given)"
        elif client.vehicle.max_thrust_N is not None:
            self.stats.max_thrust = (
                f"max thrust {client.vehicle.max_thrust_N:g} N from the vehicle's "
                f"{client.vehicle.max_thrust_source}"
            )
        else:
            return
        log.info("%s: %s", self.config.agent_id, self.stats.max_thrust)

    def _telemetry(self, vt: VehicleTelemetry) -> None:
        self._note_max_thrust()
        t_local = sample_time(self._fit, vt.time_s, vt.time_boot_ms, self.config.max_clock_offset_s)
        if t_local == vt.time_s:
            self.stats.samples_stamped_by_arrival += 1
        t = self._fleet_time(t_local)
        thrust = None
        if vt.armed is False:
            thrust = _ZERO  # disarmed: the motors are stopped, whatever was last commanded
        elif self._q is not None and vt.thrust_N is not None:
            thrust = thrust_vector_enu(self._q, vt.thrust_N)
        self._check_controller_limits()
        sample = self.core.telemetry(vt, t, thrust, self.receiver.current())
        if sample is not None and self._pub is not None:
            self._pub.put(wire.build_telemetry(sample))
            self.stats.samples_published += 1

    def _check_controller_limits(self) -> None:
        """Compare the controller limits the vehicle reported with the plan's peaks (once each
        is known; logged when a problem is first found)."""
        needs = dict(self.config.controller_needs)
        client = self.client
        if not needs or client is None:
            return
        if client.dialect.name == "ardupilot":
            problems = controller_limit_problems(
                client.vehicle.params,
                ardupilot_needs(needs),
                table=tuple(row[:3] for row in ARDUPILOT_LIMIT_PARAMS),
            )
        else:
            problems = controller_limit_problems(client.vehicle.params, needs)
        if problems != self.core.vehicle_problems:
            self.core.vehicle_problems = problems
            for why in problems:
                log.warning("%s: %s", self.config.agent_id, why)

    def _new_client(self, now_s: float) -> OffboardClient:
        if self.client is not None:
            self._sent_before += self.client.stream.sent
        self.stats.clients += 1
        self._was_active = False
        client = OffboardClient(
            lambda t: self.core.source(self.receiver.current(), self._fleet_time(t)),
            self.config.offboard,
            now_s=now_s,
            on_status=self._status,
            on_telemetry=self._telemetry,
            vehicle_time_ms=self._vehicle_time_ms,
            engage_when=lambda t: self.core.may_engage(
                self.receiver.current(), self._fleet_time(t), client.dialect.arm_lead_s
            ),
            end_action=lambda: self.core.end_action(
                self.receiver.current(), self._fleet_time(self.clock())
            ),
        )
        self.client = client
        return client

    def _vehicle_time_ms(self, local_s: float) -> int | None:
        """The vehicle's clock (ms since its boot) at bridge time local_s (s), None unknown."""
        fit = self._fit
        if fit is None or fit.uncertainty_s > self.config.max_clock_offset_s:
            return None
        return max(0, int(fit.to_vehicle(local_s) * 1000.0)) & 0xFFFFFFFF

    def _update_clock(self, now_s: float) -> None:
        self._fit = fit = self.link_clock.fit(now_s)
        self.stats.vehicle_clock = fit
        if fit is None:
            return
        if self._next_clock_log_s is None:
            self._next_clock_log_s = now_s + 2.0  # the first report after the fast exchanges
        if now_s >= self._next_clock_log_s:
            self._next_clock_log_s = now_s + 10.0
            log.info("%s: %s", self.config.agent_id, describe_fit(fit, self.link_clock.counters))

    def _lead(self, now_server_s: float) -> None:
        """Stream the vehicle's setpoint state when it leads the map it flies (class doc),
        for the horizon ahead (as :meth:`firmware_sim.agent.AgentRunner._lead`)."""
        from firmware_sim.leader_wire import (
            briefed,
            build_leader_state,
            leader_index,
            leader_key,
            leader_state,
            stream_slot,
        )

        vm = self.receiver.current()
        brief = briefed(self.briefs.current(), vm)
        if brief is None or vm is None:
            return
        k = leader_index(brief, self.config.reference_position)
        if k is None:
            return
        slot = stream_slot(brief, now_server_s)
        if slot == self._lead_slot:
            return
        self._lead_slot = slot
        state, _sp, _stream = self.core.decide(vm, now_server_s)
        leading = self.core.joined == vm.mission_id and state in _LEADING_STATES
        if not (leading or state == wire.STATE_WAITING):
            return  # a leader that missed its start, or holds, does not lead
        t_h, _ = stop_in_force(vm, now_server_s)
        stop = None if t_h is None else self.core._plan_stop(vm, t_h)
        ref = self.config.reference_position
        msg = leader_state(vm, brief, k, now_server_s, stop, ref, state)
        self.session.put(leader_key(self.fleet, vm.mission_id, k), build_leader_state(msg))
        self.leader_states_sent += 1

    def _publish_rejections(self) -> None:
        while self._pending_rejections:
            r = self._pending_rejections.popleft()
            if self._pub is None:
                continue
            self._pub.put(
                wire.build_map_rejected(
                    wire.MapRejected(
                        agent_id=self.config.agent_id,
                        t_unix_s=r.t_unix_s,
                        mission_id=r.mission_id,
                        plan_version=r.plan_version,
                        reason=r.reason,
                        detail=r.detail,
                    )
                )
            )
            self.stats.rejections_published += 1

    # -- the loop -------------------------------------------------------------------------------

    def run(
        self,
        url: str,
        *,
        should_stop: Callable[[], bool] | None = None,
        duration_s: float | None = None,
        query_timeout_s: float = 2.0,
    ) -> BridgeStats:
        """Fly until should_stop(), duration_s (s) passes, or the vehicle is given up on.

        url: pymavlink connection string (``udpin:127.0.0.1:14540`` listens for a vehicle that
            sends there).  At least one of should_stop and duration_s is required.
        """
        if should_stop is None and duration_s is None:
            raise BridgeConfigError("run: give should_stop or duration_s so the loop ends")
        c = self.config
        oc = c.offboard
        token: Any = None
        cpu0 = time.thread_time()
        start = self.clock()
        conn = open_link(
            url,
            oc.system_id,
            oc.component_id,
            signing=self.signing,
            pin_system=oc.target_system,
            security=self.stats.link,
        )
        self.stats.link.signed = self.signing is not None
        out = Outbox(oc.system_id, oc.component_id, conn.write, self.signing)
        try:
            if self.session is not None:
                self._pub = self.session.declare_publisher(
                    wire.telemetry_key(self.fleet, c.agent_id)
                )
                token = self.session.liveliness().declare_token(
                    wire.alive_key(self.fleet, c.agent_id)
                )
                self.clock_sync.start()
                self.receiver.start(query_timeout_s)
                if self.briefs is not None:
                    self.briefs.start()
            client = self._new_client(self.clock())
            restart_at: float | None = None
            while True:
                now = self.clock()
                if duration_s is not None and now - start >= duration_s:
                    self.stats.reason = f"ran for {duration_s} s"
                    break
                if should_stop is not None and should_stop():
                    self.stats.reason = "stopped"
                    break
                while True:
                    m = conn.recv_msg()
                    if m is None:
                        break
                    if m.get_type() == "BAD_DATA":
                        continue
                    t = self.clock()
                    if m.get_type() == "ATTITUDE_TARGET" and m.get_srcSystem() == oc.target_system:
                        with contextlib.suppress(pk.PacketError):
                            self._q = pk.parse_attitude_target(m).q
                    out.send(self.link_clock.handle(m, t))
                    client.handle(m, t)
                self._publish_rejections()
                now = self.clock()
                self.core.clock = self._clock_to_fly(now)
                self._update_clock(now)
                if client.state == ClientState.ACTIVE:
                    self.core.engaged(self._fleet_time(now), self.receiver.current())
                out.send(self.link_clock.tick(now))
                out.send(client.tick(now))
                if self.briefs is not None:
                    self._lead(self._fleet_time(now))
                if client.finished:
                    vm = self.receiver.current()
                    if client.state == ClientState.FAILED:
                        if self._was_active or self.stats.restarts >= c.max_restarts:
                            why = client.status.reason + self.link_hint()
                            if self._was_active:
                                why += " (the vehicle had been flying: not taking it over again)"
                            self.stats.exit_status = EXIT_VEHICLE_FAILED
                            self.stats.reason = f"gave up on the vehicle: {why}"
                            log.error("%s: %s", c.agent_id, self.stats.reason)
                            break
                        if restart_at is None:
                            restart_at = now + c.restart_delay_s
                        if now >= restart_at:
                            restart_at = None
                            self.stats.restarts += 1
                            log.warning(
                                "%s: restarting the offboard sequence (%d/%d)",
                                c.agent_id,
                                self.stats.restarts,
                                c.max_restarts,
                            )
                            client = self._new_client(now)
                    elif self.core.has_work(vm, self._fleet_time(now)):
                        log.info("%s: new map to fly; engaging again", c.agent_id)
                        self.core.approach = None
                        client = self._new_client(now)
                now = self.clock()
                wait_readable(
                    conn,
                    min(client.next_wakeup_s(now), self.link_clock.next_wakeup_s(now), 0.05),
                )
        finally:
            if self.client is not None:
                self.stats.setpoints_sent = self._sent_before + self.client.stream.sent
                self.stats.streams_stopped = tuple(
                    getattr(pk.mav.mavlink_map.get(m), "msgname", str(m))
                    for m in self.client.quieted
                )
                if self.stats.streams_stopped:
                    log.info(
                        "%s: asked the vehicle to stop %d unused streams: %s",
                        self.config.agent_id,
                        len(self.stats.streams_stopped),
                        ", ".join(self.stats.streams_stopped),
                    )
            conn.close()
            if token is not None:
                with contextlib.suppress(Exception):
                    token.undeclare()
            if self._pub is not None:
                with contextlib.suppress(Exception):
                    self._pub.undeclare()
            self.receiver.close()
            if self.briefs is not None:
                self.briefs.close()
            self.clock_sync.close()
            self.stats.cpu_s = time.thread_time() - cpu0
            if self.stats.vehicle_clock is not None:
                log.info(
                    "%s: %s",
                    c.agent_id,
                    describe_fit(self.stats.vehicle_clock, self.link_clock.counters),
                )

            self.stats.wall_s = self.clock() - start
        return self.stats


def describe_fit(fit: VehicleClockFit, counters: LinkClockCounters | None = None) -> str:
    """One line on the vehicle's clock, for logs (``vehicle clock: rate ...``)."""
    rate = (
        f"rate {fit.rate:.5f} of ours (+-{fit.rate_stderr:.1e})"
        if fit.rate_known
        else "rate not yet fitted (taken as 1)"
    )
    text = (
        f"vehicle clock: {rate}, offset uncertainty {fit.uncertainty_s * 1000:.2f} ms from "
        f"{fit.exchanges} TIMESYNC exchanges over {fit.span_s:.1f} s ({fit.rejected} rejected "
        f"for slow round trips; median round trip {fit.median_rtt_s * 1000:.2f} ms)"
    )
    if counters is not None:
        text += (
            f"; answered {counters.timesync_answered} TIMESYNC and {counters.pings_answered} "
            "PING requests"
        )
    return text
