"""End to end over MAVLink: fleet serve (router, checker), four simulated PX4 autopilots
(`fleet vehicle`), four `fleet bridge` processes, the 3-D case study.

Each vehicle boots disarmed on the ground under its reference position; its bridge arms it and
flies it up to the reference; the mission starts once all four hold there.  The flight is the
3-D case study (6.5 s, the paper's durations) plus a second of lead and a second of settling.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.commands.demo_harness import DemoRun
from service.commands.demo_mavlink import fly, subset_scenario

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study_3d.json").read_text())
LIMITS = SCENARIO["limits"]


def test_case_study_3d_with_four_vehicles_and_four_bridges_flies_clean(tmp_path) -> None:
    """`fleet demo --mavlink --json`: zero violations from the server's checker, all in goal."""
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--mavlink", "--json", "--quiet",
         "--data-dir", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=150,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["agent_ids"] == ["a00", "a01", "a02", "a03"]
    assert report["violations"] == []
    assert report["lost_agents"] == []
    assert report["agents_in_goal"] == report["agent_ids"]
    assert report["map_rejections"] == []
    assert report["min_separation_m"] >= LIMITS["min_separation_m"]
    assert LIMITS["min_thrust_N"] <= report["min_thrust_N"] <= report["max_thrust_N"]
    assert report["max_thrust_N"] <= LIMITS["max_thrust_N"]
    # relayed at the vehicles' 30 Hz LOCAL_POSITION_NED rate for the 8.5 s checked (6.5 s of flight)
    assert report["samples_checked"] >= 4 * 30 * 7
    assert 0 < report["max_tracking_error_m"] <= LIMITS["tracking_error_m"]
    # the goal box is (9, -4, 5) +- (0.5, 0.45, 0.5): the final positions are really there
    for pos in report["final_positions"].values():
        assert abs(pos[0] - 9.0) < 0.6 and abs(pos[1] + 4.0) < 0.55 and abs(pos[2] - 5.0) < 0.1


def test_a_vehicle_killed_mid_flight_is_reported_and_the_others_fly_on(tmp_path) -> None:
    """SIGKILL one `fleet vehicle` in leg 1: its bridge relays nothing more, so the checker
    reports it silent, then lost; the other three arrive with no violation."""
    run = DemoRun(subset_scenario(SCENARIO, 4), tmp_path / "data", fleet="e2emav")
    victim: list[subprocess.Popen] = []

    def say(text: str) -> None:
        # the progress line after the start: kill vehicle 2 about 2 s into the flight (leg 1)
        started = run.start_time_unix_s is not None and "t = " in text
        if started and not victim and time.time() - run.start_time_unix_s > 1.5:
            vehicle = run.agents[5]  # spawned in pairs: bridge 2 is [4], vehicle 2 is [5]
            os.kill(vehicle.pid, signal.SIGKILL)
            victim.append(vehicle)

    try:
        run.start_server()
        run.submit()
        report = fly(run, say=say)
    finally:
        run.stop()
    assert victim, "the vehicle was killed"
    checks = {(v["check"], tuple(v["agents"])) for v in report["violations"]}
    assert ("silent", ("a02",)) in checks
    assert all(agents == ("a02",) for _check, agents in checks), checks
    silent = next(v for v in report["violations"] if v["check"] == "silent")
    assert 1.0 < silent["t_mission_s"] < 4.0  # its last relayed sample, when it was killed
    assert report["lost_agents"] == ["a02"]
    assert report["agents_in_goal"] == ["a00", "a01", "a03"]


def test_leaders_mode_over_mavlink_a_follower_vehicle_flies_from_the_leaders_stream(tmp_path):
    """`fleet demo --mavlink --mode leaders`: three vehicles lead (their bridges fly the map and
    stream their setpoints), the fourth's bridge flies with --follow from their stream, never
    the map; zero violations, all in the goal box, the follower within the certified bound."""
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--mavlink", "--mode", "leaders", "--json",
         "--quiet", "--data-dir", str(tmp_path / "data")],
        cwd=ROOT, capture_output=True, text=True, timeout=150,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    plan = json.loads((tmp_path / "data" / "demo-plan.json").read_text())
    assert plan["leaders"]["agents"] == [0, 1, 2]
    assert report["violations"] == [] and report["agents_in_goal"] == report["agent_ids"]
    assert report["max_tracking_error_m"] <= plan["leaders"]["follower_budget_m"]
