"""``fleet plot``: the paper's figures for a plan, and flown telemetry over it (PNG files).

Exit status: 0 written, 2 bad input (one line per reason, never a traceback).  matplotlib is
imported only when the command runs (:mod:`service.plots`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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
            "--telemetry, also flight.png: the flown positions over the plan."
        ),
    )
    p.add_argument("plan", type=Path, help="plan JSON written by `fleet plan`")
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


def cmd_plot(args: argparse.Namespace) -> int:
    """``fleet plot``."""
    from service.commands.common import read_json_file
    from service.flight_trace import TelemetryFormatError
    from service.plots import write_plan_figures, write_telemetry_overlay

    try:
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
