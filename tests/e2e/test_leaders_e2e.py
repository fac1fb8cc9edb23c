"""Leaders mode live, on the demo's closed bus: a leader killed mid-flight (its followers drop it,
the checker pauses the fleet, every follower follows the remaining leaders' certified stop) and
a lying leader (the checker catches its stream off the plan and pauses the fleet)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from service.commands.demo_harness import DemoRun
from service.commands.fleet_listeners import AliveWatch
from tests.e2e.test_demo import sleep_until

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text()) | {
    "mode": "leaders"
}
LEADERS = [0, 3, 12, 15]


@pytest.fixture()
def run(tmp_path):
    r = DemoRun(SCENARIO, tmp_path / "data", fleet="lead")
    try:
        yield r
    finally:
        r.stop()


def _fly(run: DemoRun, liar: int | None = None) -> tuple[dict, list]:
    """Start the server, submit, spawn each leader alone (the liar with --test-lie-m) and the
    followers; start once all are alive; returns (the mission's leader processes, and the
    start time)."""
    run.per_process = 1
    run.enroll_groups([[i] for i in range(16)])
    run.start_server()
    run.submit()
    assert run.plan is not None and run.plan.leaders is not None
    assert list(run.plan.leaders.agents) == LEADERS
    procs = {}
    for i in LEADERS:
        if i == liar:
            run.agent_args = ("--test-lie-m", "0.25", "0.0")
        procs[i] = run.spawn_agents([i])[0]
        run.agent_args = ()
    run.spawn_agents([i for i in range(16) if i not in LEADERS], follow=True)
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    try:
        assert watch.wait_alive(16, 60.0), f"{watch.count()} of 16 agents came up"
        run.start()
    finally:
        watch.close()
    return procs, run.start_time_unix_s


def _mission(run: DemoRun) -> dict:
    return run.http("GET", f"/missions/{run.mission_id}")


def test_a_killed_leader_pauses_the_fleet_on_the_remaining_leaders_stop(run) -> None:
    procs, t0 = _fly(run)
    sleep_until(t0 + 3.0)  # mid-flight, leg 2
    os.kill(procs[12].pid, signal.SIGKILL)
    report = run.wait_report(40.0)
    assert _mission(run)["state"] == "paused"
    checks = {(v["check"], v["agents"][0]) for v in report["violations"]}
    assert checks <= {("vanished", "a12"), ("silent", "a12")}, report["violations"][:5]
    followers = [f"a{i:02d}" for i in range(16) if i not in LEADERS]
    states = report["final_states"]
    assert all(states[a] == "paused" for a in followers), states
    assert report["min_separation_m"] >= SCENARIO["limits"]["min_separation_m"]


def test_a_lying_leader_is_caught_through_its_followers_and_the_fleet_pauses(run) -> None:
    _fly(run, liar=15)
    report = run.wait_report(40.0)
    assert _mission(run)["state"] == "paused"
    # at the source: the checker judges the leaders' stream against the plan
    stream = [v for v in report["violations"] if v["check"] == "leader_stream"]
    assert [v["agents"] for v in stream] == [["a15"]], report["violations"][:5]
    assert 0.9 < stream[0]["t_mission_s"] < 1.0  # streamed for t = 1 s, H = 50 ms ahead
    assert stream[0]["value"] == pytest.approx(0.25, abs=1e-6)
    # and through its followers: off the plan by their weight on it times the lie
    tracking = [v for v in report["violations"] if v["check"] == "tracking"]
    if tracking:  # the pause may come first; those that were judged are followers
        assert all(v["agents"][0] not in {f"a{i:02d}" for i in LEADERS} for v in tracking)
