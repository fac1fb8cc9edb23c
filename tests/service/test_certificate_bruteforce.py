"""The certificate held to account by an independent brute-force checker (``tests/bruteforce.py``).

For every plan certified SAFE, the checker, which re-derives every agent's trajectory from the
map's documented meaning (not from the onboard evaluator), must find no violation at fine steps,
and every margin the certificate reports must be a bound of its brute-force value.  For a plan
not certified, whatever the checker finds must be among the reported violations.  Scenarios are
drawn near-degenerate (flat, collinear, coincident within 1e-9 of the separation limit), at
extreme but finite magnitudes and with tiny and huge durations (``tests/strategies.py``), and
include the examples of issue 11.  The checker itself is validated first, on plans whose truth is
known: the paper's case study (docs/scenario.md, the paper digest), finite differences, the
onboard evaluator at ordinary magnitudes, and planted faults.
"""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, example, given, note, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from firmware_sim.evaluator import affine_state
from firmware_sim.profiles import MinJerk
from service.errors import PlanFileError, ScenarioError
from service.pipeline import certify_document, plan_scenario, plan_to_document
from service.planner import Plan
from tests.bruteforce import (
    EXACT_PAIRS_MAX_N,
    BruteForce,
    body_coordinates,
    certificate_discrepancies,
    check_plan,
    finite_difference_error,
    pair_extremes,
    phase_states,
    read_map,
    violations,
)
from tests.service.scenarios import example as example_file
from tests.strategies import brute_force_scenarios, motion_maps, reference_points

FAST = settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)
SLOW = settings(
    # 50 new random plans per run (about 1 to 1.5 s each here), so that the suite with the PX4
    # SITL flights stays near its time on 2 cores; every CI run draws new ones
    max_examples=50,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)

EXPECTED_KINDS = {
    "separation": {"separation"},
    "max_separation": {"max_separation"},
    "fold": {"fold"},
    "force": {"force"},
    "max_thrust": {"max_thrust"},
    "min_thrust": {"min_thrust"},
    "tilt": {"tilt"},
    "obstacle": {"obstacle"},
    "domain": {"domain"},
    "goal": {"goal", "consistency"},
}
"""Which certificate violations account for each kind of brute-force finding."""

# --- the issue's examples (issue 11, item 1) -----------------------------------------------------

FLAT_2D: dict[str, Any] = {
    "name": "issue-11-flat-2d",
    "dim": 2,
    "agents": {
        "positions": [[-2, 0], [-1, 0], [0, 4e-7], [1, 0], [2, 0]],
        "radius_m": 0.01,
        "mass_kg": 0.5,
    },
    "limits": {"max_force_N": 2.0},
    "start": {"center": [0, 0], "size": [4, 1e-6]},
    "goal": {"center": [0, 0]},
    "route": [{"scale": [1, 1e6], "duration_s": 0.5}],
}
"""Certified 0.0000 N before the fix; the agent at (0, 4e-7) peaks at 5.03 N at t = 0.125 s."""

FLAT_3D: dict[str, Any] = {
    "name": "issue-11-flat-3d",
    "dim": 3,
    "agents": {
        "positions": [[-2, 0, 5], [-1, 0, 5], [0, 0, 5 + 4e-7], [1, 0, 5], [2, 0, 5]],
        "radius_m": 0.01,
        "mass_kg": 0.5,
    },
    "limits": {"min_thrust_N": 2.0, "max_thrust_N": 15.0},
    "start": {"center": [0, 0, 5], "size": [4, 1, 1e-6]},
    "goal": {"center": [0, 0, 5]},
    "route": [{"scale": [1, 1, 1e6], "duration_s": 0.5}],
}
"""The 3-D version, flat in z: the middle agent falls faster than g (thrust ~0 N, tilt 180 deg)."""

FLAT_2D_MIN_TIME: dict[str, Any] = {
    **copy.deepcopy(FLAT_2D),
    "name": "issue-11-flat-2d-minimum-time",
    "goal": {"center": [3, 0]},
    "route": [{"move_to": [3, 0], "scale": [1, 1e6]}],
}
"""The minimum-time version: timed on the hull's ends, the middle agent reached 2.0173 N."""


FOUND_CLEARANCE_FAR_OUT: dict[str, Any] = {
    "name": "found-clearance-1e5",
    "dim": 2,
    "agents": {
        "positions": [[99999.5, 100000.0], [100000.5, 100000.0], [100000.3, 100000.0]],
        "radius_m": 0.02,
        "mass_kg": 1.0,
    },
    "limits": {"max_force_N": 1.0},
    "start": {"center": [100000.0, 100000.0], "size": [1.0, 0.0001]},
    "goal": {"center": [100000.0, 100000.0]},
    "route": [{"scale": [0.5, 1.0]}],
    "obstacles": [
        {
            "name": "B0",
            "polygon": [
                [100001.0, 99999.75],
                [100003.0, 99999.75],
                [100003.0, 100000.25],
                [100001.0, 100000.25],
            ],
        }
    ],
}
"""Found by the property test (shrunk by hand): the start box is 0.5 m from B0 (0.48 m after the
radius); the certificate once reported 0.539 m at t = 0, while at the origin it reports 0.48 m."""

FOUND_DROPPED_VERTEX: dict[str, Any] = {
    "name": "found-dropped-vertex",
    "dim": 2,
    "agents": {
        "positions": [[99999.8, 100000.4], [100000.0, 100000.4]],
        "radius_m": 0.01,
        "mass_kg": 0.5,
    },
    "limits": {"max_force_N": 10.0},
    "start": {"center": [99999.9, 100000.4], "size": [0.2, 0.01]},
    "goal": {"center": [100001.4, 100001.0]},
    "route": [
        {"move_to": [100001.4, 100000.4], "duration_s": 5.0},
        {"move_to": [100001.4, 100001.0], "duration_s": 5.0},
    ],
    "obstacles": [
        {
            "name": "wall",
            "polygon": [
                [100001.0, 100000.0],
                [100003.0, 100000.0],
                [100003.0, 100000.5],
                [100001.0, 100000.5],
            ],
        }
    ],
}
"""Built from the two found cases' cause: the wall's last vertex lies 0.5 m from its first, within
np.allclose's relative tolerance at 1e5 m, so validation took the ring for closed and dropped it
(the wall became a triangle).  The swarm flies into the dropped corner and out again: certified
SAFE (0.252 m clearance) while the agents flew 0.11 m deep into the wall."""

FOUND = {
    "clearance-far-out": FOUND_CLEARANCE_FAR_OUT,
    "dropped-vertex": FOUND_DROPPED_VERTEX,
}
"""Scenarios the property tests found, kept as plain tests (the hypothesis database is local)."""


def _plan_or_skip(raw: dict[str, Any]) -> Plan:
    """The plan of a scenario; a scenario refused by validation is skipped (assume)."""
    try:
        return plan_scenario(copy.deepcopy(raw))
    except ScenarioError as e:
        event(f"refused: {e.reasons[0].field}")
        assume(False)
        raise


def _brute(p: Plan, raw: dict[str, Any]) -> BruteForce:
    return check_plan(p.motion_map.to_dict(), raw, p.scenario.positions)


def _summary(c: Any, bf: BruteForce) -> str:
    claim = {
        k: getattr(c, k)
        for k in (
            "ok",
            "min_separation_m",
            "max_force_N",
            "max_thrust_N",
            "min_thrust_N",
            "max_tilt_deg",
            "min_obstacle_clearance_m",
            "min_domain_clearance_m",
        )
    }
    truth = {
        "min_separation_m": bf.min_separation_m,
        "max_force": bf.max_force,
        "max_thrust": bf.max_thrust,
        "min_thrust": bf.min_thrust,
        "max_tilt": bf.max_tilt,
        "agent obstacle": bf.min_obstacle_clearance,
        "box obstacle": bf.min_box_obstacle_clearance,
        "agent domain": bf.min_domain_clearance,
        "box domain": bf.min_box_domain_clearance,
        "goal_excess_m": bf.goal_excess_m,
        "finite": bf.finite,
    }
    viol = [v.message() for v in c.violations]
    return f"certificate {claim}\nviolations {viol}\nbrute force {truth}"


def assert_certificate_holds(cert: Any, bf: BruteForce) -> None:
    """SAFE: brute force finds nothing and every margin bounds its brute-force value.
    Not SAFE: every brute-force finding is among the reported violations (or the certificate
    reports that the map does not match its scenario).

    cert: a :class:`service.certificate.Certificate`."""
    problems: list[str] = []
    if cert.ok:
        problems += [f"SAFE but {v}" for v in violations(bf)]
        problems += [f"SAFE but {d}" for d in certificate_discrepancies(cert, bf)]
    elif "consistency" not in {v.constraint for v in cert.violations}:
        # (a map that does not match its scenario voids every box-based figure: reporting the
        # mismatch accounts for whatever the agents then do)
        kinds = {v.constraint for v in cert.violations}
        for line in violations(bf):
            name = line.split(":")[0]
            expected = EXPECTED_KINDS.get(name)
            if (expected is None and not kinds) or (expected is not None and not kinds & expected):
                problems.append(f"not reported: {line}")
    assert not problems, "\n".join(problems) + "\n" + _summary(cert, bf)


# --- the checker, validated on known truths ------------------------------------------------------


def test_checker_reproduces_the_paper_case_study() -> None:
    """Peak forces 0.9341/T_D^2, 2.5875/T1^2, 6.5345/T2^2, 6.7672/T3^2 (the paper, eqs. 15, 18),
    0.667 x 0.45 = 0.3 m separation, 0.24 m from O1 and 0.54 m from the domain (docs)."""
    raw = example_file("paper_case_study")
    p = plan_scenario(copy.deepcopy(raw))
    bf = _brute(p, raw)
    expected = [0.9341 / 1.0**2, 2.5875 / 1.5**2, 6.5345 / 2.0**2, 6.7672 / 2.0**2]
    got = [ph.max_force_N for ph in bf.phases]
    assert got == pytest.approx(expected, rel=2e-4)
    assert bf.max_force is not None and bf.max_force.t_s == pytest.approx(5.0)  # tau = 1/4
    assert bf.min_pair_distance is not None
    assert bf.min_pair_distance.value == pytest.approx(0.45 * 2 / 3, rel=1e-9)
    assert bf.min_obstacle_clearance is not None and bf.min_box_obstacle_clearance is not None
    assert bf.min_obstacle_clearance.value == pytest.approx(0.24, abs=1e-9)
    assert bf.min_box_obstacle_clearance.value == pytest.approx(0.24, abs=1e-9)
    assert bf.min_domain_clearance is not None
    assert bf.min_domain_clearance.value == pytest.approx(0.54, abs=1e-9)
    assert bf.min_det_Q == pytest.approx(0.225)
    assert bf.goal_excess_m < 1e-12 and bf.finite
    assert violations(bf) == []
    assert finite_difference_error(read_map(p.motion_map.to_dict()), p.scenario.positions) < 1e-4


def test_checker_reproduces_the_minimum_time_case_study() -> None:
    """Every minimum-time phase peaks at 2 N / (1 + 1e-4)^2 = 1.9996 N (docs/scenario.md)."""
    raw = example_file("paper_case_study_fastest")
    p = plan_scenario(copy.deepcopy(raw))
    bf = _brute(p, raw)
    assert [ph.max_force_N for ph in bf.phases] == pytest.approx([2.0 / 1.0001**2] * 4, rel=1e-6)
    assert p.motion_map.duration_s == pytest.approx(5.4684, abs=1e-3)


def test_checker_finds_the_issue_peaks() -> None:
    """The truths the issue quotes: 5.03 N at t = 0.125 s (2-D); thrust near 0 and tilt 180 deg
    (3-D).  4e-7 m stretched 1e6-fold in 0.5 s on a cycloid: 0.4 m x 2 pi / 0.5^2 = 10.05 m/s^2."""
    p = plan_scenario(copy.deepcopy(FLAT_2D))
    bf = _brute(p, FLAT_2D)
    assert bf.max_force is not None
    assert bf.max_force.value == pytest.approx(
        0.5 * 4e-7 * (1e6 - 1) * 2 * math.pi / 0.25, rel=1e-9
    )
    assert bf.max_force.t_s == pytest.approx(0.125) and bf.max_force.binding == "agent 2"
    p = plan_scenario(copy.deepcopy(FLAT_3D))
    bf = _brute(p, FLAT_3D)
    assert bf.min_thrust is not None and bf.min_thrust.value < 1e-6
    assert bf.max_tilt is not None and bf.max_tilt.value == pytest.approx(180.0)
    assert {v.split(":")[0] for v in violations(bf)} == {"min_thrust", "tilt"}


@settings(max_examples=30, deadline=None)
@given(m=motion_maps(), data=st.data())
def test_checker_trajectories_agree_with_finite_differences_and_the_evaluator(m, data) -> None:
    """The chain rule written here against central differences of its own positions, and
    against the onboard evaluator (ordinary magnitudes, where both are exact to rounding)."""
    X = reference_points(data.draw, m.dim, data.draw(st.integers(1, 6)))
    spec = read_map(m.to_dict())
    assert finite_difference_error(spec, X) < 1e-4
    Y = body_coordinates(spec, X)
    for k, ph in enumerate(spec.phases):
        t = ph.t0_s + ph.duration_s * np.linspace(0.0, 1.0, 17)[1:-1]
        mine = phase_states(ph, Y, t)
        theirs = affine_state(m, t).apply(X)
        for a, b in zip((mine.x, mine.v, mine.a), theirs, strict=True):
            assert np.allclose(a, b, rtol=1e-9, atol=1e-9 * (1 + np.abs(b).max())), k


def test_the_golden_polish_finds_a_peak_between_samples() -> None:
    """A min-jerk translation peaks at tau = 1/2 -+ 1/(2 sqrt 3), never a grid point: with only
    8 intervals the polished peak is still the analytic 10/sqrt(3) l / T^2."""
    raw = example_file("paper_case_study")
    raw["profile"] = "min_jerk"
    raw["route"] = [{"move_to": [1.8, 1.0], "duration_s": 1.5}]
    raw["goal"] = {"center": [1.8, 1.0]}
    p = plan_scenario(copy.deepcopy(raw))
    bf = check_plan(p.motion_map.to_dict(), raw, min_steps=8)
    peak = 0.2 * MinJerk.derivative_bounds[1] * math.hypot(1.8, 1.0) / 1.5**2
    assert bf.max_force is not None and bf.max_force.value == pytest.approx(peak, rel=1e-9)


def test_nearest_pair_by_kd_tree_is_exact_above_the_pair_limit() -> None:
    rng = np.random.default_rng(7)
    N = EXACT_PAIRS_MAX_N + 25
    x = rng.uniform(-5, 5, (3, N, 3))
    dmin, dmax, i, j = pair_extremes(x)
    for k in range(3):
        d = pdist(x[k])
        assert dmin[k] == pytest.approx(d.min(), rel=1e-12)
        assert np.linalg.norm(x[k, i[k]] - x[k, j[k]]) == pytest.approx(d.min(), rel=1e-12)
        assert 0.9 * d.max() <= dmax[k] <= d.max() * (1 + 1e-12)  # an actual pair


@pytest.mark.slow  # plans and brute-forces one scenario per planted fault: ~20 s
def test_checker_reports_planted_faults() -> None:
    """Each check fires: an obstacle on the path, a domain too small, a wrong goal, agents too
    close for the contraction, a phase too short for the force limit."""
    base = example_file("paper_case_study")
    p = plan_scenario(copy.deepcopy(base))
    md = p.motion_map.to_dict()
    X = p.scenario.positions

    def kinds(raw: dict[str, Any]) -> set[str]:
        return {v.split(":")[0] for v in violations(check_plan(md, raw, X))}

    raw = copy.deepcopy(base)
    raw["obstacles"].append({"name": "planted", "polygon": [[4, 0.8], [4.1, 0.8], [4.1, 0.9]]})
    assert kinds(raw) == {"obstacle"}
    raw = copy.deepcopy(base)
    raw["domain"]["polygon"] = [[-2, -6], [8, -6], [8, 2], [-2, 2]]
    assert kinds(raw) == {"domain"}
    raw = copy.deepcopy(base)
    raw["goal"]["center"] = [9.0, -3.9]
    assert kinds(raw) == {"goal"}
    raw = copy.deepcopy(base)
    raw["limits"]["min_separation_m"] = 0.31
    assert kinds(raw) == {"separation"}
    raw = copy.deepcopy(base)
    raw["limits"]["max_force_N"] = 1.69
    assert kinds(raw) == {"force"}
    raw = copy.deepcopy(example_file("paper_case_study_3d"))
    raw["limits"]["max_tilt_deg"] = 40.0
    p3 = plan_scenario(copy.deepcopy(example_file("paper_case_study_3d")))
    assert {v.split(":")[0] for v in violations(check_plan(p3.motion_map.to_dict(), raw))} == {
        "tilt"
    }


# --- the issue's examples against the certificate ------------------------------------------------


@pytest.mark.parametrize("raw", [FLAT_2D, FLAT_3D], ids=["2d", "3d"])
def test_issue_flat_swarm_is_not_certified(raw: dict[str, Any]) -> None:
    p = plan_scenario(copy.deepcopy(raw))
    bf = _brute(p, raw)
    assert violations(bf), "the checker must see the violation"
    assert not p.certificate.ok, _summary(p.certificate, bf)
    assert_certificate_holds(p.certificate, bf)


def test_issue_flat_swarm_minimum_time_holds() -> None:
    """Timed on every agent the plan peaks at 2 N / (1 + 1e-4)^2; timed on the hull's two ends
    it peaked at 2.0173 N, which a SAFE certificate must not allow."""
    p = plan_scenario(copy.deepcopy(FLAT_2D_MIN_TIME))
    bf = _brute(p, FLAT_2D_MIN_TIME)
    assert_certificate_holds(p.certificate, bf)
    assert p.certificate.ok, _summary(p.certificate, bf)


# --- the property tests --------------------------------------------------------------------------


def _property(raw: dict[str, Any]) -> None:
    note(f"scenario: {json.dumps(raw)}")  # printed with a failure: replay it with fleet plan
    p = _plan_or_skip(raw)
    event(f"{raw['name']}: {'SAFE' if p.certificate.ok else 'not safe'}")
    bf = _brute(p, raw)
    assert_certificate_holds(p.certificate, bf)


@pytest.mark.parametrize("name", sorted(FOUND))
def test_found_cases_hold(name: str) -> None:
    raw = FOUND[name]
    p = plan_scenario(copy.deepcopy(raw))
    assert_certificate_holds(p.certificate, _brute(p, raw))


@FAST
@given(raw=brute_force_scenarios(dim=2))
@example(raw=FLAT_2D)
@example(raw=FLAT_2D_MIN_TIME)
def test_2d_certified_plans_survive_brute_force(raw: dict[str, Any]) -> None:
    _property(raw)


# 3-D plans and their brute-force check: ~25 s of the fast loop; the 2-D variant stays in it
@pytest.mark.slow
@FAST
@given(raw=brute_force_scenarios(dim=3))
@example(raw=FLAT_3D)
def test_3d_certified_plans_survive_brute_force(raw: dict[str, Any]) -> None:
    _property(raw)


@pytest.mark.slow
@SLOW
@given(raw=st.sampled_from([2, 3]).flatmap(lambda d: brute_force_scenarios(dim=d)))
def test_many_certified_plans_survive_brute_force(raw: dict[str, Any]) -> None:
    _property(raw)


# --- edited plan documents (issue 11, item 4): nothing is trusted because a file states it ------


def _shift_scenario(doc: dict[str, Any], d: list[float]) -> None:
    """Move the scenario's start box and agents by d (m); the map is left as it was."""
    sc = doc["scenario"]
    sc["start"]["center"] = [c + e for c, e in zip(sc["start"]["center"], d, strict=True)]
    sc["agents"]["positions"] = [
        [c + e for c, e in zip(p, d, strict=True)] for p in sc["agents"]["positions"]
    ]


def _turn_reference(doc: dict[str, Any], rad: float) -> None:
    """Turn the map's reference yaw (and phase 0's start pose, which must equal it) by rad."""
    mm = doc["motion_map"]
    mm["reference"]["yaw_rad"] += rad
    mm["phases"][0]["from"]["yaw_rad"] += rad


def _shift_map(doc: dict[str, Any], d: list[float]) -> None:
    """Move every pose of the map by d (m); the scenario is left as it was."""
    mm = doc["motion_map"]
    mm["reference"]["center"] = [c + e for c, e in zip(mm["reference"]["center"], d, strict=True)]
    for ph in mm["phases"]:
        for end in ("from", "to"):
            ph[end]["center"] = [c + e for c, e in zip(ph[end]["center"], d, strict=True)]


def _shorten_phase(doc: dict[str, Any], k: int, factor: float) -> None:
    """Scale phase k's duration by factor, keeping the phases contiguous."""
    phases = doc["motion_map"]["phases"]
    phases[k]["duration_s"] *= factor
    t = 0.0
    for ph in phases:
        ph["t0_s"] = t
        t += ph["duration_s"]


def _recheck(doc: dict[str, Any]) -> tuple[Any, BruteForce]:
    """certify_document's certificate of an edited document, and the brute force of the same
    document (its map flown by its scenario's agents)."""
    cert = certify_document(copy.deepcopy(doc))
    return cert, check_plan(doc["motion_map"], doc["scenario"])


def test_edited_plan_with_the_swarm_shifted_is_not_certified() -> None:
    """The issue: start box and agents moved 0.7 m (here down): an agent enters O1 (-0.075 m
    at t = 2.907 s) and the swarm misses the goal by 0.315 m = 0.45 x 0.7."""
    doc = plan_to_document(plan_scenario(example_file("paper_case_study")))
    _shift_scenario(doc, [0.0, -0.7])
    cert, bf = _recheck(doc)
    assert bf.min_obstacle_clearance is not None
    assert bf.min_obstacle_clearance.value == pytest.approx(-0.075, abs=1e-6)
    assert bf.min_obstacle_clearance.t_s == pytest.approx(2.907, abs=2e-3)
    assert bf.goal_excess_m == pytest.approx(0.315, abs=1e-6)
    assert not cert.ok, _summary(cert, bf)
    assert_certificate_holds(cert, bf)


def test_edited_plan_with_the_reference_yaw_turned_is_not_certified() -> None:
    doc = plan_to_document(plan_scenario(example_file("paper_case_study")))
    _turn_reference(doc, math.radians(30.0))
    cert, bf = _recheck(doc)
    assert bf.goal_excess_m > 0.1
    assert not cert.ok, _summary(cert, bf)
    assert_certificate_holds(cert, bf)


EDITS = ("shift scenario", "turn reference", "shift map", "shorten phase")


@settings(FAST, max_examples=10)
@given(
    raw=st.sampled_from([2, 3]).flatmap(lambda d: brute_force_scenarios(dim=d)),
    edit=st.sampled_from(EDITS),
    amount=st.floats(1e-3, 1.0),
    sign=st.sampled_from([-1.0, 1.0]),
)
def test_edited_plans_are_certified_only_when_brute_force_agrees(
    raw: dict[str, Any], edit: str, amount: float, sign: float
) -> None:
    """A plan document edited by hand (scenario or map moved, the reference turned, a phase
    shortened) and re-certified as ``fleet check`` does: the verdict must hold under brute force."""
    note(f"scenario: {json.dumps(raw)}")
    p = _plan_or_skip(raw)
    doc = plan_to_document(p)
    dim = raw["dim"]
    amount *= sign
    length = float(max(raw["start"]["size"]))
    if edit == "shift scenario":
        _shift_scenario(doc, [amount * length] + [0.0] * (dim - 1))
    elif edit == "turn reference":
        _turn_reference(doc, amount)
    elif edit == "shift map":
        _shift_map(doc, [0.0] * (dim - 1) + [amount * length])
    else:
        _shorten_phase(doc, len(doc["motion_map"]["phases"]) - 1, 0.5 + 0.49 * abs(amount))
    try:
        cert, bf = _recheck(doc)
    except (ScenarioError, PlanFileError) as e:  # e.g. agents moved out of the domain
        event(f"edited document refused: {e.reasons[0].field}")
        return
    event(f"{edit}: {'SAFE' if cert.ok else 'not safe'}")
    assert_certificate_holds(cert, bf)


@pytest.mark.slow
@settings(max_examples=1, deadline=None)  # 400 agents, about 40 s each; new ones every run
@given(
    dim=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**16),
    layout=st.sampled_from(["grid", "random"]),
    scale=st.lists(st.floats(0.3, 2.0), min_size=3, max_size=3),
    yaw=st.floats(-180.0, 180.0),
)
def test_large_swarms_survive_brute_force(
    dim: int, seed: int, layout: str, scale: list[float], yaw: float
) -> None:
    """400 generated agents: the nearest pair by k-d tree, the actuators over every agent."""
    raw = example_file("paper_case_study" if dim == 2 else "paper_case_study_3d")
    raw["agents"] = {
        "generate": {"count": 400, "layout": layout, "min_spacing_m": 0.05, "seed": seed},
        "radius_m": raw["agents"]["radius_m"],
        "mass_kg": raw["agents"]["mass_kg"],
    }
    raw["route"][0]["scale"] = scale[:dim]
    raw["route"][0]["yaw_deg"] = yaw
    raw["goal"].pop("size", None)
    raw["goal"].pop("yaw_deg", None)
    raw["limits"]["min_separation_m"] = 0.01
    raw["limits"]["tracking_error_m"] = 0.0
    note(f"scenario: {json.dumps(raw)}")
    p = _plan_or_skip(raw)
    assert len(p.scenario.positions) > EXACT_PAIRS_MAX_N
    bf = check_plan(p.motion_map.to_dict(), raw, p.scenario.positions)
    assert_certificate_holds(p.certificate, bf)
