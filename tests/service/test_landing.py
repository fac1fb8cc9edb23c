"""The certified landing after an abort in 3-D: from the stop's rest pose straight down to the
landing altitude, certified, sampled agent by agent with the onboard evaluator."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.evaluator import evaluate
from firmware_sim.stop import plan_stop, stop_pose
from service.errors import ScenarioError
from service.landing import (
    LANDING_PHASE,
    MIN_BOX_EDGE_M,
    landing_geometry,
    landing_plan,
)
from service.pipeline import plan_scenario, plan_to_document
from service.planner import Plan
from service.scenario import load_scenario
from tests.service.scenarios import example, paper

CASE_3D = "paper_case_study_3d"
SAMPLES = 201
"""Evaluator samples over a landing (plus its two ends)."""
LEG_2_PEAK_S = 3.5
"""Leg 2 runs from 2.5 s for 2 s on a cycloid: its peak speed is at its middle."""
PASSAGE_S = 3.1
"""Early in leg 2: the contracted swarm brakes to rest beside obstacle O1 (x in [2.5, 6] m)."""
ABORTS_S = {"start": 0.0, "leg 2 peak": LEG_2_PEAK_S, "passage": PASSAGE_S, "after end": 100.0}


@pytest.fixture(scope="module")
def first() -> Plan:
    p = plan_scenario(example(CASE_3D))
    assert p.certificate.ok
    return p


def _flight(p: Plan) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's position along a plan (onboard scalar evaluator): t s (K,), x m (K, N, 3)."""
    m = p.motion_map
    t = np.linspace(0.0, m.duration_s, SAMPLES)
    X = p.scenario.positions
    x = np.array([[evaluate(m, float(tk), tuple(Xi))[0] for Xi in X] for tk in t])
    return t, x


def _excess_m(p: Plan, landing: Plan) -> float:
    """How far above floor + clearance the lowest agent may end: the tightened reference box's
    lower face lies S_z x (its half edge + the lowest agent's reference offset) below it."""
    X = p.scenario.positions
    cz = float(p.scenario.start.center[2])
    s_z = landing.motion_map.final_pose.scale[2]
    half = float(landing.scenario.start.size[2]) / 2.0
    return s_z * (half + float(np.min(X[:, 2] - cz)))


@pytest.mark.parametrize("when", list(ABORTS_S))
def test_an_abort_lands_straight_down_certified_to_the_clearance(first, when) -> None:
    t_h = ABORTS_S[when]
    m0 = first.motion_map
    landing = landing_plan(first, t_h)
    m = landing.motion_map
    cert = landing.certificate
    assert cert.ok, [v.message() for v in cert.violations]
    rest = m0.final_pose if t_h >= m0.duration_s else stop_pose(m0, t_h)
    if when == "passage":
        assert 2.5 < rest.center[0] < 6.0 and rest.scale[:2] == (0.5, 0.45)
    # the first pose is the rest pose exactly; the last differs in its centre's z only
    assert m.initial_pose == rest
    fin = m.final_pose
    assert fin.center[:2] == rest.center[:2]
    assert (fin.yaw_rad, fin.scale) == (rest.yaw_rad, rest.scale)
    assert fin.center[2] < rest.center[2]
    assert (m.reference_center, m.reference_yaw_rad) == (m0.reference_center, m0.reference_yaw_rad)
    assert [ph.name for ph in landing.phases] == [LANDING_PHASE]
    assert [ph.timing for ph in landing.phases] == ["minimum"]
    assert landing.stop is not None and m.phases[0].brake_s2 > 0.0
    # every agent, sampled onboard, flies vertically from where the stop left it
    X = first.scenario.positions
    stop = plan_stop(m0, t_h)
    _, x = _flight(landing)
    for i, Xi in enumerate(X):
        x_rest = stop.setpoint(m0, max(stop.t_rest_s, m0.duration_s + 1.0), tuple(Xi))[0]
        assert np.allclose(x[0, i], x_rest, rtol=0.0, atol=1e-12)
        assert np.max(np.abs(x[:, i, :2] - np.asarray(x_rest[:2]))) <= 1e-9
        assert np.all(np.diff(x[:, i, 2]) <= 1e-12)  # down only
    # the lowest agent ends at the floor (domain z from 0 m) + radius + tracking budget
    floor, clearance = 0.0, first.scenario.inflation_m
    assert clearance == pytest.approx(0.04 + 0.05, abs=1e-15)
    lowest = float(np.min(x[-1, :, 2]))
    excess = _excess_m(first, landing)
    assert 0.0 < excess <= MIN_BOX_EDGE_M / 2.0 * max(1.0, fin.scale[2]) + 1e-12
    assert lowest == pytest.approx(floor + clearance + excess, abs=1e-9)
    assert lowest - (floor + clearance) <= 1.01e-6
    # the certificate's domain margin is the floor's, and what it proves (>= 0)
    assert cert.min_domain_clearance_m is not None
    assert 0.0 <= cert.min_domain_clearance_m < 1e-9


def test_the_landing_geometry_reports_the_lowest_agent(first) -> None:
    g = landing_geometry(first, LEG_2_PEAK_S)
    assert g.floor_m == 0.0 and g.clearance_m == first.scenario.inflation_m
    assert g.lowest_rest_z_m == 5.0  # the case study's agents fly at the box's centre height
    assert g.lowest_landed_z_m == pytest.approx(g.floor_m + g.clearance_m, abs=1.01e-6)
    assert g.lowest_landed_z_m >= g.floor_m + g.clearance_m
    # the reference box is tightened vertically only: the agents form a flat layer
    assert g.reference["center"] == [0.0, 0.0, 5.0] and g.reference["size"][:2] == [2.0, 2.0]
    assert g.reference["size"][2] == MIN_BOX_EDGE_M


def test_a_raised_floor_and_a_larger_clearance_land_higher() -> None:
    raw = example(CASE_3D)
    raw["domain"]["z_range"] = [2.0, 20.0]
    p = plan_scenario(raw)
    assert p.certificate.ok
    landing = landing_plan(p, LEG_2_PEAK_S, clearance_m=0.5)
    assert landing.certificate.ok, [v.message() for v in landing.certificate.violations]
    _, x = _flight(landing)
    lowest = float(np.min(x[-1, :, 2]))
    assert lowest == pytest.approx(2.0 + 0.5 + _excess_m(p, landing), abs=1e-9)


def test_the_landing_of_a_plan_document_is_the_landing_of_the_plan(first) -> None:
    doc = plan_to_document(first)
    a = landing_plan(first, LEG_2_PEAK_S)
    b = landing_plan(doc, LEG_2_PEAK_S)
    assert b.certificate.ok
    assert b.motion_map.to_dict() == a.motion_map.to_dict()
    # the landing's own scenario loads again without any resolver, to the same poses
    again = load_scenario(a.scenario.document)
    assert again.initial_pose == a.motion_map.initial_pose
    assert np.array_equal(again.positions, first.scenario.positions)


def _with_obstacle_below(z_range: list[float]) -> Plan:
    """The 3-D case study with a prism under its start box (the original plan flies above it)."""
    raw = example(CASE_3D)
    raw["obstacles"].append(
        {
            "name": "under",
            "polygon": [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]],
            "z_range": z_range,
        }
    )
    p = plan_scenario(raw)
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    return p


def test_an_obstacle_below_the_rest_pose_makes_the_landing_uncertified_naming_it() -> None:
    p = _with_obstacle_below([1.0, 3.0])  # the landed swarm would be under it; the descent is not
    landing = landing_plan(p, 0.0)
    cert = landing.certificate
    assert not cert.ok
    obstacle = [v for v in cert.violations if v.constraint == "obstacle"]
    assert obstacle and "under" in obstacle[0].binding
    assert "under" in obstacle[0].message()
    # elsewhere on the route nothing is below: the landing is certified
    assert landing_plan(p, 100.0).certificate.ok


def test_an_obstacle_on_the_floor_below_the_rest_pose_is_refused_naming_t_h() -> None:
    p = _with_obstacle_below([0.0, 3.0])  # the landed box itself would meet it
    with pytest.raises(ScenarioError) as e:
        landing_plan(p, 0.0)
    assert [r.field for r in e.value.reasons] == ["t_h"]
    assert "'under'" in e.value.reasons[0].message


def test_a_2d_fleet_holds_after_an_abort() -> None:
    p = plan_scenario(paper())
    with pytest.raises(ScenarioError) as e:
        landing_plan(p, LEG_2_PEAK_S)
    assert [r.field for r in e.value.reasons] == ["dim"]


def test_a_landed_fleet_is_already_down(first) -> None:
    landing = landing_plan(first, LEG_2_PEAK_S)
    end = landing.motion_map.duration_s
    for t_h in (end, end + 1.0):
        with pytest.raises(ScenarioError) as e:
            landing_plan(landing, t_h)
        assert [r.field for r in e.value.reasons] == ["t_h"]
        assert "already down" in e.value.reasons[0].message


def test_a_negative_clearance_is_refused_naming_it(first) -> None:
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ScenarioError) as e:
            landing_plan(first, 0.0, clearance_m=bad)
        assert [r.field for r in e.value.reasons] == ["clearance_m"]


def test_a_clearance_below_the_inflation_over_a_domain_floor_is_refused_naming_t_h(first) -> None:
    with pytest.raises(ScenarioError) as e:
        landing_plan(first, 0.0, clearance_m=first.scenario.inflation_m - 0.01)
    assert [r.field for r in e.value.reasons] == ["t_h"]
    assert "not inside the domain" in e.value.reasons[0].message


def test_without_a_domain_the_floor_is_0_m() -> None:
    raw = example(CASE_3D)
    del raw["domain"]
    p = plan_scenario(raw)
    landing = landing_plan(p, LEG_2_PEAK_S)
    assert landing.certificate.ok
    assert landing.certificate.min_domain_clearance_m is None  # nothing to prove it against
    _, x = _flight(landing)
    lowest = float(np.min(x[-1, :, 2]))
    assert lowest == pytest.approx(p.scenario.inflation_m + _excess_m(p, landing), abs=1e-9)
