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
