"""Absurd inputs never reach the math: each is refused with a reason naming the field (issue 11).

Every case of the issue is here: extreme magnitudes, deep nesting, duplicate keys, control
characters, oversized routes and polygons, the sample count, the goal checked at the wrong yaw
and the negative seed.  The CLI cases run ``fleet`` in-process through :func:`service.cli.main`
(and a few as real subprocesses); the API cases are in ``tests/service/api/test_api_missions.py``.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.cli import main as fleet_main
from service.errors import PlanFileError, RequestError, ScenarioError
from service.pipeline import (
    deadline,
    load_plan_document,
    plan_document,
    plan_scenario,
    sample_plan,
)
from service.scenario import (
    MAX_JSON_DEPTH,
    ScenarioCaps,
    json_nesting_depth,
    load_scenario,
    parse_scenario_bytes,
)
from service.schemas.scenario import RANGES
from tests.service.scenarios import paper, small_2d


def reasons(raw: Any, **kw: Any) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        load_scenario(raw, **kw)
    return [str(r) for r in e.value.reasons]


def reason_with(raw: Any, *words: str, **kw: Any) -> str:
    rs = reasons(raw, **kw)
    hits = [r for r in rs if all(w in r for w in words)]
    assert hits, f"no reason with {words} in {rs}"
    return hits[0]


def scaled(factor: float, yaw_deg: float | None = None) -> dict[str, Any]:
    """small_2d with every length multiplied by factor (and optionally a final yaw)."""
    d = small_2d()
    d["agents"]["positions"] = [[x * factor, y * factor] for x, y in d["agents"]["positions"]]
    d["agents"]["radius_m"] = 0.05 * factor
    d["start"]["size"] = [2 * factor, 2 * factor]
    d["goal"]["center"] = [5 * factor, 0.0]
    d["route"][0]["move_to"] = [5 * factor, 0.0]
    if yaw_deg is not None:
        d["route"][0]["yaw_deg"] = yaw_deg
    return d


def edited(path: str, value: Any, base: dict[str, Any] | None = None) -> dict[str, Any]:
    d = copy.deepcopy(base) if base is not None else small_2d()
    node: Any = d
    *parents, last = [int(p) if p.isdigit() else p for p in path.split(".")]
    for p in parents:
        node = node[p]
    node[last] = value
    return d


# --- the magnitudes -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("raw", "field", "words"),
    [
        (scaled(1e300), "agents.positions[0][0]", "1e6"),
        (scaled(1e200, 30.0), "agents.positions[0][0]", "local frame"),
        (edited("limits.max_force_N", 1e-300), "limits.max_force_N", "1 mN"),
        (edited("route.0.duration_s", 1e-105), "route[0].duration_s", "1 ms"),
        (edited("route.0.duration_s", 1e-160), "route[0].duration_s", "1 ms"),
        (edited("route.0.duration_s", 1e300), "route[0].duration_s", "1e6 s"),
        (edited("route.0.yaw_deg", 1e308), "route[0].yaw_deg", "3600"),
        (edited("start.yaw_deg", -1e308), "start.yaw_deg", "3600"),
        (edited("goal.yaw_deg", 4000.0), "goal.yaw_deg", "3600"),
        (edited("agents.mass_kg", 1e-9), "agents.mass_kg", "1 g"),
        (edited("agents.mass_kg", 1e9), "agents.mass_kg", "10 t"),
        (edited("agents.radius_m", 1e-30), "agents.radius_m", "micrometre"),
        (edited("limits.min_separation_m", 1e30), "limits.min_separation_m", "2000 km"),
        (edited("limits.tracking_error_m", 1e30), "limits.tracking_error_m", "1e6 m"),
        (edited("route.0.scale", [1e-9, 1.0]), "route[0].scale[0]", "fold"),
        (edited("route.0.scale", [1e9, 1.0]), "route[0].scale[0]", "1e6"),
        (edited("start.size", [2.0, 1e300]), "start.size[1]", "2000 km"),
        (edited("goal.size", [1e-300, 1.0]), "goal.size[0]", "micrometre"),
    ],
)
def test_numbers_outside_their_physical_range(raw: dict, field: str, words: str) -> None:
    hit = reason_with(raw, field + ":", "outside the accepted range")
    assert words in hit


def test_agents_near_1e12_m_are_refused_as_outside_the_local_frame() -> None:
    d = small_2d()
    d["agents"]["positions"] = [[x + 1e12, y] for x, y in d["agents"]["positions"]]
    d["start"]["center"] = [1e12, 0.0]
    hit = reason_with(d, "agents.positions[0][0]", "999999999999.0 m")
    assert "local frame" in hit and "start.center" in " ".join(reasons(d))


def test_a_millisecond_phase_spinning_1e100_rad_is_refused() -> None:
    d = edited("route.0.duration_s", 1e-60)
    d["route"][0]["yaw_deg"] = math.degrees(1e100)
    rs = " ".join(reasons(d))
    assert "route[0].duration_s" in rs and "route[0].yaw_deg" in rs


def test_3d_thrust_ranges() -> None:
    from tests.service.scenarios import example

    raw = example("quadcopter_gap_3d")
    raw["limits"]["max_thrust_N"] = 1e300
    reason_with(raw, "limits.max_thrust_N", "10 MN")
    raw = example("quadcopter_gap_3d")
    raw["obstacles"][0]["z_range"] = [0.0, 1e30]
    reason_with(raw, "obstacles[0].z_range[1]", "local frame")


def test_a_route_scale_making_the_box_larger_than_the_frame() -> None:
    d = scaled(1e5)
    d["route"] = [{"scale": [100.0, 1.0], "duration_s": 10.0}, {"move_to": [5e5, 0.0]}]
    reason_with(d, "route[0].scale", "larger than 2e+06 m")


def test_a_goal_size_no_route_can_stretch_the_start_box_to() -> None:
    d = edited("goal.size", [1e-6, 1.0], scaled(1e5))  # 5e-12 times the 2e5 m start box
    reason_with(d, "goal.size", "times start.size", "scale range")
    load_scenario(edited("goal.size", [1.0, 1.0], scaled(1.0)))


def test_a_phase_too_slight_to_time_but_not_still() -> None:
    d = small_2d()
    d["route"] = [{"move_to": [1e-12, 0.0]}]
    d["goal"]["center"] = [1e-12, 0.0]
    hit = reason_with(d, "route[0]", "too slight to time")
    assert "duration_s" in hit
    d["route"][0]["duration_s"] = 1.0  # a given duration is fine: nothing is derived from it
    load_scenario(d)


def test_the_range_boundaries_themselves_are_accepted() -> None:
    d = small_2d()
    d["limits"]["max_force_N"] = RANGES["force"].high
    d["route"][0]["duration_s"] = RANGES["duration"].low
    d["route"][0]["yaw_deg"] = RANGES["yaw"].high
    d["agents"]["mass_kg"] = RANGES["mass"].low
    sc = load_scenario(d)
    assert sc.route is not None and sc.route[0].duration_s == 1e-3


# --- JSON ---------------------------------------------------------------------------------------


def test_deep_nesting_is_refused_before_the_decoder_recurses() -> None:
    for data in (b"[" * 100_000 + b"]" * 100_000, b'{"name": ' + b"[" * 100_000):
        with pytest.raises(ScenarioError) as e:
            parse_scenario_bytes(data)
        assert "nest 100000 deep" in str(e.value) or "nest 100001 deep" in str(e.value)
    ok = b"[" * MAX_JSON_DEPTH + b"]" * MAX_JSON_DEPTH
    with pytest.raises(ScenarioError, match="JSON object"):  # parsed, then not an object
        parse_scenario_bytes(ok)
    with pytest.raises(ScenarioError, match="deeper than the 64"):
        parse_scenario_bytes(b"[" + ok + b"]")


@pytest.mark.parametrize(
    ("text", "depth"),
    [
        ('{"a": [1, {"b": []}]}', 4),
        ('{"name": "[[[[[[[[[[{{{{{{"}', 1),
        ('{"name": "a \\" [[[[ \\\\", "x": [[1]]}', 3),
        ('{"name": "\\\\\\"[[[["}', 1),
        ("[]", 1),
        ("1", 0),
        ('"[[["', 0),
    ],
)
def test_nesting_depth_ignores_brackets_inside_strings(text: str, depth: int) -> None:
    json.loads(text)  # each case is valid JSON
    assert json_nesting_depth(text.encode()) == depth


def test_nesting_depth_across_chunks() -> None:
    from service import scenario as module

    n = module._DEPTH_CHUNK + 10  # one string spanning the chunk boundary, brackets inside it
    data = b'{"name": "' + b"[" * n + b'", "x": [[[1]]]}'
    assert json_nesting_depth(data) == 4


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('{"limits": {"max_force_N": 2, "max_force_N": 2000}}', "limits.max_force_N"),
        ('{"dim": 3, "dim": 2}', "dim"),
        ('{"route": [{"move_to": [1, 0]}, {"yaw_deg": 1, "yaw_deg": 2}]}', "route[1].yaw_deg"),
    ],
)
def test_duplicate_keys_are_refused_naming_the_key_path(text: str, field: str) -> None:
    with pytest.raises(ScenarioError) as e:
        parse_scenario_bytes(text.encode())
    assert [r.field for r in e.value.reasons] == [field]
    assert "twice" in e.value.reasons[0].message


def test_lone_surrogates_are_refused_paired_ones_accepted() -> None:
    with pytest.raises(ScenarioError, match="surrogate"):
        parse_scenario_bytes(b'{"name": "a\\ud800b"}')
    with pytest.raises(ScenarioError, match="surrogate"):
        parse_scenario_bytes(b'{"\\udc00": 1}')
    assert parse_scenario_bytes(b'{"name": "\\ud83d\\ude81"}') == {"name": "\U0001f681"}


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("name", "a\x00b"),
        ("name", "line\nbreak"),
        ("name", "esc\x1b[31m"),
        ("name", "c1\x85"),
        ("route.0.name", "\x00"),
    ],
)
def test_control_characters_in_names(path: str, value: str) -> None:
    field = path.replace(".0.", "[0].")
    reason_with(edited(path, value), field, "printable", "fix:")


def test_control_characters_in_obstacle_names_and_descriptions() -> None:
    raw = paper()
    raw["obstacles"][0]["name"] = "O\x001"
    reason_with(raw, "obstacles[0].name", "U+0000")
    raw = paper()
    raw["description"] = "two lines\nand a\ttab"
    load_scenario(raw)
    raw["description"] = "nul \x00"
    reason_with(raw, "description", "U+0000")


# --- caps -----------------------------------------------------------------------------------


def long_route(n: int) -> dict[str, Any]:
    d = small_2d()
    d["route"] = [{"move_to": [5.0 * ((k + 1) % 2), 0.0]} for k in range(n)]
    d["goal"]["center"] = d["route"][-1]["move_to"]
    return d


def test_route_phases_are_capped_before_validation() -> None:
    caps = ScenarioCaps(max_route_phases=3)
    load_scenario(long_route(3), caps=caps)
    hit = reason_with(long_route(4), "route", "4 phases", "3 accepted", caps=caps)
    assert "max_route_phases" in hit and "FLEET_MAX_ROUTE_PHASES" in hit
    # the default cap; the cap is read off the raw object, so the invalid phases are not even
    # looked at (only the cap's reason)
    raw = long_route(1)
    raw["route"] = [{"move_to": "junk"}] * 1000
    rs = reasons(raw)
    assert len(rs) == 1 and "1000 phases" in rs[0] and "200 accepted" in rs[0]


def polygon(n: int, r: float = 20.0) -> list[list[float]]:
    return [
        [r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n)] for k in range(n)
    ]


def test_polygon_vertices_and_obstacles_are_capped() -> None:
    d = small_2d(domain={"polygon": polygon(256)})
    load_scenario(d)
    d = small_2d(domain={"polygon": polygon(413)})
    hit = reason_with(d, "domain.polygon", "413 vertices", "256 accepted")
    assert "max_polygon_vertices" in hit
    d = small_2d(obstacles=[{"name": "far", "polygon": [[p[0] + 100, p[1]] for p in polygon(300)]}])
    reason_with(d, "obstacles[0].polygon", "300 vertices")
    box = [[0.0, 50.0], [1.0, 50.0], [1.0, 51.0], [0.0, 51.0]]
    d = small_2d(
        obstacles=[{"name": f"o{k}", "polygon": [[x + 2 * k, y] for x, y in box]} for k in range(5)]
    )
    load_scenario(d, caps=ScenarioCaps(max_obstacles=5))
    hit = reason_with(
        d, "obstacles", "5 obstacles", "4 accepted", caps=ScenarioCaps(max_obstacles=4)
    )
    assert "FLEET_MAX_OBSTACLES" in hit


def test_agents_are_capped_listed_or_generated() -> None:
    caps = ScenarioCaps(max_agents=3)
    reason_with(small_2d(), "agents", "4 agents", "3 accepted", caps=caps)
    d = small_2d()
    d["agents"] = {
        "generate": {"count": 10**7, "min_spacing_m": 0.1},
        "radius_m": 0.01,
        "mass_kg": 0.5,
    }
    reason_with(d, "agents", "10000000 agents", "3 accepted", caps=caps)


# --- the false rejection and the seed -------------------------------------------------------


def yawed_goal() -> dict[str, Any]:
    """A route that ends at yaw 90 deg in a domain too short along x for the goal box at yaw 0."""
    d = small_2d()
    d["domain"] = {"polygon": [[-3, -3], [5.8, -3], [5.8, 3], [-3, 3]]}
    d["route"] = [{"scale": [2.0, 0.5]}, {"yaw_deg": 90}, {"move_to": [5, 0]}]
    d["goal"] = {"center": [5, 0], "size": [4, 1]}
    return d


def test_the_goal_box_is_checked_at_the_routes_final_yaw() -> None:
    doc = plan_document(yawed_goal())
    assert doc["certificate"]["ok"]
    d = yawed_goal()
    d["goal"]["yaw_deg"] = 0.0  # now it is asked for at yaw 0, where it does not fit
    reason_with(d, "goal", "not inside the domain")
    d = yawed_goal()
    d["route"][1]["yaw_deg"] = 0.0  # the route ends at yaw 0: refused at input, as it must be
    reason_with(d, "goal", "not inside the domain")


def test_without_a_route_only_a_goal_that_fits_at_no_yaw_is_refused() -> None:
    d = yawed_goal()
    del d["route"]
    sc = load_scenario(d)  # at yaw 90 it fits: the route planner may pick that yaw
    assert sc.route is None
    load_scenario(yawed_goal(), ignore_route=True)  # `fleet plan --auto`: the same
    d["goal"]["size"] = [7.0, 7.0]  # wider than the domain at every yaw
    reason_with(d, "goal", "not inside the domain")


def test_a_negative_seed_names_the_seed() -> None:
    d = small_2d()
    d["agents"] = {
        "generate": {"count": 10, "layout": "random", "min_spacing_m": 0.1, "seed": -1},
        "radius_m": 0.02,
        "mass_kg": 0.5,
    }
    hit = reason_with(d, "agents.generate.seed", "-1")
    assert "enlarge the start box" not in hit and "seed between 0" in hit


# --- plan files and sampling ----------------------------------------------------------------


@pytest.fixture(scope="module")
def paper_plan() -> dict[str, Any]:
    return plan_document(paper())


def test_sampling_refuses_a_huge_count_before_allocating(paper_plan: dict[str, Any]) -> None:
    with pytest.raises(RequestError) as e:
        sample_plan(paper_plan, 1e-12)  # 47 TiB: formerly numpy's MemoryError
    r = e.value.reasons[0]
    assert r.field == "dt" and "6.5e+12 times" in r.message and "dt >=" in (r.fix or "")
    for dt in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(RequestError, match="finite number > 0"):
            sample_plan(paper_plan, dt)
    arrays = sample_plan(paper_plan, 0.5)
    assert arrays["t"].shape == (14,)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda m: m["phases"][-1].update(duration_s=1e-160), "motion_map.phases[3].duration_s"),
        (
            lambda m: m["phases"][-1]["to"].update(center=[1e300, -4.0]),
            "motion_map.phases[3].to.center",
        ),
        (lambda m: m["phases"][-1]["to"].update(yaw_rad=1e300), "motion_map.phases[3].to.yaw_rad"),
        (
            lambda m: m["phases"][-1]["to"].update(scale=[1e-300, 1.0]),
            "motion_map.phases[3].to.scale",
        ),
    ],
)
def test_hand_edited_maps_out_of_range_are_refused(paper_plan: dict, edit, field: str) -> None:
    doc = copy.deepcopy(paper_plan)
    edit(doc["motion_map"])
    with pytest.raises(PlanFileError) as e:
        load_plan_document(doc)
    assert [r.field for r in e.value.reasons] == [field]


# --- the command line -----------------------------------------------------------------------

CLI_CASES = {
    "positions_1e300": (scaled(1e300), "agents.positions[0][0]"),
    "positions_1e200_rotated": (scaled(1e200, 30.0), "agents.positions[0][0]"),
    "max_force_1e-300": (edited("limits.max_force_N", 1e-300), "limits.max_force_N"),
    "duration_1e-105": (edited("route.0.duration_s", 1e-105), "route[0].duration_s"),
    "duration_1e-160": (edited("route.0.duration_s", 1e-160), "route[0].duration_s"),
    "duration_1e300": (edited("route.0.duration_s", 1e300), "route[0].duration_s"),
    "yaw_1e308": (edited("route.0.yaw_deg", 1e308), "route[0].yaw_deg"),
    "nul_name": (edited("name", "a\x00b"), "name"),
    "negative_seed": (
        edited(
            "agents",
            {
                "generate": {"count": 4, "layout": "random", "min_spacing_m": 0.1, "seed": -1},
                "radius_m": 0.02,
                "mass_kg": 0.5,
            },
        ),
        "agents.generate.seed",
    ),
    "route_1000": (long_route(1000), "route"),
    "domain_413": (small_2d(domain={"polygon": polygon(413)}), "domain.polygon"),
}

RAW_CLI_CASES = {
    "nested": (b"[" * 100_000 + b"]" * 100_000, "nest 100000 deep"),
    "duplicate_force": (
        json.dumps(small_2d())
        .replace('"max_force_N": 3.0', '"max_force_N": 2, "max_force_N": 2000')
        .encode(),
        "limits.max_force_N: the key occurs twice",
    ),
    "duplicate_dim": (
        json.dumps(small_2d()).replace('"dim": 2', '"dim": 3, "dim": 2').encode(),
        "dim: the key occurs twice",
    ),
}


def run_fleet(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = fleet_main(argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_fleet_plan_exits_2_naming_the_field(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    raw, field = CLI_CASES[case]
    src = tmp_path / "s.json"
    src.write_text(json.dumps(raw))
    code, err = run_fleet(["plan", str(src), "-q"], capsys)
    assert code == 2, err
    assert f"fleet: {field}:" in err and "fix:" in err


@pytest.mark.parametrize("case", sorted(RAW_CLI_CASES))
def test_fleet_plan_check_and_sample_refuse_bad_json(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, needle = RAW_CLI_CASES[case]
    src = tmp_path / "s.json"
    src.write_bytes(data)
    for argv in (
        ["plan", str(src)],
        ["check", str(src)],
        ["sample", str(src), "-o", str(tmp_path / "x.npz")],
    ):
        code, err = run_fleet(argv, capsys)
        assert code == 2 and needle in err, (argv, err)


def test_fleet_sample_tiny_dt_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], paper_plan: dict[str, Any]
) -> None:
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(paper_plan))
    code, err = run_fleet(
        ["sample", str(plan), "--dt", "1e-12", "-o", str(tmp_path / "s.npz")], capsys
    )
    assert code == 2 and "fleet: dt:" in err and "use dt >=" in err
    assert not (tmp_path / "s.npz").exists()


# --- no traceback, whatever the numbers -----------------------------------------------------

EXTREMES = st.one_of(
    st.sampled_from(
        [
            0.0,
            -0.0,
            1e-320,
            5e-324,
            1e-300,
            1e-160,
            1e-105,
            1e-60,
            1e-12,
            1e-3,
            1.0,
            1e6,
            1e12,
            1e100,
            1e200,
            1e300,
            1.7976931348623157e308,
        ]
    ),
    st.floats(allow_nan=False, allow_infinity=False),
).flatmap(lambda v: st.sampled_from([v, -v]))

NUMERIC_PATHS = [
    "agents.positions.0.0",
    "agents.positions.3.1",
    "agents.radius_m",
    "agents.mass_kg",
    "limits.max_force_N",
    "limits.min_separation_m",
    "limits.max_separation_m",
    "limits.tracking_error_m",
    "start.center.0",
    "start.size.1",
    "start.yaw_deg",
    "goal.center.1",
    "goal.yaw_deg",
    "route.0.move_to.0",
    "route.0.duration_s",
    "route.0.yaw_deg",
    "route.1.scale.0",
    "route.1.duration_s",
]


def two_phase() -> dict[str, Any]:
    d = small_2d()
    d["route"] = [{"move_to": [5, 0], "duration_s": 3.0}, {"scale": [0.5, 0.5]}]
    return d


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.sampled_from(NUMERIC_PATHS), EXTREMES), min_size=1, max_size=3))
def test_random_finite_extremes_give_a_plan_or_a_clean_refusal(edits) -> None:
    d = two_phase()
    for path, value in edits:
        d = edited(path, value, d)
    try:
        p = plan_scenario(d, expired=deadline(5.0))
    except ScenarioError as e:
        assert e.reasons and all(r.field for r in e.reasons)
        return
    assert math.isfinite(p.motion_map.duration_s)
    assert all(math.isfinite(ph.duration_s) and ph.duration_s > 0 for ph in p.motion_map.phases)


def test_many_schema_reasons_are_listed_up_to_a_bound() -> None:
    from service.scenario import MAX_LISTED_REASONS

    d = small_2d()
    d["agents"]["positions"] = [[1e300 + k, 0.0] for k in range(1000)]
    rs = reasons(d)
    assert len(rs) == MAX_LISTED_REASONS + 1
    assert rs[0].startswith("scenario: 950 more problems")
    assert rs[1].startswith("agents.positions[0][0]")
