"""End to end, issue 13 (b) and (f): the guarded start, and a server SIGKILLed mid-flight.

Real processes and real Zenoh: ``fleet serve`` with its router and checker, ``fleet agent``
processes flying the paper's case study (6.5 s).
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from service.commands.demo_harness import DemoHttpError, DemoRun
from service.commands.fleet_listeners import AliveWatch

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())


def _refused(run: DemoRun, body: dict) -> DemoHttpError:
    with pytest.raises(DemoHttpError) as info:
        run.http("POST", f"/missions/{run.mission_id}/start", body)
    return info.value


def test_b_start_refused_agent_missing_in_the_past_too_soon_then_flown_clean(tmp_path) -> None:
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="gs", per_process=15)
    watch = None
    try:
        run.start_server()
        run.submit()
        watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
        run.spawn_agents(list(range(15)))  # a15 is missing
        assert watch.wait_alive(15, 60.0), f"only {watch.count()} agents came up"
        for start, word in ((time.time() - 1.0, "in the past"), (time.time() + 1.0, "too soon")):
            err = _refused(run, {"start_time_unix_s": start, "force": True})
            assert err.status == 422, err
            assert word in err.body["reasons"][0]["message"]
            earliest = err.body["earliest_start_unix_s"]
            assert time.time() + 2.0 < earliest <= time.time() + 3.0
        # fresh telemetry from all 15 takes a moment after their tokens: wait for the one name
        deadline = time.monotonic() + 20.0
        while True:
            err = _refused(run, {})
            assert err.status == 409, err
            names = [a["agent_id"] for a in err.body["not_ready"]]
            if names == ["a15"] or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert names == ["a15"], err.body
        assert err.body["not_ready"][0]["problem"] == "missing"
        assert run.http("GET", f"/missions/{run.mission_id}")["state"] == "planned"
        run.per_process = 1
        run.spawn_agents([15])
        asked = time.time()
        started = run.start()  # the guarded start: waits until all 16 are ready
        assert started["state"] == "started"
        assert run.start_time_unix_s >= asked + 3.0 - 0.05  # the lead, from when it was asked
        report = run.wait_report(40.0)
    finally:
        if watch is not None:
            watch.close()
        run.stop()
    # readied and led: no agent gets the map late (the 16 of 16 tracking violations)
    assert report["violations"] == [] and report["lost_agents"] == []
    assert report["agents_seen"] == 16 and len(report["agents_in_goal"]) == 16
    assert report["final"] is True


def test_f_server_sigkill_mid_flight_the_map_is_served_again_and_the_report_resumes(tmp_path):
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="gr", per_process=14)
    watch = None
    try:
        run.start_server()
        run.submit()
        watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
        run.spawn_agents(list(range(14)))  # a14 and a15 come only after the restart
        assert watch.wait_alive(14, 60.0), f"only {watch.count()} agents came up"
        watch.close()
        watch = None
        run.start(force=True)  # two agents are missing on purpose
        t0 = run.start_time_unix_s
        time.sleep(max(0.0, t0 + 1.5 - time.time()))
        so_far = run.http("GET", f"/missions/{run.mission_id}/report")
        assert so_far["final"] is False and so_far["samples_checked"] > 0
        run.server.send_signal(signal.SIGKILL)  # the server and the router it hosts
        run.server.wait(5.0)
        killed_at = time.time()
        run.start_server()  # same data dir, same ports
        back_at = time.time()
        run.per_process = 1
        run.spawn_agents([14], join_on_map=True)  # a vehicle already flying: joins on its map
        run.spawn_agents([15])  # late and not on its setpoint: gets the map, stays out
        report = run.wait_report(40.0)
        assert back_at < t0 + 6.5, "the restart took too long for the late agents to matter"
    finally:
        if watch is not None:
            watch.close()
        run.stop()
    assert report["final"] is True and report["server_restarts"] == 1
    (gap,) = [o for o in report["outages"] if o.get("cause") == "server"]
    assert gap["start_unix_s"] <= killed_at <= gap["end_unix_s"] <= back_at + 1.0
    assert report["violations"] == [], report["violations"]
    assert report["lost_agents"] == []
    goal = set(report["agents_in_goal"])
    assert {f"a{i:02d}" for i in range(15)} <= goal  # a14 got the map from the restarted server
    assert "a15" in report["agents_not_in_goal"]  # it missed the start: it held
    assert report["samples_checked"] > so_far["samples_checked"]
