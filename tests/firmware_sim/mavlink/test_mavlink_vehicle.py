"""The simulated PX4's state machine, driven through the wire format on a fake clock."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.vehicle import (
    AUTO_LAND,
    AUTO_TAKEOFF,
    PARAMETERS,
    SimulatedPX4,
    VehicleConfig,
)

mav = pk.mav
GCS = pk.LinkHeader(245, 191, 0)
TICK_S = 0.02


class Bench:
    """A vehicle, a fake clock, and everything it said, in order."""

    def __init__(self, **config: object) -> None:
        self.now = 100.0  # any clock origin
        self.px4 = SimulatedPX4(VehicleConfig(**config), self.now)
        self.out: list[tuple[float, pk.Message]] = []

    def send(self, msg: pk.Message) -> list[pk.Message]:
        (wire,) = pk.decode(pk.encode(msg, GCS))
        replies = [
            pk.decode(pk.encode(m, pk.LinkHeader(1, 1, 0)))[0]
            for m in self.px4.handle(wire, self.now)
        ]
        self.out += [(self.now, m) for m in replies]
        return replies

    def run(
        self,
        seconds: float,
        setpoint: Callable[[float], pk.Message] | None = None,
        rate_hz: float = 25.0,
    ) -> None:
        end = self.now + seconds
        next_sp = self.now
        while self.now < end - 1e-9:
            if setpoint is not None and self.now >= next_sp - 1e-9:
                self.send(setpoint(self.now))
                next_sp += 1.0 / rate_hz
            self.out += [(self.now, m) for m in self.px4.tick(self.now)]
            self.now = round(self.now + TICK_S, 9)

    def of_type(self, kind: str, since: float = -math.inf) -> list[pk.Message]:
        return [m for t, m in self.out if m.get_type() == kind and t >= since]

    def ack(self, msg: pk.Message) -> int:
        acks = [m for m in self.send(msg) if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1
        return acks[0].result


def hold_at(ned: tuple[float, float, float]) -> Callable[[float], pk.Message]:
    return lambda t: pk.build_set_position_target_local_ned(0, 1, 1, ned, (0, 0, 0), (0, 0, 0))


def flying(b: Bench, ned=(0.0, 0.0, -5.0)) -> None:
    """Stream, switch to OFFBOARD, arm, and climb to ned (m)."""
    b.run(1.0, hold_at(ned))
    assert b.ack(pk.build_set_mode(1, 1, pk.OFFBOARD)) == mav.MAV_RESULT_ACCEPTED
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_ACCEPTED
    b.run(6.0, hold_at(ned))


def enu_distance(b: Bench, ned) -> float:
    n, e, d = ned
    return math.dist(b.px4.state.position, (e, n, -d))


def test_heartbeat_one_hertz_px4_quadrotor() -> None:
    b = Bench()
    b.run(5.0)
    hbs = b.of_type("HEARTBEAT")
    assert len(hbs) == 5
    hb = pk.parse_heartbeat(hbs[0])
    assert (hbs[0].type, hbs[0].autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
    assert hb.base_mode == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.armed
    assert hb.mode == pk.HOLD


def test_telemetry_set_streams_at_its_rates() -> None:
    b = Bench()
    b.run(2.0)
    counts = {
        k: len(b.of_type(k))
        for k in (
            "LOCAL_POSITION_NED",
            "ATTITUDE",
            "ATTITUDE_TARGET",
            "GLOBAL_POSITION_INT",
            "SYS_STATUS",
            "EXTENDED_SYS_STATE",
            "GPS_RAW_INT",
            "HOME_POSITION",
        )
    }
    assert counts == {
        "LOCAL_POSITION_NED": 60,
        "ATTITUDE": 40,
        "ATTITUDE_TARGET": 20,
        "GLOBAL_POSITION_INT": 20,
        "SYS_STATUS": 2,
        "EXTENDED_SYS_STATE": 2,
        "GPS_RAW_INT": 2,
        "HOME_POSITION": 1,
    }
    s = b.of_type("SYS_STATUS")[0]
    for field in ("present", "enabled", "health"):
        assert getattr(s, f"onboard_control_sensors_{field}") & mav.MAV_SYS_STATUS_PREARM_CHECK


@pytest.mark.parametrize("command", [400, 176, 512, 511, 520, 22, 31000])
def test_every_command_long_is_acked(command: int) -> None:
    b = Bench()
    acks = [
        m for m in b.send(pk.build_command_long(1, 1, command)) if m.get_type() == "COMMAND_ACK"
    ]
    assert len(acks) == 1 and acks[0].command == command
    assert (acks[0].target_system, acks[0].target_component) == (245, 191)


def test_command_for_another_system_is_ignored() -> None:
    assert Bench().send(pk.build_arm(7, 1, True)) == []


def test_offboard_refused_without_a_stream_then_accepted() -> None:
    b = Bench()
    assert b.ack(pk.build_set_mode(1, 1, pk.OFFBOARD)) == mav.MAV_RESULT_DENIED
    b.run(3.0, hold_at((0, 0, -2)), rate_hz=1.5)  # too slow: gaps > 0.5 s
    assert b.ack(pk.build_set_mode(1, 1, pk.OFFBOARD)) == mav.MAV_RESULT_DENIED
    b.run(1.0)  # a pause ends that stream
    b.run(0.3, hold_at((0, 0, -2)), rate_hz=10.0)  # fast, but not for long enough
    assert b.ack(pk.build_set_mode(1, 1, pk.OFFBOARD)) == mav.MAV_RESULT_DENIED
    b.run(0.4, hold_at((0, 0, -2)), rate_hz=10.0)
    assert b.ack(pk.build_set_mode(1, 1, pk.OFFBOARD)) == mav.MAV_RESULT_ACCEPTED
    assert b.px4.mode == pk.OFFBOARD
    assert any("Offboard denied" in m.text for m in b.of_type("STATUSTEXT"))


def test_arm_offboard_and_fly_to_setpoint() -> None:
    b = Bench()
    flying(b, (3.0, -2.0, -5.0))
    assert enu_distance(b, (3.0, -2.0, -5.0)) < 0.02
    hb = pk.parse_heartbeat(b.of_type("HEARTBEAT")[-1])
    assert hb.armed and hb.mode == pk.OFFBOARD
    assert b.of_type("EXTENDED_SYS_STATE")[-1].landed_state == mav.MAV_LANDED_STATE_IN_AIR
    lp = pk.parse_local_position_ned(b.of_type("LOCAL_POSITION_NED")[-1])
    assert lp.position == pytest.approx((3.0, -2.0, -5.0), abs=0.02)
    g = b.of_type("GLOBAL_POSITION_INT")[-1]
    assert g.relative_alt == pytest.approx(5000, abs=20)
    assert 0.3 < pk.parse_attitude_target(b.of_type("ATTITUDE_TARGET")[-1]).thrust < 0.7


def test_setpoint_loss_switches_to_hold_and_holds() -> None:
    b = Bench()
    flying(b, (1.0, 1.0, -4.0))
    t_stop = b.now
    b.run(0.9)
    assert b.px4.mode == pk.OFFBOARD  # within COM_OF_LOSS_T = 1.0 s
    b.run(0.3)
    assert b.px4.mode == pk.HOLD and b.px4.armed
    assert b.px4.counters.offboard_losses == 1
    texts = [m.text for m in b.of_type("STATUSTEXT", since=t_stop)]
    assert any("offboard signal lost" in t for t in texts)
    b.run(5.0)
    assert enu_distance(b, (1.0, 1.0, -4.0)) < 0.05
    assert pk.parse_heartbeat(b.of_type("HEARTBEAT")[-1]).mode == pk.HOLD


def test_loss_timeout_is_the_parameter() -> None:
    b = Bench()
    b.send(pk.build_param_set(1, 1, "COM_OF_LOSS_T", 3.0, pk.PARAM_REAL32))
    flying(b)
    b.run(2.5)
    assert b.px4.mode == pk.OFFBOARD
    b.run(1.0)
    assert b.px4.mode == pk.HOLD


def test_malformed_setpoints_dropped_counted_never_flown() -> None:
    b = Bench()
    flying(b, (0.0, 0.0, -3.0))
    bad = [
        mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 3072, math.nan, 50.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 8, 3072, 50.0, 50.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
        mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 3072 | 0b011, 50.0, 50.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0
        ),
    ]
    t0 = b.now
    for k in range(30):
        b.send(bad[k % 3])
        b.run(0.04, hold_at((0.0, 0.0, -3.0)), rate_hz=25.0)
    assert b.px4.counters.setpoints_dropped == 30
    assert enu_distance(b, (0.0, 0.0, -3.0)) < 0.02  # the good stream flew, the bad did not
    (pv,) = b.send(pk.build_param_request_read(1, 1, "SIM_SP_DROPPED"))
    assert pk.parse_param_value(pv).value == 30
    texts = [m.text for m in b.of_type("STATUSTEXT", since=t0)]
    assert any(t.startswith("Setpoint dropped") for t in texts)
    assert len([t for t in texts if t.startswith("Setpoint dropped")]) <= 2  # rate-limited


def test_feed_forward_trajectory_tracked_through_ned() -> None:
    b = Bench()
    w = 0.6

    def traj(t: float) -> pk.Message:  # a 3 m circle at 4 m altitude, NED
        s = t - t0
        pos = (3 * math.cos(w * s) - 3, 3 * math.sin(w * s), -4.0)
        vel = (-3 * w * math.sin(w * s), 3 * w * math.cos(w * s), 0.0)
        acc = (-3 * w * w * math.cos(w * s), -3 * w * w * math.sin(w * s), 0.0)
        return pk.build_set_position_target_local_ned(0, 1, 1, pos, vel, acc)

    flying(b, (0.0, 0.0, -4.0))
    t0 = b.now
    b.run(6.0, traj)  # the circle starts with a velocity step: let that transient die out
    worst = 0.0
    for _ in range(400):  # then 8 s of steady tracking
        b.run(TICK_S, traj, rate_hz=25.0)
        s = b.now - TICK_S - t0  # the vehicle's state is as of its last tick
        worst = max(worst, enu_distance(b, (3 * math.cos(w * s) - 3, 3 * math.sin(w * s), -4.0)))
    assert worst < 0.005


def test_velocity_only_setpoint() -> None:
    b = Bench()
    flying(b, (0.0, 0.0, -3.0))
    x0 = b.px4.state.position
    vel = lambda t: pk.build_set_position_target_local_ned(0, 1, 1, None, (1.0, 0.0, 0.0))  # noqa: E731
    b.run(4.0, vel)
    v = b.px4.state.velocity
    assert v == pytest.approx((0.0, 1.0, 0.0), abs=0.02)  # north in ENU is +y
    assert b.px4.state.position[1] - x0[1] == pytest.approx(4.0, abs=0.3)


def test_arming_refusal_parameter() -> None:
    b = Bench(refuse_arming=2)
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_DENIED
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_DENIED
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_ACCEPTED
    b.run(1.0)
    assert pk.parse_heartbeat(b.of_type("HEARTBEAT")[-1]).armed


def test_disarm_in_air_needs_force_then_falls() -> None:
    b = Bench()
    flying(b, (0.0, 0.0, -3.0))
    assert b.ack(pk.build_arm(1, 1, False)) == mav.MAV_RESULT_DENIED
    assert b.ack(pk.build_arm(1, 1, False, force=True)) == mav.MAV_RESULT_ACCEPTED
    b.run(2.0)
    assert b.px4.state.position[2] == 0.0 and not b.px4.in_air


def test_disarmed_vehicle_ignores_setpoints() -> None:
    b = Bench()
    b.run(2.0, hold_at((5.0, 5.0, -5.0)))
    assert b.px4.state.position == (0.0, 0.0, 0.0)


def test_param_protocol() -> None:
    b = Bench(system_id=3)
    values = b.send(pk.build_param_request_list(3, 1))
    parsed = [pk.parse_param_value(m) for m in values]
    assert [p.name for p in parsed] == [s.name for s in PARAMETERS]
    assert {p.count for p in parsed} == {len(PARAMETERS)}
    assert [p.index for p in parsed] == list(range(len(PARAMETERS)))
    by = {p.name: p.value for p in parsed}
    assert by["COM_OF_LOSS_T"] == 1.0 and by["MAV_SYS_ID"] == 3
    (v,) = b.send(pk.build_param_request_read(3, 1, "", 0))
    assert pk.parse_param_value(v).name == "COM_OF_LOSS_T"
    assert b.send(pk.build_param_request_read(3, 1, "NO_SUCH")) == []
    # writable: takes the value; read-only or out of range: answers with the current value
    (v,) = b.send(pk.build_param_set(3, 1, "SIM_ARM_REFUSE", 4, pk.PARAM_INT32))
    assert pk.parse_param_value(v).value == 4
    v, text = b.send(pk.build_param_set(3, 1, "MAV_SYS_ID", 9, pk.PARAM_INT32))
    assert pk.parse_param_value(v).value == 3 and "read-only" in text.text
    v, text = b.send(pk.build_param_set(3, 1, "COM_OF_LOSS_T", 1000.0, pk.PARAM_REAL32))
    assert pk.parse_param_value(v).value == 1.0 and "COM_OF_LOSS_T" in text.text


def test_request_message_and_interval() -> None:
    b = Bench()
    ack, version = b.send(pk.build_request_message(1, 1, 148))
    assert ack.result == mav.MAV_RESULT_ACCEPTED and version.get_type() == "AUTOPILOT_VERSION"
    assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    ack, home = b.send(pk.build_request_message(1, 1, 242))
    assert home.get_type() == "HOME_POSITION" and home.latitude == 473977420
    assert b.ack(pk.build_request_message(1, 1, 9999)) == mav.MAV_RESULT_UNSUPPORTED
    assert b.ack(pk.build_command_long(1, 1, 511, (33, 1e6))) == mav.MAV_RESULT_ACCEPTED
    t0 = b.now
    b.run(3.0)
    assert len(b.of_type("GLOBAL_POSITION_INT", since=t0)) == 3


def test_timesync_answered() -> None:
    b = Bench()
    (reply,) = b.send(pk.build_timesync(0, 777))
    assert reply.ts1 == 777 and reply.tc1 >= 0


# -- what PX4 showed (issue 14): health, take-off, landing, auto-disarm, ground, noise ---------


def landed_states(b: Bench, since: float = -math.inf) -> list[int]:
    return [m.landed_state for m in b.of_type("EXTENDED_SYS_STATE", since)]


def texts(b: Bench) -> list[str]:
    return [m.text for m in b.of_type("STATUSTEXT")]


def test_arming_temporarily_rejected_until_health_settles() -> None:
    b = Bench(health_settle_s=5.0)
    b.run(4.5)
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    s = b.of_type("SYS_STATUS")[-1]
    assert not s.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    b.run(0.6)
    s = b.of_type("SYS_STATUS")[-1]
    assert s.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_ACCEPTED
    assert any("health" in t for t in texts(b))


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds() -> None:
    b = Bench()
    assert b.ack(pk.build_arm(1, 1, True)) == mav.MAV_RESULT_ACCEPTED
    t0 = b.now
    assert b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_TAKEOFF, (0,) * 6 + (math.nan,))) == (
        mav.MAV_RESULT_ACCEPTED
    )
    assert b.px4.mode == AUTO_TAKEOFF
    b.run(4.0)  # spool-up and thrust ramp: still on the ground
    assert b.px4.state.position[2] == 0.0
    b.run(8.0)
    states = sorted(set(landed_states(b, t0)), key=landed_states(b, t0).index)
    assert states == [
        mav.MAV_LANDED_STATE_ON_GROUND,  # spooling up
        mav.MAV_LANDED_STATE_TAKEOFF,  # climbing
        mav.MAV_LANDED_STATE_IN_AIR,  # holding at the take-off altitude
    ]
    assert b.px4.mode == pk.HOLD and ("takeoff reached" in [e for _, e in b.px4.events])
    assert b.px4.state.position[2] == pytest.approx(2.5, abs=0.3)  # MIS_TAKEOFF_ALT
    b.run(3.0)
    assert b.px4.state.position[2] == pytest.approx(2.5, abs=0.02)
    assert landed_states(b)[-1] == mav.MAV_LANDED_STATE_IN_AIR
    # 4 s of spool-up and ramp, then the climb (ramping to MPC_TKO_SPEED, slowing at MPC_Z_P):
    # within 0.3 m of 2.5 m about 7 s after the command (PX4 SITL: 90 % after 8.2 to 8.4 s)
    reached = next(t for t, e in b.px4.events if e == "takeoff reached")
    assert 6.0 < reached - t0 < 8.5
    # in the air it is refused
    assert b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_TAKEOFF)) == mav.MAV_RESULT_DENIED


def test_takeoff_to_an_altitude_amsl() -> None:
    b = Bench()
    b.ack(pk.build_arm(1, 1, True))
    alt = 488.0 + 4.0  # param7: m AMSL, home at 488 m
    b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_TAKEOFF, (0,) * 6 + (alt,)))
    b.run(16.0)
    assert b.px4.state.position[2] == pytest.approx(4.0, abs=0.05)


def test_land_detects_landing_and_disarms_after_com_disarm_land() -> None:
    b = Bench(disarm_land_s=2.0)
    flying(b, (1.0, 2.0, -3.0))
    t0 = b.now
    assert b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_LAND)) == mav.MAV_RESULT_ACCEPTED
    assert b.px4.mode == AUTO_LAND
    b.run(1.0)
    assert landed_states(b, t0)[-1] == mav.MAV_LANDED_STATE_LANDING
    b.run(12.0)
    events = dict((e, t) for t, e in b.px4.events)
    assert "landed" in events and "disarmed by landing" in events
    # 3 m at MPC_LAND_SPEED (0.7 m/s) takes over 4 s, then the land detector, then 2 s
    assert events["landed"] - t0 > 3.0 / 0.7
    assert events["disarmed by landing"] - events["landed"] == pytest.approx(2.0, abs=0.05)
    assert not b.px4.armed and not b.px4.in_air
    assert b.px4.state.position == pytest.approx((2.0, 1.0, 0.0), abs=0.05)  # ENU: e, n, u
    assert landed_states(b)[-1] == mav.MAV_LANDED_STATE_ON_GROUND
    assert "Landing detected" in texts(b)


def test_land_without_auto_disarm_stays_armed_on_the_ground() -> None:
    b = Bench()  # COM_DISARM_LAND -1: never
    flying(b, (0.0, 0.0, -2.0))
    b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_LAND))
    b.run(12.0)
    assert b.px4.armed and not b.px4.in_air and b.px4.state.position[2] == 0.0
    # landed, so an ordinary disarm is accepted
    assert b.ack(pk.build_arm(1, 1, False)) == mav.MAV_RESULT_ACCEPTED


def test_preflight_disarm_when_it_does_not_take_off() -> None:
    b = Bench(disarm_preflight_s=10.0)
    b.ack(pk.build_arm(1, 1, True))
    b.run(9.9)
    assert b.px4.armed
    b.run(0.2)
    assert not b.px4.armed and b.px4.events[-1][1] == "disarmed preflight"
    # one that takes off in time is not disarmed
    b.ack(pk.build_arm(1, 1, True))
    b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_TAKEOFF, (0,) * 6 + (math.nan,)))
    b.run(12.0)
    assert b.px4.armed and b.px4.in_air
    # and the parameter turns it off
    b2 = Bench(disarm_preflight_s=10.0)
    (v,) = b2.send(pk.build_param_set(1, 1, "COM_DISARM_PRFLT", -1.0, pk.PARAM_REAL32))
    assert pk.parse_param_value(v).value == -1.0
    b2.ack(pk.build_arm(1, 1, True))
    b2.run(12.0)
    assert b2.px4.armed


def test_ground_offset_is_reported_and_flown_relative_to() -> None:
    b = Bench(ground_z_m=0.4, start_enu=(0.0, 0.0, 0.4))
    b.run(1.0)
    lp = pk.parse_local_position_ned(b.of_type("LOCAL_POSITION_NED")[-1])
    assert lp.position[2] == pytest.approx(-0.4)
    (_, home) = b.send(pk.build_request_message(1, 1, 242))
    assert home.z == pytest.approx(-0.4) and home.altitude == pytest.approx(488_400, abs=1)
    assert b.of_type("GLOBAL_POSITION_INT")[-1].relative_alt == 0
    b.ack(pk.build_arm(1, 1, True))
    b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_TAKEOFF, (0,) * 6 + (math.nan,)))
    b.run(14.0)
    assert b.px4.state.position[2] == pytest.approx(0.4 + 2.5, abs=0.05)
    b.ack(pk.build_command_long(1, 1, mav.MAV_CMD_NAV_LAND))
    b.run(12.0)
    assert b.px4.state.position[2] == pytest.approx(0.4) and not b.px4.in_air
    with pytest.raises(ValueError, match="ground_z_m"):
        VehicleConfig(ground_z_m=0.4)  # the default start is below that ground


def test_position_noise_wanders_the_report_not_the_vehicle() -> None:
    b = Bench(position_noise_m=0.3)
    b.run(60.0)
    reports = [pk.parse_local_position_ned(m).position for m in b.of_type("LOCAL_POSITION_NED")]
    north = [p[0] for p in reports]
    rms = math.sqrt(sum(x * x for x in north) / len(north))
    assert 0.1 < rms < 0.6  # about 0.3 m
    assert b.px4.state.position == (0.0, 0.0, 0.0)
    # slow, as an EKF's estimate wanders: neighbouring reports differ by millimetres
    assert max(abs(a - c) for a, c in itertools.pairwise(north)) < 0.05
    # the same seed gives the same error; no noise gives the exact position
    again = Bench(position_noise_m=0.3)
    again.run(2.0)
    first = [pk.parse_local_position_ned(m).position for m in again.of_type("LOCAL_POSITION_NED")]
    assert first == reports[: len(first)]
    exact = Bench()
    exact.run(2.0)
    assert {
        pk.parse_local_position_ned(m).position for m in exact.of_type("LOCAL_POSITION_NED")
    } == {(0.0, 0.0, 0.0)}


def test_px4_controller_lags_a_step_the_simple_one_does_not() -> None:
    def rise(controller: str) -> float:
        b = Bench(controller=controller)
        flying(b, (0.0, 0.0, -3.0))
        t0 = b.now
        target = (2.0, 0.0, -3.0)
        b.run(6.0, hold_at(target))
        north = [
            (t, pk.parse_local_position_ned(m).position[0])
            for t, m in b.out
            if t >= t0 and m.get_type() == "LOCAL_POSITION_NED"
        ]
        return next(t for t, x in north if x >= 1.8) - t0

    assert rise("simple") < 1.2
    assert 1.5 < rise("px4") < 2.6
    assert SimulatedPX4(VehicleConfig(controller="px4"), 0.0).model.__class__.__name__ == (
        "Px4Multirotor3D"
    )
    with pytest.raises(ValueError, match="controller"):
        VehicleConfig(controller="ardupilot")


def _cli_config(*argv: str) -> VehicleConfig:
    from service.cli import build_parser
    from service.commands.vehicle import _config

    args = build_parser().parse_args(["vehicle", "--mavlink", "udpout:127.0.0.1:9", *argv])
    return _config(args)


def test_cli_defaults_fly_as_before_and_like_px4_takes_px4s_values() -> None:
    plain = _cli_config()
    assert (plain.controller, plain.position_noise_m, plain.health_settle_s) == ("simple", 0, 0)
    assert (plain.disarm_land_s, plain.disarm_preflight_s, plain.clock_rate) == (-1, -1, 1.0)
    assert (plain.mass_kg, plain.max_thrust_N, plain.start_enu) == (1.5, None, (0, 0, 0))
    like = _cli_config("--like-px4")
    assert (like.controller, like.drag_N_per_mps, like.mass_kg) == ("px4", 1.0, 1.0)
    assert (like.min_thrust_N, like.max_thrust_N) == (2.4, 20.0)
    assert (like.disarm_land_s, like.disarm_preflight_s, like.clock_rate) == (2.0, 10.0, 0.985)
    assert like.position_noise_m == 0.3 and like.health_settle_s == 5.0
    # an option given wins over --like-px4
    quiet = _cli_config("--like-px4", "--position-noise-m", "0", "--controller", "simple",
                        "--drag", "0")  # fmt: skip
    assert (quiet.position_noise_m, quiet.controller) == (0.0, "simple")
    grounded = _cli_config("--ground-z-m", "0.4")
    assert grounded.start_enu == (0.0, 0.0, 0.4) and grounded.ground_z_m == 0.4
    with pytest.raises(ValueError, match="--start"):
        _cli_config("--ground-z-m", "0.4", "--start", "0,0,0")
    with pytest.raises(ValueError, match="--disarm-land-s"):
        _cli_config("--disarm-land-s", "100")
