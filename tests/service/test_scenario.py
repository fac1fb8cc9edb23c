"""Every class of bad scenario is refused with a reason naming the field or constraint."""

import json

import pytest

from service.errors import ScenarioError, UnsafePlanError
from service.pipeline import plan_document, plan_scenario
from service.scenario import MAX_SCENARIO_BYTES, load_scenario, parse_scenario_bytes
from tests.service.scenarios import example, paper, small_2d


def reasons_of(raw) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        plan_document(raw)
    return [str(r) for r in e.value.reasons]


def one_reason_matching(raw, *words: str) -> str:
    rs = reasons_of(raw)
    hits = [r for r in rs if all(w in r for w in words)]
    assert hits, f"no reason with {words} in {rs}"
    return hits[0]


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"", ("empty",)),
        (b"   \n", ("empty",)),
        (b"{not json", ("not valid JSON", "line 1")),
        (b"[1, 2]", ("JSON object",)),
        (b'{"x": NaN}', ("NaN", "finite")),
        (b'{"x": Infinity}', ("Infinity",)),
        (b"\xff\xfe", ("UTF-8",)),
    ],
)
def test_files_that_are_not_scenarios(data: bytes, words: tuple[str, ...]) -> None:
    with pytest.raises(ScenarioError) as e:
        parse_scenario_bytes(data)
    text = str(e.value)
    assert all(w in text for w in words), text


def test_huge_files_are_refused_before_parsing() -> None:
    with pytest.raises(ScenarioError, match="byte limit"):
        parse_scenario_bytes(b" " * (MAX_SCENARIO_BYTES + 1))


def test_unknown_keys_such_as_typos_are_refused() -> None:
    raw = paper()
    raw["limits"]["max_forse_N"] = 2.0
    r = one_reason_matching(raw, "limits.max_forse_N", "unknown key")
    assert "spelling" in r


@pytest.mark.parametrize("value", ["2", True, None, [2.0]])
def test_non_numeric_values_are_refused(value) -> None:
    raw = paper()
    raw["limits"]["max_force_N"] = value
    if value is None:  # an explicit null means "not given": 2-D then lacks its force limit
        one_reason_matching(raw, "limits.max_force_N", "required")
    else:
        one_reason_matching(raw, "limits.max_force_N")


def test_non_finite_numbers_are_refused_in_dicts_too() -> None:
    raw = paper()
    raw["agents"]["mass_kg"] = float("nan")
    one_reason_matching(raw, "agents.mass_kg")


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        (("start", "center"), [0.0, 0.0, 0.0], "start.center"),
        (("goal", "center"), [9.0], "goal.center"),
    ],
)
def test_wrong_dimension_of_a_vector(path, value, field) -> None:
    raw = paper()
    raw[path[0]][path[1]] = value
    rs = reasons_of(raw)
    assert any(field in r for r in rs), rs


def test_wrong_dimension_of_a_position_and_a_route_target() -> None:
    raw = paper()
    raw["agents"]["positions"][3] = [0.0, 0.0, 1.0]
    one_reason_matching(raw, "agents.positions[3]", "expected 2 components")
    raw = paper()
    raw["route"][1]["move_to"] = [1.8, 1.0, 0.0]
    one_reason_matching(raw, "route[1].move_to", "expected 2")


def test_empty_swarm_is_refused_and_a_single_agent_plans() -> None:
    raw = small_2d()
    raw["agents"]["positions"] = []
    one_reason_matching(raw, "agents", "empty")
    raw = small_2d()
    raw["agents"]["positions"] = [[0.0, 0.0]]
    doc = plan_document(raw)
    assert doc["certificate"]["ok"] and doc["certificate"]["min_separation_m"] is None


def test_two_agents_too_close_names_the_pair() -> None:
    raw = small_2d()
    raw["agents"]["positions"] = [[-1, -1], [1, -1], [-1, 1], [-0.95, 1]]
    one_reason_matching(raw, "agents 2 and 3", "apart")


def test_agents_outside_the_start_box() -> None:
    raw = small_2d()
    raw["agents"]["positions"][1] = [1.5, -1]
    one_reason_matching(raw, "agents.positions[1]", "outside the start box")


@pytest.mark.parametrize("box", ["start", "goal"])
def test_zero_size_boxes(box: str) -> None:
    raw = small_2d()
    raw[box]["size"] = [2.0, 0.0]
    one_reason_matching(raw, f"{box}.size[1]", "0.0 m is outside the accepted range")


def test_start_and_goal_inside_an_obstacle_or_outside_the_domain() -> None:
    raw = paper()
    raw["goal"]["center"] = [4.0, -1.0]  # inside O1
    raw["route"][-1]["move_to"] = [4.0, -1.0]
    one_reason_matching(raw, "goal", "meets obstacle 'O1'")
    raw = paper()
    raw["start"]["center"] = [-1.5, 0.0]
    raw["agents"]["positions"] = [[x - 1.5, y] for x, y in raw["agents"]["positions"]]
    one_reason_matching(raw, "start", "not inside the domain")


def test_a_phase_that_would_fold_the_swarm() -> None:
    raw = paper()
    raw["route"][0]["scale"] = [0.5, -0.45]
    one_reason_matching(raw, "route[0].scale", "fold")


def test_a_phase_that_hits_an_obstacle_names_phase_time_and_obstacle() -> None:
    raw = paper()
    raw["route"][2]["move_to"] = [7.0, -1.0]  # leg 2 now drives through O1
    raw["route"][3]["move_to"] = [9.0, -4.0]
    with pytest.raises(UnsafePlanError) as e:
        plan_document(raw)
    hit = [r for r in e.value.reasons if r.field == "certificate.obstacle"]
    assert hit and "phase 2" in hit[0].message and "'O1'" in hit[0].message
    assert "t = " in hit[0].message


def test_a_given_duration_too_short_says_the_shortest_feasible_one() -> None:
    raw = paper()
    raw["route"][2]["duration_s"] = 1.0
    with pytest.raises(UnsafePlanError) as e:
        plan_document(raw)
    force = [r for r in e.value.reasons if r.field == "certificate.force"]
    assert force and "at least 1.8076 s" in force[0].fix


def test_thrust_limits_that_cannot_hover() -> None:
    raw = example("quadcopter_gap_3d")
    raw["limits"]["max_thrust_N"] = 4.0  # 0.5 kg needs 4.9 N
    one_reason_matching(raw, "limits", "cannot hover")


def test_a_self_intersecting_polygon() -> None:
    raw = paper()
    raw["obstacles"][0]["polygon"] = [[2.5, -2.0], [6.0, 0.3], [6.0, -2.0], [2.5, 0.3]]
    one_reason_matching(raw, "obstacles[0].polygon", "self-intersects")


def test_tilt_limit_is_3d_only_and_below_90_degrees() -> None:
    raw = paper()
    raw["limits"]["max_tilt_deg"] = 30
    one_reason_matching(raw, "limits.max_tilt_deg", "dim 3")
    raw = example("quadcopter_gap_3d")
    raw["limits"]["max_tilt_deg"] = 95
    one_reason_matching(raw, "limits.max_tilt_deg")


def test_3d_needs_z_ranges_and_2d_refuses_them() -> None:
    raw = example("quadcopter_gap_3d")
    del raw["obstacles"][0]["z_range"]
    one_reason_matching(raw, "obstacles[0].z_range", "required in 3-D")
    raw = paper()
    raw["obstacles"][0]["z_range"] = [0, 1]
    one_reason_matching(raw, "obstacles[0].z_range", "dim 3 only")


def test_many_problems_are_reported_together() -> None:
    raw = paper()
    raw["start"]["size"] = [2.0, 0.0]
    raw["limits"]["max_forse_N"] = 1
    raw["goal"]["center"] = [1.0]
    rs = reasons_of(raw)
    assert any("max_forse_N" in r for r in rs) and any("goal.center" in r for r in rs)
    raw = paper()
    raw["start"]["size"] = [2.0, 0.0]
    raw["goal"]["center"] = [9.0]
    raw["route"][0]["scale"] = [0.5, 0.0]
    assert len(reasons_of(raw)) >= 3
    raw = paper()  # cross-field problems are collected together too
    raw["goal"]["center"] = [9.0, -4.0, 1.0]
    raw["route"][1]["move_to"] = [1.8, 1.0, 0.0]
    raw["agents"]["positions"][1] = [5.0, 5.0]
    assert len(reasons_of(raw)) >= 3


def test_the_generated_swarm_fills_the_start_box() -> None:
    raw = small_2d()
    raw["agents"] = {
        "generate": {"count": 100, "layout": "random", "min_spacing_m": 0.1, "seed": 3},
        "radius_m": 0.02,
        "mass_kg": 0.5,
    }
    sc = load_scenario(raw)
    assert sc.positions.shape == (100, 2)
    raw["agents"]["generate"]["count"] = 10_000
    one_reason_matching(raw, "agents.generate", "do not fit")


def test_no_route_means_the_planner_searches_one() -> None:
    raw = paper()
    del raw["route"]
    doc = plan_document(raw)
    assert doc["route_planner"]["automatic"] and doc["certificate"]["ok"]


def test_scenario_round_trips_through_the_plan_document() -> None:
    doc = plan_document(paper())
    again = plan_scenario(json.loads(json.dumps(doc["scenario"])))
    assert again.motion_map == plan_scenario(paper()).motion_map


# -- chained starts (docs/scenario.md, "Chained missions") ------------------------------------

_FINAL_POSE = {"center": [9.0, -4.0], "yaw_rad": 0.0, "scale": [0.5, 0.45]}


def chained(**start) -> dict:
    """The case study's obstacles and agents, starting at its final pose, going back."""
    raw = paper()
    raw["start"] = start or {"pose": dict(_FINAL_POSE), "reference": paper()["start"]}
    raw["goal"] = {"center": [0.0, 0.0], "size": [2.0, 2.0], "yaw_deg": 0.0}
    raw["route"] = [{"move_to": [7.0, 1.0]}, {"move_to": [1.8, 1.0]}, {"move_to": [0.0, 0.0]}]
    raw["route"].append({"scale": [1.0, 1.0]})
    return raw


def test_a_resolved_chained_start_loads_with_the_reference_box_kept() -> None:
    sc = load_scenario(chained())
    assert sc.chained
    assert sc.initial_pose.center == (9.0, -4.0) and sc.initial_pose.scale == (0.5, 0.45)
    assert sc.start.center.tolist() == [0.0, 0.0] and sc.start.size.tolist() == [2.0, 2.0]
    # route scales stay relative to the reference box, and unset ones inherit the start pose's
    assert sc.route is not None
    assert sc.route[0].scale.tolist() == [0.5, 0.45] and sc.route[-1].scale.tolist() == [1, 1]
    # its document loads again to the same scenario
    again = load_scenario(sc.document)
    assert again.initial_pose == sc.initial_pose
    # a first mission's scenario is not chained and starts at the reference box
    first = load_scenario(paper())
    assert not first.chained and first.initial_pose == first.reference_pose


def test_from_mission_is_resolved_by_the_callback_only() -> None:
    from firmware_sim.motion_map import BoxPose
    from service.scenario import MissionEnd

    raw = chained(from_mission="m1")
    raw.pop("agents")
    with pytest.raises(ScenarioError) as e:
        load_scenario(raw)
    assert "start.from_mission" in [r.field for r in e.value.reasons]
    asked = []

    def resolve(mission: str) -> MissionEnd:
        asked.append(mission)
        return MissionEnd(
            paper()["start"], paper()["agents"], BoxPose((9.0, -4.0), 0.0, (0.5, 0.45))
        )

    sc = load_scenario(raw, resolve_mission=resolve)
    assert asked == ["m1"]
    assert sc.initial_pose == BoxPose((9.0, -4.0), 0.0, (0.5, 0.45))
    assert sc.document["start"]["from_mission"] == "m1"

    def unknown(mission: str) -> MissionEnd:
        raise KeyError(mission)

    with pytest.raises(ScenarioError) as e:
        load_scenario(raw, resolve_mission=unknown)
    assert [(r.field, "no mission" in r.message) for r in e.value.reasons] == [
        ("start.from_mission", True)
    ]


@pytest.mark.parametrize(
    ("start", "field"),
    [
        ({"pose": _FINAL_POSE}, "start"),  # a pose without its reference box
        ({"reference": {"center": [0.0, 0.0], "size": [2.0, 2.0]}}, "start"),
        ({"pose": {**_FINAL_POSE, "scale": [0.0, 0.45]}, "reference": None}, "start.pose.scale"),
        ({"pose": {**_FINAL_POSE, "yaw_deg": 0.0}, "reference": None}, "start.pose.yaw_deg"),
        ({"pose": {**_FINAL_POSE, "center": [9.0]}, "reference": None}, "start.pose.center"),
        (
            {
                "pose": {**_FINAL_POSE, "scale": [1e6, 1.0]},
                "reference": {"center": [0.0, 0.0], "size": [3.0, 3.0]},
            },
            "start.pose.scale: makes the box [3000000.0, 3.0] m, larger than",
        ),
    ],
)
def test_malformed_chained_starts_name_the_field(start, field) -> None:
    if start.get("reference", 0) is None:
        start["reference"] = paper()["start"]
    rs = reasons_of(chained(**start))
    assert any(r.startswith(field) for r in rs), rs


def test_a_chained_start_inside_an_obstacle_is_refused_at_its_pose() -> None:
    raw = chained(pose={**_FINAL_POSE, "center": [4.0, -1.0]}, reference=paper()["start"])
    one_reason_matching(raw, "start.pose", "O1")


def test_a_box_start_keeps_its_field_names_through_the_two_forms() -> None:
    raw = paper()
    del raw["start"]["size"]
    rs = reasons_of(raw)
    assert any(r.startswith("start.size") for r in rs), rs


def test_a_chained_scenario_without_a_route_is_searched_from_where_the_fleet_is() -> None:
    raw = chained()
    raw.pop("route")
    p = plan_scenario(raw)
    assert p.route_search is not None and p.certificate.ok
    assert p.motion_map.phases[0].start == load_scenario(chained()).initial_pose


def test_a_chained_start_at_the_reference_pose_may_leave_the_route_to_the_planner() -> None:
    raw = paper()
    raw.pop("route")
    raw["start"] = {
        "pose": {"center": [0.0, 0.0], "yaw_rad": 0.0, "scale": [1.0, 1.0]},
        "reference": paper()["start"],
    }
    p = plan_scenario(raw)
    assert p.route_search is not None and p.certificate.ok
    assert p.motion_map.start is None  # it starts at the reference pose: an ordinary map
