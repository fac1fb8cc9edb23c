#!/usr/bin/env python3
"""Benchmark the reaction policy's latency on loopback; prints figures (docs/benchmarks.md,
"Reaction to a violation").

    .venv/bin/python scripts/bench_reaction.py [--runs 5] [--per-process 4] [--at-s 2.0]

Each run starts a real ``fleet serve`` (hosted router, checker, default policy: a violation
pauses) and 16 real ``fleet agent`` processes, starts the paper's case study, and plants one
violation ``--at-s`` seconds into the flight: a forged telemetry sample of a03 commanding
100 N (over the force limit), put on a03's telemetry key.  From the server's report and the
agents' telemetry it prints, per run and as medians:

- planted -> detected: the forged sample's stamp to the checker's reaction call, ms;
- detected -> published: the reaction call to the signed stop's put, ms;
- published -> first agent stopping: the put to the first telemetry sample of any agent in
  state ``stopping``, ms (the agents switch at t_h = put + ``reaction_lead_s``, so this is
  that lead plus up to one control period);
- detected -> first agent stopping, the issue's figure (goal: at most 200 ms on loopback).

Times are Unix seconds from one machine's clock (the agents' stamps are in the fleet's time,
their estimated offset to the server's clock being microseconds on loopback).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_sim import wire, zlink  # noqa: E402
from firmware_sim.zenoh_tls import ZenohCredentials  # noqa: E402
from service.commands.demo_harness import DemoRun  # noqa: E402
from service.commands.fleet_listeners import AliveWatch, FleetListener  # noqa: E402


class FirstStopping(FleetListener):
    """The newest telemetry sample of each agent, and the first one in state stopping."""

    def __init__(self, endpoint: str, fleet: str, credentials: Any = None) -> None:
        super().__init__(endpoint, fleet, credentials=credentials)
        self.latest: dict[str, wire.TelemetrySample] = {}
        self.first_stopping: wire.TelemetrySample | None = None
        self._subscribe_telemetry(self._keep)

    def _keep(self, msg: wire.TelemetrySample, payload: bytes) -> None:
        self.latest[msg.agent_id] = msg
        if msg.state == wire.STATE_STOPPING and self.first_stopping is None:
            self.first_stopping = msg


def one_run(tmp: Path, k: int, per_process: int, at_s: float) -> dict[str, float]:
    """One flight with one planted violation; the latencies, ms, and the lead used, ms."""
    scenario = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    run = DemoRun(scenario, tmp / f"run{k}", fleet=f"br{k}", per_process=per_process)
    watch = listener = None
    try:
        run.start_server()
        run.submit()
        watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
        run.spawn_agents()
        if not watch.wait_alive(16, 90.0):
            raise RuntimeError(f"only {watch.count()} agents came up")
        listener = FirstStopping(run.endpoint, run.fleet, run.checker_credentials)
        # the forged sample goes out as a03 itself: on the closed bus only a03's identity may
        # put on its key (a faulty vehicle reporting 100 N)
        insider = zlink.open_client(
            [run.endpoint],
            credentials=ZenohCredentials.from_dir(run.credentials_dir("agent-a03")),
            retry_for_s=5.0,
        )
        run.start()
        assert run.start_time_unix_s is not None
        time.sleep(max(0.0, run.start_time_unix_s + at_s - time.time()))
        with listener._lock:
            real = listener.latest["a03"]
        forged = replace(real, t_unix_s=time.time(), command_N=100.0)
        insider.put(wire.telemetry_key(run.fleet, "a03"), wire.build_telemetry(forged))
        report = run.wait_report(30.0)
        insider.close()
        (reaction,) = report["reactions"]
        first = listener.first_stopping
        if first is None or reaction["stop"] is None:
            raise RuntimeError(f"run {k}: no stop was flown ({reaction})")
        stop = reaction["stop"]
        return {
            "planted_to_detected_ms": 1e3 * (reaction["detected_unix_s"] - forged.t_unix_s),
            "detected_to_published_ms": 1e3
            * (reaction["published_unix_s"] - reaction["detected_unix_s"]),
            "published_to_first_stopping_ms": 1e3 * (first.t_unix_s - reaction["published_unix_s"]),
            "detected_to_first_stopping_ms": 1e3 * (first.t_unix_s - reaction["detected_unix_s"]),
            "lead_ms": 1e3 * (stop["t_h_unix_s"] - stop["issued_unix_s"]),
        }
    finally:
        for listener_or_watch in (listener, watch):
            if listener_or_watch is not None:
                listener_or_watch.close()
        run.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="flights, count")
    ap.add_argument("--per-process", type=int, default=4, help="agents per agent process")
    ap.add_argument("--at-s", type=float, default=2.0, help="violation time in the flight, s")
    args = ap.parse_args()
    print(f"# {platform.platform()}, Python {platform.python_version()}")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-reaction-") as tmp:
        for k in range(args.runs):
            row = one_run(Path(tmp), k, args.per_process, args.at_s)
            rows.append(row)
            print(f"run {k}: " + ", ".join(f"{key} {v:.1f}" for key, v in row.items()), flush=True)
    print(
        "median: "
        + ", ".join(f"{key} {statistics.median(r[key] for r in rows):.1f}" for key in rows[0])
    )
    print("max:    " + ", ".join(f"{key} {max(r[key] for r in rows):.1f}" for key in rows[0]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
