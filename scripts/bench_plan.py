#!/usr/bin/env python3
"""Benchmark the planner, the certificate and the onboard evaluator; prints figures.

    .venv/bin/python scripts/bench_plan.py [--max-exp 6] [--repeat 3]

- plan + certify time for N = 10^2 .. 10^max-exp agents (the paper's case study route, agents
  from ``generate``), split into scenario loading (generation, validation), reference figures
  (k-d tree, hull) and timing + certificate;
- scalar onboard evaluation, microseconds per call (one agent, one time, CPython);
- vectorised evaluation, agent-states (position, velocity, acceleration) per second.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_sim.evaluator import evaluate, evaluate_swarm  # noqa: E402
from service.pipeline import plan_scenario  # noqa: E402


def scenario(n: int) -> dict:
    raw = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    # spacing so that the 0.45 contraction keeps 0.02 m: 0.0444 m at least; grid in a 2 m box
    spacing = min(2.0 / (np.sqrt(n) - 1) * 0.999, 0.5) if n > 1 else 1.0
    raw["agents"] = {
        "generate": {"count": n, "layout": "random", "min_spacing_m": spacing * 0.5, "seed": 1},
        "radius_m": 0.0001 if n > 10**4 else 0.01,
        "mass_kg": 0.2,
    }
    raw["limits"]["min_separation_m"] = spacing * 0.5 * 0.45 * 0.99
    return raw


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-exp", type=int, default=6, help="largest N is 10^max-exp")
    ap.add_argument("--repeat", type=int, default=3, help="repeats per figure (best is kept)")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
        f"python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"{'N':>9} {'plan+certify s':>15} {'ok':>4} {'hull':>5} {'cert evals':>10}")
    for e in range(2, args.max_exp + 1):
        n = 10**e
        raw = scenario(n)
        result = {}

        def run(raw=raw, result=result) -> None:
            result["p"] = plan_scenario(raw)

        dt = best_of(run, args.repeat if n < 10**6 else max(1, args.repeat - 1))
        p = result["p"]
        print(
            f"{n:>9} {dt:>15.3f} {p.certificate.ok!s:>4} {len(p.stats.hull):>5} "
            f"{p.certificate.evaluations:>10}"
        )
    p = plan_scenario(json.loads((ROOT / "examples" / "paper_case_study.json").read_text()))
    m = p.motion_map
    X = (0.3, -0.7)
    calls = 200_000
    ts = np.linspace(0, m.duration_s, 1000).tolist()

    def scalar() -> None:
        for k in range(calls):
            evaluate(m, ts[k % 1000], X)

    dt = best_of(scalar, args.repeat)
    print(f"scalar onboard evaluation: {dt / calls * 1e6:.2f} us per call")
    # the same on the case study flown through its corners (map version 5: curved phases,
    # hermite5 timing), and the map's size on the wire
    pb = plan_scenario(
        json.loads((ROOT / "examples" / "paper_case_study_blended.json").read_text())
    )
    mb = pb.motion_map
    tb = np.linspace(0, mb.duration_s, 1000).tolist()

    def scalar_blended() -> None:
        for k in range(calls):
            evaluate(mb, tb[k % 1000], X)

    dt = best_of(scalar_blended, args.repeat)
    size = len(json.dumps(mb.to_dict(), separators=(",", ":")))
    print(
        f"scalar onboard evaluation, blended map ({len(mb.phases)} phases, {size} bytes of "
        f"JSON, {mb.duration_s:.3f} s): {dt / calls * 1e6:.2f} us per call"
    )
    XN = np.random.default_rng(0).uniform(-1, 1, (1_000_000, 2))
    reps = 10

    def vector() -> None:
        for k in range(reps):
            evaluate_swarm(m, 0.37 * k + 0.1, XN)

    dt = best_of(vector, args.repeat)
    print(
        f"vectorised evaluation: {reps * len(XN) / dt:.3g} agent-states per second "
        f"(N = {len(XN)}, position + velocity + acceleration)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
