#!/usr/bin/env python3
"""Benchmark the route planner; prints figures.

    .venv/bin/python scripts/bench_route.py [--repeat 3] [--seeds 10] [--counts 10,50]

Planning time (route search + minimum-time timing + certificate, wall clock and this process's
CPU time) for the paper's case study without its route, the two scenarios whose shape or height
must change along the route, random 2-D and 3-D fields (seeds 0 .. seeds-1 for every obstacle
count; median and maximum), and the case study with 16 and 10^4 agents (the search does not
depend on N).  On a shared machine the CPU time is the fairer figure: wall time includes the
time other processes held the cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.errors import ScenarioError  # noqa: E402
from service.pipeline import plan_scenario  # noqa: E402
from tests.service import route_scenarios as rs  # noqa: E402


def timed(raw: dict, repeat: int) -> tuple[float, float, object]:
    """Best wall and CPU time over repeats, s, and the last result."""
    best, best_cpu, out = float("inf"), float("inf"), None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            out = plan_scenario(raw)
        except ScenarioError as e:
            out = e
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best, best_cpu, out


def describe(out: object) -> str:
    if isinstance(out, ScenarioError):
        return f"no route: {out.reasons[0].message[:60]}"
    search = out.route_search
    return (
        f"{out.motion_map.duration_s:.3f} s plan, {len(out.motion_map.phases)} phases, "
        f"certified {out.certificate.ok}, {search.candidates_tried} shapes tried, "
        f"{len(search.shapes)} along the route"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="repeats per single figure (best kept)")
    ap.add_argument("--seeds", type=int, default=10, help="random fields per obstacle count")
    ap.add_argument("--counts", default="10,50", help="obstacle counts of the random fields")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, python {platform.python_version()}, "
        f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}"
    )
    paper = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    del paper["route"]
    singles = [
        ("case study, no route", paper),
        ("turn, slot, turn back", rs.turn_slot_turn_back()),
        ("3-D two windows", rs.two_windows_3d()),
    ]
    for label, raw in singles:
        dt, cpu, out = timed(raw, args.repeat)
        print(f"{label:24s} {dt:6.2f} s wall {cpu:6.2f} s cpu -> {describe(out)}")
    ok = True
    for dim, make in ((2, rs.random_field), (3, rs.random_field_3d)):
        for count in (int(c) for c in args.counts.split(",")):
            walls, cpus, refused, unsafe = [], [], 0, 0
            for seed in range(args.seeds):
                dt, cpu, out = timed(make(seed, count, corridor=False), 1)
                walls.append(dt)
                cpus.append(cpu)
                refused += isinstance(out, ScenarioError)
                unsafe += not isinstance(out, ScenarioError) and not out.certificate.ok
            ok &= unsafe == 0
            print(
                f"random {dim}-D, {count:3d} boxes, {args.seeds} seeds: wall median "
                f"{statistics.median(walls):5.2f} s max {max(walls):5.2f} s; cpu median "
                f"{statistics.median(cpus):5.2f} s max {max(cpus):5.2f} s; "
                f"{refused} refused, {unsafe} not certified"
            )
    for n in (16, 10_000):
        raw = json.loads(json.dumps(paper))
        raw["agents"] = {
            "generate": {"count": n, "layout": "grid", "min_spacing_m": 0.01},
            "radius_m": 0.0005,
            "mass_kg": 0.2,
        }
        raw["limits"]["min_separation_m"] = 0.02 * (2 / (n**0.5 - 1)) / (2 / 3)
        dt, cpu, out = timed(raw, args.repeat)
        print(f"case study, N = {n:6d}:    {dt:6.2f} s wall {cpu:6.2f} s cpu -> {describe(out)}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
