"""The route planner plans from where the fleet is (a chained start, issue 13 item 7).

The fleet rests where a certified stop of the case study left it (mid leg, inside a contracted
passage); the next scenario starts there (``start: {"pose", "reference"}`` as service/resume.py
writes it) with no route, and the planner searches one from that pose: certified, starting at the
rest pose exactly, ending at the goal box.  With an obstacle popped up across the rest of the way
the route must go round it; with the goal walled off there is no route, and the reason says so.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point

from firmware_sim.motion_map import BoxPose
from firmware_sim.stop import stop_pose
from service import route_planner as rp
from service.certificate import certify
from service.errors import ScenarioError
from service.planner import Plan, plan
from service.resume import reference_box_document
from service.route_planner import NoRouteError, planning_margin
from service.scenario import Scenario, load_scenario
from tests.service.scenarios import example
from tests.service.test_certificate import brute_force_violations


def _braked(raw: dict[str, Any]) -> Plan:
    """Planned with brakes, as the server plans what it flies (a stop then rests mid-phase)."""
    p = plan(load_scenario(raw), brakes=True)
    assert p.certificate.ok
    assert any(ph.brake_s2 > 0 for ph in p.motion_map.phases)
    return p


def _auto(name: str) -> Plan:
    raw = example(name)
    del raw["route"]
    p = _braked(raw)
    assert p.route_search is not None
    return p


@pytest.fixture(scope="module")
def auto_2d() -> Plan:
    """The 2-D case study, route searched (two phases: contract on the way, then through the
    opening between O1 and O2 contracted)."""
    return _auto("paper_case_study")


@pytest.fixture(scope="module")
def hand_2d() -> Plan:
    """The 2-D case study with its hand route: contract, leg 1, leg 2 (above O1), leg 3."""
    return _braked(example("paper_case_study"))


@pytest.fixture(scope="module")
def auto_3d() -> Plan:
    return _auto("paper_case_study_3d")


def at(p: Plan, phase: str | int, fraction: float) -> float:
    """The instant, s, a fraction of the way through a phase (by route name or index)."""
    k = phase if isinstance(phase, int) else [ph.name for ph in p.phases].index(phase)
    ph = p.motion_map.phases[k]
    return ph.t0_s + fraction * ph.duration_s


def chained(
    p: Plan, t_h: float, obstacles: Sequence[dict[str, Any]] = ()
) -> tuple[Scenario, BoxPose]:
    """The scenario that starts where a stop of p at t_h leaves the fleet, without a route, as
    service/resume.py builds it, with extra obstacles; and the rest pose."""
    rest = stop_pose(p.motion_map, t_h)
    doc = copy.deepcopy(p.scenario.document)
    doc.pop("route", None)
    doc["start"] = {"pose": rest.to_dict(), "reference": reference_box_document(p.scenario)}
    doc["obstacles"] = [*doc.get("obstacles", []), *copy.deepcopy(list(obstacles))]
    sc = load_scenario(doc)
    assert sc.chained and sc.initial_pose == rest
    return sc, rest


def goal_pose(sc: Scenario) -> BoxPose:
    assert sc.goal.size is not None and sc.goal.yaw_rad is not None
    return BoxPose(
        tuple(sc.goal.center.tolist()),
        sc.goal.yaw_rad,
        tuple((sc.goal.size / sc.start.size).tolist()),
    )


def assert_certified_from_rest(q: Plan, rest: BoxPose) -> None:
    assert q.certificate.ok, [v.message() for v in q.certificate.violations]
    assert q.route_search is not None  # searched, not given
    assert q.motion_map.initial_pose == rest  # exactly
    assert q.motion_map.final_pose == goal_pose(q.scenario)
    # the reference stays the first mission's: scales relative to the reference box
    ref = q.scenario.reference_pose
    assert (q.motion_map.reference_center, q.motion_map.reference_yaw_rad) == (
        ref.center,
        ref.yaw_rad,
    )


# the rest poses: (plan fixture, phase, fraction of it)
# (a stop brakes at the phase's certified rate: from 0.3 of a minimum-time phase it rests at
# about 0.35 of it, from 0.5 at or near its end)
REST_2D = [
    ("hand_2d", "leg 1", 0.3),
    ("hand_2d", "leg 2", 0.3),  # contracted in the passage above O1
    ("hand_2d", "leg 3", 0.3),
    ("auto_2d", 0, 0.3),  # contracting on the way to the opening
    ("auto_2d", 1, 0.2),  # contracted in the opening between O1 and O2
    ("auto_2d", 1, 0.3),
]


@pytest.mark.parametrize(("fixture", "phase", "fraction"), REST_2D)
def test_2d_plans_from_a_certified_stop_to_the_goal(request, fixture, phase, fraction) -> None:
    p = request.getfixturevalue(fixture)
    sc, rest = chained(p, at(p, phase, fraction))
    assert rest != sc.reference_pose
    assert_certified_from_rest(plan(sc, brakes=True), rest)


@pytest.mark.parametrize(("phase", "fraction"), [(0, 0.3), (1, 0.3), (2, 0.2)])
def test_3d_plans_from_a_certified_stop_to_the_goal(auto_3d, phase, fraction) -> None:
    sc, rest = chained(auto_3d, at(auto_3d, phase, fraction))
    assert_certified_from_rest(plan(sc, brakes=True), rest)


def test_a_contracted_fleet_may_keep_its_shape(auto_2d) -> None:
    """Stopped inside the opening at its most contracted: the start shape itself is the first
    candidate, and the fleet travels on in it."""
    sc, rest = chained(auto_2d, at(auto_2d, 1, 0.1))
    assert max(rest.scale) < 0.2
    q = plan(sc)
    assert_certified_from_rest(q, rest)
    assert q.route_search is not None
    assert q.route_search.shapes[0].scale == rest.scale
    assert q.route_search.shapes[0].yaw_rad == rest.yaw_rad


def test_the_way_back_from_the_goal_is_searched_from_the_final_pose(hand_2d) -> None:
    """A chained mission from where the case study ends (contracted at the goal) back to its
    start box, with no route: it used to be refused (the planner searched from the reference
    box only)."""
    doc = copy.deepcopy(hand_2d.scenario.document)
    del doc["route"]
    end = hand_2d.motion_map.final_pose
    doc["start"] = {"pose": end.to_dict(), "reference": reference_box_document(hand_2d.scenario)}
    doc["goal"] = {"center": [0.0, 0.0], "size": [2.0, 2.0], "yaw_deg": 0.0}
    q = plan(load_scenario(doc), brakes=True)
    assert_certified_from_rest(q, end)
    assert q.motion_map.final_pose == q.scenario.reference_pose
    assert q.motion_map.to_dict()["version"] == 3  # its first pose is away from the reference


POP_UP = {  # across the way from above O1 down to the goal; the gap at x 10-11 stays open
    "name": "pop-up",
    "polygon": [[6.3, -1.3], [10.0, -1.3], [10.0, -0.9], [6.3, -0.9]],
}


def test_an_obstacle_across_the_rest_of_the_way_gives_another_certified_route(hand_2d) -> None:
    t_h = at(hand_2d, "leg 2", 0.3)
    before, rest = chained(hand_2d, t_h)
    old = plan(before, brakes=True)
    assert_certified_from_rest(old, rest)
    after, rest2 = chained(hand_2d, t_h, [POP_UP])
    assert rest2 == rest
    # the obstacle really is across the old way: the old route does not certify with it
    assert not certify(after, old.motion_map, after.stats).ok
    new = plan(after, brakes=True)
    assert_certified_from_rest(new, rest)
    assert [ph.end for ph in new.motion_map.phases] != [ph.end for ph in old.motion_map.phases]
    assert brute_force_violations(new, steps_per_phase=400) == []


def test_3d_an_obstacle_across_the_rest_of_the_way(auto_3d) -> None:
    t_h = at(auto_3d, 1, 0.3)  # in the opening between O1 and O2
    prism = {  # across the way out of the opening to the goal
        "name": "pop-up",
        "polygon": [[6.5, -4.2], [6.8, -4.2], [6.8, -2.2], [6.5, -2.2]],
        "z_range": [0.0, 20.0],
    }
    sc, rest = chained(auto_3d, t_h, [prism])
    old = chained(auto_3d, t_h)[0]
    assert not certify(sc, plan(old).motion_map, sc.stats).ok
    assert_certified_from_rest(plan(sc), rest)


WALL = {  # from O2's apex to the domain's right edge: the goal is shut in below it
    "name": "wall",
    "polygon": [[4.0, -3.4], [11.0, -3.4], [11.0, -2.4], [4.0, -2.4]],
}


def test_a_goal_walled_off_gives_no_route_naming_the_passage(hand_2d) -> None:
    sc, _ = chained(hand_2d, at(hand_2d, "leg 2", 0.3), [WALL])
    with pytest.raises(NoRouteError) as e:
        plan(sc)
    (reason,) = e.value.reasons
    assert reason.field == "route"
    assert "narrowest passage between start and goal is 0 m wide" in reason.message


def test_a_start_pose_inside_the_planning_margin_is_refused_by_how_much(hand_2d) -> None:
    """An obstacle pops up just beside the resting fleet: clear by the scenario's inflation
    (the scenario loads), but closer than the margin every planned leg keeps."""
    t_h = at(hand_2d, "leg 2", 0.3)
    sc, rest = chained(hand_2d, t_h)
    half = np.asarray(rest.scale) * sc.start.size / 2.0
    need = sc.inflation_m + 0.5 * planning_margin(sc)
    x0 = rest.center[0] + half[0] + sc.inflation_m + 0.25 * (need - sc.inflation_m)
    y0 = rest.center[1]
    near = {"name": "P", "polygon": [[x0, y0 - 0.1], [x0 + 0.2, y0 - 0.1], [x0 + 0.2, y0 + 0.1]]}
    near["polygon"].append([x0, y0 + 0.1])
    sc, _ = chained(hand_2d, t_h, [near])
    with pytest.raises(NoRouteError) as e:
        plan(sc)
    (reason,) = e.value.reasons
    assert reason.field == "start.pose"
    assert "the fleet's current pose" in reason.message and "is not clear" in reason.message
    assert "'P'" in reason.message
    short = 0.75 * (need - sc.inflation_m)
    assert f"short by {short:.3g} m" in reason.message


def test_a_start_closer_than_the_search_margin_still_joins_the_graph(hand_2d) -> None:
    """An obstacle beside the fleet farther than the swept-box margin but inside the wider
    margin of the configuration space: the start is outside the free region of its own shape,
    and is joined to the graph by exact clear translations."""
    t_h = at(hand_2d, "leg 2", 0.3)
    sc, rest = chained(hand_2d, t_h)
    half = np.asarray(rest.scale) * sc.start.size / 2.0
    margin = planning_margin(sc)
    gap = sc.inflation_m + 0.75 * margin  # between need (0.5 margin) and grow (1 margin)
    y0 = rest.center[1] - half[1] - gap  # below the box, towards O1's top
    x0 = rest.center[0]
    near = {"name": "P", "polygon": [[x0 - 0.1, y0 - 0.05], [x0 + 0.1, y0 - 0.05], [x0, y0]]}
    sc, _ = chained(hand_2d, t_h, [near])
    space = rp._Space(sc)
    own = rp._start_shape(sc)
    assert own == rp.Shape(rest.scale, rest.yaw_rad)
    assert not space.free(own, None).test.covers(Point(rest.center))  # outside the free region
    assert space.box_clear(rest)  # but clear by the swept-box margin
    path = rp._search(space, [own])
    assert path is not None
    assert np.array_equal(path[0].center, np.asarray(rest.center))
    assert_certified_from_rest(plan(sc), rest)


def test_a_fleet_already_at_the_goal_has_nothing_to_plan(hand_2d) -> None:
    sc, rest = chained(hand_2d, hand_2d.motion_map.duration_s)
    assert rest == goal_pose(sc)
    with pytest.raises(ScenarioError) as e:
        plan(sc)
    assert [r.field for r in e.value.reasons] == ["goal"]


@settings(
    max_examples=6,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(fraction=st.floats(0.0, 1.0))
def test_from_any_stop_the_plan_is_certified_or_there_is_no_route(auto_2d, fraction) -> None:
    t_h = fraction * auto_2d.motion_map.duration_s
    sc, rest = chained(auto_2d, t_h)
    try:
        q = plan(sc, brakes=True)
    except NoRouteError:
        return
    except ScenarioError as e:  # only when the stop rests at the goal itself
        assert rest == goal_pose(sc), e
        return
    assert_certified_from_rest(q, rest)
