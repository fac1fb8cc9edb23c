"""Blended routes (issue 17): the route flown through its corners, certified."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.evaluator import affine_state, evaluate
from firmware_sim.motion_map import MAP_FORMAT_VERSION_BLEND, MapFormatError, MotionMap
from firmware_sim.stop import BRAKE, FINISH, plan_stop, stop_pose
from service.blending import (
    BlendError,
    acceleration_limit,
    blended_map,
    path_pieces,
    peak_ratio,
)
from service.certificate import certify
from service.planner import plan
from service.scenario import load_scenario

CASE = Path(__file__).resolve().parents[2] / "examples" / "paper_case_study.json"


@pytest.fixture(scope="module")
def case():
    return load_scenario(json.loads(CASE.read_text()))


@pytest.fixture(scope="module")
def hand(case):
    return plan(case, brakes=True)


@pytest.fixture(scope="module")
def blended(case):
    return plan(case, brakes=True, blend=True)


def _poses(m: MotionMap):
    return [m.phases[0].start] + [ph.end for ph in m.phases]


def test_the_hand_route_blended_is_certified_and_faster(hand, blended):
    # issue 17: the paper's hand route as one blended path in at most 4.0 s (6.50 s given,
    # 5.47 s at minimum time stop and go)
    assert blended.certificate.ok
    assert blended.motion_map.duration_s <= 4.0
    assert blended.motion_map.duration_s < hand.motion_map.duration_s
    assert blended.motion_map.to_dict()["version"] == MAP_FORMAT_VERSION_BLEND
    assert any(ph.control is not None for ph in blended.motion_map.phases)
    assert all(ph.timing == "blended" for ph in blended.phases)
    assert blended.blend_note is not None and blended.blend_note.startswith("blended")


def test_the_blended_map_never_stops_at_a_corner(case, blended):
    # the swarm keeps moving through every corner: away from the map's ends, some agent moves
    m = blended.motion_map
    t = np.linspace(0.0, m.duration_s, 2001)[40:-40]
    _x, v, _a = affine_state(m, t).apply(case.positions[case.stats.hull])
    assert np.linalg.norm(v, axis=-1).max(axis=1).min() > 0.2


def test_velocity_is_continuous_and_the_limit_holds_on_a_dense_grid(case, blended):
    m = blended.motion_map
    HX = case.positions[case.stats.hull]
    t = np.linspace(0.0, m.duration_s, 20001)
    st = affine_state(m, t)
    _x, v, a = st.apply(HX)
    dv = np.abs(np.diff(v, axis=0)).max()
    assert dv < 0.01  # m/s per 0.2 ms: no step
    assert float(np.linalg.norm(a, axis=-1).max()) * case.mass_kg <= case.limits.max_force_N


def test_the_scalar_and_vector_evaluators_agree_on_blends(blended):
    m = blended.motion_map
    X = (0.7, -0.4)
    for t in np.linspace(-0.1, m.duration_s + 0.1, 301):
        p, v, a = evaluate(m, float(t), X)
        P, V, A = affine_state(m, t).apply(np.array([X]))
        assert np.allclose(p, P[0, 0], atol=1e-12)
        assert np.allclose(v, V[0, 0], atol=1e-12)
        assert np.allclose(a, A[0, 0], atol=1e-11)


def test_the_map_round_trips_and_a_velocity_step_is_refused(blended):
    m = blended.motion_map
    d = m.to_dict()
    assert MotionMap.from_dict(json.loads(json.dumps(d))).to_dict() == d
    bad = json.loads(json.dumps(d))
    bad["phases"][3]["rates"][0] *= 1.01  # the pose's rate now jumps at phase 3's start
    with pytest.raises(MapFormatError, match=r"phases\[3\]: the pose's rate jumps"):
        MotionMap.from_dict(bad)
    backwards = json.loads(json.dumps(d))
    backwards["phases"][3]["rates"] = [5.0, 0.0, 5.0, 0.0]
    with pytest.raises(MapFormatError, match=r"run backwards|rate jumps"):
        MotionMap.from_dict(backwards)


def test_a_nan_rate_is_refused(blended):
    d = blended.motion_map.to_dict()
    d["phases"][2]["rates"][1] = float("nan")
    with pytest.raises(MapFormatError, match="rates"):
        MotionMap.from_dict(d)


def _stop_samples(m, t_h, X):
    stop = plan_stop(m, t_h)
    t = np.linspace(t_h - 0.05, stop.t_rest_s + 0.1, 600)
    st = stop.state(m, t)
    x, v, a = st.apply(X)
    return stop, t, x, v, a


def test_a_stop_without_brakes_flies_the_map_to_its_next_rest(blended):
    m = blended.motion_map.with_brakes([0.0] * len(blended.motion_map.phases))
    t_h = 0.3 * m.duration_s
    stop = plan_stop(m, t_h)
    assert stop.kind == FINISH
    assert stop.t_rest_s == pytest.approx(m.duration_s)  # the only rest is the map's end
    assert stop_pose(m, t_h) == m.final_pose
    X = (1.0, 1.0)
    for t in np.linspace(t_h, m.duration_s, 50):
        assert stop.setpoint(m, float(t), X) == evaluate(m, float(t), X)


def test_a_stop_on_a_straight_run_brakes_through_its_phase_boundaries(case, blended):
    m = blended.motion_map
    HX = case.positions[case.stats.hull]
    runs = [k for k in range(len(m.phases)) if m.segment_end(k) > m.segment(k)[0]]
    assert runs, "the blended plan has a straight run of several phases"
    k = runs[0]
    t_h = m.phases[k].t0_s + 0.3 * m.phases[k].duration_s
    stop, t, _x, v, a = _stop_samples(m, t_h, HX)
    assert stop.kind == BRAKE and stop.brake_from_s is None
    assert stop.duration_s > 0.0
    # the velocity never steps (it changes by at most the limit's acceleration times the
    # sampling step), the limit holds, and the swarm comes to rest on the path
    a_max = case.limits.max_force_N / case.mass_kg
    assert np.linalg.norm(np.diff(v, axis=0), axis=-1).max() <= a_max * (t[1] - t[0]) * 1.01
    assert (np.linalg.norm(a, axis=-1).max() * case.mass_kg) <= case.limits.max_force_N
    assert np.allclose(v[-1], 0.0)
    rest = m.phases[stop.phase].pose(stop.s_f)
    assert rest == stop_pose(m, t_h)


def test_a_stop_in_a_curve_follows_the_plan_out_of_it_then_brakes():
    # the turn-slot example blended: long straight runs after its curves
    raw = json.loads((CASE.parent / "turn_slot_turn_back.json").read_text())
    case = load_scenario(raw)
    m = plan(case, brakes=True, blend=True).motion_map
    HX = case.positions[case.stats.hull]
    curved = [k for k, ph in enumerate(m.phases) if ph.control is not None]
    found = None
    for k in curved:
        t_h = m.phases[k].t0_s + 0.5 * m.phases[k].duration_s
        stop = plan_stop(m, t_h)
        if stop.kind == BRAKE and stop.brake_from_s is not None:
            found = (t_h, stop)
            break
    assert found is not None, "a stop in some curve brakes after it"
    assert found[1].t_rest_s <= m.phases[m.rest_after(0)].t1_s  # sooner than flying on
    t_h, stop = found
    X = tuple(HX[0])
    for t in np.linspace(t_h, stop.brake_from_s, 20):  # the plan itself until the brake
        assert stop.setpoint(m, float(t), X) == evaluate(m, float(t), X)
    _, t, _x, v, a = _stop_samples(m, t_h, HX)
    a_max = case.limits.max_force_N / case.mass_kg
    assert np.linalg.norm(np.diff(v, axis=0), axis=-1).max() <= a_max * (t[1] - t[0]) * 1.01
    assert (np.linalg.norm(a, axis=-1).max() * case.mass_kg) <= case.limits.max_force_N
    # the scalar and the vectorised stop agree
    for ti in np.linspace(t_h, stop.t_rest_s, 30):
        p1, v1, a1 = stop.setpoint(m, float(ti), X)
        P, Vv, Aa = stop.state(m, np.array([ti])).apply(np.array([X]))
        assert np.allclose(p1, P[0, 0]) and np.allclose(v1, Vv[0, 0]) and np.allclose(a1, Aa[0, 0])


def test_the_stop_figures_are_proven_and_never_longer_than_flying_on(blended):
    stop = blended.stop
    assert stop is not None and stop.ok
    # a stop never takes longer than flying the rest of the map
    assert 0.0 < stop.worst_stop_time_s <= blended.motion_map.duration_s
    assert 0.0 < stop.worst_stop_distance_m < 50.0


def test_a_brake_slower_than_flying_on_is_not_taken(blended):
    m = blended.motion_map
    for t_h in np.linspace(0.01, 0.99, 60) * m.duration_s:
        stop = plan_stop(m, float(t_h))
        assert stop.t_rest_s <= m.duration_s + 1e-9


def test_the_certificate_sees_an_obstacle_a_blend_cuts_into(case, hand):
    # widths as wide as they go cut the corner above O1: the certificate must refuse it
    poses = _poses(hand.motion_map)
    m = blended_map(case, poses, [0.5, 0.5, 0.5])
    cert = certify(case, m, case.stats)
    assert not cert.ok
    assert {v.constraint for v in cert.violations} & {"obstacle", "domain"}


def test_the_fitted_timing_keeps_to_the_limit_at_its_samples(case, hand):
    m = blended_map(case, _poses(hand.motion_map), [0.2, 0.2, 0.2])
    assert peak_ratio(case, m) <= 1.0
    assert acceleration_limit(case) == pytest.approx(2.0 / 0.2)


def test_path_pieces_are_contiguous_and_tangent(hand):
    poses = _poses(hand.motion_map)
    pieces = path_pieces(poses, [0.3, 0.2, 0.1])
    for a, b in itertools.pairwise(pieces):
        assert a.end == b.start and a.sigma1 == b.sigma0
    assert pieces[0].sigma0 == 0.0 and pieces[-1].sigma1 == len(poses) - 1


def test_a_route_of_one_leg_is_not_blended(case):
    one = replace(case, route=case.route[:1])
    p = plan(one, blend=True)
    assert p.blend_note is not None and "one leg" in p.blend_note
    assert not p.motion_map.blended
    with pytest.raises(BlendError):
        from service.blending import blend_route

        blend_route(one, _poses(p.motion_map), lambda m: None, lambda m, a, b: True)


def test_a_resume_after_a_stop_flies_the_corners_still_ahead_blended_again():
    raw = json.loads((CASE.parent / "paper_case_study_blended.json").read_text())
    from service.pipeline import plan_scenario
    from service.resume import resume_plan

    p = plan_scenario(raw)
    m = p.motion_map
    t_h = 0.05 * m.duration_s  # still on the first leg: every corner is ahead
    r = resume_plan(p, t_h)
    assert r.certificate.ok
    names = [step.name for step in r.scenario.route]
    hand = [step["name"] for step in raw["route"]]
    assert names == hand[-len(names) :] and len(names) >= 2
    # it starts where the stop rests, and is blended again (the scenario asks for it)
    assert r.motion_map.phases[0].start == stop_pose(m, t_h)
    assert r.motion_map.blended
