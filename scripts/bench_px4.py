"""Benchmark: fleets of real PX4 autopilots (PX4 SITL) from the ground to landing.

    .venv/bin/python scripts/bench_px4.py [--runs 1]
        [--fleet 4:examples/paper_case_study_3d_px4.json]
        [--fleet 8:examples/px4_eight_ground_to_landing.json]

Each ``--fleet N:SCENARIO`` is flown ``--runs`` times by ``fleet demo --px4 --count N
--scenario SCENARIO --json`` (N PX4 SITL instances, one ``fleet bridge`` each, ``fleet serve``
and its checker; the checker's reaction ``report``, so every violation is counted).  Per run it
prints the server's figures: violations by rule, the worst tracking error against the plan's
budget, the minimum separation, vehicles in the goal box and landed, the demo's exit status,
its wall time and the CPU of every process it started (PX4 included).  Default: the two fleets
above (the case study for PX4 with 4 vehicles, the eight-vehicle grid).  Needs PX4 SITL
(``FLEET_PX4_SITL``, default ``../shared/px4-sitl/bin/px4``); about 2 minutes per run.  Figures
are printed; nothing is written (docs/benchmarks.md, "PX4 SITL flights", keeps the latest).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FLEETS = (
    "4:examples/paper_case_study_3d_px4.json",
    "8:examples/px4_eight_ground_to_landing.json",
)


def fly(count: int, scenario: str, timeout_s: float) -> dict:
    """One ``fleet demo --px4`` run; its report's figures, exit status, wall and CPU time."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--px4", "--count", str(count),
         "--scenario", scenario, "--json", "-q"],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
    )  # fmt: skip
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    try:
        report = json.loads(done.stdout)
    except ValueError:
        return {"status": done.returncode, "wall_s": wall, "cpu_s": cpu,
                "error": done.stderr.strip()[-600:]}  # fmt: skip
    return {
        "status": done.returncode,
        "wall_s": wall,
        "cpu_s": cpu,
        "violations": Counter(v["check"] for v in report["violations"]),
        "worst_m": report["max_tracking_error_m"],
        "budget_m": report["limits"]["tracking_budget_m"],
        "min_sep_m": report["min_separation_m"],
        "in_goal": len(report["agents_in_goal"]),
        "landed": sum(1 for p in (report.get("landed") or {}).values() if p is not None),
        "seen": report["agents_seen"],
        "lost": report["lost_agents"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fleet", action="append", metavar="N:SCENARIO",
                    help="vehicles and scenario to fly (repeat; default: 4 on the case study "
                         "for PX4, 8 on the eight-vehicle grid)")  # fmt: skip
    ap.add_argument("--runs", type=int, default=1, help="runs per fleet (default 1)")
    ap.add_argument("--timeout-s", type=float, default=600.0, help="bound on one run, s")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    failed = 0
    for spec in args.fleet or DEFAULT_FLEETS:
        count_text, _, scenario = spec.partition(":")
        count = int(count_text)
        for k in range(args.runs):
            r = fly(count, scenario, args.timeout_s)
            name = f"{Path(scenario).stem} x {count}, run {k + 1}"
            if "error" in r:
                print(f"{name}: exit {r['status']} after {r['wall_s']:.0f} s: {r['error']}")
                failed += 1
                continue
            kinds = ", ".join(f"{n} {c}" for c, n in sorted(r["violations"].items())) or "none"
            print(
                f"{name}: exit {r['status']}; violations {sum(r['violations'].values())} "
                f"({kinds}); worst tracking {r['worst_m']:.3f} m of {r['budget_m']} m; min "
                f"separation {r['min_sep_m']:.2f} m; in goal {r['in_goal']}/{r['seen']}, landed "
                f"{r['landed']}/{r['seen']}, lost {len(r['lost'])}; wall {r['wall_s']:.0f} s, "
                f"CPU {r['cpu_s']:.0f} s ({r['cpu_s'] / r['wall_s']:.2f} cores)"
            )
            failed += r["status"] != 0
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
