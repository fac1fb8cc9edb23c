#!/usr/bin/env python3
"""Benchmark the replan around a pop-up obstacle; prints figures (docs/benchmarks.md, "Replan").

    .venv/bin/python scripts/bench_replan.py [--max-exp 6] [--repeat 5] [--missions 5]

The obstacle is P1, a 0.6 m square across leg 3 of the paper's case study (in 3-D a prism over
z 0-20 m), added at mission time t_h in {2.0, 3.5 (leg 2's peak speed), 4.7} s:

- the server's decision as its pure functions (service.popup), median of --repeat runs each:
  ``assess`` of the rest of the path from t_h, ``stop_path_end_s`` plus the assess of the stop's
  own path, ``replan_after_stop`` (route planner from the stop's rest pose, certified with
  brakes), and their sum; the new plan's duration and phase count.  For the 2-D and the 3-D case
  study, and for the 2-D case study's route with 10^max-exp agents (``generate``, as
  scripts/bench_plan.py builds them);
- the reply of ``POST /missions/{id}/obstacles`` (its ``decided_in_s``) at mission time 4.7 s,
  median of --missions fresh missions, through the in-process ASGI app (FastAPI's TestClient)
  with the tests' in-memory stopping publisher: HTTP parsing, the store and the hand-over are
  in it, Zenoh publishing is not.
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import io
import json
import platform
import pstats
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_plan import scenario  # noqa: E402  (the same N-agent case study)

from service.planner import Plan, plan  # noqa: E402
from service.popup import assess, replan_after_stop, stop_path_end_s  # noqa: E402
from service.scenario import load_scenario  # noqa: E402

ACROSS_LEG_3 = {"name": "P1", "polygon": [[7.9, -2.3], [8.5, -2.3], [8.5, -1.7], [7.9, -1.7]]}
"""The obstacle of tests/service/test_popup.py: a 0.6 m square on leg 3 ((7, 1) to (9, -4))."""

T_H_S = (2.0, 3.5, 4.7)
"""Mission times the obstacle is added at, s: leg 2 early, leg 2's peak speed, leg 3."""

SLOW_REPLAN_S = 2.0
"""A replan slower than this, s, is profiled (cProfile, top 5 by cumulative time)."""


def example(name: str) -> dict[str, Any]:
    """An example scenario of the repository, as its JSON document."""
    return json.loads((ROOT / "examples" / name).read_text(encoding="utf-8"))


def median_of(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """The median wall time of ``repeat`` calls of fn, s, and the last call's result."""
    times, out = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def decision_rows(label: str, p: Plan, obstacle: dict[str, Any], repeat: int) -> list[float]:
    """Print one row per t_h: the decision's parts, ms, and the new plan; return the replan
    times, s (one per t_h)."""
    m = p.motion_map
    replans = []
    for t_h in T_H_S:
        t_assess, a = median_of(lambda t_h=t_h: assess(p, [obstacle], t_h), repeat)

        def on_stop(t_h: float = t_h) -> Any:
            return assess(p, [obstacle], t_h, stop_path_end_s(m, t_h))

        t_stop, b = median_of(on_stop, repeat)
        t_replan, q = median_of(lambda t_h=t_h: replan_after_stop(p, t_h, [obstacle]), repeat)
        replans.append(t_replan)
        total = t_assess + t_stop + t_replan
        verdict = f"{'clear' if a.clear else 'blocked'}/{'clear' if b.clear else 'blocked'}"
        print(
            f"{label:>12} {t_h:>5.1f} {verdict:>15} {t_assess * 1e3:>9.2f} {t_stop * 1e3:>9.2f} "
            f"{t_replan * 1e3:>10.1f} {total * 1e3:>9.1f} {q.motion_map.duration_s:>7.3f} "
            f"{len(q.motion_map.phases):>6} {q.certificate.ok!s:>5}"
        )
    return replans


def profile_top5(fn: Callable[[], Any]) -> str:
    """cProfile's five entries with the most cumulative time under fn, as text."""
    prof = cProfile.Profile()
    prof.runcall(fn)
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(5)
    return buf.getvalue()


def served_decisions(missions: int) -> list[float]:
    """``decided_in_s`` of ``POST /missions/{id}/obstacles`` with P1 at mission time 4.7 s, one
    per fresh case-study mission, s (the in-process app, the in-memory stopping publisher)."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.settings import Settings
    from tests.service.api.api_helpers import AUTH, TOKEN, Clock, StoppingPublisher

    out = []
    with tempfile.TemporaryDirectory(prefix="bench_replan_") as tmp:
        clock = Clock()
        pub = StoppingPublisher(clock)
        app = create_app(
            Settings(data_dir=Path(tmp) / "data", token=TOKEN), publisher=pub, clock=clock
        )
        with TestClient(app, raise_server_exceptions=True) as client:
            for _ in range(max(1, missions)):
                r = client.post("/missions", json=example("paper_case_study.json"), headers=AUTH)
                if r.status_code != 201:
                    raise RuntimeError(f"submit failed: {r.status_code} {r.text}")
                mid = r.json()["id"]
                r = client.post(f"/missions/{mid}/start", json={"force": True}, headers=AUTH)
                if r.status_code != 200:
                    raise RuntimeError(f"start failed: {r.status_code} {r.text}")
                clock.t = r.json()["start_time_unix_s"] + 4.7
                r = client.post(
                    f"/missions/{mid}/obstacles", json=copy.deepcopy(ACROSS_LEG_3), headers=AUTH
                )
                body = r.json()
                if r.status_code != 200 or body["action"] != "replanned":
                    raise RuntimeError(f"obstacle not replanned: {r.status_code} {r.text}")
                out.append(float(body["decided_in_s"]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-exp", type=int, default=6, help="the large run has 10^max-exp agents")
    ap.add_argument("--repeat", type=int, default=5, help="runs per figure (median is kept)")
    ap.add_argument("--missions", type=int, default=5, help="fresh missions for the reply time")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
        f"python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"median of {args.repeat} runs; obstacle P1 across leg 3; times in ms")
    print(
        f"{'scenario':>12} {'t_h s':>5} {'rest/stop path':>15} {'assess':>9} {'stop path':>9} "
        f"{'replan':>10} {'decision':>9} {'new T s':>7} {'phases':>6} {'cert':>5}"
    )
    for label, raw, ob in (
        ("2-D (16)", example("paper_case_study.json"), ACROSS_LEG_3),
        ("3-D (16)", example("paper_case_study_3d.json"), ACROSS_LEG_3 | {"z_range": [0, 20]}),
    ):
        decision_rows(label, plan(load_scenario(raw), brakes=True), ob, args.repeat)
    n = 10**args.max_exp
    t0 = time.perf_counter()
    sc = load_scenario(scenario(n))
    t1 = time.perf_counter()
    big = plan(sc, brakes=True)
    t2 = time.perf_counter()
    replans = decision_rows(f"2-D 10^{args.max_exp}", big, ACROSS_LEG_3, max(1, args.repeat - 2))
    print(
        f"  10^{args.max_exp} agents: scenario loaded (generated, validated) in {t1 - t0:.2f} s, "
        f"planned with brakes in {t2 - t1:.3f} s (once; not in the decision)"
    )
    if max(replans) > SLOW_REPLAN_S:
        t_h = T_H_S[int(np.argmax(replans))]
        print(f"  replan over {SLOW_REPLAN_S} s at 10^{args.max_exp}: cProfile top 5 (t_h {t_h})")
        print(profile_top5(lambda: replan_after_stop(big, t_h, [ACROSS_LEG_3])))
    decided = served_decisions(args.missions)
    print(
        f"POST /missions/{{id}}/obstacles at t = 4.7 s, 2-D case study, {len(decided)} fresh "
        f"missions: decided_in_s median {statistics.median(decided) * 1e3:.1f} ms "
        f"(min {min(decided) * 1e3:.1f}, max {max(decided) * 1e3:.1f}); in-process app, "
        "in-memory publisher: Zenoh publishing NOT included (tests/e2e/test_popup_e2e.py "
        "prints the reply with it)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
