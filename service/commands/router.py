"""``fleet router``: a bare pure-Python Zenoh router, for fleets that span machines (the server
then runs with ``--zenoh-connect``).

Exit status: 0 when stopped (SIGTERM, Ctrl-C), 2 when the router could not listen.
"""

from __future__ import annotations

import argparse
import sys

from service.commands import common


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``router`` to the ``fleet`` parser."""
    r = sub.add_parser(
        "router",
        help="host a bare Zenoh router (for fleets across machines)",
        description="Host a pure-Python Zenoh router (multicast scouting off) until stopped.",
    )
    r.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {common.DEFAULT_ROUTER})",
    )
    common.add_log_level_flag(r)
    r.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    """Run ``fleet router``: host a pure-Python Zenoh router until SIGTERM or Ctrl-C."""
    common.setup_logging(args.log_level)
    listen = list(args.listen) if args.listen else [common.DEFAULT_ROUTER]
    from service.distribution import DistributionError, open_router

    stop = common.stop_on_signals()
    try:
        session = open_router(listen)
    except DistributionError as exc:
        print(f"fleet router: {exc}", file=sys.stderr)
        return 2
    print(f"fleet router: listening on {','.join(listen)}", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
