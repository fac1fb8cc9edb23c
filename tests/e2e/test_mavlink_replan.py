"""End to end over MAVLink, issue 13 (h): the certified stop and the replan around a pop-up
obstacle, flown by four `fleet bridge` processes streaming to four simulated autopilots
(`fleet vehicle`), with `fleet serve`'s router and checker, on the 3-D case study.

An obstacle appears across leg 3: the server stops the fleet, replans from the rest pose and
hands the new plan over once the swarm rests; every bridge flies its vehicle's stop, waits on
it, and flies the new plan to the goal. The checker of each plan version reports 0 violations.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from service.commands.demo_harness import DemoRun
from service.commands.demo_mavlink import fly, subset_scenario

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study_3d.json").read_text())
ACROSS_LEG_3 = {
    "name": "P1",
    "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]],
    "z_range": [0.0, 20.0],
}


def test_h_a_pop_up_obstacle_is_stopped_for_and_flown_around_over_mavlink(tmp_path) -> None:
    run = DemoRun(subset_scenario(SCENARIO, 4), tmp_path / "data", fleet="e2ereplan")
    replies: list[dict[str, Any]] = []
    errors: list[BaseException] = []
    done = threading.Event()

    def add_obstacle_in_leg_3() -> None:
        try:  # bounded: the mission starts within a minute or the test fails anyway
            deadline = time.monotonic() + 120.0
            while run.start_time_unix_s is None and time.monotonic() < deadline:
                if done.wait(0.05):
                    return
            if run.start_time_unix_s is None:
                return
            done.wait(max(0.0, run.start_time_unix_s + 3.2 - time.time()))
            if not done.is_set():
                replies.append(
                    run.http("POST", f"/missions/{run.mission_id}/obstacles", ACROSS_LEG_3)
                )
        except BaseException as exc:  # reported by the test below
            errors.append(exc)

    adder = threading.Thread(target=add_obstacle_in_leg_3, daemon=True)
    try:
        run.start_server()
        run.submit()
        adder.start()
        report = fly(run)
        if replies and report.get("plan_version") != replies[0].get("plan_version"):
            report = run.wait_report(30.0)
        timeline = run.http("GET", f"/missions/{run.mission_id}/timeline")
    finally:
        done.set()
        adder.join(10.0)
        run.stop()
    assert not errors, errors
    (reply,) = replies
    assert reply["action"] == "replanned", reply["reasons"]
    assert reply["stop_path_clear"] is True
    assert report["plan_version"] == reply["plan_version"]
    assert report["violations"] == [], [v["message"] for v in report["violations"]][:4]
    assert report["lost_agents"] == []
    assert report["agents_in_goal"] == ["a00", "a01", "a02", "a03"]
    (before,) = [e for e in timeline["entries"] if e["kind"] == "report"]
    assert before["violation_count"] == 0, before["violations"]
    causes = [e.get("cause") for e in timeline["entries"] if e["kind"] == "plan"]
    assert causes == ["start", "replan"]
