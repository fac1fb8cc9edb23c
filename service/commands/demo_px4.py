"""``fleet demo --px4`` / ``--ardupilot``: the 3-D case study flown by real autopilots (PX4
SITL, ArduCopter SITL, or half of each with both flags), end to end.

The same path as a real fleet: ``fleet serve`` (REST, SQLite, Zenoh router, telemetry checker),
N PX4 SITL instances (:mod:`service.px4_sitl`: the real PX4 flight stack with its SIH quadrotor,
found through ``FLEET_PX4_SITL``, default ``../shared/px4-sitl/bin/px4``), and one
``fleet bridge`` per instance.  The vehicles boot disarmed on the ground; each bridge learns
where its vehicle stands (its ground position is the agent's first setpoint, the take-off's
ground configuration); the demo waits until PX4 is armable, starts the mission (the guarded
start: the server checks every vehicle is within budget of its first setpoint), each bridge arms
its vehicle shortly before t = 0 and streams the map from t = 0: take-off, the mission, and,
when the plan ends with ``"end": "land"``, PX4's own landing (MAV_CMD_NAV_LAND) and disarm.
It prints the checker's report, as the other demos do, and each vehicle's landed position.

With ``--ardupilot`` the vehicles are ArduCopter SITL instances (:mod:`service.ardupilot_sitl`,
``FLEET_ARDUPILOT_SITL``, default ``../shared/ardupilot-sitl/bin/arducopter``) flown in GUIDED
(each bridge picks the dialect from the HEARTBEAT); with both flags, the first half of the agents
fly PX4 and the rest ArduCopter, one map for all.  Each bridge converts its vehicle's normalised
thrust with its own airframe's profile (``--max-thrust-N``).

The scenario is ``examples/paper_case_study_3d_px4.json`` (the case study for the PX4 SIH
profile, with its take-off and landing), ``paper_case_study_3d_ardupilot.json`` with
``--ardupilot`` and ``paper_case_study_3d_mixed.json`` with both, unless ``--scenario`` names
another; ``--count N`` (default 4) flies N of its agents, spread over the list.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.ardupilot_sitl import (
    ArduPilotInstance,
    ArduPilotUnavailableError,
    find_ardupilot,
    start_ardupilot,
)
from service.commands.demo_harness import (
    DemoError,
    DemoHttpError,
    DemoRun,
    Say,
    follow_flight,
    run_demo,
)
from service.commands.demo_mavlink import subset_scenario
from service.commands.fleet_listeners import AliveWatch
from service.px4_sitl import Px4Instance, Px4UnavailableError, find_px4, start_px4

SitlInstance = Px4Instance | ArduPilotInstance
"""A running autopilot SITL: its ``url``, ``system_id``, ``autopilot``, ``profile`` and
``armable_in_s()``."""

DEFAULT_SCENARIO_PX4 = Path("examples/paper_case_study_3d_px4.json")
"""The scenario ``fleet demo --px4`` flies by default (relative to the working directory)."""

DEFAULT_SCENARIO_ARDUPILOT = Path("examples/paper_case_study_3d_ardupilot.json")
"""The scenario ``fleet demo --ardupilot`` flies by default."""

DEFAULT_SCENARIO_MIXED = Path("examples/paper_case_study_3d_mixed.json")
"""The scenario ``fleet demo --px4 --ardupilot`` flies by default."""

DEFAULT_COUNT = 4
"""PX4 instances (vehicles) the demo flies by default."""


LAND_WAIT_S = 45.0
"""How long after the map's end the demo waits for the report of a map that lands (the server's
checker watches up to 30 s more for every vehicle to report ``landed``), s."""


@dataclass
class Px4Bridge:
    """One ``fleet bridge`` flying one PX4 instance."""

    agent_id: str
    """The agent it flies as."""
    instance: SitlInstance
    """The autopilot instance."""
    process: subprocess.Popen[bytes]
    """The bridge process."""
    log_path: Path
    """Its log (stderr)."""

    def log_text(self) -> str:
        """Its log so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def spawn_bridges(
    run: DemoRun, instances: Sequence[SitlInstance], log_dir: Path, *, log_level: str = "info"
) -> list[Px4Bridge]:
    """One ``fleet bridge`` per autopilot instance, agent k on instance k; added to the run's
    processes (:meth:`DemoRun.stop` ends them).  Each converts its vehicle's normalised thrust
    with the maximum of its own airframe's profile."""
    from firmware_sim.mavlink.signing import write_signing_key
    from firmware_sim.vehicle_profile import load_profile

    n = run.n_agents()
    if len(instances) != n:
        raise DemoError(f"{len(instances)} autopilot instances for {n} agents")
    bridges = []
    for k, inst in enumerate(instances):
        aid = run.agent_ids()[k]
        log_path = log_dir / f"bridge_{aid}.log"
        signing: list[str] = []
        if inst.signing_key is not None:
            key_path = log_dir / f"{aid}.mavlink-key"
            write_signing_key(key_path, inst.signing_key)
            signing = ["--signing-key", str(key_path)]
        cmd = [
            sys.executable, "-m", "service.cli", "bridge",
            "--mavlink", inst.url, "--sysid", str(inst.system_id),
            "--max-thrust-N", f"{load_profile(inst.profile).max_thrust_N:g}",
            "--agent-id", aid, "--index", str(k),
            "--plan", str(run.data_dir / "demo-plan.json"),
            "--router", run.endpoint, "--public-key", str(run.public_key_path),
            "--fleet", run.fleet, "--log-level", log_level, *run.zenoh_args([aid]), *signing,
        ]  # fmt: skip
        with log_path.open("wb") as log:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log)
        run.agents.append(proc)
        bridges.append(Px4Bridge(aid, inst, proc, log_path))
    return bridges


def stop_bridges(bridges: list[Px4Bridge], timeout_s: float = 10.0) -> None:
    """Stop each bridge by its process id (SIGTERM, then SIGKILL after timeout_s, s), so that
    its last line (clock fit, landed position) is written."""
    for b in bridges:
        if b.process.poll() is None:
            b.process.terminate()
    for b in bridges:
        try:
            b.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            b.process.kill()
            b.process.wait(5.0)


def start_mission(
    run: DemoRun, lead_s: float, *, on_violation: str, ready_timeout_s: float
) -> dict[str, Any]:
    """The guarded start (as :meth:`DemoRun.start`) with the checker's reaction policy
    on_violation (``report``, ``pause`` or ``abort``): POST start, repeated every 0.2 s while the
    server answers 409 with agents not ready, at most ready_timeout_s (s); lead_s: t = 0 this
    long from now, s."""
    deadline = time.monotonic() + ready_timeout_s
    while True:
        body = {"start_time_unix_s": time.time() + lead_s, "on_violation": on_violation}
        try:
            started = run.http("POST", f"/missions/{run.mission_id}/start", body)
        except DemoHttpError as exc:
            waiting = exc.status == 409 and isinstance(exc.body, dict)
            if not waiting or not exc.body.get("not_ready"):
                raise
            if time.monotonic() >= deadline:
                names = "; ".join(a["message"] for a in exc.body["not_ready"][:8])
                raise DemoError(f"vehicles not ready after {ready_timeout_s} s: {names}") from None
            time.sleep(0.2)
            continue
        run.start_time_unix_s = float(started["start_time_unix_s"])
        return dict(started)


def _map_end(run: DemoRun) -> str:
    """The plan's map's ``end``: ``hold`` or ``land``."""
    doc = json.loads((run.data_dir / "demo-plan.json").read_text())
    end = doc.get("motion_map", {}).get("end", "hold")
    return str(end)


def fly(
    run: DemoRun,
    instances: Sequence[SitlInstance],
    *,
    lead_s: float | None = None,
    spawn_timeout_s: float = 60.0,
    ready_timeout_s: float = 60.0,
    say: Say | None = None,
    log_dir: Path | None = None,
    on_violation: str = "report",
) -> dict[str, Any]:
    """Fly a submitted run with one bridge per autopilot instance: take-off, mission, landing.

    instances: running SITL instances, one per agent (:func:`service.px4_sitl.start_px4`,
        :func:`service.ardupilot_sitl.start_ardupilot`, or some of each).
    lead_s: the mission's t = 0 this long after the server finds every vehicle ready, s (None:
        6 s for PX4, which each bridge arms 3 s before, 9 s with ArduPilot, armed 6 s before).
    spawn_timeout_s: how long the bridges may take to come up, s.
    ready_timeout_s: how long the server's readiness check may take to pass, s.
    log_dir: where the bridges' logs go (default the run's data directory).
    on_violation: the checker's reaction to a violation (``report``: the flight goes on to its
        landing and the report lists every violation; ``pause``, the server's default, stops
        the fleet at the first one).
    Returns the checker's report (with a landing map: its ``landed`` has every agent, None for
    one that did not land) with ``bridge_logs`` (their paths) added.
    """
    say = say or (lambda text: None)
    assert run.plan is not None
    log_dir = log_dir or run.data_dir
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    bridges: list[Px4Bridge] = []
    try:
        bridges = spawn_bridges(run, instances, log_dir)
        n = run.n_agents()
        say(f"demo: {n} autopilot SITL instances up; started {n} fleet bridge processes")
        if not watch.wait_alive(n, spawn_timeout_s):
            exited = [f"{b.agent_id} ({b.process.returncode})" for b in bridges
                      if b.process.poll() is not None]  # fmt: skip
            raise DemoError(
                f"only {watch.count()} of {n} bridges came up within {spawn_timeout_s} s; "
                f"exited: {', '.join(exited) or 'none'}"
            )
        armable = max(i.armable_in_s() for i in instances)
        if armable > 0:
            say(f"demo: waiting {armable:.1f} s for PX4's EKF2 and health checks to settle")
            time.sleep(armable)
        ardupilot = any(i.autopilot == "ardupilot" for i in instances)
        say("demo: all bridges alive; vehicles on the ground, disarmed, at their start points")
        start_mission(
            run,
            (9.0 if ardupilot else 6.0) if lead_s is None else lead_s,
            on_violation=on_violation,
            ready_timeout_s=ready_timeout_s,
        )
        assert run.start_time_unix_s is not None
        duration = run.plan.duration_s
        lead = run.start_time_unix_s - time.time()
        arms = "PX4 3 s and ArduPilot 6 s" if ardupilot else "3 s"
        say(f"demo: mission starts in {lead:.2f} s; each bridge arms its vehicle {arms} before")
        follow_flight(run.start_time_unix_s, duration, watch, say, "bridges", 2.0)
        lands = _map_end(run) == "land"
        if lands:
            say(
                "demo: the map ends with a landing: each autopilot lands itself (PX4 "
                "MAV_CMD_NAV_LAND, ArduPilot LAND)"
            )
        report = dict(run.wait_report(LAND_WAIT_S if lands else 30.0))
        for aid, p in sorted((report.get("landed") or {}).items()):
            say(f"demo: {aid} landed at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m")
        if lands:
            report["landed"] = {a: (report.get("landed") or {}).get(a) for a in run.agent_ids()}
        stop_bridges(bridges)
        report["bridge_logs"] = [str(b.log_path) for b in bridges]
        return report
    finally:
        stop_bridges(bridges)
        watch.close()


def _kinds(args: argparse.Namespace) -> tuple[bool, bool]:
    """(PX4, ArduPilot): which autopilots the demo flies."""
    return bool(getattr(args, "px4", False)), bool(getattr(args, "ardupilot", False))


def _scenario(args: argparse.Namespace) -> dict[str, Any]:
    from service.commands.demo_harness import DEFAULT_SCENARIO

    px4, ardupilot = _kinds(args)
    path = Path(args.scenario)
    if str(path) == str(DEFAULT_SCENARIO):
        if px4 and ardupilot:
            path = DEFAULT_SCENARIO_MIXED
        else:
            path = DEFAULT_SCENARIO_ARDUPILOT if ardupilot else DEFAULT_SCENARIO_PX4
    if not path.is_file():
        raise DemoError(
            f"--scenario: {path} not found; run from the repository root or pass a 3-D "
            'scenario for real autopilots (a take-off from the ground and "end": "land")'
        )
    sc = json.loads(path.read_text())
    count = args.count if args.count is not None else DEFAULT_COUNT
    return subset_scenario(sc, count)


@contextlib.contextmanager
def _instances(px4: int, ardupilot: int, base: Path) -> Iterator[list[SitlInstance]]:
    """px4 PX4 instances, then ardupilot ArduCopter ones (agents in that order)."""
    with contextlib.ExitStack() as stack:
        out: list[SitlInstance] = []
        if px4:
            out += stack.enter_context(start_px4(px4, base / "px4"))
        if ardupilot:
            # each ArduCopter gets a signing key of its own, loaded over its SERIAL0: its
            # flight link (SERIAL1) then takes only frames its bridge signs
            keys = [os.urandom(32) for _ in range(ardupilot)]
            out += stack.enter_context(
                start_ardupilot(ardupilot, base / "ardupilot", signing_keys=keys)
            )
        yield out


def cmd_demo_px4(args: argparse.Namespace) -> int:
    """Run ``fleet demo --px4`` (and/or ``--ardupilot``); exit 0 when the report has no
    violation and every vehicle is in the goal box, 1 otherwise, 2 when a step failed (an
    autopilot SITL missing included)."""
    want_px4, want_ardupilot = _kinds(args)
    flag = " ".join(f for f, on in (("--px4", want_px4), ("--ardupilot", want_ardupilot)) if on)
    binaries = []
    for on, find in ((want_px4, find_px4), (want_ardupilot, find_ardupilot)):
        if not on:
            continue
        build, why = find()
        if build is None:
            print(f"fleet demo {flag}: {why}", file=sys.stderr)
            return 2
        binaries.append(str(build.binary))
    say_landed: dict[str, Any] = {}

    def new_run(data_dir: Path) -> DemoRun:
        return DemoRun(
            _scenario(args),
            data_dir,
            fleet=args.fleet,
            quiet=True,
            secure=not getattr(args, "insecure_zenoh", False),
        )

    def fly_run(run: DemoRun, say: Say) -> dict[str, Any]:
        n = run.n_agents()
        n_px4 = (n // 2 if want_ardupilot else n) if want_px4 else 0
        n_ap = n - n_px4
        kinds = ", ".join(f"{k} {name}" for k, name in ((n_px4, "PX4"), (n_ap, "ArduCopter")) if k)
        say(f"demo: starting {kinds} SITL instances ({', '.join(binaries)})")
        if n_ap:
            say("demo: ArduCopter's EKF3 needs about 40 s before it can arm")
        try:
            with _instances(n_px4, n_ap, run.data_dir) as instances:
                report = fly(
                    run,
                    instances,
                    lead_s=args.lead_s,
                    spawn_timeout_s=args.spawn_timeout_s,
                    say=say,
                )
        except (Px4UnavailableError, ArduPilotUnavailableError) as exc:
            raise DemoError(str(exc)) from exc
        say_landed.update(report.get("landed") or {})
        for aid, p in sorted((report.get("landed") or {}).items()):
            if p is None:
                say(f"demo: {aid} did not land")
        return report

    what = (
        "PX4 and ArduCopter vehicles"
        if want_px4 and want_ardupilot
        else ("PX4 vehicles" if want_px4 else "ArduCopter vehicles")
    )
    status = run_demo(args, new_run, fly_run, what=what, prefix="fleet-demo-sitl-")
    if status == 0 and say_landed and any(p is None for p in say_landed.values()):
        print(f"fleet demo {flag}: not every vehicle landed", file=sys.stderr)
        return 1
    return status
