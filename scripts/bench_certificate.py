#!/usr/bin/env python3
"""Benchmark the certificate's cost on long routes, many-vertex domains and a lane without slack.

    .venv/bin/python scripts/bench_certificate.py [--phases 10 100 1000] [--vertices 4 100 400 1000]

Each case runs validation (with the phase and vertex caps raised to 10^4, as a server's settings
may), timing and the certificate in a fresh process and prints its wall time and the process's
peak resident memory:

- phases: the paper's 16 agents on a zigzag hand route of P short moves (1 s each), no obstacles;
- vertices: the paper's case study (route, obstacle O1) inside a circular domain of V vertices;
- the lane: a straight move along a wall that touches the inflated box exactly (no slack: the
  proof cannot close and must end ``unproven`` within its budget), and the same with 5 mm.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def paper() -> dict:
    return json.loads((ROOT / "examples" / "paper_case_study.json").read_text())


def long_route(phases: int) -> dict:
    raw = paper()
    raw["obstacles"] = []
    raw["domain"] = {
        "polygon": [[-10, -10], [10 + phases * 0.05, -10], [10 + phases * 0.05, 10], [-10, 10]]
    }
    route = []
    for k in range(phases):
        route.append({"move_to": [0.05 * (k + 1), 0.05 * (k % 2)], "duration_s": 1.0})
    raw["route"] = route
    raw["goal"] = {"center": route[-1]["move_to"]}
    return raw


def circle_domain(vertices: int) -> dict:
    raw = paper()
    cx, cy, r = 4.5, -2.0, 9.0
    raw["domain"] = {
        "polygon": [
            [
                cx + r * math.cos(2 * math.pi * k / vertices),
                cy + r * math.sin(2 * math.pi * k / vertices),
            ]
            for k in range(vertices)
        ]
    }
    return raw


def lane(slack_m: float) -> dict:
    raw = paper()
    raw["route"] = [{"move_to": [6.0, 0.0], "duration_s": 3.0}]
    raw["goal"] = {"center": [6.0, 0.0]}
    infl = raw["agents"]["radius_m"] + raw["limits"].get("tracking_error_m", 0.0)
    top = 1.0 + infl + slack_m
    raw["obstacles"] = [
        {"name": "wall", "polygon": [[-1.5, top], [7.5, top], [7.5, top + 1], [-1.5, top + 1]]}
    ]
    return raw


CASES = {"phases": long_route, "vertices": circle_domain, "lane": lane}


def run_case(kind: str, value: float) -> None:
    """Child process: plan one case, print one JSON line."""
    from service.errors import ScenarioError
    from service.planner import plan
    from service.scenario import ScenarioCaps, load_scenario

    raw = CASES[kind](int(value) if kind != "lane" else value)
    # the input caps (200 phases, 256 vertices by default) raised, as a server may set them
    caps = ScenarioCaps(max_route_phases=10_000, max_polygon_vertices=10_000)
    t0 = time.perf_counter()
    try:
        p = plan(load_scenario(raw, caps=caps))
        out = {
            "ok": p.certificate.ok,
            "evaluations": p.certificate.evaluations,
            "violations": sorted({f"{v.constraint} {v.status}" for v in p.certificate.violations}),
        }
    except ScenarioError as e:
        out = {"refused": str(e)[:120]}
    out["seconds"] = time.perf_counter() - t0
    out["peak_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--phases", type=int, nargs="*", default=[10, 100, 1000])
    ap.add_argument("--vertices", type=int, nargs="*", default=[4, 100, 400, 1000])
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        run_case(args.child[0], float(args.child[1]))
        return 0
    print(f"machine: {platform.machine()}, python {platform.python_version()}")
    print(f"{'case':<22} {'plan s':>8} {'peak MB':>8} {'evals':>9}  verdict")
    cases = [("phases", p) for p in args.phases] + [("vertices", v) for v in args.vertices]
    cases += [("lane", 0.0), ("lane", 0.005)]
    for kind, value in cases:
        res = subprocess.run(
            [sys.executable, __file__, "--child", kind, str(value)],
            capture_output=True,
            text=True,
            check=False,
        )
        try:
            out = json.loads(res.stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            print(f"{kind} {value}: failed: {res.stderr.strip()[-300:]}")
            continue
        verdict = (
            ("refused: " + out["refused"])
            if "refused" in out
            else ("SAFE" if out["ok"] else "NOT SAFE " + ", ".join(out["violations"]))
        )
        print(
            f"{kind + ' ' + format(value, 'g'):<22} {out['seconds']:>8.2f} "
            f"{out['peak_MB']:>8.0f} {out.get('evaluations', 0):>9}  {verdict}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
