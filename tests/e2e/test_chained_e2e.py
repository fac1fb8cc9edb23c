"""End to end, issue 13 (a): two chained missions through a real ``fleet serve`` and 16 real
``fleet agent`` processes.  The second scenario starts with ``{"from_mission": <the first>}``:
the server fills in where the first left the fleet, the route planner plans the way back from
there, and the fleet flies from one certified map to the next: 0 violations in both, and no
sample in between off the first map's final hold."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest

from firmware_sim import wire
from firmware_sim.evaluator import evaluate
from service.commands.common import reference_positions
from service.commands.demo_harness import DemoRun
from service.distribution import motion_map_of
from tests.e2e.test_pause_e2e import _fleet_up

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())


def _way_back(first_id: str) -> dict:
    back = copy.deepcopy(SCENARIO)
    back["name"] = "paper_case_study_back"
    back["start"] = {"from_mission": first_id}
    back["goal"] = {"center": [0.0, 0.0], "size": [2.0, 2.0], "yaw_deg": 0.0}
    back.pop("agents")  # filled in from the first mission
    back.pop("route")  # searched from where the fleet is
    return back


def test_a_two_chained_missions_fly_from_one_certified_map_to_the_next(tmp_path) -> None:
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="chain", per_process=4)
    rec = None
    try:
        rec = _fleet_up(run)
        run.start()
        first_id, first = run.mission_id, run.plan
        assert first is not None and run.start_time_unix_s is not None
        first_end = run.start_time_unix_s + first.duration_s
        report_1 = run.wait_report(first.duration_s + 30.0)
        assert first_id is not None
        run.scenario = _way_back(first_id)
        run.submit()
        second = run.plan
        assert second is not None and second.certificate.ok
        run.start()
        second_start = run.start_time_unix_s
        assert second_start is not None
        report_2 = run.wait_report(second.duration_s + 30.0)
    finally:
        if rec is not None:
            rec.close()
        run.stop()
    for report in (report_1, report_2):
        assert report["violations"] == [], [v["message"] for v in report["violations"]][:4]
        assert report["lost_agents"] == [] and len(report["agents_in_goal"]) == 16
    m1, m2 = motion_map_of(first), motion_map_of(second)
    assert m2.phases[0].start == m1.final_pose  # the second map starts where the first ends
    # in between, every agent holds the first map's final setpoint (its certified end)
    X = reference_positions(first)
    limit = first.scenario.limits.tracking_error_m + 0.005  # the checker's slack
    assert rec is not None
    for i, aid in enumerate(run.agent_ids()):
        end = evaluate(m1, first.duration_s + 1.0, tuple(X[i]))[0]
        between = [s for s in rec.of(aid) if first_end + 0.5 < s.t_unix_s < second_start]
        assert len(between) > 10, aid
        assert {s.state for s in between} <= {wire.STATE_AT_GOAL, wire.STATE_WAITING}, aid
        worst = max(math.dist(s.position, end) for s in between)
        assert worst <= limit, (aid, worst)
        # and the second mission begins there
        start_sp = evaluate(m2, 0.0, tuple(X[i]))[0]
        assert math.dist(start_sp, end) < 1e-9, aid
