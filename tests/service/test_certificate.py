"""The certificate against brute force: safe means safe at every sample, and planted faults
are always reported.  2-D and 3-D, random swarms, maps and obstacles (hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from firmware_sim.evaluator import affine_state
from service.errors import ScenarioError
from service.pipeline import plan_scenario
from service.planner import Plan
from service.scenario import GRAVITY_MPS2
from tests.service.scenarios import paper

SETTINGS = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much]
)


@st.composite
def scenarios(draw, dim: int) -> dict:
    """A random scenario: a few agents, 1-3 route phases, up to 3 box obstacles."""
    size = [draw(st.floats(1.0, 3.0)) for _ in range(dim)]
    n = draw(st.integers(2, 10))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    pts = rng.uniform(-0.5, 0.5, (n, dim)) * size
    assume(np.min(pdist(pts)) > 0.1)
    route = []
    for _ in range(draw(st.integers(1, 3))):
        step = {"move_to": [draw(st.floats(-6, 6)) for _ in range(dim)]}
        if dim == 3:
            step["move_to"][2] = draw(st.floats(3, 8))
        if draw(st.booleans()):
            step["scale"] = [draw(st.floats(0.4, 1.5)) for _ in range(dim)]
        if draw(st.booleans()):
            step["yaw_deg"] = draw(st.floats(-90, 90))
        if draw(st.booleans()):
            step["duration_s"] = draw(st.floats(0.5, 4.0))
        route.append(step)
    obstacles = []
    for k in range(draw(st.integers(0, 3))):
        cx, cy = draw(st.floats(-8, 8)), draw(st.floats(-8, 8))
        w, h = draw(st.floats(0.2, 2)), draw(st.floats(0.2, 2))
        ob = {
            "name": f"B{k}",
            "polygon": [[cx - w, cy - h], [cx + w, cy - h], [cx + w, cy + h], [cx - w, cy + h]],
        }
        if dim == 3:
            ob["z_range"] = [0.0, draw(st.floats(1.0, 12.0))]
        obstacles.append(ob)
    limits = {"min_separation_m": 0.04, "tracking_error_m": draw(st.sampled_from([0.0, 0.01]))}
    if dim == 2:
        limits["max_force_N"] = draw(st.floats(1.0, 10.0))
    else:
        limits.update(min_thrust_N=2.0, max_thrust_N=15.0)
    center = [0.0] * dim
    if dim == 3:
        center[2] = 5.0
        pts[:, 2] += 5.0
    raw = {
        "name": "random",
        "dim": dim,
        "agents": {"positions": pts.tolist(), "radius_m": 0.02, "mass_kg": 0.5},
        "limits": limits,
        "start": {"center": center, "size": size},
        "goal": {"center": route[-1]["move_to"]},
        "obstacles": obstacles,
        "domain": {"polygon": [[-12, -12], [12, -12], [12, 12], [-12, 12]]},
        "route": route,
    }
    if dim == 3:
        raw["domain"]["z_range"] = [0.0, 14.0]
    return raw


def brute_force_violations(p: Plan, steps_per_phase: int = 1500) -> list[str]:
    """Check every agent at a fine step: separation, actuators, obstacles, domain."""
    sc, m = p.scenario, p.motion_map
    t = np.concatenate([np.linspace(ph.t0_s, ph.t1_s, steps_per_phase) for ph in m.phases])
    x, _, a = affine_state(m, t).apply(sc.positions)
    out = []
    lim = sc.limits
    if len(sc.positions) > 1:
        dmin = min(float(np.min(pdist(xk))) for xk in x)
        if dmin < lim.min_separation_m + 2 * lim.tracking_error_m - 1e-9:
            out.append(f"separation {dmin}")
    if sc.dim == 2:
        f = sc.mass_kg * np.linalg.norm(a, axis=-1)
        if f.max() > lim.max_force_N * (1 + 1e-9):
            out.append(f"force {f.max()}")
    else:
        w = a.copy()
        w[..., 2] += GRAVITY_MPS2
        f = sc.mass_kg * np.linalg.norm(w, axis=-1)
        if f.max() > lim.max_thrust_N * (1 + 1e-9) or f.min() < lim.min_thrust_N * (1 - 1e-9):
            out.append(f"thrust [{f.min()}, {f.max()}]")
        tilt = np.arctan2(np.linalg.norm(w[..., :2], axis=-1), w[..., 2])
        if tilt.max() > lim.max_tilt_rad + 1e-9:
            out.append(f"tilt {np.degrees(tilt.max())}")
    pts = x.reshape(-1, sc.dim)
    sp = shapely.points(pts[:, :2])
    r = sc.inflation_m
    for ob in sc.world.obstacles:
        d = shapely.distance(sp, ob.polygon)
        if sc.dim == 3 and ob.z_range is not None:
            dz = np.maximum(0.0, np.maximum(ob.z_range[0] - pts[:, 2], pts[:, 2] - ob.z_range[1]))
            d = np.hypot(d, dz)
        if d.min() < r - 1e-9:
            out.append(f"obstacle {ob.name} {d.min()}")
    dom = sc.world.domain
    if dom is not None:
        inside = shapely.contains(dom.polygon, sp)
        db = shapely.distance(sp, dom.polygon.exterior)
        if (~inside).any() or db.min() < r - 1e-9:
            out.append("domain")
    return out


def _plan_or_skip(raw: dict) -> Plan:
    try:
        return plan_scenario(raw)
    except ScenarioError:
        assume(False)
        raise


# hypothesis against the brute-force checker, ~20 s of CPU for both dims; the fast loop
# keeps the FAST variants in test_certificate_bruteforce.py
@pytest.mark.slow
@pytest.mark.parametrize("dim", [2, 3])
@SETTINGS
@given(data=st.data())
def test_whenever_the_certificate_says_safe_brute_force_finds_nothing(dim, data) -> None:
    p = _plan_or_skip(data.draw(scenarios(dim)))
    if p.certificate.ok:
        assert brute_force_violations(p) == []
    else:  # and whatever brute force finds, the certificate had reported
        found = brute_force_violations(p)
        kinds = {v.constraint for v in p.certificate.violations}
        for f in found:
            name = f.split()[0]
            expect = {
                "force": {"force"},
                "thrust": {"max_thrust", "min_thrust"},
                "separation": {"separation"},
                "obstacle": {"obstacle"},
                "tilt": {"tilt"},
                "domain": {"domain"},
            }[name]
            assert kinds & expect, (f, kinds)


@pytest.mark.parametrize("dim", [2, 3])
@SETTINGS
@given(data=st.data(), factor=st.floats(0.3, 0.9))
def test_a_duration_shorter_than_the_minimum_is_always_reported(dim, data, factor) -> None:
    raw = data.draw(scenarios(dim))
    for step in raw["route"]:
        step.pop("duration_s", None)
    p = _plan_or_skip(raw)
    k = data.draw(st.integers(0, len(p.phases) - 1))
    planted = p.phases[k].min_duration_s * factor
    assume(planted >= 1e-3)  # shorter durations are refused at validation (docs/scenario.md)
    raw["route"][k]["duration_s"] = planted
    bad = plan_scenario(raw)
    kinds = {(v.constraint, v.phase) for v in bad.certificate.violations}
    actuator = {"force", "max_thrust", "min_thrust", "tilt"}
    assert any(c in actuator and ph == k for c, ph in kinds), kinds


@pytest.mark.parametrize("dim", [2, 3])
@SETTINGS
@given(data=st.data(), where=st.floats(0.2, 0.8))
def test_an_obstacle_across_the_path_is_always_reported(dim, data, where) -> None:
    raw = data.draw(scenarios(dim))
    raw["obstacles"] = []
    p = _plan_or_skip(raw)
    # plant a small obstacle right on the box centre's path, mid-phase
    k = data.draw(st.integers(0, len(p.motion_map.phases) - 1))
    ph = p.motion_map.phases[k]
    c = affine_state(p.motion_map, ph.t0_s + where * ph.duration_s)
    centre = c.Q[0] @ np.array(p.motion_map.reference_center) + c.D[0]
    assume(np.linalg.norm(np.subtract(ph.end.center, ph.start.center)[:2]) > 0.5)
    ob = {
        "name": "planted",
        "polygon": [
            [centre[0] - 0.05, centre[1] - 0.05],
            [centre[0] + 0.05, centre[1] - 0.05],
            [centre[0] + 0.05, centre[1] + 0.05],
            [centre[0] - 0.05, centre[1] + 0.05],
        ],
    }
    if dim == 3:
        ob["z_range"] = [0.0, 14.0]
    raw["obstacles"] = [ob]
    try:
        bad = plan_scenario(raw)
    except ScenarioError as e:  # the planted box may also cover the start or the goal
        assert any("planted" in str(r) for r in e.reasons)
        return
    assert any(
        v.constraint == "obstacle" and "planted" in v.binding for v in bad.certificate.violations
    )


def test_agents_too_close_for_the_contraction_are_reported() -> None:
    raw = paper()
    raw["limits"]["min_separation_m"] = 0.4  # 0.667 m spacing x 0.45 = 0.3 m < 0.4 m
    p = plan_scenario(raw)
    sep = [v for v in p.certificate.violations if v.constraint == "separation"]
    assert sep and sep[0].t_s == pytest.approx(1.0) and "agents" in sep[0].binding
    assert "0.6" in sep[0].fix  # contract less: every scale >= 0.6


def test_a_fold_is_refused() -> None:
    raw = paper()
    raw["route"][0]["scale"] = [0.5, 0.0]
    with pytest.raises(ScenarioError, match="fold"):
        plan_scenario(raw)


def test_communication_range_is_checked() -> None:
    raw = paper()
    raw["limits"]["max_separation_m"] = 2.5  # the reference diagonal is 2.83 m
    p = plan_scenario(raw)
    assert any(v.constraint == "max_separation" for v in p.certificate.violations)


def test_goal_mismatch_is_reported() -> None:
    raw = paper()
    raw["goal"]["center"] = [9.0, -3.9]
    p = plan_scenario(raw)
    assert any(v.constraint == "goal" for v in p.certificate.violations)


def test_paper_case_study_margins() -> None:
    c = plan_scenario(paper()).certificate
    assert c.ok
    assert c.min_separation_m == pytest.approx(0.3, abs=1e-9)  # 0.667 m x 0.45
    assert c.min_obstacle_clearance_m == pytest.approx(0.24, abs=1e-9)  # 0.25 m gap to O1 - r
    assert c.max_force_N == pytest.approx(6.7672 / 4, rel=1e-3)
    assert c.min_det_Q == pytest.approx(0.225)
    assert math.isclose(c.goal_error_m, 0.0, abs_tol=1e-12)


def test_unproven_is_never_reported_as_safe() -> None:
    from service.certificate import prove_bound

    # f(t) = 1 - |t - 0.5| peaks at exactly 1: with a limit of 1 a proof cannot close the slack
    def f(t):
        return 1.0 - np.abs(t - 0.5) * 1e-12, np.zeros(len(t), dtype=int)

    pr = prove_bound(f, 0.0, 1.0, 1.0, 1.0, upper=True)
    assert pr.status == "unproven"
    pr = prove_bound(f, 0.0, 1.0, 1.0, 1.1, upper=True)
    assert pr.status == "ok" and pr.bound <= 1.1
    pr = prove_bound(f, 0.0, 1.0, 1.0, 0.9, upper=True)
    assert pr.status == "violated"


# -- maps that start where the fleet is ----------------------------------------------------


def _chained_pair() -> tuple[Plan, Plan]:
    from service.resume import chained_plan

    first = plan_scenario(paper())
    raw = {k: v for k, v in paper().items() if k not in ("agents", "start", "goal", "route")}
    raw.update(
        name="back",
        start={"from_mission": "first"},
        goal={"center": [0.0, 0.0], "size": [2.0, 2.0], "yaw_deg": 0.0},
        route=[{"move_to": [7.0, 1.0]}, {"move_to": [1.8, 1.0]}, {"move_to": [0.0, 0.0]}],
    )
    raw["route"].append({"scale": [1.0, 1.0]})
    return first, chained_plan(first, raw)


def test_a_chained_map_is_certified_from_its_first_pose() -> None:
    from service.certificate import certify

    _, second = _chained_pair()
    cert = certify(second.scenario, second.motion_map, second.stats)
    assert cert.ok, [v.message() for v in cert.violations]
    # the box is the contracted one from the first pose on: the corridor above O1 is passed with
    # the case study's own margin (0.25 m gap less the radius)
    assert cert.min_obstacle_clearance_m == pytest.approx(0.24, abs=1e-9)


def test_a_map_not_starting_at_the_scenarios_start_pose_fails_consistency() -> None:
    from service.certificate import certify

    first, second = _chained_pair()
    # the chained map against the first mission's scenario (which starts at the reference box)
    cert = certify(first.scenario, second.motion_map, first.stats)
    bad = [v for v in cert.violations if v.constraint == "consistency"]
    assert bad and "first pose" in bad[0].fix
    # the first map against the chained scenario (which starts at the goal pose)
    cert = certify(second.scenario, first.motion_map, second.stats)
    bad = [v for v in cert.violations if v.constraint == "consistency"]
    assert bad and "first pose" in bad[0].fix
