"""Planning time and peak memory of scenarios at the input caps (docs/scenario.md, "Caps").

Each case is a scenario at one cap (route phases, polygon vertices, obstacles, agents), planned
by a real ``fleet plan`` process; the table gives its wall time, its peak resident memory and
its exit status.  Usage: ``.venv/bin/python scripts/bench_caps.py [--timeout-s 600] [case ...]``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _base() -> dict[str, Any]:
    return {
        "name": "caps",
        "dim": 2,
        "agents": {
            "positions": [[-1, -1], [1, -1], [-1, 1], [1, 1]],
            "radius_m": 0.05,
            "mass_kg": 0.5,
        },
        "limits": {"max_force_N": 3.0},
        "start": {"center": [0, 0], "size": [2, 2]},
        "goal": {"center": [5, 0]},
        "route": [{"move_to": [5, 0]}],
    }


def _polygon(n: int, r: float, cx: float = 0.0, cy: float = 0.0) -> list[list[float]]:
    return [
        [cx + r * math.cos(2 * math.pi * k / n), cy + r * math.sin(2 * math.pi * k / n)]
        for k in range(n)
    ]


def route_200() -> dict[str, Any]:
    d = _base()
    d["route"] = [{"move_to": [5.0 * ((k + 1) % 2), 0.0]} for k in range(200)]
    d["goal"]["center"] = d["route"][-1]["move_to"]
    return d


def domain_256() -> dict[str, Any]:
    d = _base()
    d["domain"] = {"polygon": _polygon(256, 20.0)}
    return d


def obstacles_100() -> dict[str, Any]:
    """100 obstacles of 256 vertices each, in a 10 x 10 grid far from the route."""
    d = _base()
    d["obstacles"] = [
        {"name": f"o{i}_{j}", "polygon": _polygon(256, 1.0, 10.0 + 3 * i, 10.0 + 3 * j)}
        for i in range(10)
        for j in range(10)
    ]
    return d


def obstacles_100_auto() -> dict[str, Any]:
    """The same obstacles and no route: the route planner searches one through them."""
    d = obstacles_100()
    del d["route"]
    d["goal"]["center"] = [45.0, 45.0]
    d["domain"] = {"polygon": [[-5, -5], [50, -5], [50, 50], [-5, 50]]}
    return d


def agents_1e6() -> dict[str, Any]:
    d = _base()
    d["agents"] = {
        "generate": {"count": 1_000_000, "min_spacing_m": 0.002},
        "radius_m": 0.0005,
        "mass_kg": 0.5,
    }
    return d


CASES = {
    f.__name__: f for f in (route_200, domain_256, obstacles_100, obstacles_100_auto, agents_1e6)
}


def run(name: str, timeout_s: float, tmp: Path) -> dict[str, Any]:
    src = tmp / f"{name}.json"
    src.write_text(json.dumps(CASES[name]()))
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "service.cli", "plan", str(src), "-q"],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            cwd=ROOT,
        )
        status = str(proc.returncode)
        err = proc.stderr.strip().splitlines()[-1:] or [""]
    except subprocess.TimeoutExpired:
        status, err = "timeout", [""]
    wall = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {
        "case": name,
        "wall_s": round(wall, 2),
        "peak_rss_mb": round(rss_mb),
        "exit": status,
        "last_stderr": err[0][:120],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("cases", nargs="*", help=f"some of {', '.join(CASES)} (default: all)")
    ap.add_argument("--timeout-s", type=float, default=600.0)
    args = ap.parse_args()
    unknown = set(args.cases) - set(CASES)
    if unknown:
        ap.error(f"unknown cases {sorted(unknown)}; known: {', '.join(CASES)}")
    args.cases = args.cases or list(CASES)
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases:
            # one process per case, so that RUSAGE_CHILDREN's peak is that case's
            code = (
                f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); "
                f"from scripts.bench_caps import run; from pathlib import Path; "
                f"print(json.dumps(run({name!r}, {args.timeout_s}, Path({tmp!r}))))"
            )
            out = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT
            )
            print(out.stdout.strip() or out.stderr.strip()[-300:], flush=True)


if __name__ == "__main__":
    main()
