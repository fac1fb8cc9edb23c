"""The NTP-style clock estimator: offset, the asymmetric-delay bound, min-RTT selection, ageing,
refresh, and the flight rule (no estimate, or one beyond the bound, does not fly)."""

from __future__ import annotations

from dataclasses import replace

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.clock import (
    DEFAULT_MAX_OFFSET_S,
    ClockEstimate,
    ClockEstimator,
    ClockSample,
    ClockSampleError,
    clock_refusal,
)


def exchange(t_send: float, true_offset: float, up_s: float, down_s: float) -> ClockSample:
    """An exchange at agent time t_send whose request takes up_s and answer down_s (s)."""
    t_server = t_send + up_s + true_offset
    return ClockSample(t_send, t_server, t_send + up_s + down_s)


def test_a_symmetric_exchange_gives_the_offset_exactly() -> None:
    s = exchange(100.0, 0.25, 0.003, 0.003)
    assert s.rtt_s == pytest.approx(0.006)
    assert s.offset_s == pytest.approx(0.25)
    est = ClockEstimator()
    est.add(s)
    e = est.estimate(100.006)
    assert e is not None and e.offset_s == pytest.approx(0.25)
    assert e.uncertainty_s == pytest.approx(0.003)
    assert e.server_time(200.0) == pytest.approx(200.25)


@given(
    true_offset=st.floats(-5.0, 5.0),
    up=st.floats(0.0, 0.2),
    down=st.floats(0.0, 0.2),
)
def test_whatever_the_asymmetry_the_truth_lies_within_half_the_round_trip(
    true_offset: float, up: float, down: float
) -> None:
    s = exchange(1000.0, true_offset, up, down)
    assert abs(s.offset_s - true_offset) <= s.rtt_s / 2 + 1e-9
    # the worst case, all of the trip one way, meets the bound
    if down == 0.0:
        assert abs(s.offset_s - true_offset) == pytest.approx(s.rtt_s / 2, abs=1e-9)


def test_the_shortest_round_trip_wins_within_the_window() -> None:
    est = ClockEstimator(window=3, max_drift=0.0)
    est.add(exchange(10.0, 0.010, 0.040, 0.002))  # slow and lopsided: 19 ms off
    est.add(exchange(11.0, 0.010, 0.001, 0.001))  # fast: exact
    est.add(exchange(12.0, 0.010, 0.002, 0.030))
    e = est.estimate(12.1)
    assert e is not None
    assert e.rtt_s == pytest.approx(0.002) and e.offset_s == pytest.approx(0.010)
    assert e.measured_local_s == pytest.approx(11.002)
    # the window slides: once the fast one is pushed out, the best of the rest is used
    est.add(exchange(13.0, 0.010, 0.020, 0.020))
    est.add(exchange(14.0, 0.010, 0.015, 0.015))
    e = est.estimate(14.1)
    assert e is not None and e.rtt_s == pytest.approx(0.030)


def test_an_estimate_grows_uncertain_with_age_and_expires() -> None:
    est = ClockEstimator(max_drift=1e-4, max_age_s=60.0)
    est.add(exchange(0.0, 0.0, 0.001, 0.001))
    assert est.estimate(0.002).uncertainty_s == pytest.approx(0.001)
    assert est.estimate(50.002).uncertainty_s == pytest.approx(0.001 + 50 * 1e-4)
    assert est.estimate(61.0) is None
    assert ClockEstimator().estimate(0.0) is None


def test_refresh_is_due_at_start_and_every_refresh_s() -> None:
    est = ClockEstimator(refresh_s=2.0)
    assert est.due(0.0)
    est.attempted(0.0)
    assert not est.due(1.9)
    assert est.due(2.0)


def test_bad_readings_are_refused_naming_the_field() -> None:
    with pytest.raises(ClockSampleError, match="t_recv_local_s"):
        ClockSample(10.0, 5.0, 9.0)  # the agent's clock went backwards
    with pytest.raises(ClockSampleError, match="t_server_s"):
        ClockSample(10.0, float("nan"), 10.1)
    with pytest.raises(ClockSampleError, match="window"):
        ClockEstimator(window=0)


def test_the_flight_rule_refuses_no_estimate_a_large_offset_or_a_large_uncertainty() -> None:
    assert "unknown" in clock_refusal(None)
    assert clock_refusal(ClockEstimate(0.019, 0.001)) is None
    assert "+250.0 ms" in clock_refusal(ClockEstimate(0.25, 0.001))
    assert "-250.0 ms" in clock_refusal(ClockEstimate(-0.25, 0.001))
    assert "uncertainty" in clock_refusal(ClockEstimate(0.0, 0.030))
    assert clock_refusal(ClockEstimate(0.25, 0.001), max_offset_s=0.3) is None
    assert DEFAULT_MAX_OFFSET_S == 0.020


def test_a_flying_clock_is_slewed_towards_a_new_estimate_never_stepped() -> None:
    from firmware_sim.clock import SLEW_RATE, slewed

    flown = ClockEstimate(offset_s=0.000, uncertainty_s=0.001)
    new = ClockEstimate(offset_s=0.012, uncertainty_s=0.002)
    # 20 ms later: 20 us of the 12 ms gap closed; the uncertainty says what is left
    step = slewed(flown, new, 0.02)
    assert step.offset_s == pytest.approx(SLEW_RATE * 0.02)
    assert step.uncertainty_s == pytest.approx(0.002 + 0.012 - SLEW_RATE * 0.02)
    # tick by tick it closes at SLEW_RATE and then follows the estimate exactly
    offsets, clock = [], flown
    for _ in range(round(0.012 / (SLEW_RATE * 0.02)) + 10):  # 12 ms closed, then some
        clock = slewed(clock, new, 0.02)
        offsets.append(clock.offset_s)
    assert max(abs(b - a) for a, b in zip([0.0, *offsets], offsets, strict=False)) <= (
        SLEW_RATE * 0.02 + 1e-15
    )
    assert clock == new
    # a gap within one step is taken at once; no estimate keeps the one flown; none flown yet
    # takes the estimate as it is
    small = 0.5 * SLEW_RATE * 0.02
    assert slewed(flown, replace(new, offset_s=small), 0.02).offset_s == small
    assert slewed(flown, None, 0.02) is flown
    assert slewed(None, new, 0.02) is new
