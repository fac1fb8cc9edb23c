"""Issue 13's agent rules end to end: real `fleet agent` processes, a real Zenoh router.

The router is hosted by this test process, with the server's time queryable
(:func:`service.time_service.declare_time_queryable`) and the telemetry checker
(:class:`service.monitor.Monitor`) on its session; the case study's map is signed here with a
test key and put on the fleet's map key, as the server does.

- (e) An agent whose clock is 0.25 s off is refused (``unsynced``, it never moves); the same
  agent allowed a larger bound flies on the server's clock; a publisher that lies about its
  time is caught by the checker's ``clock`` check.
- (g) An agent started after the mission's start, at its reference, reports ``missed_start``,
  holds, and never comes within the separation limit of another agent.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire
from firmware_sim.evaluator import evaluate
from service.checker import CheckLimits, TelemetryChecker
from service.monitor import Monitor
from service.pipeline import load_plan_document, safe_plan_document
from service.time_service import declare_time_queryable
from tests.helpers import free_port, wait_for

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
FLEET = "rules"


class Fleet:
    """A router session with the time service, a telemetry tap and a checker."""

    def __init__(self, tmp_path: Path) -> None:
        self.doc = safe_plan_document(SCENARIO)
        self.lp = load_plan_document(self.doc)
        self.plan_path = tmp_path / "plan.json"
        self.plan_path.write_text(self.doc.to_json())
        self.key_path = tmp_path / "fleet_ed25519.pub"
        self.key_path.write_text(wire.encode_public_key(KEY) + "\n")
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/delay", "0")
        self.session = zenoh.open(conf)
        self.samples: dict[str, list[wire.TelemetrySample]] = {}
        self._lock = threading.Lock()

        def on_telemetry(sample: zenoh.Sample) -> None:
            msg = wire.parse_agent_message(sample.payload.to_bytes())
            if isinstance(msg, wire.TelemetrySample):
                with self._lock:
                    self.samples.setdefault(msg.agent_id, []).append(msg)

        def on_batch(sample: zenoh.Sample) -> None:  # fleet agent: one batch per process
            cols = wire.parse_telemetry_batch(sample.payload.to_bytes())
            with self._lock:
                for s in cols.samples():
                    self.samples.setdefault(s.agent_id, []).append(s)

        self._entities = [
            declare_time_queryable(self.session, FLEET),
            self.session.declare_subscriber(wire.all_telemetry_key(FLEET), on_telemetry),
            self.session.declare_subscriber(wire.all_batches_key(FLEET), on_batch),
        ]
        self.procs: list[subprocess.Popen] = []
        self.report: dict | None = None
        self._monitor: threading.Thread | None = None
        self._closed: list[str] | None = None

    def agent(self, indices: list[int], *extra: str) -> subprocess.Popen:
        cmd = [
            sys.executable, "-m", "service.cli", "agent",
            "--indices", ",".join(map(str, indices)), "--plan", str(self.plan_path),
            "--router", self.endpoint, "--public-key", str(self.key_path), "--fleet", FLEET,
            "--log-level", "info", "--duration-s", "40", "--insecure-zenoh", *extra,
        ]  # fmt: skip
        p = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        self.procs.append(p)
        return p

    def last(self, agent_id: str) -> wire.TelemetrySample | None:
        with self._lock:
            s = self.samples.get(agent_id)
            return s[-1] if s else None

    def all(self, agent_id: str) -> list[wire.TelemetrySample]:
        with self._lock:
            return list(self.samples.get(agent_id, []))

    def publish(self, start: float) -> None:
        """Sign and put the case study's map (t = 0 at start), and check its flight."""
        data = wire.build_map_envelope(
            self.lp.motion_map,
            fleet=FLEET,
            mission_id="m1",
            plan_version=1,
            start_time_unix_s=start,
            valid_until_unix_s=start + 600.0,
            private_key=KEY,
        )
        self._entities.append(
            self.session.declare_queryable(
                wire.all_maps_key(FLEET),
                lambda q: q.reply(wire.map_key(FLEET, "m1"), data),
            )
        )
        checker = TelemetryChecker(
            CheckLimits.from_plan(self.doc), mission_id="m1", start_time_unix_s=start
        )
        monitor = Monitor(self.session, FLEET, checker, watch_router=False)
        until = start + self.lp.motion_map.duration_s + 1.0

        def run() -> None:
            self.report = monitor.run(until)

        self._monitor = threading.Thread(target=run, daemon=True)
        self._monitor.start()
        self.session.put(wire.map_key(FLEET, "m1"), data)

    def wait_report(self, timeout_s: float = 30.0) -> dict:
        assert self._monitor is not None
        self._monitor.join(timeout_s)
        assert self.report is not None, "the checker did not finish"
        return self.report

    def close(self) -> list[str]:
        """Stop the agents (their stderr, in start order) and the router; idempotent."""
        if self._closed is not None:
            return self._closed
        errs = []
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                errs.append(p.communicate(timeout=10)[1] or "")
            except subprocess.TimeoutExpired:
                p.kill()
                errs.append(p.communicate(timeout=5)[1] or "")
        for e in self._entities:
            e.undeclare()
        self.session.close()
        self._closed = errs
        return errs


@pytest.fixture()
def fleet(tmp_path):
    f = Fleet(tmp_path)
    try:
        yield f
    finally:
        f.close()


def ids(indices: list[int]) -> list[str]:
    return [f"a{i:02d}" for i in indices]


def test_e_an_agent_with_a_skewed_clock_is_refused_and_a_lying_clock_is_caught(fleet) -> None:
    honest, skewed, corrected = [0, 1, 2], 5, 9
    fleet.agent(honest)
    fleet.agent([skewed], "--clock-offset-s", "0.25")
    fleet.agent([corrected], "--clock-offset-s", "0.25", "--max-clock-offset-ms", "1000")
    everyone = ids([*honest, skewed, corrected])
    assert wait_for(
        lambda: all(
            (s := fleet.last(a)) is not None and s.clock_offset_s is not None for a in everyone
        ),
        30.0,
    ), "every agent measured its clock"
    start = time.time() + 1.0
    fleet.publish(start)
    # a liar: telemetry stamped 0.25 s in the past, as from a clock behind that does not know it
    liar = fleet.session.declare_publisher(wire.telemetry_key(FLEET, "liar"))
    x_liar = fleet.lp.reference_positions[15].tolist()
    while time.time() < start + 1.0:
        t = time.time()
        liar.put(
            wire.build_telemetry(
                wire.TelemetrySample(
                    agent_id="liar", t_unix_s=t - 0.25, mission_id="m1", plan_version=1,
                    state=wire.STATE_WAITING, position=tuple(x_liar), velocity=(0.0, 0.0),
                    command=(0.0, 0.0), command_N=0.0, command_kind=wire.COMMAND_FORCE,
                    setpoint_position=tuple(x_liar), setpoint_velocity=(0.0, 0.0),
                    setpoint_acceleration=(0.0, 0.0), tracking_error_m=0.0,
                )
            )
        )  # fmt: skip
        time.sleep(0.02)
    liar.undeclare()
    report = fleet.wait_report()
    errs = fleet.close()
    # refused: unsynced throughout, never moved, and said why
    a_skewed = ids([skewed])[0]
    X = fleet.lp.reference_positions
    mine = fleet.all(a_skewed)
    assert mine and {s.state for s in mine} == {wire.STATE_UNSYNCED}
    assert all(math.dist(s.position, X[skewed]) < 1e-9 for s in mine)
    synced = [s for s in mine if s.clock_offset_s is not None]
    assert all(s.clock_offset_s == pytest.approx(-0.25, abs=0.02) for s in synced)
    # the offset as measured (round trip / 2: within a few ms of the 250 ms injected)
    assert re.search(r"clock offset -2[34]\d|clock offset -25\d|clock offset -26\d", errs[1])
    assert "beyond the bound 20 ms" in errs[1]
    # the same skew, allowed: it flies on the server's clock, on its setpoint
    a_corr = ids([corrected])[0]
    flying = [s for s in fleet.all(a_corr) if s.state == wire.STATE_FLYING]
    assert len(flying) > 20 * 5  # telemetry at 20 Hz (fleet agent --telemetry-rate)
    for s in flying:
        sp = evaluate(fleet.lp.motion_map, s.t_unix_s - start, tuple(X[corrected]))[0]
        assert math.dist(s.setpoint_position, sp) < 1e-9  # stamped on the server's clock
        assert s.tracking_error_m < 0.005
    # the checker: the liar's clock is caught
    clock = [v for v in report["violations"] if v["check"] == "clock"]
    assert [v["agents"] for v in clock] == [["liar"]]
    assert clock[0]["value"] == pytest.approx(0.25, abs=0.05)
    # (the liar also went silent when it stopped; nobody else broke any rule)
    assert [v for v in report["violations"] if v["agents"] != ["liar"]] == []
    for a in ids(honest):
        assert {s.state for s in fleet.all(a)} >= {wire.STATE_WAITING, wire.STATE_FLYING}


def test_g_a_late_agent_misses_the_start_and_keeps_clear(fleet) -> None:
    early, late = [0, 3, 12, 15], 6
    fleet.agent(early)
    assert wait_for(
        lambda: all(
            (s := fleet.last(a)) is not None and s.clock_offset_s is not None for a in ids(early)
        ),
        30.0,
    )
    start = time.time() + 1.0
    fleet.publish(start)
    assert wait_for(lambda: time.time() > start + 2.0, 10.0)
    fleet.agent([late])  # started 2 s into the flight, its vehicle at its reference
    a_late = ids([late])[0]
    assert wait_for(lambda: fleet.last(a_late) is not None, 20.0)
    report = fleet.wait_report()
    errs = fleet.close()
    mine = fleet.all(a_late)
    X = fleet.lp.reference_positions
    synced = [s for s in mine if s.clock_offset_s is not None and s.mission_id == "m1"]
    assert synced and {s.state for s in synced} == {wire.STATE_MISSED_START}
    assert all(math.dist(s.position, X[late]) < 1e-9 for s in mine)  # held where it was
    assert "missed the start of mission m1" in errs[1]
    # the mission went on without it: the others reached the goal, no rule broken
    assert report["violations"] == []
    assert sorted(report["agents_in_goal"]) == ids(early)
    # and it never came near any of them
    min_sep = SCENARIO["limits"]["min_separation_m"]
    others = [s for a in ids(early) for s in fleet.all(a)]
    closest = min(
        math.dist(s.position, o.position)
        for s in mine
        for o in others
        if abs(o.t_unix_s - s.t_unix_s) < 0.02
    )
    assert closest > min_sep
