"""Take-off from the ground and ``"end": "land"``: certified vertical legs at the map's ends."""

import copy
import json
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import MotionMap, Phase
from service.certificate import certify
from service.errors import ScenarioError
from service.pipeline import load_plan_document, plan_document_of
from service.planner import plan
from service.scenario import LAND_PHASE, TAKEOFF_PHASE, load_scenario


def scenario(**extra: Any) -> dict[str, Any]:
    """Four agents 3 m apart at 6 m, a 1 m thick start box, flown 20 m east past a pillar."""
    raw = {
        "name": "ground",
        "dim": 3,
        "agents": {
            "positions": [[-1.5, -1.5, 6.0], [1.5, -1.5, 6.0], [-1.5, 1.5, 6.0], [1.5, 1.5, 6.0]],
            "radius_m": 0.2,
            "mass_kg": 1.0,
        },
        "limits": {
            "min_thrust_N": 2.0,
            "max_thrust_N": 20.0,
            "min_separation_m": 0.4,
            "tracking_error_m": 0.5,
        },
        "start": {"center": [0.0, 0.0, 6.0], "size": [4.0, 4.0, 1.0]},
        "goal": {"center": [20.0, 0.0, 6.0], "size": [4.0, 4.0, 1.0], "yaw_deg": 0.0},
        "obstacles": [
            {"name": "pillar", "polygon": [[9, 6], [11, 6], [11, 8]], "z_range": [0, 30]}
        ],
        "domain": {"polygon": [[-10, -10], [30, -10], [30, 10], [-10, 10]], "z_range": [0, 30]},
        "route": [{"name": "east", "move_to": [20.0, 0.0, 6.0]}],
    }
    raw.update(extra)
    return raw


def lowest_z(m: MotionMap, X: np.ndarray, t: float) -> float:
    return float(affine_state(m, [t]).apply(X)[0][0, :, 2].min())


def test_a_takeoff_starts_on_the_ground_and_climbs_straight_up_certified() -> None:
    sc = load_scenario(scenario(takeoff={}))
    p = plan(sc)
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    m = p.motion_map
    assert [ph.name for ph in p.phases] == [TAKEOFF_PHASE, "east"]
    assert p.phases[0].timing == "minimum"
    climb = m.phases[0]
    assert climb.start.center == (0.0, 0.0, 0.0)  # lowest agent on the floor (z = 0)
    assert climb.end == sc.reference_pose
    assert lowest_z(m, sc.positions, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert m.start == climb.start and m.to_dict()["version"] == 3  # a first pose off reference
    # the ground box reaches 0.5 m below the floor: the floor is no constraint in the climb,
    # and every later phase keeps it as usual
    assert climb.start.center[2] - 0.5 < 0.0
    assert p.certificate.min_domain_clearance_m > 0.0
    assert m.end == "hold" and "end" not in m.to_dict()


def test_a_given_ground_and_duration_are_kept() -> None:
    p = plan(load_scenario(scenario(takeoff={"ground_z_m": 1.0, "duration_s": 9.0})))
    assert p.certificate.ok
    assert p.motion_map.phases[0].duration_s == 9.0 and p.phases[0].timing == "given"
    assert lowest_z(p.motion_map, p.scenario.positions, 0.0) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        ({"takeoff": {"ground_z_m": -1.0}}, "takeoff.ground_z_m"),  # below the floor
        ({"takeoff": {"ground_z_m": 6.0}}, "takeoff.ground_z_m"),  # nothing to climb
        ({"takeoff": {"ground_z": 0.0}}, "takeoff.ground_z"),  # a typo
    ],
)
def test_a_takeoff_that_cannot_be_flown_is_refused(extra: dict, field: str) -> None:
    with pytest.raises(ScenarioError) as e:
        load_scenario(scenario(**extra))
    assert field in [r.field for r in e.value.reasons]


def test_a_takeoff_is_3d_and_a_chained_start_does_not_fly_it_again() -> None:
    chained = scenario(takeoff={}, end="land")
    chained["start"] = {
        "pose": {"center": [0.0, 0.0, 6.0], "yaw_rad": 0.0, "scale": [1.0, 1.0, 1.0]},
        "reference": {"center": [0.0, 0.0, 6.0], "size": [4.0, 4.0, 1.0]},
    }
    sc = load_scenario(chained)  # a resume's or a landing's scenario keeps the first's takeoff
    assert sc.takeoff is None and sc.ground_pose is None
    assert [ph.name for ph in plan(sc).phases] == ["east", LAND_PHASE]
    flat = {
        "name": "flat",
        "dim": 2,
        "agents": {"positions": [[0, 0]], "radius_m": 0.1, "mass_kg": 0.2},
        "limits": {"max_force_N": 2.0},
        "start": {"center": [0, 0], "size": [1, 1]},
        "goal": {"center": [5, 0]},
        "route": [{"move_to": [5, 0]}],
        "takeoff": {},
        "end": "land",
    }
    with pytest.raises(ScenarioError) as e:
        load_scenario(flat)
    assert {"takeoff", "end"} <= {r.field for r in e.value.reasons}


def test_an_obstacle_over_the_takeoff_column_is_not_certified() -> None:
    raw = scenario(takeoff={})
    raw["obstacles"].append(
        {"name": "roof", "polygon": [[-3, -3], [3, -3], [3, 3]], "z_range": [2, 3]}
    )
    raw["start"]["center"] = [0.0, 0.0, 6.0]
    p = plan(load_scenario(raw))
    assert not p.certificate.ok
    bad = [v for v in p.certificate.violations if v.constraint == "obstacle"]
    assert bad and bad[0].phase == 0 and "roof" in bad[0].binding


def test_end_land_descends_straight_down_from_the_goal_to_just_above_the_floor() -> None:
    sc = load_scenario(scenario(end="land", takeoff={}))
    p = plan(sc)
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    m = p.motion_map
    assert [ph.name for ph in p.phases] == [TAKEOFF_PHASE, "east", LAND_PHASE]
    land = m.phases[-1]
    assert land.start.center == (20.0, 0.0, 6.0)  # the goal
    assert land.end.center[:2] == land.start.center[:2] and land.end.scale == land.start.scale
    # the box's lower face ends radius + budget above the floor (plus a rounding margin): the
    # lowest agent, at the box's centre height, is then that plus half the box's height
    inflation = sc.inflation_m
    face = land.end.center[2] - 0.5
    assert inflation <= face <= inflation + 1e-9
    assert lowest_z(m, sc.positions, m.duration_s) == pytest.approx(inflation + 0.5, abs=1e-9)
    assert 0.0 <= p.certificate.min_domain_clearance_m < 1e-9
    assert m.end == "land" and m.to_dict()["version"] == 4 and m.to_dict()["end"] == "land"


def test_the_landing_plan_document_round_trips_and_recertifies() -> None:
    p = plan(load_scenario(scenario(end="land", takeoff={})))
    doc = plan_document_of(p).to_json_dict()
    assert doc["motion_map"]["end"] == "land" and doc["scenario"]["end"] == "land"
    lp = load_plan_document(json.loads(json.dumps(doc)))
    assert lp.motion_map == p.motion_map
    cert = certify(lp.scenario, lp.motion_map, lp.scenario.stats)
    assert cert.ok


def test_a_map_whose_legs_do_not_match_the_scenario_fails_its_consistency() -> None:
    sc = load_scenario(scenario(end="land", takeoff={}))
    p = plan(sc)
    m = p.motion_map
    holding = replace(m, end="hold")  # the map holds where the scenario lands
    assert "consistency" in {v.constraint for v in certify(sc, holding, sc.stats).violations}
    # the climb drifts sideways: not a vertical take-off (and so no floor exemption)
    ph0, ph1 = m.phases[0], m.phases[1]
    drift = replace(ph0.start, center=(0.5, 0.0, 0.0))
    bad = MotionMap(
        3,
        m.reference_center,
        m.reference_yaw_rad,
        (replace(ph0, start=drift), *m.phases[1:]),
        start=drift,
        end="land",
    )
    found = certify(sc, bad, sc.stats).violations
    assert "consistency" in {v.constraint for v in found}
    # without the scenario's take-off, the same map is refused: its first pose is not the start
    no_takeoff = replace(sc, takeoff=None)
    assert "consistency" in {v.constraint for v in certify(no_takeoff, m, sc.stats).violations}
    assert ph1.start == sc.reference_pose


def test_a_goal_already_at_the_landing_altitude_lands_from_the_goal() -> None:
    raw = scenario(end="land")
    raw["start"]["center"] = [0.0, 0.0, 1.2000005]  # lower face 0.7 m (radius + budget) + 0.5 um
    for a in raw["agents"]["positions"]:
        a[2] = 1.2000005
    raw["goal"]["center"] = [20.0, 0.0, 1.2000005]
    raw["route"][0]["move_to"] = [20.0, 0.0, 1.2000005]
    p = plan(load_scenario(raw))
    assert p.certificate.ok
    assert [ph.name for ph in p.phases] == ["east"] and p.motion_map.end == "land"


def test_a_pause_resumes_into_the_landing_and_an_abort_lands_certified() -> None:
    from service.landing import landing_plan
    from service.resume import resume_plan

    p = plan(load_scenario(scenario(end="land", takeoff={})), brakes=True)
    m = p.motion_map
    t_climb = m.phases[0].t0_s + 0.6 * m.phases[0].duration_s
    for t_h in (m.phases[1].t0_s + 0.5 * m.phases[1].duration_s, m.phases[2].t0_s + 1.0):
        r = resume_plan(p, t_h)  # mid-route, then mid-descent
        assert r.certificate.ok, (t_h, [v.message() for v in r.certificate.violations])
        assert r.motion_map.end == "land"
        assert r.motion_map.final_pose.center == pytest.approx(m.final_pose.center, abs=1e-9)
        assert r.scenario.takeoff is None
    # an abort during the route lands where the stop rests, certified, and says so in its map
    lp = landing_plan(p, m.phases[1].t0_s + 0.5 * m.phases[1].duration_s)
    assert lp.certificate.ok, [v.message() for v in lp.certificate.violations]
    assert lp.motion_map.end == "land" and len(lp.motion_map.phases) == 1
    assert t_climb > 0.0


@settings(max_examples=12, deadline=None)
@given(
    height=st.floats(2.0, 20.0),
    ground=st.floats(0.0, 1.0),
    thick=st.floats(0.01, 1.5),
    dx=st.floats(1.0, 25.0) | st.floats(-5.0, -1.0),
)
@example(height=2.0, ground=1.0, thick=0.5, dx=1.0)  # found by CI: lands on raised ground
def test_takeoff_and_landing_are_certified_for_any_height_and_box(
    height, ground, thick, dx
) -> None:
    raw = copy.deepcopy(scenario(end="land", takeoff={"ground_z_m": ground}))
    for a in raw["agents"]["positions"]:
        a[2] = height
    raw["start"] = {"center": [0.0, 0.0, height], "size": [4.0, 4.0, thick]}
    raw["goal"] = {"center": [dx, 0.0, height]}
    raw["route"] = [{"move_to": [dx, 0.0, height]}]
    raw["obstacles"] = []
    sc = load_scenario(raw)
    p = plan(sc)
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    m = p.motion_map
    X = sc.positions
    assert lowest_z(m, X, 0.0) == pytest.approx(ground, abs=1e-9)
    end_z = lowest_z(m, X, m.duration_s)
    low = ground + sc.inflation_m + thick / 2  # it lands on the ground it took off from
    if height > low + 1e-3:
        assert low - 1e-9 <= end_z <= low + 1e-6
    else:  # already at or below the landing altitude: no descent
        assert end_z == pytest.approx(height, abs=1e-9)
    # every agent stays above the ground throughout (the climb starts on it)
    t = np.linspace(0.0, m.duration_s, 2001)
    assert affine_state(m, t).apply(X)[0][..., 2].min() >= ground - 1e-9


def test_a_map_without_end_reads_as_hold() -> None:
    p = plan(load_scenario(scenario(takeoff={})))
    d = p.motion_map.to_dict()
    assert "end" not in d and MotionMap.from_dict(d).end == "hold"
    assert isinstance(p.motion_map.phases[0], Phase)
