"""``fleet calibrate``: measure a vehicle profile's tracking budget against PX4 SITL or
ArduCopter SITL (``--autopilot``, by default the one the profile names: ``ardupilot_sitl_quad``
is ArduCopter's, every other PX4's).

For each *level* (a set of limits: horizontal acceleration, tilt, horizontal, climb and descent
speed) the scenario (default ``examples/paper_case_study_3d_px4.json``) is planned at minimum
time within that level's limits, so that the plan reaches them, and flown from the ground to
landing by N SITL instances through ``fleet serve`` and one ``fleet bridge`` each, exactly
as ``fleet demo --px4`` (``--ardupilot``) flies it (the checker's reaction is ``report``: the
flight is not stopped at a violation, it is measured).  Every telemetry sample of a flying
vehicle carries its position and the setpoint of the same instant;
:mod:`service.tracking_calibration` turns them into the error as a function of the plan's
acceleration, jerk and tilt, and each level's budget: the worst error times (1 +
``--margin``), rounded up to 5 cm.

It prints one line per level and writes the data (``-o``, default
``firmware_sim/vehicle_profiles/calibration/<profile>.json``); with ``--write`` it also writes
the budgets into the profile (``tracking_budgets``, and ``tracking_error_m`` from the level at
the profile's own limits), so that every plan for that vehicle gets the budget measured for its
limits.  A level whose scenario the planner refuses is reported and skipped.

Exit status: 0 when every level flew and was measured, 1 when a level could not be measured
(refused, no samples), 2 when a step failed (PX4 SITL missing included).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CALIBRATION_FORMAT = "continuum-fleet/tracking-calibration"
"""The ``format`` tag of a calibration data file."""

DEFAULT_SCENARIO = Path("examples/paper_case_study_3d_px4.json")
"""The scenario flown at every level (relative to the working directory)."""

DEFAULT_SCENARIO_ARDUPILOT = Path("examples/paper_case_study_3d_ardupilot.json")
"""The same for ArduCopter (the same geometry and route)."""

DEFAULT_PROFILE = "px4_sih_quadx"
"""The profile calibrated by default."""

DEFAULT_MARGIN = 0.25
"""The budget is the worst measured error times 1 + this."""

BUDGET_STEP_M = 0.05
"""Budgets are rounded up to a multiple of this, m."""


@dataclass(frozen=True)
class Level:
    """One calibration level: a name and the limits its plan is timed within (the keys of
    :data:`firmware_sim.vehicle_profile.BUDGET_LIMIT_KEYS`: m/s^2, deg, m/s), or fractions of
    the profile's own limits (:func:`level_limits`)."""

    name: str
    """The level's name."""
    fraction: float
    """Of the profile's limits (1.0: the profile's own), used when limits is empty."""
    limits: tuple[tuple[str, float], ...] = ()
    """Explicit limits (key, value); empty: the fraction of the profile's."""


DEFAULT_LEVELS = (
    Level("half", 0.5),
    Level(
        "case_study",
        1.0,
        (
            ("max_acc_xy_mps2", 1.5),
            ("max_tilt_deg", 30.0),
            ("max_speed_xy_mps", 4.0),
            ("max_speed_up_mps", 1.5),
            ("max_speed_down_mps", 1.0),
        ),
    ),
    Level("profile", 1.0),
)
"""The levels flown by default: half the profile's limits, the 3-D PX4 example's limits, and
the profile's own (the plan the planner picks at minimum time for the profile)."""


def level_limits(level: Level, profile: Any) -> dict[str, float]:
    """The limits of a level for a profile (:class:`firmware_sim.vehicle_profile.VehicleProfile`):
    its explicit limits, or its fraction of the profile's (a speed, acceleration or tilt)."""
    from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS

    if level.limits:
        return dict(level.limits)
    return {k: round(float(getattr(profile, k)) * level.fraction, 6) for k in BUDGET_LIMIT_KEYS}


def level_scenario(base: dict[str, Any], limits: dict[str, float]) -> dict[str, Any]:
    """The scenario base (a dict, not changed) with the level's limits, and without a
    ``tracking_error_m`` of its own (the profile's budget for those limits applies)."""
    sc = json.loads(json.dumps(base))
    lim = dict(sc.get("limits") or {})
    lim.pop("tracking_error_m", None)
    lim.update(limits)
    sc["limits"] = lim
    return sc


def parse_level(text: str) -> Level:
    """``NAME=FRACTION`` (of the profile's limits) or ``NAME:acc,tilt,xy,up,down`` (m/s^2, deg,
    m/s, m/s, m/s): an argparse type."""
    from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS

    if "=" in text:
        name, frac = text.split("=", 1)
        try:
            f = float(frac)
        except ValueError:
            f = -1.0
        if not name or not 0.0 < f <= 1.0:
            raise argparse.ArgumentTypeError(f"{text!r}: NAME=FRACTION with 0 < FRACTION <= 1")
        return Level(name, f)
    name, _, values = text.partition(":")
    try:
        nums = [float(v) for v in values.split(",")]
    except ValueError:
        nums = []
    if not name or len(nums) != len(BUDGET_LIMIT_KEYS) or min(nums) <= 0.0:
        raise argparse.ArgumentTypeError(
            f"{text!r}: NAME:acc,tilt,xy,up,down (max_acc_xy_mps2, max_tilt_deg, "
            "max_speed_xy_mps, max_speed_up_mps, max_speed_down_mps; all > 0) or NAME=FRACTION"
        )
    return Level(name, 1.0, tuple(zip(BUDGET_LIMIT_KEYS, nums, strict=True)))


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` to the ``fleet`` parser."""
    p = sub.add_parser(
        "calibrate",
        help="measure a vehicle profile's tracking budget against PX4 or ArduCopter SITL",
        description=(
            "Fly the scenario at each level's limits (planned at minimum time, so the plan "
            "reaches them) with N PX4 or ArduCopter SITL instances from the ground to landing, "
            "measure the "
            "tracking error against the setpoint of the same instant as a function of the "
            "plan's acceleration, jerk and tilt, and give each level's budget (worst error x "
            "(1 + margin)).  Writes the data; --write also puts the budgets into the profile.  "
            "Takes about 2 to 3 minutes per level (real time)."
        ),
    )
    p.add_argument(
        "--profile",
        default=DEFAULT_PROFILE,
        help=f"the vehicle profile to calibrate (default {DEFAULT_PROFILE}); the scenario is "
        "flown with it",
    )
    p.add_argument(
        "--autopilot",
        choices=("auto", "px4", "ardupilot"),
        default="auto",
        help="the autopilot flown: px4 (PX4 SITL) or ardupilot (ArduCopter SITL); auto "
        "(default): ardupilot for the profile ardupilot_sitl_quad, else px4",
    )
    p.add_argument(
        "--scenario",
        default=None,
        help=f"a 3-D scenario from the ground to landing (default {DEFAULT_SCENARIO}, for "
        f"ArduCopter {DEFAULT_SCENARIO_ARDUPILOT})",
    )
    p.add_argument(
        "--count",
        type=int,
        default=4,
        metavar="N",
        help="SITL instances (vehicles) per flight, 1..10, at most the scenario's agents "
        "(default 4)",
    )
    p.add_argument(
        "--level",
        dest="levels",
        action="append",
        type=parse_level,
        metavar="LEVEL",
        help="a level: NAME=FRACTION of the profile's limits, or NAME:acc,tilt,xy,up,down "
        "(m/s^2, deg, m/s, m/s, m/s); repeat for several (default: half=0.5, case_study "
        "(the 3-D PX4 example's limits: 1.5,30,4,1.5,1), profile=1.0)",
    )
    p.add_argument(
        "--repeats", type=int, default=1, help="flights per level (default 1); the worst counts"
    )
    p.add_argument(
        "--margin",
        type=float,
        default=DEFAULT_MARGIN,
        help=f"budget = worst error x (1 + margin) (default {DEFAULT_MARGIN})",
    )
    p.add_argument(
        "-o",
        "--out",
        default=None,
        help="the data file (default firmware_sim/vehicle_profiles/calibration/<profile>.json)",
    )
    p.add_argument(
        "--write",
        action="store_true",
        help="also write the budgets into the profile's file (tracking_budgets, "
        "tracking_error_m, budget_source, calibration)",
    )
    p.add_argument("--fleet", default="calibrate", help="fleet name (default calibrate)")
    p.add_argument("-q", "--quiet", action="store_true", help="print no progress")
    p.set_defaults(func=cmd_calibrate)


def fly_level(
    scenario: dict[str, Any],
    count: int,
    work_dir: Path,
    fleet: str,
    say: Any,
    autopilot: str = "px4",
) -> dict[str, Any]:
    """Plan and fly one level's scenario with count SITL instances of autopilot (``px4``,
    ``ardupilot``: each ArduCopter signed with a key of its own); returns the flight's figures
    (:func:`service.tracking_calibration.level_summary` without the budget's margin applied
    twice) with the plan's duration and the checker's counts.  Raises DemoError when a step
    fails (the planner's refusal included)."""
    from firmware_sim import wire
    from service.commands.demo_harness import DemoRun
    from service.commands.demo_mavlink import subset_scenario
    from service.commands.demo_px4 import fly
    from service.commands.fleet_listeners import TelemetryRecorder
    from service.tracking_calibration import tracking_points

    run = DemoRun(subset_scenario(scenario, count), work_dir, fleet=fleet, quiet=True)
    try:
        run.start_server()
        plan = run.submit_plan()
        say(f"calibrate: planned {plan.duration_s:.1f} s for {run.n_agents()} vehicles")
        recorder = TelemetryRecorder(
            run.endpoint, run.fleet, every_s=0.0, credentials=run.checker_credentials
        )
        try:
            with _start(autopilot, run.n_agents(), work_dir) as instances:
                report = fly(run, instances, say=say, on_violation="report")
        finally:
            recorder.close()
        assert run.start_time_unix_s is not None
        payloads = recorder.snapshot()
    finally:
        run.stop()
    samples = []
    for raw in payloads:
        msg = wire.parse_agent_message(raw)
        if isinstance(msg, wire.TelemetrySample):
            samples.append(msg)
    points = tracking_points(samples, run.start_time_unix_s)
    return {
        "points": points,
        "plan_duration_s": plan.duration_s,
        "budget_in_plan_m": plan.scenario.limits.tracking_error_m,
        "violations": _count_kinds(report.get("violations") or []),
        "min_separation_m": report.get("min_separation_m"),
        "checker_max_tracking_error_m": report.get("max_tracking_error_m"),
        "in_goal": len(report.get("agents_in_goal") or []),
        "landed": sum(1 for p in (report.get("landed") or {}).values() if p is not None),
        "vehicles": run.n_agents(),
    }


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Run ``fleet calibrate`` (module doc); the exit status."""
    from firmware_sim.vehicle_profile import (
        PROFILES_DIR,
        VehicleProfileError,
        load_profile,
        profile_path,
    )
    from service.ardupilot_sitl import ArduPilotInstance, ArduPilotUnavailableError, find_ardupilot
    from service.commands.demo_harness import DemoError, demo_data_dir, progress_printer
    from service.px4_sitl import Px4UnavailableError, find_px4
    from service.tracking_calibration import CalibrationError, budget_table, level_summary

    say = progress_printer(args.quiet)
    try:
        profile = load_profile(args.profile)
    except VehicleProfileError as e:
        print(f"fleet calibrate: --profile: {e}", file=sys.stderr)
        return 2
    if not args.margin >= 0.0:
        print("fleet calibrate: --margin must be >= 0", file=sys.stderr)
        return 2
    if args.repeats < 1:
        print("fleet calibrate: --repeats must be >= 1", file=sys.stderr)
        return 2
    autopilot = args.autopilot
    if autopilot == "auto":
        autopilot = "ardupilot" if profile.name == ArduPilotInstance.profile else "px4"
    build, why = (find_ardupilot if autopilot == "ardupilot" else find_px4)()
    if build is None:
        print(f"fleet calibrate: {why}", file=sys.stderr)
        return 2
    default = DEFAULT_SCENARIO_ARDUPILOT if autopilot == "ardupilot" else DEFAULT_SCENARIO
    path = Path(args.scenario or default)
    if not path.is_file():
        print(f"fleet calibrate: --scenario: {path} not found", file=sys.stderr)
        return 2
    base = json.loads(path.read_text())
    base["vehicle"] = profile.name
    levels = args.levels or list(DEFAULT_LEVELS)
    results: list[dict[str, Any]] = []
    failed = 0
    for level in levels:
        limits = level_limits(level, profile)
        entry: dict[str, Any] = {
            "level": level.name,
            "limits": limits,
            "scenario": base.get("name", path.stem),
            "vehicles": args.count,
            "margin": args.margin,
            "runs": [],
        }
        for k in range(args.repeats):
            say(f"calibrate: level {level.name} ({_fmt_limits(limits)}), flight {k + 1}")
            t0 = time.monotonic()
            try:
                with demo_data_dir(None, "fleet-calibrate-") as work:
                    flown = fly_level(
                        level_scenario(base, limits), args.count, work, args.fleet, say, autopilot
                    )
                summary = level_summary(flown.pop("points"), margin=args.margin,
                                        step_m=BUDGET_STEP_M)  # fmt: skip
            except (
                DemoError,
                CalibrationError,
                Px4UnavailableError,
                ArduPilotUnavailableError,
                ValueError,
            ) as e:
                print(f"fleet calibrate: level {level.name}: {e}", file=sys.stderr)
                entry["runs"].append({"error": str(e)})
                failed += 1
                continue
            run = {**flown, **summary, "wall_s": round(time.monotonic() - t0, 1)}
            entry["runs"].append(run)
            err = summary["error_m"]
            say(
                f"calibrate: {level.name}: worst {err['worst']:.3f} m (p95 {err['p95']:.3f}, "
                f"median {err['median']:.3f}) at plan tilt {summary['plan_peak']['tilt_deg']:.1f}"
                f" deg peak, budget {summary['budget_m']:.2f} m"
            )
        measured = [r["budget_m"] for r in entry["runs"] if "budget_m" in r]
        if measured:
            entry["budget_m"] = max(measured)
        results.append(entry)
    out = Path(args.out) if args.out else PROFILES_DIR / "calibration" / f"{profile.name}.json"
    kept = kept_levels(out, profile, {e["level"] for e in results})
    for old_level in kept:
        say(f"calibrate: keeping level {old_level['level']} from {out.name} (not flown now)")
    results = kept + results
    table = budget_table(
        [(e["level"], e["limits"], e["budget_m"]) for e in results if "budget_m" in e]
    )
    data = {
        "format": CALIBRATION_FORMAT,
        "version": 1,
        "profile": profile.name,
        "against": (
            f"ArduCopter SITL ({build.binary.name}, GUIDED, frame {ArduPilotInstance.profile})"
            if autopilot == "ardupilot"
            else f"PX4 SITL ({build.binary.name}, SIH)"
        )
        + ", through fleet serve and fleet bridge",
        "scenario": base.get("name", path.stem),
        "vehicles": args.count,
        "repeats": args.repeats,
        "margin": args.margin,
        "budget_step_m": BUDGET_STEP_M,
        "levels": results,
        "tracking_budgets": table,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1) + "\n")
    say(f"calibrate: wrote {out}")
    for row in table:
        print(
            f"{row['level']:>12}: {_fmt_limits(row['limits'])} -> budget "
            f"{row['tracking_error_m']} m"
        )
    if args.write and table:
        target = profile_path(profile.name)
        write_budgets(target, table, data, out)
        say(f"calibrate: wrote the budgets into {target}")
    return 1 if failed or not table else 0


@contextlib.contextmanager
def _start(autopilot: str, count: int, work_dir: Path) -> Iterator[list[Any]]:
    """count SITL instances of autopilot, stopped on exit (ArduCopters signed, as in the demo)."""
    if autopilot == "ardupilot":
        from service.ardupilot_sitl import start_ardupilot

        keys = [os.urandom(32) for _ in range(count)]
        with start_ardupilot(count, work_dir / "ardupilot", signing_keys=keys) as instances:
            yield list(instances)
    else:
        from service.px4_sitl import start_px4

        with start_px4(count, work_dir / "px4") as instances:
            yield list(instances)


def kept_levels(out: Path, profile: Any, flown: set[str]) -> list[dict[str, Any]]:
    """The levels of an earlier calibration data file out (same profile) that this run did not
    fly again and that are still within the profile's own limits: a run of one level updates
    that level and keeps the others.  [] when out is absent or not such a file."""
    from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS, limits_cover

    try:
        old = json.loads(out.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(old, dict) or old.get("format") != CALIBRATION_FORMAT:
        return []
    if old.get("profile") != profile.name:
        return []
    own = {k: float(getattr(profile, k)) for k in BUDGET_LIMIT_KEYS}
    return [
        e
        for e in old.get("levels", [])
        if isinstance(e, dict)
        and e.get("level") not in flown
        and "budget_m" in e
        and limits_cover(own, e.get("limits", {}))
    ]


def write_budgets(
    target: Path, table: list[dict[str, Any]], data: dict[str, Any], out: Path
) -> None:
    """Put the budgets table into the profile file target: ``tracking_budgets``,
    ``tracking_error_m`` (at least the budget of every level that contains the profile's own
    limits), ``budget_source`` and ``calibration`` (out, relative to the profile's folder when
    inside it)."""
    from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS, limits_cover, profile_from_dict

    raw = json.loads(target.read_text())
    own = {k: float(raw[k]) for k in BUDGET_LIMIT_KEYS}
    at_own = [e["tracking_error_m"] for e in table if limits_cover(e["limits"], own)]
    if at_own:
        raw["tracking_error_m"] = max(at_own)
    raw["tracking_budgets"] = table
    try:
        raw["calibration"] = str(out.resolve().relative_to(target.resolve().parent))
    except ValueError:
        raw["calibration"] = out.name
    worst = {
        e["level"]: max(r["error_m"]["worst"] for r in e["runs"] if "error_m" in r)
        for e in data["levels"]
        if "budget_m" in e
    }
    flights = {e["level"]: sum(1 for r in e["runs"] if "error_m" in r) for e in data["levels"]}
    raw["budget_source"] = (
        f"measured by fleet calibrate against {data['against']}: {data['vehicles']} vehicles "
        f"flying {data['scenario']}; worst error per level (flights) "
        + ", ".join(f"{k} {v:.2f} m ({flights[k]})" for k, v in worst.items())
        + f"; budget = worst x {1 + data['margin']:g}, rounded up to {data['budget_step_m']} m"
    )
    profile_from_dict(raw)  # refuse to write a profile that would not load
    target.write_text(json.dumps(raw, indent=2) + "\n")


def _count_kinds(violations: list[dict[str, Any]]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for v in violations:
        kind = str(v.get("check", "?"))
        counts[kind] = counts.get(kind, 0) + 1
    return counts


def _fmt_limits(limits: dict[str, float]) -> str:
    short = {
        "max_acc_xy_mps2": "acc",
        "max_tilt_deg": "tilt",
        "max_speed_xy_mps": "v_xy",
        "max_speed_up_mps": "up",
        "max_speed_down_mps": "down",
    }
    return ", ".join(f"{short.get(k, k)} {v:g}" for k, v in limits.items())
