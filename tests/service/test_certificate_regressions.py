"""Regressions of issue 11: SAFE certificates an independent brute-force checker refuted.

Each case is either refused at validation or certified with a verdict that a fine-step brute-force
evaluation of every agent (the onboard evaluator) confirms inside the test.
"""

from __future__ import annotations

import copy
import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings

from firmware_sim.evaluator import affine_state, evaluate
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from service.certificate import MAX_EVALUATIONS, certify, prove_bound
from service.errors import PlanFileError, ScenarioError
from service.pipeline import certify_document, plan_scenario, plan_to_document
from service.scenario import GRAVITY_MPS2, load_scenario
from service.swarm import reference_stats
from tests.service.scenarios import paper
from tests.service.test_certificate import scenarios


def brute(m: MotionMap, X: np.ndarray, steps: int = 20_000) -> tuple[np.ndarray, ...]:
    """t (K,), x, v, a (K, N, dim) of every agent on a fine grid (the onboard evaluator)."""
    t = np.linspace(0.0, m.duration_s, steps + 1)
    x, v, a = affine_state(m, t).apply(X)
    return t, x, v, a


def near_flat(dim: int, duration_s: float | None) -> dict:
    """Issue 11 item 1: five agents, the middle one 4e-7 m off the line, stretched 1e6 times."""
    pts = [[-2, 0], [-1, 0], [0, 4e-7], [1, 0], [2, 0]]
    size = [4, 1e-6]
    scale = [1, 1e6]
    center = [0, 0]
    limits: dict = {"max_force_N": 2.0, "min_separation_m": 0.5}
    if dim == 3:  # thin vertically: the middle agent's thrust falls to zero and tilts over
        pts = [[-2, -1, 5.0], [2, -1, 5.0], [-2, 1, 5.0], [2, 1, 5.0], [0, 0, 5.0 + 4e-7]]
        size, scale, center = [4, 2, 1e-6], [1, 1, 1e6], [0, 0, 5.0]
        limits = {"min_thrust_N": 2.0, "max_thrust_N": 15.0, "min_separation_m": 0.5}
    step: dict = {"scale": scale}
    if duration_s is not None:
        step["duration_s"] = duration_s
    return {
        "name": "near_flat",
        "dim": dim,
        "agents": {"positions": pts, "radius_m": 1e-6, "mass_kg": 0.5},
        "limits": limits,
        "start": {"center": center, "size": size},
        "goal": {"center": center},
        "route": [step],
    }


def plan_or_refused(raw: dict):
    try:
        return plan_scenario(raw)
    except ScenarioError:
        return None


def test_near_flat_2d_swarm_force_is_exact_over_the_swarm() -> None:
    p = plan_or_refused(near_flat(2, 0.5))
    if p is None:
        return  # refused at validation: also a correct answer
    _, _, _, a = brute(p.motion_map, p.scenario.positions)
    real = float((p.scenario.mass_kg * np.linalg.norm(a, axis=-1)).max())
    assert real > 5.0  # the 5.03 N
    c = p.certificate
    assert not c.ok and any(v.constraint == "force" for v in c.violations)
    assert c.max_force_N >= real * (1 - 1e-3)  # a proven upper bound of what flies
    assert 2 in p.stats.hull.tolist()  # the agent off the line carries the peak


def test_near_flat_2d_minimum_time_respects_the_limit_at_every_agent() -> None:
    p = plan_or_refused(near_flat(2, None))
    if p is None:
        return
    _, _, _, a = brute(p.motion_map, p.scenario.positions)
    real = float((p.scenario.mass_kg * np.linalg.norm(a, axis=-1)).max())
    assert p.certificate.ok == (real <= 2.0)
    assert real <= 2.0  # the issue: 2.0173 N against 2 N
    assert p.certificate.max_force_N >= real


def test_near_flat_3d_swarm_thrust_and_tilt_are_exact_over_the_swarm() -> None:
    p = plan_or_refused(near_flat(3, 0.5))
    if p is None:
        return
    _, _, _, a = brute(p.motion_map, p.scenario.positions)
    w = a.copy()
    w[..., 2] += GRAVITY_MPS2
    lo = float((p.scenario.mass_kg * w[..., 2]).min())
    tilt = float(np.degrees(np.arctan2(np.linalg.norm(w[..., :2], axis=-1), w[..., 2])).max())
    assert lo < 2.0 or tilt > 45.0  # the plan is unsafe at some agent
    c = p.certificate
    assert not c.ok
    assert {v.constraint for v in c.violations} & {"min_thrust", "max_thrust", "tilt"}
    assert c.min_thrust_N <= lo + 1e-9


def spin_map(sc, duration_s: float, turn_rad: float) -> MotionMap:
    """A one-phase map that turns the start box by turn_rad in duration_s (no validation)."""
    ref = BoxPose(tuple(sc.start.center.tolist()), sc.start.yaw_rad, (1.0,) * sc.dim)
    end = BoxPose(tuple(sc.goal.center.tolist()), sc.start.yaw_rad + turn_rad, (1.0,) * sc.dim)
    return MotionMap(
        sc.dim, ref.center, ref.yaw_rad, (Phase(0.0, duration_s, "cycloid", ref, end),)
    )


def test_non_finite_accelerations_are_never_safe() -> None:
    raw = paper()
    raw["route"] = [{"yaw_deg": math.degrees(1e100), "duration_s": 1e-60, "move_to": [0, 0]}]
    raw["goal"] = {"center": [0, 0]}
    raw["obstacles"] = []
    p = plan_or_refused(raw)
    if p is not None:
        assert not p.certificate.ok
    # the certificate on its own, whatever validation lets through
    sc = load_scenario({**paper(), "goal": {"center": [0, 0]}})
    m = spin_map(sc, 1e-60, 1e100)
    with np.errstate(all="ignore"):
        _, _, _, a = brute(m, sc.positions, steps=200)
    assert not np.isfinite(a).all()  # what would fly is NaN or infinite
    c = certify(sc, m, sc.stats)
    assert not c.ok
    assert c.violations
    d = c.to_dict()
    assert d["ok"] is False
    assert all(v["status"] in ("violated", "unproven") for v in d["violations"])


def test_prove_bound_refuses_nan_samples_and_constants() -> None:
    def nan_at_half(t):
        return np.where(np.abs(t - 0.5) < 1e-3, np.nan, 0.0), np.zeros(len(t), dtype=int)

    assert prove_bound(nan_at_half, 0.0, 1.0, 1.0, 1.0, upper=True).status == "violated"

    def zero(t):
        return np.zeros(len(t)), np.zeros(len(t), dtype=int)

    for lip in (math.inf, math.nan):
        assert prove_bound(zero, 0.0, 1.0, lip, 1.0, upper=True).status == "unproven"


def far_away(offset: float):
    """Issue 11 item 3: a 1 m grid of agents near x = offset, 0.99999 m required.

    Validation may refuse such coordinates; the certificate must be sound on its own, so the
    scenario is validated near the origin and then moved (what a caller bypassing validation, or
    a future looser validation, would hand the certificate).
    """
    raw = {
        "name": "far",
        "dim": 2,
        "agents": {
            "positions": [[x, y] for x in (-0.5, 0.5) for y in (-0.5, 0.5)],
            "radius_m": 1e-6,
            "mass_kg": 0.5,
        },
        "limits": {"max_force_N": 5.0, "min_separation_m": 0.99999},
        "start": {"center": [0.0, 0.0], "size": [1.0, 1.0]},
        "goal": {"center": [3.0, 1.0]},
        "route": [{"move_to": [3.0, 1.0], "yaw_deg": 30.0, "duration_s": 3.0}],
    }
    sc = load_scenario(raw)
    shift = np.array([offset, 0.0])
    X = sc.positions + shift
    sc = replace(
        sc,
        positions=X,
        stats=reference_stats(X),
        start=replace(sc.start, center=sc.start.center + shift),
        goal=replace(sc.goal, center=sc.goal.center + shift),
    )
    ref = BoxPose(tuple(sc.start.center.tolist()), 0.0, (1.0, 1.0))
    end = BoxPose(tuple(sc.goal.center.tolist()), math.radians(30.0), (1.0, 1.0))
    m = MotionMap(2, ref.center, 0.0, (Phase(0.0, 3.0, "cycloid", ref, end),))
    return sc, m


def test_large_coordinates_make_separation_unproven_not_safe() -> None:
    sc, m = far_away(1e12)
    c = certify(sc, m, sc.stats)
    assert not c.ok
    sep = [v for v in c.violations if v.constraint == "separation"]
    assert sep and sep[0].status == "unproven"
    # what flies: the local frame keeps the agents 1 m apart within the stated rounding bound,
    # and the scalar evaluator (what a vehicle runs) agrees with the vectorised one
    _, x, _, _ = brute(m, sc.positions, steps=2000)
    d = np.linalg.norm(x[:, 0] - x[:, 1], axis=-1)
    assert np.all(np.abs(d - 1.0) <= (1.0 - c.min_separation_m) / 2)
    for tk in np.linspace(0, m.duration_s, 7):
        xs = np.array([evaluate(m, float(tk), X)[0] for X in sc.positions])
        np.testing.assert_allclose(
            affine_state(m, tk).apply(sc.positions)[0][0], xs, rtol=0, atol=1e-3
        )


def test_normal_coordinates_are_unchanged_by_the_rounding_bound() -> None:
    sc, m = far_away(10.0)
    c = certify(sc, m, sc.stats)
    assert c.ok
    assert c.min_separation_m == pytest.approx(1.0, abs=1e-12)


def edited(doc: dict, how: str) -> dict:
    doc = copy.deepcopy(doc)
    if how == "shift":  # the start box and the agents moved by 0.7 m, the map left alone
        sc = doc["scenario"]
        sc["start"]["center"] = [v + 0.7 for v in sc["start"]["center"]]
        sc["agents"]["positions"] = [[x + 0.7, y + 0.7] for x, y in sc["agents"]["positions"]]
    else:
        turn = math.radians(30.0)
        mm = doc["motion_map"]
        mm["reference"]["yaw_rad"] += turn
        mm["phases"][0]["from"]["yaw_rad"] += turn
    return doc


@pytest.mark.parametrize("how", ["shift", "yaw"])
def test_an_edited_plan_is_not_certified(how: str) -> None:
    p = plan_scenario(paper())
    doc = edited(plan_to_document(p), how)
    try:
        c = certify_document(doc)
    except PlanFileError:
        return  # refused: a correct answer
    assert not c.ok
    assert any(v.constraint == "consistency" for v in c.violations)
    # brute force: the edited plan really flies some agent outside the goal box
    from service.pipeline import load_plan_document

    lp = load_plan_document(doc)
    m, sc = lp.motion_map, lp.scenario
    xs = np.array([evaluate(m, m.duration_s, X)[0] for X in sc.positions])
    goal_half = np.asarray(sc.goal.size) / 2
    assert np.max(np.abs(xs - sc.goal.center) - goal_half) > 0.1


@settings(
    max_examples=15,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)
@given(raw=scenarios(2))
def test_reported_figures_are_proven_bounds(raw: dict) -> None:
    """Min figures are <= the brute-force minimum, max figures >= the brute-force maximum."""
    p = plan_or_refused(raw)
    if p is None:
        return
    c, m, sc = p.certificate, p.motion_map, p.scenario
    t, _, _, a = brute(m, sc.positions, steps=4000)
    force = float((sc.mass_kg * np.linalg.norm(a, axis=-1)).max())
    assert c.max_force_N >= force - 1e-12
    # the box: the images of the start box's corners, by the evaluator (not the certificate's
    # own box_pose_at), in counter-clockwise order
    half = sc.start.size / 2
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    cy, sy = math.cos(sc.start.yaw_rad), math.sin(sc.start.yaw_rad)
    corners0 = local @ np.array([[cy, -sy], [sy, cy]]).T + sc.start.center
    corners, _, _ = affine_state(m, t).apply(corners0)
    boxes = shapely.polygons(corners)

    for ob in sc.world.obstacles:
        true_min = float(shapely.distance(boxes, ob.polygon).min()) - sc.inflation_m
        assert c.min_obstacle_clearance_m <= true_min + 1e-12
    if sc.world.domain is not None:
        inside = shapely.contains(sc.world.domain.polygon, boxes)
        assert inside.all() or c.min_domain_clearance_m < 0
        if inside.all():
            d = float(shapely.distance(boxes, sc.world.domain.polygon.exterior).min())
            assert c.min_domain_clearance_m <= d - sc.inflation_m + 1e-12


def test_a_lane_without_slack_ends_unproven_within_the_budget() -> None:
    """Issue 11 item 6: walls touching the inflated box exactly."""
    raw = paper()
    raw["obstacles"] = []
    raw["route"] = [{"move_to": [6.0, 0.0], "duration_s": 3.0}]
    raw["goal"] = {"center": [6.0, 0.0]}
    infl = raw["agents"]["radius_m"] + raw["limits"].get("tracking_error_m", 0.0)
    top = 1.0 + infl
    raw["obstacles"] = [
        {"name": "north", "polygon": [[-0.5, top], [7.5, top], [7.5, top + 1], [-0.5, top + 1]]}
    ]
    p = plan_or_refused(raw)
    if p is None:
        return
    c = p.certificate
    assert not c.ok
    ob = [v for v in c.violations if v.constraint == "obstacle"]
    assert ob and ob[0].status in ("unproven", "violated")
    assert c.evaluations <= 4 * MAX_EVALUATIONS * max(1, len(p.motion_map.phases))


def test_a_small_polygon_far_from_the_origin_keeps_every_vertex() -> None:
    """A closing-ring test with a relative tolerance dropped the 4th vertex of a 1 cm square at
    1 km (found by the brute-force suite): the obstacle became a triangle and the box's clearance
    was overstated by 1 mm."""
    from service.geometry import make_polygon

    sq = [
        [-999.794, -999.80375],
        [-999.784, -999.80375],
        [-999.784, -999.79625],
        [-999.794, -999.79625],
    ]
    poly, why = make_polygon(sq, "obstacles[0].polygon")
    assert why is None and poly is not None
    assert len(poly.exterior.coords) == 5  # four vertices and the closing point
    assert poly.area == pytest.approx(0.01 * 0.0075, rel=1e-6)
    closed, _ = make_polygon([*sq, sq[0]], "obstacles[0].polygon")
    assert closed is not None and closed.equals(poly)


def test_a_tilted_row_of_agents_is_certified_over_every_agent() -> None:
    """A row at 30 deg is collinear up to rounding: a few kept points and a slack, not all N."""
    n = 2000
    u = np.linspace(-1.0, 1.0, n)
    c, s_ = math.cos(math.radians(30)), math.sin(math.radians(30))
    pts = np.stack([u * c, u * s_], axis=1)
    raw = {
        "name": "row",
        "dim": 2,
        "agents": {"positions": pts.tolist(), "radius_m": 1e-4, "mass_kg": 0.2},
        "limits": {"max_force_N": 2.0, "min_separation_m": 2e-4},
        "start": {"center": [0.0, 0.0], "size": [2.0, 1e-3], "yaw_deg": 30.0},
        "goal": {"center": [3.0, 1.0]},
        "route": [{"move_to": [3.0, 1.0], "scale": [0.8, 1.0], "yaw_deg": 60.0}],
    }
    p = plan_or_refused(raw)
    if p is None:
        return
    assert len(p.stats.hull) <= 8 and p.stats.hull_slack_m < 1e-12
    _, _, _, a = brute(p.motion_map, p.scenario.positions, steps=4000)
    force = float((p.scenario.mass_kg * np.linalg.norm(a, axis=-1)).max())
    assert p.certificate.max_force_N >= force
    assert p.certificate.ok and force <= 2.0  # minimum time, proven over all 2000 agents


def _contracted_pair(pair_along_y: bool) -> dict:
    """Two agents 0.1 m apart (along x or y) and a column of agents 1 m apart along y, the box
    squeezed to 5 % along y: sigma_min(Q) x 0.1 m = 5 mm is below the 20 mm limit either way."""
    pair = [[0.0, 0.0], [0.0, 0.1]] if pair_along_y else [[0.0, 0.0], [0.1, 0.0]]
    column = [[1.0, y] for y in (-2.0, -1.0, 0.0, 1.0, 2.0)]
    return {
        "name": "contracted_pair",
        "dim": 2,
        "agents": {"positions": pair + column, "radius_m": 0.001, "mass_kg": 0.2},
        "limits": {"max_force_N": 20.0, "min_separation_m": 0.02},
        "start": {"center": [0.5, 0.0], "size": [1.2, 4.4]},
        "goal": {"center": [0.5, 0.0], "size": [1.2, 0.22]},
        "route": [{"scale": [1.0, 0.05], "duration_s": 2.0}],
    }


@pytest.mark.parametrize("pair_along_y", [True, False])
def test_separation_is_violated_only_with_a_witness_pair(pair_along_y: bool) -> None:
    """sigma_min(Q) x (closest reference pair) is a sufficient bound: when it fails but every
    real pair stays apart, the verdict is unproven (never SAFE, never a false 'violated')."""
    p = plan_scenario(_contracted_pair(pair_along_y))
    sep = [v for v in p.certificate.violations if v.constraint == "separation"]
    assert not p.certificate.ok and len(sep) == 1
    _, x, _, _ = brute(p.motion_map, p.scenario.positions, steps=2000)
    d = np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=-1)
    d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    real_min = float(d.min()) - 2 * p.scenario.limits.tracking_error_m
    if pair_along_y:
        assert real_min < 0.02 and sep[0].status == "violated"
    else:
        assert real_min >= 0.02 and sep[0].status == "unproven"
