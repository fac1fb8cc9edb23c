"""Our certified plans against ORCA on the paper's case study (issue 17's comparison).

Prints one row each, and a JSON line per row with ``--json``:

- the paper's hand route with its hand-picked durations (``examples/paper_case_study.json``);
- that route at minimum time (its durations dropped: the planner times every phase);
- the automatic route (``--auto``);
- ORCA (RVO2 through ``pyrvo``) flying every agent through the same route's waypoints (each
  agent's position at the end of every phase, x_i = Q X_i + D), velocity-limited only, and
  again with the preferred velocity changed by at most F / m per second (the force limit,
  10 m/s^2 for 2 N on 0.2 kg); each is the fastest of a sweep of its settings in which every
  agent arrived;
- the floor: the straight line from start to goal centre at F / m, bang-bang and with the
  cycloid profile.

For ORCA the separation is the closest two agents' centres came (it keeps discs of its radius
apart, the radius is one of the settings), and the force is what its velocities imply:
m x the largest change of an agent's velocity in a step, over the step.

Run: ``.venv/bin/python scripts/bench_orca.py`` (pyrvo is in the ``test`` extra).  A few
seconds on one core.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_sim.evaluator import evaluate_swarm  # noqa: E402
from service.pipeline import load_plan_document, plan_document_of, plan_scenario  # noqa: E402

CASE_STUDY = ROOT / "examples" / "paper_case_study.json"


@dataclass(frozen=True)
class Row:
    """One line of the comparison."""

    name: str
    time_s: float
    """Until every agent is at its goal, s."""
    min_separation_m: float
    """The closest two agents came, m (centres)."""
    peak_force_N: float
    """The largest force, N: certified for our plans, implied by the velocities for ORCA."""
    setting: str = ""
    """How the row was obtained (ORCA: the winning setting of its sweep)."""
    certified: bool = False


def our_row(
    name: str, raw: dict[str, Any], *, auto: bool = False, blend: bool = False
) -> tuple[Row, Any]:
    """Plan raw (the scenario dict) and read the certificate's figures; returns the row and the
    loaded plan.  blend: fly the route through its corners (``fleet plan --blend``)."""
    began = time.perf_counter()
    plan = plan_scenario(raw, auto_route=auto, blend=blend)
    took = time.perf_counter() - began
    doc = plan_document_of(plan)
    cert = doc.certificate
    row = Row(
        name,
        float(doc.duration_s),
        float(cert.min_separation_m),
        float(cert.max_force_N),
        f"planned in {took:.2f} s",
        bool(cert.ok),
    )
    return row, load_plan_document(doc)


def waypoints(loaded: Any) -> np.ndarray:
    """Every agent's position at the end of every phase of the plan's map, m, shape
    (phases, N, 2), and the start first: shape (phases + 1, N, 2)."""
    m = loaded.motion_map
    X = loaded.reference_positions
    times = [0.0] + [ph.t0_s + ph.duration_s for ph in m.phases]
    return np.stack([evaluate_swarm(m, t, X)[0] for t in times])


@dataclass(frozen=True)
class OrcaSetting:
    """One point of the ORCA sweep (RVO2's parameters, SI units)."""

    max_speed_mps: float
    time_horizon_s: float
    radius_m: float
    neighbor_dist_m: float = 1.5
    max_neighbors: int = 15
    time_horizon_obst_s: float = 0.5
    dt_s: float = 0.01
    switch_m: float = 0.1
    """A waypoint (not the last) counts as reached within this, m."""
    arrive_m: float = 0.01
    """The last counts as reached within this, m."""


def fly_orca(
    wps: np.ndarray,
    obstacles: list[list[list[float]]],
    s: OrcaSetting,
    max_accel_mps2: float | None,
    mass_kg: float,
    max_time_s: float = 20.0,
) -> tuple[float, float, float] | None:
    """Fly ORCA through the waypoints (shape (K + 1, N, 2), the start first); returns (time s
    until every agent reached its last waypoint, closest centres m, implied peak force N), or
    None when not every agent arrived within max_time_s.

    max_accel_mps2: the preferred velocity's largest change per second, m/s^2 (None: free).
    """
    import pyrvo

    sim = pyrvo.RVOSimulator(
        s.dt_s,
        s.neighbor_dist_m,
        s.max_neighbors,
        s.time_horizon_s,
        s.time_horizon_obst_s,
        s.radius_m,
        s.max_speed_mps,
    )
    n = wps.shape[1]
    for i in range(n):
        sim.add_agent([float(wps[0, i, 0]), float(wps[0, i, 1])])
    for poly in obstacles:
        pts = np.asarray(poly, dtype=float)
        area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
        if area < 0:  # RVO2 wants obstacles counter-clockwise
            pts = pts[::-1]
        sim.add_obstacle([[float(x), float(y)] for x, y in pts])
    sim.process_obstacles()
    target = np.ones(n, dtype=int)
    last = wps.shape[0] - 1
    pref = np.zeros((n, 2))
    vel = np.zeros((n, 2))
    min_sep = math.inf
    peak_dv = 0.0
    steps = int(max_time_s / s.dt_s)
    for k in range(steps):
        pos = np.array(
            [[sim.get_agent_position(i).x, sim.get_agent_position(i).y] for i in range(n)]
        )
        d = pos[:, None, :] - pos[None, :, :]
        dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
        np.fill_diagonal(dist, np.inf)
        min_sep = min(min_sep, float(dist.min()))
        goal = wps[target, np.arange(n)]
        gap = goal - pos
        far = np.linalg.norm(gap, axis=1)
        reached = np.where(target < last, far < s.switch_m, far < s.arrive_m)
        done = (target == last) & reached
        if done.all():
            return k * s.dt_s, min_sep, mass_kg * peak_dv / s.dt_s
        target = np.where(reached & (target < last), target + 1, target)
        goal = wps[target, np.arange(n)]
        gap = goal - pos
        far = np.linalg.norm(gap, axis=1)
        # full speed towards the waypoint; towards the last, no faster than stops there
        speed = np.full(n, s.max_speed_mps)
        final = target == last
        if max_accel_mps2 is not None:
            speed[final] = np.minimum(speed[final], np.sqrt(2.0 * max_accel_mps2 * far[final]))
        speed[final] = np.minimum(speed[final], far[final] / s.dt_s)
        want = gap / np.maximum(far, 1e-12)[:, None] * speed[:, None]
        if max_accel_mps2 is not None:
            dv = want - pref
            cap = max_accel_mps2 * s.dt_s
            norm = np.linalg.norm(dv, axis=1)
            dv *= np.minimum(1.0, cap / np.maximum(norm, 1e-12))[:, None]
            want = pref + dv
        pref = want
        for i in range(n):
            sim.set_agent_pref_velocity(i, [float(pref[i, 0]), float(pref[i, 1])])
        sim.do_step()
        new = np.array(
            [[sim.get_agent_velocity(i).x, sim.get_agent_velocity(i).y] for i in range(n)]
        )
        peak_dv = max(peak_dv, float(np.max(np.linalg.norm(new - vel, axis=1))))
        vel = new
    return None


def best_orca(
    name: str,
    wps: np.ndarray,
    obstacles: list[list[list[float]]],
    mass_kg: float,
    max_accel_mps2: float | None,
    quick: bool,
) -> Row | None:
    """The fastest run of the sweep in which every agent arrived."""
    speeds = (2.0, 4.0, 6.0, 10.0) if quick else (2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)
    horizons = (0.5, 2.0) if quick else (0.25, 0.5, 1.0, 2.0)
    radii = (0.01, 0.1) if quick else (0.01, 0.05, 0.1, 0.15)
    best: Row | None = None
    for v, th, r in itertools.product(speeds, horizons, radii):
        s = OrcaSetting(max_speed_mps=v, time_horizon_s=th, radius_m=r)
        out = fly_orca(wps, obstacles, s, max_accel_mps2, mass_kg)
        if out is None:
            continue
        t, sep, force = out
        if best is None or t < best.time_s:
            setting = f"max speed {v:g} m/s, time horizon {th:g} s, radius {r:g} m"
            best = Row(name, t, sep, force, setting)
    return best


def floor_rows(raw: dict[str, Any]) -> list[Row]:
    """The straight line from start to goal centre at F / m: bang-bang and cycloid times."""
    a = float(raw["limits"]["max_force_N"]) / float(raw["agents"]["mass_kg"])
    d = math.dist(raw["start"]["center"], raw["goal"]["center"])
    bang = 2.0 * math.sqrt(d / a)
    # cycloid s(t) = t/T - sin(2 pi t/T) / 2 pi: peak acceleration 2 pi d / T^2
    cycloid = math.sqrt(2.0 * math.pi * d / a)
    return [
        Row(
            f"floor: straight line {d:.2f} m, bang-bang",
            bang,
            math.nan,
            a * raw["agents"]["mass_kg"],
        ),
        Row(
            f"floor: straight line {d:.2f} m, cycloid",
            cycloid,
            math.nan,
            a * raw["agents"]["mass_kg"],
        ),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="also print one JSON line per row")
    ap.add_argument("--quick", action="store_true", help="a smaller ORCA sweep (tests)")
    ap.add_argument("--scenario", type=Path, default=CASE_STUDY, help="default: the case study")
    args = ap.parse_args(argv)
    raw = json.loads(args.scenario.read_text())
    print(f"machine: {platform.machine()}, python {platform.python_version()}")
    rows: list[Row] = []
    paper, loaded = our_row("paper's route, hand-picked durations", raw)
    rows.append(paper)
    fastest = json.loads(json.dumps(raw))
    for leg in fastest.get("route", []):
        leg.pop("duration_s", None)
    rows.append(our_row("ours: that route at minimum time", fastest)[0])
    rows.append(our_row("ours: automatic route (--auto)", raw, auto=True)[0])
    rows.append(our_row("ours: the paper's route blended (--blend)", raw, blend=True)[0])
    rows.append(
        our_row("ours: automatic route blended (--auto --blend)", raw, auto=True, blend=True)[0]
    )
    mass = float(raw["agents"]["mass_kg"])
    accel = float(raw["limits"]["max_force_N"]) / mass
    wps = waypoints(loaded)
    obstacles = [o["polygon"] for o in raw.get("obstacles", [])]
    for name, cap in (
        ("ORCA, same route as waypoints, velocity limited only", None),
        (f"ORCA, preferred velocity changed by at most {accel:g} m/s^2", accel),
    ):
        row = best_orca(name, wps, obstacles, mass, cap, args.quick)
        if row is None:
            print(f"{name}: no setting of the sweep brought every agent to its goal")
        else:
            rows.append(row)
    rows += floor_rows(raw)
    for r in rows:
        cert = " (certified)" if r.certified else ""
        print(
            f"{r.name}: {r.time_s:.2f} s, min separation {r.min_separation_m:.3f} m, "
            f"peak force {r.peak_force_N:.2f} N{cert}{'; ' + r.setting if r.setting else ''}"
        )
        if args.json:
            print(json.dumps(asdict(r)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
