"""``fleet monitor`` as a process on a real Zenoh router: its checker knows the plan's roster,
so a flood of invented agent ids is refused and never crowds the mission's agents out."""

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
from service.checker import MAX_AGENTS_UNLISTED
from service.commands.monitor import mission_roster
from service.distribution import open_router
from service.pipeline import safe_plan_document
from tests.helpers import free_port, wait_for
from tests.service.scenarios import small_2d

FLEET = "t"
MISSION = "m1"


def _plan():
    """small_2d's four agents with a separation limit (the checker needs one)."""
    return safe_plan_document(small_2d(limits={"max_force_N": 3.0, "min_separation_m": 0.1}))


def _sample(agent_id: str, pos: tuple[float, float], cmd_N: float) -> bytes:
    """One telemetry message of agent_id holding still at pos (m) with a force of cmd_N (N)."""
    return wire.build_telemetry(
        wire.TelemetrySample(
            agent_id=agent_id,
            t_unix_s=time.time(),
            mission_id=MISSION,
            plan_version=1,
            state="flying",
            position=pos,
            velocity=(0.0, 0.0),
            command=(cmd_N, 0.0),
            command_N=cmd_N,
            command_kind=wire.COMMAND_FORCE,
            setpoint_position=pos,
            setpoint_velocity=(0.0, 0.0),
            setpoint_acceleration=(0.0, 0.0),
            tracking_error_m=0.0,
        )
    )


def test_mission_roster_names_the_plans_agents_with_their_reference_positions() -> None:
    plan = _plan()
    assert mission_roster(plan) == {
        "a00": (-1.0, -1.0),
        "a01": (1.0, -1.0),
        "a02": (-1.0, 1.0),
        "a03": (1.0, 1.0),
    }


@pytest.mark.slow
def test_a_flood_of_invented_agents_never_crowds_out_the_missions_own(tmp_path: Path) -> None:
    """More invented agents than an unlisted checker admits (MAX_AGENTS_UNLISTED) speak first,
    each with a force far beyond the limit; then the plan's four agents.  The monitor's report
    checks the four, refuses every invented one as unknown_agent, and has no violation."""
    plan = _plan()
    plan_file = tmp_path / "plan.json"
    plan_file.write_text(plan.to_json())
    report_file = tmp_path / "report.json"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    sender = zlink.open_client([endpoint])
    proc = None
    ghosts = MAX_AGENTS_UNLISTED + 200
    try:
        # t = 0 now, so the run lasts the plan's duration plus --settle-s unless stopped
        cmd = [sys.executable, "-m", "service.cli", "monitor", "--plan", str(plan_file),
               "--mission", MISSION, "--start-time-unix-s", str(time.time()),
               "--settle-s", "60", "--silent-after-s", "60", "--lost-after-s", "60",
               "--router", endpoint, "--fleet", FLEET, "--insecure-zenoh",
               "--report", str(report_file), "--json"]  # fmt: skip
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=Path(__file__).resolve().parents[3],
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )
        probe = sender.declare_publisher(wire.telemetry_key(FLEET, "a00"))
        subscribed = wait_for(
            lambda: probe.matching_status.matching or proc.poll() is not None, 20.0
        )
        assert subscribed and proc.poll() is None, proc.communicate(timeout=10.0)
        for k in range(ghosts):
            sender.put(
                wire.telemetry_key(FLEET, f"ghost{k:05d}"),
                _sample(f"ghost{k:05d}", (9.0, 9.0), 50.0),
            )
        roster = mission_roster(plan)
        pubs = {a: sender.declare_publisher(wire.telemetry_key(FLEET, a)) for a in roster}
        for _ in range(10):
            for a, x in roster.items():
                pubs[a].put(_sample(a, (x[0], x[1]), 0.1))
            time.sleep(0.05)
        time.sleep(0.5)  # delivered and drained (the loop drains every 20 ms)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20.0)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10.0)
        sender.close()
        router.close()
    assert proc.returncode == 0, err
    report = json.loads(report_file.read_text())
    assert report == json.loads(out)
    assert report["agent_ids"] == ["a00", "a01", "a02", "a03"]
    assert report["samples_checked"] == 40
    assert report["violations"] == []  # no ghost's 50 N force was ever judged
    unknown = report["refused"]["unknown_agent"]
    assert unknown["count"] == ghosts
    assert all(name.startswith("ghost") for name in unknown["by_agent"])


@pytest.mark.slow
def test_with_a_roster_a_batch_reports_only_its_identitys_agents(tmp_path: Path) -> None:
    """``fleet monitor --roster enrolled.json``: a process enrolled for a00 and a01 sends one
    batch per tick naming a00, a01 and a02 (another process's agent, with a force far beyond the
    limit); the report checks a00 and a01 and refuses every a02 sample as misaddressed."""
    from service.zenoh_security import FleetPki, Identity

    plan = _plan()
    plan_file = tmp_path / "plan.json"
    plan_file.write_text(plan.to_json())
    pki = FleetPki(tmp_path / "data")
    pki.enroll(Identity("agents-a00-a01", "agent", ("a00", "a01")))
    pki.enroll(Identity("agent-a02", "agent", ("a02",)))
    roster_file = tmp_path / "data" / "zenoh" / "enrolled.json"
    assert roster_file.exists()
    report_file = tmp_path / "report.json"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    sender = zlink.open_client([endpoint])
    proc = None
    try:
        cmd = [sys.executable, "-m", "service.cli", "monitor", "--plan", str(plan_file),
               "--mission", MISSION, "--start-time-unix-s", str(time.time()),
               "--settle-s", "60", "--silent-after-s", "60", "--lost-after-s", "60",
               "--router", endpoint, "--fleet", FLEET, "--insecure-zenoh",
               "--roster", str(roster_file), "--report", str(report_file), "--json"]  # fmt: skip
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=Path(__file__).resolve().parents[3],
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )
        pub = sender.declare_publisher(wire.batch_key(FLEET, "agents-a00-a01"))
        subscribed = wait_for(lambda: pub.matching_status.matching or proc.poll() is not None, 20.0)
        assert subscribed and proc.poll() is None, proc.communicate(timeout=10.0)
        roster = mission_roster(plan)
        for _ in range(10):
            samples = [
                wire.parse_agent_message(_sample(a, roster[a][:2], 50.0 if a == "a02" else 0.1))
                for a in ("a00", "a01", "a02")
            ]
            pub.put(wire.build_telemetry_batch(samples, "agents-a00-a01"))  # type: ignore[arg-type]
            time.sleep(0.05)
        time.sleep(0.5)  # delivered and drained
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=20.0)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10.0)
        sender.close()
        router.close()
    assert proc.returncode == 0, err
    report = json.loads(report_file.read_text())
    assert report["agent_ids"] == ["a00", "a01"]
    assert report["samples_checked"] == 20
    assert report["violations"] == []  # a02's 50 N, claimed by the wrong identity, never judged
    mis = report["refused"]["misaddressed"]
    assert mis["count"] == 10 and mis["by_agent"] == {"agents-a00-a01": 10}
    assert {m["body_agent"] for m in mis["first"]} == {"a02"}


def test_a_bad_roster_file_is_refused_naming_the_flag(tmp_path: Path) -> None:
    bad = tmp_path / "enrolled.json"
    bad.write_text('{"not": "a roster"}')
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            "monitor",
            "--plan",
            "unused.json",
            "--roster",
            str(bad),
            "--insecure-zenoh",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[3],
    )
    assert proc.returncode == 2
    assert "--roster" in proc.stderr and "enrolled.json" in proc.stderr
