"""Timing reproduces the paper's table, and minimum time is tight against the limits."""

import math

import pytest

from service.pipeline import plan_scenario
from tests.service.scenarios import example, paper

# (T, paper's peak coefficient f * T^2 in N s^2) per phase, section III / digest table
PAPER = [(1.0, 0.9341), (1.5, 2.5875), (2.0, 6.5345), (2.0, 6.7672)]


def test_paper_table_total_and_peak_forces_within_0_1_percent() -> None:
    p = plan_scenario(paper())
    assert p.motion_map.duration_s == pytest.approx(6.5, abs=1e-12)
    for fig, ph, (T, coeff) in zip(p.certificate.phases, p.motion_map.phases, PAPER, strict=True):
        assert ph.duration_s == T
        assert fig.peak_force_N * T**2 == pytest.approx(coeff, rel=1e-3)
    # the contraction's peak belongs to a corner agent (|X| = |Y| = 1)
    corner = p.scenario.positions[p.certificate.phases[0].binding_agent]
    assert abs(corner[0]) == pytest.approx(1.0) and abs(corner[1]) == pytest.approx(1.0)
    assert p.certificate.ok


def test_fastest_variant_is_tight_against_2_newtons_and_at_most_5_47_s() -> None:
    p = plan_scenario(example("paper_case_study_fastest"))
    assert p.certificate.ok
    assert p.motion_map.duration_s <= 5.47
    for fig in p.certificate.phases:
        assert 0.99 * 2.0 <= fig.peak_force_N <= 2.0
    derived = [0.6834, 1.1374, 1.8076, 1.8395]  # the digest's shortest durations
    for ph, T in zip(p.motion_map.phases, derived, strict=True):
        assert ph.duration_s == pytest.approx(T, rel=5e-4)


def test_cycloid_translation_closed_form() -> None:
    from tests.service.scenarios import small_2d

    p = plan_scenario(small_2d())
    # T = sqrt(2 pi m l / f) for a cycloid translation of length l
    T = math.sqrt(2 * math.pi * 0.5 * 5.0 / 3.0)
    assert p.phases[0].min_duration_s == pytest.approx(T, rel=1e-9)


def test_3d_example_meets_thrust_bounds_tightly() -> None:
    p = plan_scenario(example("quadcopter_gap_3d"))
    assert p.certificate.ok
    lim = p.scenario.limits
    for fig in p.certificate.phases:
        assert fig.peak_thrust_N <= lim.max_thrust_N
        assert fig.min_thrust_N >= lim.min_thrust_N
    # every minimum-time phase is bound by a thrust limit or the tilt limit within 1 %
    tilt = math.degrees(lim.max_tilt_rad)
    assert tilt == pytest.approx(45.0)  # the default: PX4's MPC_TILTMAX_AIR
    for fig in p.certificate.phases:
        assert fig.max_tilt_deg <= tilt + 1e-9
        assert (
            fig.peak_thrust_N >= 0.99 * lim.max_thrust_N
            or fig.min_thrust_N <= 1.01 * lim.min_thrust_N
            or fig.max_tilt_deg >= 0.99 * tilt
        )


def test_a_larger_tilt_limit_gives_a_faster_3d_plan() -> None:
    raw = example("quadcopter_gap_3d")
    slow = plan_scenario(raw).motion_map.duration_s
    raw["limits"]["max_tilt_deg"] = 70.0
    fast = plan_scenario(raw)
    assert fast.certificate.ok and fast.motion_map.duration_s < slow
