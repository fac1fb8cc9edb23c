#!/usr/bin/env python3
"""Benchmark the certified stop; prints figures (docs/benchmarks.md, "Certified stop").

    .venv/bin/python scripts/bench_stop.py [--max-exp 6] [--repeat 3]

- the planner's extra cost for the brake rates and the stop figures (service.stop_certificate),
  for the paper's case study and for N = 10^2 .. 10^max-exp agents on its route;
- the case study's worst stopping time and distance from any instant;
- scalar onboard evaluation under a stop (one agent, one time, CPython), us per call, beside the
  map's own :func:`firmware_sim.evaluator.evaluate`;
- vectorised evaluation under a stop, agent-states per second.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_plan import best_of, scenario  # noqa: E402  (the same N-agent case study)

from firmware_sim.evaluator import evaluate  # noqa: E402
from firmware_sim.stop import plan_stop, stop_setpoint, stop_swarm  # noqa: E402
from service.planner import plan  # noqa: E402
from service.scenario import load_scenario  # noqa: E402
from service.stop_certificate import brake_rates, stop_figures  # noqa: E402


def case_study() -> dict:
    return json.loads((ROOT / "examples" / "paper_case_study.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-exp", type=int, default=6, help="largest N is 10^max-exp")
    ap.add_argument("--repeat", type=int, default=3, help="repeats per figure (best is kept)")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
        f"python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"{'N':>9} {'hull':>5} {'brake rates s':>14} {'stop figures s':>15} {'plan s':>8}")
    rows = [("case study", case_study())] + [
        (str(10**e), scenario(10**e)) for e in range(2, args.max_exp + 1)
    ]
    for label, raw in rows:
        sc = load_scenario(raw)
        p = plan(sc)  # without brakes: the map the brake rates are computed for
        m = p.motion_map
        t_plan = best_of(lambda sc=sc: plan(sc), 1)
        out = {}

        def rates(sc=sc, m=m, p=p, out=out) -> None:
            out["b"] = brake_rates(sc, m, p.stats)

        t_rates = best_of(rates, args.repeat)
        mb = m.with_brakes(out["b"])

        def figures(sc=sc, mb=mb, p=p, out=out) -> None:
            out["f"] = stop_figures(sc, mb, p.stats)

        t_fig = best_of(figures, args.repeat)
        print(f"{label:>10} {len(p.stats.hull):>5} {t_rates:>14.4f} {t_fig:>15.4f} {t_plan:>8.3f}")
        if label == "case study":
            fig = out["f"]
            print(
                f"  case study: worst stopping time {fig.worst_stop_time_s:.4f} s (phase "
                f"{fig.worst_stop_time_phase}), worst stopping distance "
                f"{fig.worst_stop_distance_m:.4f} m (phase {fig.worst_stop_distance_phase}); "
                "brake rates " + ", ".join(f"{b:.4f}" for b in out["b"]) + " 1/s^2"
            )
            braked = mb
    m = braked
    X = (0.3, -0.7)
    calls = 200_000
    ts = np.linspace(0, m.duration_s, 1000).tolist()
    t_h = 3.5  # peak speed of leg 2: a brake

    def scalar_map() -> None:
        for k in range(calls):
            evaluate(m, ts[k % 1000], X)

    def scalar_stop() -> None:
        for k in range(calls):
            stop_setpoint(m, t_h, ts[k % 1000], X)

    stop = plan_stop(m, t_h)

    def scalar_planned() -> None:
        for k in range(calls):
            stop.setpoint(m, ts[k % 1000], X)

    for name, fn in (
        ("map, evaluate", scalar_map),
        ("stop, stop_setpoint (plans the stop each call)", scalar_stop),
        ("stop, Stop.setpoint (stop planned once)", scalar_planned),
    ):
        dt = best_of(fn, args.repeat)
        print(f"scalar onboard evaluation, {name}: {dt / calls * 1e6:.2f} us per call")
    XN = np.random.default_rng(0).uniform(-1, 1, (1_000_000, 2))
    reps = 10

    def vector() -> None:
        for k in range(reps):
            stop_swarm(m, t_h, t_h + 0.1 * k, XN)

    dt = best_of(vector, args.repeat)
    print(
        f"vectorised evaluation under a stop: {reps * len(XN) / dt:.3g} agent-states per second "
        f"(N = {len(XN)}, position + velocity + acceleration)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
