"""The offboard state machine's timeouts, on a simulated clock.

:class:`~firmware_sim.mavlink.offboard.OffboardClient` reads no clock: ``tick(now_s)`` and
``handle(msg, now_s)`` take the time.  These tests step that time by hand, so they check *when*
the client gives up exactly (to one step), where the UDP tests in ``test_mavlink_offboard.py``
could only bound a wall-clock duration loosely.  The vehicle's side is a script of the
messages a PX4 would send (HEARTBEATs, no ACKs), encoded and decoded as on the wire.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.offboard import ClientState, OffboardClient, OffboardConfig

STEP_S = 0.01
VEHICLE = pk.LinkHeader(1, 1)  # the default target: system 1, autopilot component 1

Setpoint = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def hold_at(target: tuple[float, float, float] = (0.0, 0.0, 2.0)) -> Callable[[float], Setpoint]:
    """A setpoint source that never ends: target (ENU, m), at rest."""
    return lambda t: (target, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def as_received(msg: pk.Message) -> pk.Message:
    """A message as the client gets it from the vehicle: encoded by system 1 and decoded."""
    return pk.decode(pk.encode(msg, VEHICLE))[0]


def heartbeats(
    every_s: float, *, armed: bool, mode: pk.Px4Mode, until_s: float = float("inf")
) -> Callable[[int], list[pk.Message]]:
    """A vehicle that sends only HEARTBEATs, every every_s (s) up to until_s (s), by step index."""
    period = round(every_s / STEP_S)
    last = until_s / STEP_S

    def say(k: int) -> list[pk.Message]:
        if k % period or k > last + 1e-9:
            return []
        return [as_received(pk.build_heartbeat_px4(armed=armed, mode=mode, system_status=4))]

    return say


class SimClock:
    """The simulated time, s, that :func:`fly` advances (read by status callbacks)."""

    def __init__(self) -> None:
        self.t = 0.0


def fly(
    client: OffboardClient,
    vehicle: Callable[[int], list[pk.Message]],
    until_s: float,
    clock: SimClock | None = None,
) -> list[tuple[float, pk.Message]]:
    """Step simulated time t = k * STEP_S from 0 to until_s (s), or until the client finishes.

    Each step delivers the vehicle's messages for that step, then ticks the client.  Returns
    what the client sent, as (t s, message).
    """
    clock = clock or SimClock()
    sent: list[tuple[float, pk.Message]] = []
    for k in range(round(until_s / STEP_S) + 1):
        t = clock.t = k * STEP_S
        for msg in vehicle(k):
            client.handle(msg, t)
        sent.extend((t, m) for m in client.tick(t))
        if client.finished:
            break
    return sent


def test_no_heartbeat_fails_just_after_connect_timeout_and_sends_nothing() -> None:
    calls: list[float] = []

    def source(t: float) -> Setpoint:
        calls.append(t)
        return (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    client = OffboardClient(source, OffboardConfig(connect_timeout_s=1.0), now_s=0.0)
    sent = fly(client, lambda k: [], until_s=10.0)
    assert client.state == ClientState.FAILED
    assert "no HEARTBEAT from system 1 within 1.0 s" in client.status.reason
    assert 1.0 < client.status.since_s <= 1.0 + STEP_S + 1e-9
    assert sent == [] and calls == []


def test_a_silent_client_keeps_waiting_before_connect_timeout() -> None:
    client = OffboardClient(hold_at(), OffboardConfig(connect_timeout_s=1.0), now_s=0.0)
    fly(client, lambda k: [], until_s=1.0)  # exactly the timeout: not yet beyond it
    assert client.state == ClientState.CONNECTING


def test_mute_autopilot_mode_request_sent_max_attempts_times_then_given_up() -> None:
    """HEARTBEATs but never a COMMAND_ACK: one send per ack_timeout_s, then FAILED."""
    cfg = OffboardConfig(prestream_s=0.5, ack_timeout_s=0.3, max_attempts=4)
    client = OffboardClient(hold_at(), cfg, now_s=0.0)
    sent = fly(client, heartbeats(0.2, armed=False, mode=pk.HOLD), until_s=10.0)
    mode_requests = [t for t, m in sent if m.get_type() == "COMMAND_LONG"]
    # prestream from the first HEARTBEAT (t = 0), then one attempt per ack timeout
    assert mode_requests == pytest.approx([0.5, 0.8, 1.1, 1.4], abs=STEP_S + 1e-9)
    assert client.state == ClientState.FAILED
    assert client.status.reason == "DO_SET_MODE OFFBOARD failed after 4 attempts: no COMMAND_ACK"
    assert client.status.since_s == pytest.approx(0.5 + 4 * 0.3, abs=STEP_S + 1e-9)
    setpoints = [t for t, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert setpoints[0] == 0.0 and len(setpoints) >= 0.5 * cfg.rate_hz


def test_vehicle_gone_silent_reported_after_link_timeout_then_given_up() -> None:
    cfg = OffboardConfig(link_timeout_s=1.0, give_up_s=2.5)
    clock = SimClock()
    reports: list[tuple[float, bool, ClientState]] = []
    client = OffboardClient(
        hold_at(),
        cfg,
        now_s=0.0,
        on_status=lambda s: reports.append((clock.t, s.link_ok, s.state)),
    )
    # already armed in OFFBOARD: ACTIVE after the prestream; the last HEARTBEAT at t = 3.0 s
    vehicle = heartbeats(0.5, armed=True, mode=pk.OFFBOARD, until_s=3.0)
    sent = fly(client, vehicle, until_s=20.0, clock=clock)
    assert client.state == ClientState.FAILED
    assert client.status.reason == "no HEARTBEAT from the vehicle for 2.5 s; link lost"
    assert client.status.since_s == pytest.approx(3.0 + 2.5, abs=STEP_S + 1e-9)
    # the lost link is reported, while still ACTIVE, at the first tick beyond link_timeout_s
    t_lost, _, state_lost = next(r for r in reports if not r[1])
    assert t_lost == pytest.approx(3.0 + 1.0, abs=STEP_S + 1e-9) and t_lost > 4.0
    assert state_lost == ClientState.ACTIVE
    # setpoints kept streaming until the give-up, and nothing after it
    streamed = [t for t, m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert max(streamed) == pytest.approx(5.5, abs=2 / cfg.rate_hz)
    assert max(streamed) <= client.status.since_s


def test_heartbeat_back_before_give_up_restores_the_link() -> None:
    cfg = OffboardConfig(link_timeout_s=1.0, give_up_s=2.5)
    client = OffboardClient(hold_at(), cfg, now_s=0.0)
    gap = heartbeats(0.5, armed=True, mode=pk.OFFBOARD, until_s=3.0)
    back = heartbeats(0.5, armed=True, mode=pk.OFFBOARD)

    def vehicle(k: int) -> list[pk.Message]:  # silent from 3.0 s to 5.0 s, then back
        return gap(k) if k * STEP_S <= 3.0 + 1e-9 else back(k) if k * STEP_S >= 5.0 else []

    fly(client, vehicle, until_s=8.0)
    assert client.state == ClientState.ACTIVE, client.status
    flags = [s.link_ok for s in client.history]
    assert False in flags and flags[-1] is True


def _settling_px4(client: OffboardClient, until_s: float, armable_at_s: float) -> list[float]:
    """A PX4 in OFFBOARD, disarmed, that answers arming TEMPORARILY_REJECTED before
    armable_at_s (s), as while its health checks settle, and ACCEPTED from then on.  Runs
    until until_s (s) or the client finishes; returns the times of the arm requests."""
    arms: list[float] = []
    armed = False
    for k in range(round(until_s / STEP_S) + 1):
        t = k * STEP_S
        if k % 50 == 0:
            hb = pk.build_heartbeat_px4(armed=armed, mode=pk.OFFBOARD, system_status=3)
            client.handle(as_received(hb), t)
        for m in client.tick(t):
            if m.get_type() == "COMMAND_LONG" and m.command == 400:
                arms.append(t)
                armed = t >= armable_at_s
                result = (
                    pk.mav.MAV_RESULT_ACCEPTED if armed else pk.mav.MAV_RESULT_TEMPORARILY_REJECTED
                )
                client.handle(as_received(pk.build_command_ack(400, result, 245, 191)), t)
        if client.finished or client.state == ClientState.ACTIVE:
            break
    return arms


def test_arming_temporarily_rejected_is_retried_until_the_vehicle_settles() -> None:
    """PX4 refuses arming (TEMPORARILY_REJECTED) for 5 to 10 s after boot: the client keeps
    asking, retry_interval_s apart, beyond max_attempts, for up to arm_settle_s."""
    cfg = OffboardConfig(prestream_s=0.5, retry_interval_s=0.5, max_attempts=5, arm_settle_s=10.0)
    client = OffboardClient(hold_at(), cfg, now_s=0.0)
    arms = _settling_px4(client, 20.0, armable_at_s=6.0)
    assert client.state == ClientState.ACTIVE
    assert len(arms) > cfg.max_attempts  # more than the attempts a DENIED arm gets
    assert 6.0 <= arms[-1] <= 6.0 + cfg.retry_interval_s + STEP_S
    gaps = [b - a for a, b in itertools.pairwise(arms)]
    assert all(g == pytest.approx(0.5, abs=STEP_S + 1e-9) for g in gaps)


def test_arming_temporarily_rejected_for_good_fails_after_arm_settle_s() -> None:
    cfg = OffboardConfig(prestream_s=0.5, retry_interval_s=0.5, max_attempts=5, arm_settle_s=4.0)
    client = OffboardClient(hold_at(), cfg, now_s=0.0)
    arms = _settling_px4(client, 20.0, armable_at_s=1e9)
    assert client.state == ClientState.FAILED
    assert client.status.reason.startswith("arm failed after")
    assert "TEMPORARILY_REJECTED (retried for 4 s)" in client.status.reason
    # the last request within 4 s of the first, and the give-up one retry interval after it
    assert arms[-1] - arms[0] < 4.0
    assert client.status.since_s - arms[0] == pytest.approx(4.0, abs=0.5 + STEP_S)
