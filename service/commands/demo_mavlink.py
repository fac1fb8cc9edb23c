"""``fleet demo --mavlink``: the 3-D case study flown by simulated PX4 autopilots through bridges.

The same path as a real MAVLink fleet: ``fleet serve`` (REST, SQLite, Zenoh router, telemetry
checker), one ``fleet vehicle`` process per agent (a simulated PX4 multirotor on the ground under
its reference position) and one ``fleet bridge`` process per vehicle (Zenoh map in, MAVLink
setpoints out, telemetry relayed).  The demo submits the scenario, waits until every bridge has
armed its vehicle and flown it up to its reference position, starts the mission, shows progress
and prints the checker's report.

MAVLink 2 signing is on: each vehicle gets its own key, written to the run's data dir
(``a00.mavlink-key``, mode 0600) and given to that vehicle and its bridge (``--signing-key``).

It uses the demo harness (:class:`service.commands.demo_harness.DemoRun`: server, submit,
start, report, stop; :func:`~service.commands.demo_harness.run_demo`) and the fleet listeners
(:mod:`service.commands.fleet_listeners`); the vehicles and bridges are added to the run's
processes, so :meth:`DemoRun.stop` ends them too.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from service.commands.common import reference_positions
from service.commands.demo_harness import (
    DEFAULT_SCENARIO,
    DemoError,
    DemoRun,
    Say,
    follow_flight,
    run_demo,
)
from service.commands.fleet_listeners import AliveWatch, SettleWatch
from service.schemas.plan import PlanDocument, parse_plan_document

DEFAULT_SCENARIO_3D = Path("examples/paper_case_study_3d.json")
"""The scenario ``fleet demo --mavlink`` flies by default (relative to the working directory)."""

SETTLED_M = 0.02
"""A vehicle this close (m) to its reference, idle and nearly still, is ready to start."""

DEFAULT_PAIRS = 4
"""Vehicle + bridge pairs the MAVLink demo flies by default (8 processes on a small machine)."""


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def subset_scenario(scenario: dict[str, Any], n: int | None) -> dict[str, Any]:
    """The scenario with n of its listed agents, spread evenly over the list (first and last
    included); the geometry, route and limits are unchanged.  n None: all of them."""
    positions = (scenario.get("agents") or {}).get("positions")
    if not isinstance(positions, list) or not positions:
        raise DemoError("--scenario: the MAVLink demo needs listed agents.positions (3-D)")
    if any(len(p) != 3 for p in positions):
        raise DemoError("--scenario: MAVLink vehicles are 3-D multirotors; give a 3-D scenario")
    total = len(positions)
    if n is None or n == total:
        return scenario
    if not 2 <= n <= total:
        raise DemoError(f"--agents: the scenario lists {total} agents; pick 2..{total}")
    picks = sorted({round(k * (total - 1) / (n - 1)) for k in range(n)})
    out = json.loads(json.dumps(scenario))
    out["agents"]["positions"] = [positions[i] for i in picks]
    out["name"] = f"{scenario.get('name', 'scenario')}_{n}"
    return out


class MavlinkDemo:
    """Vehicle and bridge processes for a :class:`DemoRun` whose plan is 3-D.

    run: the demo run (server started, scenario submitted).
    log_level: the bridges' log level.
    signing: give each vehicle and its bridge a new signing key of its own (MAVLink 2 signing);
        False: unsigned (both then warn).
    """

    def __init__(self, run: DemoRun, *, log_level: str = "warning", signing: bool = True) -> None:
        if run.plan is None:
            raise DemoError("submit the scenario before starting vehicles")
        self.run = run
        self.log_level = log_level
        self.signing = signing
        self.keys: list[Path] = []
        """The signing key file of each vehicle (empty when unsigned)."""
        self.vehicles: list[subprocess.Popen] = []
        self.bridges: list[subprocess.Popen] = []
        self.ports: list[int] = []

    def plan_doc(self) -> PlanDocument:
        """The stored plan document (as the bridges read it)."""
        return parse_plan_document(json.loads((self.run.data_dir / "demo-plan.json").read_text()))

    def spawn(self) -> None:
        """One ``fleet vehicle`` (on the ground under X_i) and one ``fleet bridge`` per agent."""
        from firmware_sim.mavlink.signing import write_signing_key  # pymavlink: only when used

        doc = self.plan_doc()
        leaders = None if doc.leaders is None else set(doc.leaders.agents)
        lim = doc.scenario.limits
        mass = doc.agents.mass_kg
        out = subprocess.DEVNULL if self.run.quiet else None
        for i, x in enumerate(reference_positions(doc).tolist()):
            port = free_udp_port()
            self.ports.append(port)
            vehicle = [
                sys.executable, "-m", "service.cli", "vehicle",
                "--mavlink", f"udpout:127.0.0.1:{port}", "--sysid", "1",
                f"--start={x[0]},{x[1]},0", "--mass-kg", str(mass), "-q",
            ]  # fmt: skip
            if lim.min_thrust_N is not None:
                vehicle += ["--min-thrust-N", str(lim.min_thrust_N)]
            if lim.max_thrust_N is not None:
                vehicle += ["--max-thrust-N", str(lim.max_thrust_N)]
            signing: list[str] = []
            if self.signing:
                key = self.run.data_dir / f"a{i:02d}.mavlink-key"
                if not key.exists():
                    write_signing_key(key)
                self.keys.append(key)
                signing = ["--signing-key", str(key)]
                vehicle += signing
            bridge = [
                sys.executable, "-m", "service.cli", "bridge",
                "--mavlink", f"udpin:127.0.0.1:{port}", "--agent-id", f"a{i:02d}",
                "--index", str(i), "--plan", str(self.run.data_dir / "demo-plan.json"),
                "--router", self.run.endpoint, "--public-key", str(self.run.public_key_path),
                "--fleet", self.run.fleet, "--log-level", self.log_level,
                *self.run.zenoh_args([f"a{i:02d}"]), *signing,
            ]  # fmt: skip
            if leaders is not None and i not in leaders:
                bridge.append("--follow")  # leaders mode: flies from the leaders' stream
            b = subprocess.Popen(bridge, stdout=out, stderr=out)
            v = subprocess.Popen(vehicle, stdout=out, stderr=out)
            self.bridges.append(b)
            self.vehicles.append(v)
            self.run.agents.extend([b, v])

    def failed(self) -> list[str]:
        """Processes that have exited (they should run until stopped)."""
        return [
            f"{kind} {k} (status {p.returncode})"
            for kind, procs in (("bridge", self.bridges), ("vehicle", self.vehicles))
            for k, p in enumerate(procs)
            if p.poll() is not None
        ]


def _scenario(args: argparse.Namespace) -> dict[str, Any]:
    path = Path(args.scenario)
    if str(path) == str(DEFAULT_SCENARIO):
        path = DEFAULT_SCENARIO_3D
    if not path.is_file():
        raise DemoError(
            f"--scenario: {path} not found; run from the repository root or pass a 3-D scenario"
        )
    sc = json.loads(path.read_text())
    return subset_scenario(sc, args.agents if args.agents is not None else DEFAULT_PAIRS)


def fly(
    run: DemoRun,
    *,
    lead_s: float | None = None,
    spawn_timeout_s: float = 60.0,
    say: Say | None = None,
) -> dict[str, Any]:
    """Spawn the pairs of a submitted run, take off, fly, and return the checker's report.

    lead_s: the mission starts this long after the server finds every vehicle ready, s (None:
        the server's lead).
    spawn_timeout_s: how long the pairs may take to come up and reach their references, s.
    """
    say = say or (lambda text: None)
    assert run.plan is not None
    fleet = MavlinkDemo(run)
    watch = AliveWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    settle = SettleWatch(run.endpoint, run.fleet, credentials=run.checker_credentials)
    try:
        fleet.spawn()
        n = run.n_agents()
        refs = dict(zip(run.agent_ids(), reference_positions(fleet.plan_doc()).tolist(),
                        strict=True))  # fmt: skip
        say(f"demo: started {n} fleet vehicle and {n} fleet bridge processes")
        if run.plan.leaders is not None:
            leaders = list(run.plan.leaders.agents)
            say(
                f"demo: leaders mode: vehicles {leaders} lead, the others follow them (fleet "
                f"bridge --follow; followers' bound {run.plan.leaders.follower_budget_m * 1e3:.1f}"
                " mm)"
            )
        if not watch.wait_alive(n, spawn_timeout_s):
            raise DemoError(
                f"only {watch.count()} of {n} bridges came up within {spawn_timeout_s} s; "
                f"exited: {', '.join(fleet.failed()) or 'none'}"
            )
        say(f"demo: all {n} bridges alive; vehicles arming and taking off to their references")
        missing = settle.wait_settled(refs, SETTLED_M, spawn_timeout_s)
        if missing:
            raise DemoError(
                f"vehicles {', '.join(missing)} did not reach their reference positions within "
                f"{spawn_timeout_s} s; exited: {', '.join(fleet.failed()) or 'none'}"
            )
        run.start(lead_s)  # the guarded start: waits until the server finds them ready
        duration = run.plan.duration_s
        assert run.start_time_unix_s is not None
        lead = run.start_time_unix_s - time.time()
        say(f"demo: all {n} vehicles hold their references; mission starts in {lead:.2f} s")
        follow_flight(run.start_time_unix_s, duration, watch, say, "bridges", 2.0)
        return run.wait_report(30.0)
    finally:
        settle.close()
        watch.close()


def cmd_demo_mavlink(args: argparse.Namespace) -> int:
    """Run ``fleet demo --mavlink``; exit 0 when the report has no violation and every vehicle
    is in the goal box, 1 otherwise, 2 when a step failed."""

    def new_run(data_dir: Path) -> DemoRun:
        scenario = _scenario(args)
        if getattr(args, "mode", None) is not None:
            scenario["mode"] = args.mode
            if args.mode == "map":
                scenario.pop("leaders", None)
        return DemoRun(
            scenario,
            data_dir,
            fleet=args.fleet,
            quiet=True,
            secure=not getattr(args, "insecure_zenoh", False),
        )

    def fly_run(run: DemoRun, say: Say) -> dict[str, Any]:
        return fly(run, lead_s=args.lead_s, spawn_timeout_s=args.spawn_timeout_s, say=say)

    return run_demo(args, new_run, fly_run, what="MAVLink vehicles", prefix="fleet-demo-mavlink-")
