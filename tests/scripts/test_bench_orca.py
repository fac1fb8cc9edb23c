"""scripts/bench_orca.py as a user runs it: our certified plans and ORCA on the case study."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_orca_comparison_reproduces_the_case_studys_rows() -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_orca.py"), "--quick", "--json"],
        capture_output=True,
        text=True,
        timeout=240,
        check=True,
    ).stdout
    rows = {r["name"]: r for r in map(json.loads, (ln for ln in out.splitlines() if ln[:1] == "{"))}
    paper = rows["paper's route, hand-picked durations"]
    assert paper["certified"] and paper["time_s"] == pytest.approx(6.5)
    assert paper["min_separation_m"] == pytest.approx(0.3, abs=1e-6)
    fastest = rows["ours: that route at minimum time"]
    assert fastest["certified"] and fastest["time_s"] < paper["time_s"]
    assert fastest["peak_force_N"] == pytest.approx(2.0, rel=1e-3)  # minimum time: at the limit
    auto = rows["ours: automatic route (--auto)"]
    assert auto["certified"] and auto["time_s"] < fastest["time_s"]
    free = rows["ORCA, same route as waypoints, velocity limited only"]
    capped = rows["ORCA, preferred velocity changed by at most 10 m/s^2"]
    # ORCA without the force limit is faster than any plan of ours, and implies far more force
    assert free["time_s"] < auto["time_s"] and free["peak_force_N"] > 10 * 2.0
    assert capped["time_s"] > free["time_s"]
    bang = next(r for n, r in rows.items() if n.startswith("floor") and "bang-bang" in n)
    assert bang["time_s"] == pytest.approx(1.98, abs=0.01)  # 9.85 m at 10 m/s^2
