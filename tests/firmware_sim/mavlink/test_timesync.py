"""One clock across the link: the vehicle clock's fit, and TIMESYNC / PING answered and asked.

The fit is driven with exchanges whose truth is known (a vehicle clock of a given rate and
offset, random symmetric and asymmetric delays); the link clock is run against the simulated
autopilot (:class:`firmware_sim.mavlink.vehicle.SimulatedPX4`, clock rate 0.95) on a fake clock,
every message encoded to bytes and decoded as on the wire.
"""

from __future__ import annotations

import random

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.timesync import (
    LinkClock,
    TimesyncError,
    TimesyncExchange,
    VehicleClock,
)
from firmware_sim.mavlink.vehicle import SimulatedPX4, VehicleConfig

VEHICLE = pk.LinkHeader(1, 1, 0)
CLIENT = pk.LinkHeader(245, 191, 0)


def wire(msg: pk.Message, header: pk.LinkHeader) -> pk.Message:
    """The message as the other end receives it (encoded, decoded)."""
    (out,) = pk.decode(pk.encode(msg, header))
    return out


def exchanges(rate: float, v_at_0: float, n: int, gap_s: float, seed: int = 1):
    """n exchanges gap_s apart with a vehicle clock v(t) = v_at_0 + rate * t (t our clock)."""
    rng = random.Random(seed)
    out = []
    for k in range(n):
        t_send = 1000.0 + k * gap_s
        up, down = rng.uniform(0.0002, 0.0008), rng.uniform(0.0002, 0.0008)
        t_read = t_send + up
        out.append(TimesyncExchange(t_send, v_at_0 + rate * t_read, t_read + down))
    return out


def test_fit_finds_rate_and_offset_of_a_drifting_clock() -> None:
    vc = VehicleClock()
    for ex in exchanges(0.985, -980.0, 32, 0.5):
        vc.add(ex)
    fit = vc.fit()
    assert fit is not None and fit.rate_known
    assert fit.rate == pytest.approx(0.985, abs=2e-4)
    assert fit.exchanges == 32 and fit.rejected == 0
    # an instant 5 s after the last exchange maps to within a millisecond
    t = 1000.0 + 32 * 0.5 + 5.0
    v = -980.0 + 0.985 * t
    assert fit.to_local(v) == pytest.approx(t, abs=1e-3)
    assert fit.to_vehicle(t) == pytest.approx(v, abs=1e-3)
    assert 0 < fit.uncertainty_s < 0.002


def test_slow_round_trips_are_rejected_and_do_not_bend_the_fit() -> None:
    vc = VehicleClock()
    exs = exchanges(1.01, 5.0, 30, 0.2)
    for k, ex in enumerate(exs):
        if k % 7 == 3:  # the reply sat in a queue for 150 ms: the vehicle read early in the trip
            ex = TimesyncExchange(ex.t_send_s, ex.t_vehicle_s, ex.t_recv_s + 0.15)
        vc.add(ex)
    fit = vc.fit()
    assert fit is not None and fit.rejected == 4 and fit.exchanges == 26
    assert fit.rate == pytest.approx(1.01, abs=3e-4)
    assert fit.median_rtt_s < 0.002
    # without the rejection the same exchanges give a fit 75 ms off at these points
    loose = VehicleClock(reject_factor=1e9)
    for k, ex in enumerate(exs):
        if k % 7 == 3:
            ex = TimesyncExchange(ex.t_send_s, ex.t_vehicle_s, ex.t_recv_s + 0.15)
        loose.add(ex)
    bad = loose.fit()
    assert bad is not None and bad.rejected == 0 and bad.uncertainty_s > fit.uncertainty_s


def test_before_the_exchanges_span_enough_the_rate_is_one_and_the_offset_recent() -> None:
    vc = VehicleClock(min_rate_span_s=0.5)
    assert vc.fit() is None
    for ex in exchanges(0.95, 3.0, 3, 0.1):
        vc.add(ex)
    fit = vc.fit()
    assert fit is not None and not fit.rate_known and fit.rate == 1.0
    t = 1000.2
    assert fit.to_vehicle(t) == pytest.approx(3.0 + 0.95 * t, abs=0.01)


def test_a_reboot_starts_afresh_and_the_window_is_bounded() -> None:
    vc = VehicleClock(window=10)
    for ex in exchanges(1.0, -990.0, 25, 0.1):
        vc.add(ex)
    assert len(vc) == 10 and vc.total == 25
    vc.add(TimesyncExchange(1010.0, 0.5, 1010.001))  # the vehicle's clock went back: reboot
    assert len(vc) == 1 and vc.resets == 1
    fit = vc.fit()
    assert fit is not None and fit.to_vehicle(1010.0005) == pytest.approx(0.5)
    # exchanges older than max_age_s are left out
    assert VehicleClock(max_age_s=1.0).fit(2000.0) is None


def test_bad_options_are_refused_naming_them() -> None:
    with pytest.raises(TimesyncError, match="window"):
        VehicleClock(window=1)
    with pytest.raises(TimesyncError, match="reject_factor"):
        VehicleClock(reject_factor=0.5)
    with pytest.raises(TimesyncError, match="slow_interval_s"):
        LinkClock(1, slow_interval_s=0.0)


def test_link_clock_answers_timesync_and_ping_requests_as_the_protocols_say() -> None:
    lc = LinkClock(target_system=10)
    ts_req = wire(pk.build_timesync(0, 4_060_000_000), pk.LinkHeader(10, 1, 5))
    (reply,) = lc.handle(ts_req, 1797.5)
    got = pk.parse_timesync(wire(reply, CLIENT))
    assert (got.tc1_ns, got.ts1_ns) == (1_797_500_000_000, 4_060_000_000)
    ping = wire(pk.build_ping(4_160_000, 3), pk.LinkHeader(10, 1, 6))
    (answer,) = lc.handle(ping, 1797.6)
    assert pk.parse_ping(wire(answer, CLIENT)) == pk.Ping(4_160_000, 3, 10, 1)
    # answers are not answered; another system's requests are not ours to answer
    assert lc.handle(wire(pk.build_ping(1, 1, 245, 191), pk.LinkHeader(10, 1, 7)), 1797.7) == []
    assert lc.handle(wire(pk.build_timesync(0, 5), pk.LinkHeader(3, 1, 0)), 1797.7) == []
    assert (lc.counters.timesync_answered, lc.counters.pings_answered) == (1, 1)
    # a reply that matches no request of ours is counted, not fitted
    lc.handle(wire(pk.build_timesync(99, 12345), pk.LinkHeader(10, 1, 8)), 1797.8)
    assert lc.counters.stray_replies == 1 and lc.fit(1797.8) is None


def test_link_clock_fits_the_simulated_vehicles_drifting_clock() -> None:
    """The simulated autopilot's clock runs at 0.95: the fit finds it from our requests."""
    now = 500.0
    px4 = SimulatedPX4(VehicleConfig(clock_rate=0.95), now)
    lc = LinkClock(target_system=1)
    to_us: list[pk.Message] = []
    timesync_requests = pings = 0
    for _ in range(300):  # 6 s at 50 Hz
        now += 0.02
        for m in px4.tick(now):
            kind = m.get_type()
            timesync_requests += kind == "TIMESYNC" and m.tc1 == 0
            pings += kind == "PING"
            to_us.append(wire(m, VEHICLE))
        for m in to_us:
            for answer in lc.handle(m, now + 0.0005):
                for r in px4.handle(wire(answer, CLIENT), now + 0.001):
                    lc.handle(wire(r, VEHICLE), now + 0.0015)
        to_us.clear()
        for req in lc.tick(now):
            for r in px4.handle(wire(req, CLIENT), now + 0.0005):
                lc.handle(wire(r, VEHICLE), now + 0.001)
    fit = lc.fit(now)
    assert fit is not None and fit.rate_known
    assert fit.rate == pytest.approx(0.95, abs=1e-4)
    assert fit.to_vehicle(now) == pytest.approx(px4.vehicle_time_s(now), abs=1e-3)
    # a LOCAL_POSITION_NED's time_boot_ms maps back to when it was sent
    assert fit.to_local(px4.time_boot_ms(now) / 1000.0) == pytest.approx(now, abs=2e-3)
    # the vehicle asked as PX4 does (10 Hz TIMESYNC, 1 Hz PING) and was answered every time
    assert timesync_requests == pytest.approx(60, abs=2) and pings == pytest.approx(6, abs=1)
    assert lc.counters.timesync_answered == timesync_requests
    assert lc.counters.pings_answered == pings
    assert len(px4.timesync_replies) == timesync_requests
    # our own requests: fast first, then slower (20 at 0.1 s, then every 0.5 s)
    assert 20 + 6 <= lc.counters.requests_sent <= 20 + 10
    assert lc.counters.replies == lc.counters.requests_sent
