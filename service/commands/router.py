"""``fleet router``: a bare pure-Python Zenoh router, for fleets that span machines (the server
then runs with ``--zenoh-connect``).

Secured like the server's own router by default: mutual TLS under the fleet CA of its
``--data-dir`` and the ACL of the identities enrolled there (``fleet enroll``, including the
server's own: ``fleet enroll server``).  ``--insecure-zenoh`` hosts a plain loopback router.

Exit status: 0 when stopped (SIGTERM, Ctrl-C), 2 when the router could not listen.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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
        help=f"endpoint to listen on (repeatable; default {common.DEFAULT_ROUTER}, or "
        f"{common.INSECURE_ROUTER} with --insecure-zenoh)",
    )
    r.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="where the fleet CA, the router's certificate and the enrolled roster live "
        "[FLEET_DATA_DIR; default fleet-data]",
    )
    r.add_argument("--fleet", default=None, help="fleet name [FLEET_FLEET; default: default]")
    r.add_argument(
        "--insecure-zenoh",
        action="store_true",
        help="plain TCP, no authentication, no ACL: development on loopback only",
    )
    common.add_log_level_flag(r)
    r.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    """Run ``fleet router``: host a pure-Python Zenoh router until SIGTERM or Ctrl-C."""
    import os

    common.setup_logging(args.log_level)
    default = common.INSECURE_ROUTER if args.insecure_zenoh else common.DEFAULT_ROUTER
    listen = list(args.listen) if args.listen else [default]
    from firmware_sim.zenoh_tls import (
        INSECURE_WARNING,
        CredentialsError,
        check_insecure_endpoints,
        check_tls_endpoints,
    )
    from service.distribution import DistributionError, open_router
    from service.zenoh_security import FleetPki, SecurityError

    fleet = args.fleet or os.environ.get("FLEET_FLEET") or "default"
    data_dir = args.data_dir or Path(os.environ.get("FLEET_DATA_DIR") or "fleet-data")
    stop = common.stop_on_signals()
    try:
        security = None
        if args.insecure_zenoh:
            check_insecure_endpoints(listen, "--listen")
            print(f"fleet router: WARNING: {INSECURE_WARNING}", file=sys.stderr, flush=True)
        else:
            check_tls_endpoints(listen, "--listen")
            pki = FleetPki(data_dir)
            security = pki.router_entries(fleet, listen)
            print(
                f"fleet router: mutual TLS, ACL of {len(pki.roster())} enrolled identities "
                f"(fleet {fleet}, {data_dir})",
                file=sys.stderr,
                flush=True,
            )
        session = open_router(listen, security)
    except (DistributionError, SecurityError, CredentialsError) as exc:
        print(f"fleet router: {exc}", file=sys.stderr)
        return 2
    print(f"fleet router: listening on {','.join(listen)}", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
