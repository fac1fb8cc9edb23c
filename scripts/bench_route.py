#!/usr/bin/env python3
"""Benchmark the route planner; prints figures.

    .venv/bin/python scripts/bench_route.py [--repeat 3]

Planning time (route search + minimum-time timing + certificate) for the paper's case study
without its route, and for random fields of 10, 50 and 200 obstacles (seeded); then the case
study with 16 and 10^4 agents (the search does not depend on N).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.errors import ScenarioError  # noqa: E402
from service.pipeline import plan_scenario  # noqa: E402
from tests.service.route_scenarios import random_field  # noqa: E402


def timed(raw: dict, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        try:
            out = plan_scenario(raw)
        except ScenarioError as e:
            out = e
        best = min(best, time.perf_counter() - t0)
    return best, out


def describe(out: object) -> str:
    if isinstance(out, ScenarioError):
        return f"no route: {out.reasons[0].message[:60]}"
    rs = out.route_search
    return (f"{out.motion_map.duration_s:.3f} s plan, {len(out.motion_map.phases)} phases, "
            f"certified {out.certificate.ok}, {rs.candidates_tried} shapes tried")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="repeats per figure (best is kept)")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, python {platform.python_version()}")
    paper = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    del paper["route"]
    dt, out = timed(paper, args.repeat)
    print(f"case study, no route:     {dt:6.2f} s planning  -> {describe(out)}")
    for count in (10, 50, 200):
        dt, out = timed(random_field(3, count, corridor=False), args.repeat)
        print(f"random field, {count:3d} boxes: {dt:6.2f} s planning  -> {describe(out)}")
    for n in (16, 10_000):
        raw = json.loads(json.dumps(paper))
        raw["agents"] = {"generate": {"count": n, "layout": "grid", "min_spacing_m": 0.01},
                         "radius_m": 0.0005, "mass_kg": 0.2}
        raw["limits"]["min_separation_m"] = 0.02 * (2 / (n**0.5 - 1)) / (2 / 3)
        dt, out = timed(raw, args.repeat)
        print(f"case study, N = {n:6d}:    {dt:6.2f} s planning  -> {describe(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
