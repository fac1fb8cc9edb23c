"""The offboard client against the simulated vehicle over real UDP on 127.0.0.1."""

from __future__ import annotations

import itertools
import math
import threading
import time

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.link import Outbox, open_link
from firmware_sim.mavlink.offboard import (
    ClientState,
    OffboardClient,
    OffboardConfig,
    OffboardConfigError,
    run_offboard,
)
from firmware_sim.mavlink.vehicle import VehicleConfig
from tests.firmware_sim.mavlink.helpers import VehicleThread
from tests.helpers import free_udp_port

mav = pk.mav
TARGET_ENU = (1.0, 2.0, 3.0)


def hover_for(seconds: float, start: float, target=TARGET_ENU):
    """A source that holds target (ENU) until start + seconds, then ends."""
    calls: list[float] = []

    def source(t: float):
        calls.append(t)
        if t - start > seconds:
            return None
        return target, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    source.calls = calls  # type: ignore[attr-defined]
    return source


def states(client: OffboardClient) -> list[ClientState]:
    out: list[ClientState] = []
    for s in client.history:
        if not out or out[-1] != s.state:
            out.append(s.state)
    return out


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_sequence_order_flight_and_no_setpoints_after_end() -> None:
    port = free_udp_port()
    telemetry = []
    with VehicleThread(port) as veh:
        start = time.monotonic()
        source = hover_for(6.0, start)
        client, link = run_offboard(
            f"udpin:127.0.0.1:{port}",
            source,
            OffboardConfig(max_thrust_N=29.41995),
            duration_s=15.0,
            linger_s=1.5,
            on_telemetry=telemetry.append,
        )
        ended_at = next(s.since_s for s in client.history if s.state == ClientState.ENDING)
        assert veh.px4 is not None
        final_mode = veh.px4.mode
    assert client.state == ClientState.DONE, client.status
    assert states(client) == [
        ClientState.CONNECTING,
        ClientState.PRESTREAM,
        ClientState.SET_OFFBOARD,
        ClientState.ARMING,
        ClientState.ACTIVE,
        ClientState.ENDING,
        ClientState.DONE,
    ]
    # at the vehicle: setpoints first, then the mode request, then the arm request
    sps = [t for t, _ in veh.of_type("SET_POSITION_TARGET_LOCAL_NED")]
    cmds = [(t, m.command, m.param1) for t, m in veh.of_type("COMMAND_LONG")]
    t_mode = next(t for t, c, _ in cmds if c == 176)
    t_arm = next(t for t, c, p in cmds if c == 400 and p == 1.0)
    assert sps[0] < t_mode < t_arm
    assert sum(1 for t in sps if t < t_mode) >= 20  # about a second of prestream
    # stream rate at the vehicle: >= 20 Hz, no gap PX4 would call a loss
    gaps = [b - a for a, b in itertools.pairwise(sps)]
    assert len(sps) / (sps[-1] - sps[0]) >= 20.0
    assert max(gaps) < 0.5  # PX4's "more than 2 Hz"; typically 40 ms here
    # nothing streamed once the source ended (a packet already in flight may land)
    assert all(t <= ended_at + 0.05 for t in sps)
    assert client.stream.sent == len(sps)
    # the vehicle flew there and was told to hold
    assert final_mode == pk.HOLD
    last = telemetry[-1]
    assert math.dist(last.position, TARGET_ENU) < 0.1
    assert last.mode == "HOLD" and last.armed
    assert last.thrust_N == pytest.approx(1.5 * 9.80665, rel=0.05)
    assert link.packets_received > 100


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_vehicle_that_does_not_answer_gives_up_within_bounds() -> None:
    port = free_udp_port()  # nobody sends from here
    source = hover_for(60.0, time.monotonic())
    client, _ = run_offboard(
        f"udpin:127.0.0.1:{port}", source, OffboardConfig(connect_timeout_s=1.0), duration_s=10.0
    )
    # when it gives up is checked on a simulated clock (test_offboard_timing.py)
    assert client.state == ClientState.FAILED
    assert "no HEARTBEAT" in client.status.reason
    assert client.stream.sent == 0 and source.calls == []


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_mute_autopilot_commands_retried_then_given_up() -> None:
    """An autopilot that sends HEARTBEATs but never acknowledges a command."""
    port = free_udp_port()
    stop = threading.Event()

    def mute() -> None:
        conn = open_link(f"udpout:127.0.0.1:{port}", 1, 1)
        out = Outbox(1, 1, conn.write)
        end = time.monotonic() + 15.0
        try:
            while not stop.is_set() and time.monotonic() < end:
                out.send([pk.build_heartbeat_px4(armed=False, mode=pk.HOLD, system_status=3)])
                stop.wait(0.2)
        finally:
            conn.close()

    th = threading.Thread(target=mute, daemon=True)
    th.start()
    try:
        cfg = OffboardConfig(prestream_s=0.5, ack_timeout_s=0.3, max_attempts=4)
        client, _ = run_offboard(
            f"udpin:127.0.0.1:{port}", hover_for(60.0, time.monotonic()), cfg, duration_s=10.0
        )
    finally:
        stop.set()
        th.join(5.0)
    assert client.state == ClientState.FAILED
    assert client.status.reason == ("DO_SET_MODE OFFBOARD failed after 4 attempts: no COMMAND_ACK")
    # the retry times and the give-up time: test_offboard_timing.py, on a simulated clock


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_arming_refused_for_good_fails_with_vehicle_reason() -> None:
    port = free_udp_port()
    with VehicleThread(port, VehicleConfig(refuse_arming=-1)) as veh:
        cfg = OffboardConfig(prestream_s=0.6, retry_interval_s=0.2, max_attempts=3)
        client, _ = run_offboard(
            f"udpin:127.0.0.1:{port}", hover_for(60.0, time.monotonic()), cfg, duration_s=10.0
        )
        arms = [m for _, m in veh.of_type("COMMAND_LONG") if m.command == 400]
        assert veh.px4 is not None and not veh.px4.armed
    assert client.state == ClientState.FAILED
    assert client.status.reason.startswith("arm failed after 3 attempts: DENIED")
    assert "SIM_ARM_REFUSE" in client.status.reason
    assert len(arms) == 3
    assert [m.confirmation for m in arms] == [0, 1, 2]


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_arming_refused_twice_then_flies() -> None:
    port = free_udp_port()
    with VehicleThread(port, VehicleConfig(refuse_arming=2)) as veh:
        start = time.monotonic()
        cfg = OffboardConfig(prestream_s=0.6, retry_interval_s=0.2)
        client, _ = run_offboard(
            f"udpin:127.0.0.1:{port}", hover_for(3.0, start), cfg, duration_s=10.0
        )
        assert veh.px4 is not None and veh.px4.armed
    assert client.state == ClientState.DONE
    assert ClientState.ACTIVE in states(client)


def _switch_to_hold_at(times: list[float]):
    """A pilot that switches the vehicle to HOLD at the given delays after the first call."""
    origin: list[float] = []

    def pilot(px4, now: float) -> None:
        if not origin:
            origin.append(now)
        if times and now - origin[0] >= times[0] and px4.mode == pk.OFFBOARD:
            times.pop(0)
            px4.set_mode(pk.HOLD, now)

    return pilot


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_drop_out_of_offboard_is_recovered() -> None:
    port = free_udp_port()
    with VehicleThread(port, calls=_switch_to_hold_at([3.5])) as veh:
        client, _ = run_offboard(
            f"udpin:127.0.0.1:{port}",
            hover_for(7.0, time.monotonic()),
            OffboardConfig(retry_interval_s=0.2),
            duration_s=15.0,
        )
        assert veh.px4 is not None
    assert client.state == ClientState.DONE, client.status
    seq = states(client)
    i = seq.index(ClientState.RECOVERING)
    assert seq[i - 1] == ClientState.ACTIVE and seq[i + 1] == ClientState.ACTIVE
    assert client.status.reengagements == 1


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_drop_out_of_offboard_beyond_bound_fails_and_stops_streaming() -> None:
    port = free_udp_port()
    with VehicleThread(port, calls=_switch_to_hold_at([3.0, 4.0])) as veh:
        client, _ = run_offboard(
            f"udpin:127.0.0.1:{port}",
            hover_for(60.0, time.monotonic()),
            OffboardConfig(retry_interval_s=0.2, max_reengagements=1),
            duration_s=15.0,
            linger_s=0.5,
        )
        failed_at = client.status.since_s
        sps = [t for t, _ in veh.of_type("SET_POSITION_TARGET_LOCAL_NED")]
    assert client.state == ClientState.FAILED
    assert "left OFFBOARD 2 times" in client.status.reason
    assert sps and max(sps) <= failed_at + 0.05


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_vehicle_that_goes_silent_is_reported_then_given_up() -> None:
    port = free_udp_port()
    cfg = OffboardConfig(link_timeout_s=1.0, give_up_s=2.5)
    start = time.monotonic()
    client = OffboardClient(hover_for(60.0, start), cfg, now_s=start)
    with VehicleThread(port):

        def stop_when_active() -> bool:  # leave the with-block once flying
            return client.state == ClientState.ACTIVE and time.monotonic() - start > 3.0

        run_offboard(f"udpin:127.0.0.1:{port}", client, duration_s=10.0,
                     should_stop=stop_when_active)  # fmt: skip
    # the vehicle thread has stopped: nothing answers any more
    run_offboard(f"udpin:127.0.0.1:{port}", client, duration_s=10.0)
    assert client.state == ClientState.FAILED
    assert "no HEARTBEAT from the vehicle for 2.5 s" in client.status.reason
    assert any(not s.link_ok and s.state == ClientState.ACTIVE for s in client.history)
    # when the loss is reported and when it gives up: test_offboard_timing.py


@pytest.mark.slow  # real UDP, a vehicle thread, wall-clock waits
def test_source_errors_are_counted_not_sent() -> None:
    port = free_udp_port()
    start = time.monotonic()

    def flaky(t: float):
        if t - start > 3.0:
            return None
        if int((t - start) * 25) % 5 == 0:
            return (math.nan, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        return (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    with VehicleThread(port) as veh:
        client, _ = run_offboard(f"udpin:127.0.0.1:{port}", flaky, duration_s=10.0)
        assert veh.px4 is not None
        dropped = veh.px4.counters.setpoints_dropped
    assert client.stream.source_errors > 5
    assert "setpoint.position[0]: must be finite" in client.stream.last_source_error
    assert dropped == 0  # nothing malformed went on the wire


def test_planar_source_needs_altitude() -> None:
    c = OffboardClient(
        lambda t: ((1.0, 2.0), (0.0, 0.0), (0.0, 0.0)),
        OffboardConfig(planar_altitude_m=4.0),
        now_s=0.0,
    )
    assert c._to_ned(((1.0, 2.0), (0.5, 0.0), (0.0, 0.0))) == (
        (2.0, 1.0, -4.0),
        (0.0, 0.5, -0.0),
        (0.0, 0.0, -0.0),
    )
    c = OffboardClient(lambda t: None, now_s=0.0)
    with pytest.raises(ValueError, match="planar_altitude_m"):
        c._to_ned(((1.0, 2.0), (0.0, 0.0), (0.0, 0.0)))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"rate_hz": 2.0}, "rate_hz"),
        ({"ack_timeout_s": 0.0}, "ack_timeout_s"),
        ({"max_attempts": 0}, "max_attempts"),
        ({"prestream_s": -1.0}, "prestream_s"),
    ],
)
def test_config_checked(kwargs: dict, field: str) -> None:
    with pytest.raises(OffboardConfigError, match=field):
        OffboardConfig(**kwargs)
