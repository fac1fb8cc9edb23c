"""The ``fleet`` command line: one entry point, one module per group of subcommands.

Each module in :data:`COMMANDS` exposes ``register(subparsers)``, which adds its subcommands and
sets ``func`` on them; ``func(args) -> int`` is the exit status.  Modules are imported lazily so
that ``fleet agent`` on a small onboard computer never imports the web stack.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, ...]] = {
    "service.commands.planning": ("plan", "sample", "check"),
    "service.commands.server": ("serve", "openapi"),
    "service.commands.plot": ("plot",),
    "service.commands.export": ("export",),
    "service.commands.vehicle": ("vehicle",),
    "service.commands.bridge": ("bridge",),
    "service.commands.agent": ("agent",),
    "service.commands.monitor": ("monitor",),
    "service.commands.router": ("router",),
    "service.commands.enroll": ("enroll",),
    "service.commands.demo": ("demo",),
    "service.commands.calibrate": ("calibrate",),
}
"""Modules that register subcommands, with the subcommands each registers, in the order they
appear in ``fleet --help``."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``fleet`` argument parser.

    only: a subcommand's name; when given, only the module that registers it is imported (so
    ``fleet agent`` on an onboard computer never imports the web stack or its settings).
    """
    parser = argparse.ArgumentParser(
        prog="fleet",
        description=(
            "Continuum Fleet: plan one motion map x_i(t) = Q(t) X_i + D(t) for a whole swarm, "
            "prove it safe, publish it, and fly it."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, commands in COMMANDS.items():
        if only is None or only in commands:
            importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``fleet``; returns the exit status (also used as the console script)."""
    argv = sys.argv[1:] if argv is None else argv
    known = {c for cmds in COMMANDS.values() for c in cmds}
    parser = build_parser(argv[0] if argv and argv[0] in known else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
