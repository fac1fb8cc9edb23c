"""Resume after a stop: from rest at the stop pose, the rest of the plan at minimum time,
certified as one map with brakes; the stop and the resumed map flown in a row are safe."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.evaluator import affine_state, evaluate
from firmware_sim.stop import BRAKE, plan_stop, stop_pose
from service.errors import ScenarioError
from service.pipeline import plan_document, plan_scenario
from service.planner import Plan
from service.resume import resume_plan
from service.scenario import load_scenario
from tests.service.flown_checks import assert_safe, sampled
from tests.service.scenarios import paper

DT_S = 0.002
LEG_2_PEAK_S = 3.5
"""Leg 2 runs from 2.5 s for 2 s on a cycloid: its peak speed is at its middle."""


@pytest.fixture(scope="module")
def first() -> Plan:
    p = plan_scenario(paper())
    assert p.certificate.ok
    return p


def _leg_2_peak(p: Plan) -> float:
    ph = p.motion_map.phases[2]
    assert p.phases[2].name == "leg 2"
    t = np.linspace(ph.t0_s, ph.t1_s, 2001)
    speed = np.linalg.norm(affine_state(p.motion_map, t).dc, axis=1)
    return float(t[int(np.argmax(speed))])


def test_resume_from_leg_2_peak_speed_is_certified_from_the_stop_pose_to_the_goal(first) -> None:
    t_h = _leg_2_peak(first)
    assert t_h == pytest.approx(LEG_2_PEAK_S)
    stop = plan_stop(first.motion_map, t_h)
    assert stop.kind == BRAKE and stop.phase == 2 and 0.0 < stop.s_f < 1.0
    resumed = resume_plan(first, t_h)
    m0, m = first.motion_map, resumed.motion_map
    assert resumed.certificate.ok, [v.message() for v in resumed.certificate.violations]
    assert m.initial_pose == stop_pose(m0, t_h)  # exactly where the fleet rests
    assert m.final_pose == m0.final_pose  # the original goal
    assert (m.reference_center, m.reference_yaw_rad) == (m0.reference_center, m0.reference_yaw_rad)
    # the rest of leg 2 (a straight segment to its end pose), then leg 3, both at minimum time
    assert [ph.end for ph in m.phases] == [ph.end for ph in m0.phases[2:]]
    assert [p.name for p in resumed.phases] == ["leg 2", "leg 3"]
    assert all(p.timing == "minimum" for p in resumed.phases)
    assert any(ph.brake_s2 > 0.0 for ph in m.phases) and resumed.stop is not None
    # at minimum time, leg 3 is shorter than its given 2 s
    assert m.phases[1].duration_s < m0.phases[3].duration_s


def test_the_stop_then_the_resume_flown_in_a_row_are_continuous_and_safe(first) -> None:
    t_h = LEG_2_PEAK_S
    m0 = first.motion_map
    stop = plan_stop(m0, t_h)
    resumed = resume_plan(first, t_h)
    X = first.scenario.positions
    t = np.append(np.arange(0.0, stop.t_rest_s, DT_S), stop.t_rest_s)
    before = sampled(stop.state(m0, t), t, X)
    m = resumed.motion_map
    t2 = np.append(np.arange(0.0, m.duration_s, DT_S), m.duration_s)
    after = sampled(affine_state(m, t2), t2, X)
    # the hand-over at rest, agent by agent, with the onboard scalar evaluator
    for Xi in X:
        x_stop, v_stop, _ = stop.setpoint(m0, stop.t_rest_s, tuple(Xi))
        x_new, v_new, _ = evaluate(m, 0.0, tuple(Xi))
        assert np.allclose(x_stop, x_new, rtol=0.0, atol=1e-12)
        assert v_stop == v_new == (0.0, 0.0)
    assert_safe(first.scenario, before.then(after))
    assert_safe(resumed.scenario, before.then(after))
    # the goal is reached: the same final positions as the original plan
    final = affine_state(m0, np.array([m0.duration_s])).apply(X)[0][0]
    assert np.allclose(after.x[-1], final, rtol=0.0, atol=1e-9)


def test_the_resumed_scenario_document_loads_again_without_any_resolver(first) -> None:
    resumed = resume_plan(first, LEG_2_PEAK_S)
    doc = resumed.scenario.document
    assert set(doc["start"]) == {"pose", "reference"}
    again = load_scenario(doc)
    assert again.initial_pose == resumed.motion_map.initial_pose
    assert np.array_equal(again.positions, first.scenario.positions)


def test_resume_from_a_phase_boundary_and_from_before_the_start(first) -> None:
    m0 = first.motion_map
    at_boundary = resume_plan(first, m0.phases[2].t0_s)  # at rest between leg 1 and leg 2
    assert at_boundary.certificate.ok
    assert [ph.end for ph in at_boundary.motion_map.phases] == [ph.end for ph in m0.phases[2:]]
    whole = resume_plan(first, -1.0)  # not started yet: the whole plan, at minimum time
    assert whole.certificate.ok
    assert [ph.end for ph in whole.motion_map.phases] == [ph.end for ph in m0.phases]
    assert whole.motion_map.start is None  # it starts at the reference pose: map version 1 or 2
    assert whole.motion_map.to_dict()["version"] in (1, 2)


def test_nothing_to_resume_after_the_goal_is_refused_naming_t_h(first) -> None:
    with pytest.raises(ScenarioError) as e:
        resume_plan(first, first.motion_map.duration_s + 1.0)
    assert [r.field for r in e.value.reasons] == ["t_h"]


def test_a_plan_with_a_searched_route_resumes_too() -> None:
    raw = paper()
    raw.pop("route")
    p = plan_scenario(raw)
    assert p.certificate.ok and p.route_search is not None
    t_h = p.motion_map.duration_s * 0.5
    resumed = resume_plan(p, t_h)
    assert resumed.certificate.ok
    assert resumed.motion_map.initial_pose == stop_pose(p.motion_map, t_h)
    fin, goal = resumed.motion_map.final_pose, p.motion_map.final_pose
    assert np.allclose(fin.center, goal.center, rtol=0.0, atol=1e-12)


def test_a_plan_document_resumes_like_its_plan() -> None:
    doc = plan_document(paper())
    resumed = resume_plan(doc, LEG_2_PEAK_S)
    assert resumed.certificate.ok
    assert resumed.motion_map == resume_plan(plan_scenario(paper()), LEG_2_PEAK_S).motion_map


def test_a_resumed_plan_paused_again_resumes_on_the_first_missions_reference(first) -> None:
    resumed = resume_plan(first, LEG_2_PEAK_S)
    last = resumed.motion_map.phases[-1]
    t_h = last.t0_s + 0.3 * last.duration_s  # early in leg 3, moving: the brake fits
    again = resume_plan(resumed, t_h)
    assert again.certificate.ok
    assert again.motion_map.initial_pose == stop_pose(resumed.motion_map, t_h)
    assert again.motion_map.final_pose == first.motion_map.final_pose
    assert again.motion_map.reference_center == first.motion_map.reference_center
    assert again.scenario.document["start"]["reference"] == paper()["start"]


@pytest.mark.parametrize("name", ["quadcopter_gap_3d", "turn_slot_turn_back"])
def test_resume_in_3d_and_through_turns_ends_at_the_same_final_pose(name: str) -> None:
    from tests.service.scenarios import example

    p = plan_scenario(example(name))
    t_h = p.motion_map.duration_s * 0.5
    resumed = resume_plan(p, t_h)
    assert resumed.certificate.ok, [v.message() for v in resumed.certificate.violations]
    assert resumed.motion_map.initial_pose == stop_pose(p.motion_map, t_h)
    assert resumed.motion_map.final_pose == p.motion_map.final_pose  # yaw_deg kept exactly


def test_a_stop_just_before_a_phase_end_and_a_hold_resume_certified() -> None:
    from service.resume import SLIGHT_REMAINDER_S

    raw = paper()
    raw["route"].insert(2, {"name": "hold", "duration_s": 0.5})
    p = plan_scenario(raw)
    t_h = 2.4999  # 0.1 ms before leg 1 ends: the brake rests a sliver before its end pose
    stop = plan_stop(p.motion_map, t_h)
    assert stop.kind == BRAKE and stop.phase == 1 and 0.999 < stop.s_f < 1.0
    resumed = resume_plan(p, t_h)
    assert resumed.certificate.ok
    durations = [ph.duration_s for ph in resumed.motion_map.phases]
    # the sliver gets a fixed short duration, the hold keeps its own, the legs minimum time
    assert durations[:2] == [SLIGHT_REMAINDER_S, 0.5]
    assert [x.timing for x in resumed.phases] == ["given", "given", "minimum", "minimum"]
    assert resumed.motion_map.final_pose == p.motion_map.final_pose


def test_a_resumed_plan_is_a_valid_plan_document_that_certifies_again() -> None:
    """Map version 3 (a first pose away from the reference) through the typed plan document:
    written, read back unchanged, and re-certified by `fleet check`'s path."""
    import json as _json
    from pathlib import Path

    from service.pipeline import certify_document, plan_document_of
    from service.schemas.plan import parse_plan_document

    raw = _json.loads(Path("examples/paper_case_study.json").read_text())
    resumed = resume_plan(plan_scenario(raw), 3.5)
    doc = plan_document_of(resumed).to_json_dict()
    assert doc["motion_map"]["version"] == 3 and "start" in doc["motion_map"]
    assert parse_plan_document(_json.loads(_json.dumps(doc))).to_json_dict() == doc
    assert certify_document(doc).ok
