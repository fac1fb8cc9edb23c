"""The tracking calibration's arithmetic (:mod:`service.tracking_calibration`): samples to points,
a level's figures and budget, and the budgets table a profile keeps."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim import wire
from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS, GRAVITY_MPS2, limits_cover
from service.tracking_calibration import (
    CalibrationError,
    budget_table,
    level_summary,
    plan_tilt_deg,
    quantile,
    round_up,
    tracking_points,
)

T0 = 1_800_000_000.0


def sample(aid: str, t: float, err: float, acc=(0.0, 0.0, 0.0), state="flying", vel=(0, 0, 0)):
    """A 3-D telemetry sample at mission time t (s) with tracking error err (m)."""
    return wire.TelemetrySample(
        agent_id=aid,
        t_unix_s=T0 + t,
        mission_id="m",
        plan_version=1,
        state=state,
        position=(err, 0.0, 5.0),
        velocity=(0.0, 0.0, 0.0),
        command=(0.0, 0.0, 9.8),
        command_N=9.8,
        command_kind="thrust",
        setpoint_position=(0.0, 0.0, 5.0),
        setpoint_velocity=tuple(float(v) for v in vel),
        setpoint_acceleration=tuple(float(a) for a in acc),
        tracking_error_m=err,
    )


def test_the_plan_tilt_is_the_thrust_direction_the_acceleration_needs() -> None:
    assert plan_tilt_deg((0.0, 0.0, 0.0)) == 0.0
    assert plan_tilt_deg((GRAVITY_MPS2, 0.0, 0.0)) == pytest.approx(45.0)
    assert plan_tilt_deg((0.0, 3.0, 0.0)) == pytest.approx(math.degrees(math.atan(3.0 / 9.80665)))
    assert plan_tilt_deg((1.0, 0.0, -GRAVITY_MPS2)) == 90.0  # falling faster than g


def test_points_keep_flying_samples_in_time_order_with_jerk_from_consecutive_ones() -> None:
    samples = [
        sample("b", 0.2, 0.3, acc=(1.0, 0.0, 0.0)),
        sample("b", 0.1, 0.1, acc=(0.0, 0.0, 0.0)),
        sample("b", 0.9, 0.2, acc=(1.0, 0.0, 0.0)),  # 0.7 s after: a gap, no jerk
        sample("a", -1.0, 0.5, state="waiting"),  # not flying: left out
        sample("a", 0.0, 0.05),
    ]
    pts = tracking_points(samples, T0)
    assert [(p.agent_id, round(p.t_s, 6)) for p in pts] == [
        ("a", 0.0),
        ("b", 0.1),
        ("b", 0.2),
        ("b", 0.9),
    ]
    assert pts[0].jerk_mps3 is None and pts[1].jerk_mps3 is None
    assert pts[2].jerk_mps3 == pytest.approx(10.0, rel=1e-4)  # 1 m/s^2 in 0.1 s (epoch-s dust)
    assert pts[3].jerk_mps3 is None
    assert pts[2].acc_xy_mps2 == 1.0 and pts[2].error_m == 0.3


def test_a_level_s_budget_is_its_worst_error_with_the_margin_rounded_up() -> None:
    pts = tracking_points(
        [sample("a", 0.1 * k, 0.01 * k, acc=(0.1 * k, 0, 0)) for k in range(50)], T0
    )
    s = level_summary(pts, margin=0.25, step_m=0.05)
    assert s["error_m"]["worst"] == pytest.approx(0.49)
    assert s["budget_m"] == 0.65  # 0.49 x 1.25 = 0.6125, up to 0.65
    assert s["worst_at"]["agent_id"] == "a" and s["worst_at"]["t_s"] == pytest.approx(4.9)
    assert s["plan_peak"]["acc_xy_mps2"] == pytest.approx(4.9)
    assert sum(b["samples"] for b in s["by_acc_xy_mps2"]) == 50
    assert sum(b["samples"] for b in s["by_tilt_deg"]) == 50
    assert sum(b["samples"] for b in s["by_jerk_mps3"]) == 49  # the first has none
    assert sum(b["samples"] for b in s["by_speed_mps"]) == 50


def test_no_flying_sample_or_a_bad_margin_is_refused() -> None:
    with pytest.raises(CalibrationError, match="no flying samples"):
        level_summary([], margin=0.25)
    pts = tracking_points([sample("a", 0.0, 0.1)], T0)
    for bad in (-0.1, math.nan):
        with pytest.raises(CalibrationError, match="margin"):
            level_summary(pts, margin=bad)


@settings(max_examples=80, deadline=None)
@given(
    errors=st.lists(st.floats(0.0, 5.0), min_size=1, max_size=40),
    margin=st.floats(0.0, 1.0),
    step=st.sampled_from([0.01, 0.05, 0.1]),
)
def test_the_budget_covers_every_measured_error_with_its_margin(errors, margin, step) -> None:
    pts = tracking_points([sample("a", 0.05 * k, e) for k, e in enumerate(errors)], T0)
    s = level_summary(pts, margin=margin, step_m=step)
    assert s["budget_m"] >= max(errors) * (1 + margin) - 1e-9
    assert s["budget_m"] < max(errors) * (1 + margin) + step + 1e-9
    assert s["error_m"]["median"] <= s["error_m"]["p95"] <= s["error_m"]["p99"] <= max(errors)


@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(st.floats(-10, 10), min_size=1, max_size=30),
    q=st.floats(0.0, 1.0),
)
def test_a_quantile_lies_between_the_order_statistics(values, q) -> None:
    v = quantile(values, q)
    assert min(values) - 1e-9 <= v <= max(values) + 1e-9
    assert quantile(values, 0.0) == min(values) and quantile(values, 1.0) == max(values)


def test_round_up_is_clean_and_never_below() -> None:
    assert round_up(0.6125, 0.05) == 0.65
    assert round_up(0.65, 0.05) == 0.65
    assert round_up(0.15000000000000002, 0.05) == 0.15  # float dust (0.1 + 0.05) is not a step
    assert round_up(1.0000001, 0.05) == 1.05


LIMITS = st.fixed_dictionaries({k: st.sampled_from([1.0, 2.0, 3.0]) for k in BUDGET_LIMIT_KEYS})


@settings(max_examples=80, deadline=None)
@given(levels=st.lists(st.tuples(LIMITS, st.floats(0.0, 3.0)), min_size=1, max_size=5))
def test_the_table_never_gives_a_level_less_than_a_level_it_contains(levels) -> None:
    named = [(f"l{k}", lim, b) for k, (lim, b) in enumerate(levels)]
    table = budget_table(named)
    assert len(table) == len(named)
    assert [e["tracking_error_m"] for e in table] == sorted(e["tracking_error_m"] for e in table)
    by_name = {e["level"]: e for e in table}
    for name, lim, b in named:
        mine = by_name[name]["tracking_error_m"]
        assert mine >= b
        for _other, lim2, b2 in named:
            if limits_cover(lim, lim2):
                assert mine >= b2  # a plan within gentler limits needs no more than measured


def test_limits_cover_needs_every_key_within() -> None:
    outer = {k: 2.0 for k in BUDGET_LIMIT_KEYS}
    assert limits_cover(outer, {k: 1.0 for k in BUDGET_LIMIT_KEYS})
    assert limits_cover(outer, outer)
    assert not limits_cover(outer, {**outer, "max_tilt_deg": 2.5})
    partial = dict(outer)
    del partial["max_speed_xy_mps"]
    assert not limits_cover(outer, partial)  # unbounded speed is not within 2 m/s
    assert limits_cover(partial, outer)  # a bound outer does not set bounds nothing
