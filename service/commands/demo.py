"""``fleet demo``: the whole thing on one machine: ``fleet serve`` with its router and checker,
N agent processes, the paper's case study submitted and started, progress, the report.

``--mavlink`` flies simulated PX4 autopilots through bridges instead
(:mod:`service.commands.demo_mavlink`); ``--px4`` flies real PX4 autopilots, PX4 SITL, from
the ground to landing (:mod:`service.commands.demo_px4`).  The processes and steps are the demo
harness's (:mod:`service.commands.demo_harness`).

Exit status: 0 when the report has no violation and every agent ends in the goal box, 1
otherwise, 2 when a step failed.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``demo`` to the ``fleet`` parser."""
    from service.commands.demo_harness import DEFAULT_SCENARIO

    d = sub.add_parser(
        "demo",
        help="run the paper's case study end to end on this machine",
        description=(
            "Start fleet serve (REST, SQLite, Zenoh router, telemetry checker), N agent "
            "processes, submit and start the case study, show progress, print the checker's "
            "report.  Exit 0 when there is no violation and every agent ends in the goal box."
        ),
    )
    d.add_argument(
        "--scenario",
        default=str(DEFAULT_SCENARIO),
        help=f"scenario file (default {DEFAULT_SCENARIO})",
    )
    d.add_argument(
        "--agents",
        type=int,
        default=None,
        help="fleet size N (default: the scenario's, 16 for the case study)",
    )
    d.add_argument(
        "--min-spacing-m",
        type=float,
        default=0.1,
        help="grid spacing floor when --agents regenerates the fleet, m",
    )
    d.add_argument(
        "--per-process",
        type=int,
        default=1,
        help="agents per agent process (default 1: one process each)",
    )
    d.add_argument("--rate", type=float, default=50.0, help="agent rate, Hz (default 50)")
    d.add_argument(
        "--max-tilt-deg",
        type=float,
        default=None,
        help="3-D agents' largest thrust tilt, deg (default: the plan's limits.max_tilt_deg, "
        "else 45)",
    )
    d.add_argument(
        "--lead-s",
        type=float,
        default=None,
        help="start the map this long after every agent is ready, s (default: the server's "
        "lead, start_lead_s, 3 s; a shorter one is refused)",
    )
    d.add_argument(
        "--spawn-timeout-s",
        type=float,
        default=60.0,
        help="how long the agents may take to come up, s (default 60)",
    )
    d.add_argument(
        "--router-port", type=int, default=None, help="Zenoh router port (default: a free one)"
    )
    d.add_argument("--fleet", default="demo", help="fleet name (default demo)")
    d.add_argument(
        "--mode",
        choices=("map", "leaders"),
        default=None,
        help="map: every agent flies the map; leaders: only the leaders the server picks fly "
        "it and stream their states, every other agent follows them (docs/leaders.md) "
        "(default: the scenario's mode, map when it has none)",
    )
    d.add_argument(
        "--insecure-zenoh",
        action="store_true",
        help="fly over a plain TCP Zenoh bus on loopback (no TLS, no ACL), for development; by "
        "default the demo enrolls every process and flies over mutual TLS with the ACL",
    )
    d.add_argument(
        "--data-dir",
        default=None,
        help="server data dir (default: a temporary one, removed afterwards)",
    )
    d.add_argument(
        "--json", action="store_true", help="print the final report as one JSON object on stdout"
    )
    d.add_argument("-q", "--quiet", action="store_true", help="print no progress")
    d.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="also write report.json, plan.json, the plan's figures (route, swarm, eigenvalues, "
        "force or thrust, margins) and flight.png (flown telemetry over the plan) into DIR",
    )
    d.add_argument(
        "--mavlink",
        action="store_true",
        help="fly simulated PX4 autopilots instead: a fleet vehicle and a fleet bridge process "
        "per agent, the 3-D case study (examples/paper_case_study_3d.json), 4 agents unless "
        "--agents says otherwise (see docs/mavlink.md)",
    )
    d.add_argument(
        "--px4",
        action="store_true",
        help="fly real PX4 autopilots: N PX4 SITL instances (FLEET_PX4_SITL, default "
        "../shared/px4-sitl/bin/px4) and a fleet bridge each, the 3-D case study for PX4 "
        "(examples/paper_case_study_3d_px4.json) from the ground to landing",
    )
    d.add_argument(
        "--ardupilot",
        action="store_true",
        help="fly real ArduPilot autopilots: N ArduCopter SITL instances "
        "(FLEET_ARDUPILOT_SITL, default ../shared/ardupilot-sitl/bin/arducopter) in GUIDED "
        "and a fleet bridge each, examples/paper_case_study_3d_ardupilot.json from the ground "
        "to landing; with --px4 too, half of the vehicles are PX4 and half ArduCopter, one map "
        "(examples/paper_case_study_3d_mixed.json)",
    )
    d.add_argument(
        "--count",
        type=int,
        default=None,
        metavar="N",
        help="with --px4 or --ardupilot: how many vehicles to fly, 2..10 (default 4)",
    )
    d.set_defaults(func=cmd_demo)


def scenario_positions(sc: dict[str, Any]) -> list[Any]:
    """The agents' reference positions of a scenario dictionary (generated ones included)."""
    from service.scenario import load_scenario

    return load_scenario(sc).positions.tolist()


def demo_scenario(path: Path, agents: int | None, min_spacing_m: float) -> dict[str, Any]:
    """The scenario file at path; with agents (a fleet size other than the file's), its agents
    regenerated as a grid of that many with min_spacing_m (m) between them, the scenario scaled
    (:func:`scale_to_fit`) when its start box cannot hold them that far apart."""
    from service.commands.demo_harness import DemoError

    if not path.is_file():
        raise DemoError(
            f"--scenario: {path} not found; run from the repository root or pass a scenario file"
        )
    sc = json.loads(path.read_text())
    if agents is not None:
        ag = sc.get("agents", {})
        count = len(ag.get("positions") or []) or (ag.get("generate") or {}).get("count")
        if agents != count:
            sc["agents"] = {
                "generate": {"count": agents, "layout": "grid", "min_spacing_m": min_spacing_m},
                "radius_m": ag.get("radius_m", 0.01),
                "mass_kg": ag.get("mass_kg", 0.2),
            }
            sc = scale_to_fit(sc, agents, min_spacing_m)
    return sc


def fit_factor(sc: dict[str, Any], agents: int, min_spacing_m: float) -> float:
    """How much the start box must grow (the same factor on both horizontal axes, >= 1) for a
    grid of agents to be min_spacing_m (m) apart in it (:func:`service.swarm.generate_agents`'
    grid)."""
    import numpy as np

    from service.swarm import grid_shape

    size = np.asarray(sc["start"]["size"], dtype=float)
    n = grid_shape(size, agents)
    spread = n > 1
    if agents <= 1 or not spread.any():
        return 1.0
    step = float(np.min(size[spread] / (n[spread] - 1)))
    return max(1.0, min_spacing_m / step)


def scale_to_fit(sc: dict[str, Any], agents: int, min_spacing_m: float) -> dict[str, Any]:
    """The scenario sc grown so that its start box holds a grid of agents min_spacing_m (m)
    apart: every horizontal length (boxes, obstacles, the domain, the route's waypoints) times
    f = :func:`fit_factor` and every phase's duration times sqrt(f), so that the same motion
    needs the same accelerations (a ~ length / time^2) and so the same forces or thrusts; the
    agents, their separation and the altitudes are unchanged.  sc itself when f is 1."""
    f = fit_factor(sc, agents, min_spacing_m)
    if f <= 1.0:
        return sc
    out = json.loads(json.dumps(sc))

    def grow(point: list[float]) -> list[float]:
        return [v * f for v in point[:2]] + list(point[2:])

    for box in ("start", "goal"):
        if isinstance(out.get(box), dict):
            out[box]["center"] = grow(out[box]["center"])
            out[box]["size"] = grow(out[box]["size"])
    for ob in out.get("obstacles") or []:
        ob["polygon"] = [grow(p) for p in ob["polygon"]]
    if isinstance(out.get("domain"), dict) and "polygon" in out["domain"]:
        out["domain"]["polygon"] = [grow(p) for p in out["domain"]["polygon"]]
    for step in out.get("route") or []:
        if "move_to" in step:
            step["move_to"] = grow(step["move_to"])
        if "duration_s" in step:
            step["duration_s"] = step["duration_s"] * math.sqrt(f)
    out["description"] = (
        f"{sc.get('description', '')} Scaled by {f:.4g} in space and {math.sqrt(f):.4g} in time "
        f"for {agents} agents {min_spacing_m:g} m apart (fleet demo)."
    ).strip()
    return out


def cmd_demo(args: argparse.Namespace) -> int:
    """Run ``fleet demo``; exit 0 when the report has no violation and every agent is in the
    goal box, 1 otherwise, 2 when a step failed."""
    if args.px4 or args.ardupilot:
        from service.commands.demo_px4 import cmd_demo_px4

        return cmd_demo_px4(args)
    if args.mavlink:
        from service.commands.demo_mavlink import cmd_demo_mavlink

        return cmd_demo_mavlink(args)
    from service.commands.demo_harness import (
        DemoError,
        DemoRun,
        Say,
        follow_flight,
        run_demo,
        write_demo_outputs,
    )
    from service.commands.fleet_listeners import AliveWatch, TelemetryRecorder

    def new_run(data_dir: Path) -> DemoRun:
        tilt = () if args.max_tilt_deg is None else ("--max-tilt-deg", str(args.max_tilt_deg))
        scenario = demo_scenario(Path(args.scenario), args.agents, args.min_spacing_m)
        if args.mode is not None:
            scenario["mode"] = args.mode
            if args.mode == "map":
                scenario.pop("leaders", None)
        run = DemoRun(
            scenario,
            data_dir,
            fleet=args.fleet,
            per_process=args.per_process,
            rate_hz=args.rate,
            quiet=True,
            agent_args=tilt,
            secure=not args.insecure_zenoh,
        )
        if scenario.get("mode") == "leaders" and args.per_process > 1:
            # leaders and followers run in processes of their own kind: enroll those groups
            # (the server picks the same leaders from the same scenario)
            from service.pipeline import plan_scenario

            planned = plan_scenario(scenario).leaders
            if planned is not None:
                lead = list(planned.agents)
                rest = [i for i in range(len(scenario_positions(scenario))) if i not in lead]
                k = args.per_process
                run.enroll_groups([g[j : j + k] for g in (lead, rest) for j in range(0, len(g), k)])
        return run

    def fly(run: DemoRun, say: Say) -> dict[str, Any]:
        n = run.n_agents()
        watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
        recorder = (
            TelemetryRecorder(run.endpoint, run.fleet, credentials=run.checker_credentials)
            if args.out
            else None
        )
        try:
            assert run.plan is not None
            if run.plan.leaders is None:
                run.spawn_agents()
            else:  # leaders mode: the leaders fly the map, the others follow their stream
                leaders = list(run.plan.leaders.agents)
                run.spawn_agents(leaders)
                run.spawn_agents([i for i in range(n) if i not in leaders], follow=True)
                say(
                    f"demo: leaders mode: agents {leaders} lead (followers' bound "
                    f"{run.plan.leaders.follower_budget_m * 1e3:.1f} mm)"
                )
            say(
                f"demo: started {len(run.agents)} agent process(es) ({args.per_process} "
                "agent(s) each)"
            )
            if not watch.wait_alive(n, args.spawn_timeout_s):
                raise DemoError(
                    f"only {watch.count()} of {n} agents came up within {args.spawn_timeout_s} s"
                )
            say(f"demo: all {n} agents alive; starting once the server finds them ready")
            run.start(args.lead_s)
            assert run.plan is not None and run.start_time_unix_s is not None
            duration = run.plan.duration_s
            lead = run.start_time_unix_s - time.time()
            say(f"demo: all {n} agents ready; mission starts in {lead:.2f} s")
            follow_flight(run.start_time_unix_s, duration, watch, say, "agents", 1.0)
            report = run.wait_report(30.0)
            if args.out:
                say(f"demo: writing the report, the plan's figures and the flight to {args.out}")
                write_demo_outputs(
                    Path(args.out), run.plan, report, recorder, run.start_time_unix_s
                )
            return report
        finally:
            if recorder is not None:
                recorder.close()
            watch.close()

    return run_demo(args, new_run, fly, what="agents", prefix="fleet-demo-")
