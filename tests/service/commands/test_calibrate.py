"""``fleet calibrate``'s parts that do not fly: levels, the scenario each flies, and writing the
measured budgets into a profile (the flights themselves are PX4's: docs/benchmarks.md)."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS, load_profile
from service.commands.calibrate import (
    DEFAULT_LEVELS,
    Level,
    level_limits,
    level_scenario,
    parse_level,
    write_budgets,
)
from service.errors import ScenarioError
from service.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[3]
PX4 = load_profile("px4_sih_quadx")


def test_a_level_is_a_fraction_of_the_profile_s_limits_or_explicit_ones() -> None:
    half = level_limits(Level("half", 0.5), PX4)
    assert set(half) == set(BUDGET_LIMIT_KEYS)
    assert half["max_acc_xy_mps2"] == PX4.max_acc_xy_mps2 / 2
    assert half["max_tilt_deg"] == PX4.max_tilt_deg / 2
    assert level_limits(Level("profile", 1.0), PX4)["max_speed_xy_mps"] == PX4.max_speed_xy_mps
    (case,) = [lv for lv in DEFAULT_LEVELS if lv.name == "case_study"]
    example = json.loads((ROOT / "examples" / "paper_case_study_3d_px4.json").read_text())
    # the default level of that name flies exactly the example's limits
    assert level_limits(case, PX4) == {k: example["limits"][k] for k in BUDGET_LIMIT_KEYS}


def test_levels_parse_from_the_command_line_and_bad_ones_say_the_form() -> None:
    assert parse_level("gentle=0.4") == Level("gentle", 0.4)
    lv = parse_level("mine:1,20,3,1,0.5")
    assert dict(lv.limits) == dict(zip(BUDGET_LIMIT_KEYS, [1.0, 20.0, 3.0, 1.0, 0.5], strict=True))
    for bad in ("x=0", "x=1.5", "=0.5", "x:1,2,3", "x:1,2,3,4,-1", "x:a,b,c,d,e", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="NAME"):
            parse_level(bad)


def test_each_level_flies_the_scenario_within_its_limits_and_the_profile_s_budget_for_them() -> (
    None
):
    base = json.loads((ROOT / "examples" / "paper_case_study_3d_px4.json").read_text())
    base["limits"]["tracking_error_m"] = 9.0  # a budget of the file's own is dropped
    for level in DEFAULT_LEVELS:
        limits = level_limits(level, PX4)
        sc = level_scenario(base, limits)
        assert "tracking_error_m" not in sc["limits"]
        assert base["limits"]["tracking_error_m"] == 9.0  # the base is not changed
        try:
            loaded = load_scenario(sc)
        except ScenarioError as e:
            # a budget the geometry cannot hold is refused, naming the box it inflates
            assert level.name == "profile", [r.message for r in e.reasons]
            assert all("inflated by" in r.message for r in e.reasons), e.reasons
            continue
        assert loaded.limits.max_acc_xy_mps2 == limits["max_acc_xy_mps2"]
        wanted = PX4.budget_for(limits)
        assert loaded.limits.tracking_error_m == (
            PX4.tracking_error_m if wanted is None else wanted.tracking_error_m
        )


def _data(levels: list[tuple[str, float, float]]) -> tuple[list[dict], dict]:
    from service.tracking_calibration import budget_table

    rows = [(name, level_limits(Level(name, f), PX4), b) for name, f, b in levels]
    table = budget_table(rows)
    data = {
        "against": "PX4 SITL",
        "vehicles": 4,
        "repeats": 1,
        "scenario": "s",
        "margin": 0.25,
        "budget_step_m": 0.05,
        "levels": [
            {"level": n, "budget_m": b, "runs": [{"error_m": {"worst": b / 1.25}}]}
            for n, _f, b in levels
        ],
    }
    return table, data


def test_writing_the_budgets_gives_the_profile_its_table_and_its_own_budget(tmp_path) -> None:
    target = tmp_path / "px4_sih_quadx.json"
    target.write_text((ROOT / "firmware_sim" / "vehicle_profiles" / target.name).read_text())
    table, data = _data([("half", 0.5, 1.2), ("profile", 1.0, 3.1)])
    write_budgets(target, table, data, tmp_path / "calibration" / "px4_sih_quadx.json")
    p = load_profile(target)
    assert p.tracking_error_m == 3.1  # the level at the profile's own limits
    assert [b.level for b in p.tracking_budgets] == ["half", "profile"]
    assert p.budget_for(level_limits(Level("half", 0.5), PX4)).tracking_error_m == 1.2
    assert p.calibration == "calibration/px4_sih_quadx.json"
    assert p.budget_source.startswith("measured by fleet calibrate")
    assert "half 0.96 m (1)" in p.budget_source and "profile 2.48 m (1)" in p.budget_source
    # a gentler level never gets less than a gentler one inside it measured
    table, data = _data([("half", 0.5, 2.0), ("most", 0.75, 1.0)])
    write_budgets(target, table, data, tmp_path / "c.json")
    assert (
        load_profile(target).budget_for(level_limits(Level("most", 0.75), PX4)).tracking_error_m
        == 2.0
    )


def test_fleet_calibrate_help_names_what_it_measures_and_a_missing_px4_exits_2(tmp_path) -> None:
    help_text = subprocess.run(
        [sys.executable, "-m", "service.cli", "calibrate", "--help"],
        capture_output=True, text=True, cwd=ROOT, check=True,
    ).stdout  # fmt: skip
    for word in ("--level", "--margin", "--write", "jerk", "tilt", "PX4 SITL"):
        assert word in help_text
    env = {"FLEET_PX4_SITL": str(tmp_path / "no_px4"), "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "calibrate", "-q"],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2
    assert "FLEET_PX4_SITL" in done.stderr


def test_a_run_of_some_levels_keeps_the_others_measured_before(tmp_path) -> None:
    from service.commands.calibrate import CALIBRATION_FORMAT, kept_levels

    out = tmp_path / "cal.json"
    assert kept_levels(out, PX4, {"x"}) == []  # no earlier file
    half = level_limits(Level("half", 0.5), PX4)
    beyond = {**half, "max_speed_xy_mps": PX4.max_speed_xy_mps * 2}
    levels = [
        {"level": "half", "limits": half, "budget_m": 1.0, "runs": []},
        {"level": "profile", "limits": half, "budget_m": 2.0, "runs": []},
        {"level": "old_fast", "limits": beyond, "budget_m": 5.0, "runs": []},  # now beyond
        {"level": "failed", "limits": half, "runs": [{"error": "no samples"}]},
    ]
    out.write_text(json.dumps({"format": CALIBRATION_FORMAT, "profile": PX4.name,
                               "levels": levels}))  # fmt: skip
    assert [e["level"] for e in kept_levels(out, PX4, {"profile"})] == ["half"]
    other = load_profile("px4_sih_quadx")
    object.__setattr__(other, "name", "another")
    assert kept_levels(out, other, set()) == []  # another profile's data
    out.write_text("not json")
    assert kept_levels(out, PX4, set()) == []
