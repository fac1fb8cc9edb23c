"""Packets: every builder's bytes equal the committed golden file; every parser reads them back."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from pathlib import Path

import pytest

from firmware_sim.mavlink import packets as pk
from tests.firmware_sim.mavlink.golden_cases import CASES, CLIENT, VEHICLE

GOLDEN = Path(__file__).resolve().parent / "golden"
mav = pk.mav

LANDING_CASES: dict[str, tuple[pk.LinkHeader, Callable[[], pk.Message]]] = {
    "command_long_nav_land": (CLIENT, lambda: pk.build_nav_land(1, 1)),
    "extended_sys_state_landing": (
        VEHICLE,
        lambda: pk.build_extended_sys_state(True, mav.MAV_LANDED_STATE_LANDING),
    ),
    "extended_sys_state_on_ground": (VEHICLE, lambda: pk.build_extended_sys_state(False)),
    "param_request_read_sih_t_max": (
        CLIENT,
        lambda: pk.build_param_request_read(1, 1, "SIH_T_MAX"),
    ),
    "param_value_sih_t_max": (
        VEHICLE,
        lambda: pk.build_param_value(pk.ParamValue("SIH_T_MAX", 5.0, pk.PARAM_REAL32, 1234, 17)),
    ),
    "command_long_stop_highres_imu": (
        CLIENT,
        lambda: pk.build_set_message_interval(1, 1, mav.MAVLINK_MSG_ID_HIGHRES_IMU, -1),
    ),
}
"""The take-off/landing and honest-thrust packets of the bridge (issue 14), pinned by golden files
like :data:`CASES`; written with ``write_landing_goldens`` below, run by hand."""

ALL_CASES = {**CASES, **LANDING_CASES}


def write_landing_goldens() -> None:
    """Write the golden files of :data:`LANDING_CASES` (by hand, only on purpose)."""
    for name, (header, build) in LANDING_CASES.items():
        (GOLDEN / f"{name}.hex").write_text(pk.encode(build(), header).hex() + "\n")


def golden(name: str) -> bytes:
    return bytes.fromhex((GOLDEN / f"{name}.hex").read_text().strip())


def x25(data: bytes) -> int:
    """CRC-16/MCRF4XX as the MAVLink spec defines it, written out here independently."""
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def test_every_golden_file_has_a_case_and_back() -> None:
    assert {p.stem for p in GOLDEN.glob("*.hex")} == set(ALL_CASES)


@pytest.mark.parametrize("name", sorted(ALL_CASES))
def test_builder_bytes_match_golden(name: str) -> None:
    header, build = ALL_CASES[name]
    assert pk.encode(build(), header) == golden(name)


@pytest.mark.parametrize("name", sorted(ALL_CASES))
def test_golden_is_well_formed_mavlink2(name: str) -> None:
    """Frame layout and checksum checked by hand, without pymavlink's packer."""
    header, build = ALL_CASES[name]
    raw = golden(name)
    magic, length, incompat, compat, seq, sysid, compid = struct.unpack_from("<7B", raw)
    msgid = int.from_bytes(raw[7:10], "little")
    assert magic == 0xFD and incompat == 0 and compat == 0
    assert (seq, sysid, compid) == (header.seq, header.system_id, header.component_id)
    assert len(raw) == 10 + length + 2
    msg_cls = mav.mavlink_map[msgid]
    assert msg_cls.msgname == build().get_type()
    crc = x25(raw[1 : 10 + length] + bytes([msg_cls.crc_extra]))
    assert int.from_bytes(raw[-2:], "little") == crc


def test_heartbeat_payload_by_hand() -> None:
    # custom_mode uint32, type, autopilot, base_mode, system_status, mavlink_version
    payload = struct.pack("<IBBBBB", 6 << 16, 2, 12, 0x81, 4, 3)
    assert golden("heartbeat_px4_offboard_armed")[10:-2] == payload
    payload = struct.pack("<IBBBBB", 4 << 16 | 3 << 24, 2, 12, 0x01, 3, 3)
    assert golden("heartbeat_px4_hold_disarmed")[10:-2] == payload


def test_setpoint_payload_by_hand() -> None:
    # time_boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate, type_mask,
    # target_system, target_component, coordinate_frame (MAVLink 2 trims trailing zeros)
    full = struct.pack(
        "<I11fHBBB",
        123456,
        2.0,
        1.0,
        -3.0,
        0.5,
        -0.25,
        0.125,
        0.0,
        0.1,
        -0.2,
        0.0,
        0.0,
        3072,
        1,
        1,
        1,
    )
    assert golden("set_position_target_pva")[10:-2] == full.rstrip(b"\x00")


def _one(name: str) -> pk.Message:
    (msg,) = pk.decode(golden(name))
    return msg


def test_parse_heartbeats() -> None:
    hb = pk.parse_heartbeat(_one("heartbeat_px4_offboard_armed"))
    assert hb.armed and hb.mode == pk.OFFBOARD and hb.is_autopilot
    assert hb.mode.name == "OFFBOARD"
    hb = pk.parse_heartbeat(_one("heartbeat_px4_hold_disarmed"))
    assert not hb.armed and hb.mode == pk.HOLD and hb.mode.name == "HOLD"
    assert not pk.parse_heartbeat(_one("heartbeat_companion")).is_autopilot


def test_parse_commands_and_acks() -> None:
    cmd = pk.parse_command(_one("command_long_set_mode_offboard"))
    assert cmd.command == 176 and cmd.params[:3] == (1.0, 6.0, 0.0)
    assert pk.parse_command(_one("command_long_set_mode_hold_retry")).confirmation == 2
    cmd = pk.parse_command(_one("command_long_disarm_force"))
    assert cmd.command == 400 and cmd.params[:2] == (0.0, 21196.0)
    assert pk.parse_command(_one("command_long_request_autopilot_version")).params[0] == 148.0
    ack = pk.parse_command_ack(_one("command_ack_denied"))
    assert (ack.command, ack.accepted, pk.result_name(ack.result)) == (176, False, "DENIED")
    assert pk.parse_command_ack(_one("command_ack_accepted")).accepted


def test_parse_setpoints() -> None:
    sp = pk.parse_set_position_target_local_ned(_one("set_position_target_pva"))
    assert sp.type_mask == pk.TYPE_MASK_PVA == 3072
    assert sp.position == (2.0, 1.0, -3.0)
    assert sp.velocity == (0.5, -0.25, 0.125)
    assert sp.acceleration == pytest.approx((0.0, 0.1, -0.2), abs=1e-7)
    assert sp.yaw is None and sp.yaw_rate is None
    sp = pk.parse_set_position_target_local_ned(_one("set_position_target_position_only"))
    assert sp.velocity is None and sp.acceleration is None and sp.position == (-4.5, 3.25, -10.0)
    sp = pk.parse_set_position_target_local_ned(_one("set_position_target_velocity_yaw"))
    assert sp.position is None and sp.velocity == (1.0, 0.0, 0.0) and sp.yaw == 1.5


def test_parse_telemetry() -> None:
    lp = pk.parse_local_position_ned(_one("local_position_ned"))
    assert lp.position == (2.0, 1.0, -3.0) and lp.velocity == pytest.approx((0.0, 0.5, -0.1))
    at = pk.parse_attitude_target(_one("attitude_target"))
    assert at.thrust == pytest.approx(0.4903325) and at.q == pytest.approx((0.99, 0.05, -0.1, 0))
    g = _one("global_position_int")
    assert (g.lat, g.lon, g.alt, g.relative_alt, g.vx, g.vy, g.vz, g.hdg) == (
        473977420,
        85455940,
        491000,
        3000,
        25,
        -50,
        10,
        9000,
    )
    st = pk.parse_statustext(_one("statustext"))
    assert st.text == "Failsafe: offboard signal lost, holding position" and st.severity == 2
    s = _one("sys_status")
    assert s.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK


def test_parse_params_bytewise() -> None:
    pv = pk.parse_param_value(_one("param_value_int"))
    assert pv == pk.ParamValue("SIM_SP_DROPPED", 3, pk.PARAM_INT32, 9, 5)
    pv = pk.parse_param_value(_one("param_value_real"))
    assert pv.value == 1.0 and pv.name == "COM_OF_LOSS_T"
    ps = pk.parse_param_set(_one("param_set_int"))
    assert (ps.name, ps.value, ps.param_type) == ("SIM_ARM_REFUSE", -1, pk.PARAM_INT32)
    # an INT32 travels as its bytes, not as a float: 3 is a denormal on the wire
    assert struct.pack("<f", pk.param_to_wire(3, pk.PARAM_INT32)) == struct.pack("<i", 3)


def _raw_setpoint(**over: float) -> pk.Message:
    fields = dict(
        time_boot_ms=1,
        target_system=1,
        target_component=1,
        coordinate_frame=1,
        type_mask=3072,
        x=0.0,
        y=0.0,
        z=0.0,
        vx=0.0,
        vy=0.0,
        vz=0.0,
        afx=0.0,
        afy=0.0,
        afz=0.0,
        yaw=0.0,
        yaw_rate=0.0,
    )
    fields.update(over)
    msg = mav.MAVLink_set_position_target_local_ned_message(**fields)
    (back,) = pk.decode(pk.encode(msg, CLIENT))  # through the wire, as the vehicle sees it
    return back


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"coordinate_frame": 8}, "coordinate_frame"),
        ({"type_mask": 3072 | 0b101}, "type_mask"),
        ({"type_mask": 3072 | 512}, "type_mask"),
        ({"type_mask": 3072 | 0b111111111}, "type_mask"),
        ({"x": math.nan}, "x"),
        ({"vz": math.inf}, "vz"),
        ({"afy": -math.inf}, "afy"),
        ({"type_mask": 0, "yaw": math.nan}, "yaw"),
    ],
)
def test_malformed_setpoint_refused_naming_field(over: dict, field: str) -> None:
    with pytest.raises(pk.PacketError, match=rf"^{field}:"):
        pk.parse_set_position_target_local_ned(_raw_setpoint(**over))


def test_non_finite_in_ignored_field_is_fine() -> None:
    sp = pk.parse_set_position_target_local_ned(
        _raw_setpoint(type_mask=3072 | pk.IGNORE_VELOCITY, vx=math.nan)
    )
    assert sp.velocity is None and sp.position == (0.0, 0.0, 0.0)


def test_builders_refuse_bad_values() -> None:
    with pytest.raises(pk.PacketError, match=r"position\[1\]"):
        pk.build_set_position_target_local_ned(0, 1, 1, (0.0, math.nan, 0.0))
    with pytest.raises(pk.PacketError, match="velocity"):
        pk.build_set_position_target_local_ned(0, 1, 1, (0.0, 0.0, 0.0), (1.0, 2.0))
    with pytest.raises(pk.PacketError, match=r"header\.seq"):
        pk.encode(pk.build_heartbeat_companion(), pk.LinkHeader(1, 1, 256))
    with pytest.raises(pk.PacketError, match="name"):
        pk.build_param_request_read(1, 1, "X" * 17)


def test_decode_refuses_corrupt_bytes() -> None:
    raw = bytearray(golden("local_position_ned"))
    raw[12] ^= 0xFF
    with pytest.raises(pk.PacketError, match="bytes"):
        pk.decode(bytes(raw))
    with pytest.raises(pk.PacketError, match="trailing"):
        pk.decode(golden("local_position_ned")[:-3])


def test_px4_mode_word() -> None:
    assert pk.OFFBOARD.custom_mode == 6 << 16
    assert pk.HOLD.custom_mode == 4 << 16 | 3 << 24
    assert pk.Px4Mode.from_custom_mode(pk.HOLD.custom_mode) == pk.HOLD


def test_header_of_received() -> None:
    assert pk.header_of(_one("local_position_ned")) == VEHICLE


def test_timesync_and_ping_payloads_by_hand() -> None:
    # TIMESYNC: tc1 int64, ts1 int64; PING: time_usec uint64, seq uint32, target sys, comp
    # (MAVLink 2 trims trailing zero bytes)
    assert golden("timesync_request_client")[10:-2] == struct.pack(
        "<qq", 0, 1_797_365_541_676_397_800
    )
    assert golden("timesync_reply_client")[10:-2] == struct.pack(
        "<qq", 1_797_365_541_677_404_400, 4_160_000_000
    ).rstrip(b"\x00")
    assert golden("ping_request")[10:-2] == struct.pack("<QIBB", 4_160_000, 3, 0, 0).rstrip(b"\x00")
    assert golden("ping_reply_client")[10:-2] == struct.pack("<QIBB", 4_160_000, 3, 10, 1)


def test_parse_timesync_and_ping_and_answer_them() -> None:
    req = pk.parse_timesync(_one("timesync_request_client"))
    assert req == pk.Timesync(0, 1_797_365_541_676_397_800) and req.is_request
    reply = pk.parse_timesync(_one("timesync_reply_client"))
    assert not reply.is_request
    assert (reply.tc1_ns, reply.ts1_ns) == (1_797_365_541_677_404_400, 4_160_000_000)
    ping = pk.parse_ping(_one("ping_request"))
    assert ping == pk.Ping(4_160_000, 3, 0, 0) and ping.is_request
    answer = pk.parse_ping(_one("ping_reply_client"))
    assert not answer.is_request
    assert (answer.time_usec, answer.seq, answer.target_system, answer.target_component) == (
        4_160_000,
        3,
        10,
        1,
    )
    # only requests are answered; a reply is not answered again (no ping-pong between peers)
    with pytest.raises(pk.PacketError, match="only a request"):
        pk.build_timesync_reply(reply, 5)
    with pytest.raises(pk.PacketError, match="only a request"):
        pk.build_ping_reply(answer, 1, 1)
    with pytest.raises(pk.PacketError, match="tc1"):
        pk.build_timesync_reply(req, 0)
    with pytest.raises(pk.PacketError, match="ts1"):
        pk.build_timesync(0, 1 << 63)
    with pytest.raises(pk.PacketError, match="seq"):
        pk.build_ping(0, 1 << 32)
    with pytest.raises(pk.PacketError, match="TIMESYNC"):
        pk.parse_timesync(_one("ping_request"))


def test_a_stream_is_stopped_by_set_message_interval_minus_one_by_hand() -> None:
    raw = golden("command_long_stop_highres_imu")[10:-2]
    # param1 the message id (HIGHRES_IMU 105), param2 -1 us; command 511; target 1, 1
    assert raw[:8] == struct.pack("<2f", 105.0, -1.0)
    assert raw[28:] == struct.pack("<HBB", 511, 1, 1)
    cmd = pk.parse_command(_one("command_long_stop_highres_imu"))
    assert cmd.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL and cmd.params[:2] == (105.0, -1.0)


def test_landing_and_thrust_packets_by_hand_and_parsed() -> None:
    # COMMAND_LONG: param1..7 float, command uint16, target sys, comp, confirmation
    nan = struct.pack("<f", math.nan)
    raw = golden("command_long_nav_land")[10:-2]
    assert raw[:28] == struct.pack("<3f", 0, 0, 0) + nan * 4
    assert raw[28:] == struct.pack("<HBB", 21, 1, 1)  # confirmation 0 trimmed
    cmd = pk.parse_command(_one("command_long_nav_land"))
    assert cmd.command == mav.MAV_CMD_NAV_LAND and cmd.params[:3] == (0.0, 0.0, 0.0)
    assert all(math.isnan(p) for p in cmd.params[3:])
    # EXTENDED_SYS_STATE: vtol_state, landed_state
    assert golden("extended_sys_state_landing")[10:-2] == bytes([0, 4])
    assert pk.parse_extended_sys_state(_one("extended_sys_state_landing")) == 4
    assert pk.parse_extended_sys_state(_one("extended_sys_state_on_ground")) == 1
    assert pk.parse_extended_sys_state(_one("extended_sys_state_in_air")) == 2
    assert pk.LANDED_STATE_NAMES[1] == "on_ground"
    bad = mav.MAVLink_extended_sys_state_message(0, 9)
    (back,) = pk.decode(pk.encode(bad, VEHICLE))
    with pytest.raises(pk.PacketError, match=r"^landed_state:"):
        pk.parse_extended_sys_state(back)
    # PARAM_REQUEST_READ: param_index int16, target sys, comp, param_id char[16]
    assert golden("param_request_read_sih_t_max")[10:-2] == struct.pack(
        "<hBB16s", -1, 1, 1, b"SIH_T_MAX"
    ).rstrip(b"\x00")
    pv = pk.parse_param_value(_one("param_value_sih_t_max"))
    assert pv == pk.ParamValue("SIH_T_MAX", 5.0, pk.PARAM_REAL32, 1234, 17)
    home = pk.parse_home_position(_one("home_position"))
    assert (home.lat_deg, home.lon_deg, home.alt_m) == pytest.approx((47.397742, 8.545594, 488.0))
    assert home.local_ned == (0.0, 0.0, 0.0)
    with pytest.raises(pk.PacketError, match="HOME_POSITION"):
        pk.parse_home_position(_one("local_position_ned"))
