"""``fleet plot``: the paper's figures for a plan, flown telemetry over it, and a flight's
history with its stops and replans (PNG files).

``fleet plot --timeline TIMELINE.json --plans P0.json P1.json ...`` or ``fleet plot --mission ID
[--server URL] [--token T]`` (fetched with urllib: ``GET /missions/{id}/timeline`` and
``/plans/{index}``) writes ``flight-history.png``.

Exit status: 0 written, 2 bad input (one line per reason, never a traceback).  matplotlib is
imported only when the command runs (:mod:`service.plots`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

from service.errors import FleetError, PlanFileError

EXIT_OK = 0
EXIT_BAD_INPUT = 2


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers (s), got {text!r}") from None


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected agent indices, got {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``plot`` to the ``fleet`` parser."""
    p = sub.add_parser(
        "plot",
        help="write the paper's figures for a plan (and a flight) as PNG files",
        description=(
            "Write PNG figures of a plan: route.png (the box's route with obstacles, domain, "
            "start and goal), swarm.png (agents and box at chosen times), eigenvalues.png "
            "(singular values of Q), force.png or thrust.png (binding and chosen agents, with "
            "the limits) and margins.png (separation and clearances, with the limits).  With "
            "--telemetry, also flight.png: the flown positions over the plan.  With --timeline "
            "and --plans, or --mission, instead flight-history.png: a flight with its stops, "
            "hand-overs, replans and pop-up obstacles (each plan version's path and the box "
            "centre's speed across versions)."
        ),
    )
    p.add_argument(
        "plan", type=Path, nargs="?", help="plan JSON written by `fleet plan` (or GET .../plan)"
    )
    p.add_argument(
        "--timeline",
        type=Path,
        default=None,
        metavar="FILE",
        help="a mission's timeline (GET /missions/{id}/timeline): write flight-history.png",
    )
    p.add_argument(
        "--plans",
        type=Path,
        nargs="+",
        default=None,
        metavar="PLAN",
        help="with --timeline: its plan versions in order (GET /missions/{id}/plans/0, /1, ...)",
    )
    p.add_argument(
        "--mission",
        default=None,
        metavar="ID",
        help="fetch the mission's timeline and plan versions from --server: flight-history.png",
    )
    p.add_argument(
        "--server",
        default="http://127.0.0.1:8080",
        metavar="URL",
        help="with --mission: the mission server (default http://127.0.0.1:8080)",
    )
    p.add_argument(
        "--token",
        default=None,
        help="with --mission: the bearer token (default $FLEET_TOKEN; reads may be open)",
    )
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("figures"),
        help="directory for the PNG files (default: figures)",
    )
    p.add_argument(
        "--times",
        type=_floats,
        default=None,
        metavar="T1,T2,...",
        help="snapshot times for swarm.png, s (default: the phase boundaries)",
    )
    p.add_argument(
        "--agents",
        type=_ints,
        default=[],
        metavar="I,J,...",
        help="agent indices to add to the force/thrust figure",
    )
    p.add_argument(
        "--telemetry",
        type=Path,
        default=None,
        metavar="FILE",
        help="flown telemetry (JSON list of {agent, t_s, position}, wire telemetry "
        "messages, or the checker's report) to overlay in flight.png",
    )
    p.add_argument(
        "--start-time",
        type=float,
        default=None,
        metavar="UNIX_S",
        help="the map's t = 0 as Unix time, s (for wire telemetry with Unix times)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(func=cmd_plot)


MAX_FETCHED_PLANS = 1000
"""Most plan versions ``--mission`` fetches."""
FETCH_TIMEOUT_S = 30.0
"""Timeout of each request ``--mission`` makes, s."""


def _get_json(server: str, path: str, token: str | None) -> Any:
    """GET server + path as JSON (urllib); errors in plain words as PlanFileError."""
    from service.errors import Reason

    url = server.rstrip("/") + path
    req = urllib.request.Request(url, headers={"Accept": "application/json"})
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=FETCH_TIMEOUT_S) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        detail = e.read().decode("utf-8", "replace")[:300]
        fix = {
            401: "give the server's token with --token (or FLEET_TOKEN)",
            404: "check the mission id (GET /missions lists them)",
        }.get(e.code)
        raise PlanFileError(Reason("mission", f"{url} answered {e.code}: {detail}", fix)) from None
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise PlanFileError(
            Reason("server", f"cannot reach {url}: {reason}", "is `fleet serve` running there?")
        ) from None
    except ValueError:
        raise PlanFileError(Reason("server", f"{url} did not answer JSON")) from None


def _history_inputs(args: argparse.Namespace) -> tuple[Any, list[Any]]:
    """The timeline and its plan documents, from files or from the server."""
    from service.commands.common import read_json_file
    from service.errors import Reason

    if args.mission is not None:
        token = args.token if args.token is not None else os.environ.get("FLEET_TOKEN")
        mid = urllib.parse.quote(args.mission, safe="")
        timeline = _get_json(args.server, f"/missions/{mid}/timeline", token)
        entries = timeline.get("entries", []) if isinstance(timeline, dict) else []
        indices = [e.get("plan_index") for e in entries if e.get("kind") == "plan"]
        plans = [
            _get_json(args.server, f"/missions/{mid}/plans/{int(i)}", token)
            for i in indices[:MAX_FETCHED_PLANS]
        ]
        return timeline, plans
    if not args.plans:
        raise PlanFileError(
            Reason(
                "plans",
                "--timeline needs the mission's plan versions",
                "add --plans P0.json P1.json ... (GET /missions/{id}/plans/0, /1, ...)",
            )
        )
    timeline = read_json_file(args.timeline, "timeline", PlanFileError)
    plans = [read_json_file(p, "plan", PlanFileError) for p in args.plans]
    return timeline, plans


def cmd_plot(args: argparse.Namespace) -> int:
    """``fleet plot``."""
    from service.commands.common import read_json_file
    from service.flight_trace import TelemetryFormatError
    from service.plots import write_flight_history, write_plan_figures, write_telemetry_overlay

    history = args.timeline is not None or args.mission is not None
    try:
        if history:
            if args.plan is not None or (args.timeline is not None and args.mission is not None):
                print(
                    "fleet: give either a plan, or --timeline with --plans, or --mission",
                    file=sys.stderr,
                )
                return EXIT_BAD_INPUT
            timeline, plans = _history_inputs(args)
            path = write_flight_history(
                timeline, plans, args.output / "flight-history.png", telemetry=args.telemetry
            )
            if not args.quiet:
                print(f"wrote {path}")
            return EXIT_OK
        if args.plans:
            print("fleet: --plans goes with --timeline", file=sys.stderr)
            return EXIT_BAD_INPUT
        if args.plan is None:
            print(
                "fleet: give a plan file (or --timeline FILE --plans ..., or --mission ID)",
                file=sys.stderr,
            )
            return EXIT_BAD_INPUT
        doc = read_json_file(args.plan, "plan", PlanFileError)
        paths = write_plan_figures(doc, args.output, times=args.times, agents=args.agents)
        if args.telemetry is not None:
            paths.append(
                write_telemetry_overlay(
                    doc,
                    args.telemetry,
                    args.output / "flight.png",
                    start_time_unix_s=args.start_time,
                )
            )
    except FleetError as e:
        for r in e.reasons:
            print(f"fleet: {r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except TelemetryFormatError as e:
        print(f"fleet: --telemetry: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:
        print(f"fleet: {e.filename or args.output}: {e.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as e:
        print(f"fleet: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not args.quiet:
        for path in paths:
            print(f"wrote {path}")
    return EXIT_OK
