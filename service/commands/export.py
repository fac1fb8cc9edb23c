"""``fleet export PLAN --format skyc|crazyswarm2|qgc -o OUT``: a certified plan for the stacks
swarms already fly (:mod:`service.export`, docs/export.md).

The plan is certified again first (a plan file is never trusted for what it states).  Every
export prints its proven fit error bound; ``qgc`` also prints what a waypoint mission loses.

Exit status: 0 written, 2 bad input or a fit that cannot meet its bound (one line per reason).
"""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from pathlib import Path

from service.commands import common

EXIT_OK = 0
EXIT_BAD_INPUT = 2
DEFAULT_FRACTION = 0.1
"""The fit error bound allowed by default: this fraction of the plan's tracking budget."""
DEFAULT_FLOOR_M = 0.001
"""... or this, m, when the plan's budget is 0 (a 2-D point-mass plan)."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``export`` to the ``fleet`` parser."""
    p = sub.add_parser(
        "export",
        help="export a certified plan to Skybrush (.skyc), Crazyswarm2 (CSV) or QGC (.plan)",
        description=(
            "Fit every drone's certified motion by Hermite pieces whose error is proven below "
            "--max-fit-error-m, and write it for Skybrush (a .skyc show), Crazyswarm2 (one "
            "uav_trajectories CSV per drone, at most 31 pieces) or QGroundControl (one .plan "
            "per drone: waypoints at the phase corners; it does not keep the certified "
            "timing).  docs/export.md."
        ),
    )
    p.add_argument("plan", help="the plan file (fleet plan -o), or an http(s) URL of one")
    p.add_argument(
        "--format", required=True, choices=("skyc", "crazyswarm2", "qgc"), help="what to write"
    )
    p.add_argument(
        "-o",
        "--output",
        required=True,
        help="the .skyc file (skyc), or the directory of per-drone files (crazyswarm2, qgc)",
    )
    p.add_argument(
        "--max-fit-error-m",
        type=float,
        default=None,
        help="the largest proven fit error allowed, m (default: 0.1 x the plan's tracking "
        "budget, or 1 mm when it is 0)",
    )
    p.add_argument(
        "--altitude-m",
        type=float,
        default=None,
        help="a 2-D plan's flight altitude, m (required for 2-D plans)",
    )
    p.add_argument(
        "--origin",
        type=float,
        nargs="+",
        metavar="DEG",
        default=None,
        help="LAT LON [ALT]: the plan frame's origin on Earth (deg, deg, m AMSL): an outdoor "
        "Skybrush show, and required for qgc (the vehicle's home)",
    )
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    """Run ``fleet export``; returns the exit status."""
    from service.distribution import motion_map_of
    from service.export import (
        CRAZYFLIE_PIECES,
        QGC_TIMING_NOTE,
        ROUNDING_M,
        ExportError,
        crazyswarm_csv,
        fit_swarm,
        kinematic_peaks,
        qgc_plan,
        skyc_documents,
    )
    from service.pipeline import certify_document

    try:
        doc = common.load_plan(args.plan)
        X = common.reference_positions(doc)
    except (OSError, ValueError) as exc:
        print(f"fleet export: {args.plan}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    cert = certify_document(doc)
    if not cert.ok:
        for v in cert.violations:
            print(f"fleet export: not certified: {v.message()}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.origin is not None and len(args.origin) not in (2, 3):
        print("fleet export: --origin: give LAT LON [ALT]", file=sys.stderr)
        return EXIT_BAD_INPUT
    origin = None if args.origin is None else tuple(args.origin)
    budget = (
        doc.leaders.follower_budget_m
        if doc.leaders is not None
        else float(doc.scenario.limits.tracking_error_m or 0.0)
    )
    tol = args.max_fit_error_m
    if tol is None:
        tol = DEFAULT_FRACTION * budget if budget > 0 else DEFAULT_FLOOR_M
    m = motion_map_of(doc)
    ids = [f"a{i:02d}" for i in range(len(X))]
    out = Path(args.output)
    try:
        if args.format == "qgc":
            if origin is None:
                raise ExportError("--origin LAT LON [ALT]: a QGC mission is flown on the globe")
            if m.dim == 2 and args.altitude_m is None:
                raise ExportError("--altitude-m: a 2-D plan needs the altitude to fly it at (m)")
            out.mkdir(parents=True, exist_ok=True)
            for i, name in enumerate(ids):
                mission = qgc_plan(doc, m, X[i], origin, args.altitude_m)
                (out / f"{name}.plan").write_text(json.dumps(mission, indent=2) + "\n")
            print(f"fleet export: {len(ids)} QGC plans in {out}")
            print(f"fleet export: NOTE: {QGC_TIMING_NOTE}")
            return EXIT_OK
        order = 3 if args.format == "skyc" else 5
        fit = fit_swarm(
            m,
            X,
            tolerance_m=tol,
            order=order,
            max_pieces=CRAZYFLIE_PIECES if args.format == "crazyswarm2" else None,
            altitude_m=args.altitude_m,
        )
    except ExportError as exc:
        print(f"fleet export: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.format == "skyc":
        files = skyc_documents(doc, fit, ids, origin=origin)
        out.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
            for name, obj in files.items():
                z.writestr(name, json.dumps(obj, separators=(",", ":")))
        bound = fit.error_bound_m + ROUNDING_M
        peaks = kinematic_peaks(fit)
        print(
            f"fleet export: {out}: {len(ids)} drones, {fit.pieces} cubic Bezier pieces each; "
            f"fit error proven <= {bound * 1e3:.4g} mm (allowed {tol * 1e3:.4g} mm); peaks "
            f"{peaks['speed_xy']:.3g} m/s horizontal, {peaks['speed_z']:.3g} m/s vertical, "
            f"{peaks['acceleration']:.3g} m/s^2"
        )
        return EXIT_OK
    out.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(ids):
        (out / f"{name}.csv").write_text(crazyswarm_csv(fit, i))
    print(
        f"fleet export: {len(ids)} Crazyswarm2 trajectories in {out}, {fit.pieces} pieces each "
        f"(at most {CRAZYFLIE_PIECES}); fit error proven <= {fit.error_bound_m * 1e3:.4g} mm "
        f"(allowed {tol * 1e3:.4g} mm)"
    )
    return EXIT_OK
