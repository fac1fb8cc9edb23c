"""``fleet router``: a bare pure-Python Zenoh router, for fleets that span machines (the server
then runs with ``--zenoh-connect``), or one router per site meshed with the others.

Secured like the server's own router by default: mutual TLS under the fleet CA of its
``--data-dir`` and the ACL of the identities enrolled there (``fleet enroll``, including the
server's own: ``fleet enroll server``).  ``--insecure-zenoh`` hosts a plain loopback router.

**A site router** (``--zenoh-credentials DIR``) is a second router meshed with the fleet's first
one (the server's hosted router or a hub ``fleet router``): it connects to it (``--connect``,
repeatable) over mutual TLS as the router identity ``fleet enroll router NAME --listen
tls/HOST:PORT`` issued on the hub, and listens for its own site's clients with the listening
certificate that enrollment wrote into DIR (:data:`service.zenoh_security.ROUTER_CERT_FILE`,
whose names are the ``--listen`` hosts).  It holds no CA key: its ACL is built from the roster
copied into DIR (:data:`service.zenoh_security.ROSTER_FILE`, as of the enrollment, read by
:func:`service.zenoh_security.read_roster`) plus :data:`service.zenoh_security.ROUTER_NAME`,
the common name of every fleet router's listening certificate, so that the router it connects
to has the server's rights on this one, as this one has on it (role router).  See
docs/deployment.md.

Exit status: 0 when stopped (SIGTERM, Ctrl-C), 2 when the router could not listen or its
credentials do not fit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.commands import common


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``router`` to the ``fleet`` parser."""
    r = sub.add_parser(
        "router",
        help="host a bare Zenoh router (for fleets across machines, one per site)",
        description="Host a pure-Python Zenoh router (multicast scouting off) until stopped; "
        "with --connect and --zenoh-credentials, a site router meshed with the fleet's first "
        "router (docs/deployment.md).",
    )
    r.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; default {common.DEFAULT_ROUTER}, or "
        f"{common.INSECURE_ROUTER} with --insecure-zenoh); a site router's listening "
        "certificate must name each host",
    )
    r.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="another fleet router to mesh with (repeatable), e.g. tls/10.0.1.1:7447; retried "
        "until it answers; needs --zenoh-credentials (or --insecure-zenoh on loopback)",
    )
    r.add_argument(
        "--zenoh-credentials",
        default=None,
        metavar="DIR",
        help="a site router's identity: the directory 'fleet enroll router NAME --listen "
        "tls/HOST:PORT' wrote on the hub (ca.pem, cert.pem, key.pem, router.pem, router.key, "
        "enrolled.json); replaces --data-dir",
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


class RouterCredentialsError(ValueError):
    """A site router's credentials directory does not fit; the message names it and the fix."""


def site_router_entries(
    credentials_dir: Path, fleet: str, listen: list[str], connect: list[str]
) -> tuple[dict[str, str], str, int]:
    """The Zenoh config entries (key -> JSON5 value) of a site router: mutual TLS under the
    fleet CA of credentials_dir (listening with its router certificate, connecting with its
    router identity), the connect endpoints and the ACL of the roster copied there plus the
    upstream router (:data:`service.zenoh_security.ROUTER_NAME`, role router).

    Returns (entries, the router identity's name, how many identities the ACL holds).
    Raises :class:`RouterCredentialsError` (or the credentials' ``CredentialsError``) naming
    the missing file, a listen host the certificate does not name, or an identity that is not
    a router, with the fix.
    """
    from firmware_sim.zenoh_tls import ZenohCredentials, endpoint_host
    from service.zenoh_security import (
        ROSTER_FILE,
        ROUTER_CERT_FILE,
        ROUTER_KEY_FILE,
        ROUTER_NAME,
        WILDCARD_HOSTS,
        Identity,
        SecurityError,
        build_acl,
        certificate_names,
        read_roster,
    )

    creds = ZenohCredentials.from_dir(credentials_dir)
    about = creds.identity()
    name = str(about.get("name") or "?")
    if about.get("role") != "router":
        raise RouterCredentialsError(
            f"--zenoh-credentials: {str(credentials_dir)!r} holds the identity {name!r} of role "
            f"{about.get('role')!r}, not a router; on the hub: fleet enroll router NAME "
            "--listen tls/HOST:PORT"
        )
    d = Path(credentials_dir)
    cert, key = d / ROUTER_CERT_FILE, d / ROUTER_KEY_FILE
    if not (cert.is_file() and key.is_file()):
        raise RouterCredentialsError(
            f"--zenoh-credentials: no listening certificate ({ROUTER_CERT_FILE}, "
            f"{ROUTER_KEY_FILE}) in {str(d)!r}; enroll the router with the endpoints it listens "
            f"on: fleet enroll router {name} --listen tls/HOST:PORT"
        )
    names = certificate_names(cert)
    missing = [
        e
        for e in listen
        if endpoint_host(e) not in names and endpoint_host(e) not in WILDCARD_HOSTS
    ]
    if missing:
        raise RouterCredentialsError(
            f"--listen: {missing} not named by the router's certificate (it names "
            f"{sorted(names)}), so clients would refuse it; enroll it again on the hub with "
            f"these endpoints: fleet enroll router {name} "
            + " ".join(f"--listen {e}" for e in listen)
        )
    try:
        copied = read_roster(d / ROSTER_FILE)
    except SecurityError:
        raise RouterCredentialsError(
            f"--zenoh-credentials: {ROSTER_FILE} in {str(d)!r} is missing or cannot be read; "
            f"copy the hub's <data dir>/zenoh/{ROSTER_FILE} there, or enroll this router "
            "again on the hub (fleet enroll router NAME --listen tls/HOST:PORT)"
        ) from None
    roster = [i for i in copied if i.name != ROUTER_NAME]
    roster.append(Identity(ROUTER_NAME, "router"))
    tls = {
        "root_ca_certificate": str(creds.ca_certificate),
        "listen_certificate": str(cert),
        "listen_private_key": str(key),
        "connect_certificate": str(creds.certificate),
        "connect_private_key": str(creds.private_key),
        "enable_mtls": True,
    }
    entries = {
        "transport/link/tls": json.dumps(tls),
        "access_control": json.dumps(build_acl(fleet, roster)),
    }
    if connect:
        entries["connect/endpoints"] = json.dumps(list(connect))
    return entries, name, len(roster)


def cmd_router(args: argparse.Namespace) -> int:
    """Run ``fleet router``: host a pure-Python Zenoh router until SIGTERM or Ctrl-C."""
    import os

    common.setup_logging(args.log_level)
    default = common.INSECURE_ROUTER if args.insecure_zenoh else common.DEFAULT_ROUTER
    listen = list(args.listen) if args.listen else [default]
    connect = list(args.connect or [])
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
    try:
        security: dict[str, str] | None = None
        if args.insecure_zenoh:
            if args.zenoh_credentials:
                raise CredentialsError(
                    "--insecure-zenoh and --zenoh-credentials: give one (a site router's "
                    "credentials for the fleet's TLS bus, or --insecure-zenoh on loopback)"
                )
            check_insecure_endpoints(listen, "--listen")
            check_insecure_endpoints(connect, "--connect")
            print(f"fleet router: WARNING: {INSECURE_WARNING}", file=sys.stderr, flush=True)
            security = {"connect/endpoints": json.dumps(connect)} if connect else None
        elif args.zenoh_credentials:
            if args.data_dir is not None:
                raise CredentialsError(
                    "--data-dir and --zenoh-credentials: give one (--data-dir: a hub router "
                    "holding the fleet CA; --zenoh-credentials: a site router enrolled on the "
                    "hub)"
                )
            check_tls_endpoints(listen, "--listen")
            check_tls_endpoints(connect, "--connect")
            security, name, n = site_router_entries(
                Path(args.zenoh_credentials), fleet, listen, connect
            )
            print(
                f"fleet router: site router {name}: mutual TLS, ACL of {n} identities "
                f"(fleet {fleet}), meshed with {','.join(connect) or 'no router yet'}",
                file=sys.stderr,
                flush=True,
            )
        else:
            if connect:
                raise CredentialsError(
                    "--connect: a router meshing with another one proves itself with a router "
                    "identity; on the hub: fleet enroll router NAME --listen tls/HOST:PORT, "
                    "then pass --zenoh-credentials <that directory> (instead of --data-dir)"
                )
            check_tls_endpoints(listen, "--listen")
            pki = FleetPki(data_dir)
            security = pki.router_entries(fleet, listen)
            print(
                f"fleet router: mutual TLS, ACL of {len(pki.roster())} enrolled identities "
                f"(fleet {fleet}, {data_dir})",
                file=sys.stderr,
                flush=True,
            )
        stop = common.stop_on_signals()
        session = open_router(listen, security)
    except (DistributionError, SecurityError, CredentialsError, RouterCredentialsError) as exc:
        print(f"fleet router: {exc}", file=sys.stderr)
        return 2
    print(f"fleet router: listening on {','.join(listen)}", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
