"""One MAVLink client script, flown against the real PX4 SITL and against ``fleet vehicle``.

:func:`run_probe` connects to one autopilot (a pymavlink URL it listens on), plays the same
sequence of commands and setpoints whatever answers, and returns what it measured as a
:class:`ProbeResult`: the test (``test_px4_vs_imitation.py``) compares the two.  The sequence:

1. wait for HEARTBEAT and a local position; arm every 0.5 s until accepted (PX4 answers
   TEMPORARILY_REJECTED until EKF2 and its health checks settle), then stay armed on the
   ground and wait for the pre-flight auto-disarm (COM_DISARM_PRFLT);
2. arm again, MAV_CMD_NAV_TAKEOFF with no altitude (MIS_TAKEOFF_ALT), hold;
3. stream position setpoints at the hover point at 20 Hz, OFFBOARD, hold (hover wander);
4. a position-only step of :data:`STEP_M` north (rise time, overshoot);
5. a position-only ramp at :data:`RAMP_MPS` east (lag), then the same ramp back with its velocity
   as feed-forward (lag);
6. a position-only step of :data:`BIG_STEP_M` north (tilt and velocity limits);
7. MAV_CMD_NAV_LAND: landed state LANDING, "landed" (ON_GROUND), auto-disarm (COM_DISARM_LAND).

Every wait is bounded; the connection is closed on return.  Times are on this process's
monotonic clock, positions in the autopilot's local NED frame (m).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.link import LinkStats, Outbox, open_link, receive_all, wait_readable

mav = pk.mav

CLIENT_SYSTEM, CLIENT_COMPONENT = 245, 191
"""The probe's own MAVLink ids (an onboard computer)."""

SETPOINT_HZ = 20.0
"""Setpoint stream rate, Hz."""

TAKEOFF_TIMEOUT_S = 25.0
"""Longest wait for the take-off to end (the mode leaves AUTO.TAKEOFF), s."""

TAKEOFF_HOLD_S = 3.0
"""How long the probe holds after the take-off, s."""

HOVER_S = 4.0
"""Hover in OFFBOARD before the step, s (wander measured over it)."""

STEP_M = 3.0
"""The position step, m north."""

STEP_S = 9.0
"""How long the step is held, s."""

RAMP_MPS = 1.0
"""The ramps' speed, m/s."""

RAMP_S = 8.0
"""Each ramp's duration, s."""

BIG_STEP_M = 12.0
"""The large position step, m north (saturates the tilt)."""

BIG_STEP_S = 8.0
"""How long the large step is held, s."""

LAND_TIMEOUT_S = 60.0
"""Longest wait for landing and disarm after NAV_LAND, s: the bridge's own wait (PX4 SITL's
land detector reported ON_GROUND 9 to 27 s after the command in ten runs, docs/mavlink.md, and
once not within 40 s: its height estimate drifts on the ground)."""


@dataclass
class ProbeResult:
    """What the probe measured on one autopilot (times s, positions m NED, angles deg)."""

    name: str
    """Which autopilot ("px4" or "imitation")."""
    arm_answers: list[str] = field(default_factory=list)
    """Every answer to the first arming attempts, in order (MAV_RESULT names)."""
    armable_after_s: float = math.nan
    """From the first HEARTBEAT to the accepted arm, s."""
    preflight_disarm_s: float = math.nan
    """From the accepted arm (on the ground, no take-off) to the auto-disarm, s."""
    takeoff_ack: str = ""
    """The answer to MAV_CMD_NAV_TAKEOFF."""
    takeoff_landed_states: list[str] = field(default_factory=list)
    """EXTENDED_SYS_STATE's landed states seen during the take-off, in order, deduplicated."""
    ground_z: float = math.nan
    """Local z on the ground before take-off, m (NED: negative is up)."""
    takeoff_height: float = math.nan
    """Height above that ground at the end of the take-off hold, m."""
    takeoff_t90_s: float = math.nan
    """From NAV_TAKEOFF to 90 % of that height, s."""
    mode_after_takeoff: str = ""
    """The mode after the take-off."""
    offboard_ack: str = ""
    """The answer to DO_SET_MODE OFFBOARD."""
    hover_wander_m: float = math.nan
    """Largest horizontal distance from the hover setpoint in the hover, m."""
    step_t50_s: float = math.nan
    """From the step to half of it, s."""
    step_t90_s: float = math.nan
    """From the step to 90 % of it, s."""
    step_overshoot_m: float = math.nan
    """Largest distance past the step's target along it, m."""
    ramp_lag_m: float = math.nan
    """Distance behind the position-only ramp's setpoint along it, median over its last 3 s, m."""
    ramp_ff_lag_m: float = math.nan
    """The same with the ramp's velocity as feed-forward, m."""
    big_step_max_tilt_deg: float = math.nan
    """Largest tilt (from ATTITUDE roll and pitch) during the large step, deg."""
    big_step_max_speed_mps: float = math.nan
    """Largest horizontal speed during the large step, m/s."""
    land_ack: str = ""
    """The answer to MAV_CMD_NAV_LAND."""
    land_landed_states: list[str] = field(default_factory=list)
    """Landed states seen after NAV_LAND, in order, deduplicated."""
    landed_after_s: float = math.nan
    """From NAV_LAND to EXTENDED_SYS_STATE ON_GROUND, s."""
    disarm_after_landed_s: float = math.nan
    """From the start of the ON_GROUND run that the disarm ended to the HEARTBEAT's disarmed
    flag, s."""
    land_ground_entries: int = 0
    """How often the landed state turned ON_GROUND after NAV_LAND."""
    landed_height: float = math.nan
    """Height above the take-off's ground after landing, m."""
    takeoff_profile: list[tuple[float, float]] = field(default_factory=list)
    """(s since NAV_TAKEOFF, height above the ground m) every 0.5 s during the take-off."""
    land_profile: list[tuple[float, float]] = field(default_factory=list)
    """(s since NAV_LAND, height above the take-off's ground m) every 0.5 s until landed."""
    texts: list[str] = field(default_factory=list)
    """Every STATUSTEXT received."""
    errors: list[str] = field(default_factory=list)
    """What went wrong (a step that timed out), in words."""


def _result_name(result: int | None) -> str:
    return "none" if result is None else pk.result_name(result)


def _landed_name(state: int) -> str:
    return {
        mav.MAV_LANDED_STATE_UNDEFINED: "UNDEFINED",
        mav.MAV_LANDED_STATE_ON_GROUND: "ON_GROUND",
        mav.MAV_LANDED_STATE_IN_AIR: "IN_AIR",
        mav.MAV_LANDED_STATE_TAKEOFF: "TAKEOFF",
        mav.MAV_LANDED_STATE_LANDING: "LANDING",
    }.get(state, str(state))


def _dedup(items: list[str]) -> list[str]:
    out: list[str] = []
    for x in items:
        if not out or out[-1] != x:
            out.append(x)
    return out


class _Client:
    """The probe's link: receive, record, stream setpoints, send commands."""

    def __init__(self, url: str, target_system: int, clock: Callable[[], float]) -> None:
        self.conn = open_link(url, CLIENT_SYSTEM, CLIENT_COMPONENT)
        self.out = Outbox(CLIENT_SYSTEM, CLIENT_COMPONENT, self.conn.write)
        self.stats = LinkStats()
        self.target = target_system
        self.clock = clock
        self.t_boot0: float | None = None
        self.first_heartbeat_s: float | None = None
        self.armed = False
        self.mode = pk.HOLD
        self.landed_state: int | None = None
        self.landed_log: list[tuple[float, int]] = []
        self.positions: list[tuple[float, tuple[float, float, float], tuple[float, ...]]] = []
        self.tilts: list[tuple[float, float]] = []
        self.armed_log: list[tuple[float, bool]] = []
        self.acks: list[tuple[float, int, int]] = []
        self.texts: list[str] = []
        self.setpoint: Callable[[float], pk.Message] | None = None
        self._next_sp = 0.0
        self._next_hb = 0.0

    def close(self) -> None:
        self.conn.close()

    def pump(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Receive (and stream) for up to seconds (s); True as soon as until() holds."""
        end = self.clock() + seconds
        while True:
            now = self.clock()
            if until is not None and until():
                return True
            if now >= end:
                return False
            if now >= self._next_hb:
                self._next_hb = now + 1.0
                self.out.send([pk.build_heartbeat_companion()])
            if self.setpoint is not None and now >= self._next_sp:
                self._next_sp = max(self._next_sp + 1.0 / SETPOINT_HZ, now - 0.5 / SETPOINT_HZ)
                self.out.send([self.setpoint(now)])
            for m in receive_all(self.conn, self.stats):
                self._record(m, self.clock())
            wait_readable(self.conn, min(0.01, max(end - self.clock(), 0.0)))

    def _record(self, m: pk.Message, t: float) -> None:
        if m.get_srcSystem() != self.target or m.get_srcComponent() != 1:
            return
        kind = m.get_type()
        if kind == "HEARTBEAT":
            if self.first_heartbeat_s is None:
                self.first_heartbeat_s = t
            hb = pk.parse_heartbeat(m)
            if hb.armed != self.armed or not self.armed_log:
                self.armed_log.append((t, hb.armed))
            self.armed = hb.armed
            self.mode = hb.mode
        elif kind == "LOCAL_POSITION_NED":
            lp = pk.parse_local_position_ned(m)
            self.positions.append((t, lp.position, lp.velocity))
        elif kind == "ATTITUDE":
            tilt = math.degrees(math.acos(min(1.0, math.cos(m.roll) * math.cos(m.pitch))))
            self.tilts.append((t, tilt))
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = m.landed_state
            self.landed_log.append((t, m.landed_state))
        elif kind == "COMMAND_ACK":
            self.acks.append((t, m.command, m.result))
        elif kind == "STATUSTEXT":
            self.texts.append(pk.parse_statustext(m).text)

    def command(self, msg: pk.Message, command: int, timeout_s: float = 3.0) -> int | None:
        """Send a command; its COMMAND_ACK's result, or None when none came in timeout_s (s)."""
        n = len(self.acks)
        self.out.send([msg])

        def acked() -> bool:
            return any(c == command for _, c, _r in self.acks[n:])

        if not self.pump(timeout_s, acked):
            return None
        return next(r for _, c, r in self.acks[n:] if c == command)

    def position(self) -> tuple[float, float, float]:
        return self.positions[-1][1]


def _positions_since(c: _Client, t0: float) -> list[tuple[float, tuple[float, float, float]]]:
    return [(t, p) for t, p, _ in c.positions if t >= t0]


def run_probe(
    name: str, url: str, target_system: int, *, clock: Callable[[], float] = time.monotonic
) -> ProbeResult:
    """Fly the sequence against the autopilot on url (pymavlink URL the probe listens on) with
    system id target_system; returns what was measured (and the errors, never raising on a
    step that did not happen)."""
    r = ProbeResult(name)
    c = _Client(url, target_system, clock)
    try:
        _fly(c, r)
    finally:
        r.texts = list(c.texts)
        c.close()
    return r


def _fly(c: _Client, r: ProbeResult) -> None:
    tgt = c.target
    arm = pk.build_arm(tgt, 1, True)
    if not c.pump(30.0, lambda: c.first_heartbeat_s is not None and bool(c.positions)):
        r.errors.append("no HEARTBEAT and LOCAL_POSITION_NED within 30 s")
        return
    # 1. arming refused until health settles; then the pre-flight disarm
    t_arm = math.nan
    for _ in range(120):
        result = c.command(arm, mav.MAV_CMD_COMPONENT_ARM_DISARM)
        r.arm_answers.append(_result_name(result))
        if result == mav.MAV_RESULT_ACCEPTED:
            t_arm = c.clock()
            break
        c.pump(0.5)
    if not math.isfinite(t_arm):
        r.errors.append(f"never armed: {r.arm_answers[-3:]}")
        return
    assert c.first_heartbeat_s is not None
    r.armable_after_s = t_arm - c.first_heartbeat_s
    if c.pump(20.0, lambda: c.armed_log[-1][1] is False and c.armed_log[-1][0] > t_arm):
        r.preflight_disarm_s = c.armed_log[-1][0] - t_arm
    else:
        r.errors.append("no pre-flight disarm within 20 s")
        c.command(pk.build_arm(tgt, 1, False), mav.MAV_CMD_COMPONENT_ARM_DISARM)
    c.pump(1.0)
    ground = c.position()
    r.ground_z = ground[2]
    # 2. take-off
    if c.command(arm, mav.MAV_CMD_COMPONENT_ARM_DISARM) != mav.MAV_RESULT_ACCEPTED:
        r.errors.append("second arm refused")
        return
    t0 = c.clock()
    # as MAVSDK sends it: no yaw, position or altitude (NaN: PX4 takes its own and
    # MIS_TAKEOFF_ALT; 0 would be a place, latitude 0 longitude 0)
    takeoff = pk.build_command_long(
        tgt, 1, mav.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0) + (math.nan,) * 4
    )
    r.takeoff_ack = _result_name(c.command(takeoff, mav.MAV_CMD_NAV_TAKEOFF))
    taking_off = pk.Px4Mode(pk.PX4_MAIN_MODE_AUTO, 2)
    c.pump(1.5)
    if not c.pump(TAKEOFF_TIMEOUT_S, lambda: c.mode != taking_off):
        r.errors.append(f"still in AUTO.TAKEOFF {TAKEOFF_TIMEOUT_S} s after NAV_TAKEOFF")
    c.pump(TAKEOFF_HOLD_S)
    r.takeoff_landed_states = _dedup([_landed_name(s) for t, s in c.landed_log if t >= t0])
    heights = [(t, ground[2] - p[2]) for t, p in _positions_since(c, t0)]
    r.takeoff_height = heights[-1][1] if heights else math.nan
    r.takeoff_t90_s = next((t - t0 for t, h in heights if h >= 0.9 * r.takeoff_height), math.nan)
    r.mode_after_takeoff = c.mode.name
    r.takeoff_profile = _every(heights, t0, 0.5)
    if r.takeoff_height < 1.0:
        r.errors.append(f"did not take off: height {r.takeoff_height:.2f} m")
        return
    # 3. offboard hover
    hover = c.position()

    def hold(p: tuple[float, float, float]) -> Callable[[float], pk.Message]:
        return lambda _t: pk.build_set_position_target_local_ned(0, tgt, 1, p)

    c.setpoint = hold(hover)
    c.pump(1.5)
    r.offboard_ack = _result_name(c.command(pk.build_set_mode(tgt, 1, pk.OFFBOARD), 176))
    t0 = c.clock()
    c.pump(HOVER_S)
    r.hover_wander_m = max(
        (math.hypot(p[0] - hover[0], p[1] - hover[1]) for _, p in _positions_since(c, t0)),
        default=math.nan,
    )
    # 4. a position-only step north
    start = c.position()
    target = (start[0] + STEP_M, start[1], hover[2])
    c.setpoint = hold(target)
    t0 = c.clock()
    c.pump(STEP_S)
    along = [(t, p[0] - start[0]) for t, p in _positions_since(c, t0)]
    r.step_t50_s = next((t - t0 for t, x in along if x >= 0.5 * STEP_M), math.nan)
    r.step_t90_s = next((t - t0 for t, x in along if x >= 0.9 * STEP_M), math.nan)
    r.step_overshoot_m = max((x - STEP_M for _, x in along), default=math.nan)
    # 5. ramps east: position only, then back with velocity feed-forward
    start = (target[0], c.position()[1], hover[2])
    t0 = c.clock()

    def ramp(t: float) -> pk.Message:
        e = start[1] + RAMP_MPS * (t - t0)
        return pk.build_set_position_target_local_ned(0, tgt, 1, (start[0], e, start[2]))

    c.setpoint = ramp
    c.pump(RAMP_S)
    lags = [
        start[1] + RAMP_MPS * (t - t0) - p[1] for t, p in _positions_since(c, t0 + RAMP_S - 3.0)
    ]
    r.ramp_lag_m = _median(lags)
    east = start[1] + RAMP_MPS * RAMP_S
    c.setpoint = hold((start[0], east, start[2]))
    c.pump(4.0)
    t1 = c.clock()

    def ramp_ff(t: float) -> pk.Message:
        e = east - RAMP_MPS * (t - t1)
        return pk.build_set_position_target_local_ned(
            0, tgt, 1, (start[0], e, start[2]), (0.0, -RAMP_MPS, 0.0)
        )

    c.setpoint = ramp_ff
    c.pump(RAMP_S)
    lags = [p[1] - (east - RAMP_MPS * (t - t1)) for t, p in _positions_since(c, t1 + RAMP_S - 3.0)]
    r.ramp_ff_lag_m = _median(lags)
    here = (start[0], east - RAMP_MPS * RAMP_S, start[2])
    c.setpoint = hold(here)
    c.pump(4.0)
    # 6. a large step north: the tilt and velocity limits
    t0 = c.clock()
    c.setpoint = hold((here[0] + BIG_STEP_M, here[1], here[2]))
    c.pump(BIG_STEP_S)
    r.big_step_max_tilt_deg = max((a for t, a in c.tilts if t >= t0), default=math.nan)
    r.big_step_max_speed_mps = max(
        (math.hypot(v[0], v[1]) for t, _, v in c.positions if t >= t0), default=math.nan
    )
    # 7. land
    t0 = c.clock()
    r.land_ack = _result_name(c.command(pk.build_command_long(tgt, 1, mav.MAV_CMD_NAV_LAND), 21))
    c.setpoint = None

    def landed_and_disarmed() -> bool:
        return (
            c.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
            and not c.armed
            and c.armed_log[-1][0] > t0
        )

    if not c.pump(LAND_TIMEOUT_S, landed_and_disarmed):
        r.errors.append(
            f"not landed and disarmed {LAND_TIMEOUT_S} s after NAV_LAND: landed state "
            f"{c.landed_state}, armed {c.armed}"
        )
    c.pump(1.0)
    r.land_landed_states = _dedup([_landed_name(s) for t, s in c.landed_log if t >= t0])
    on_ground = mav.MAV_LANDED_STATE_ON_GROUND
    t_ground = next((t for t, s in c.landed_log if t >= t0 and s == on_ground), math.nan)
    r.landed_after_s = t_ground - t0
    t_disarm = next((t for t, a in c.armed_log if t >= t0 and not a), math.nan)
    # COM_DISARM_LAND counts from the land detector's latest "landed": PX4's detector may
    # leave ON_GROUND again after the first report (its height estimate drifts after
    # touch-down), which restarts the count, so the disarm is timed from the start of the
    # ON_GROUND run it ended
    entries = _run_starts([(t, s == on_ground) for t, s in c.landed_log if t >= t0])
    r.land_ground_entries = len(entries)
    t_last_ground = max((t for t in entries if t <= t_disarm), default=t_ground)
    r.disarm_after_landed_s = t_disarm - t_last_ground
    # the height where the land detector said ON_GROUND (the run the disarm ended): after
    # the disarm PX4's height estimate drifts upward on the ground (1.1 m seen in 3 s)
    since = _positions_since(c, t0)
    at = min(since, key=lambda tp: abs(tp[0] - t_last_ground)) if since else None
    r.landed_height = ground[2] - (at[1] if at is not None else c.position())[2]
    r.land_profile = _every([(t, ground[2] - p[2]) for t, p in _positions_since(c, t0)], t0, 0.5)


def _run_starts(flags: list[tuple[float, bool]]) -> list[float]:
    """The times (s) at which flag turns true: each run of true samples' first time."""
    starts: list[float] = []
    before = False
    for t, flag in flags:
        if flag and not before:
            starts.append(t)
        before = flag
    return starts


def _every(
    samples: list[tuple[float, float]], t0: float, period_s: float
) -> list[tuple[float, float]]:
    """The first sample of each period_s (s) after t0 (s), times relative to t0, rounded."""
    out: list[tuple[float, float]] = []
    next_t = t0
    for t, v in samples:
        if t >= next_t:
            out.append((round(t - t0, 2), round(v, 3)))
            next_t += period_s * (1 + int((t - next_t) / period_s))
    return out


def _median(values: list[float]) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])
