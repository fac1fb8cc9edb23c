"""A simulated PX4-like multirotor autopilot on a MAVLink 2 link (``fleet vehicle``).

Two layers:

- :class:`SimulatedPX4`: the autopilot as a state machine.  ``handle(msg, now_s)`` takes one
  received message and returns the replies; ``tick(now_s)`` advances the physics to ``now_s``,
  applies the offboard rules and returns the telemetry that is due.  It never reads a clock or
  touches a socket, so tests drive it with a fake clock.
- :func:`run_vehicle`: the thin link loop.  It opens a pymavlink connection, feeds received
  messages to the state machine, encodes what it returns with :mod:`~firmware_sim.mavlink.packets`
  and writes the bytes.  Time comes from an injected ``clock``.

What a ground station or offboard client sees (as from PX4): HEARTBEAT at 1 Hz from component 1
(quadrotor, PX4 autopilot, PX4 custom modes, armed flag); a COMMAND_ACK for every COMMAND_LONG
or COMMAND_INT; arm and disarm (400); DO_SET_MODE (176) to OFFBOARD, HOLD and LAND; take-off
(22) and land (21); REQUEST_MESSAGE
(512), REQUEST_AUTOPILOT_CAPABILITIES (520) and SET_MESSAGE_INTERVAL (511); SYS_STATUS with the
pre-arm check passing, EXTENDED_SYS_STATE, LOCAL_POSITION_NED, ATTITUDE, ATTITUDE_TARGET (whose
``thrust`` is |T| / max thrust), GLOBAL_POSITION_INT, HOME_POSITION, GPS_RAW_INT; the parameter
protocol for :data:`PARAMETERS`; TIMESYNC replies; and, as PX4 does, TIMESYNC requests of its own
(``timesync_rate_hz``, default 10 Hz) and PING requests (``ping_rate_hz``, 1 Hz).

Clock: the vehicle's clock (``time_boot_ms`` and every other stamp it sends, its TIMESYNC
replies and requests) runs at ``clock_rate`` times the clock it is driven with (default 1.0;
PX4 SITL's lockstep clock ran at about 0.985 of wall time), as a real vehicle's clock drifts;
the physics runs on the driving clock.

Offboard rules (PX4's): SET_POSITION_TARGET_LOCAL_NED is stored whatever the mode; OFFBOARD is
refused (``MAV_RESULT_DENIED``) unless setpoints have arrived at more than 2 Hz (no gap over
0.5 s) for at least ``SIM_OF_WARMUP_T`` seconds and the last is under 0.5 s old.  In OFFBOARD, if
no setpoint arrives for ``COM_OF_LOSS_T`` seconds (default 1.0 s), the vehicle switches to HOLD
at its current position and says so in a STATUSTEXT.  A malformed or non-finite setpoint is
dropped, never flown; ``SIM_SP_DROPPED`` counts them and a STATUSTEXT (at most one a second)
names the last reason.

Physics: :class:`~firmware_sim.vehicles.Multirotor3D` in ENU at 50 Hz (``controller="simple"``,
the fleet's PD law) or :class:`~firmware_sim.vehicles.Px4Multirotor3D` (``controller="px4"``,
PX4's cascaded position controller, which lags as PX4 does); NED setpoints are converted to ENU,
and a setpoint is extrapolated from its arrival with its own velocity and acceleration until the
next one arrives.  The ground is the plane z = ``ground_z_m`` (default 0, home altitude).  A
disarmed vehicle on the ground does not move; one disarmed in the air (forced) falls.

Unsafe setpoints (issue 15; docs/vehicle_safety.md): a setpoint outside the geofence
(:class:`Geofence`: a polygon or box, floor and ceiling, PX4's GF_MAX_HOR_DIST / GF_MAX_VER_DIST;
off unless given), non-finite where flown, or absurd (:func:`check_setpoint`) is refused: counted
(``SIM_SP_REFUSED``, SYS_STATUS ``errors_count1``), the vehicle switches to HOLD where it is
(GF_ACTION 2, PX4's default) and says so in one STATUSTEXT per run of refusals; the vehicle's own
position leaving the fence in OFFBOARD is a breach (HOLD).  The velocity the position controller
commands is limited to MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN
(:class:`SpeedLimits`, :func:`clamp_velocity`).

Signing (issue 15, item 4): :func:`run_vehicle` with a
:class:`~firmware_sim.mavlink.signing.LinkSigning` signs everything the vehicle sends and hands
the state machine only frames with a good signature; unsigned, badly signed and replayed ones
(commands, setpoints, anything) are ignored, counted (:class:`VehicleCounters`, the read-only
parameters ``SIM_SIGN_UNSIG`` and ``SIM_SIGN_BAD``) and reported in a STATUSTEXT at most once a
second (:meth:`SimulatedPX4.note_link`).

What else PX4 showed (issue 14; docs/mavlink.md, "fleet vehicle against PX4"), each optional so
that the defaults fly as before: arming answered TEMPORARILY_REJECTED for ``health_settle_s``
after boot (SYS_STATUS's pre-arm bit unhealthy until then); MAV_CMD_NAV_TAKEOFF (AUTO.TAKEOFF:
climb at MPC_TKO_SPEED to param7 m AMSL or MIS_TAKEOFF_ALT above the ground, then HOLD) and
MAV_CMD_NAV_LAND (AUTO.LAND: descend at MPC_LAND_SPEED); a land detector (on the ground, slow,
thrust below hover, for :data:`LAND_DETECT_S`: "Landing detected") and EXTENDED_SYS_STATE's
landed state ON_GROUND / TAKEOFF / IN_AIR / LANDING; auto-disarm COM_DISARM_LAND after landing
and COM_DISARM_PRFLT after arming without take-off (< 0: never, the defaults here; PX4's are 2
and 10 s); a wandering position estimate (``position_noise_m``) and a ground that is not at
local z = 0 (``ground_z_m``).
"""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, cast

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.frames import (
    GeoPoint,
    enu_to_ned,
    ned_to_enu,
    ned_to_geo,
    rotation_to_quaternion,
    thrust_to_attitude,
    thrust_to_rotation,
)
from firmware_sim.mavlink.link import (
    LinkSecurity,
    LinkStats,
    Outbox,
    open_link,
    receive_all,
    wait_readable,
)
from firmware_sim.mavlink.signing import LinkSigning
from firmware_sim.vehicles import (
    Multirotor3D,
    Px4Gains,
    Px4Multirotor3D,
    Setpoint,
    VehicleState,
    vehicle_model,
)

mav = pk.mav
Message = pk.Message

STREAM_MAX_GAP_S = 0.5
"""Largest gap between setpoints that still counts as a stream (PX4: more than 2 Hz), s."""

MAX_EXTRAPOLATION_S = 0.5
"""A setpoint is extrapolated with its velocity/acceleration for at most this long, s."""

GROUND_Z_M = 0.0
"""Default height of the ground plane in the local ENU frame, m (``VehicleConfig.ground_z_m``)."""

CONTROLLERS = ("simple", "px4")
"""``VehicleConfig.controller``: the fleet's PD law (:class:`~firmware_sim.vehicles.Multirotor3D`)
or PX4's cascaded position controller (:class:`~firmware_sim.vehicles.Px4Multirotor3D`)."""

AUTO_TAKEOFF = pk.Px4Mode(pk.PX4_MAIN_MODE_AUTO, 2)
"""PX4's AUTO.TAKEOFF mode (MAV_CMD_NAV_TAKEOFF)."""

AUTO_LAND = pk.Px4Mode(pk.PX4_MAIN_MODE_AUTO, 6)
"""PX4's AUTO.LAND mode (MAV_CMD_NAV_LAND)."""

NOISE_SMOOTH_S = 1.0
"""Time constant of the low-pass that smooths the position error (an EKF's estimate moves
smoothly), s."""

ON_GROUND_M = 0.05
"""The vehicle counts as on the ground within this height above it, m."""

LAND_DETECT_S = 4.0
"""The landed detector's time: on the ground, slower than :data:`LAND_DETECT_SPEED_MPS` and
with the thrust below :data:`LAND_DETECT_THRUST` of hover (or touching it) this long, s (PX4
SITL reported ON_GROUND 4 to 5 s after touching down, in 1 Hz EXTENDED_SYS_STATE)."""

LAND_DETECT_SPEED_MPS = 0.3
"""Largest speed of a landed vehicle, m/s."""

LAND_DETECT_THRUST = 0.95
"""A landed vehicle's thrust is below this fraction of the hover thrust (it is pushed down)."""

SPOOLUP_S = 1.0
"""COM_SPOOLUP_TIME: after arming, the motors spool up this long before a take-off, s."""

TAKEOFF_RAMP_S = 3.0
"""MPC_TKO_RAMP_T: PX4 ramps its thrust up from zero over this long before the vehicle leaves
the ground, and here the climb rate then ramps to MPC_TKO_SPEED over as long again, s.  With
the approach at MPC_Z_P (1/s) this flies PX4 SITL's measured take-off to 2.5 m within 0.3 m
(off the ground after 4.2 to 4.5 s, 90 % after 8.2 to 8.4 s; here 4 s and 7.9 s)."""

TAKEOFF_APPROACH_P = 1.0
"""MPC_Z_P: the take-off's climb rate is at most this times the height left, 1/s."""

TAKEOFF_REACHED_M = 0.3
"""A take-off is over (HOLD at the take-off point) within this height of its altitude, m."""

DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (Zurich): deg, deg, m AMSL."""

DEFAULT_RATES_HZ: tuple[tuple[int, float], ...] = (
    (mav.MAVLINK_MSG_ID_HEARTBEAT, 1.0),
    (mav.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
    (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1.0),
    (mav.MAVLINK_MSG_ID_GPS_RAW_INT, 1.0),
    (mav.MAVLINK_MSG_ID_HOME_POSITION, 0.5),
    (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0),
    (mav.MAVLINK_MSG_ID_ATTITUDE, 20.0),
    (mav.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0),
    (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0),
)
"""Telemetry stream rates, (message id, Hz); SET_MESSAGE_INTERVAL changes all but HEARTBEAT."""

SIMPLE_SPEED_LIMITS_MPS = (12.0, 12.0, 12.0)
"""The speed limits of ``controller="simple"`` when none are given, m/s: (horizontal, climb,
descent).  12 m/s is PX4's MPC_XY_VEL_MAX, over twice the 5.4 m/s the case study flies, and the
simple law's flights never commanded more (it was bounded only by thrust before).  PX4's own
vertical limits (3 / 1.5 m/s) would slow the simple law's climbs, so it keeps 12 there too;
``controller="px4"`` takes its :class:`~firmware_sim.vehicles.Px4Gains`' (PX4's 12 / 3 / 1.5)."""

PX4_SPEED_LIMITS_MPS = (12.0, 3.0, 1.5)
"""PX4's MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP and MPC_Z_VEL_MAX_DN defaults, m/s."""

ABSURD_POSITION_M = 1.0e5
"""A setpoint position farther than this from home on any axis is refused as absurd, fence or
no fence, m: MAVLink's local frame is float32, whose resolution is 1/128 m at 1e5 m, and a
multirotor's local frame (around its EKF origin) spans kilometres, not hundreds of them."""

ABSURD_SPEED_FACTOR = 2.0
"""A velocity feed-forward above this many times the speed limit (horizontal, climb or descent)
is refused: up to the limit it is flown, up to twice it is clamped as PX4 clamps it (a planner's
overshoot), beyond that it is no plan this vehicle can fly (a unit error, or garbage)."""

ABSURD_ACCEL_FACTOR = 2.0
"""An acceleration feed-forward above this many times the largest acceleration the thrust gives
(max thrust / mass) is refused: the controller saturates a feed-forward up to that, which is a
plan's peak; twice what the motors can do is not a plan."""

GF_ACTION_WARN = 1
"""GF_ACTION 1 (PX4's "Warning"): a refused setpoint is dropped and reported; the vehicle flies
on under its last accepted setpoint."""

GF_ACTION_HOLD = 2
"""GF_ACTION 2 (PX4's default, "Hold mode"): a refused setpoint or a fence breach switches the
vehicle to HOLD where it is (it brakes to rest there)."""


@dataclass(frozen=True)
class SpeedLimits:
    """The velocity the position controller may command (PX4's MPC_XY_VEL_MAX,
    MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN), m/s, each > 0."""

    xy_mps: float
    """Horizontal speed limit, m/s."""
    up_mps: float
    """Climb rate limit, m/s."""
    down_mps: float
    """Descent rate limit, m/s."""

    def __post_init__(self) -> None:
        for name in ("xy_mps", "up_mps", "down_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.1 <= v <= 100.0):
                raise ValueError(f"speed limit {name}: must be in [0.1, 100] m/s, got {v}")


@dataclass(frozen=True)
class Geofence:
    """Where the vehicle may be sent, in its local frame (ENU, m, home at the origin).

    Every part is optional; a fence with none is off.  ``polygon``: the horizontal boundary,
    (east, north) vertices in order (a box is four), at least 3; ``min_z_m`` / ``max_z_m``: the
    floor and ceiling, local z (ENU, up), m; ``max_hor_dist_m`` / ``max_ver_dist_m``: PX4's
    GF_MAX_HOR_DIST (horizontal distance from home) and GF_MAX_VER_DIST (height above home, the
    ground at ``ground_z_m``), m, 0 = off, as in PX4.
    """

    polygon: tuple[tuple[float, float], ...] = ()
    """Horizontal boundary: (east m, north m) vertices, () for none."""
    min_z_m: float | None = None
    """Floor, local z (ENU, up), m; None for none.  Setpoints are checked against it; a vehicle
    below it (taking off, landing) is not a breach."""
    max_z_m: float | None = None
    """Ceiling, local z (ENU, up), m; None for none."""
    max_hor_dist_m: float = 0.0
    """GF_MAX_HOR_DIST: largest horizontal distance from home, m (0: off)."""
    max_ver_dist_m: float = 0.0
    """GF_MAX_VER_DIST: largest height above home, m (0: off)."""

    def __post_init__(self) -> None:
        if self.polygon:
            if len(self.polygon) < 3:
                raise ValueError(
                    f"geofence polygon: needs at least 3 vertices (E,N), got {len(self.polygon)}"
                )
            for vertex in self.polygon:
                if len(vertex) != 2 or not all(math.isfinite(c) for c in vertex):
                    raise ValueError(f"geofence polygon: vertex {vertex}: expected 2 finite m")
            if abs(_polygon_area(self.polygon)) < 1e-6:
                raise ValueError("geofence polygon: its area is zero; give the vertices in order")
        for name in ("min_z_m", "max_z_m"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and abs(v) <= ABSURD_POSITION_M):
                raise ValueError(f"geofence {name}: must be finite, |z| <= 1e5 m, got {v}")
        if self.min_z_m is not None and self.max_z_m is not None and self.min_z_m >= self.max_z_m:
            raise ValueError(
                f"geofence: floor {self.min_z_m} m must be below ceiling {self.max_z_m} m"
            )
        for name in ("max_hor_dist_m", "max_ver_dist_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 10_000.0):
                raise ValueError(f"geofence {name}: must be in [0, 10000] m (0: off), got {v}")

    @property
    def active(self) -> bool:
        """True when any part of the fence is set."""
        return bool(
            self.polygon
            or self.min_z_m is not None
            or self.max_z_m is not None
            or self.max_hor_dist_m > 0.0
            or self.max_ver_dist_m > 0.0
        )

    def violation(
        self, enu: Sequence[float], home_z_m: float = 0.0, *, floor: bool = True
    ) -> str | None:
        """Why the point enu (m, ENU, local frame) is outside the fence, or None if inside.

        home_z_m: local z of home (the ground), m, for GF_MAX_VER_DIST.  floor: check the
        floor too (setpoints: yes; the vehicle's own position: no)."""
        x, y, z = enu[0], enu[1], enu[2]
        if self.polygon and not _inside_polygon(self.polygon, x, y):
            return f"outside the fence polygon at E {x:.1f} N {y:.1f} m"
        if self.max_hor_dist_m > 0.0 and math.hypot(x, y) > self.max_hor_dist_m:
            return f"{math.hypot(x, y):.1f} m from home > GF_MAX_HOR_DIST {self.max_hor_dist_m:g}"
        if self.max_z_m is not None and z > self.max_z_m:
            return f"z {z:.1f} m above the fence ceiling {self.max_z_m:g} m"
        if self.max_ver_dist_m > 0.0 and z - home_z_m > self.max_ver_dist_m:
            return f"{z - home_z_m:.1f} m above home > GF_MAX_VER_DIST {self.max_ver_dist_m:g}"
        if floor and self.min_z_m is not None and z < self.min_z_m:
            return f"z {z:.1f} m below the fence floor {self.min_z_m:g} m"
        return None


def _polygon_area(poly: Sequence[tuple[float, float]]) -> float:
    """Signed area of a polygon (shoelace), m^2."""
    n = len(poly)
    return 0.5 * sum(
        poly[i][0] * poly[(i + 1) % n][1] - poly[(i + 1) % n][0] * poly[i][1] for i in range(n)
    )


def _inside_polygon(poly: Sequence[tuple[float, float]], x: float, y: float) -> bool:
    """True when (x, y) (m) is inside the polygon or on its boundary (even-odd rule)."""
    n = len(poly)
    inside = False
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
        # on an edge: inside
        cross = (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0)
        if (
            abs(cross) <= 1e-9
            and min(x0, x1) - 1e-9 <= x <= max(x0, x1) + 1e-9
            and min(y0, y1) - 1e-9 <= y <= max(y0, y1) + 1e-9
        ):
            return True
        if (y0 > y) != (y1 > y) and x < x0 + (y - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


def check_setpoint(
    target: pk.PositionTarget,
    fence: Geofence,
    limits: SpeedLimits,
    max_accel_mps2: float,
    home_z_m: float = 0.0,
) -> tuple[str, str] | None:
    """Why a parsed setpoint is unsafe to fly, or None when it may be flown.  Pure.

    target: as parsed (NED, m, m/s, m/s^2, every used field finite).  fence: where it may go
    (checked on its position, when it has one).  limits: the speed limits, m/s; a velocity
    feed-forward over :data:`ABSURD_SPEED_FACTOR` times them is absurd.  max_accel_mps2: the
    largest acceleration the thrust gives, m/s^2; a feed-forward over
    :data:`ABSURD_ACCEL_FACTOR` times it is absurd.  home_z_m: local z of home, m (ENU).
    Returns (short reason for a STATUSTEXT, full reason).
    """
    if target.position is not None:
        enu = ned_to_enu(target.position)
        if max(abs(c) for c in enu) > ABSURD_POSITION_M:
            n, e, d = target.position
            return "absurd position", (
                f"position N {n:.3g} E {e:.3g} D {d:.3g} m: beyond {ABSURD_POSITION_M:g} m"
            )
        why = fence.violation(enu, home_z_m)
        if why is not None:
            return "outside geofence", why
    if target.velocity is not None:
        vn, ve, vd = target.velocity
        f = ABSURD_SPEED_FACTOR
        for what, speed, limit in (
            ("horizontal", math.hypot(vn, ve), limits.xy_mps),
            ("climb", -vd, limits.up_mps),
            ("descent", vd, limits.down_mps),
        ):
            if speed > f * limit:
                return "absurd velocity", (
                    f"velocity: {what} {speed:.3g} m/s > {f:g} x the limit {limit:g} m/s"
                )
    if target.acceleration is not None:
        a = math.sqrt(sum(c * c for c in target.acceleration))
        if a > ABSURD_ACCEL_FACTOR * max_accel_mps2:
            return "absurd acceleration", (
                f"acceleration {a:.3g} m/s^2 > {ABSURD_ACCEL_FACTOR:g} x the thrust's "
                f"{max_accel_mps2:.3g} m/s^2"
            )
    return None


def clamp_velocity(
    v_pos: Sequence[float], v_ff: Sequence[float], limits: SpeedLimits
) -> tuple[tuple[float, float, float], bool, bool]:
    """PX4's velocity setpoint limit: v_pos + v_ff (m/s, ENU; the position term and the
    feed-forward) horizontally limited to ``limits.xy_mps`` keeping the position term first (PX4's
    ``constrainXY``), vertically to [-down, up].  Returns (velocity m/s ENU, horizontal clamped,
    vertical clamped)."""
    sx, sy = v_pos[0] + v_ff[0], v_pos[1] + v_ff[1]
    xy_clamped = math.hypot(sx, sy) > limits.xy_mps
    if xy_clamped:
        n0 = math.hypot(v_pos[0], v_pos[1])
        if n0 >= limits.xy_mps:
            sx, sy = v_pos[0] / n0 * limits.xy_mps, v_pos[1] / n0 * limits.xy_mps
        else:
            a = v_ff[0] ** 2 + v_ff[1] ** 2
            b = 2.0 * (v_pos[0] * v_ff[0] + v_pos[1] * v_ff[1])
            c = n0 * n0 - limits.xy_mps**2
            s = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
            sx, sy = v_pos[0] + s * v_ff[0], v_pos[1] + s * v_ff[1]
    vz = v_pos[2] + v_ff[2]
    z_clamped = not -limits.down_mps <= vz <= limits.up_mps
    vz = min(max(vz, -limits.down_mps), limits.up_mps)
    return (sx, sy, vz), xy_clamped, z_clamped


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of the simulated autopilot."""

    name: str
    """Parameter id (PX4 style, up to 16 characters)."""
    param_type: int
    """MAV_PARAM_TYPE: INT32 or REAL32."""
    default: float
    """Default value (unit in :attr:`doc`)."""
    doc: str
    """What it means, with its unit."""
    minimum: float = -math.inf
    """Smallest accepted value."""
    maximum: float = math.inf
    """Largest accepted value."""
    writable: bool = True
    """False for read-only values (counters); a PARAM_SET is answered with the current value."""


PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("COM_OF_LOSS_T", pk.PARAM_REAL32, 1.0,
              "offboard loss timeout, s: no setpoint for this long in OFFBOARD -> HOLD",
              0.1, 60.0),
    ParamSpec("MAV_SYS_ID", pk.PARAM_INT32, 1, "this vehicle's MAVLink system id",
              1, 255, writable=False),
    ParamSpec("MPC_TILTMAX_AIR", pk.PARAM_REAL32, 45.0,
              "largest tilt of the thrust from vertical, deg (read-only, from the model)",
              writable=False),
    ParamSpec("SIM_OF_WARMUP_T", pk.PARAM_REAL32, 0.5,
              "setpoints must stream this long before OFFBOARD is accepted, s", 0.0, 10.0),
    ParamSpec("SIM_ARM_REFUSE", pk.PARAM_INT32, 0,
              "refuse this many arming requests (-1: refuse all), for tests", -1, 1_000_000),
    ParamSpec("SIM_SP_DROPPED", pk.PARAM_INT32, 0,
              "malformed or non-finite setpoints dropped (counter)", writable=False),
    ParamSpec("SIM_SP_RECEIVED", pk.PARAM_INT32, 0,
              "setpoints accepted (counter)", writable=False),
    ParamSpec("SIM_MASS_KG", pk.PARAM_REAL32, 1.5, "vehicle mass, kg (read-only)",
              writable=False),
    ParamSpec("SIM_THR_MAX_N", pk.PARAM_REAL32, 0.0,
              "maximum thrust, N (read-only); ATTITUDE_TARGET.thrust is |T| / this",
              writable=False),
    ParamSpec("COM_DISARM_LAND", pk.PARAM_REAL32, -1.0,
              "disarm this long after landing is detected, s (< 0: never; PX4's default 2)",
              -1.0, 60.0),
    ParamSpec("COM_DISARM_PRFLT", pk.PARAM_REAL32, -1.0,
              "disarm this long after arming when it has not taken off, s (< 0: never; "
              "PX4's default 10)", -1.0, 600.0),
    ParamSpec("MIS_TAKEOFF_ALT", pk.PARAM_REAL32, 2.5,
              "MAV_CMD_NAV_TAKEOFF's height above home when its altitude is not given, m",
              0.5, 100.0),
    ParamSpec("MPC_TKO_SPEED", pk.PARAM_REAL32, 1.5, "take-off climb rate, m/s", 0.2, 5.0),
    ParamSpec("MPC_LAND_SPEED", pk.PARAM_REAL32, 0.7, "landing descent rate, m/s", 0.2, 3.0),
    ParamSpec("MPC_XY_VEL_MAX", pk.PARAM_REAL32, 12.0,
              "horizontal velocity the position controller may command, m/s", 0.1, 100.0),
    ParamSpec("MPC_Z_VEL_MAX_UP", pk.PARAM_REAL32, 12.0,
              "climb rate the position controller may command, m/s", 0.1, 100.0),
    ParamSpec("MPC_Z_VEL_MAX_DN", pk.PARAM_REAL32, 12.0,
              "descent rate the position controller may command, m/s", 0.1, 100.0),
    ParamSpec("GF_ACTION", pk.PARAM_INT32, GF_ACTION_HOLD,
              "on a refused setpoint or a fence breach: 1 warn only, 2 HOLD (PX4's default)",
              GF_ACTION_WARN, GF_ACTION_HOLD),
    ParamSpec("GF_MAX_HOR_DIST", pk.PARAM_REAL32, 0.0,
              "largest horizontal distance from home, m (0: off)", 0.0, 10_000.0),
    ParamSpec("GF_MAX_VER_DIST", pk.PARAM_REAL32, 0.0,
              "largest height above home, m (0: off)", 0.0, 10_000.0),
    ParamSpec("SIM_GF_POLY_N", pk.PARAM_INT32, 0,
              "vertices of the fence polygon (0: none; read-only, set by flags)",
              writable=False),
    ParamSpec("SIM_GF_Z_MIN", pk.PARAM_REAL32, -ABSURD_POSITION_M,
              "fence floor, local z (ENU), m (-1e5: none; read-only)", writable=False),
    ParamSpec("SIM_GF_Z_MAX", pk.PARAM_REAL32, ABSURD_POSITION_M,
              "fence ceiling, local z (ENU), m (1e5: none; read-only)", writable=False),
    ParamSpec("SIM_SP_REFUSED", pk.PARAM_INT32, 0,
              "setpoints refused as unsafe: outside the fence, non-finite or absurd (counter)",
              writable=False),
    ParamSpec("SIM_GF_BREACHES", pk.PARAM_INT32, 0,
              "times the vehicle's position left the fence in OFFBOARD (counter)",
              writable=False),
    ParamSpec("SIM_SIGN_UNSIG", pk.PARAM_INT32, 0,
              "frames ignored for carrying no signature, with a signing key (counter)",
              writable=False),
    ParamSpec("SIM_SIGN_BAD", pk.PARAM_INT32, 0,
              "frames ignored for a bad signature or a replayed timestamp (counter)",
              writable=False),
)  # fmt: skip
"""The vehicle's parameters, in PARAM_VALUE index order."""


@dataclass(frozen=True)
class VehicleConfig:
    """How to build a simulated vehicle."""

    system_id: int = 1
    """MAVLink system id, 1..255."""
    mass_kg: float = 1.5
    """Mass, kg."""
    min_thrust_N: float | None = None
    """Minimum thrust, N (default 0.1 m g)."""
    max_thrust_N: float | None = None
    """Maximum thrust, N (default 2 m g)."""
    home: GeoPoint = DEFAULT_HOME
    """Global position of the local frame's origin (home)."""
    start_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Start position in the local frame, m, ENU; z >= 0 (the ground is z = 0)."""
    physics_rate_hz: float = 50.0
    """Physics and controller tick, Hz."""
    loss_timeout_s: float = 1.0
    """Initial COM_OF_LOSS_T, s."""
    warmup_s: float = 0.5
    """Initial SIM_OF_WARMUP_T, s."""
    refuse_arming: int = 0
    """Initial SIM_ARM_REFUSE: arming requests to refuse (-1 all)."""
    rates_hz: tuple[tuple[int, float], ...] = DEFAULT_RATES_HZ
    """Telemetry stream rates, (message id, Hz)."""
    clock_rate: float = 1.0
    """The vehicle's clock runs this many seconds per second of the driving clock, 1
    (0.5..2; 0.985 imitates PX4 SITL's lockstep clock)."""
    timesync_rate_hz: float = 10.0
    """Its own TIMESYNC requests, Hz (0: none; PX4 sends about 10)."""
    ping_rate_hz: float = 1.0
    """Its own PING requests, Hz (0: none; PX4 sends 1)."""
    controller: str = "simple"
    """Position controller: ``"simple"`` (the fleet's PD law, tight tracking) or ``"px4"``
    (PX4's cascaded controller with velocity and tilt limits: lags as PX4 does)."""
    gains: Px4Gains | None = None
    """PX4's controller parameters for ``controller="px4"`` (default: PX4's defaults)."""
    drag_N_per_mps: float = 0.0
    """Linear air drag on the body, N/(m/s), for ``controller="px4"`` (PX4 SITL's SIH
    quadrotor: SIH_KDV 1.0 on 1 kg)."""
    position_noise_m: float = 0.0
    """Standard deviation of the error of the reported position, m, per axis (0: exact).  A
    first-order Gauss-Markov process with time constant ``position_noise_tau_s`` smoothed over
    :data:`NOISE_SMOOTH_S`, as an EKF's GPS-driven estimate wanders; the vehicle flies its true
    position, so the report wanders around the setpoint."""
    position_noise_tau_s: float = 5.0
    """Correlation time of the position error, s."""
    noise_seed: int | None = None
    """Seed of the position error's random numbers (default: the system id)."""
    ground_z_m: float = GROUND_Z_M
    """Height of the ground in the local frame, m, ENU (PX4's EKF put it between -0.66 and
    +0.55 m): a vehicle on the ground reports this local z, and HOME_POSITION says so."""
    health_settle_s: float = 0.0
    """Arming is refused (TEMPORARILY_REJECTED, as PX4's health checks do until EKF2 settles)
    this long after boot, s; SYS_STATUS's pre-arm bit is unhealthy until then."""
    disarm_land_s: float = -1.0
    """Initial COM_DISARM_LAND, s: disarm this long after landing is detected (< 0: never)."""
    disarm_preflight_s: float = -1.0
    """Initial COM_DISARM_PRFLT, s: disarm this long after arming without take-off (< 0:
    never)."""
    speed_limits: SpeedLimits | None = None
    """Initial MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN, m/s (default: the
    controller's: :data:`SIMPLE_SPEED_LIMITS_MPS` for ``"simple"``, the gains' for ``"px4"``)."""
    geofence: Geofence = field(default_factory=Geofence)
    """Where setpoints may send the vehicle (default: no fence); its GF_MAX_HOR_DIST and
    GF_MAX_VER_DIST are the initial parameters."""
    gf_action: int = GF_ACTION_HOLD
    """Initial GF_ACTION: :data:`GF_ACTION_HOLD` (PX4's default) or :data:`GF_ACTION_WARN`."""

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id: must be 1..255, got {self.system_id}")
        if len(self.start_enu) != 3 or not all(math.isfinite(v) for v in self.start_enu):
            raise ValueError(f"start_enu: expected 3 finite numbers (m, ENU), got {self.start_enu}")
        if not (math.isfinite(self.ground_z_m) and abs(self.ground_z_m) <= 100.0):
            raise ValueError(f"ground_z_m: must be in [-100, 100] m, got {self.ground_z_m}")
        if self.start_enu[2] < self.ground_z_m:
            raise ValueError(
                f"start_enu: z must be >= ground_z_m ({self.ground_z_m} m, the ground), got "
                f"{self.start_enu[2]}"
            )
        if self.controller not in CONTROLLERS:
            raise ValueError(
                f"controller: one of {', '.join(CONTROLLERS)}, got {self.controller!r}"
            )
        if not (math.isfinite(self.drag_N_per_mps) and 0.0 <= self.drag_N_per_mps <= 100.0):
            raise ValueError(
                f"drag_N_per_mps: must be in [0, 100] N/(m/s), got {self.drag_N_per_mps}"
            )
        if self.drag_N_per_mps > 0.0 and self.controller != "px4":
            raise ValueError('drag_N_per_mps: needs controller="px4" (the PD law has no drag)')
        if not (math.isfinite(self.position_noise_m) and 0.0 <= self.position_noise_m <= 10.0):
            raise ValueError(f"position_noise_m: must be in [0, 10] m, got {self.position_noise_m}")
        if not (math.isfinite(self.position_noise_tau_s) and self.position_noise_tau_s > 0.0):
            raise ValueError(
                f"position_noise_tau_s: must be > 0 s, got {self.position_noise_tau_s}"
            )
        if not (math.isfinite(self.health_settle_s) and 0.0 <= self.health_settle_s <= 600.0):
            raise ValueError(f"health_settle_s: must be in [0, 600] s, got {self.health_settle_s}")
        for name, hi in (("disarm_land_s", 60.0), ("disarm_preflight_s", 600.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and -1.0 <= v <= hi):
                raise ValueError(f"{name}: must be in [-1, {hi:g}] s (< 0: never), got {v}")
        if not self.physics_rate_hz > 0:
            raise ValueError(f"physics_rate_hz: must be > 0, got {self.physics_rate_hz}")
        if self.gf_action not in (GF_ACTION_WARN, GF_ACTION_HOLD):
            raise ValueError(
                f"gf_action: {GF_ACTION_WARN} (warn) or {GF_ACTION_HOLD} (hold), got "
                f"{self.gf_action}"
            )
        start_why = self.geofence.violation(self.start_enu, self.ground_z_m, floor=False)
        if start_why is not None:
            raise ValueError(f"start_enu: outside the geofence ({start_why})")
        if not (math.isfinite(self.clock_rate) and 0.5 <= self.clock_rate <= 2.0):
            raise ValueError(f"clock_rate: must be in [0.5, 2] (1 = exact), got {self.clock_rate}")
        for name in ("timesync_rate_hz", "ping_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 100.0):
                raise ValueError(f"{name}: must be in [0, 100] Hz (0: none), got {v}")


@dataclass
class VehicleCounters:
    """What the vehicle counted (mutable, for reports and tests)."""

    setpoints_received: int = 0
    """SET_POSITION_TARGET_LOCAL_NED accepted."""
    setpoints_dropped: int = 0
    """SET_POSITION_TARGET_LOCAL_NED dropped as malformed or non-finite."""
    last_drop_reason: str = ""
    """Why the last one was dropped."""
    commands: int = 0
    """COMMAND_LONG/COMMAND_INT handled."""
    offboard_losses: int = 0
    """Times OFFBOARD was left for HOLD because setpoints stopped."""
    physics_steps: int = 0
    """Physics ticks run."""
    physics_skipped_s: float = 0.0
    """Simulated time skipped because the process fell more than 1 s behind, s."""
    setpoint_gaps_s: list[float] = field(default_factory=list)
    """Gaps between consecutive accepted setpoints, s (the last 10 000)."""
    setpoints_refused: int = 0
    """SET_POSITION_TARGET_LOCAL_NED refused as unsafe (outside the fence, non-finite or
    absurd); a non-finite one counts in :attr:`setpoints_dropped` too (the parser drops it)."""
    last_refusal_reason: str = ""
    """Why the last one was refused."""
    refusal_episodes: int = 0
    """Runs of refused setpoints (each ended by an accepted one): one STATUSTEXT each."""
    fence_breaches: int = 0
    """Times the vehicle's position left the fence in OFFBOARD."""
    unsigned_refused: int = 0
    """Frames ignored for carrying no signature (signing on)."""
    bad_signature_refused: int = 0
    """Frames ignored for a wrong signature or an old, replayed timestamp (signing on)."""
    last_signing_refusal: str = ""
    """The last frame ignored by signing, in words (message, sender, reason)."""
    signing_notices: int = 0
    """STATUSTEXTs sent about them."""


class SimulatedPX4:
    """The simulated autopilot's state machine (no I/O, no clock reads).

    config: the vehicle.  now_s: the clock's time at boot, s (any monotonic clock).
    """

    def __init__(self, config: VehicleConfig, now_s: float) -> None:
        self.config = config
        self.system_id = config.system_id
        self.component_id = mav.MAV_COMP_ID_AUTOPILOT1
        model = vehicle_model(
            3, config.mass_kg, min_thrust_N=config.min_thrust_N, max_thrust_N=config.max_thrust_N
        )
        assert isinstance(model, Multirotor3D)
        if config.controller == "px4":
            gains = config.gains if config.gains is not None else Px4Gains()
            if config.speed_limits is not None:
                lim = config.speed_limits
                gains = replace(
                    gains, xy_vel_max=lim.xy_mps, z_vel_max_up=lim.up_mps, z_vel_max_dn=lim.down_mps
                )
            model = Px4Multirotor3D(
                model.mass_kg,
                model.min_thrust_N,
                model.max_thrust_N,
                gains=gains,
                drag_N_per_mps=config.drag_N_per_mps,
            )
            limits = SpeedLimits(gains.xy_vel_max, gains.z_vel_max_up, gains.z_vel_max_dn)
        else:
            limits = config.speed_limits or SpeedLimits(*SIMPLE_SPEED_LIMITS_MPS)
        self.model: Multirotor3D = model
        self.ground_z = config.ground_z_m
        self.boot_s = now_s
        self.state: VehicleState = model.at_rest(config.start_enu)
        self.armed = False
        self.mode: pk.Px4Mode = pk.HOLD
        self.counters = VehicleCounters()
        self._specs = {p.name: p for p in PARAMETERS}
        self._params: dict[str, float] = {p.name: p.default for p in PARAMETERS}
        self._params.update(
            COM_OF_LOSS_T=config.loss_timeout_s,
            MAV_SYS_ID=config.system_id,
            MPC_TILTMAX_AIR=math.degrees(model.max_tilt_rad),
            SIM_OF_WARMUP_T=config.warmup_s,
            SIM_ARM_REFUSE=config.refuse_arming,
            SIM_MASS_KG=model.mass_kg,
            SIM_THR_MAX_N=model.max_thrust_N,
            COM_DISARM_LAND=config.disarm_land_s,
            COM_DISARM_PRFLT=config.disarm_preflight_s,
            MPC_XY_VEL_MAX=limits.xy_mps,
            MPC_Z_VEL_MAX_UP=limits.up_mps,
            MPC_Z_VEL_MAX_DN=limits.down_mps,
            GF_ACTION=config.gf_action,
            GF_MAX_HOR_DIST=config.geofence.max_hor_dist_m,
            GF_MAX_VER_DIST=config.geofence.max_ver_dist_m,
            SIM_GF_POLY_N=len(config.geofence.polygon),
        )
        fence = config.geofence
        if fence.min_z_m is not None:
            self._params["SIM_GF_Z_MIN"] = fence.min_z_m
        if fence.max_z_m is not None:
            self._params["SIM_GF_Z_MAX"] = fence.max_z_m
        self._limits = limits
        self._fence = fence
        self._max_accel_mps2 = model.max_thrust_N / model.mass_kg
        self._refusing = False  # in a run of refused setpoints (one STATUSTEXT per run)
        self._breached = False  # the position is outside the fence (one STATUSTEXT per breach)
        self._hold_enu: tuple[float, ...] = self.state.position
        self._target: pk.PositionTarget | None = None
        self._target_rx_s = -math.inf
        self._stream_start_s = -math.inf
        self._ref_pos: list[float] = list(self.state.position)
        self._ref_vel: list[float] = [0.0, 0.0, 0.0]
        self._yaw_ned = 0.0
        self._in_air = False
        self._sim_s: float | None = None
        self._dt = 1.0 / config.physics_rate_hz
        self._rates: dict[int, float] = dict(config.rates_hz)
        self._default_rates = dict(config.rates_hz)
        self._due: dict[int, float] = dict.fromkeys(self._rates, now_s)
        self._drop_notice_due = now_s
        self._drop_notice_pending = False
        self._signing_notice_due = now_s
        self._signing_reported = 0
        self._outbox: list[Message] = []
        self._timesync_due = now_s
        self._ping_due = now_s
        self._ping_seq = 0
        self.timesync_replies: list[tuple[float, int, int]] = []
        """Answers to its TIMESYNC requests: (arrival s, tc1 ns, ts1 ns), the last 1000."""
        self._rng = random.Random(
            config.system_id if config.noise_seed is None else config.noise_seed
        )
        self._noise = [0.0, 0.0, 0.0]
        self._walk = [0.0, 0.0, 0.0]
        self._armed_s = -math.inf
        self._took_off = False
        self._landed_since: float | None = None
        self._ground_since: float | None = None
        self._takeoff: tuple[float, float] | None = None  # (start z, target z), m ENU
        self._land_z: float | None = None  # the landing descent's setpoint height, m ENU
        self._takeoff_t0: float | None = None  # when the take-off climb started, s
        self._takeoff_z = 0.0  # the take-off's reference height, m ENU
        self.events: list[tuple[float, str]] = []
        """What the vehicle did on its own: (s of the driving clock, "landed" / "disarmed by
        landing" / "disarmed preflight" / "takeoff reached"), the last 1000."""

    # -- queries ------------------------------------------------------------------------------

    def param(self, name: str) -> float:
        """Current value of a parameter (see :data:`PARAMETERS`)."""
        return self._params[name]

    def set_param(self, name: str, value: float) -> None:
        """Set a parameter as PARAM_SET would (range-checked; read-only ones refused)."""
        spec = self._specs.get(name)
        if spec is None:
            raise KeyError(f"{name}: no such parameter; known: {', '.join(self._specs)}")
        if not spec.writable:
            raise ValueError(f"{name}: read-only")
        v = float(value)
        if spec.param_type == pk.PARAM_INT32:
            v = float(int(v))
        if not (math.isfinite(v) and spec.minimum <= v <= spec.maximum):
            raise ValueError(f"{name}: must be in [{spec.minimum}, {spec.maximum}], got {value}")
        self._params[name] = v
        if name.startswith("MPC_") and "_VEL_MAX" in name:
            p = self._params
            self._limits = SpeedLimits(
                p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]
            )
            if isinstance(self.model, Px4Multirotor3D):
                self.model.gains = replace(
                    self.model.gains,
                    xy_vel_max=self._limits.xy_mps,
                    z_vel_max_up=self._limits.up_mps,
                    z_vel_max_dn=self._limits.down_mps,
                )
        elif name.startswith("GF_MAX_"):
            self._fence = replace(
                self._fence,
                max_hor_dist_m=self._params["GF_MAX_HOR_DIST"],
                max_ver_dist_m=self._params["GF_MAX_VER_DIST"],
            )

    @property
    def speed_limits(self) -> SpeedLimits:
        """The speed limits flown now (the MPC_*_VEL_MAX parameters), m/s."""
        return self._limits

    @property
    def geofence(self) -> Geofence:
        """The fence checked now (the flags' polygon and floor/ceiling, GF_MAX_* parameters)."""
        return self._fence

    def vehicle_time_s(self, now_s: float) -> float:
        """The vehicle's own clock, s since boot, at now_s (s of the driving clock): it runs at
        ``clock_rate``."""
        return (now_s - self.boot_s) * self.config.clock_rate

    def time_boot_ms(self, now_s: float) -> int:
        """Milliseconds since boot on the vehicle's clock at now_s (s)."""
        return int(self.vehicle_time_s(now_s) * 1000.0) & 0xFFFFFFFF

    def _usec(self, now_s: float) -> int:
        return int(self.vehicle_time_s(now_s) * 1e6)

    def stream_ok(self, now_s: float) -> bool:
        """True when setpoints stream fast enough, long enough, for OFFBOARD to be accepted."""
        return (
            now_s - self._target_rx_s <= STREAM_MAX_GAP_S
            and self._target_rx_s - self._stream_start_s >= self._params["SIM_OF_WARMUP_T"]
        )

    @property
    def in_air(self) -> bool:
        """True once the vehicle has left the ground, until the landed detector says it landed."""
        return self._in_air

    def health_ok(self, now_s: float) -> bool:
        """True once the simulated health checks have settled (``health_settle_s`` after boot)."""
        return now_s - self.boot_s >= self.config.health_settle_s

    def landed_state(self) -> int:
        """MAV_LANDED_STATE as PX4's EXTENDED_SYS_STATE gives it: ON_GROUND while landed, else
        TAKEOFF or LANDING in those modes and IN_AIR otherwise."""
        if not self._in_air:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == AUTO_TAKEOFF:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode == AUTO_LAND:
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def reported_position_enu(self) -> tuple[float, float, float]:
        """The position the vehicle reports (its estimate): true position plus the position
        error (``position_noise_m``), m, ENU."""
        p = self.state.position
        n = self._noise
        return (p[0] + n[0], p[1] + n[1], p[2] + n[2])

    # -- inputs -------------------------------------------------------------------------------

    def handle(self, msg: Message, now_s: float) -> list[Message]:
        """React to one received message; returns the replies (in send order)."""
        kind = msg.get_type()
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return []
        return handler(self, msg, now_s)

    def note_link(self, security: LinkSecurity, now_s: float) -> None:
        """Take the link's signing refusals (counted by the link, which never hands such a
        frame to :meth:`handle`): counters and parameters follow them, and a STATUSTEXT
        (WARNING) names the counts and the last one, at most once a second while they grow."""
        c = self.counters
        c.unsigned_refused = security.unsigned
        c.bad_signature_refused = security.bad_signature + security.stale
        c.last_signing_refusal = security.last_refused
        self._params["SIM_SIGN_UNSIG"] = c.unsigned_refused
        self._params["SIM_SIGN_BAD"] = c.bad_signature_refused
        total = c.unsigned_refused + c.bad_signature_refused
        if total == self._signing_reported or now_s < self._signing_notice_due:
            return
        self._signing_reported = total
        self._signing_notice_due = now_s + 1.0
        c.signing_notices += 1
        # STATUSTEXT holds 50 characters: "Signing: ignored 12 unsigned, 3 bad; last sys 200"
        text = f"Signing: ignored {c.unsigned_refused} unsigned, {c.bad_signature_refused} bad"
        if security.last_refused_system is not None:
            text += f"; last sys {security.last_refused_system}"
        self._outbox.append(self._text(mav.MAV_SEVERITY_WARNING, text))

    def set_mode(self, mode: pk.Px4Mode, now_s: float) -> None:
        """Switch mode as a pilot or the failsafe would (no checks): OFFBOARD, HOLD,
        AUTO_TAKEOFF or AUTO_LAND."""
        if mode in (pk.HOLD, AUTO_LAND):
            self._hold_enu = self.state.position
        if mode != AUTO_LAND:
            self._land_z = None
        if mode != AUTO_TAKEOFF:
            self._takeoff = None
        self.mode = mode

    def _event(self, now_s: float, what: str, text: str) -> None:
        if len(self.events) >= 1000:
            del self.events[:500]
        self.events.append((now_s, what))
        self._outbox.append(self._text(mav.MAV_SEVERITY_INFO, text))

    def _disarm(self, now_s: float, what: str, text: str) -> None:
        self.armed = False
        self._event(now_s, what, text)

    def _refuse(self, now_s: float, short: str, reason: str) -> list[Message]:
        """Refuse an unsafe setpoint: count it, hold (GF_ACTION 2, in OFFBOARD) and say so once
        per run of refusals.  Returns the STATUSTEXT to send, if any."""
        c = self.counters
        c.setpoints_refused += 1
        c.last_refusal_reason = reason
        self._params["SIM_SP_REFUSED"] = c.setpoints_refused
        hold = self._params["GF_ACTION"] == GF_ACTION_HOLD and self.mode == pk.OFFBOARD
        if hold:
            self.set_mode(pk.HOLD, now_s)
        if self._refusing:
            return []
        self._refusing = True
        c.refusal_episodes += 1
        text = f"Setpoint refused: {short}" + (", holding" if hold else "")
        return [self._text(mav.MAV_SEVERITY_WARNING, text)]

    def _on_setpoint(self, msg: Message, now_s: float) -> list[Message]:
        if msg.target_system not in (0, self.system_id):
            return []
        try:
            target = pk.parse_set_position_target_local_ned(msg)
        except pk.PacketError as exc:
            c = self.counters
            c.setpoints_dropped += 1
            c.last_drop_reason = str(exc)
            self._params["SIM_SP_DROPPED"] = c.setpoints_dropped
            self._drop_notice_pending = True
            bad = pk.nonfinite_setpoint_groups(msg)
            if bad:  # NaN or infinity where it would be flown: unsafe, not only malformed
                return self._refuse(now_s, f"non-finite {bad[0]}", f"{', '.join(bad)}: {exc}")
            return []
        unsafe = check_setpoint(
            target, self._fence, self._limits, self._max_accel_mps2, self.ground_z
        )
        if unsafe is not None:
            return self._refuse(now_s, *unsafe)
        self._refusing = False
        c = self.counters
        c.setpoints_received += 1
        self._params["SIM_SP_RECEIVED"] = c.setpoints_received
        gap = now_s - self._target_rx_s
        if math.isfinite(gap):
            if len(c.setpoint_gaps_s) >= 10_000:
                del c.setpoint_gaps_s[:5_000]
            c.setpoint_gaps_s.append(gap)
        if gap > STREAM_MAX_GAP_S:
            self._stream_start_s = now_s
        if target.position is None and (self._target is None or self._target.position is not None):
            self._ref_pos = list(self.state.position)
        if (target.velocity is None and target.position is None) and (
            self._target is None or self._target.velocity is not None
        ):
            self._ref_vel = list(self.state.velocity)
        self._target = target
        self._target_rx_s = now_s
        if target.yaw is not None:
            self._yaw_ned = target.yaw
        return []

    def _on_command(self, msg: Message, now_s: float) -> list[Message]:
        cmd = pk.parse_command(msg)
        if cmd.target_system not in (0, self.system_id) or cmd.target_component not in (
            0,
            self.component_id,
        ):
            return []
        self.counters.commands += 1
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()

        def ack(result: int, *extra: Message) -> list[Message]:
            return [pk.build_command_ack(cmd.command, result, src_sys, src_comp), *extra]

        c = cmd.command
        p = cmd.params
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p[0] > 0.5, p[1] == pk.FORCE_DISARM_MAGIC, now_s, ack)
        if c == mav.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p, now_s, ack)
        if c == mav.MAV_CMD_REQUEST_MESSAGE:
            reply = self._message(int(p[0]), now_s)
            if reply is None:
                return ack(mav.MAV_RESULT_UNSUPPORTED)
            return ack(mav.MAV_RESULT_ACCEPTED, reply)
        if c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ack(mav.MAV_RESULT_ACCEPTED, pk.build_autopilot_version(self.system_id))
        if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return ack(self._set_interval(int(p[0]), p[1], now_s))
        if c == mav.MAV_CMD_NAV_TAKEOFF:
            return self._nav_takeoff(p[6], now_s, ack)
        if c == mav.MAV_CMD_NAV_LAND:
            self.set_mode(AUTO_LAND, now_s)
            self._land_z = self.state.position[2]
            return ack(mav.MAV_RESULT_ACCEPTED)
        return ack(mav.MAV_RESULT_UNSUPPORTED)

    def _nav_takeoff(
        self, alt_amsl_m: float, now_s: float, ack: Callable[..., list[Message]]
    ) -> list[Message]:
        """MAV_CMD_NAV_TAKEOFF: climb from where it is to param7 (m AMSL) or MIS_TAKEOFF_ALT
        above the ground, then HOLD there.  Refused in the air, as PX4 refuses it there."""
        if self._in_air:
            return ack(
                mav.MAV_RESULT_DENIED,
                self._text(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: already in air"),
            )
        if math.isfinite(alt_amsl_m):
            target = alt_amsl_m - self.config.home.alt_m
        else:
            target = self.ground_z + self._params["MIS_TAKEOFF_ALT"]
        if not target > self.state.position[2] + ON_GROUND_M:
            return ack(
                mav.MAV_RESULT_DENIED,
                self._text(mav.MAV_SEVERITY_CRITICAL, "Takeoff denied: altitude below vehicle"),
            )
        self.set_mode(AUTO_TAKEOFF, now_s)
        self._hold_enu = (self.state.position[0], self.state.position[1], target)
        self._takeoff = (self.state.position[2], target)
        self._takeoff_z = self.state.position[2]
        self._takeoff_t0 = now_s if self.armed else None
        return ack(mav.MAV_RESULT_ACCEPTED)

    def _arm_disarm(
        self, arm: bool, force: bool, now_s: float, ack: Callable[..., list[Message]]
    ) -> list[Message]:
        if arm:
            if self.armed:
                return ack(mav.MAV_RESULT_ACCEPTED)
            if not self.health_ok(now_s):
                return ack(
                    mav.MAV_RESULT_TEMPORARILY_REJECTED,
                    self._text(
                        mav.MAV_SEVERITY_CRITICAL,
                        "Arming denied: health checks not settled (estimator)",
                    ),
                )
            refuse = int(self._params["SIM_ARM_REFUSE"])
            if refuse != 0:
                if refuse > 0:
                    self._params["SIM_ARM_REFUSE"] = refuse - 1
                return ack(
                    mav.MAV_RESULT_DENIED,
                    self._text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: SIM_ARM_REFUSE is set"),
                )
            if self.mode == pk.OFFBOARD and not self.stream_ok(now_s):
                return ack(
                    mav.MAV_RESULT_DENIED,
                    self._text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard setpoints"),
                )
            self.armed = True
            self._armed_s = now_s
            self._took_off = self._in_air
            self._landed_since = None
            if self.mode == pk.HOLD:
                self._hold_enu = self.state.position
            if self.mode == AUTO_TAKEOFF:
                self._takeoff_t0 = now_s
            return ack(mav.MAV_RESULT_ACCEPTED, self._text(mav.MAV_SEVERITY_INFO, "Armed"))
        if not self.armed:
            return ack(mav.MAV_RESULT_ACCEPTED)
        if self._in_air and not force:
            return ack(
                mav.MAV_RESULT_DENIED,
                self._text(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: vehicle in air"),
            )
        self.armed = False
        return ack(mav.MAV_RESULT_ACCEPTED, self._text(mav.MAV_SEVERITY_INFO, "Disarmed"))

    def _do_set_mode(
        self, p: tuple[float, ...], now_s: float, ack: Callable[..., list[Message]]
    ) -> list[Message]:
        if not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return ack(
                mav.MAV_RESULT_DENIED,
                self._text(mav.MAV_SEVERITY_WARNING, "Set mode: param1 needs CUSTOM_MODE_ENABLED"),
            )
        main, sub = int(p[1]), int(p[2])
        if main == pk.PX4_MAIN_MODE_OFFBOARD:
            if not self.stream_ok(now_s):
                return ack(
                    mav.MAV_RESULT_DENIED,
                    self._text(
                        mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no setpoints"
                    ),
                )
            self.set_mode(pk.OFFBOARD, now_s)
            return ack(mav.MAV_RESULT_ACCEPTED)
        if (main, sub) == (pk.HOLD.main, pk.HOLD.sub):
            if self.mode != pk.HOLD:
                self.set_mode(pk.HOLD, now_s)
            return ack(mav.MAV_RESULT_ACCEPTED)
        if (main, sub) == (AUTO_LAND.main, AUTO_LAND.sub):
            self.set_mode(AUTO_LAND, now_s)
            self._land_z = self.state.position[2]
            return ack(mav.MAV_RESULT_ACCEPTED)
        name = pk.Px4Mode(main, sub).name
        return ack(
            mav.MAV_RESULT_DENIED,
            self._text(
                mav.MAV_SEVERITY_WARNING, f"Mode {name} not simulated; OFFBOARD, HOLD, LAND only"
            ),
        )

    def _set_interval(self, msg_id: int, interval_us: float, now_s: float) -> int:
        if msg_id not in self._default_rates or msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return mav.MAV_RESULT_DENIED
        if interval_us == 0:
            rate = self._default_rates[msg_id]
        elif interval_us < 0:
            rate = 0.0
        else:
            rate = min(1e6 / interval_us, self.config.physics_rate_hz)
        self._rates[msg_id] = rate
        self._due[msg_id] = now_s
        return mav.MAV_RESULT_ACCEPTED

    def _on_param_request_list(self, msg: Message, now_s: float) -> list[Message]:
        if msg.target_system not in (0, self.system_id):
            return []
        return [self._param_value(i) for i in range(len(PARAMETERS))]

    def _on_param_request_read(self, msg: Message, now_s: float) -> list[Message]:
        if msg.target_system not in (0, self.system_id):
            return []
        if msg.param_index >= 0:
            if msg.param_index < len(PARAMETERS):
                return [self._param_value(msg.param_index)]
            return []
        for i, spec in enumerate(PARAMETERS):
            if spec.name == msg.param_id:
                return [self._param_value(i)]
        return []

    def _on_param_set(self, msg: Message, now_s: float) -> list[Message]:
        if msg.target_system not in (0, self.system_id):
            return []
        req = pk.parse_param_set(msg)
        for i, spec in enumerate(PARAMETERS):
            if spec.name == req.name:
                if req.param_type == spec.param_type:
                    try:
                        self.set_param(spec.name, req.value)
                    except ValueError as exc:
                        return [
                            self._param_value(i),
                            self._text(mav.MAV_SEVERITY_WARNING, str(exc)),
                        ]
                return [self._param_value(i)]
        return []

    def _on_timesync(self, msg: Message, now_s: float) -> list[Message]:
        try:
            ts = pk.parse_timesync(msg)
        except pk.PacketError:
            return []
        if not ts.is_request:
            if len(self.timesync_replies) >= 1000:
                del self.timesync_replies[:500]
            self.timesync_replies.append((now_s, ts.tc1_ns, ts.ts1_ns))
            return []
        return [pk.build_timesync_reply(ts, max(1, int(self.vehicle_time_s(now_s) * 1e9)))]

    _HANDLERS: ClassVar[dict[str, Callable[[SimulatedPX4, Message, float], list[Message]]]] = {
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint,
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
    }

    # -- time ---------------------------------------------------------------------------------

    def tick(self, now_s: float) -> list[Message]:
        """Advance physics to now_s (s), apply the offboard rules, return the telemetry due."""
        if self._sim_s is None:
            self._sim_s = now_s
        behind = now_s - self._sim_s
        if behind > 1.0:  # the process stalled: do not try to catch up a long backlog
            self.counters.physics_skipped_s += behind - self._dt
            self._sim_s = now_s - self._dt
        while self._sim_s + self._dt <= now_s + 1e-9:
            step_start = self._sim_s
            self._sim_s += self._dt
            self._failsafe(self._sim_s)
            # the model integrates one step from its state under the setpoint of the step's
            # start (as an agent does); taking the step's end would fly about one step ahead
            self._physics_step(step_start, self._dt)
            self._land_detector(self._sim_s)
            self._fence_monitor(self._sim_s)
        if now_s - self._sim_s > 1e-6:
            # a partial step to now, so that telemetry sent now reports the state at now
            step_start = self._sim_s
            self._sim_s = now_s
            self._physics_step(step_start, now_s - step_start)
        out = self._outbox
        self._outbox = []
        cfg = self.config
        if cfg.timesync_rate_hz > 0 and now_s >= self._timesync_due:
            self._timesync_due = _next_due(self._timesync_due, now_s, 1.0 / cfg.timesync_rate_hz)
            out.append(pk.build_timesync(0, max(1, int(self.vehicle_time_s(now_s) * 1e9))))
        if cfg.ping_rate_hz > 0 and now_s >= self._ping_due:
            self._ping_due = _next_due(self._ping_due, now_s, 1.0 / cfg.ping_rate_hz)
            out.append(pk.build_ping(self._usec(now_s), self._ping_seq))
            self._ping_seq = (self._ping_seq + 1) & 0xFFFFFFFF
        for msg_id, rate in self._rates.items():
            if rate <= 0.0 or now_s < self._due[msg_id]:
                continue
            period = 1.0 / rate
            self._due[msg_id] += period
            if self._due[msg_id] < now_s:
                self._due[msg_id] = now_s + period
            m = self._message(msg_id, now_s)
            if m is not None:
                out.append(m)
        if self._drop_notice_pending and now_s >= self._drop_notice_due:
            self._drop_notice_pending = False
            self._drop_notice_due = now_s + 1.0
            c = self.counters
            out.append(
                self._text(
                    mav.MAV_SEVERITY_WARNING,
                    f"Setpoint dropped ({c.setpoints_dropped}): {c.last_drop_reason}",
                )
            )
        return out

    def _failsafe(self, now_s: float) -> None:
        if self.mode != pk.OFFBOARD:
            return
        if now_s - self._target_rx_s > self._params["COM_OF_LOSS_T"]:
            self.counters.offboard_losses += 1
            self.set_mode(pk.HOLD, now_s)
            self._outbox.append(
                self._text(
                    mav.MAV_SEVERITY_CRITICAL, "Failsafe: offboard signal lost, holding position"
                )
            )

    def _land_detector(self, now_s: float) -> None:
        """PX4's land detector and auto-disarm (COM_DISARM_LAND, COM_DISARM_PRFLT), and the end
        of a take-off, after a physics step ending at now_s (s)."""
        s = self.state
        height = s.position[2] - self.ground_z
        if height > ON_GROUND_M:
            if not self._in_air:
                self._in_air = True
            self._took_off = self._took_off or self.armed
            self._ground_since = None
        elif not self.armed:
            self._in_air = False
            self._ground_since = None
        elif self._in_air:
            hover = self.model.mass_kg * self.model.gravity_mps2
            low = self.model.command_magnitude_N(s) < LAND_DETECT_THRUST * hover or height <= 1e-9
            if math.hypot(*s.velocity) < LAND_DETECT_SPEED_MPS and low:
                if self._ground_since is None:
                    self._ground_since = now_s
                elif now_s - self._ground_since >= LAND_DETECT_S - 1e-9:
                    self._in_air = False
                    self._ground_since = None
                    self._landed_since = now_s
                    self._event(now_s, "landed", "Landing detected")
            else:
                self._ground_since = None
        if (
            self.mode == AUTO_TAKEOFF
            and self._takeoff is not None
            and s.position[2] >= self._takeoff[1] - TAKEOFF_REACHED_M
        ):
            target = self._takeoff[1]
            self.set_mode(pk.HOLD, now_s)
            self._hold_enu = (s.position[0], s.position[1], target)
            self._event(now_s, "takeoff reached", "Takeoff reached, holding")
        if not self.armed:
            return
        disarm_land = self._params["COM_DISARM_LAND"]
        if (
            not self._in_air
            and self._landed_since is not None
            and disarm_land >= 0.0
            and now_s - self._landed_since >= disarm_land - 1e-9
        ):
            self._disarm(now_s, "disarmed by landing", "Disarmed by landing")
            return
        preflight = self._params["COM_DISARM_PRFLT"]
        if (
            not self._took_off
            and not self._in_air
            and preflight >= 0.0
            and now_s - self._armed_s >= preflight - 1e-9
        ):
            self._disarm(now_s, "disarmed preflight", "Disarmed by auto preflight disarming")

    def _setpoint_enu(self, now_s: float, dt: float) -> Setpoint:
        """The (position m, velocity m/s, acceleration m/s^2) ENU setpoint flown at now_s (s)."""
        zero = (0.0, 0.0, 0.0)
        if self.mode == AUTO_TAKEOFF and self._takeoff is not None:
            hx, hy, _ = self._hold_enu
            z0, target = self._takeoff
            if self._takeoff_t0 is None:
                return (hx, hy, z0), zero, zero
            # PX4's take-off: spool-up, thrust ramp, then a climb rate ramping to MPC_TKO_SPEED,
            # at most MPC_Z_P times the height left
            climbing = now_s - self._takeoff_t0 - SPOOLUP_S - TAKEOFF_RAMP_S
            if climbing <= 0.0:
                return (hx, hy, z0), zero, zero
            speed = self._params["MPC_TKO_SPEED"]
            rate = min(
                speed * min(climbing / TAKEOFF_RAMP_S, 1.0),
                TAKEOFF_APPROACH_P * max(target - self._takeoff_z, 0.0),
            )
            self._takeoff_z += rate * dt
            return (hx, hy, self._takeoff_z), (0.0, 0.0, rate), zero
        if self.mode == AUTO_LAND and self._land_z is not None:
            speed = self._params["MPC_LAND_SPEED"]
            # the descent's setpoint goes on below the ground (by at most 1 m), so that the
            # controller pushes the vehicle down there and the land detector sees low thrust
            self._land_z = max(self._land_z - speed * dt, self.ground_z - 1.0)
            hx, hy, _ = self._hold_enu
            down = (0.0, 0.0, -speed) if self._land_z > self.ground_z - 1.0 else zero
            return (hx, hy, self._land_z), down, zero
        if self.mode != pk.OFFBOARD or self._target is None:
            return self._hold_enu, zero, zero
        t = self._target
        # extrapolate the setpoint to the step's time, backwards too: a setpoint received after
        # the step's start is dated back rather than flown early
        age = min(max(now_s - self._target_rx_s, -MAX_EXTRAPOLATION_S), MAX_EXTRAPOLATION_S)
        a = ned_to_enu(t.acceleration) if t.acceleration is not None else zero
        v0: Sequence[float]
        v: Sequence[float]
        if t.velocity is not None:
            v0 = ned_to_enu(t.velocity)
            v = tuple(v0[i] + a[i] * age for i in range(3))
        elif t.position is not None:
            v0 = zero
            v = zero
        else:
            for i in range(3):
                self._ref_vel[i] += a[i] * dt
            v0 = v = tuple(self._ref_vel)
        if t.position is not None:
            p0 = ned_to_enu(t.position)
            p = tuple(p0[i] + v0[i] * age + 0.5 * a[i] * age * age for i in range(3))
        else:
            for i in range(3):
                self._ref_pos[i] += v[i] * dt
            p = tuple(self._ref_pos)
        return p, v, a

    def _physics_step(self, now_s: float, dt: float) -> None:
        """Advance the vehicle from now_s (s) by dt (s) under the setpoint of now_s."""
        self.counters.physics_steps += 1
        sigma = self.config.position_noise_m
        if sigma > 0.0:
            # a first-order Gauss-Markov process (time constant tau), smoothed by a first-order
            # low-pass (NOISE_SMOOTH_S), scaled so that the output's deviation is sigma
            tau = self.config.position_noise_tau_s
            k = math.sqrt(2.0 * dt / tau * (tau + NOISE_SMOOTH_S) / tau) * sigma
            a = dt / NOISE_SMOOTH_S
            for i in range(3):
                self._walk[i] += -self._walk[i] * dt / tau + k * self._rng.gauss(0.0, 1.0)
                self._noise[i] += (self._walk[i] - self._noise[i]) * a
        s = self.state
        ground = self.ground_z
        if self.armed:
            if not self._in_air and isinstance(self.model, Px4Multirotor3D):
                s = self.model.reset_integral(s)  # PX4 empties its integrals while landed
            setpoint = self._setpoint_enu(now_s, dt)
            if not isinstance(self.model, Px4Multirotor3D):  # PX4's model limits it itself
                setpoint = self._speed_limited(setpoint)
            s = self.model.step(s, setpoint, dt)
        elif s.position[2] > ground or s.velocity[2] > 0.0:  # disarmed in the air: falls
            g = self.model.gravity_mps2
            vel = (s.velocity[0], s.velocity[1], s.velocity[2] - g * dt)
            pos = (
                s.position[0] + s.velocity[0] * dt,
                s.position[1] + s.velocity[1] * dt,
                s.position[2] + s.velocity[2] * dt - 0.5 * g * dt * dt,
            )
            s = VehicleState(pos, vel, (0.0, 0.0, 0.0))
        else:
            if s.command != (0.0, 0.0, 0.0):
                s = replace(s, command=(0.0, 0.0, 0.0))
            self.state = s
            self._in_air = False
            return
        if s.position[2] < ground:  # touched the ground: stop there
            s = replace(
                s, position=(s.position[0], s.position[1], ground), velocity=(0.0, 0.0, 0.0)
            )
        self.state = s

    def _speed_limited(self, setpoint: Setpoint) -> Setpoint:
        """The simple PD law's setpoint (ENU, m, m/s, m/s^2) with the velocity it commands
        limited as PX4's position controller limits it.

        The PD law's ``a_ff + kp e_p + kd (v_sp - v)`` is ``a_ff + kd (v_cmd - v)`` with the
        commanded velocity ``v_cmd = v_sp + (kp / kd) e_p``; where :func:`clamp_velocity` shortens
        that, those axes fly a velocity setpoint (position error 0, the clamped velocity, no
        acceleration feed-forward, which would push past the limit).  Unclamped, the setpoint is
        returned as it is, so that flights under the limits fly exactly as before."""
        p_sp, v_sp, a_ff = (tuple(part) for part in setpoint)
        pos = self.state.position
        k = self.model.kp / self.model.kd
        v_pos = [k * (p_sp[i] - pos[i]) for i in range(3)]
        v, xy, z = clamp_velocity(v_pos, v_sp, self._limits)
        if not (xy or z):
            return setpoint
        p, vv, a = list(p_sp), list(v_sp), list(a_ff)
        for i in (*((0, 1) if xy else ()), *((2,) if z else ())):
            p[i], vv[i], a[i] = pos[i], v[i], 0.0
        return tuple(p), tuple(vv), tuple(a)

    def _fence_monitor(self, now_s: float) -> None:
        """PX4's geofence check on the vehicle's own (estimated) position, after a physics step
        ending at now_s (s): leaving the fence in OFFBOARD is a breach (counted; HOLD there under
        GF_ACTION 2; one STATUSTEXT until it is back inside).  The floor is not checked (a
        vehicle taking off or landing passes below it)."""
        if not self._fence.active:
            return
        why = self._fence.violation(self.reported_position_enu(), self.ground_z, floor=False)
        if why is None:
            self._breached = False
            return
        if self._breached or self.mode != pk.OFFBOARD or not self.armed:
            return
        self._breached = True
        c = self.counters
        c.fence_breaches += 1
        self._params["SIM_GF_BREACHES"] = c.fence_breaches
        hold = self._params["GF_ACTION"] == GF_ACTION_HOLD
        if hold:
            self.set_mode(pk.HOLD, now_s)
        self._outbox.append(
            self._text(
                mav.MAV_SEVERITY_WARNING, "Geofence breached" + (", holding" if hold else "")
            )
        )

    # -- telemetry ----------------------------------------------------------------------------

    def _text(self, severity: int, text: str) -> Message:
        return pk.build_statustext(severity, text)

    def _param_value(self, index: int) -> Message:
        spec = PARAMETERS[index]
        value = self._params[spec.name]
        if spec.param_type == pk.PARAM_INT32:
            value = int(value)
        return pk.build_param_value(
            pk.ParamValue(spec.name, value, spec.param_type, len(PARAMETERS), index)
        )

    def _message(self, msg_id: int, now_s: float) -> Message | None:
        """The message with this id as it reads now, or None if we do not send it."""
        tb = self.time_boot_ms(now_s)
        s = self.state
        reported = self.reported_position_enu()
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
            return pk.build_heartbeat_px4(armed=self.armed, mode=self.mode, system_status=status)
        if msg_id == mav.MAVLINK_MSG_ID_SYS_STATUS:
            sys_status: Any = pk.build_sys_status()
            if not self.health_ok(now_s):  # pre-arm checks failing until health settles
                sys_status.onboard_control_sensors_health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
            # errors_count1 (autopilot-specific): the setpoints refused as unsafe, so far
            sys_status.errors_count1 = min(self.counters.setpoints_refused, 0xFFFF)
            return cast(Message, sys_status)
        if msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.MAVLink_extended_sys_state_message(
                mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
            )
        if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return pk.build_local_position_ned(tb, enu_to_ned(reported), enu_to_ned(s.velocity))
        if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
            roll, pitch, yaw = thrust_to_attitude(s.command, self._yaw_ned)
            return pk.build_attitude(tb, roll, pitch, yaw)
        if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            q = rotation_to_quaternion(thrust_to_rotation(s.command, self._yaw_ned))
            thrust = self.model.command_magnitude_N(s) / self.model.max_thrust_N
            return pk.build_attitude_target(tb, q, thrust)
        home = self.config.home
        if msg_id in (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_GPS_RAW_INT):
            ned = enu_to_ned(reported)
            geo = ned_to_geo(home, ned)
            vel = enu_to_ned(s.velocity)
            if msg_id == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
                return pk.build_gps_raw_int(
                    self._usec(now_s),
                    geo.lat_deg,
                    geo.lon_deg,
                    geo.alt_m,
                    math.hypot(vel[0], vel[1]),
                )
            return pk.build_global_position_int(
                tb,
                geo.lat_deg,
                geo.lon_deg,
                geo.alt_m,
                -ned[2] - self.ground_z,
                vel,
                math.degrees(self._yaw_ned) % 360.0,
            )
        if msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
            return pk.build_home_position(
                home.lat_deg,
                home.lon_deg,
                home.alt_m + self.ground_z,
                (0.0, 0.0, -self.ground_z),
                self._usec(now_s),
            )
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return pk.build_autopilot_version(self.system_id)
        return None


def _next_due(due_s: float, now_s: float, period_s: float) -> float:
    """The next deadline of a periodic message after the one at due_s (s), sent at now_s (s):
    one period later, or a period after now when that is already past (no burst to catch up)."""
    nxt = due_s + period_s
    return nxt if nxt >= now_s else now_s + period_s


# -- the link loop ------------------------------------------------------------------------------


def run_vehicle(
    url: str,
    config: VehicleConfig,
    *,
    clock: Callable[[], float] = time.monotonic,
    duration_s: float | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_ready: Callable[[SimulatedPX4], None] | None = None,
    calls: Callable[[SimulatedPX4, float], None] | None = None,
    on_message: Callable[[Message, float], None] | None = None,
    signing: LinkSigning | None = None,
    security: LinkSecurity | None = None,
) -> tuple[SimulatedPX4, LinkStats]:
    """Run a simulated vehicle on a MAVLink link until duration_s (s) passes or should_stop().

    url: pymavlink connection string (``udpout:127.0.0.1:14540`` sends to a listening client).
    clock: monotonic time source, s.  on_ready: called once with the state machine.
    calls: called every loop turn with (vehicle, now_s), for tests that play a pilot.
    on_message: called with every received message and its arrival time (s), a tap for logs
        (only the messages the vehicle takes: with signing, those with a good signature).
    signing: sign what the vehicle sends and ignore every received frame without a good
        signature (counted in security and by the vehicle, reported in STATUSTEXT).
    security: the link's refusal counters (a new :class:`LinkSecurity` by default).
    Returns the state machine and the link's statistics.
    """
    sec = security if security is not None else LinkSecurity()
    conn = open_link(url, config.system_id, mav.MAV_COMP_ID_AUTOPILOT1, signing=signing,
                     security=sec)  # fmt: skip
    stats = LinkStats()
    cpu0 = time.thread_time()
    start = clock()
    px4 = SimulatedPX4(config, start)
    out = Outbox(config.system_id, mav.MAV_COMP_ID_AUTOPILOT1, conn.write, signing)
    if on_ready is not None:
        on_ready(px4)
    period = 1.0 / config.physics_rate_hz
    try:
        while True:
            now = clock()
            if duration_s is not None and now - start >= duration_s:
                break
            if should_stop is not None and should_stop():
                break
            for m in receive_all(conn, stats):
                t = clock()
                if on_message is not None:
                    on_message(m, t)
                out.send(px4.handle(m, t))
            now = clock()
            if signing is not None:
                px4.note_link(sec, now)
            if calls is not None:
                calls(px4, now)
            out.send(px4.tick(now))
            next_tick = (px4._sim_s or now) + period
            wait_readable(conn, min(next_tick - clock(), period))
    finally:
        conn.close()
        stats.packets_sent = out.sent
        stats.cpu_s = time.thread_time() - cpu0
        stats.wall_s = clock() - start
    return px4, stats
