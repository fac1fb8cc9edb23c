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
