"""The stop certificate: brake rates, worst stopping time and distance, on the case study.

The figures are checked against the closed forms of a translation and, on the paper's case
study and the 3-D gap, by brute force over every agent at fine steps.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from firmware_sim.motion_map import MotionMap
from firmware_sim.stop import BRAKE, plan_stop
from service.errors import ScenarioError
from service.planner import Plan, plan
from service.scenario import GRAVITY_MPS2, load_scenario
from service.stop_certificate import (
    BACKOFFS,
    BRAKE_HEADROOM,
    Actuators,
    brake_rate,
    phase_stop,
    prove_brake,
    stop_figures,
)
from tests.strategies import brute_force_scenarios

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _plan(name: str, brakes: bool = True) -> Plan:
    return plan(load_scenario(json.loads((EXAMPLES / name).read_text())), brakes=brakes)


@pytest.fixture(scope="module")
def case_study() -> Plan:
    return _plan("paper_case_study.json")


def test_the_case_study_gets_a_proven_brake_in_every_phase(case_study: Plan) -> None:
    fig = case_study.stop
    assert fig is not None and fig.ok
    m = case_study.motion_map
    assert m.has_brakes and m.to_dict()["version"] == 2
    assert MotionMap.from_dict(json.loads(json.dumps(m.to_dict()))) == m
    # leg 2 is a translation of 5.2 m: a = -beta P1 at the corner (-beta, 0), so the largest
    # brake rate is (F / m) / 5.2 m = 1.923 / s^2, less the first back-off that proves
    beta = m.phases[2].brake_s2
    # leg 2 is a pure translation of 5.2 m: the full rate is 2 N / 0.2 kg / 5.2 m, the map
    # carries BRAKE_HEADROOM of it
    assert beta == pytest.approx(BRAKE_HEADROOM * 10.0 / 5.2 * (1.0 - BACKOFFS[0]), rel=1e-6)
    print(
        f"\ncase study: worst stopping time {fig.worst_stop_time_s:.4f} s (phase "
        f"{fig.worst_stop_time_phase}), worst stopping distance {fig.worst_stop_distance_m:.4f} m "
        f"(phase {fig.worst_stop_distance_phase}); brakes "
        + ", ".join(f"{ph.brake_s2:.4f}" for ph in m.phases)
        + " 1/s^2"
    )
    # leg 2's bounds in closed form: R = 2 / T = 1 / s, T_b <= 2 R / beta, the path travelled
    # <= 5.2 m x 2 R^2 / (3 beta), unless finishing the phase is longer
    leg2 = fig.phases[2]
    assert leg2.worst_stop_time_s >= 2.0 / beta
    assert leg2.worst_stop_distance_m >= 5.2 * 2.0 / (3.0 * beta) * (1 - 1e-9)
    assert fig.worst_stop_time_s == max(p.worst_stop_time_s for p in fig.phases)
    assert fig.worst_stop_distance_m == max(p.worst_stop_distance_m for p in fig.phases)


def test_a_pause_at_the_peak_of_leg_2_stops_every_agent_within_the_limits(
    case_study: Plan,
) -> None:
    m, X = case_study.motion_map, case_study.scenario.positions
    fig = case_study.stop
    assert fig is not None
    t_h = 2.5 + 1.0  # mid leg 2: peak speed 5.2 m/s
    stop = plan_stop(m, t_h)
    assert stop.kind == BRAKE and stop.phase == 2
    t = t_h + np.linspace(0.0, 1.0, 2001) * stop.duration_s
    x, v, a = stop.state(m, t).apply(X)
    force = case_study.scenario.mass_kg * np.linalg.norm(a, axis=-1)
    assert force.max() <= case_study.scenario.limits.max_force_N
    # and uses them, less the headroom left for the vehicle's feedback
    assert force.max() > 0.99 * BRAKE_HEADROOM * case_study.scenario.limits.max_force_N
    assert np.abs(v[-1]).max() == 0.0
    travelled = np.linalg.norm(np.diff(x, axis=0), axis=-1).sum(axis=0)
    assert travelled.max() <= fig.worst_stop_distance_m
    assert stop.duration_s <= fig.worst_stop_time_s


def test_without_brakes_every_stop_finishes_its_phase() -> None:
    p = _plan("paper_case_study.json", brakes=False)
    assert p.stop is not None and p.stop.ok
    assert not p.motion_map.has_brakes and p.motion_map.to_dict()["version"] == 1
    # the worst stop is a whole phase: the longest (2 s), and the longest path (leg 3)
    assert p.stop.worst_stop_time_s == pytest.approx(2.0)
    assert p.stop.worst_stop_distance_m >= math.hypot(2.0, 5.0)


def test_3d_brakes_keep_thrust_and_tilt_by_brute_force() -> None:
    p = _plan("quadcopter_gap_3d.json")
    fig = p.stop
    assert fig is not None and fig.ok
    m, X, sc = p.motion_map, p.scenario.positions, p.scenario
    lim, mass = sc.limits, sc.mass_kg
    braked = 0
    for ph in m.phases:
        for f in np.linspace(0.05, 0.95, 7):
            stop = plan_stop(m, ph.t0_s + f * ph.duration_s)
            assert stop.duration_s <= fig.phases[stop.phase].worst_stop_time_s
            if stop.kind != BRAKE:
                continue
            braked += 1
            t = stop.t_h_s + np.linspace(0.0, 1.0, 401)[1:] * stop.duration_s
            _, _, a = stop.state(m, t).apply(X)
            w = a + np.array([0.0, 0.0, GRAVITY_MPS2])
            assert (mass * np.linalg.norm(w, axis=-1)).max() <= lim.max_thrust_N
            assert (mass * w[..., 2]).min() >= lim.min_thrust_N
            tilt = np.arctan2(np.linalg.norm(w[..., :2], axis=-1), w[..., 2])
            assert tilt.max() <= lim.max_tilt_rad
    assert braked > 0
    print(
        f"\n3-D gap: worst stopping time {fig.worst_stop_time_s:.4f} s, distance "
        f"{fig.worst_stop_distance_m:.4f} m"
    )


def test_a_brake_rate_above_the_certified_one_is_not_proven(case_study: Plan) -> None:
    m, sc = case_study.motion_map, case_study.scenario
    HX = sc.positions[case_study.stats.hull]
    act = Actuators.of(sc)
    beta = m.phases[2].brake_s2
    assert prove_brake(m, 2, HX, act, beta)[0]
    # 1% above the true limit (F/m)/5.2: a sample breaks the force limit
    assert not prove_brake(m, 2, HX, act, 10.0 / 5.2 * 1.01)[0]
    # a map whose stored brake is too strong is reported, not trusted
    strong = m.with_brakes(
        [ph.brake_s2 * (2.0 if k == 2 else 1.0) for k, ph in enumerate(m.phases)]
    )
    fig = stop_figures(sc, strong, case_study.stats)
    assert not fig.ok and not fig.phases[2].proven and fig.phases[1].proven


def test_a_phase_that_cannot_brake_gets_0_and_finishes() -> None:
    # with almost no force (1e-9 N) leg 2 could brake only below BRAKE_MIN_S2: no brake rate
    sc = load_scenario(json.loads((EXAMPLES / "paper_case_study.json").read_text()))
    m = _plan("paper_case_study.json", brakes=False).motion_map
    HX = sc.positions[sc.stats.hull]
    act = Actuators.of(sc)
    assert brake_rate(m, 2, HX, act)[0] > 0.0
    weak = Actuators(2, sc.mass_kg, type(sc.limits)(1e-9, None, None, None, 0.02, None, 0.0))
    assert brake_rate(m, 2, HX, weak)[0] == 0.0
    ps, _ = phase_stop(m, 2, HX, weak)
    assert ps.brake_s2 == 0.0 and ps.finish_from_tau == 0.0
    assert ps.worst_stop_time_s == pytest.approx(m.phases[2].duration_s)


def _feasible(act: Actuators, a: np.ndarray) -> bool:
    """Every limit at accelerations a (..., dim), m/s^2, checked directly."""
    lim, mass, g = act.limits, act.mass_kg, act.gravity_mps2
    if act.dim == 2:
        return bool((mass * np.linalg.norm(a, axis=-1)).max() <= lim.max_force_N)
    w = a + np.array([0.0, 0.0, g])
    tilt = np.linalg.norm(w[..., :2], axis=-1) - math.tan(lim.max_tilt_rad) * w[..., 2]
    return bool(
        (mass * np.linalg.norm(w, axis=-1)).max() <= lim.max_thrust_N
        and (mass * w[..., 2]).min() >= lim.min_thrust_N
        and tilt.max() <= 0.0
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_the_closed_form_search_finds_the_largest_feasible_brake_on_the_samples(dim: int) -> None:
    # against a plain bisection over beta of the four corners' direct check
    from service.scenario import Limits
    from service.stop_certificate import _largest_on_samples

    rng = np.random.default_rng(7)
    found = 0
    for _ in range(60):
        A1 = rng.normal(size=(9, 3, dim)) * rng.uniform(0.1, 5.0)
        A2 = rng.normal(size=(9, 3, dim)) * rng.uniform(0.0, 1.0)
        R2 = float(rng.uniform(0.1, 4.0))
        if dim == 2:
            limits = Limits(float(rng.uniform(1.0, 20.0)), None, None, None, 0.02, None, 0.0)
        else:
            up = float(rng.uniform(10.5, 40.0))
            tilt = math.radians(float(rng.uniform(20.0, 80.0)))
            limits = Limits(None, float(rng.uniform(0.0, 9.0)), up, tilt, 0.02, None, 0.0)
        act = Actuators(dim, 1.0, limits)

        def ok(beta: float, A1=A1, A2=A2, R2=R2, act=act) -> bool:
            corners = ((0.0, 0.0), (0.0, R2), (-beta, 0.0), (-beta, R2))
            return all(_feasible(act, sdd * A1 + sd2 * A2) for sdd, sd2 in corners)

        beta = _largest_on_samples(act, A1, A2, R2)
        if not ok(0.0):
            assert beta == 0.0
            continue
        found += 1
        assert ok(beta * (1 - 1e-9))
        assert not ok(beta * (1 + 1e-6) + 1e-12)
    assert found > 10


@settings(
    max_examples=15,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(raw=st.sampled_from([2, 3]).flatmap(lambda d: brute_force_scenarios(dim=d)), data=st.data())
def test_brakes_of_extreme_scenarios_keep_the_limits_at_every_agent(
    raw: dict, data: st.DataObject
) -> None:
    # near-degenerate swarms (flat to rounding: the hull's slack), tiny and huge durations and
    # coordinates: every agent, not only the extreme points, at fine steps of every brake
    try:
        p = plan(load_scenario(raw), brakes=True)
    except ScenarioError:
        event("refused by validation")
        return
    fig = p.stop
    assert fig is not None and fig.ok
    m, X, sc = p.motion_map, p.scenario.positions, p.scenario
    act = Actuators.of(sc)
    for ph in m.phases:
        t_h = ph.t0_s + data.draw(st.floats(0.0, 1.0)) * ph.duration_s
        stop = plan_stop(m, t_h)
        assert stop.duration_s <= fig.phases[stop.phase].worst_stop_time_s * (1 + 1e-12)
        event(f"stop: {stop.kind}")
        if stop.kind != BRAKE:
            continue
        t = stop.t_h_s + np.linspace(0.0, 1.0, 201)[1:] * stop.duration_s
        _, _, a = stop.state(m, t).apply(X)
        assert _excess(act, a) <= 1e-9


def _excess(act: Actuators, a: np.ndarray) -> float:
    """Largest excess of any limit at accelerations a (..., dim), relative to the limit."""
    lim, mass, g = act.limits, act.mass_kg, act.gravity_mps2
    if act.dim == 2:
        return float((mass * np.linalg.norm(a, axis=-1)).max() / lim.max_force_N - 1.0)
    w = a + np.array([0.0, 0.0, g])
    up = (mass * np.linalg.norm(w, axis=-1)).max() / lim.max_thrust_N - 1.0
    lo = (lim.min_thrust_N - (mass * w[..., 2]).min()) / lim.max_thrust_N
    tilt = np.linalg.norm(w[..., :2], axis=-1) - math.tan(lim.max_tilt_rad) * w[..., 2]
    return float(max(up, lo, tilt.max() / g))


def test_plans_carry_their_brakes_and_fleet_check_reproves_them() -> None:
    """The pipeline plans with brakes (map version 2, the document's stop figures); a stored
    brake edited to three times its certified rate is a `stop` violation, never trusted."""
    import copy

    from service.pipeline import certify_document, plan_document

    raw = json.loads(Path("examples/paper_case_study.json").read_text())
    doc = plan_document(raw)
    assert doc["motion_map"]["version"] == 2
    assert all(ph["brake_s2"] > 0 for ph in doc["motion_map"]["phases"])
    assert doc["stop"]["ok"] and 0 < doc["stop"]["worst_stop_time_s"] < 2.0
    assert certify_document(doc).ok
    edited = copy.deepcopy(doc)
    edited["motion_map"]["phases"][2]["brake_s2"] *= 3.0
    cert = certify_document(edited)
    assert not cert.ok
    assert [(v.constraint, v.phase) for v in cert.violations] == [("stop", 2)]
