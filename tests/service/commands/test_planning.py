"""``fleet plan``, ``fleet sample`` and ``fleet check`` as a user runs them (real subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.service.scenarios import EXAMPLES, paper

# every test runs `fleet` as a real subprocess (each one imports the planning stack afresh)
pytestmark = pytest.mark.slow


def fleet(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )


def test_plan_prints_the_table_and_writes_the_plan(tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    r = fleet("plan", str(EXAMPLES / "paper_case_study.json"), "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "peak F N" in r.stdout and "SAFE" in r.stdout
    for coeff in ("0.9341", "1.1500", "1.6336", "1.6918"):
        assert coeff in r.stdout
    doc = json.loads(out.read_text())
    assert doc["duration_s"] == pytest.approx(6.5)
    assert doc["phases"][0]["peak_force_N"] == pytest.approx(0.9341, rel=1e-3)
    assert {"duration_s", "phases", "motion_map", "scenario", "certificate"} <= set(doc)
    cert = doc["certificate"]
    for key in (
        "ok",
        "min_separation_m",
        "min_separation_t_s",
        "max_force_N",
        "min_obstacle_clearance_m",
        "min_det_Q",
        "violations",
    ):
        assert key in cert


def test_plan_json_output_is_one_object(tmp_path: Path) -> None:
    r = fleet("plan", str(EXAMPLES / "quadcopter_gap_3d.json"), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["dim"] == 3 and "peak_thrust_N" in doc["phases"][0]
    assert doc["certificate"]["max_thrust_N"] <= 15.0


def test_sample_writes_the_arrays(tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    assert (
        fleet("plan", str(EXAMPLES / "paper_case_study.json"), "-o", str(plan), "-q").returncode
        == 0
    )
    npz = tmp_path / "s.npz"
    r = fleet("sample", str(plan), "--dt", "0.01", "-o", str(npz))
    assert r.returncode == 0, r.stderr
    with np.load(npz) as z:
        assert z["t"].shape == (651,)
        assert z["x"].shape == (651, 16, 2) == z["v"].shape == z["a"].shape
        np.testing.assert_allclose(z["x"][0], np.array(paper()["agents"]["positions"]))
        centre = z["x"][-1].mean(axis=0)
        np.testing.assert_allclose(centre, [9.0, -4.0], atol=1e-9)
    assert fleet("sample", str(plan), "--dt", "0").returncode == 2


def test_check_catches_a_hand_edited_plan(tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    fleet("plan", str(EXAMPLES / "paper_case_study.json"), "-o", str(plan), "-q")
    assert fleet("check", str(plan)).returncode == 0
    doc = json.loads(plan.read_text())
    doc["motion_map"]["phases"][2]["to"]["center"] = [7.0, -0.5]  # now leg 2 clips O1 ...
    doc["motion_map"]["phases"][3]["from"]["center"] = [7.0, -0.5]
    plan.write_text(json.dumps(doc))
    r = fleet("check", str(plan))
    assert r.returncode == 1
    assert "VIOLATION obstacle" in r.stdout and "O1" in r.stdout
    doc["motion_map"]["phases"][3]["from"]["center"] = [7.0, 1.0]  # ... or is not contiguous
    plan.write_text(json.dumps(doc))
    r = fleet("check", str(plan))
    assert r.returncode == 2 and "must equal" in r.stderr


def test_an_unsafe_scenario_exits_1_and_writes_nothing(tmp_path: Path) -> None:
    raw = paper()
    raw["route"][2]["duration_s"] = 1.0
    src = tmp_path / "fast.json"
    src.write_text(json.dumps(raw))
    out = tmp_path / "plan.json"
    r = fleet("plan", str(src), "-o", str(out))
    assert r.returncode == 1
    assert "VIOLATION force" in r.stdout and "1.8076" in r.stdout
    assert not out.exists()


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("", "empty"),
        ("{oops", "not valid JSON"),
        ('{"name": "x"}', "dim"),
    ],
)
def test_bad_input_is_one_clear_line_per_reason_and_no_traceback(
    tmp_path: Path, content: str, needle: str
) -> None:
    src = tmp_path / "bad.json"
    src.write_text(content)
    r = fleet("plan", str(src))
    assert r.returncode == 2
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_missing_file_and_typo(tmp_path: Path) -> None:
    r = fleet("plan", str(tmp_path / "nope.json"))
    assert r.returncode == 2 and "cannot read" in r.stderr
    raw = paper()
    raw["limits"]["max_forse_N"] = 2
    src = tmp_path / "typo.json"
    src.write_text(json.dumps(raw))
    r = fleet("plan", str(src))
    assert r.returncode == 2 and "limits.max_forse_N: unknown key" in r.stderr


def test_help_lists_every_planning_command() -> None:
    r = fleet("--help")
    assert r.returncode == 0
    for cmd in ("plan", "sample", "check"):
        assert cmd in r.stdout
    r = fleet("plan", "--help")
    assert "minimum time" in r.stdout


def _far_away() -> str:
    raw = paper()
    raw["agents"]["positions"] = [[x * 1e300, y * 1e300] for x, y in raw["agents"]["positions"]]
    return json.dumps(raw)


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("[" * 100_000 + "]" * 100_000, "nest 100000 deep"),
        (
            json.dumps(paper()).replace(
                '"max_force_N": 2.0', '"max_force_N": 2, "max_force_N": 2000'
            ),
            "limits.max_force_N: the key occurs twice",
        ),
        (_far_away(), "agents.positions[0][0]: -1e+300 m is outside the accepted range"),
    ],
)
def test_absurd_input_exits_2_naming_the_field_without_a_traceback(
    tmp_path: Path, content: str, needle: str
) -> None:
    src = tmp_path / "bad.json"
    src.write_text(content)
    for argv in (("plan", str(src)), ("check", str(src))):
        r = fleet(*argv)
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr
        if argv[0] == "plan" or "nest" in needle or "twice" in needle:
            assert needle in r.stderr, r.stderr


def test_sample_refuses_a_tiny_dt_before_allocating(tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    assert (
        fleet("plan", str(EXAMPLES / "paper_case_study.json"), "-o", str(plan), "-q").returncode
        == 0
    )
    r = fleet("sample", str(plan), "--dt", "1e-12", "-o", str(tmp_path / "s.npz"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "fleet: dt:" in r.stderr and "6.5e+12 times" in r.stderr and "use dt >=" in r.stderr


def test_plan_prints_the_proven_speed_and_acceleration_of_a_profiled_plan() -> None:
    r = fleet("plan", str(EXAMPLES / "paper_case_study_3d_px4.json"))
    assert r.returncode == 0, r.stderr
    (line,) = [x for x in r.stdout.splitlines() if x.strip().startswith("max speed xy")]
    assert "climb" in line and "descent" in line and "acc xy" in line
    plain = fleet("plan", str(EXAMPLES / "paper_case_study.json"))
    assert "max speed xy" not in plain.stdout
