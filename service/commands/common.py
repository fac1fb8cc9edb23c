"""What several ``fleet`` subcommands share: flags, logging, signals, and reading a plan or key.

Every command module imports from here and from no other command module, so commands stay
independent of each other.  Only the standard library is imported at the top: ``fleet agent``
and ``fleet bridge`` run on onboard computers, and their imports stay light (numpy, zenoh and
cryptography are imported by the functions that need them).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from service.errors import FleetError
    from service.schemas.plan import PlanDocument

DEFAULT_ROUTER = "tls/127.0.0.1:7447"
"""The Zenoh router endpoint a fleet process connects to (or listens on) unless told otherwise:
the fleet's bus is mutual TLS by default."""
INSECURE_ROUTER = "tcp/127.0.0.1:7447"
"""The default endpoint with ``--insecure-zenoh`` (plain TCP, loopback only)."""

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")
"""The values ``--log-level`` accepts."""


def add_log_level_flag(parser: argparse.ArgumentParser) -> None:
    """Add ``--log-level`` (default info) to a subcommand's parser."""
    parser.add_argument("--log-level", default="info", choices=list(LOG_LEVELS))


def add_link_flags(parser: argparse.ArgumentParser) -> None:
    """Add the flags of a process that joins a fleet as a Zenoh client: ``--router``,
    ``--fleet``, ``--connect-timeout-s`` and ``--log-level``; :func:`router_endpoints` reads
    ``--router``."""
    parser.add_argument(
        "--router",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ROUTER})",
    )
    parser.add_argument("--fleet", default="default", help="fleet name (default: default)")
    parser.add_argument(
        "--connect-timeout-s",
        type=float,
        default=10.0,
        help="keep retrying the router for this long, s (default 10)",
    )
    add_identity_flags(parser)
    add_log_level_flag(parser)


def add_identity_flags(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-credentials`` and ``--insecure-zenoh`` (how a client proves who it is to
    the fleet's router); :func:`zenoh_credentials` reads them."""
    parser.add_argument(
        "--zenoh-credentials",
        default=None,
        metavar="DIR",
        help="this process's fleet identity: the directory 'fleet enroll' wrote (ca.pem, "
        "cert.pem, key.pem) [FLEET_ZENOH_CREDENTIALS]; required unless --insecure-zenoh",
    )
    parser.add_argument(
        "--insecure-zenoh",
        action="store_true",
        help=f"plain TCP without authentication, for development on loopback only (default "
        f"router then {INSECURE_ROUTER}); prints a warning",
    )


def router_endpoints(args: argparse.Namespace) -> list[str]:
    """The ``--router`` endpoints given, or the default router (TLS, or plain TCP with
    ``--insecure-zenoh``)."""
    if args.router:
        return list(args.router)
    return [INSECURE_ROUTER if getattr(args, "insecure_zenoh", False) else DEFAULT_ROUTER]


def zenoh_credentials(args: argparse.Namespace) -> Any | None:
    """The :class:`firmware_sim.zenoh_tls.ZenohCredentials` of ``--zenoh-credentials`` (or
    ``FLEET_ZENOH_CREDENTIALS``), or None with ``--insecure-zenoh``.

    Raises :class:`firmware_sim.zenoh_tls.CredentialsError` (a ValueError) naming the fix when
    neither is given, or both.
    """
    import os

    from firmware_sim.zenoh_tls import CredentialsError, ZenohCredentials

    given = getattr(args, "zenoh_credentials", None) or os.environ.get("FLEET_ZENOH_CREDENTIALS")
    if getattr(args, "insecure_zenoh", False):
        if getattr(args, "zenoh_credentials", None):
            raise CredentialsError(
                "--insecure-zenoh and --zenoh-credentials: give one (credentials for the "
                "fleet's TLS bus, or --insecure-zenoh for a development bus on loopback)"
            )
        return None
    if not given:
        raise CredentialsError(
            "--zenoh-credentials: the fleet's Zenoh bus is authenticated; pass the directory "
            "'fleet enroll' wrote for this process (on the server: fleet enroll agent a03), or "
            "--insecure-zenoh for a development bus on loopback"
        )
    return ZenohCredentials.from_dir(given)


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh flags to ``fleet serve`` (router, external routers, fleet, checker)."""
    g = parser.add_argument_group("zenoh (map distribution and the telemetry checker)")
    g.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint the hosted router listens on (repeatable) [FLEET_ZENOH_LISTEN, "
        f"comma-separated; default {DEFAULT_ROUTER}]",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="connect to these external routers instead of hosting one (repeatable) "
        "[FLEET_ZENOH_CONNECT]",
    )
    g.add_argument(
        "--insecure-zenoh",
        action="store_true",
        default=None,
        help="host a plain TCP router without authentication or access control, for "
        "development on loopback only (prints a warning) [FLEET_ZENOH_INSECURE=1; default: "
        "mutual TLS under the fleet CA in <data dir>/zenoh, ACL from fleet enroll]",
    )
    g.add_argument(
        "--zenoh-credentials",
        default=None,
        metavar="DIR",
        help="the server's identity (fleet enroll server) for --zenoh-connect to a secured "
        "fleet router [FLEET_ZENOH_CREDENTIALS]",
    )
    g.add_argument("--fleet", default=None, help="fleet name [FLEET_FLEET; default: default]")
    g.add_argument(
        "--no-zenoh",
        action="store_true",
        help="publish nothing (start and abort only change the stored state)",
    )
    g.add_argument(
        "--no-checker",
        action="store_true",
        help="do not run the telemetry checker (no GET /missions/{id}/report)",
    )


def setup_logging(level: str) -> None:
    """Log to stderr at level (one of :data:`LOG_LEVELS`), with time and logger name."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def stop_on_signals() -> threading.Event:
    """An event that SIGTERM and SIGINT (Ctrl-C) set, for a loop to stop at cleanly."""
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def open_fleet_session(
    command: str, router: list[str], connect_timeout_s: float, *, args: argparse.Namespace
) -> Any | None:
    """A Zenoh client session on the first reachable router (retried for connect_timeout_s,
    s) with the identity of args (:func:`zenoh_credentials`), or None after printing why on
    stderr as ``command`` (e.g. ``fleet agent``).  With ``--insecure-zenoh`` it warns first."""
    from firmware_sim import zlink
    from firmware_sim.zenoh_tls import INSECURE_WARNING, CredentialsError

    try:
        credentials = zenoh_credentials(args)
    except CredentialsError as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return None
    if credentials is None:
        print(f"{command}: WARNING: {INSECURE_WARNING}", file=sys.stderr, flush=True)
    try:
        return zlink.open_client(router, credentials=credentials, retry_for_s=connect_timeout_s)
    except zlink.LinkError as exc:
        print(f"{command}: {exc}", file=sys.stderr)
        return None


def read_public_key(text_or_path: str) -> Any:
    """An Ed25519 public key from its base64/hex text or from a file holding it."""
    from firmware_sim import wire

    path = Path(text_or_path)
    text = text_or_path
    if len(text_or_path) not in (44, 64) or path.is_file():
        try:
            text = path.read_text().strip()
        except OSError:
            raise wire.WireFormatError(
                f"--public-key: {text_or_path!r} is neither a key nor a readable file; pass "
                "the server's fleet_ed25519.pub or its contents"
            ) from None
    return wire.decode_public_key(text)


def load_plan(source: str) -> PlanDocument:
    """A plan document from a file or an http(s) URL (e.g. ``.../missions/<id>/plan``),
    validated (:func:`service.schemas.plan.parse_plan_document`).

    Raises OSError when it cannot be read, ValueError (PlanFileError naming the field) when it
    is not a plan document.
    """
    from service.schemas.plan import parse_plan_document

    if source.startswith(("http://", "https://")):
        import urllib.request

        with urllib.request.urlopen(source, timeout=10) as resp:
            return parse_plan_document(json.loads(resp.read()))
    return parse_plan_document(json.loads(Path(source).read_text()))


def reference_positions(doc: PlanDocument) -> Any:
    """X_i, m, shape (N, dim), of a plan document.

    Listed positions are read as they are (light: no planner imports on an agent); generated
    ones are regenerated by :func:`service.pipeline.load_plan_document`.
    """
    import numpy as np

    listed = doc.scenario.agents.positions
    if listed:
        X = np.asarray(listed, dtype=float)
        if X.ndim == 2 and X.shape[1] == doc.dim:
            return X
    from service.pipeline import load_plan_document

    return load_plan_document(doc).reference_positions


def read_json_file(path: Path, what: str, error: type[FleetError]) -> Any:
    """Read and decode a JSON file as :func:`service.scenario.parse_scenario_bytes` does (size,
    nesting depth, duplicate keys, finite numbers); raises ``error`` naming the file."""
    import os

    from service.errors import Reason, ScenarioError
    from service.scenario import MAX_SCENARIO_BYTES, parse_scenario_bytes

    try:
        size = os.stat(path).st_size
        if size > MAX_SCENARIO_BYTES:
            raise error(
                Reason(
                    str(path),
                    f"the {what} is {size} bytes, above the {MAX_SCENARIO_BYTES} byte limit",
                )
            )
        data = path.read_bytes()
    except OSError as e:
        raise error(Reason(str(path), f"cannot read the {what}: {e.strerror}")) from None
    try:
        return parse_scenario_bytes(data)
    except ScenarioError as e:
        # a reason about the whole file names the file; one inside it (a duplicated key) both
        raise error(
            [
                Reason(
                    str(path) if r.field == "file" else f"{path}: {r.field}",
                    r.message.replace("the scenario", f"the {what}"),
                    r.fix,
                )
                for r in e.reasons
            ]
        ) from None
