"""The motion map's wire dictionary: round trip, golden bytes, and every malformed input."""

import copy
import json
from pathlib import Path

import pytest
from hypothesis import given, settings

from firmware_sim.motion_map import BoxPose, MapFormatError, MotionMap, Phase
from tests.strategies import motion_maps

GOLDEN = Path(__file__).parent / "golden" / "paper_case_study_map.json"


def paper_map() -> MotionMap:
    ref = BoxPose((0.0, 0.0), 0.0, (1.0, 1.0))
    p1 = BoxPose((0.0, 0.0), 0.0, (0.5, 0.45))
    p2 = BoxPose((1.8, 1.0), 0.0, (0.5, 0.45))
    p3 = BoxPose((7.0, 1.0), 0.0, (0.5, 0.45))
    p4 = BoxPose((9.0, -4.0), 0.0, (0.5, 0.45))
    return MotionMap(
        2,
        (0.0, 0.0),
        0.0,
        (
            Phase(0.0, 1.0, "cycloid", ref, p1),
            Phase(1.0, 1.5, "cycloid", p1, p2),
            Phase(2.5, 2.0, "cycloid", p2, p3),
            Phase(4.5, 2.0, "cycloid", p3, p4),
        ),
    )


def canonical(d: dict) -> bytes:
    return json.dumps(d, sort_keys=True, separators=(",", ":")).encode()


def test_golden_wire_form_of_the_paper_map() -> None:
    assert canonical(paper_map().to_dict()) == GOLDEN.read_bytes().strip()


@settings(max_examples=100, deadline=None)
@given(m=motion_maps())
def test_round_trip_through_json(m: MotionMap) -> None:
    back = MotionMap.from_dict(json.loads(json.dumps(m.to_dict())))
    assert back == m


def _broken(mutate) -> dict:
    d = copy.deepcopy(paper_map().to_dict())
    mutate(d)
    return d


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d.update(version=99), "version 99"),
        (lambda d: d.update(dim=4), "dim"),
        (lambda d: d.update(extra=1), "unknown keys"),
        (lambda d: d.update(phases=[]), "at least one phase"),
        (lambda d: d["phases"][1].update(t0_s=1.2), "contiguous"),
        (lambda d: d["phases"][0].update(duration_s=-1.0), "duration_s"),
        (lambda d: d["phases"][0].update(duration_s=True), "expected a number"),
        (lambda d: d["phases"][0].update(profile="warp"), "unknown profile"),
        (lambda d: d["phases"][0]["to"].update(scale=[0.5, 0.0]), "fold"),
        (lambda d: d["phases"][0]["to"].update(scale=[0.5]), "expected 2 numbers"),
        (lambda d: d["phases"][0]["to"].update(center=[0.0, float("nan")]), "finite"),
        (lambda d: d["phases"][1]["from"].update(center=[0.1, 0.0]), "must equal"),
        (lambda d: d["phases"][0]["from"].update(scale=[2.0, 1.0]), "reference pose"),
        (lambda d: d["reference"].update(yaw_rad="0"), "yaw_rad"),
    ],
)
def test_malformed_maps_are_refused_with_the_field_named(mutate, message: str) -> None:
    with pytest.raises(MapFormatError, match=message):
        MotionMap.from_dict(_broken(mutate))


def test_map_size_does_not_depend_on_the_number_of_agents() -> None:
    # the map holds no per-agent data at all: its wire form is the same for any swarm
    assert "agents" not in json.dumps(paper_map().to_dict())
    assert len(canonical(paper_map().to_dict())) < 2000


def test_a_map_with_brakes_is_version_2_and_round_trips() -> None:
    m = paper_map().with_brakes([13.4, 4.85, 1.92, 0.0])
    d = json.loads(json.dumps(m.to_dict()))
    assert d["version"] == 2
    assert [ph["brake_s2"] for ph in d["phases"]] == [13.4, 4.85, 1.92, 0.0]
    back = MotionMap.from_dict(d)
    assert back == m and back.phases[2].brake_s2 == 1.92
    # still independent of N: one number per phase
    assert len(canonical(d)) < len(canonical(paper_map().to_dict())) + 4 * 20


def test_a_map_without_brakes_is_written_as_version_1_and_reads_with_brake_0() -> None:
    d = paper_map().to_dict()
    assert d["version"] == 1 and all("brake_s2" not in ph for ph in d["phases"])
    assert all(ph.brake_s2 == 0.0 for ph in MotionMap.from_dict(d).phases)
    assert not paper_map().has_brakes and paper_map().with_brakes([0.0, 1.0, 0.0, 0.0]).has_brakes


def _braked() -> dict:
    return copy.deepcopy(paper_map().with_brakes([1.0, 2.0, 3.0, 4.0]).to_dict())


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["phases"][1].pop("brake_s2"), "brake_s2"),  # version 2 needs it
        (lambda d: d["phases"][1].update(brake_s2=-1.0), "brake_s2 must be a finite number >= 0"),
        (lambda d: d["phases"][1].update(brake_s2=True), "brake_s2: expected a number"),
        (lambda d: d["phases"][1].update(brake_s2="1"), "brake_s2: expected a number"),
        (lambda d: d.update(version=1), "expected an object with keys"),  # v1 has no brake_s2
        (lambda d: d.update(version=True), "version True"),
    ],
)
def test_malformed_brakes_are_refused_with_the_field_named(mutate, message: str) -> None:
    d = _braked()
    mutate(d)
    with pytest.raises(MapFormatError, match=message):
        MotionMap.from_dict(d)


def test_a_non_finite_brake_is_refused_when_the_map_is_built() -> None:
    with pytest.raises(MapFormatError, match=r"phases\[0\].brake_s2"):
        paper_map().with_brakes([float("inf"), 0.0, 0.0, 0.0])
    with pytest.raises(MapFormatError, match="one rate per phase"):
        paper_map().with_brakes([1.0])


# -- maps that start where the fleet is (map version 3) ---------------------------------------


def _chained_map() -> MotionMap:
    """A map over the paper map's reference box that starts at its final pose and goes back."""
    fin = paper_map().final_pose
    mid = BoxPose((7.0, 1.0), 0.25, (0.5, 0.45))
    back = BoxPose((0.0, 0.0), 0.0, (1.0, 1.0))
    return MotionMap(
        2,
        (0.0, 0.0),
        0.0,
        (
            Phase(0.0, 2.0, "cycloid", fin, mid, brake_s2=0.5),
            Phase(2.0, 3.0, "min_jerk", mid, back),
        ),
        start=fin,
    )


def test_a_map_with_an_explicit_start_is_version_3_and_round_trips() -> None:
    m = _chained_map()
    d = m.to_dict()
    assert d["version"] == 3
    assert d["start"] == paper_map().final_pose.to_dict()
    assert [ph["brake_s2"] for ph in d["phases"]] == [0.5, 0.0]
    back = MotionMap.from_dict(json.loads(json.dumps(d)))
    assert back == m and back.start == paper_map().final_pose
    assert back.initial_pose == paper_map().final_pose
    # with_brakes keeps the explicit start
    assert m.with_brakes([0.0, 0.0]).start == m.start
    assert m.with_brakes([0.0, 0.0]).to_dict()["version"] == 3


def test_maps_starting_at_the_reference_keep_versions_1_and_2() -> None:
    m = paper_map()
    assert m.start is None and "start" not in m.to_dict()
    assert m.to_dict()["version"] == 1
    assert m.with_brakes([1.0] * 4).to_dict()["version"] == 2


def test_a_first_pose_off_the_reference_needs_an_explicit_start() -> None:
    m = _chained_map()
    with pytest.raises(MapFormatError, match=r"reference pose.*start"):
        MotionMap(m.dim, m.reference_center, m.reference_yaw_rad, m.phases)


def test_an_explicit_start_must_be_the_first_pose_exactly() -> None:
    m = _chained_map()
    off = BoxPose((9.0, -4.0 + 1e-9), 0.0, (0.5, 0.45))
    with pytest.raises(MapFormatError, match=r"phases\[0\].from must equal start"):
        MotionMap(m.dim, m.reference_center, m.reference_yaw_rad, m.phases, start=off)


def _v3() -> dict:
    return copy.deepcopy(_chained_map().to_dict())


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("start"), "start: a version-3 map"),
        (lambda d: d["start"].update(scale=[0.0, 1.0]), r"start.scale must be > 0"),
        (lambda d: d["start"].update(center=[1.0]), r"start.center"),
        (lambda d: d["phases"][0]["from"].update(center=[9.0, -3.0]), "must equal start"),
        (lambda d: d.update(version=2), r"only version 3 has start"),
        (lambda d: d["phases"][1].pop("brake_s2"), r"phases\[1\]"),
    ],
)
def test_malformed_version_3_maps_are_refused_with_the_field_named(mutate, message: str) -> None:
    d = _v3()
    mutate(d)
    with pytest.raises(MapFormatError, match=message):
        MotionMap.from_dict(d)


def test_before_t0_an_agent_holds_the_explicit_first_pose() -> None:
    from firmware_sim.evaluator import evaluate

    m = _chained_map()
    X = (0.5, -0.5)
    x, v, a = evaluate(m, -3.0, X)
    x0, _, _ = evaluate(m, 0.0, X)
    # the final pose of the paper map: centre (9, -4), scale (0.5, 0.45), yaw 0
    assert x == pytest.approx((9.0 + 0.25, -4.0 - 0.225), abs=1e-12)
    assert x == x0 and v == (0.0, 0.0) and a == (0.0, 0.0)


GOLDEN_V4 = Path(__file__).parent / "golden" / "takeoff_land_map_v4.json"


def takeoff_land_map() -> MotionMap:
    """A 3-D map from the ground (a take-off: explicit start) to a landing (end "land")."""
    ground = BoxPose((0.0, 0.0, 0.0), 0.0, (1.0, 1.0, 1.0))
    ref = BoxPose((0.0, 0.0, 5.0), 0.0, (1.0, 1.0, 1.0))
    goal = BoxPose((9.0, -4.0, 5.0), 0.0, (0.5, 0.45, 1.0))
    landed = BoxPose((9.0, -4.0, 1.25), 0.0, (0.5, 0.45, 1.0))
    return MotionMap(
        3,
        (0.0, 0.0, 5.0),
        0.0,
        (
            Phase(0.0, 4.0, "cycloid", ground, ref, brake_s2=0.5),
            Phase(4.0, 6.0, "cycloid", ref, goal, brake_s2=0.25),
            Phase(10.0, 5.0, "min_jerk", goal, landed),
        ),
        start=ground,
        end="land",
    )


def test_golden_wire_form_of_a_map_that_takes_off_and_lands() -> None:
    d = takeoff_land_map().to_dict()
    assert d["version"] == 4 and d["end"] == "land" and d["start"]["center"] == [0.0, 0.0, 0.0]
    assert canonical(d) == GOLDEN_V4.read_bytes().strip()
    assert MotionMap.from_dict(json.loads(GOLDEN_V4.read_bytes())) == takeoff_land_map()


def test_a_landing_map_needs_no_start_and_a_holding_map_stays_as_before() -> None:
    m = paper_map()
    landing = MotionMap(m.dim, m.reference_center, m.reference_yaw_rad, m.phases, end="land")
    d = landing.to_dict()
    assert d["version"] == 4 and "start" not in d and d["end"] == "land"
    assert all("brake_s2" in ph for ph in d["phases"])
    assert MotionMap.from_dict(d) == landing
    assert canonical(m.to_dict()) == GOLDEN.read_bytes().strip()  # hold: version 1, no end


@settings(max_examples=50, deadline=None)
@given(m=motion_maps())
def test_any_map_with_end_land_round_trips(m: MotionMap) -> None:
    import dataclasses

    landing = dataclasses.replace(m, end="land")
    back = MotionMap.from_dict(json.loads(json.dumps(landing.to_dict())))
    assert back == landing and back.end == "land"
    assert MotionMap.from_dict(m.to_dict()).end == "hold"


def _v4() -> dict:
    return copy.deepcopy(takeoff_land_map().to_dict())


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("end"), "end: a version-4 map"),
        (lambda d: d.update(end="fly"), r"end must be one of \['hold', 'land'\]"),
        (lambda d: d.update(end=True), "end must be one of"),
        (lambda d: d.update(version=3), r"versions 4 and 5, the only ones with end"),
        (lambda d: d["phases"][2].pop("brake_s2"), r"phases\[2\]"),
        (lambda d: d.pop("start"), r"reference pose"),
    ],
)
def test_malformed_version_4_maps_are_refused_with_the_field_named(mutate, message: str) -> None:
    d = _v4()
    mutate(d)
    with pytest.raises(MapFormatError, match=message):
        MotionMap.from_dict(d)


def test_an_unknown_end_is_refused_when_building_a_map() -> None:
    m = paper_map()
    with pytest.raises(MapFormatError, match="end must be one of"):
        MotionMap(m.dim, m.reference_center, m.reference_yaw_rad, m.phases, end="crash")
