"""The route planner solves what it must, refuses what it cannot, and every plan it returns
passes the brute-force sampling check."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import ScenarioError
from service.pipeline import plan_scenario, plan_to_document
from service.route_planner import NoRouteError, narrowest_passage_m, plan_route
from service.scenario import load_scenario
from tests.service import route_scenarios as rs
from tests.service.scenarios import paper
from tests.service.test_certificate import brute_force_violations


def solved(raw: dict):
    p = plan_scenario(raw)
    assert p.route_search is not None
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    assert brute_force_violations(p, 600) == []
    return p


def test_paper_case_study_without_its_route_beats_both_hand_made_times() -> None:
    raw = paper()
    del raw["route"]
    p = solved(raw)
    assert p.motion_map.duration_s <= 6.5
    assert p.motion_map.duration_s < 5.47
    # it ends in the goal box, contracted to the goal's size
    np.testing.assert_allclose(p.motion_map.final_pose.center, [9.0, -4.0], atol=1e-12)
    np.testing.assert_allclose(p.motion_map.final_pose.scale, [0.5, 0.45], atol=1e-12)
    doc = plan_to_document(p)
    assert doc["route_planner"]["automatic"] is True


def test_a_passage_narrower_than_the_swarm_needs_a_contraction() -> None:
    p = solved(rs.narrow_passage(1.0))
    assert min(p.route_search.shape.scale) * 2.0 < 1.0  # the 2 m swarm fits a 1 m gap


def test_a_long_thin_swarm_turns_through_a_diagonal_slot() -> None:
    p = solved(rs.diagonal_slot())
    yaw = p.route_search.shape.yaw_rad
    assert abs(math.remainder(yaw - math.pi / 4, math.pi)) < math.radians(3)


def test_3d_gaps_at_different_heights() -> None:
    p = solved(rs.gaps_at_two_heights())
    z = [ph.end.center[2] for ph in p.motion_map.phases]
    assert max(z) > 6.0 and min(z[:-1]) < 4.5  # up through the first window, down for the second


def test_the_hand_routes_of_the_shape_changing_scenarios_certify() -> None:
    for raw, route in (
        (rs.turn_slot_turn_back(), rs.turn_slot_turn_back_route()),
        (rs.two_windows_3d(), rs.two_windows_3d_route()),
    ):
        raw["route"] = route
        p = plan_scenario(raw)
        assert p.certificate.ok, [v.message() for v in p.certificate.violations]


def test_the_shape_changes_along_the_route_to_turn_through_a_slot_and_back() -> None:
    p = solved(rs.turn_slot_turn_back())
    rsr = p.route_search
    assert rsr.candidates_with_route == 0  # no single travelling shape passes
    yaws = [math.degrees(s.yaw_rad) for s in rsr.shapes]
    assert yaws[0] == pytest.approx(0.0) and yaws[-1] == pytest.approx(0.0)
    assert any(abs(y - 45.0) < 3.0 for y in yaws)
    # the box files through both corridors unturned and passes the slot turned
    for ph in p.motion_map.phases:
        for s in np.linspace(0.0, 1.0, 41):
            c = (1 - s) * np.asarray(ph.start.center) + s * np.asarray(ph.end.center)
            yaw = math.degrees((1 - s) * ph.start.yaw_rad + s * ph.end.yaw_rad)
            if 8.0 <= abs(c[0]) <= 14.0:
                assert abs(yaw) < 1e-9
            if abs(c[0]) <= 3.0:
                assert abs(yaw - 45.0) < 3.0


def test_3d_height_changes_in_the_plain_gap_between_two_walls() -> None:
    p = solved(rs.two_windows_3d())
    for ph in p.motion_map.phases:
        for s in np.linspace(0.0, 1.0, 41):
            c = (1 - s) * np.asarray(ph.start.center) + s * np.asarray(ph.end.center)
            if 4.0 <= c[0] <= 5.0:
                assert 5.0 < c[2] < 7.0  # through the high window
            if 10.0 <= c[0] <= 11.0:
                assert 2.0 < c[2] < 4.0  # through the low window


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), count=st.sampled_from([10, 30]))
def test_random_fields_with_a_passage_are_solved(seed: int, count: int) -> None:
    solved(rs.random_field(seed, count, corridor=True))


def test_no_route_says_why_in_words_a_user_can_act_on() -> None:
    with pytest.raises(NoRouteError) as e:
        plan_scenario(rs.blocked())
    msg = str(e.value)
    assert "narrowest passage" in msg and "0 m wide" in msg and "needs" in msg
    with pytest.raises(NoRouteError) as e:
        plan_scenario(rs.narrow_passage(1.0, spacing_ok=False))  # may contract only to 0.9
    assert "is 1 m wide" in str(e.value) and "needs 1.84 m" in str(e.value)


def test_narrowest_passage_is_measured() -> None:
    assert narrowest_passage_m(load_scenario(rs.narrow_passage(1.3))) == pytest.approx(
        1.3, abs=1e-6
    )


def test_the_budget_bounds_the_search_with_a_clear_message() -> None:
    raw = paper()
    del raw["route"]
    sc = load_scenario(raw)
    with pytest.raises(NoRouteError, match="budget"):
        plan_route(sc, expired=lambda: True)
    with pytest.raises(NoRouteError, match="budget"):
        plan_route(sc, max_candidates=0)


def test_the_search_is_deterministic() -> None:
    raw = rs.random_field(7, 20)
    a, b = plan_scenario(raw), plan_scenario(raw)
    assert a.motion_map == b.motion_map


@pytest.mark.slow  # two route searches, one with 2500 agents: ~12 s CPU
def test_planning_does_not_depend_on_the_number_of_agents() -> None:
    raw = paper()
    del raw["route"]
    raw["agents"]["radius_m"] = 0.0005
    small = plan_scenario(raw)
    # 2500 agents on a grid with the same corners and the same contraction limit (the required
    # separation scaled with the spacing): the hull, the shapes and the route are the same
    raw["agents"] = {
        "generate": {"count": 2500, "layout": "grid", "min_spacing_m": 0.04},
        "radius_m": 0.0005,
        "mass_kg": 0.2,
    }
    raw["limits"]["min_separation_m"] = 0.02 * (2 / 49) / (2 / 3)
    big = plan_scenario(raw)
    assert big.route_search.candidates_tried == small.route_search.candidates_tried
    assert big.route_search.shape == small.route_search.shape
    assert big.motion_map.duration_s == pytest.approx(small.motion_map.duration_s, rel=1e-9)


def test_a_hand_made_route_is_kept_unless_asked() -> None:
    p = plan_scenario(paper())
    assert p.route_search is None and p.motion_map.duration_s == 6.5
    auto = plan_scenario(paper(), auto_route=True)
    assert auto.route_search is not None and auto.motion_map.duration_s < 6.5


def test_scenario_errors_still_come_first() -> None:
    raw = rs.blocked()
    raw["limits"]["max_forse_N"] = 1
    with pytest.raises(ScenarioError, match="unknown key"):
        plan_scenario(raw)


def _imported_modules(module: str) -> set[str]:
    import ast
    import importlib.util

    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin is not None
    tree = ast.parse(Path(spec.origin).read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):  # late imports inside functions count too
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_planner_and_route_planner_do_not_import_each_other() -> None:
    assert "service.route_planner" in _imported_modules("service.planner")
    assert "service.planner" not in _imported_modules("service.route_planner")
    shared = _imported_modules("service.route_timing")
    assert not {"service.planner", "service.route_planner"} & shared


def test_the_cheap_timing_bound_never_exceeds_the_minimum_time() -> None:
    from service.route_timing import minimum_time_lower_bound_s, phase_timings, route_poses

    for raw, route in ((paper(), None), (rs.two_windows_3d(), rs.two_windows_3d_route())):
        if route is not None:
            raw["route"] = route
        sc = load_scenario(raw)
        poses = route_poses(sc)
        profiles = [step.profile for step in sc.route]
        hull_X = sc.positions[sc.stats.hull]
        exact = sum(t.min_duration_s for t in phase_timings(sc, poses, profiles, hull_X))
        bound = minimum_time_lower_bound_s(sc, poses, profiles, hull_X)
        assert exact * 0.95 < bound <= exact


def _sampled_clearance(space, a, b, samples: int = 801) -> float:
    """Least clearance of the box over a dense grid of the phase's progress, m."""
    s = np.linspace(0.0, 1.0, samples)
    ca, cb = np.asarray(a.center), np.asarray(b.center)
    c = ca[None, :] + s[:, None] * (cb - ca)[None, :]
    yaw = a.yaw_rad + s * (b.yaw_rad - a.yaw_rad)
    sa, sb = np.asarray(a.scale), np.asarray(b.scale)
    half = (sa[None, :] + s[:, None] * (sb - sa)[None, :]) * space.half0[None, :]
    d, _ = space.world.obstacle_clearance(c, yaw, half)
    return float(np.min(np.minimum(d, space.world.domain_clearance(c, yaw, half))))


@pytest.mark.parametrize("dim", [2, 3])
def test_the_swept_box_test_is_sound_and_exact_without_slopes(dim: int) -> None:
    from firmware_sim.motion_map import BoxPose
    from service.route_planner import _Space

    raw = rs.random_field(3, 40, corridor=False) if dim == 2 else rs.random_field_3d(3, 40)
    space = _Space(load_scenario(raw))
    rng = np.random.default_rng(1)
    said_clear = said_blocked = 0
    for _ in range(100):
        ca = [rng.uniform(0, 20), rng.uniform(-6, 6)] + ([rng.uniform(2, 9)] if dim == 3 else [])
        cb = [x + rng.uniform(-4, 4) for x in ca]
        if dim == 3 and rng.random() < 0.5:
            cb[2] = ca[2]  # level legs: the test is exact there
        yaw = float(rng.uniform(-1, 1))
        turn = float(rng.choice([0.0, rng.uniform(-1, 1)]))
        sa = tuple(rng.uniform(0.2, 1.0, dim))
        sb = tuple(rng.uniform(0.2, 1.0, dim))
        a, b = BoxPose(tuple(ca), yaw, sa), BoxPose(tuple(cb), yaw + turn, sb)
        clear = space.swept_clear(a, b)
        d = _sampled_clearance(space, a, b)
        if clear:
            said_clear += 1
            assert d >= space.need - 1e-9  # sound: never clear when a box comes too close
        else:
            said_blocked += 1
            if turn == 0.0 and (dim == 2 or ca[2] == cb[2]):
                assert d < space.need + 0.02  # exact: blocked only when it really is
    assert said_clear >= 5 and said_blocked >= 5


def test_a_shape_change_where_the_planner_allows_it_is_clear() -> None:
    from firmware_sim.motion_map import BoxPose
    from service.route_planner import Shape, _inner_points, _Space

    sc = load_scenario(rs.turn_slot_turn_back())
    space = _Space(sc)
    a = Shape((1.0, 1.0), 0.0)
    b = Shape((0.81, 0.81), math.pi / 4)
    c = Shape((0.81, 1.0), 0.0)
    for x, y in ((a, b), (a, c), (b, c)):
        reg = space.morph_region(x, y, None)
        pts = _inner_points(reg.region)
        assert len(pts) >= 2  # both rooms (and the start and goal areas)
        for p in pts:
            pa = BoxPose(tuple(p), x.yaw_rad, x.scale)
            pb = BoxPose(tuple(p), y.yaw_rad, y.scale)
            assert space.swept_clear(pa, pb)
            assert _sampled_clearance(space, pa, pb) >= space.need


def test_the_3d_narrowest_passage_counts_windows_at_other_heights() -> None:
    # the way goes over the first wall, down between the walls (5 m apart) and under the
    # second: the start's altitude alone would say 0 m
    assert narrowest_passage_m(load_scenario(rs.two_windows_3d())) == pytest.approx(5.0, abs=1e-6)
    closed = rs.two_windows_3d()
    closed["obstacles"][3]["z_range"] = [2.0, 10.0]  # the second wall's window shut
    with pytest.raises(NoRouteError, match="is 0 m wide"):
        plan_scenario(closed)


def test_the_budget_is_asked_inside_a_candidate_too() -> None:
    sc = load_scenario(rs.narrow_passage(3.0))
    assert plan_route(sc, max_candidates=1).candidates_with_route == 1  # the first one has
    calls: list[int] = []

    def expired() -> bool:  # the budget runs out just after the first candidate has started
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(NoRouteError, match="budget"):
        plan_route(sc, expired=expired)


def test_obstacles_with_many_vertices_are_searched_with_fewer_never_smaller() -> None:
    from shapely.geometry import Polygon

    from service.route_planner import _fewer_vertices

    circle = Polygon(
        [[math.cos(2 * math.pi * k / 256), math.sin(2 * math.pi * k / 256)] for k in range(256)]
    )
    simple = _fewer_vertices(circle, 0.008)
    assert len(simple.exterior.coords) < 100
    assert simple.covers(circle)
    assert simple.hausdorff_distance(circle) <= 1.5 * 0.008
    square = Polygon([[0, 0], [1, 0], [1, 1], [0, 1]])
    assert _fewer_vertices(square, 0.008) is square


def test_candidates_are_ranked_at_the_hull_corners_only() -> None:
    from service.route_planner import _extreme_points

    edge = np.linspace(-1.0, 1.0, 50)
    ring = np.concatenate(
        [np.stack([edge, np.full(50, s)], axis=1) for s in (-1.0, 1.0)]
        + [np.stack([np.full(50, s), edge], axis=1) for s in (-1.0, 1.0)]
    )
    corners = _extreme_points(ring)
    assert sorted(map(tuple, corners.tolist())) == [(-1, -1), (-1, 1), (1, -1), (1, 1)]
    flat = np.stack([edge, np.zeros(50)], axis=1)  # qhull refuses a segment: all are kept
    assert len(_extreme_points(flat)) == 50


def test_the_joins_include_the_one_of_least_estimated_time() -> None:
    import itertools

    import service.route_planner as rp

    seqs = []
    original = rp._joins

    def spy(space, seq):
        seqs.append((space, list(seq)))
        return original(space, seq)

    rp._joins = spy
    try:
        rp.plan_route(load_scenario(rs.random_field_3d(0, 25, corridor=False)))
    finally:
        rp._joins = original

    def cost(space, route) -> float:
        c = [rp._pose_corners(space, p) for p in route]
        return sum(
            math.sqrt(float(np.max(np.linalg.norm(b - a, axis=1))))
            for a, b in itertools.pairwise(c)
        )

    greedy_was_worse = 0
    for space, seq in seqs[:6]:
        routes = original(space, seq)
        n = len(seq)
        best = math.inf
        for k in range(n - 1):  # every subsequence from first to last whose joins are clear
            for mid in itertools.combinations(range(1, n - 1), k):
                idx = [0, *mid, n - 1]
                if all(space.swept_clear(seq[i], seq[j]) for i, j in itertools.pairwise(idx)):
                    best = min(best, cost(space, [seq[i] for i in idx]))
        assert min(cost(space, r) for r in routes) == pytest.approx(best, rel=1e-12)
        greedy_was_worse += cost(space, routes[0]) > best + 1e-9
    assert greedy_was_worse >= 1


def test_shape_changes_are_found_with_one_spot_per_clear_region_too(monkeypatch) -> None:
    import service.route_planner as rp

    monkeypatch.setattr(rp, "_MORPH_SPOTS", 0)  # as for many layers of many vertices
    p = solved(rs.turn_slot_turn_back())
    assert len(p.route_search.shapes) >= 3
