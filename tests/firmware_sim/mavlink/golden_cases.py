"""The packets whose bytes are pinned by golden files (shared by the test and make_golden.py).

Each case is (sender header, message builder).  Headers: the simulated vehicle is system 1,
component 1; the offboard client is system 245, component 191 (MAV_COMP_ID_ONBOARD_COMPUTER).
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_sim.mavlink import packets as pk

VEHICLE = pk.LinkHeader(1, 1, 42)
CLIENT = pk.LinkHeader(245, 191, 7)

CASES: dict[str, tuple[pk.LinkHeader, Callable[[], pk.Message]]] = {
    "heartbeat_px4_hold_disarmed": (
        VEHICLE,
        lambda: pk.build_heartbeat_px4(armed=False, mode=pk.HOLD, system_status=3),
    ),
    "heartbeat_px4_offboard_armed": (
        VEHICLE,
        lambda: pk.build_heartbeat_px4(armed=True, mode=pk.OFFBOARD, system_status=4),
    ),
    "heartbeat_companion": (CLIENT, pk.build_heartbeat_companion),
    "command_long_arm": (CLIENT, lambda: pk.build_arm(1, 1, True)),
    "command_long_disarm_force": (CLIENT, lambda: pk.build_arm(1, 1, False, force=True)),
    "command_long_set_mode_offboard": (CLIENT, lambda: pk.build_set_mode(1, 1, pk.OFFBOARD)),
    "command_long_set_mode_hold_retry": (
        CLIENT,
        lambda: pk.build_set_mode(1, 1, pk.HOLD, confirmation=2),
    ),
    "command_long_request_autopilot_version": (
        CLIENT,
        lambda: pk.build_request_message(1, 1, 148),
    ),
    "command_ack_accepted": (VEHICLE, lambda: pk.build_command_ack(400, 0, 245, 191)),
    "command_ack_denied": (VEHICLE, lambda: pk.build_command_ack(176, 2, 245, 191)),
    "set_position_target_pva": (
        CLIENT,
        lambda: pk.build_set_position_target_local_ned(
            123456, 1, 1, (2.0, 1.0, -3.0), (0.5, -0.25, 0.125), (0.0, 0.1, -0.2)
        ),
    ),
    "set_position_target_position_only": (
        CLIENT,
        lambda: pk.build_set_position_target_local_ned(99, 1, 1, (-4.5, 3.25, -10.0)),
    ),
    "set_position_target_velocity_yaw": (
        CLIENT,
        lambda: pk.build_set_position_target_local_ned(
            5, 1, 1, None, (1.0, 0.0, 0.0), None, yaw=1.5
        ),
    ),
    "local_position_ned": (
        VEHICLE,
        lambda: pk.build_local_position_ned(1500, (2.0, 1.0, -3.0), (0.0, 0.5, -0.1)),
    ),
    "attitude": (VEHICLE, lambda: pk.build_attitude(1500, 0.1, -0.2, 1.0, (0.0, 0.0, 0.01))),
    "attitude_target": (
        VEHICLE,
        lambda: pk.build_attitude_target(1500, (0.99, 0.05, -0.1, 0.0), 0.4903325),
    ),
    "global_position_int": (
        VEHICLE,
        lambda: pk.build_global_position_int(
            1500, 47.397742, 8.545594, 491.0, 3.0, (0.25, -0.5, 0.1), 90.0
        ),
    ),
    "home_position": (
        VEHICLE,
        lambda: pk.build_home_position(47.397742, 8.545594, 488.0, (0.0, 0.0, 0.0), 1_500_000),
    ),
    "gps_raw_int": (
        VEHICLE,
        lambda: pk.build_gps_raw_int(1_500_000, 47.397742, 8.545594, 491.0, 0.56),
    ),
    "sys_status": (VEHICLE, pk.build_sys_status),
    "extended_sys_state_in_air": (VEHICLE, lambda: pk.build_extended_sys_state(True)),
    "autopilot_version": (VEHICLE, lambda: pk.build_autopilot_version(1)),
    "statustext": (
        VEHICLE,
        lambda: pk.build_statustext(2, "Failsafe: offboard signal lost, holding position"),
    ),
    "timesync_reply": (VEHICLE, lambda: pk.build_timesync(1_500_000_000, 123_456_789)),
    "timesync_request_client": (
        CLIENT,
        lambda: pk.build_timesync(0, 1_797_365_541_676_397_800),
    ),
    "timesync_reply_client": (
        CLIENT,
        lambda: pk.build_timesync_reply(pk.Timesync(0, 4_160_000_000), 1_797_365_541_677_404_400),
    ),
    "ping_request": (VEHICLE, lambda: pk.build_ping(4_160_000, 3)),
    "ping_reply_client": (
        CLIENT,
        lambda: pk.build_ping_reply(pk.Ping(4_160_000, 3, 0, 0), 10, 1),
    ),
    "param_value_real": (
        VEHICLE,
        lambda: pk.build_param_value(pk.ParamValue("COM_OF_LOSS_T", 1.0, pk.PARAM_REAL32, 9, 0)),
    ),
    "param_value_int": (
        VEHICLE,
        lambda: pk.build_param_value(pk.ParamValue("SIM_SP_DROPPED", 3, pk.PARAM_INT32, 9, 5)),
    ),
    "param_set_int": (
        CLIENT,
        lambda: pk.build_param_set(1, 1, "SIM_ARM_REFUSE", -1, pk.PARAM_INT32),
    ),
    "param_request_read": (CLIENT, lambda: pk.build_param_request_read(1, 1, "COM_OF_LOSS_T")),
    "param_request_list": (CLIENT, lambda: pk.build_param_request_list(1, 1)),
    "setup_signing": (
        CLIENT,
        lambda: pk.build_setup_signing(1, 1, bytes(range(32)), 0x0A0B0C0D),
    ),
}
