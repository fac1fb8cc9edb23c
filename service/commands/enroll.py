"""``fleet enroll``: issue a fleet identity's Zenoh credentials under the server's fleet CA.

The server's router admits only clients with a certificate of the fleet CA (mutual TLS), and its
access-control list says what each may do (:mod:`service.zenoh_security`).  ``fleet enroll``
runs where the server's data dir is, makes the CA on first use (as ``fleet serve`` does), writes
one credentials directory per identity (``ca.pem``, ``cert.pem``, ``key.pem`` mode 0600) and adds
the identity to the roster the ACL is built from.  Copy a directory to its vehicle or computer
and pass it as ``--zenoh-credentials``.  The router reads the roster when it starts: restart
``fleet serve`` (or ``fleet router``) after enrolling; missions survive the restart.

Exit status: 0 done, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

_EPILOG = """\
examples:
  fleet enroll agent a00 a01 a02 a03          one identity per agent (agent-a00, ...)
  fleet enroll agent --count 16               a00 ... a15
  fleet enroll agent --group rack1 a04 a05    one identity for a process hosting a04 and a05
  fleet enroll checker                        fleet monitor, a demo's recorder
  fleet enroll server                         the server, when it connects to a 'fleet router'
  fleet enroll router site2 --listen tls/10.0.2.1:7447
                                              a site router meshed with this one: its
                                              identity, listening certificate and the roster
  fleet enroll list                           what is enrolled
then: fleet agent --zenoh-credentials <the printed directory> --router tls/<server>:7447 ...
"""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``enroll`` to the ``fleet`` parser."""
    e = sub.add_parser(
        "enroll",
        help="issue Zenoh credentials (mutual TLS) to an agent, checker or server",
        description=(
            "Issue a fleet identity's credentials under the fleet CA in the server's data dir "
            "and add it to the router's access-control list (read when the router starts)."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    e.add_argument(
        "role", choices=["agent", "checker", "server", "router", "list"], help="what to enroll"
    )
    e.add_argument(
        "agents",
        nargs="*",
        metavar="AGENT_ID",
        help="agent ids (role agent), e.g. a03; or the identity's name (checker or router, "
        "default the role's name)",
    )
    e.add_argument(
        "--count",
        type=int,
        default=None,
        metavar="N",
        help="agent: enroll a00 ... a(N-1), the ids fleet agent and fleet bridge use by plan index",
    )
    e.add_argument(
        "--group",
        default=None,
        metavar="NAME",
        help="agent: one identity NAME for all the ids given (a process hosting several agents)",
    )
    e.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="the server's data dir [FLEET_DATA_DIR; default fleet-data]",
    )
    e.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the credentials here (one identity only; default "
        "<data dir>/zenoh/credentials/<name>)",
    )
    e.add_argument(
        "--fleet", default=None, help="fleet name, noted in the credentials [FLEET_FLEET]"
    )
    e.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="router: the endpoints the site router will listen on (repeatable, tls/HOST:PORT); "
        "also writes its listening certificate naming these hosts (router.pem, router.key) and "
        "a copy of the roster (enrolled.json) into its credentials, for fleet router "
        "--zenoh-credentials (docs/deployment.md)",
    )
    e.set_defaults(func=cmd_enroll)


def _identities(args: argparse.Namespace) -> list:
    from service.zenoh_security import SERVER_NAME, Identity, agent_identity_name

    if args.role == "server":
        return [Identity(SERVER_NAME, "server")]
    if args.role in ("checker", "router"):
        names = args.agents or [args.role]
        return [Identity(n, args.role) for n in names]
    ids = list(args.agents)
    if args.count is not None:
        if args.count < 1:
            raise ValueError(f"--count: must be >= 1, got {args.count}")
        from service.distribution import mission_agent_ids

        ids += mission_agent_ids(args.count)
    if not ids:
        raise ValueError("agent: give agent ids (fleet enroll agent a00 a01) or --count N")
    if args.group:
        return [Identity(args.group, "agent", tuple(dict.fromkeys(ids)))]
    return [Identity(agent_identity_name(a), "agent", (a,)) for a in dict.fromkeys(ids)]


def _check_site_listen(listen: list[str]) -> list[str]:
    """The hosts of a site router's ``--listen`` endpoints; raises ValueError naming the flag
    and the fix for a plain endpoint or only wildcard hosts."""
    from firmware_sim.zenoh_tls import check_tls_endpoints, endpoint_host
    from service.zenoh_security import WILDCARD_HOSTS

    check_tls_endpoints(listen, "--listen")
    hosts = [endpoint_host(e) for e in listen]
    if all(h in WILDCARD_HOSTS for h in hosts):
        raise ValueError(
            f"--listen: {listen} names no host a client can check the router against; add the "
            "address the clients connect to, e.g. --listen tls/10.0.2.1:7447"
        )
    return hosts


def cmd_enroll(args: argparse.Namespace) -> int:
    """Run ``fleet enroll``."""
    import os

    from service.zenoh_security import FleetPki, SecurityError

    data_dir = args.data_dir or Path(os.environ.get("FLEET_DATA_DIR") or "fleet-data")
    fleet = args.fleet or os.environ.get("FLEET_FLEET") or None
    pki = FleetPki(data_dir)
    try:
        if args.role == "list":
            roster = pki.roster()
            for ident in roster:
                agents = f" agents {','.join(ident.agents)}" if ident.agents else ""
                print(f"{ident.name}\t{ident.role}{agents}")
            if not roster:
                print(f"fleet enroll: nothing enrolled in {data_dir}", file=sys.stderr)
            return 0
        identities = _identities(args)
        if args.out is not None and len(identities) != 1:
            raise ValueError(
                f"--out: {len(identities)} identities to write; give one agent id, or --group"
            )
        if args.listen and (args.role != "router" or len(identities) != 1):
            raise ValueError(
                "--listen: only for one router identity (fleet enroll router NAME --listen "
                "tls/HOST:PORT)"
            )
        if args.listen:
            _check_site_listen(list(args.listen))
        outs = pki.enroll_many([(ident, args.out) for ident in identities], fleet=fleet)
        for ident, out in zip(identities, outs, strict=True):
            if args.listen:
                # its listening certificate (naming the --listen hosts) and the roster's copy
                pki.write_site_router_credentials(out, list(args.listen))
            print(f"{ident.name}\t{out}")
    except (SecurityError, ValueError, OSError) as exc:
        print(f"fleet enroll: {exc}", file=sys.stderr)
        return 2
    print(
        f"fleet enroll: {len(identities)} identit{'y' if len(identities) == 1 else 'ies'} "
        f"enrolled in {data_dir}; pass a directory as --zenoh-credentials, and restart fleet "
        "serve (or fleet router) if it is running, for its router to admit them",
        file=sys.stderr,
    )
    return 0
