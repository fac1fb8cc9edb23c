"""End to end: fleet serve (router, checker), real agent processes, the paper's case study.

Each flight is the case study (6.5 s) plus the server's start lead (3 s, after the agents are
found ready) and a second of settling.  Where a
test is not about separate processes, agents share processes (``fleet agent --count K``).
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

from firmware_sim import wire, zlink
from service.commands.demo_harness import DemoRun
from service.commands.fleet_listeners import AliveWatch

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())


def sleep_until(t_unix_s: float) -> None:
    time.sleep(max(0.0, t_unix_s - time.time()))


def check_clean_flight(report: dict, n: int) -> None:
    assert report["agents_seen"] == n
    assert report["violations"] == []
    assert report["lost_agents"] == []
    assert len(report["agents_in_goal"]) == n
    assert report["min_separation_m"] >= SCENARIO["limits"]["min_separation_m"]
    assert 0 < report["max_force_N"] <= SCENARIO["limits"]["max_force_N"] * (1 + 1e-9)


def run_demo(tmp_path: Path, *flags: str, timeout_s: float = 150) -> dict:
    """`fleet demo --json --quiet` with flags, its data in tmp_path/data and its --out in
    tmp_path/out; the report, once it exited 0."""
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "demo",
            "--json",
            "--quiet",
            *flags,
            "--data-dir",
            str(tmp_path / "data"),
            "--out",
            str(tmp_path / "out"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def test_case_study_with_16_agent_processes_flies_clean(tmp_path) -> None:
    """`fleet demo --json`: 16 separate agent processes, zero violations, all in the goal box."""
    report = run_demo(tmp_path)
    check_clean_flight(report, 16)
    # --out: the report, the plan, its figures and the flight drawn over the plan
    out = tmp_path / "out"
    assert json.loads((out / "report.json").read_text()) == report
    assert json.loads((out / "plan.json").read_text())["certificate"]["ok"]
    for png in ("route", "swarm", "eigenvalues", "force", "margins", "flight"):
        assert (out / f"{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    lines = (out / "telemetry.jsonl").read_text().splitlines()
    assert len(lines) >= 16 * 10 * 6  # about 10 Hz per agent over the flight
    # every agent sampled at about 20 Hz (fleet agent's default --telemetry-rate, one batch per
    # process) for the whole flight (8.5 s of checking)
    assert report["samples_checked"] >= 16 * 20 * 7
    assert report["max_tracking_error_m"] < 0.005
    ids = report["agent_ids"]
    assert ids == [f"a{i:02d}" for i in range(16)]
    # the default set-up flies closed: every process was enrolled under the run's fleet CA, and
    # the agents (which refuse a tcp/ router with credentials) flew over its TLS router
    roster = json.loads((tmp_path / "data" / "zenoh" / "enrolled.json").read_text())
    names = {i["name"] for i in roster["identities"]}
    assert names == {f"agent-a{i:02d}" for i in range(16)} | {"checker"}


def test_the_demo_bus_admits_only_enrolled_processes(run) -> None:
    """A DemoRun's server (as fleet demo starts it) hosts a TLS router: a plain TCP client, a
    TLS client without a certificate and `fleet agent` without credentials cannot join."""
    run.start_server()
    assert run.endpoint.startswith("tls/")
    port = run.endpoint.rsplit(":", 1)[1]
    with pytest.raises(zlink.LinkError):
        zlink.open_client([f"tcp/127.0.0.1:{port}"], retry_for_s=0.0)
    with pytest.raises(zlink.LinkError, match="no credentials"):
        zlink.open_client([run.endpoint], retry_for_s=0.0)
    agent = subprocess.run(
        [sys.executable, "-m", "service.cli", "agent", "--id", "a00", "--reference", "0", "0",
         "--router", run.endpoint, "--public-key", str(run.public_key_path),
         "--connect-timeout-s", "0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert agent.returncode == 3 and "--zenoh-credentials" in agent.stderr
    # with its credentials it connects (and is stopped at once: no map to fly here)
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    watch.close()


@pytest.fixture()
def run(tmp_path):
    r = DemoRun(SCENARIO, tmp_path / "data", fleet="e2e")
    try:
        yield r
    finally:
        r.stop()


def fly(run: DemoRun, watch: AliveWatch, n_up: int) -> float:
    """The guarded start once n_up agents are alive (forced when some agent of the plan is
    meant to be missing at the start); returns the start time, s since the epoch."""
    assert watch.wait_alive(n_up, 60.0), f"{watch.count()} of {n_up} agents came up"
    run.start(force=n_up < run.n_agents())
    return run.start_time_unix_s


def test_sigkill_three_agents_mid_mission_the_rest_fly_on_and_the_lost_are_named(run) -> None:
    """Three agents SIGKILLed and one frozen (SIGSTOP) mid-mission; the checker names all four."""
    run.enroll_groups([[i for i in range(16) if i not in (3, 5, 7, 12)]])
    run.start_server()
    run.submit()
    run.per_process = 1
    victims = run.spawn_agents([3, 7, 12])  # three separate processes to kill
    frozen = run.spawn_agents([5])[0]  # and one to freeze
    run.per_process = 12
    run.spawn_agents([i for i in range(16) if i not in (3, 5, 7, 12)])
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    # a standalone checker too (`fleet monitor`), which learns the start time from the map
    monitor = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "monitor",
            "--plan",
            str(run.data_dir / "demo-plan.json"),
            "--public-key",
            str(run.public_key_path),
            "--router",
            run.endpoint,
            *run.zenoh_args(role="checker"),
            "--fleet",
            run.fleet,
            "--json",
            "--log-level",
            "error",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        t0 = fly(run, watch, 16)
        sleep_until(t0 + 3.0)  # mid-mission, in leg 2
        for p in victims:
            os.kill(p.pid, signal.SIGKILL)
        os.kill(frozen.pid, signal.SIGSTOP)
        report = run.wait_report(30.0)
        out, err = monitor.communicate(timeout=30)
    finally:
        os.kill(frozen.pid, signal.SIGKILL)
        watch.close()
        if monitor.poll() is None:
            monitor.kill()
            monitor.wait(5)
    killed = ["a03", "a07", "a12"]
    lost = ["a03", "a05", "a07", "a12"]
    for rep in (report, json.loads(out)):
        assert rep["lost_agents"] == lost
        by = {(v["check"], v["agents"][0]): v for v in rep["violations"]}
        assert set(by) == {("vanished", a) for a in lost} | {("silent", "a05")}
        for a in killed:  # the token went with the process: the time is the kill's
            assert 2.9 < by[("vanished", a)]["t_mission_s"] < 3.6
        # the frozen one: silent from its last sample, its token gone after its 1 s lease
        assert 2.9 < by[("silent", "a05")]["t_mission_s"] < 3.3
        assert 3.5 < by[("vanished", "a05")]["t_mission_s"] < 5.5
    assert monitor.returncode == 1, err[-2000:]  # it found violations
    assert json.loads(out)["mission_id"] == run.mission_id
    others = [f"a{i:02d}" for i in range(16) if f"a{i:02d}" not in lost]
    assert report["agents_in_goal"] == others  # the others flew on and arrived
    assert report["min_separation_m"] >= SCENARIO["limits"]["min_separation_m"]


def test_router_restart_mid_mission_agents_keep_flying_and_the_checker_recovers(tmp_path):
    run = DemoRun(SCENARIO, tmp_path / "data", fleet="e2e", external_router=True, per_process=8)
    try:
        run.start_server()
        run.submit()
        run.spawn_agents()
        watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
        try:
            t0 = fly(run, watch, 16)
        finally:
            watch.close()
        sleep_until(t0 + 2.0)
        run.router.send_signal(signal.SIGKILL)
        run.router.wait(5.0)
        time.sleep(1.0)
        run.start_router()  # same endpoint, a new router process
        report = run.wait_report(40.0)
    finally:
        run.stop()
    assert report["outages"], "the checker noticed that it lost its router"
    assert report["outages"][0]["end_unix_s"] is not None
    out_start = report["outages"][0]["start_unix_s"] - t0
    assert 1.9 < out_start < 3.0
    # after the outage the checker saw the agents again, at their goals: they flew the map
    # they held, with no router
    assert report["lost_agents"] == []
    assert report["violations"] == []
    assert len(report["agents_in_goal"]) == 16


def test_late_agent_joins_from_the_queryable_and_forged_and_replayed_maps_are_rejected(run):
    # the agents' own checks (signature, version), so on an open bus: on the secured one the
    # ACL stops the rogue's puts before any agent sees them (tests/service/test_zenoh_security)
    run.secure = False
    run.start_server()
    old = run.submit()
    run.per_process = 15
    run.spawn_agents(list(range(15)))
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    rogue = zlink.open_client([run.endpoint])
    try:
        assert watch.wait_alive(15, 60.0)
        # an earlier mission: started, then aborted; its signed map is kept for a replay
        old_id = old["id"]
        run.http(
            "POST",
            f"/missions/{old_id}/start",
            {"start_time_unix_s": time.time() + 100, "force": True},
        )
        replies = [
            r.ok.payload.to_bytes()
            for r in rogue.get(wire.all_maps_key(run.fleet), timeout=2.0)
            if r.ok
        ]
        old_map = next(d for d in replies if wire.parse_map_envelope(d).mission_id == old_id)
        run.http("POST", f"/missions/{old_id}/abort")
        run.submit()
        t0 = fly(run, watch, 15)
        sleep_until(t0 + 1.5)
        run.per_process = 1
        run.spawn_agents([15], join_on_map=True)  # a late start, mid-flight
        sleep_until(t0 + 2.5)
        rogue.put(wire.map_key(run.fleet, old_id), old_map)  # replay of an old version
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        forged = wire.build_map_envelope(
            wire.parse_map_envelope(old_map).motion_map(),
            fleet=run.fleet,
            mission_id=run.mission_id,
            plan_version=2**40,
            start_time_unix_s=t0 - 3.0,
            valid_until_unix_s=t0 + 100,
            private_key=Ed25519PrivateKey.generate(),
        )
        rogue.put(wire.map_key(run.fleet, run.mission_id), forged)
        report = run.wait_report(30.0)
    finally:
        rogue.close()
        watch.close()
    check_clean_flight(report, 16)
    reasons: dict[str, set[str]] = {}
    for r in report["map_rejections"]:
        reasons.setdefault(r["agent"], set()).add(r["reason"])
    assert set(reasons) == {f"a{i:02d}" for i in range(16)}
    assert all(v == {"stale_version", "wrong_key"} for v in reasons.values()), reasons


def test_3d_quadcopter_scenario_flies_within_its_thrust_bounds(tmp_path) -> None:
    """3-D multirotors (thrust with gravity) through `fleet demo`, 32 agents in 2 processes.

    The planner does not bound the thrust's tilt; its minimum-time phases need more than the
    vehicle model's default 45 degrees, hence --max-tilt-deg 80 (see docs/zenoh.md).
    """
    scenario = ROOT / "examples" / "quadcopter_gap_3d.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "demo",
            "--json",
            "--quiet",
            "--scenario",
            str(scenario),
            "--per-process",
            "16",
            "--max-tilt-deg",
            "80",
            "--data-dir",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    limits = json.loads(scenario.read_text())["limits"]
    assert report["violations"] == [] and report["lost_agents"] == []
    assert report["agents_seen"] == 32 and len(report["agents_in_goal"]) == 32
    assert limits["min_thrust_N"] * (1 - 1e-9) <= report["min_thrust_N"]
    assert report["max_thrust_N"] <= limits["max_thrust_N"] * (1 + 1e-9)
    assert "max_force_N" not in report


def test_demo_agents_flag_sets_the_fleet_size(tmp_path) -> None:
    """`fleet demo --agents 36`: the case study's route for a generated fleet of 36."""
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "demo",
            "--json",
            "--quiet",
            "--agents",
            "36",
            "--per-process",
            "12",
            "--data-dir",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    check_clean_flight(report, 36)


@pytest.mark.parametrize(
    ("example", "most_s"),
    [("paper_case_study_blended.json", 4.0), ("paper_case_study_auto_blended.json", 2.8)],
)
def test_the_case_study_flown_through_its_corners_flies_clean(tmp_path, example, most_s) -> None:
    """Issue 17: the hand route blended (<= 4.0 s) and the automatic route blended (<= 2.8 s),
    both certified, flown by 16 agents (4 processes) over the real bus, clean."""
    report = run_demo(
        tmp_path, "--scenario", str(ROOT / "examples" / example), "--per-process", "4"
    )
    check_clean_flight(report, 16)
    assert report["max_tracking_error_m"] < 0.005
    plan = json.loads((tmp_path / "out" / "plan.json").read_text())
    assert plan["certificate"]["ok"]
    assert plan["motion_map"]["version"] == 5
    assert plan["duration_s"] <= most_s


@pytest.mark.parametrize("per_process", ["1", "4"])
def test_leaders_mode_flies_the_case_study_clean_on_the_closed_bus(tmp_path, per_process) -> None:
    """`fleet demo --mode leaders`: 4 leaders fly the map and stream their states over the
    enrolled TLS bus, the 12 others follow them (never the map); 0 violations, all in the goal
    box, the followers within the certified bound of the plan.  With 4 agents a process, the
    leaders share one process and the followers three."""
    report = run_demo(tmp_path, "--mode", "leaders", "--per-process", per_process)
    check_clean_flight(report, 16)
    plan = json.loads((tmp_path / "out" / "plan.json").read_text())
    assert plan["leaders"]["agents"] == [0, 3, 12, 15]
    assert report["max_tracking_error_m"] < plan["leaders"]["follower_budget_m"]
