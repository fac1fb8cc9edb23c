"""`fleet vehicle` refuses unsafe setpoints as PX4 does (issue 15, item 5): the geofence, the
absurd-setpoint checks and the speed limits, pure, on a fake clock and over real UDP."""

from __future__ import annotations

import math
import time

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.link import LinkStats, Outbox, open_link, receive_all
from firmware_sim.mavlink.vehicle import (
    ABSURD_POSITION_M,
    PARAMETERS,
    Geofence,
    SimulatedPX4,
    SpeedLimits,
    VehicleConfig,
    check_setpoint,
    clamp_velocity,
)
from tests.firmware_sim.mavlink.helpers import VehicleThread
from tests.firmware_sim.mavlink.test_mavlink_vehicle import TICK_S, Bench, flying, hold_at
from tests.helpers import free_udp_port

mav = pk.mav
BOX = Geofence(polygon=((-20.0, -20.0), (20.0, -20.0), (20.0, 20.0), (-20.0, 20.0)), max_z_m=10.0)
"""A 40 m box around home, 10 m high (ENU)."""
LIMITS = SpeedLimits(12.0, 3.0, 1.5)
NAN = math.nan


def sp(pos=None, vel=None, acc=None) -> pk.Message:
    """A SET_POSITION_TARGET_LOCAL_NED to system 1 (NED; None parts ignored)."""
    return pk.build_set_position_target_local_ned(0, 1, 1, pos, vel, acc)


def raw_sp(pos, vel, acc) -> pk.Message:
    """A position + velocity + acceleration setpoint (type_mask 3072) as sent, unchecked: the
    builder refuses non-finite values, a faulty client does not."""
    return mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, pk.TYPE_MASK_PVA, *pos, *vel, *acc, 0.0, 0.0
    )


def target(pos=None, vel=None, acc=None) -> pk.PositionTarget:
    (wire,) = pk.decode(pk.encode(sp(pos, vel, acc), pk.LinkHeader(245, 191, 0)))
    return pk.parse_set_position_target_local_ned(wire)


# -- the pure checks -----------------------------------------------------------------------------


def test_geofence_box_polygon_altitude_and_px4_distances() -> None:
    assert not Geofence().active and Geofence().violation((1e4, 1e4, 1e4)) is None
    assert BOX.active
    assert BOX.violation((0.0, 0.0, 5.0)) is None
    assert BOX.violation((20.0, -20.0, 10.0)) is None  # the boundary is inside
    assert "polygon" in (BOX.violation((20.1, 0.0, 5.0)) or "")
    assert "ceiling" in (BOX.violation((0.0, 0.0, 10.1)) or "")
    # a concave L: its notch is outside although inside the bounding box
    ell = Geofence(polygon=((0, 0), (10, 0), (10, 4), (4, 4), (4, 10), (0, 10)))
    assert ell.violation((2.0, 8.0, 0.0)) is None and ell.violation((8.0, 2.0, 0.0)) is None
    assert ell.violation((8.0, 8.0, 0.0)) is not None
    # the floor is checked on setpoints, not on the vehicle (floor=False)
    floored = Geofence(min_z_m=1.0)
    assert "floor" in (floored.violation((0.0, 0.0, 0.5)) or "")
    assert floored.violation((0.0, 0.0, 0.5), floor=False) is None
    # PX4's GF_MAX_HOR_DIST (from home) and GF_MAX_VER_DIST (above home, here the ground z)
    px4 = Geofence(max_hor_dist_m=50.0, max_ver_dist_m=30.0)
    assert px4.violation((30.0, 39.0, 0.0)) is None
    assert "GF_MAX_HOR_DIST" in (px4.violation((30.0, 41.0, 0.0)) or "")
    assert px4.violation((0.0, 0.0, 30.4), home_z_m=0.5) is None
    assert "GF_MAX_VER_DIST" in (px4.violation((0.0, 0.0, 30.6), home_z_m=0.5) or "")
    for bad, field in (
        ({"polygon": ((0, 0), (1, 1))}, "3 vertices"),
        ({"polygon": ((0, 0), (1, 1), (2, 2))}, "area"),
        ({"min_z_m": 5.0, "max_z_m": 2.0}, "below ceiling"),
        ({"max_hor_dist_m": -1.0}, "max_hor_dist_m"),
    ):
        with pytest.raises(ValueError, match=field):
            Geofence(**bad)  # type: ignore[arg-type]


def test_check_setpoint_refuses_outside_non_finite_and_absurd() -> None:
    a_max = 20.0 / 1.0  # PX4 SITL's SIH: 20 N on 1 kg

    def check(t: pk.PositionTarget, fence: Geofence = BOX) -> str | None:
        why = check_setpoint(t, fence, LIMITS, a_max, 0.0)
        return None if why is None else why[0]

    assert check(target((5.0, -5.0, -5.0), (3.0, 0.0, 0.0), (1.0, 0.0, 0.0))) is None
    assert check(target((25.0, 0.0, -5.0))) == "outside geofence"  # 25 m north
    assert check(target((0.0, 0.0, -11.0))) == "outside geofence"  # above the ceiling
    # (1e9, -1e9, -1e9): absurd, fence or no fence
    assert check(target((1e9, -1e9, -1e9))) == "absurd position"
    assert check(target((1e9, -1e9, -1e9)), Geofence()) == "absurd position"
    assert check(target((ABSURD_POSITION_M * 0.9, 0.0, 0.0)), Geofence()) is None
    # velocity: up to twice the limit is clamped in flight, beyond it refused
    assert check(target(None, (16.0, 16.0, 0.0))) is None  # 22.6 m/s < 24
    assert check(target(None, (18.0, 18.0, 0.0))) == "absurd velocity"  # 25.5 m/s
    assert check(target(None, (0.0, 0.0, -5.9))) is None  # climb 5.9 < 6
    assert check(target(None, (0.0, 0.0, -6.1))) == "absurd velocity"
    assert check(target(None, (0.0, 0.0, 3.1))) == "absurd velocity"  # descent > 3
    # acceleration: beyond twice what the thrust gives
    assert check(target(None, None, (39.0, 0.0, 0.0))) is None
    assert check(target(None, None, (41.0, 0.0, 0.0))) == "absurd acceleration"
    full = check_setpoint(target(None, (50.0, 0.0, 0.0)), BOX, LIMITS, a_max)
    assert full is not None and "50 m/s > 2 x the limit 12" in full[1]
    # non-finite values are caught by the parser; the groups it would fly are named
    nan_ff = raw_sp((0.0, 0.0, -5.0), (NAN, 0.0, 0.0), (0.0, 0.0, math.inf))
    assert pk.nonfinite_setpoint_groups(nan_ff) == ("velocity", "acceleration")
    with pytest.raises(pk.PacketError, match="vx"):
        pk.parse_set_position_target_local_ned(nan_ff)
    ignored = sp((0.0, 0.0, -5.0))  # velocity and acceleration ignored by the mask
    ignored.vx = NAN
    assert pk.nonfinite_setpoint_groups(ignored) == ()


def test_clamp_velocity_keeps_the_position_term_first() -> None:
    v, xy, z = clamp_velocity((3.0, 0.0, 1.0), (4.0, 0.0, 0.0), LIMITS)
    assert v == (7.0, 0.0, 1.0) and not xy and not z
    v, xy, z = clamp_velocity((10.0, 0.0, 0.0), (0.0, 10.0, 0.0), LIMITS)
    assert xy and math.hypot(v[0], v[1]) == pytest.approx(12.0) and v[0] == 10.0
    v, xy, _ = clamp_velocity((30.0, 40.0, 0.0), (5.0, 0.0, 0.0), LIMITS)
    assert xy and v[:2] == pytest.approx((7.2, 9.6))  # the position term's direction
    v, _, z = clamp_velocity((0.0, 0.0, 10.0), (0.0, 0.0, 0.0), LIMITS)
    assert z and v[2] == 3.0
    v, _, z = clamp_velocity((0.0, 0.0, -10.0), (0.0, 0.0, 0.0), LIMITS)
    assert z and v[2] == -1.5


# -- the vehicle on a fake clock -----------------------------------------------------------------


def texts(b: Bench, since: float) -> list[str]:
    return [m.text for m in b.of_type("STATUSTEXT", since=since)]


def refused_param(b: Bench) -> float:
    (pv,) = b.send(pk.build_param_request_read(1, 1, "SIM_SP_REFUSED"))
    return pk.parse_param_value(pv).value


def test_refusal_episode_counts_holds_and_warns_once() -> None:
    b = Bench(geofence=BOX)
    flying(b, (0.0, 0.0, -5.0))
    t0 = b.now
    b.run(1.0, lambda t: sp((25.0, 0.0, -5.0)))  # 25 setpoints outside the box
    c = b.px4.counters
    assert c.setpoints_refused == 25 and refused_param(b) == 25 and c.refusal_episodes == 1
    assert "outside the fence polygon" in c.last_refusal_reason
    assert b.px4.mode == pk.HOLD
    warnings = [m for m in b.of_type("STATUSTEXT", since=t0) if m.severity == 4]
    assert [m.text for m in warnings] == ["Setpoint refused: outside geofence, holding"]
    b.run(3.0)
    assert b.of_type("SYS_STATUS")[-1].errors_count1 == 25  # SYS_STATUS reports the count
    assert b.px4.state.position == pytest.approx((0.0, 0.0, 5.0), abs=0.02)  # held, at rest
    assert math.hypot(*b.px4.state.velocity) < 0.01
    # good setpoints end the episode; back in OFFBOARD, a new refusal is a new episode
    b.run(1.0, hold_at((2.0, 0.0, -5.0)))
    assert b.ack(pk.build_set_mode(1, 1, pk.OFFBOARD)) == mav.MAV_RESULT_ACCEPTED
    b.run(3.0, hold_at((2.0, 0.0, -5.0)))
    assert b.px4.state.position == pytest.approx((0.0, 2.0, 5.0), abs=0.02)
    t1 = b.now
    b.send(sp(None, (0.0, 0.0, -30.0)))  # climb at 30 m/s: absurd
    assert b.px4.mode == pk.HOLD and c.refusal_episodes == 2
    assert texts(b, t1) == ["Setpoint refused: absurd velocity, holding"]


def test_gf_action_warn_refuses_but_flies_on_and_params_are_served() -> None:
    b = Bench(geofence=BOX, gf_action=1, speed_limits=LIMITS)
    by = {pk.parse_param_value(m).name: pk.parse_param_value(m).value
          for m in b.send(pk.build_param_request_list(1, 1))}  # fmt: skip
    assert set(by) == {p.name for p in PARAMETERS}
    assert (by["MPC_XY_VEL_MAX"], by["MPC_Z_VEL_MAX_UP"], by["MPC_Z_VEL_MAX_DN"]) == (12, 3, 1.5)
    assert (by["GF_ACTION"], by["SIM_GF_POLY_N"], by["SIM_GF_Z_MAX"]) == (1, 4, 10.0)
    assert by["SIM_GF_Z_MIN"] == -ABSURD_POSITION_M  # no floor
    flying(b, (0.0, 0.0, -5.0))
    b.send(sp((0.0, 30.0, -5.0)))
    assert b.px4.mode == pk.OFFBOARD and b.px4.counters.setpoints_refused == 1
    b.run(0.5, hold_at((0.0, 0.0, -5.0)))
    assert b.px4.mode == pk.OFFBOARD  # warned, never held: the good stream flies on
    # GF_MAX_HOR_DIST set over the link tightens the fence at once
    (v,) = b.send(pk.build_param_set(1, 1, "GF_MAX_HOR_DIST", 5.0, pk.PARAM_REAL32))
    assert pk.parse_param_value(v).value == 5.0
    b.send(sp((0.0, 6.0, -5.0)))
    assert b.px4.counters.setpoints_refused == 2


def test_non_finite_feed_forward_is_dropped_and_refused() -> None:
    b = Bench()  # no fence: non-finite and absurd setpoints are refused all the same
    flying(b, (0.0, 0.0, -5.0))
    t0 = b.now
    b.send(raw_sp((0.0, 0.0, -5.0), (0.0, 0.0, 0.0), (NAN, 0.0, 0.0)))
    c = b.px4.counters
    assert (c.setpoints_dropped, c.setpoints_refused, b.px4.mode) == (1, 1, pk.HOLD)
    b.run(1.5)
    assert "Setpoint refused: non-finite acceleration, holding" in texts(b, t0)
    assert b.px4.state.position == pytest.approx((0.0, 0.0, 5.0), abs=0.02)


def _flown(config: VehicleConfig, seconds: float, traj) -> list[tuple[float, ...]]:
    b = Bench(**{f: getattr(config, f) for f in config.__dataclass_fields__})
    flying(b, (0.0, 0.0, -5.0))
    t0 = b.now
    path = []
    for _ in range(round(seconds / TICK_S)):
        b.run(TICK_S, lambda t: traj(t - t0))
        path.append(b.px4.state.position)
    assert b.px4.counters.setpoints_refused == 0 and b.px4.mode == pk.OFFBOARD
    return path


def test_flight_inside_the_fence_and_under_the_limits_is_unchanged() -> None:
    """A 9 m circle at 5.4 m/s (the case study's speed), feed-forward: the fence and the default
    limits (12 m/s for the simple law) change nothing, to the last bit."""
    w, r = 0.6, 9.0

    def circle(s: float) -> pk.Message:
        return sp(
            (r * math.cos(w * s) - r, r * math.sin(w * s), -5.0),
            (-r * w * math.sin(w * s), r * w * math.cos(w * s), 0.0),
            (-r * w * w * math.cos(w * s), -r * w * w * math.sin(w * s), 0.0),
        )

    free = _flown(VehicleConfig(speed_limits=SpeedLimits(100.0, 100.0, 100.0)), 8.0, circle)
    fenced = _flown(VehicleConfig(geofence=BOX), 8.0, circle)
    assert fenced == free
    assert max(math.hypot(p[0], p[1] + r) for p in fenced) > 8.9  # it did fly the circle


SIH = {"controller": "px4", "mass_kg": 1.0, "min_thrust_N": 2.4, "max_thrust_N": 20.0,
       "drag_N_per_mps": 1.0}  # fmt: skip
"""PX4 SITL's SIH quadrotor (--like-px4's airframe and controller)."""


@pytest.mark.parametrize(
    ("vehicle", "limits", "expected", "tol"),
    [
        ({"controller": "simple"}, None, (12.0, 12.0, 12.0), 0.005),
        ({"controller": "simple"}, LIMITS, (12.0, 3.0, 1.5), 0.005),
        (SIH, SpeedLimits(8.0, 3.0, 1.5), (8.0, 3.0, 1.5), 0.005),
        ({"controller": "px4"}, None, (12.0, 3.0, 1.5), 0.15),
    ],
)
def test_speed_limit_holds_on_a_far_step(
    vehicle: dict, limits: SpeedLimits | None, expected: tuple[float, ...], tol: float
) -> None:
    """A 150 m step north and 8 m up, then 8 m down (inside a 200 m fence): the velocity never
    exceeds the limits by more than tol (a fraction of the limit).  The PD law flies the clamped
    velocity (measured: 12.000 m/s); PX4's cascade on SIH's airframe stays under (7.87, 2.84,
    1.48 m/s at 8 / 3 / 1.5); drag-free, the cascade overshoots its velocity setpoint by up to
    14 % (13.7 m/s at 12: the integral winds up while it accelerates)."""
    cfg = VehicleConfig(speed_limits=limits, geofence=Geofence(max_hor_dist_m=200.0), **vehicle)
    b = Bench(**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__})
    lim = b.px4.speed_limits
    assert (lim.xy_mps, lim.up_mps, lim.down_mps) == expected
    flying(b, (0.0, 0.0, -2.0))
    worst_xy = worst_up = worst_dn = 0.0
    for goal, seconds in (((150.0, 0.0, -10.0), 30.0), ((150.0, 0.0, -2.0), 12.0)):
        for _ in range(round(seconds / TICK_S)):
            b.run(TICK_S, hold_at(goal))
            v = b.px4.state.velocity
            worst_xy = max(worst_xy, math.hypot(v[0], v[1]))
            worst_up, worst_dn = max(worst_up, v[2]), max(worst_dn, -v[2])
    assert b.px4.counters.setpoints_refused == 0
    assert b.px4.state.position[1] > 145.0  # it got there
    assert lim.xy_mps * 0.95 < worst_xy <= lim.xy_mps * (1.0 + tol)  # the limit was reached
    if vehicle["controller"] == "px4":  # the PD law's 8 m climb commands less than 12 m/s
        assert lim.up_mps * 0.9 < worst_up <= lim.up_mps * (1.0 + tol)
        assert lim.down_mps * 0.9 < worst_dn <= lim.down_mps * (1.0 + tol)
    else:
        assert worst_up <= lim.up_mps * (1.0 + tol) and worst_dn <= lim.down_mps * (1.0 + tol)


def test_speed_limit_parameter_set_over_the_link_applies() -> None:
    b = Bench()
    flying(b, (0.0, 0.0, -2.0))
    (v,) = b.send(pk.build_param_set(1, 1, "MPC_XY_VEL_MAX", 4.0, pk.PARAM_REAL32))
    assert pk.parse_param_value(v).value == 4.0
    worst = 0.0
    for _ in range(round(8.0 / TICK_S)):
        b.run(TICK_S, hold_at((40.0, 0.0, -2.0)))
        worst = max(worst, math.hypot(*b.px4.state.velocity[:2]))
    assert 3.9 < worst <= 4.05


def test_fence_breach_by_the_vehicle_holds() -> None:
    """A setpoint just inside the fence's edge with a 12 m/s feed-forward that carries the
    vehicle past it: its own position leaves the fence, and it holds there (GF_ACTION 2)."""
    b = Bench(controller="px4", geofence=Geofence(max_hor_dist_m=6.0))
    flying(b, (0.0, 0.0, -3.0))
    b.run(2.0, hold_at((0.0, 0.0, -3.0)))
    t0 = b.now
    b.run(8.0, lambda t: sp((5.9, 0.0, -3.0), (12.0, 0.0, 0.0)))  # arrives at 12 m/s
    c = b.px4.counters
    assert c.setpoints_refused == 0 and c.fence_breaches == 1
    assert b.px4.mode == pk.HOLD and "Geofence breached, holding" in texts(b, t0)


def test_fence_and_start_checked() -> None:
    with pytest.raises(ValueError, match="start_enu: outside the geofence"):
        VehicleConfig(geofence=BOX, start_enu=(30.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="gf_action"):
        VehicleConfig(gf_action=3)
    with pytest.raises(ValueError, match="xy_mps"):
        SpeedLimits(0.0, 1.0, 1.0)
    assert SimulatedPX4(VehicleConfig(controller="px4", speed_limits=SpeedLimits(5, 2, 1)), 0.0
                        ).model.gains.xy_vel_max == 5  # type: ignore[attr-defined]  # fmt: skip


def test_cli_flags_build_the_fence_and_limits() -> None:
    from tests.firmware_sim.mavlink.test_mavlink_vehicle import _cli_config

    plain = _cli_config()
    assert not plain.geofence.active and plain.speed_limits is None and plain.gf_action == 2
    like = _cli_config("--like-px4", "--controller", "simple", "--drag", "0")
    assert like.speed_limits == SpeedLimits(12.0, 3.0, 1.5)
    box = _cli_config("--geofence-box=-20,-20,20,20", "--geofence-ceiling-m", "10")
    assert box.geofence == BOX
    poly = _cli_config("--geofence-polygon=-1,-1;10,-1;-1,10", "--gf-max-ver-dist", "30",
                       "--gf-action", "1", "--max-climb", "2")  # fmt: skip
    assert poly.geofence.polygon == ((-1, -1), (10, -1), (-1, 10))
    assert poly.geofence.max_ver_dist_m == 30 and poly.gf_action == 1
    assert poly.speed_limits == SpeedLimits(12.0, 2.0, 12.0)
    for argv, field in (
        (("--geofence-box", "1,1,10,10"), "--start"),
        (("--geofence-polygon", "0,0;1,1"), "3 vertices"),
        (("--geofence-box=0,0,1,1", "--geofence-polygon", "0,0;1,0;0,1"), "not both"),
        (("--max-speed-xy", "0"), "--max-speed-xy"),
    ):
        with pytest.raises(ValueError, match=field):
            _cli_config(*argv)


# -- a real vehicle over real UDP ----------------------------------------------------------------


class Client:
    """A ground station on udpin:127.0.0.1:port: streams one setpoint at 20 Hz, records all."""

    def __init__(self, port: int) -> None:
        self.conn = open_link(f"udpin:127.0.0.1:{port}", 245, 191)
        self.out = Outbox(245, 191, self.conn.write)
        self.stats = LinkStats()
        self.received: list[tuple[float, pk.Message]] = []

    def run(self, seconds: float, setpoint: pk.Message | None, stop=None) -> None:
        """Stream setpoint (if any) for up to seconds (wall clock), or until stop() holds."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for m in receive_all(self.conn, self.stats):
                self.received.append((time.monotonic(), m))
            if self.received and setpoint is not None:  # udpin: we can send once it has
                self.out.send([setpoint])
            if stop is not None and stop():
                return
            time.sleep(0.05)

    def command(self, msg: pk.Message, seconds: float = 3.0) -> int | None:
        """Send msg every 0.5 s until its COMMAND_ACK arrives; the result (None: none)."""
        since = time.monotonic()
        for _ in range(round(seconds / 0.5)):
            self.out.send([msg])
            self.run(0.5, None, lambda: self.ack_since(since) is not None)
            if self.ack_since(since) is not None:
                return self.ack_since(since)
        return None

    def ack_since(self, t0: float) -> int | None:
        acks = [m.result for t, m in self.received if t >= t0 and m.get_type() == "COMMAND_ACK"]
        return acks[-1] if acks else None

    def texts(self, since: float) -> list[str]:
        return [m.text for t, m in self.received if t >= since and m.get_type() == "STATUSTEXT"]

    def of_type(self, kind: str, since: float) -> list[pk.Message]:
        return [m for t, m in self.received if t >= since and m.get_type() == kind]

    def mode(self) -> pk.Px4Mode:
        beats = [m for _, m in self.received if m.get_type() == "HEARTBEAT"]
        return pk.parse_heartbeat(beats[-1]).mode


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_real_vehicle_refuses_unsafe_setpoints_holds_inside_the_fence() -> None:
    port = free_udp_port()
    hover = sp((0.0, 0.0, -4.0))
    cases = [
        (sp((0.0, 25.0, -4.0)), "outside geofence"),  # 25 m east
        (sp((1e9, -1e9, -1e9)), "absurd position"),
        (raw_sp((0.0, 0.0, -4.0), (0.0, 0.0, 0.0), (0.0, NAN, 0.0)), "non-finite acceleration"),
        (sp(None, (40.0, 0.0, 0.0)), "absurd velocity"),
    ]
    with VehicleThread(port, VehicleConfig(geofence=BOX), max_s=60.0) as veh:
        client = Client(port)
        try:
            client.run(1.5, hover)
            assert client.command(pk.build_set_mode(1, 1, pk.OFFBOARD)) == 0
            assert client.command(pk.build_arm(1, 1, True)) == 0
            client.run(4.0, hover)
            px4 = veh.px4
            assert px4 is not None
            for n, (bad, short) in enumerate(cases, start=1):
                if n > 1:  # back to OFFBOARD over the good stream
                    client.run(1.0, hover)
                    assert client.command(pk.build_set_mode(1, 1, pk.OFFBOARD)) == 0
                    client.run(1.0, hover)
                t0 = time.monotonic()
                client.run(1.0, bad)  # about 20 of them
                client.run(2.0, None, lambda t0=t0: client.mode() == pk.HOLD and client.texts(t0))
                assert f"Setpoint refused: {short}, holding" in client.texts(t0), short
                assert client.mode() == pk.HOLD, short
                assert px4.counters.refusal_episodes == n, short
                assert BOX.violation(px4.state.position) is None, short
                assert math.dist(px4.state.position, (0.0, 0.0, 4.0)) < 0.3, short
            refused = px4.counters.setpoints_refused
            assert refused >= 4 * 10  # each case sent for a second at 20 Hz
            t1 = time.monotonic()
            client.out.send([pk.build_param_request_read(1, 1, "SIM_SP_REFUSED")])
            client.run(2.0, None, lambda: client.of_type("PARAM_VALUE", t1))
            (pv,) = client.of_type("PARAM_VALUE", t1)
            assert pk.parse_param_value(pv).value == refused
        finally:
            client.conn.close()
