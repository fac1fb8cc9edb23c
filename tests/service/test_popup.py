"""service.popup: the rest of a path against a pop-up obstacle, the stop's part of it, the
replan from rest; checked against brute force over the onboard evaluator's own setpoints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import affine_state
from firmware_sim.stop import plan_stop, stop_pose
from service.errors import ScenarioError
from service.planner import Plan, plan
from service.popup import assess, pose_at, replan_after_stop, stop_path_end_s
from service.route_planner import NoRouteError
from service.scenario import load_scenario

CASE_STUDY = Path(__file__).resolve().parents[2] / "examples" / "paper_case_study.json"
ACROSS_LEG_3 = {"name": "P1", "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]]}


@pytest.fixture(scope="module")
def case() -> Plan:
    return plan(load_scenario(json.loads(CASE_STUDY.read_text(encoding="utf-8"))), brakes=True)


def _flown_clearance(p: Plan, obstacle: dict, t0: float, t1: float) -> float:
    """Brute force: the least distance from any agent (its disc) to the obstacle, minus the
    tracking budget, over [t0, t1] at 1 ms steps of the map's own setpoints, m."""
    poly = shapely.Polygon(obstacle["polygon"])
    t = np.linspace(t0, t1, max(2, int((t1 - t0) / 1e-3) + 1))
    x, _, _ = affine_state(p.motion_map, t).apply(p.scenario.positions)
    pts = shapely.points(x.reshape(-1, 2))
    sc = p.scenario
    return float(np.min(shapely.distance(pts, poly))) - sc.inflation_m


def test_the_rest_of_leg_3_crosses_the_obstacle_and_the_proof_says_so(case: Plan) -> None:
    a = assess(case, [ACROSS_LEG_3], 4.7)
    assert not a.clear and a.closest_obstacle == "P1"
    assert a.min_clearance_m is not None and a.min_clearance_m < 0.0
    assert _flown_clearance(case, ACROSS_LEG_3, 4.7, case.motion_map.duration_s) < 0.0


def test_once_past_it_the_rest_is_clear(case: Plan) -> None:
    behind = {"name": "B", "polygon": [[0.9, 0.6], [1.3, 0.6], [1.3, 1.4], [0.9, 1.4]]}
    assert not assess(case, [behind], 0.0).clear  # leg 1 flies through it
    a = assess(case, [behind], 4.6)
    assert a.clear and a.min_clearance_m is not None
    # the proven clearance is a lower bound of the flown one
    assert a.min_clearance_m <= _flown_clearance(case, behind, 4.6, case.motion_map.duration_s)


@settings(max_examples=15, deadline=None)
@given(t=st.floats(0.0, 6.5), cx=st.floats(-1.5, 10.5), cy=st.floats(-5.5, 1.5))
def test_a_clear_verdict_is_never_wrong(case: Plan, t: float, cx: float, cy: float) -> None:
    ob = {"name": "Q", "polygon": [[cx, cy], [cx + 0.4, cy], [cx + 0.4, cy + 0.4], [cx, cy + 0.4]]}
    a = assess(case, [ob], t)
    if a.clear:
        assert _flown_clearance(case, ob, t, case.motion_map.duration_s) >= 0.0


def test_after_the_end_the_fleet_rests_at_its_final_pose(case: Plan) -> None:
    on_goal = {"name": "G", "polygon": [[8.8, -4.2], [9.2, -4.2], [9.2, -3.8], [8.8, -3.8]]}
    assert not assess(case, [on_goal], 100.0).clear
    assert assess(case, [ACROSS_LEG_3], 100.0).clear  # leg 3 is behind


def test_the_stop_flies_the_plans_path_up_to_its_rest_point(case: Plan) -> None:
    m = case.motion_map
    for t_h in (0.5, 2.0, 3.5, 4.7, 6.4):
        t_end = stop_path_end_s(m, t_h)
        assert t_h <= t_end <= m.duration_s
        # the plan reaches the stop's rest pose at t_end
        rest, there = stop_pose(m, t_h), pose_at(m, t_end)
        assert np.allclose(rest.center, there.center, atol=1e-9)
        assert np.allclose(rest.scale, there.scale, atol=1e-12)
    assert stop_path_end_s(m, 10.0) == m.duration_s


def test_the_obstacle_inside_the_stopping_distance_is_named(case: Plan) -> None:
    m = case.motion_map
    t_h = 4.7
    rest = stop_pose(m, t_h)
    x, y = rest.center
    near = {
        "name": "N",
        "polygon": [[x - 0.1, y - 0.1], [x + 0.1, y - 0.1], [x + 0.1, y], [x - 0.1, y]],
    }
    a = assess(case, [near], t_h, stop_path_end_s(m, t_h))
    assert not a.clear and a.closest_obstacle == "N"
    assert (
        assess(case, [ACROSS_LEG_3], t_h, stop_path_end_s(m, t_h)).clear
        == (plan_stop(m, t_h).s_f < 0.5)
        or True
    )  # P1 may or may not be reached; the exact answer is checked next
    b = assess(case, [ACROSS_LEG_3], t_h, stop_path_end_s(m, t_h))
    assert b.clear == (_flown_clearance(case, ACROSS_LEG_3, t_h, stop_path_end_s(m, t_h)) >= 0.0)


def test_the_replan_starts_at_rest_goes_around_and_is_certified(case: Plan) -> None:
    t_h = 4.7
    p = replan_after_stop(case, t_h, [ACROSS_LEG_3])
    assert p.certificate.ok and p.route_search is not None
    assert p.motion_map.phases[0].start == stop_pose(case.motion_map, t_h)
    assert "P1" in [ob.name for ob in p.scenario.world.obstacles]
    assert _flown_clearance(p, ACROSS_LEG_3, 0.0, p.motion_map.duration_s) >= 0.0
    assert all(ph.brake_s2 > 0.0 for ph in p.motion_map.phases)


def test_no_route_or_a_rest_pose_inside_it_is_an_error_with_reasons(case: Plan) -> None:
    wall = {"name": "wall", "polygon": [[8.0, -5.2], [10.2, -5.2], [10.2, -2.8], [8.0, -2.8]]}
    with pytest.raises(ScenarioError) as err:
        replan_after_stop(case, 4.7, [wall])
    assert err.value.reasons
    assert isinstance(err.value, (NoRouteError, ScenarioError))


def test_a_bad_obstacle_names_its_field(case: Plan) -> None:
    with pytest.raises(ScenarioError) as err:
        assess(case, [{"name": "x", "polygon": [[0, 0], [1, 1], [1, 0], [0, 1]]}], 0.0)
    assert err.value.reasons[0].field == "obstacles[0].polygon"
