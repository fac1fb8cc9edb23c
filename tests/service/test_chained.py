"""Chained missions: a second plan starts exactly where the first left the fleet, certified, and
the two maps flown one after the other are one continuous, safe flight (brute force)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from firmware_sim.evaluator import affine_state, evaluate
from firmware_sim.motion_map import MotionMap
from firmware_sim.stop import plan_stop, stop_pose
from service.errors import ScenarioError
from service.pipeline import plan_scenario
from service.planner import Plan
from service.resume import chained_plan, mission_end
from tests.service.flown_checks import assert_safe, sampled
from tests.service.scenarios import paper

DT_S = 0.002


@pytest.fixture(scope="module")
def first() -> Plan:
    p = plan_scenario(paper())
    assert p.certificate.ok
    return p


def back_home(**start: Any) -> dict[str, Any]:
    """The case study's way back: from the goal through the corridor above O1 to the start."""
    raw = {k: v for k, v in paper().items() if k not in ("agents", "start", "goal", "route")}
    raw["name"] = "back home"
    raw["start"] = start or {"from_mission": "case-study"}
    if "from_mission" not in raw["start"]:  # nothing to fill the agents from
        raw["agents"] = copy.deepcopy(paper()["agents"])
    raw["goal"] = {"center": [0.0, 0.0], "size": [2.0, 2.0], "yaw_deg": 0.0}
    raw["route"] = [
        {"name": "back 1", "move_to": [7.0, 1.0]},
        {"name": "back 2", "move_to": [1.8, 1.0]},
        {"name": "back 3", "move_to": [0.0, 0.0]},
        {"name": "expand", "scale": [1.0, 1.0]},
    ]
    return raw


def flight(m: MotionMap, X: np.ndarray):
    t = np.append(np.arange(0.0, m.duration_s, DT_S), m.duration_s)
    return sampled(affine_state(m, t), t, X)


def test_a_chained_mission_starts_exactly_where_the_first_ends_and_is_certified(first) -> None:
    second = chained_plan(first, back_home())
    assert second.certificate.ok, [v.message() for v in second.certificate.violations]
    m1, m2 = first.motion_map, second.motion_map
    assert m2.initial_pose == m1.final_pose  # exactly, not approximately
    assert m2.start == m1.final_pose and m2.to_dict()["version"] == 3
    # the same reference box and the same agents: an affine image of the same X_i
    assert (m2.reference_center, m2.reference_yaw_rad) == (m1.reference_center, 0.0)
    assert np.array_equal(second.scenario.positions, first.scenario.positions)
    assert second.stop is not None and any(ph.brake_s2 > 0 for ph in m2.phases)
    # its scenario document is the resolved form, which loads again without the resolver
    start = second.scenario.document["start"]
    assert start["from_mission"] == "case-study"
    assert start["pose"] == m1.final_pose.to_dict()
    assert start["reference"] == paper()["start"]


def test_the_two_maps_flown_in_a_row_are_continuous_and_safe(first) -> None:
    second = chained_plan(first, back_home())
    X = first.scenario.positions
    f1, f2 = flight(first.motion_map, X), flight(second.motion_map, X)
    # the hand-over: the same positions, at rest on both sides (onboard scalar evaluator)
    T1 = first.motion_map.duration_s
    for Xi in X:
        x1, v1, _ = evaluate(first.motion_map, T1, tuple(Xi))
        x2, v2, _ = evaluate(second.motion_map, 0.0, tuple(Xi))
        assert np.allclose(x1, x2, rtol=0.0, atol=1e-12)
        assert v1 == v2 == (0.0, 0.0)
        # before its t = 0 the second map holds the hand-over pose, not the reference
        assert evaluate(second.motion_map, -1.0, tuple(Xi))[0] == x2
    both = f1.then(f2)
    assert np.abs(both.v[len(f1.t) - 1]).max() == 0.0
    w = assert_safe(first.scenario, both)
    assert_safe(second.scenario, both)  # the same world: both scenarios judge it safe
    assert w["separation"] >= 0.02 and w["force"] <= 2.0
    # the way back reaches the reference configuration itself
    assert np.allclose(both.x[-1], X, rtol=0.0, atol=1e-9)


def test_a_chained_mission_from_a_paused_one_starts_at_the_stop_pose(first) -> None:
    t_h = 3.5  # leg 2's peak speed
    raw = back_home()
    raw["route"] = raw["route"][1:]
    second = chained_plan(first, raw, t_stop_s=t_h)
    assert second.certificate.ok
    assert second.motion_map.initial_pose == stop_pose(first.motion_map, t_h)
    stop = plan_stop(first.motion_map, t_h)
    X = first.scenario.positions
    t = np.append(np.arange(0.0, stop.t_rest_s, DT_S), stop.t_rest_s)
    stopped = sampled(stop.state(first.motion_map, t), t, X)
    assert_safe(first.scenario, stopped.then(flight(second.motion_map, X)))


def _reasons(raw: dict[str, Any], first: Plan) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        chained_plan(first, raw)
    return [r.field for r in e.value.reasons]


def test_a_chained_start_that_is_not_where_the_fleet_is_is_refused(first) -> None:
    end = mission_end(first)
    pose = end.pose.to_dict()
    wrong = copy.deepcopy(pose)
    wrong["center"] = [9.0, -3.9]
    # the id with a pose given otherwise than where the mission left the fleet
    assert _reasons(
        back_home(from_mission="case-study", pose=wrong, reference=end.reference), first
    ) == ["start.pose"]
    # a resolved start (no id) at another pose
    assert _reasons(back_home(pose=wrong, reference=end.reference), first) == ["start.pose"]
    # a plain start box: the reference configuration, where the fleet is not
    assert _reasons(back_home(**paper()["start"]), first) == ["start"]
    # the same pose given exactly is accepted
    assert chained_plan(first, back_home(pose=pose, reference=end.reference)).certificate.ok


def test_a_chained_mission_flies_the_same_agents_and_reference(first) -> None:
    raw = back_home()
    raw["agents"] = copy.deepcopy(paper()["agents"])
    raw["agents"]["positions"][0] = [-0.9, -1.0]
    assert _reasons(raw, first) == ["agents"]
    raw = back_home()
    end = mission_end(first)
    raw["start"] = {
        "from_mission": "x",
        "pose": end.pose.to_dict(),
        "reference": {"center": [0.0, 0.0], "size": [2.5, 2.0]},
    }
    assert _reasons(raw, first) == ["start.reference"]
    # the agents given exactly as the first mission's are accepted
    raw = back_home()
    raw["agents"] = copy.deepcopy(paper()["agents"])
    assert chained_plan(first, raw).certificate.ok


def test_a_chained_route_straight_through_o1_is_not_certified_and_the_brute_force_sees_it(
    first,
) -> None:
    raw = back_home()
    raw["route"] = [{"name": "straight", "move_to": [0.0, 0.0]}, {"scale": [1.0, 1.0]}]
    second = chained_plan(first, raw)
    assert not second.certificate.ok
    assert {v.constraint for v in second.certificate.violations} >= {"obstacle"}
    with pytest.raises(AssertionError):
        assert_safe(second.scenario, flight(second.motion_map, second.scenario.positions))
