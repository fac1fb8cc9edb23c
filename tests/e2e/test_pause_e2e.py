"""End to end, issue 13 (c) and item 6, through the server: a real ``fleet serve`` (its router,
its signing key, its checker) and 16 real ``fleet agent`` processes flying the paper's case
study.

- ``POST /missions/{id}/pause`` at the peak speed of leg 2: every agent switches at the
  reply's t_h, rests within the plan's worst stop time and distance, on its planned path (the
  server's checker judges it against the stop: 0 violations); then ``POST .../resume`` flies
  the rest to the goal with 0 violations.
- A planted violation (a forged telemetry sample over the force limit) makes the server's
  checker publish the default reaction, a pause, by itself: every agent stops.
"""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from firmware_sim import wire, zlink
from firmware_sim.stop import plan_stop
from firmware_sim.zenoh_tls import ZenohCredentials
from service.commands.common import reference_positions
from service.commands.demo_harness import DemoHttpError, DemoRun
from service.commands.fleet_listeners import AliveWatch, FleetListener
from service.distribution import motion_map_of

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())


class Recorder(FleetListener):
    """Every telemetry sample of the fleet, per agent, in arrival order."""

    def __init__(self, endpoint: str, fleet: str, credentials: Any = None) -> None:
        super().__init__(endpoint, fleet, credentials=credentials)
        self.samples: dict[str, list[wire.TelemetrySample]] = defaultdict(list)
        self._subscribe_telemetry(lambda msg, payload: self.samples[msg.agent_id].append(msg))

    def of(self, aid: str) -> list[wire.TelemetrySample]:
        with self._lock:
            return list(self.samples[aid])


def _fleet_up(run: DemoRun) -> Recorder:
    run.start_server()
    run.submit()
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    try:
        run.spawn_agents()
        assert watch.wait_alive(16, 90.0), f"only {watch.count()} agents came up"
    finally:
        watch.close()
    return Recorder(run.endpoint, run.fleet, run.checker_credentials)


def _wait_for_rest(
    run: DemoRun, rec: Recorder, stop: dict[str, Any], timeout_s: float = 5.0
) -> None:
    """Until every agent has a sample from after its stop's worst stop time (telemetry comes at
    20 Hz per process: the report can be final a few ms after that instant), at most timeout_s."""
    assert run.plan is not None and run.plan.stop is not None
    assert run.start_time_unix_s is not None
    rest_from = run.start_time_unix_s + stop["t_h_s"] + run.plan.stop.worst_stop_time_s
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(any(s.t_unix_s >= rest_from for s in rec.of(a)) for a in run.agent_ids()):
            return
        time.sleep(0.05)


def _check_stopped(run: DemoRun, rec: Recorder, stop: dict[str, Any], state: str) -> None:
    """Every agent switched at t_h, is at rest within the worst stop time and distance, at
    the stop's rest pose on its path, in the given state."""
    _wait_for_rest(run, rec, stop)
    assert run.plan is not None and run.start_time_unix_s is not None
    m = motion_map_of(run.plan)
    X = reference_positions(run.plan)
    stop_doc = run.plan.stop
    assert stop_doc is not None
    start, t_h = run.start_time_unix_s, stop["t_h_s"]
    planned = plan_stop(m, t_h)
    assert stop["t_rest_s"] == planned.t_rest_s <= t_h + stop_doc.worst_stop_time_s + 1e-9
    rest_from = start + t_h + stop_doc.worst_stop_time_s
    for i, aid in enumerate(run.agent_ids()):
        mine = [s for s in rec.of(aid) if s.mission_id == run.mission_id]
        after = [s for s in mine if s.t_unix_s > start + t_h + 0.03]
        assert after and after[0].state == wire.STATE_STOPPING, (aid, after[:1])
        before = {s.state for s in mine if start + 0.1 < s.t_unix_s < start + t_h - 0.03}
        assert before == {wire.STATE_FLYING}, (aid, before)
        at_rest = [s for s in mine if s.t_unix_s >= rest_from]
        assert at_rest and {s.state for s in at_rest} == {state}, aid
        assert math.hypot(*at_rest[-1].velocity) < 0.01, aid
        rest_pose = planned.setpoint(m, t_h + 60.0, tuple(X[i]))[0]
        assert math.dist(at_rest[-1].position, rest_pose) < 0.01, aid
        at_h = min(mine, key=lambda s: abs(s.t_unix_s - (start + t_h)))
        assert math.dist(at_rest[-1].position, at_h.position) <= stop_doc.worst_stop_distance_m


def test_c_pause_at_the_peak_of_leg_2_then_resume_to_the_goal_with_no_violation(
    tmp_path,
) -> None:
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="pz", per_process=4)
    rec = None
    try:
        rec = _fleet_up(run)
        run.start()  # the guarded start
        assert run.plan is not None and run.start_time_unix_s is not None
        m = motion_map_of(run.plan)
        leg_2 = m.phases[2]
        t_peak = leg_2.t0_s + 0.5 * leg_2.duration_s
        lead = 0.3  # the server's default stop_lead_s
        time.sleep(max(0.0, run.start_time_unix_s + t_peak - lead - time.time()))
        paused = run.http("POST", f"/missions/{run.mission_id}/pause")
        assert paused["state"] == "paused"
        stop = paused["stop"]
        assert stop["kind"] == "pause" and abs(stop["t_h_s"] - t_peak) < 0.1, stop
        paused_report = run.wait_report(30.0)
        _check_stopped(run, rec, stop, wire.STATE_PAUSED)
        assert run.http("GET", f"/missions/{run.mission_id}")["state"] == "paused"

        # resume: the certified rest of the plan from the rest pose, at the earliest time
        deadline = time.monotonic() + 20.0
        while True:
            try:
                resumed = run.http("POST", f"/missions/{run.mission_id}/resume", {})
                break
            except DemoHttpError as exc:  # agents still reporting their stop: not ready yet
                if exc.status != 409 or time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert resumed["state"] == "started"
        assert resumed["publication"]["resumed_after"] == stop
        assert resumed["start_time_unix_s"] >= stop["t_rest_unix_s"]
        run.start_time_unix_s = resumed["start_time_unix_s"]
        report = run.wait_report(resumed["duration_s"] + 30.0)
    finally:
        if rec is not None:
            rec.close()
        run.stop()
    assert report["final"] is True
    assert report["violations"] == [], report["violations"]
    assert report["lost_agents"] == [] and len(report["agents_in_goal"]) == 16
    # the pause itself, judged by the server's checker against the stop (checked last, so
    # that the resume is flown and judged whatever this says)
    assert paused_report["lost_agents"] == [] and paused_report["agents_seen"] == 16
    assert paused_report["violations"] == [], "\n".join(
        [json.dumps(stop)] + [v["message"] for v in paused_report["violations"]]
    )


def test_a_planted_violation_pauses_the_fleet_by_the_default_reaction(tmp_path) -> None:
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="pv", per_process=4)
    rec = None
    try:
        rec = _fleet_up(run)
        run.start()  # no policy given: on_violation defaults to pause
        assert run.plan is not None and run.start_time_unix_s is not None
        # the forged sample is sent as a03 itself (its own credentials: on the closed bus
        # nobody else may put on its key), as a faulty vehicle would report it
        insider = zlink.open_client(
            [run.endpoint],
            credentials=ZenohCredentials.from_dir(run.credentials_dir("agent-a03")),
            retry_for_s=5.0,
        )
        # at the peak of leg 2 (the fleet at full speed, so the stop has a braking curve to
        # fly: planted at 2.0 s, late in leg 1, a loaded machine's reaction fell where the fleet
        # was nearly at rest and its first sample after t_h was already "paused")
        leg_2 = motion_map_of(run.plan).phases[2]
        t_plant = leg_2.t0_s + 0.5 * leg_2.duration_s - 0.15
        time.sleep(max(0.0, run.start_time_unix_s + t_plant - time.time()))
        real = rec.of("a03")[-1]
        assert real.state == wire.STATE_FLYING
        # a03 as if it pushed 100 N: over the force limit
        forged = replace(real, t_unix_s=time.time(), command_N=100.0)
        planted_at = time.time()
        insider.put(wire.telemetry_key(run.fleet, "a03"), wire.build_telemetry(forged))
        deadline = time.monotonic() + 10.0
        while run.http("GET", f"/missions/{run.mission_id}")["state"] != "paused":
            assert time.monotonic() < deadline, "the reaction did not pause the mission"
            time.sleep(0.05)
        mission = run.http("GET", f"/missions/{run.mission_id}")
        stop = mission["publication"]["stop"]
        assert stop["kind"] == "pause"
        assert planted_at < stop["issued_unix_s"] < stop["t_h_unix_s"]
        report = run.wait_report(30.0)
        insider.close()
        _wait_for_rest(run, rec, stop)
    finally:
        if rec is not None:
            rec.close()
        run.stop()
    assert [v["check"] for v in report["violations"]] == ["force"], report["violations"]
    (reaction,) = report["reactions"]
    assert (reaction["event"], reaction["check"], reaction["policy"]) == (
        "violation",
        "force",
        "pause",
    )
    assert reaction["stop"] == stop
    _check_stopped(run, rec, stop, wire.STATE_PAUSED)
