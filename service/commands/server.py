"""``fleet serve`` (the mission server) and ``fleet openapi`` (its exported OpenAPI document).

Every field of :class:`service.settings.Settings` is a flag of ``fleet serve``; a flag given on
the command line wins over its ``FLEET_*`` variable, which wins over the default.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

if TYPE_CHECKING:  # imported inside the commands at run time, keeping `fleet --help` light
    from service.settings import Settings

_SERVE_EPILOG = """\
Every flag can also be set by its environment variable (shown in brackets); a flag wins.
Writes need 'Authorization: Bearer <token>'. With no --token and no --token-file, the token is
read from <data dir>/token, or generated there (mode 0600) and printed once on first start.
"""


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _add_settings_flags(parser: argparse.ArgumentParser) -> None:
    from service.settings import Settings

    for name, field in Settings.model_fields.items():
        env = f"FLEET_{name.upper()}"
        default = "none" if field.default is None else field.default
        if name == "token":
            default = "none: token file or generated"
        if name == "open_reads":
            default = "open on a loopback host, closed otherwise"
        help_text = f"{field.description} [{env}; default: {default}]"
        if field.annotation is bool:
            parser.add_argument(
                _flag(name),
                dest=name,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=help_text,
            )
            continue
        choices = None
        if name == "log_level":
            choices = ["critical", "error", "warning", "info", "debug"]
        parser.add_argument(
            _flag(name),
            dest=name,
            default=None,
            metavar=name.upper(),
            choices=choices,
            help=help_text,
        )


def settings_from_args(args: argparse.Namespace) -> Settings:
    """Settings from the environment, overridden by the flags that were given."""
    from service.settings import Settings

    given = {
        name: getattr(args, name)
        for name in Settings.model_fields
        if getattr(args, name, None) is not None
    }
    return Settings(**given)


FD_RESERVE = 64
"""File descriptors kept free of client connections (the store, Zenoh, logs), descriptors."""

LISTEN_BACKLOG = 128
"""Connections the kernel queues before the server accepts them; also how many the event loop
accepts at once before the connection cap can close any, so the open-files check counts it."""


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments of ``uvicorn.run`` for these settings: the bind address, the keep-alive
    timeout, the connection cap (``limit_concurrency``) and the h11 protocol with the header
    and body read deadlines (:func:`service.api.http_server.limited_protocol`)."""
    from service.api.http_server import limited_protocol

    return {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "server_header": False,
        "timeout_graceful_shutdown": 5,
        "timeout_keep_alive": settings.keep_alive_timeout_s,
        "backlog": LISTEN_BACKLOG,
        # uvicorn's own cap answers a request 503 once this many connections or requests are
        # open; the protocol refuses the connection beyond it outright (its socket freed)
        "limit_concurrency": settings.max_connections + 1,
        "http": limited_protocol(
            settings.header_timeout_s, settings.body_timeout_s, settings.max_connections
        ),
    }


def _open_files_problem(max_connections: int) -> str | None:
    """Why max_connections cannot be held under this process's open-files limit, or None."""
    import resource

    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    extra = FD_RESERVE + LISTEN_BACKLOG
    if soft == resource.RLIM_INFINITY or max_connections + extra <= soft:
        return None
    return (
        f"--max-connections {max_connections} plus {extra} descriptors (the store, and "
        f"connections accepted at once) exceeds the open-files limit of {soft} (ulimit -n): "
        f"lower --max-connections to at most {max(soft - extra, 1)} or raise the limit"
    )


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.settings import ensure_token

    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        for err in exc.errors():
            where = ".".join(str(p) for p in err["loc"]) or "settings"
            print(f"fleet serve: {_flag(where)}: {err['msg']}", file=sys.stderr)
        return 2
    problem = _open_files_problem(settings.max_connections)
    if problem is not None:
        print(f"fleet serve: {problem}", file=sys.stderr)
        return 2
    try:
        source = ensure_token(settings)
    except (OSError, ValueError) as exc:
        print(f"fleet serve: token: {exc}", file=sys.stderr)
        return 2
    if source.origin == "generated":
        print(
            f"fleet serve: generated an API token (stored in {source.path}); writes need\n"
            f"  Authorization: Bearer {source.token}",
            flush=True,
        )
    if not settings.loopback_only:
        reads = (
            "reads need no token (--open-reads): anyone who reaches it can read every mission"
            if settings.open_reads
            else "reads need the token too"
        )
        print(
            f"fleet serve: listening on {settings.host}, reachable from other machines; {reads}",
            file=sys.stderr,
        )
    from service.distribution import DistributionError, publisher_from_args
    from service.zenoh_security import SecurityError

    try:  # the Zenoh router, maps and the checker
        publisher = publisher_from_args(
            args,
            settings.data_dir,
            settings.db_path,
            stop_lead_s=settings.stop_lead_s,
            reaction_lead_s=settings.reaction_lead_s,
        )
    except (DistributionError, SecurityError) as exc:
        print(f"fleet serve: {exc}", file=sys.stderr)
        return 2
    app = create_app(settings, publisher=publisher)
    try:
        uvicorn.run(app, **uvicorn_options(settings))
    finally:
        if publisher is not None:
            publisher.close()
    return 0


def openapi_document() -> dict[str, Any]:
    """The mission server's OpenAPI document, generated from the app (no I/O)."""
    from service.api.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:  # never opened: create_app does no I/O
        return create_app(Settings(data_dir=Path(tmp), token=None, token_file=None)).openapi()


def openapi_text() -> str:
    """The OpenAPI document as committed in ``openapi/openapi.json`` (sorted, indented)."""
    return json.dumps(openapi_document(), indent=2, sort_keys=True) + "\n"


def _openapi(args: argparse.Namespace) -> int:
    text = openapi_text()
    if args.output in (None, "-"):
        sys.stdout.write(text)
        return 0
    out = Path(args.output)
    if args.check:
        if not out.is_file() or out.read_text(encoding="utf-8") != text:
            print(f"fleet openapi: {out} differs from the app; regenerate it", file=sys.stderr)
            return 1
        return 0
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"fleet openapi: wrote {out}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``serve`` and ``openapi`` to the ``fleet`` parser."""
    serve = sub.add_parser(
        "serve",
        help="run the mission server (REST API, SQLite store)",
        description="Run the mission server: REST API over HTTP, missions in SQLite (WAL).",
        epilog=_SERVE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_settings_flags(serve)
    from service.commands.common import add_zenoh_flags

    add_zenoh_flags(serve)
    serve.set_defaults(func=_serve)

    spec = sub.add_parser(
        "openapi",
        help="print or write the mission server's OpenAPI document",
        description="Generate the OpenAPI document from the app (as in openapi/openapi.json).",
    )
    spec.add_argument(
        "-o", "--output", default=None, help="file to write (default: print to stdout)"
    )
    spec.add_argument(
        "--check", action="store_true", help="exit 1 if --output differs instead of writing it"
    )
    spec.set_defaults(func=_openapi)
