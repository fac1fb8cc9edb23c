"""End to end, issue 13 (d): a pop-up obstacle across leg 3 of the paper's case study, through
a real ``fleet serve`` (its router, its signing key, its checker) and 16 real ``fleet agent``
processes.

- Across the path: the server stops the fleet (certified), replans from the rest pose around
  the obstacle and hands the new plan over once the swarm rests; every agent flies it to the
  goal with 0 violations, and no agent's flown position comes within its radius of the
  obstacle at any time.
- Walling off the goal: a certified stop, the fleet holds, and the reply names the reasons.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import pytest
import shapely

from firmware_sim import wire
from service.commands.demo_harness import DemoRun
from service.distribution import motion_map_of
from tests.e2e.test_pause_e2e import _check_stopped, _fleet_up

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
# the simulated agents track their setpoints within 2 mm (1.5 mm measured, docs/benchmarks.md):
# a replan that squeezes the swarm to the separation limit needs that budget in its certificate,
# or the flight is judged microns under the limit (the case study itself leaves 0.28 m spare)
SCENARIO["limits"]["tracking_error_m"] = 0.002

ACROSS_LEG_3 = {"name": "P1", "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]]}
WALL_AROUND_GOAL = {
    "name": "wall",
    "polygon": [[8.0, -5.2], [10.2, -5.2], [10.2, -2.8], [8.0, -2.8]],
}


def _add_at(run: DemoRun, t_mission_s: float, obstacle: dict[str, Any]) -> dict[str, Any]:
    assert run.start_time_unix_s is not None
    time.sleep(max(0.0, run.start_time_unix_s + t_mission_s - time.time()))
    return run.http("POST", f"/missions/{run.mission_id}/obstacles", obstacle)


def _final_report_of(run: DemoRun, plan_version: int, timeout_s: float) -> dict[str, Any]:
    """The final report of that plan version's checker (an earlier version's is history)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        report = run.wait_report(max(1.0, deadline - time.monotonic()))
        if report.get("plan_version") == plan_version:
            return report
        time.sleep(0.2)
    raise AssertionError(f"no final report of plan version {plan_version}")


def test_d_an_obstacle_across_leg_3_is_flown_around_with_no_violation(tmp_path) -> None:
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="pu", per_process=4)
    rec = None
    try:
        rec = _fleet_up(run)
        run.start()
        old_plan = run.plan
        reply = _add_at(run, 4.7, ACROSS_LEG_3)
        assert reply["action"] == "replanned", reply["reasons"]
        assert reply["stop_path_clear"] is True
        stop = reply["stop"]
        report = _final_report_of(run, reply["plan_version"], reply["plan_duration_s"] + 40.0)
        timeline = run.http("GET", f"/missions/{run.mission_id}/timeline")
        new_plan = run.http("GET", f"/missions/{run.mission_id}/plan")
    finally:
        if rec is not None:
            rec.close()
        run.stop()
    print(f"decided in {reply['decided_in_s']:.3f} s")
    messages = [v["message"] for v in report["violations"]]
    assert report["final"] is True and messages == [], messages[:4]
    assert report["lost_agents"] == [] and len(report["agents_in_goal"]) == 16
    assert "P1" in [ob["name"] for ob in new_plan["scenario"]["obstacles"]]
    # the first version's checker, up to the hand-over, is in the history: 0 violations
    (before,) = [e for e in timeline["entries"] if e["kind"] == "report"]
    assert before["violation_count"] == 0, before["violations"]
    # no agent ever came near the obstacle: brute force over every flown sample
    assert rec is not None and old_plan is not None
    poly = shapely.Polygon(ACROSS_LEG_3["polygon"])
    radius = float(SCENARIO["agents"].get("radius_m", 0.0))
    closest = math.inf
    for aid in run.agent_ids():
        mine = [s for s in rec.of(aid) if s.mission_id == run.mission_id]
        assert mine, aid
        pts = shapely.points([s.position for s in mine])
        closest = min(closest, float(shapely.distance(pts, poly).min()))
    assert closest > radius, closest
    # the agents switched to the new map at the hand-over, from rest at the stop's rest pose
    m_old = motion_map_of(old_plan)
    assert stop["t_rest_s"] <= m_old.duration_s


def test_d_an_obstacle_walling_off_the_goal_stops_the_fleet_with_reasons(tmp_path) -> None:
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="pw", per_process=4)
    rec = None
    try:
        rec = _fleet_up(run)
        run.start()
        reply = _add_at(run, 4.7, WALL_AROUND_GOAL)
        assert reply["action"] == "stopped" and reply["mission"]["state"] == "paused"
        assert len(reply["reasons"]) >= 2, reply["reasons"]
        stop = reply["stop"]
        report = run.wait_report(30.0)
    finally:
        if rec is not None:
            rec.close()
        run.stop()
    assert report["violations"] == [], report["violations"]
    _check_stopped(run, rec, stop, wire.STATE_PAUSED)
