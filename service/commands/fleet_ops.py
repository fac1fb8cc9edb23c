"""``fleet agent``, ``fleet monitor``, ``fleet router`` and ``fleet demo``.

- ``fleet agent``: one (or, with ``--count K``, K) simulated agents that fly the fleet's verified
  map from their own reference positions and publish telemetry (see
  :mod:`firmware_sim.agent`).  It imports only the firmware side (numpy, zenoh, cryptography)
  unless ``--plan`` is used to look up reference positions by index.
- ``fleet monitor``: the telemetry checker as a process (see :mod:`service.monitor`).
- ``fleet router``: a bare pure-Python Zenoh router, for fleets that span machines (the server
  then runs with ``--zenoh-connect``).
- ``fleet demo``: the whole thing on one machine: ``fleet serve`` with its router and checker,
  N agent processes, the paper's case study submitted and started, progress, the report.

Imports stay inside the functions, so ``fleet --help`` and ``fleet agent`` stay light.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_SCENARIO = Path("examples/paper_case_study.json")
"""The scenario ``fleet demo`` flies by default (relative to the working directory)."""


class DemoError(RuntimeError):
    """The demo could not run a step; the message says which and why."""


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    """Add the Zenoh flags to ``fleet serve`` (router, external routers, fleet, checker)."""
    g = parser.add_argument_group("zenoh (map distribution and the telemetry checker)")
    g.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint the hosted router listens on (repeatable) [FLEET_ZENOH_LISTEN, "
        "comma-separated; default tcp/127.0.0.1:7447]",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="connect to these external routers instead of hosting one (repeatable) "
        "[FLEET_ZENOH_CONNECT]",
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


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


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


def load_plan(source: str) -> dict[str, Any]:
    """A plan document from a file or an http(s) URL (e.g. ``.../missions/<id>/plan``)."""
    if source.startswith(("http://", "https://")):
        with urllib.request.urlopen(source, timeout=10) as resp:
            return json.loads(resp.read())
    return json.loads(Path(source).read_text())


# -- fleet agent ---------------------------------------------------------------------------------


def cmd_agent(args: argparse.Namespace) -> int:
    """Run ``fleet agent``; returns the exit status."""
    _setup_logging(args.log_level)
    from firmware_sim import wire, zlink
    from firmware_sim.agent import AgentRunner, AgentSpec
    from firmware_sim.vehicles import vehicle_model

    log = logging.getLogger("continuum_fleet.agent")
    mass = args.mass_kg
    max_force, min_thrust, max_thrust = args.max_force_N, args.min_thrust_N, args.max_thrust_N
    if args.reference is not None:
        if args.count != 1:
            print("fleet agent: --count needs --index and --plan, not --reference", file=sys.stderr)
            return 2
        refs = [(args.index if args.index is not None else 0, tuple(args.reference))]
    elif (args.index is not None or args.indices) and args.plan:
        from service.pipeline import load_plan_document

        try:
            doc = load_plan(args.plan)
            X = load_plan_document(doc).reference_positions
        except (OSError, ValueError, urllib.error.URLError) as exc:
            print(f"fleet agent: --plan {args.plan}: {exc}", file=sys.stderr)
            return 2
        if args.indices:
            try:
                wanted = [int(i) for i in args.indices.split(",") if i.strip()]
            except ValueError:
                print("fleet agent: --indices: expected integers like 0,1,5", file=sys.stderr)
                return 2
        else:
            wanted = list(range(args.index, args.index + args.count))
        if not wanted or min(wanted) < 0 or max(wanted) >= len(X):
            print(
                f"fleet agent: indices {wanted}: the plan has {len(X)} agents (indices 0.."
                f"{len(X) - 1})",
                file=sys.stderr,
            )
            return 2
        refs = [(i, tuple(X[i].tolist())) for i in wanted]
        lim = doc["scenario"]["limits"]
        mass = mass if mass is not None else doc["agents"]["mass_kg"]
        max_force = max_force if max_force is not None else lim.get("max_force_N")
        min_thrust = min_thrust if min_thrust is not None else lim.get("min_thrust_N")
        max_thrust = max_thrust if max_thrust is not None else lim.get("max_thrust_N")
    else:
        print("fleet agent: give --reference X Y [Z], or --index I with --plan", file=sys.stderr)
        return 2
    dim = len(refs[0][1])
    if len(refs) == 1 and args.id:
        ids = [args.id]
    else:
        prefix = args.id or "a"
        ids = [f"{prefix}{i:02d}" for i, _ in refs]
    try:
        public_key = read_public_key(args.public_key)
        specs = [
            AgentSpec(aid, ref, tuple(args.initial_position) if args.initial_position else None)
            for aid, (_, ref) in zip(ids, refs, strict=True)
        ]

        def model() -> Any:
            if dim == 2:
                return vehicle_model(2, mass if mass is not None else 1.0, max_force_N=max_force)
            return vehicle_model(
                3,
                mass if mass is not None else 1.0,
                min_thrust_N=min_thrust,
                max_thrust_N=max_thrust,
            )

        model()
    except (ValueError, OSError) as exc:
        print(f"fleet agent: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        session = zlink.open_client(args.router, retry_for_s=args.connect_timeout_s)
    except zlink.LinkError as exc:
        print(f"fleet agent: {exc}", file=sys.stderr)
        return 3
    try:
        receiver = zlink.MapReceiver(session, args.fleet, public_key)
        runner = AgentRunner(
            session,
            args.fleet,
            specs,
            model,
            receiver,
            rate_hz=args.rate,
            join_on_map=args.join_on_map,
        )
        log.info(
            "%d agent(s) %s on %s, fleet %s, %g Hz, trusting key %s",
            len(specs),
            ",".join(ids),
            ",".join(args.router),
            args.fleet,
            args.rate,
            wire.key_id(public_key),
        )
        runner.run(stop=stop, duration_s=args.duration_s)
    finally:
        session.close()
    return 0


# -- fleet router ---------------------------------------------------------------------------------


def cmd_router(args: argparse.Namespace) -> int:
    """Run ``fleet router``: host a pure-Python Zenoh router until SIGTERM or Ctrl-C."""
    _setup_logging(args.log_level)
    from service.distribution import DistributionError, open_router

    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        session = open_router(args.listen)
    except DistributionError as exc:
        print(f"fleet router: {exc}", file=sys.stderr)
        return 2
    print(f"fleet router: listening on {','.join(args.listen)}", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


# -- fleet monitor --------------------------------------------------------------------------------


def cmd_monitor(args: argparse.Namespace) -> int:
    """Run ``fleet monitor``; exit 0 with no violation, 1 with some, 2/3 on bad input/link."""
    _setup_logging(args.log_level)
    from firmware_sim import zlink
    from service.monitor import CheckLimits, Monitor, MonitorConfigError, TelemetryChecker

    try:
        plan = load_plan(args.plan)
        limits = CheckLimits.from_plan(plan)
        public_key = read_public_key(args.public_key) if args.public_key else None
    except (OSError, ValueError, urllib.error.URLError) as exc:
        print(f"fleet monitor: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        session = zlink.open_client(args.router, retry_for_s=args.connect_timeout_s)
    except zlink.LinkError as exc:
        print(f"fleet monitor: {exc}", file=sys.stderr)
        return 3
    try:
        mission, start = args.mission, args.start_time_unix_s
        if start is None:
            if public_key is None:
                print("fleet monitor: give --start-time-unix-s or --public-key", file=sys.stderr)
                return 2
            receiver = zlink.MapReceiver(session, args.fleet, public_key)
            deadline = time.time() + args.wait_map_s
            vm = receiver.start(query_timeout_s=1.0)
            while (vm is None or (mission and vm.mission_id != mission)) and time.time() < deadline:
                if stop.wait(0.1):
                    break
                vm = receiver.current()
            receiver.close()
            if vm is None or vm.withdrawn:
                print("fleet monitor: no map published within --wait-map-s", file=sys.stderr)
                return 3
            mission, start = vm.mission_id, vm.start_time_unix_s
        try:
            checker = TelemetryChecker(
                limits,
                mission_id=mission,
                start_time_unix_s=start,
                silent_after_s=args.silent_after_s,
                lost_after_s=args.lost_after_s,
            )
        except MonitorConfigError as exc:
            print(f"fleet monitor: {exc}", file=sys.stderr)
            return 2
        until = start + float(plan["duration_s"]) + args.settle_s
        report = Monitor(session, args.fleet, checker).run(until, stop=stop)
    finally:
        session.close()
    text = json.dumps(report, indent=None if args.json else 2, sort_keys=True)
    if args.report:
        Path(args.report).write_text(text + "\n")
    if args.json:
        print(text)
    else:
        print(summary_text(report))
    return 1 if report["violations"] else 0


def summary_text(report: dict[str, Any]) -> str:
    """A few lines for people: the report's headline figures."""
    lines = [
        f"agents seen      {report['agents_seen']}",
        f"samples checked  {report['samples_checked']}",
    ]
    sep = report.get("min_separation") or {}
    if report.get("min_separation_m") is not None:
        tm = sep.get("t_mission_s")
        lines.append(
            f"min separation   {report['min_separation_m']:.4f} m"
            + (f" at t = {tm:.2f} s" if tm is not None else "")
            + (f" ({' / '.join(sep.get('agents', []))})" if sep.get("agents") else "")
            + f"  (limit {report['limits']['min_separation_m']:g} m)"
        )
    if "max_force_N" in report and report["max_force_N"] is not None:
        lines.append(
            f"max force        {report['max_force_N']:.4f} N  "
            f"(limit {report['limits'].get('max_force_N')} N)"
        )
    if report.get("max_thrust_N") is not None:
        lines.append(
            f"thrust           {report['min_thrust_N']:.4f} .. {report['max_thrust_N']:.4f} N  "
            f"(limits {report['limits'].get('min_thrust_N')} .. "
            f"{report['limits'].get('max_thrust_N')} N)"
        )
    if report.get("max_tracking_error_m") is not None:
        lines.append(f"max tracking err {report['max_tracking_error_m'] * 1000:.2f} mm")
    lines.append(
        f"in goal box      {len(report.get('agents_in_goal', []))} of {report['agents_seen']}"
    )
    lines.append(f"lost agents      {', '.join(report['lost_agents']) or 'none'}")
    if report.get("map_rejections"):
        lines.append(f"maps rejected    {len(report['map_rejections'])} notices")
    lines.append(f"violations       {len(report['violations'])}")
    for v in report["violations"][:20]:
        lines.append(f"  {v['check']:<10} {','.join(v['agents'])}: {v['message']}")
    return "\n".join(lines)


# -- fleet demo -----------------------------------------------------------------------------------


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _fleet_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


@dataclass
class DemoRun:
    """The demo's processes and its steps, reusable by tests (each step bounded in time).

    scenario: the scenario dict to fly.
    data_dir: the server's data dir (key, token, SQLite).
    fleet: the fleet name.
    per_process: agents hosted per agent process (1: one process per agent).
    external_router: run ``fleet router`` separately and have the server and agents connect to
        it (as a multi-machine fleet would), instead of the server hosting the router.
    """

    scenario: dict[str, Any]
    data_dir: Path
    fleet: str = "demo"
    per_process: int = 1
    external_router: bool = False
    rate_hz: float = 50.0
    quiet: bool = True
    http_port: int = field(default_factory=free_port)
    zenoh_port: int = field(default_factory=free_port)
    token: str = field(default_factory=lambda: os.urandom(24).hex())
    server: subprocess.Popen | None = None
    router: subprocess.Popen | None = None
    agents: list[subprocess.Popen] = field(default_factory=list)
    mission_id: str | None = None
    plan: dict[str, Any] | None = None
    start_time_unix_s: float | None = None

    @property
    def endpoint(self) -> str:
        """The fleet's router endpoint."""
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    @property
    def url(self) -> str:
        """The mission server's base URL."""
        return f"http://127.0.0.1:{self.http_port}"

    def _out(self) -> Any:
        return subprocess.DEVNULL if self.quiet else None

    def start_router(self) -> None:
        """Start (or restart) ``fleet router`` on the fleet's endpoint."""
        self.router = subprocess.Popen(
            _fleet_cmd("router", "--listen", self.endpoint, "--log-level", "warning"),
            stdout=self._out(),
            stderr=self._out(),
        )
        _wait_port(self.zenoh_port, 15.0, "fleet router")

    def start_server(self, timeout_s: float = 30.0) -> None:
        """Start ``fleet serve`` (hosting the router unless external_router) and wait for it."""
        if self.external_router and self.router is None:
            self.start_router()
        zenoh_flag = "--zenoh-connect" if self.external_router else "--zenoh-listen"
        self.server = subprocess.Popen(
            _fleet_cmd(
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.http_port),
                "--data-dir",
                str(self.data_dir),
                "--token",
                self.token,
                "--log-level",
                "warning",
                zenoh_flag,
                self.endpoint,
                "--fleet",
                self.fleet,
            ),
            stdout=self._out(),
            stderr=self._out(),
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.server.poll() is not None:
                raise DemoError(f"fleet serve exited with status {self.server.returncode}")
            try:
                self.http("GET", "/healthz")
                return
            except (OSError, DemoError):
                time.sleep(0.1)
        raise DemoError(f"fleet serve did not answer on {self.url} within {timeout_s} s")

    def http(self, method: str, path: str, body: Any = None) -> Any:
        """One JSON request to the server (with the token); raises DemoError on an error."""
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")[:500]
            raise DemoError(f"{method} {path}: HTTP {exc.code}: {detail}") from None

    def submit(self) -> dict[str, Any]:
        """POST the scenario; keeps the mission id and its plan."""
        created = self.http("POST", "/missions", self.scenario)
        self.mission_id = created["id"]
        self.plan = created["plan"]
        (self.data_dir / "demo-plan.json").write_text(json.dumps(self.plan))
        return created

    @property
    def public_key_path(self) -> Path:
        """The server's public key file."""
        return self.data_dir / "fleet_ed25519.pub"

    def n_agents(self) -> int:
        """How many agents the plan has."""
        assert self.plan is not None
        return int(self.plan["agents"]["count"])

    def spawn_agents(
        self, indices: list[int] | None = None, *, join_on_map: bool = False
    ) -> list[subprocess.Popen]:
        """Start agent processes for these plan indices (default: all), per_process each."""
        assert self.plan is not None
        idx = list(range(self.n_agents())) if indices is None else list(indices)
        procs = []
        for k in range(0, len(idx), self.per_process):
            group = idx[k : k + self.per_process]
            cmd = _fleet_cmd(
                "agent",
                "--indices",
                ",".join(str(i) for i in group),
                "--plan",
                str(self.data_dir / "demo-plan.json"),
                "--router",
                self.endpoint,
                "--public-key",
                str(self.public_key_path),
                "--fleet",
                self.fleet,
                "--rate",
                str(self.rate_hz),
                "--log-level",
                "warning",
                "--connect-timeout-s",
                "10",
            )
            if join_on_map:
                cmd.append("--join-on-map")
            procs.append(subprocess.Popen(cmd, stdout=self._out(), stderr=self._out()))
        self.agents.extend(procs)
        return procs

    def agent_ids(self, indices: list[int] | None = None) -> list[str]:
        """The ids the agent processes use for these plan indices."""
        idx = list(range(self.n_agents())) if indices is None else indices
        return [f"a{i:02d}" for i in idx]

    def start(self, lead_s: float = 1.0) -> dict[str, Any]:
        """POST start with t = 0 lead_s seconds from now."""
        self.start_time_unix_s = time.time() + lead_s
        return self.http(
            "POST",
            f"/missions/{self.mission_id}/start",
            {"start_time_unix_s": self.start_time_unix_s},
        )

    def wait_report(self, timeout_s: float) -> dict[str, Any]:
        """Poll ``GET /missions/{id}/report`` until the checker stored it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                return self.http("GET", f"/missions/{self.mission_id}/report")
            except DemoError as exc:
                if "HTTP 404" not in str(exc):
                    raise
            time.sleep(0.2)
        raise DemoError(f"no report for mission {self.mission_id} within {timeout_s} s")

    def stop(self) -> None:
        """Stop every process this run started (SIGTERM, then SIGKILL after 5 s)."""
        procs = [*self.agents, self.server, self.router]
        for p in procs:
            if p is not None and p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 5.0
        for p in procs:
            if p is None:
                continue
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)


def _wait_port(port: int, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise DemoError(f"{what} is not listening on port {port} after {timeout_s} s")


class AliveWatch:
    """Counts live agents (liveliness) and collects violations, from a client session."""

    def __init__(self, endpoint: str, fleet: str) -> None:
        from firmware_sim import wire, zlink

        self.session = zlink.open_client([endpoint], retry_for_s=10.0)
        self.alive: set[str] = set()
        self.violations: list[Any] = []
        self._lock = threading.Lock()

        def on_live(sample: Any) -> None:
            aid = wire.agent_from_key(str(sample.key_expr))
            with self._lock:
                if "PUT" in str(sample.kind):
                    self.alive.add(aid)
                else:
                    self.alive.discard(aid)

        def on_violation(sample: Any) -> None:
            v = wire.parse_violation(sample.payload.to_bytes())
            with self._lock:
                self.violations.append(v)

        self._subs = [
            self.session.liveliness().declare_subscriber(
                wire.all_alive_key(fleet), on_live, history=True
            ),
            self.session.declare_subscriber(wire.violations_key(fleet), on_violation),
        ]

    def count(self) -> int:
        """Agents alive now."""
        with self._lock:
            return len(self.alive)

    def wait_alive(self, n: int, timeout_s: float) -> bool:
        """Wait until at least n agents are alive; True if they are."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.count() >= n:
                return True
            time.sleep(0.05)
        return self.count() >= n

    def close(self) -> None:
        """Undeclare and close the session."""
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self.session.close()


def _demo_scenario(args: argparse.Namespace) -> dict[str, Any]:
    path = Path(args.scenario)
    if not path.is_file():
        raise DemoError(
            f"--scenario: {path} not found; run from the repository root or pass a scenario file"
        )
    sc = json.loads(path.read_text())
    if args.agents is not None:
        ag = sc.get("agents", {})
        count = len(ag.get("positions") or []) or (ag.get("generate") or {}).get("count")
        if args.agents != count:
            sc["agents"] = {
                "generate": {
                    "count": args.agents,
                    "layout": "grid",
                    "min_spacing_m": args.min_spacing_m,
                },
                "radius_m": ag.get("radius_m", 0.01),
                "mass_kg": ag.get("mass_kg", 0.2),
            }
    return sc


def cmd_demo(args: argparse.Namespace) -> int:
    """Run ``fleet demo``; exit 0 when the report has no violation and every agent is in the
    goal box, 1 otherwise, 2 when a step failed."""
    import tempfile

    def say(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    tmp = None
    if args.data_dir:
        data_dir = Path(args.data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="fleet-demo-")
        data_dir = Path(tmp.name)
    run: DemoRun | None = None
    watch: AliveWatch | None = None
    try:
        sc = _demo_scenario(args)
        run = DemoRun(
            sc,
            data_dir,
            fleet=args.fleet,
            per_process=args.per_process,
            rate_hz=args.rate,
            quiet=True,
        )
        if args.router_port:
            run.zenoh_port = args.router_port
        say(f"demo: starting fleet serve on {run.url} with its Zenoh router on {run.endpoint}")
        run.start_server()
        created = run.submit()
        n = run.n_agents()
        say(
            f"demo: mission {run.mission_id} planned: {n} agents, "
            f"{created['plan']['duration_s']:.2f} s, certificate ok"
        )
        watch = AliveWatch(run.endpoint, args.fleet)
        run.spawn_agents()
        procs = len(run.agents)
        say(f"demo: started {procs} agent process(es) ({args.per_process} agent(s) each)")
        if not watch.wait_alive(n, args.spawn_timeout_s):
            raise DemoError(
                f"only {watch.count()} of {n} agents came up within {args.spawn_timeout_s} s"
            )
        run.start(args.lead_s)
        duration = float(created["plan"]["duration_s"])
        say(f"demo: all {n} agents alive; mission starts in {args.lead_s:g} s")
        end = run.start_time_unix_s + duration + 1.0
        shown = 0
        while time.time() < end:
            t = time.time() - run.start_time_unix_s
            new = watch.violations[shown:]
            shown += len(new)
            for v in new:
                say(f"demo: VIOLATION {v.check} {','.join(v.agents)}: {v.message}")
            say(
                f"demo: t = {t:5.2f} s of {duration:.2f} s, {watch.count()} agents alive, "
                f"{len(watch.violations)} violations"
            )
            time.sleep(min(1.0, max(0.05, end - time.time())))
        report = run.wait_report(30.0)
    except (DemoError, OSError, ValueError) as exc:
        print(f"fleet demo: {exc}", file=sys.stderr)
        return 2
    finally:
        if watch is not None:
            watch.close()
        if run is not None:
            run.stop()
        if tmp is not None:
            tmp.cleanup()
    if args.json:
        print(json.dumps(report, sort_keys=True))
    elif not args.quiet:
        print(summary_text(report))
    bad = report["violations"] or report["lost_agents"] or report.get("agents_not_in_goal")
    return 1 if bad else 0


# -- registration ---------------------------------------------------------------------------------


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--router",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="router endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)",
    )
    p.add_argument("--fleet", default="default", help="fleet name (default: default)")
    p.add_argument(
        "--connect-timeout-s",
        type=float,
        default=10.0,
        help="keep retrying the router for this long, s (default 10)",
    )
    p.add_argument(
        "--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"]
    )


def _default_router(args: argparse.Namespace) -> None:
    if getattr(args, "router", None) is None:
        args.router = ["tcp/127.0.0.1:7447"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``agent``, ``monitor``, ``router`` and ``demo`` to the ``fleet`` parser."""
    a = sub.add_parser(
        "agent",
        help="fly the fleet's map as one (or --count K) simulated agents",
        description=(
            "Simulated agent(s): get the fleet's signed map (queryable, then subscription), "
            "check its signature against --public-key, and fly it from the reference position "
            "at --rate Hz, publishing telemetry and a liveliness token.  Runs until SIGTERM, "
            "Ctrl-C or --duration-s."
        ),
    )
    a.add_argument(
        "--id",
        default=None,
        help="agent id (with --count K: the prefix of <prefix><index>; default a)",
    )
    a.add_argument(
        "--reference",
        type=float,
        nargs="+",
        metavar="X",
        help="reference position X_i, m (2 or 3 numbers)",
    )
    a.add_argument(
        "--index",
        type=int,
        default=None,
        help="index of the (first) agent in the plan's agents (needs --plan)",
    )
    a.add_argument(
        "--plan",
        default=None,
        help="plan document (file, or URL such as http://HOST/missions/ID/plan)",
    )
    a.add_argument(
        "--indices",
        default=None,
        help="comma-separated plan indices to host (instead of --index and --count)",
    )
    a.add_argument(
        "--count",
        type=int,
        default=1,
        help="host K agents in this process: indices --index .. --index+K-1",
    )
    a.add_argument(
        "--public-key",
        required=True,
        help="the server's public key (base64) or the file fleet_ed25519.pub",
    )
    a.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (default 50)")
    a.add_argument(
        "--mass-kg", type=float, default=None, help="vehicle mass, kg (default: the plan's, else 1)"
    )
    a.add_argument(
        "--max-force-N",
        dest="max_force_N",
        type=float,
        default=None,
        help="2-D force limit, N (default: the plan's, else 2 m g)",
    )
    a.add_argument(
        "--min-thrust-N",
        dest="min_thrust_N",
        type=float,
        default=None,
        help="3-D minimum thrust, N",
    )
    a.add_argument(
        "--max-thrust-N",
        dest="max_thrust_N",
        type=float,
        default=None,
        help="3-D maximum thrust, N",
    )
    a.add_argument(
        "--initial-position",
        type=float,
        nargs="+",
        default=None,
        metavar="X",
        help="where the simulated vehicle starts, m (default: its reference)",
    )
    a.add_argument(
        "--join-on-map",
        action="store_true",
        help="a late start: place the simulated vehicle on its setpoint when the "
        "first map arrives (a restarted process on a vehicle that is in flight)",
    )
    a.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="exit after this many seconds (default: run until stopped)",
    )
    _common(a)
    a.set_defaults(func=lambda args: (_default_router(args), cmd_agent(args))[1])

    m = sub.add_parser(
        "monitor",
        help="check the fleet's telemetry against a plan and report",
        description=(
            "The telemetry checker: separation, force/thrust, tracking, domain and obstacles at "
            "every sample, silent and vanished agents; violations are logged and published on "
            "fleet/<fleet>/violations; the final report is JSON.  Exit 1 on any violation."
        ),
    )
    m.add_argument("--plan", required=True, help="plan document (file or URL)")
    m.add_argument("--mission", default=None, help="mission id (default: the current map's)")
    m.add_argument(
        "--start-time-unix-s",
        type=float,
        default=None,
        help="the map's t = 0 (default: read from the signed map; needs --public-key)",
    )
    m.add_argument("--public-key", default=None, help="server public key or its file")
    m.add_argument(
        "--wait-map-s", type=float, default=30.0, help="how long to wait for a map, s (default 30)"
    )
    m.add_argument(
        "--settle-s",
        type=float,
        default=1.0,
        help="keep checking this long after the map's end, s (default 1)",
    )
    m.add_argument(
        "--silent-after-s",
        type=float,
        default=0.5,
        help="no telemetry for this long is a violation, s (default 0.5)",
    )
    m.add_argument(
        "--lost-after-s",
        type=float,
        default=1.0,
        help="a vanished agent is lost after this long, s (default 1)",
    )
    m.add_argument("--report", default=None, help="write the final JSON report here")
    m.add_argument("--json", action="store_true", help="print the report as one JSON object")
    _common(m)
    m.set_defaults(func=lambda args: (_default_router(args), cmd_monitor(args))[1])

    r = sub.add_parser(
        "router",
        help="host a bare Zenoh router (for fleets across machines)",
        description="Host a pure-Python Zenoh router (multicast scouting off) until stopped.",
    )
    r.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)",
    )
    r.add_argument(
        "--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"]
    )

    def _router(args: argparse.Namespace) -> int:
        args.listen = args.listen or ["tcp/127.0.0.1:7447"]
        return cmd_router(args)

    r.set_defaults(func=_router)

    d = sub.add_parser(
        "demo",
        help="run the paper's case study end to end on this machine",
        description=(
            "Start fleet serve (REST, SQLite, Zenoh router, telemetry checker), N agent "
            "processes, submit and start the case study, show progress, print the checker's "
            "report.  Exit 0 when there is no violation and every agent ends in the goal box."
        ),
    )
    d.add_argument(
        "--scenario",
        default=str(DEFAULT_SCENARIO),
        help=f"scenario file (default {DEFAULT_SCENARIO})",
    )
    d.add_argument(
        "--agents",
        type=int,
        default=None,
        help="fleet size N (default: the scenario's, 16 for the case study)",
    )
    d.add_argument(
        "--min-spacing-m",
        type=float,
        default=0.1,
        help="grid spacing floor when --agents regenerates the fleet, m",
    )
    d.add_argument(
        "--per-process",
        type=int,
        default=1,
        help="agents per agent process (default 1: one process each)",
    )
    d.add_argument("--rate", type=float, default=50.0, help="agent rate, Hz (default 50)")
    d.add_argument(
        "--lead-s",
        type=float,
        default=1.0,
        help="start the map this long after every agent is up, s (default 1)",
    )
    d.add_argument(
        "--spawn-timeout-s",
        type=float,
        default=60.0,
        help="how long the agents may take to come up, s (default 60)",
    )
    d.add_argument(
        "--router-port", type=int, default=None, help="Zenoh router port (default: a free one)"
    )
    d.add_argument("--fleet", default="demo", help="fleet name (default demo)")
    d.add_argument(
        "--data-dir",
        default=None,
        help="server data dir (default: a temporary one, removed afterwards)",
    )
    d.add_argument(
        "--json", action="store_true", help="print the final report as one JSON object on stdout"
    )
    d.add_argument("-q", "--quiet", action="store_true", help="print no progress")
    d.set_defaults(func=cmd_demo)
