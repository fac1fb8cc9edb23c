"""``fleet monitor``: the telemetry checker as a process (see :mod:`service.monitor`).

Exit status: 0 with no violation, 1 with some, 2 on bad input, 3 when no router or no map
could be reached.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from service.commands import common

log = logging.getLogger("continuum_fleet.monitor")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``monitor`` to the ``fleet`` parser."""
    m = sub.add_parser(
        "monitor",
        help="check the fleet's telemetry against a plan and report",
        description=(
            "The telemetry checker: separation, force/thrust, tracking, domain and obstacles at "
            "every sample, silent and vanished agents; violations are logged and published on "
            "fleet/<fleet>/violations; the final report is JSON.  Exit 1 on any violation."
        ),
    )
    m.add_argument("--plan", required=True, help="plan document (file or URL)")
    m.add_argument("--mission", default=None, help="mission id (default: the current map's)")
    m.add_argument(
        "--start-time-unix-s",
        type=float,
        default=None,
        help="the map's t = 0 (default: read from the signed map; needs --public-key)",
    )
    m.add_argument("--public-key", default=None, help="server public key or its file")
    m.add_argument(
        "--wait-map-s", type=float, default=30.0, help="how long to wait for a map, s (default 30)"
    )
    m.add_argument(
        "--settle-s",
        type=float,
        default=1.0,
        help="keep checking this long after the map's end, s (default 1)",
    )
    m.add_argument(
        "--silent-after-s",
        type=float,
        default=0.5,
        help="no telemetry for this long is a violation, s (default 0.5)",
    )
    m.add_argument(
        "--lost-after-s",
        type=float,
        default=1.0,
        help="a vanished agent is lost after this long, s (default 1)",
    )
    m.add_argument(
        "--roster",
        default=None,
        metavar="PATH",
        help="the fleet's enrolled.json (<data dir>/zenoh/enrolled.json): a telemetry batch's "
        "samples are taken only for its identity's agents, the rest refused as misaddressed "
        "(default: batches bound to nothing)",
    )
    m.add_argument("--report", default=None, help="write the final JSON report here")
    m.add_argument("--json", action="store_true", help="print the report as one JSON object")
    common.add_link_flags(m)
    m.set_defaults(func=cmd_monitor)


def cmd_monitor(args: argparse.Namespace) -> int:
    """Run ``fleet monitor``; exit 0 with no violation, 1 with some, 2/3 on bad input/link."""
    common.setup_logging(args.log_level)
    router = common.router_endpoints(args)
    from firmware_sim import zlink
    from service.checker import CheckLimits, MonitorConfigError, TelemetryChecker, summary_text
    from service.monitor import Monitor, load_agent_roster

    try:
        identities = None if args.roster is None else load_agent_roster(args.roster)
    except ValueError as exc:
        print(f"fleet monitor: --roster {exc}", file=sys.stderr)
        return 2
    try:
        plan = common.load_plan(args.plan)
        limits = CheckLimits.from_plan(plan)
        roster = mission_roster(plan)
        public_key = common.read_public_key(args.public_key) if args.public_key else None
    except (OSError, ValueError) as exc:
        print(f"fleet monitor: {exc}", file=sys.stderr)
        return 2
    stop = common.stop_on_signals()
    session = common.open_fleet_session("fleet monitor", router, args.connect_timeout_s, args=args)
    if session is None:
        return 3
    try:
        mission, start = args.mission, args.start_time_unix_s
        if start is None:
            if public_key is None:
                print("fleet monitor: give --start-time-unix-s or --public-key", file=sys.stderr)
                return 2
            receiver = zlink.MapReceiver(session, args.fleet, public_key)
            deadline = time.time() + args.wait_map_s
            vm = receiver.start(query_timeout_s=1.0)
            while (vm is None or (mission and vm.mission_id != mission)) and time.time() < deadline:
                if stop.wait(0.1):
                    break
                vm = receiver.current()
            receiver.close()
            if vm is None or vm.withdrawn:
                print("fleet monitor: no map published within --wait-map-s", file=sys.stderr)
                return 3
            mission, start = vm.mission_id, vm.start_time_unix_s
        try:
            checker = TelemetryChecker(
                limits,
                mission_id=mission,
                start_time_unix_s=start,
                silent_after_s=args.silent_after_s,
                lost_after_s=args.lost_after_s,
                # the plan's roster, as the server's checker has it: an agent outside it is
                # refused (unknown_agent) before its body is parsed, so a flood of invented
                # agent ids never crowds the mission's own agents out of the checker
                references=roster,
                **_leaders_mode(plan, roster),
            )
        except MonitorConfigError as exc:
            print(f"fleet monitor: {exc}", file=sys.stderr)
            return 2
        until = start + plan.duration_s + args.settle_s
        sync = zlink.ClockSync(session, args.fleet)
        sync.start()
        report = Monitor(
            session, args.fleet, checker, clock=_server_clock(sync, stop), roster=identities
        ).run(until, stop=stop)
        sync.close()
    finally:
        session.close()
    text = json.dumps(report, indent=None if args.json else 2, sort_keys=True)
    if args.report:
        Path(args.report).write_text(text + "\n")
    if args.json:
        print(text)
    else:
        print(summary_text(report))
    return 1 if report["violations"] else 0


def mission_roster(plan: Any) -> dict[str, tuple[float, ...]]:
    """The agents of a plan document as the server's checker knows them: each mission agent id
    (``a00``, ``a01``, ... by plan index, :func:`service.distribution.mission_agent_ids`) to its
    reference position X_i, m, a tuple of length dim.

    Raises ValueError (from the plan's loader) when the plan's agents cannot be read.
    """
    from service.distribution import mission_agent_ids

    X = common.reference_positions(plan)
    return dict(zip(mission_agent_ids(len(X)), map(tuple, X.tolist()), strict=True))


def _server_clock(sync: Any, stop: Any, wait_s: float = 3.0) -> Callable[[], float]:
    """The server's clock as this process sees it (the fleet's one clock, so receive times are
    comparable with the agents' server-stamped samples and the checker's `clock` check holds on
    another machine): local time plus the offset the time queryable gives, kept fresh by sync.
    Waits up to wait_s (s) for a first estimate; without one (no server answering, e.g. a bare
    router), the local clock, with a warning."""
    deadline = time.time() + wait_s
    while sync.estimate() is None and time.time() < deadline:
        if stop.wait(0.05):
            break
    if sync.estimate() is None:
        log.warning("no answer from the fleet's time queryable: checking on the local clock")

    def now() -> float:
        local = time.time()
        est = sync.estimate(local)
        return local if est is None else est.server_time(local)

    return now


def _leaders_mode(plan: Any, roster: dict[str, tuple[float, ...]]) -> dict[str, Any]:
    """The checker's leaders-mode arguments for a plan with ``leaders`` (the map, to judge every
    sample from the plan and the leaders' stream against it; the leaders), else none."""
    if plan.leaders is None:
        return {}
    from firmware_sim.motion_map import MotionMap

    ids = list(roster)
    leaders = {k: (ids[i], roster[ids[i]]) for k, i in enumerate(plan.leaders.agents)}
    return {
        "motion_map": MotionMap.from_dict(plan.motion_map.to_wire()),
        "leaders": frozenset(aid for aid, _ in leaders.values()),
        "leader_references": leaders,
    }
