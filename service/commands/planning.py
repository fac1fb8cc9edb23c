"""``fleet plan``, ``fleet sample`` and ``fleet check``: the planner from the command line.

Exit status: 0 success (a safe plan), 1 a plan that the certificate refuses, 2 bad input.
A user's mistake prints one line per reason, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from service.commands.common import read_json_file
from service.errors import FleetError, PlanFileError, ScenarioError
from service.schemas.plan import CertificateDoc, PlanDocument, parse_plan_document

EXIT_OK = 0
EXIT_UNSAFE = 1
EXIT_BAD_INPUT = 2


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``plan``, ``sample`` and ``check`` to the ``fleet`` parser."""
    p = sub.add_parser(
        "plan",
        help="plan and certify a scenario file",
        description=(
            "Plan a scenario: time every route phase (given durations are kept, missing ones "
            "get the minimum time under the actuator limits), certify the plan for all t, print "
            "a table and write the plan JSON.  Exit 0 when the plan is safe, 1 when the "
            "certificate refuses it (the plan is written only with --write-unsafe), 2 on bad "
            "input."
        ),
    )
    p.add_argument("scenario", type=Path, help="scenario JSON file (see docs/scenario.md)")
    p.add_argument("-o", "--output", type=Path, help="write the plan JSON here")
    p.add_argument("--json", action="store_true", help="print the plan JSON on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.add_argument(
        "--write-unsafe",
        action="store_true",
        help="write the plan even when the certificate refuses it",
    )
    p.add_argument(
        "--auto",
        action="store_true",
        help="search a route even when the scenario gives one, and report both "
        "total times (the automatic plan is the one written)",
    )
    p.add_argument(
        "--blend",
        action="store_true",
        help="fly the route through its corners: one smooth path at minimum time (given "
        "durations are ignored), kept when certified and faster than stopping at every corner "
        "(map version 5)",
    )
    p.add_argument(
        "--budget-s",
        type=float,
        default=60.0,
        help="wall-clock budget of the route search, s (default 60)",
    )
    p.set_defaults(func=cmd_plan)

    s = sub.add_parser(
        "sample",
        help="sample every agent of a plan with the onboard evaluator",
        description=(
            "Evaluate every agent's position, velocity and acceleration with the onboard "
            "evaluator every DT seconds and save numpy arrays t (T,), x, v, a (T, N, dim)."
        ),
    )
    s.add_argument("plan", type=Path, help="plan JSON written by `fleet plan`")
    s.add_argument("--dt", type=float, default=0.01, help="time step, s (default 0.01)")
    s.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("samples.npz"),
        help="output .npz file (default samples.npz)",
    )
    s.set_defaults(func=cmd_sample)

    c = sub.add_parser(
        "check",
        help="re-certify a plan file (catches hand edits)",
        description=(
            "Certify a plan file's motion map again against its scenario, ignoring the "
            "certificate stored in it.  Exit 0 when safe, 1 when not, 2 on a malformed file."
        ),
    )
    c.add_argument("plan", type=Path, help="plan JSON file")
    c.add_argument("--json", action="store_true", help="print the certificate JSON on stdout")
    c.set_defaults(func=cmd_check)


def _fail(e: FleetError) -> int:
    for r in e.reasons:
        print(f"fleet: {r}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _fmt(x: float | None, spec: str = ".4f") -> str:
    return "-" if x is None else format(x, spec)


def print_plan_table(doc: PlanDocument, file: Any = sys.stdout) -> None:
    """A readable table of a plan document's phases and certificate."""
    dim = doc.dim
    print(
        f"plan {doc.name!r}: {doc.agents.count} agents, {dim}-D, {doc.duration_s:.4f} s",
        file=file,
    )
    if dim == 2:
        head = (
            f"{'phase':>5}  {'name':<16} {'timing':<8} {'t0 s':>8} {'T s':>8} "
            f"{'T min s':>8} {'peak F N':>9} {'agent':>6}"
        )
    else:
        head = (
            f"{'phase':>5}  {'name':<16} {'timing':<8} {'t0 s':>8} {'T s':>8} "
            f"{'T min s':>8} {'max thr N':>9} {'min thr N':>9} {'agent':>6}"
        )
    print(head, file=file)
    for ph in doc.phases:
        row = (
            f"{ph.index:>5}  {ph.name[:16]:<16} {ph.timing:<8} {ph.t0_s:>8.4f} "
            f"{ph.duration_s:>8.4f} {ph.min_duration_s:>8.4f} "
        )
        if dim == 2:
            row += f"{_fmt(ph.peak_force_N):>9} "
        else:
            row += f"{_fmt(ph.peak_thrust_N):>9} {_fmt(ph.min_thrust_N):>9} "
        print(row + f"{ph.binding_agent:>6}", file=file)
    print_certificate(doc.certificate, dim, file=file)
    if doc.stop is not None:
        print(
            f"  a stop from any instant: at rest within {doc.stop.worst_stop_time_s:.4f} s and "
            f"{doc.stop.worst_stop_distance_m:.4f} m (phase {doc.stop.worst_stop_time_phase}), "
            f"on the certified path",
            file=file,
        )
    if doc.leaders is not None:
        ld = doc.leaders
        print(
            f"leaders mode: agents {ld.agents} lead; every follower within "
            f"{ld.follower_budget_m * 1e3:.1f} mm of the plan (its budget "
            f"{ld.tracking_error_m * 1e3:.3g} mm + amplification {ld.amplification:.3g} x A "
            f"{ld.accel_bound_mps2:.3g} m/s^2 x H^2, H {ld.horizon_s * 1e3:.0f} ms); the "
            "certificate above is proven with that budget",
            file=file,
        )


def print_certificate(cert: CertificateDoc, dim: int, file: Any = sys.stdout) -> None:
    """A few lines summarising a certificate."""
    verdict = "SAFE (proven for all t)" if cert.ok else "NOT SAFE"
    print(f"certificate: {verdict}", file=file)
    pair = None if cert.closest_pair is None else list(cert.closest_pair)
    print(
        f"  min separation {_fmt(cert.min_separation_m)} m at t = "
        f"{_fmt(cert.min_separation_t_s)} s (pair {pair}); "
        f"min det Q {_fmt(cert.min_det_Q)}",
        file=file,
    )
    if dim == 2:
        print(
            f"  max force {_fmt(cert.max_force_N)} N at t = {_fmt(cert.max_force_t_s)} s "
            f"(agent {cert.max_force_agent})",
            file=file,
        )
    else:
        print(
            f"  thrust in [{_fmt(cert.min_thrust_N)}, {_fmt(cert.max_thrust_N)}] N, "
            f"max tilt {_fmt(cert.max_tilt_deg, '.1f')} deg",
            file=file,
        )
    kinematic = [
        (name, value, unit)
        for name, value, unit in (
            ("speed xy", cert.max_speed_xy_mps, "m/s"),
            ("climb", cert.max_speed_up_mps, "m/s"),
            ("descent", cert.max_speed_down_mps, "m/s"),
            ("acc xy", cert.max_acc_xy_mps2, "m/s^2"),
        )
        if value is not None
    ]
    if kinematic:  # only with a vehicle profile's (or the scenario's) speed limits
        print(
            "  max " + ", ".join(f"{n} {_fmt(v)} {u}" for n, v, u in kinematic),
            file=file,
        )
    print(
        f"  min obstacle clearance {_fmt(cert.min_obstacle_clearance_m)} m "
        f"({cert.closest_obstacle}), min domain clearance "
        f"{_fmt(cert.min_domain_clearance_m)} m",
        file=file,
    )
    for v in cert.violations:
        where = f"phase {v.phase}, " if v.phase is not None else ""
        print(
            f"  VIOLATION {v.constraint} ({v.status}): {_fmt(v.value, '.6g')} vs limit "
            f"{_fmt(v.limit, '.6g')} ({where}t = {_fmt(v.t_s)} s, {v.binding}); fix: {v.fix}",
            file=file,
        )


def cmd_plan(args: argparse.Namespace) -> int:
    """``fleet plan``."""
    from service.pipeline import deadline, plan_document_of, plan_scenario

    if not args.budget_s > 0:
        print("fleet: --budget-s must be > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = sys.stderr if args.json else sys.stdout
    try:
        raw = read_json_file(args.scenario, "scenario", ScenarioError)
        if "route" not in raw and not args.quiet:
            print(
                f"no route given: searching one (budget {args.budget_s:g} s) ...",
                file=out,
                flush=True,
            )
        p = plan_scenario(
            raw, expired=deadline(args.budget_s), auto_route=args.auto, blend=args.blend
        )
        hand = plan_scenario(raw, blend=args.blend) if args.auto and "route" in raw else None
    except FleetError as e:
        return _fail(e)
    doc = plan_document_of(p)
    if hand is not None and doc.route_planner is not None:
        summary = doc.route_planner.model_copy(
            update={"hand_made_total_s": hand.motion_map.duration_s}
        )
        doc = doc.model_copy(update={"route_planner": summary})
    if not args.quiet:
        print_plan_table(doc, file=out)
        if p.blend_note is not None:
            print(p.blend_note, file=out)
        rp = doc.route_planner
        if rp is not None:
            line = (
                f"route found automatically: {len(doc.phases)} phases, travelling scale "
                f"{[round(x, 3) for x in rp.shape.scale]}, yaw "
                f"{rp.shape.yaw_deg:.1f} deg ({rp.candidates_with_route} of "
                f"{rp.candidates_tried} candidate shapes had a route)"
            )
            print(line, file=out)
            if len(rp.shapes) > 1:
                print(
                    "  the shape changes along the route: "
                    + ", ".join(
                        f"scale {[round(x, 3) for x in s.scale]} yaw {s.yaw_deg:.1f} deg"
                        for s in rp.shapes
                    ),
                    file=out,
                )
            if hand is not None:
                print(
                    f"total time: automatic {doc.duration_s:.4f} s, hand-made route "
                    f"{hand.motion_map.duration_s:.4f} s",
                    file=out,
                )
    elif not p.certificate.ok:
        print_certificate(doc.certificate, doc.dim, file=sys.stderr)
    if args.output and (p.certificate.ok or args.write_unsafe):
        args.output.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.output.with_suffix(args.output.suffix + ".tmp")
        tmp.write_text(json.dumps(doc.to_json_dict(), indent=1))
        os.replace(tmp, args.output)  # never leave a half-written plan behind
        if not args.quiet:
            print(f"wrote {args.output}", file=out)
    if args.json:
        json.dump(doc.to_json_dict(), sys.stdout)
        print()
    return EXIT_OK if p.certificate.ok else EXIT_UNSAFE


def cmd_sample(args: argparse.Namespace) -> int:
    """``fleet sample``."""
    from service.pipeline import sample_plan

    try:
        doc = read_json_file(args.plan, "plan", PlanFileError)
        arrays = sample_plan(doc, args.dt)
    except FleetError as e:
        return _fail(e)
    except ValueError as e:
        print(f"fleet: --dt: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    args.output.parent.mkdir(parents=True, exist_ok=True)
    with open(args.output, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    t, x = arrays["t"], arrays["x"]
    print(f"wrote {args.output}: {t.size} times x {x.shape[1]} agents x {x.shape[2]} axes")
    return EXIT_OK


def cmd_check(args: argparse.Namespace) -> int:
    """``fleet check``."""
    from service.pipeline import certificate_document, certify_document

    try:
        doc = parse_plan_document(read_json_file(args.plan, "plan", PlanFileError))
        cert = certificate_document(certify_document(doc))
    except FleetError as e:
        return _fail(e)
    if args.json:
        json.dump(cert.model_dump(mode="json"), sys.stdout)
        print()
    else:
        print_certificate(cert, doc.dim)
    return EXIT_OK if cert.ok else EXIT_UNSAFE
