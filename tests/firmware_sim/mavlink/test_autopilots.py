"""The autopilot dialects (firmware_sim.mavlink.autopilots) and the one state machine that uses
them, on a fake clock with hand-built messages of an ArduCopter (issue 20): no socket, no SITL
(the real ArduCopter is tests/e2e/test_ardupilot_sitl.py)."""

from __future__ import annotations

import pytest

from firmware_sim.mavlink import autopilots as ap
from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.offboard import (
    ClientState,
    OffboardClient,
    OffboardConfig,
    OffboardConfigError,
)
from service.commands.bridge import AUTOPILOT_CHOICES

mav = pk.mav
WIRE = pk.mav  # the packer of the golden tests


def _copter_heartbeat(mode: int, *, armed: bool) -> pk.Message:
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    m = mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode, 3, 3
    )
    return _from_vehicle(m)


def _from_vehicle(m: pk.Message) -> pk.Message:
    """m as received from system 1, component 1."""
    m._header = mav.MAVLink_header(m.id, srcSystem=1, srcComponent=1)  # type: ignore[attr-defined]
    return m


def _ack(command: int, result: int = mav.MAV_RESULT_ACCEPTED) -> pk.Message:
    return _from_vehicle(mav.MAVLink_command_ack_message(command, result, 0, 0, 245, 191))


def _landed(state: int) -> pk.Message:
    return _from_vehicle(mav.MAVLink_extended_sys_state_message(0, state))


def _position(z_up: float) -> pk.Message:
    return _from_vehicle(mav.MAVLink_local_position_ned_message(1000, 0.0, 0.0, -z_up, 0, 0, 0))


def _param(name: str, value: float) -> pk.Message:
    return _from_vehicle(
        mav.MAVLink_param_value_message(name.encode(), value, pk.PARAM_REAL32, 1, 0)
    )


def _kinds(msgs: list[pk.Message]) -> list[str]:
    return [m.get_type() for m in msgs]


def _commands(msgs: list[pk.Message]) -> list[tuple[int, float, float, float]]:
    return [
        (m.command, m.param1, m.param2, m.param7) for m in msgs if m.get_type() == "COMMAND_LONG"
    ]


def test_the_table_picks_the_dialect_from_the_heartbeat() -> None:
    px4 = pk.parse_heartbeat(pk.build_heartbeat_px4(armed=False, mode=pk.HOLD, system_status=3))
    assert ap.autopilot_of(px4) is ap.PX4
    copter = pk.parse_heartbeat(_copter_heartbeat(4, armed=False))
    assert ap.autopilot_of(copter) is ap.ARDUPILOT
    other = pk.Heartbeat(2, mav.MAV_AUTOPILOT_GENERIC, 0, 0, 3)
    with pytest.raises(ap.AutopilotError, match="--autopilot px4 or ardupilot"):
        ap.autopilot_of(other)
    assert ap.ARDUPILOT.mode_name(4) == "GUIDED" and ap.ARDUPILOT.mode_name(99) == "mode 99"
    assert ap.PX4.mode_name(pk.OFFBOARD.custom_mode) == "OFFBOARD"
    # on ArduCopter PX4's OFFBOARD request (param2 6) would mean RTL: the table never sends it
    assert ap.ARDUPILOT.is_offboard(ap.COPTER_GUIDED) and not ap.ARDUPILOT.is_offboard(6)
    assert AUTOPILOT_CHOICES == ap.AUTOPILOT_CHOICES


def test_set_mode_and_takeoff_are_built_byte_for_byte() -> None:
    def wire(m: pk.Message) -> bytes:
        return m.pack(mav.MAVLink(None, srcSystem=245, srcComponent=191))

    guided = ap.ARDUPILOT.build_set_mode(1, 1, ap.COPTER_GUIDED)
    assert (guided.command, guided.param1, guided.param2, guided.param3) == (176, 1.0, 4.0, 0.0)
    offboard = ap.PX4.build_set_mode(1, 1, pk.OFFBOARD.custom_mode)
    assert wire(offboard) == wire(pk.build_set_mode(1, 1, pk.OFFBOARD))
    takeoff = ap.build_nav_takeoff(3, 1, 1.5, 2)
    assert (takeoff.command, takeoff.param7, takeoff.confirmation) == (22, 1.5, 2)
    assert (
        wire(takeoff).hex()
        == wire(mav.MAVLink_command_long_message(3, 1, 22, 2, 0, 0, 0, 0, 0, 0, 1.5)).hex()
    )


def test_an_arducopter_is_flown_guided_takeoff_handover_and_land() -> None:
    t = 100.0
    src_calls: list[float] = []

    def source(now: float):
        src_calls.append(now)
        return (0.0, 0.0, 2.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)

    ended = {"land": False}
    c = OffboardClient(
        lambda now: None if ended["land"] else source(now),
        OffboardConfig(prestream_s=0.5),
        now_s=t,
        end_action=lambda: "land",
    )
    c.handle(_copter_heartbeat(0, armed=False), t)
    assert c.autopilot is ap.ARDUPILOT and c.state == ClientState.PRESTREAM
    out = c.tick(t)
    # streams asked for, GUID_TIMEOUT set; no setpoint before GUIDED (none is needed)
    assert "SET_POSITION_TARGET_LOCAL_NED" not in _kinds(out)
    sets = [m for m in out if m.get_type() == "PARAM_SET"]
    assert [(m.param_id, m.param_value) for m in sets] == [("GUID_TIMEOUT", 1.0)]
    intervals = [m.param1 for m in out if m.get_type() == "COMMAND_LONG" and m.command == 511]
    assert mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED in intervals
    t += 1.0
    assert c.tick(t) == [] or c.state == ClientState.PRESTREAM  # waits for the read-back
    assert c.state == ClientState.PRESTREAM
    c.handle(_param("GUID_TIMEOUT", 1.0), t)
    c.handle(_landed(mav.MAV_LANDED_STATE_ON_GROUND), t)
    c.handle(_position(0.0), t)
    out = c.tick(t)
    assert c.state == ClientState.SET_OFFBOARD and "GUID_TIMEOUT = 1 s confirmed" in c.status.reason
    assert (176, 1.0, 4.0, 0.0) in _commands(out)  # DO_SET_MODE GUIDED
    c.handle(_ack(176), t)
    assert c.state == ClientState.ARMING
    out = c.tick(t)
    assert [x[0] for x in _commands(out)] == [400]
    # arming refused while the EKF settles (ArduPilot answers FAILED): retried, not given up
    for _ in range(8):
        c.handle(_ack(400, mav.MAV_RESULT_FAILED), t)
        t += 0.6
        c.tick(t)
    assert c.state == ClientState.ARMING
    c.handle(_copter_heartbeat(4, armed=True), t)
    c.tick(t)
    c.handle(_ack(400), t)
    assert c.state == ClientState.TAKEOFF
    out = c.tick(t)
    assert (22, 0.0, 0.0, 1.0) in _commands(out)  # NAV_TAKEOFF to 1 m
    c.handle(_ack(22), t)
    # on the ground, then lifting: no setpoint may cancel the take-off
    for z in (0.0, 0.3, 0.6):
        t += 0.05
        c.handle(_position(z), t)
        assert "SET_POSITION_TARGET_LOCAL_NED" not in _kinds(c.tick(t))
    assert c.stream.withheld >= 3 and c.state == ClientState.TAKEOFF
    t += 0.05
    c.handle(_position(0.85), t)  # 0.8 of the take-off height: off the ground
    c.handle(_landed(mav.MAV_LANDED_STATE_IN_AIR), t)
    out = c.tick(t)
    assert c.state == ClientState.ACTIVE
    assert "SET_POSITION_TARGET_LOCAL_NED" in _kinds(out)
    # the map ends with a landing: LAND (mode 9), never NAV_LAND nor RTL
    ended["land"] = True
    t += 0.1
    out = c.tick(t)
    t += 0.1
    out += c.tick(t)
    assert (176, 1.0, 9.0, 0.0) in _commands(out), _commands(out)
    c.handle(_ack(176), t)
    assert c.state == ClientState.LANDING
    c.handle(_copter_heartbeat(9, armed=False), t)
    c.handle(_landed(mav.MAV_LANDED_STATE_ON_GROUND), t)
    assert c.state == ClientState.DONE


def test_a_takeoff_that_does_not_lift_fails_in_bounded_time() -> None:
    t = 0.0
    c = OffboardClient(
        lambda now: ((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        OffboardConfig(prestream_s=0.0, takeoff_timeout_s=5.0, setpoint_loss_timeout_s=2.0),
        now_s=t,
    )
    c.handle(_copter_heartbeat(4, armed=False), t)
    c.tick(t)
    c.handle(_param("GUID_TIMEOUT", 2.0), t)
    c.handle(_landed(mav.MAV_LANDED_STATE_ON_GROUND), t)
    c.handle(_position(0.0), t)
    c.tick(t)  # already in GUIDED: arming
    assert c.state == ClientState.ARMING
    c.handle(_copter_heartbeat(4, armed=True), t)
    c.handle(_ack(400), t)
    c.tick(t)
    c.handle(_ack(22), t)
    for _ in range(120):
        t += 0.05
        c.handle(_copter_heartbeat(4, armed=True), t)
        c.handle(_position(0.0), t)
        c.tick(t)
        if c.finished:
            break
    assert c.state == ClientState.FAILED and "within 5 s" in c.status.reason
    assert 5.0 < t < 5.3


def test_options_are_checked() -> None:
    with pytest.raises(OffboardConfigError, match="autopilot"):
        OffboardConfig(autopilot="betaflight")
    with pytest.raises(OffboardConfigError, match="takeoff_height_m"):
        OffboardConfig(takeoff_height_m=0.0)
    with pytest.raises(OffboardConfigError, match="setpoint_loss_timeout_s"):
        OffboardConfig(setpoint_loss_timeout_s=float("nan"))


def test_arducopter_controller_limits_are_read_and_compared_in_its_units() -> None:
    from firmware_sim.vehicle_profile import (
        ARDUPILOT_LIMIT_PARAMS,
        ardupilot_needs,
        controller_limit_problems,
    )

    c = OffboardClient(
        lambda now: None,
        OffboardConfig(limit_params=("MPC_XY_VEL_MAX", "MPC_TILTMAX_AIR"), max_thrust_N=20.0),
        now_s=0.0,
    )
    c.handle(_copter_heartbeat(0, armed=False), 0.0)
    asked = [m.param_id for m in c.tick(0.0) if m.get_type() == "PARAM_REQUEST_READ"]
    assert asked == ["WPNAV_SPEED", "ANGLE_MAX"]  # ArduCopter's names, not PX4's
    needs = ardupilot_needs({"MPC_XY_VEL_MAX": 4.0, "MPC_TILTMAX_AIR": 30.0})
    assert needs == {"WPNAV_SPEED": 400.0, "ANGLE_MAX": 3000.0}
    table = tuple(row[:3] for row in ARDUPILOT_LIMIT_PARAMS)
    assert controller_limit_problems({"WPNAV_SPEED": 1000.0, "ANGLE_MAX": 3000.0}, needs,
                                     table=table) == []  # fmt: skip
    (why,) = controller_limit_problems({"WPNAV_SPEED": 300.0}, needs, table=table)
    assert "WPNAV_SPEED is 300 cm/s, below the plan's horizontal speed of 400 cm/s" in why


def test_arducopter_integer_parameters_are_read_as_it_sends_them() -> None:
    # ArduPilot sends ANGLE_MAX (an INT16) as the float 3000.0 (C-cast), PX4 an INT32 bytewise
    c = OffboardClient(
        lambda now: None,
        OffboardConfig(limit_params=("ANGLE_MAX",), max_thrust_N=20.0),
        now_s=0.0,
    )
    c.handle(_copter_heartbeat(0, armed=False), 0.0)
    msg = mav.MAVLink_param_value_message(b"ANGLE_MAX", 3000.0, mav.MAV_PARAM_TYPE_INT16, 1, 0)
    c.handle(_from_vehicle(msg), 0.0)
    assert c.vehicle.params["ANGLE_MAX"] == 3000.0
    assert pk.param_from_wire(3000.0, mav.MAV_PARAM_TYPE_INT16, c_cast=True) == 3000
    with pytest.raises(pk.PacketError):
        pk.param_from_wire(3000.0, mav.MAV_PARAM_TYPE_INT16)  # not PX4's encoding
