"""Hostile telemetry against the checker's Zenoh loop (issue 15, item 2), on a real router on
loopback with real client processes:

- a flood of 49,600 messages with invented agent ids in 5 s (the measured attack grew the
  report to 16.9 MB, 39,072 agents and 51,561 violations, and buried a real agent's death)
  leaves a report within its bound, and a real agent SIGKILLed during the flood is reported
  lost;
- a rogue session holding a07's liveliness token and sending one sample dated 10^6 s ahead on
  a07's key does not hide a07's death: its samples stopping make it lost.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from firmware_sim import wire, zlink
from service.checker import CheckLimits, TelemetryChecker
from service.monitor import Monitor
from tests.helpers import free_port, wait_for

ROOT = Path(__file__).resolve().parents[2]
FLEET = "t"
ROSTER = {f"a{k:02d}": (float(k), 0.0) for k in range(16)}
"""The mission's agents and reference positions, m."""

REPORT_BOUND_BYTES = 1_000_000
"""docs/zenoh.md's bound on a report of a mission of up to 16 agents, bytes of JSON."""

_AGENT = r"""
import sys, time
from firmware_sim import wire, zlink
endpoint, fleet, aid, x = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
session = zlink.open_client([endpoint])
token = session.liveliness().declare_token(wire.alive_key(fleet, aid))
pub = session.declare_publisher(wire.telemetry_key(fleet, aid))
print("up", flush=True)
while True:  # 50 Hz until killed
    t = time.time()
    pub.put(wire.build_telemetry(wire.TelemetrySample(
        agent_id=aid, t_unix_s=t, mission_id="m1", plan_version=1, state=wire.STATE_FLYING,
        position=(x, 0.0), velocity=(0.0, 0.0), command=(0.5, 0.0), command_N=0.5,
        command_kind="force", setpoint_position=(x, 0.0), setpoint_velocity=(0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0), tracking_error_m=0.0)))
    time.sleep(0.02)
"""
"""A real agent process: its token and 50 Hz samples at its reference, until SIGKILLed."""

_FLOOD = r"""
import random, sys, time
from firmware_sim import wire, zlink
endpoint, fleet, total, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
session = zlink.open_client([endpoint])
rng = random.Random(15)
pubs = {}
tokens = []
def name():
    return "r%016x" % rng.getrandbits(64)
def sample(aid, t):
    return wire.build_telemetry(wire.TelemetrySample(
        agent_id=aid, t_unix_s=t, mission_id="m1", plan_version=1, state=wire.STATE_FLYING,
        position=(0.0, 0.0), velocity=(0.0, 0.0), command=(9.0, 0.0), command_N=9.0,
        command_kind="force", setpoint_position=(5.0, 0.0), setpoint_velocity=(0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0), tracking_error_m=5.0))
messages = []  # built before the clock starts, stamped a little ahead of their sending
t_first = time.time() + 1.0
for k in range(total):
    aid, t = name(), t_first + seconds * k / total
    kind = k % 8
    if kind == 6:  # a map-rejected notice of an invented agent
        body = wire.build_map_rejected(wire.MapRejected(aid, t, "m1", 1, "bad_signature", ""))
    elif kind == 7:  # misaddressed: on a real agent's key, naming an invented one
        body = sample(aid, t)
        aid = "a06"
    else:  # a sample of an invented agent, a collision and a force far beyond the limit
        body = sample(aid, t)
    messages.append((aid, wire.telemetry_key(fleet, aid), body))
print("up", flush=True)
t0 = time.time()
for k, (aid, key, body) in enumerate(messages):
    session.put(key, body)
    if k % 100 == 0:
        tokens.append(session.liveliness().declare_token(wire.alive_key(fleet, aid)))
    ahead = t0 + seconds * (k + 1) / total - time.time()
    if ahead > 0:
        time.sleep(ahead)
print("sent", total, round(time.time() - t0, 3), flush=True)
session.close()
"""
"""The flood: total messages with invented agent ids over seconds, paced evenly."""


def _spawn(code: str, *args: object) -> subprocess.Popen[str]:
    """A Python process running code with args, from the repository's top; waits (20 s at
    most) for its first line, ``up``."""
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *map(str, args)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
    )
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    assert line == "up", f"process did not start: {line!r}"
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


class Watched:
    """A router on a free loopback port and a Monitor on a client session of it, checking a
    mission of :data:`ROSTER` for at most run_s (s); reactions are recorded with their time."""

    def __init__(self, run_s: float) -> None:
        from service.distribution import open_router

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_router([self.endpoint])
        self.session = zlink.open_client([self.endpoint])
        self.reactions: list[tuple[str, wire.Violation, float]] = []
        self.checker = TelemetryChecker(
            CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0),
            mission_id="m1",
            start_time_unix_s=time.time(),
            references=ROSTER,
            on_reaction=lambda event, v: self.reactions.append((event, v, time.time())),
        )
        self.monitor = Monitor(self.session, FLEET, self.checker)
        self.report: dict = {}
        self.stop = threading.Event()
        until = time.time() + run_s
        self.thread = threading.Thread(
            target=lambda: self.report.update(self.monitor.run(until, stop=self.stop))
        )

    def finish(self) -> dict:
        """Stop the monitor; its report (waits 10 s at most)."""
        self.stop.set()
        self.thread.join(timeout=10.0)
        assert not self.thread.is_alive()
        return self.report

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10.0)
        self.session.close()
        self.router.close()


@contextmanager
def watched(run_s: float = 60.0) -> Iterator[Watched]:
    w = Watched(run_s)
    try:
        w.thread.start()
        time.sleep(0.3)  # the monitor's subscriptions are declared
        yield w
    finally:
        w.close()


def _lost(w: Watched, aid: str) -> bool:
    return any(event == "agent_lost" and v.agents == (aid,) for event, v, _ in w.reactions)


@pytest.mark.slow
def test_a_flood_of_invented_agents_leaves_a_bounded_report_and_a_killed_agent_lost() -> None:
    total, seconds = 49_600, 5.0
    with watched() as w:
        a06 = _spawn(_AGENT, w.endpoint, FLEET, "a06", 6.0)
        a07 = _spawn(_AGENT, w.endpoint, FLEET, "a07", 7.0)
        flood = None
        try:
            assert wait_for(lambda: {"a06", "a07"} <= set(w.checker.agents), 10.0)
            flood = _spawn(_FLOOD, w.endpoint, FLEET, total, seconds)
            time.sleep(seconds / 2)
            a07.send_signal(signal.SIGKILL)  # mid-flood: its token and samples stop
            killed_at = time.time()
            a07.wait(timeout=10)
            out, _ = flood.communicate(timeout=60)
            assert out.split()[0] == "sent", out
            assert wait_for(lambda: _lost(w, "a07"), 10.0), w.reactions
            time.sleep(0.5)
            report = w.finish()
        finally:
            for p in (a06, a07, flood):
                if p is not None:
                    _stop(p)
    size = len(json.dumps(report))
    refused = report["refused"]
    arrived = sum(r["count"] for r in refused.values()) + report["samples_checked"]
    lost_at = next(t for event, v, t in w.reactions if event == "agent_lost")
    print(
        f"flood: {total} sent in {out.split()[2]} s, {arrived} messages judged, report "
        f"{size} bytes, a07 lost {lost_at - killed_at:.3f} s after its SIGKILL; refused "
        + ", ".join(f"{k} {r['count']}" for k, r in refused.items())
    )
    assert size <= REPORT_BOUND_BYTES
    assert report["lost_agents"] == ["a07"]  # not buried, and a06 (alive all along) not lost
    assert report["agent_ids"] == ["a06", "a07"]
    # a07's loss, and nothing of a06 but, at most, a clock verdict: the flood queues a06's
    # samples behind 49,600 others, and a lag that holds above 0.1 s for ten samples is what a
    # clock behind looks like to the checker (it cannot tell delivery from the stamp alone)
    assert any(v["agents"] == ["a07"] for v in report["violations"])
    others = [v for v in report["violations"] if v["agents"] != ["a07"]]
    assert all(v["agents"] == ["a06"] and v["check"] == "clock" for v in others), others
    # the flood arrived (Zenoh may drop some under congestion) and was refused, not checked
    assert refused["unknown_agent"]["count"] >= total // 2
    assert refused["misaddressed"]["count"] > 0
    assert report["map_rejections"] == []
    assert all(len(r["by_agent"]) <= 20 for r in refused.values())


@pytest.mark.slow
def test_a_rogue_holding_an_agents_token_with_a_future_sample_does_not_hide_its_death() -> None:
    """The attack: a rogue client declared a07's liveliness token and sent one sample dated
    10^6 s ahead on a07's key; a07 was SIGKILLed and never reported lost."""
    with watched() as w:
        a07 = _spawn(_AGENT, w.endpoint, FLEET, "a07", 7.0)
        rogue = zlink.open_client([w.endpoint])
        try:
            assert wait_for(lambda: "a07" in w.checker.agents, 10.0)
            token = rogue.liveliness().declare_token(wire.alive_key(FLEET, "a07"))
            t = time.time() + 1e6
            forged = wire.TelemetrySample(
                agent_id="a07", t_unix_s=t, mission_id="m1", plan_version=1,
                state=wire.STATE_FLYING, position=(7.0, 0.0), velocity=(0.0, 0.0),
                command=(0.5, 0.0), command_N=0.5, command_kind="force",
                setpoint_position=(7.0, 0.0), setpoint_velocity=(0.0, 0.0),
                setpoint_acceleration=(0.0, 0.0), tracking_error_m=0.0,
            )  # fmt: skip
            rogue.put(wire.telemetry_key(FLEET, "a07"), wire.build_telemetry(forged))
            assert wait_for(lambda: w.checker.refused["stamp"]["count"] == 1, 5.0)
            time.sleep(0.2)
            a07.send_signal(signal.SIGKILL)
            killed_at = time.time()
            a07.wait(timeout=10)
            assert wait_for(lambda: _lost(w, "a07"), 10.0), w.reactions
            lost_at = next(t for event, v, t in w.reactions if event == "agent_lost")
            # silent after 0.5 s, lost after 1 s: the rogue's token stays
            assert wait_for(lambda: w.checker.agents["a07"].lost, 5.0)
            report = w.finish()
            token.undeclare()
        finally:
            _stop(a07)
            rogue.close()
    lost = [v for v in report["violations"] if v["agents"] == ["a07"]]
    print(f"a07 lost {lost_at - killed_at:.3f} s after its SIGKILL by {[v['check'] for v in lost]}")
    assert report["lost_agents"] == ["a07"]
    assert {v["check"] for v in lost} & {"silent", "vanished"}
    assert report["refused"]["stamp"] == {"count": 1, "by_agent": {"a07": 1}}
