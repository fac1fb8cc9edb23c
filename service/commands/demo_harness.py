"""The demo harness: a mission server, its fleet processes and the steps of a demo flight.

:class:`DemoRun` starts ``fleet serve`` (with its Zenoh router, or an external ``fleet router``),
submits a scenario, starts agent processes, starts the mission, fetches the checker's report
and stops every process it started; each step is bounded in time.  ``fleet demo``
(:mod:`service.commands.demo`), ``fleet demo --mavlink`` (:mod:`service.commands.demo_mavlink`)
and the end-to-end tests use it.  :func:`run_demo` is the frame both demos share: a data
directory, the server, the submitted scenario, a flight, the report and its exit status.

Processes are started as ``python -m service.cli <command>``: the CLI imports only the module of
the command being run, so an agent process stays off the web stack.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.schemas.plan import PlanDocument, parse_plan_document

if TYPE_CHECKING:  # the listeners import zenoh; fleet demo --help does not need it
    from service.commands.fleet_listeners import AliveWatch, TelemetryRecorder

DEFAULT_SCENARIO = Path("examples/paper_case_study.json")
"""The scenario ``fleet demo`` flies by default (relative to the working directory)."""

Say = Callable[[str], None]
"""Prints one progress line (or nothing, with ``--quiet``)."""


class DemoError(RuntimeError):
    """The demo could not run a step; the message says which and why."""


class DemoHttpError(DemoError):
    """The server answered an error: its status code and JSON body (None if not JSON)."""

    def __init__(self, message: str, status: int, body: Any) -> None:
        super().__init__(message)
        self.status = status
        self.body = body


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _fleet_cmd(*args: str) -> list[str]:
    """The command line of one ``fleet`` subcommand, run by this interpreter."""
    return [sys.executable, "-m", "service.cli", *args]


SOLO_IDENTITIES_UP_TO = 1024
"""Fleets up to this many agents get every agent enrolled on its own by default as well
(:class:`DemoRun`'s ``solo_identities``)."""


@dataclass
class DemoRun:
    """The demo's processes and its steps, reusable by tests (each step bounded in time).

    scenario: the scenario dict to fly.
    data_dir: the server's data dir (key, token, SQLite).
    fleet: the fleet name.
    per_process: agents hosted per agent process (1: one process per agent).
    external_router: run ``fleet router`` separately and have the server and agents connect to
        it (as a multi-machine fleet would), instead of the server hosting the router.
    secure: the fleet's bus as ``fleet serve`` runs it by default: mutual TLS under the fleet
        CA, the ACL of the identities enrolled before the server starts (each agent's own, one
        per process group, a checker, and the server's for an external router); False:
        ``--insecure-zenoh`` (plain TCP on loopback).
    command_prefix: per ``fleet`` subcommand (``serve``, ``router``, ``agent``...), the words
        its processes' command lines start with (:meth:`fleet_command`), e.g. ``("ip",
        "netns", "exec", "NAME")`` to run the server in a network namespace; default none.  The
        prefix must exec the command (as ``ip netns exec``, ``env`` or ``nice`` do), so that
        the process :meth:`stop` signals is the command itself.
    solo_identities: also enroll every agent on its own (for :meth:`spawn_agents` of single
        agents beside the ``per_process`` groups: late joins, kills); None: only for fleets
        of at most :data:`SOLO_IDENTITIES_UP_TO` agents or one agent per process.  Each is a
        certificate and a subject of the router's ACL: 10,000 of them took the enrolment
        and the ACL to 10,012 identities for a demo whose 10 processes need 10.
    """

    scenario: dict[str, Any]
    data_dir: Path
    fleet: str = "demo"
    per_process: int = 1
    external_router: bool = False
    secure: bool = True
    rate_hz: float = 50.0
    quiet: bool = True
    agent_args: tuple[str, ...] = ()
    command_prefix: dict[str, tuple[str, ...]] = field(default_factory=dict)
    solo_identities: bool | None = None
    http_port: int = field(default_factory=free_port)
    zenoh_port: int = field(default_factory=free_port)
    token: str = field(default_factory=lambda: os.urandom(24).hex())
    server: subprocess.Popen | None = None
    router: subprocess.Popen | None = None
    agents: list[subprocess.Popen] = field(default_factory=list)
    mission_id: str | None = None
    plan: PlanDocument | None = None
    start_time_unix_s: float | None = None
    _logs: list[Any] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        from service.cli import COMMANDS

        known = {c for cmds in COMMANDS.values() for c in cmds}
        unknown = sorted(set(self.command_prefix) - known)
        if unknown:
            raise DemoError(
                f"command_prefix: {unknown} not fleet subcommands; key a prefix by one of "
                f"{sorted(known)}"
            )

    def fleet_command(self, command: str, *args: str) -> list[str]:
        """The command line of one ``fleet`` subcommand (command, e.g. ``agent``, then its
        args) run by this interpreter, after :attr:`command_prefix` [command] if there is one.
        Every process the run starts is started from it."""
        return [*self.command_prefix.get(command, ()), *_fleet_cmd(command, *args)]

    @property
    def endpoint(self) -> str:
        """The fleet's router endpoint (``tls/`` on a secured bus)."""
        return f"{'tls' if self.secure else 'tcp'}/127.0.0.1:{self.zenoh_port}"

    # -- the fleet's identities ----------------------------------------------------------------

    def credentials_dir(self, name: str) -> Path:
        """Where the identity ``name``'s credentials are (``fleet enroll``'s default place)."""
        from service.zenoh_security import CREDENTIALS_DIR, ZENOH_DIR

        return self.data_dir / ZENOH_DIR / CREDENTIALS_DIR / name

    def _group_identity(self, ids: list[str]) -> str:
        from service.zenoh_security import agent_identity_name

        if len(ids) == 1:
            return agent_identity_name(ids[0])
        import hashlib

        # first, last and a digest of the members: two groups never share a name
        digest = hashlib.sha256(",".join(ids).encode()).hexdigest()[:8]
        return f"agents-{ids[0]}-{ids[-1]}-{digest}"

    def enroll(self) -> None:
        """Enroll the run's identities (before the router starts: it reads the roster then):
        every group of ``per_process`` agents, every agent on its own (see
        ``solo_identities``), a checker, and the server for an external router.  Nothing on an
        insecure bus."""
        if not self.secure:
            return
        from service.zenoh_security import SERVER_NAME, FleetPki, Identity

        pki = FleetPki(self.data_dir)
        have = {i.name for i in pki.roster()}
        ids = [f"a{i:02d}" for i in range(_scenario_agent_count(self.scenario))]
        wanted = [Identity("checker", "checker")]
        if self.external_router:
            wanted.append(Identity(SERVER_NAME, "server"))
        solo = self.solo_identities
        if solo is None:
            solo = self.per_process == 1 or len(ids) <= SOLO_IDENTITIES_UP_TO
        if solo:
            for a in ids:
                wanted.append(Identity(self._group_identity([a]), "agent", (a,)))
        if self.per_process > 1:
            for k in range(0, len(ids), self.per_process):
                group = ids[k : k + self.per_process]
                if len(group) > 1:
                    wanted.append(Identity(self._group_identity(group), "agent", tuple(group)))
        missing = [(i, self.credentials_dir(i.name)) for i in wanted if i.name not in have]
        if missing:
            pki.enroll_many(missing, fleet=self.fleet)

    def enroll_groups(self, groups: list[list[int]]) -> None:
        """Also enroll these process groups (plan indices), for :meth:`spawn_agents` calls whose
        groups are not the ``per_process`` chunks; call it before :meth:`start_server`."""
        if not self.secure:
            return
        from service.zenoh_security import FleetPki, Identity

        pki = FleetPki(self.data_dir)
        have = {i.name for i in pki.roster()}
        todo = []
        for group in groups:
            ids = [f"a{i:02d}" for i in group]
            name = self._group_identity(ids)
            if name not in have:  # (a group of one may be enrolled already, on its own)
                have.add(name)
                todo.append((Identity(name, "agent", tuple(ids)), self.credentials_dir(name)))
        if todo:
            pki.enroll_many(todo)

    def zenoh_args(self, agent_ids: list[str] | None = None, *, role: str = "agent") -> list[str]:
        """The identity flags of a fleet process: ``--zenoh-credentials DIR`` (the identity of
        these agent ids, or of the checker / server role) or ``--insecure-zenoh``."""
        if not self.secure:
            return ["--insecure-zenoh"]
        from service.zenoh_security import SERVER_NAME

        if role == "agent":
            if not agent_ids:
                raise DemoError("zenoh_args: an agent process needs its agent ids")
            name = self._group_identity(list(agent_ids))
        else:
            name = SERVER_NAME if role == "server" else "checker"
        d = self.credentials_dir(name)
        if not d.is_dir():
            raise DemoError(
                f"no Zenoh identity {name!r} enrolled for this run (agents {agent_ids}); a "
                "process group must be one the run enrolled before its server started "
                "(enroll_groups; a single agent of a large fleet: solo_identities=True)"
            )
        return ["--zenoh-credentials", str(d)]

    @property
    def checker_credentials(self) -> Any:
        """The checker identity's credentials for a listener of this run, or None (insecure)."""
        if not self.secure:
            return None
        from firmware_sim.zenoh_tls import ZenohCredentials

        return ZenohCredentials.from_dir(self.credentials_dir("checker"))

    @property
    def url(self) -> str:
        """The mission server's base URL."""
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def logs_dir(self) -> Path:
        """Where a quiet run's processes write their output: ``<data dir>/logs/<name>.log``."""
        return self.data_dir / "logs"

    def _out(self, name: str) -> Any:
        """A quiet process's stdout and stderr: its log file (nothing of a crash is lost);
        None (the terminal) when not quiet."""
        if not self.quiet:
            return None
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        f = (self.logs_dir / f"{name}.log").open("ab")
        self._logs.append(f)
        return f

    def start_router(self) -> None:
        """Start (or restart) ``fleet router`` on the fleet's endpoint."""
        self.enroll()
        self.router = subprocess.Popen(
            self.fleet_command(
                "router",
                "--listen",
                self.endpoint,
                "--log-level",
                "warning",
                "--data-dir",
                str(self.data_dir),
                "--fleet",
                self.fleet,
                *([] if self.secure else ["--insecure-zenoh"]),
            ),
            stdout=(log := self._out("router")),
            stderr=subprocess.STDOUT if log is not None else None,
        )
        _wait_port(self.zenoh_port, 15.0, "fleet router")

    def start_server(self, timeout_s: float = 30.0) -> None:
        """Start ``fleet serve`` (hosting the router unless external_router) and wait for it."""
        self.enroll()
        if self.external_router and self.router is None:
            self.start_router()
        zenoh_flag = "--zenoh-connect" if self.external_router else "--zenoh-listen"
        if not self.secure:
            identity = ["--insecure-zenoh"]
        elif self.external_router:
            identity = self.zenoh_args(role="server")
        else:
            identity = []
        self.server = subprocess.Popen(
            self.fleet_command(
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
                *identity,
            ),
            stdout=(log := self._out("serve")),
            stderr=subprocess.STDOUT if log is not None else None,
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
        import urllib.error
        import urllib.request

        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Authorization", f"Bearer {self.token}")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as exc:
            raw = exc.read()
            try:
                body = json.loads(raw)
            except ValueError:
                body = None
            detail = raw.decode(errors="replace")[:500]
            raise DemoHttpError(
                f"{method} {path}: HTTP {exc.code}: {detail}", exc.code, body
            ) from None

    def submit(self) -> dict[str, Any]:
        """POST the scenario; keeps the mission id and its plan (validated, :attr:`plan`);
        returns the server's answer (``id``, ``state``, ``plan``, ``certificate``)."""
        created = self.http("POST", "/missions", self.scenario)
        self.mission_id = created["id"]
        self.plan = parse_plan_document(created["plan"])  # the server's answer, checked once
        (self.data_dir / "demo-plan.json").write_text(self.plan.to_json())
        return created

    def submit_plan(self) -> PlanDocument:
        """:meth:`submit`, returning the plan document."""
        self.submit()
        assert self.plan is not None
        return self.plan

    @property
    def public_key_path(self) -> Path:
        """The server's public key file."""
        return self.data_dir / "fleet_ed25519.pub"

    def n_agents(self) -> int:
        """How many agents the plan has."""
        assert self.plan is not None
        return self.plan.agents.count

    def spawn_agents(
        self, indices: list[int] | None = None, *, join_on_map: bool = False, follow: bool = False
    ) -> list[subprocess.Popen]:
        """Start agent processes for these plan indices (default: all), per_process each;
        follow: as followers of the leaders' stream (``fleet agent --follow``)."""
        assert self.plan is not None
        idx = list(range(self.n_agents())) if indices is None else list(indices)
        procs = []
        for k in range(0, len(idx), self.per_process):
            group = idx[k : k + self.per_process]
            cmd = self.fleet_command(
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
                *self.zenoh_args([f"a{i:02d}" for i in group]),
            )
            cmd.extend(self.agent_args)
            if join_on_map:
                cmd.append("--join-on-map")
            if follow:
                cmd.append("--follow")
            log = self._out(f"agent-a{group[0]:02d}")
            procs.append(
                subprocess.Popen(
                    cmd, stdout=log, stderr=subprocess.STDOUT if log is not None else None
                )
            )
        self.agents.extend(procs)
        return procs

    def agent_ids(self, indices: list[int] | None = None) -> list[str]:
        """The ids the agent processes use for these plan indices."""
        idx = list(range(self.n_agents())) if indices is None else indices
        return [f"a{i:02d}" for i in idx]

    def start(
        self,
        lead_s: float | None = None,
        *,
        force: bool = False,
        ready_timeout_s: float = 30.0,
    ) -> dict[str, Any]:
        """The guarded start: POST start, repeated while the server answers 409 with agents not
        ready (every 0.2 s, at most ready_timeout_s seconds), then the mission's summary.

        lead_s: t = 0 this long from now, s (None: the server's lead, ``start_lead_s``; a
            shorter one is refused with 422).
        force: skip the server's readiness check (never its lead).
        Raises :class:`DemoHttpError` naming each agent still not ready after ready_timeout_s.
        """
        deadline = time.monotonic() + ready_timeout_s
        while True:
            body: dict[str, Any] = {"force": force}
            if lead_s is not None:
                body["start_time_unix_s"] = time.time() + lead_s
            try:
                started = self.http("POST", f"/missions/{self.mission_id}/start", body)
            except DemoHttpError as exc:
                waiting = exc.status == 409 and isinstance(exc.body, dict)
                if not waiting or not exc.body.get("not_ready"):
                    raise
                if time.monotonic() >= deadline:
                    names = "; ".join(a["message"] for a in exc.body["not_ready"][:8])
                    raise DemoHttpError(
                        f"agents not ready after {ready_timeout_s} s: {names}", 409, exc.body
                    ) from None
                time.sleep(0.2)
                continue
            self.start_time_unix_s = float(started["start_time_unix_s"])
            return started

    def wait_report(self, timeout_s: float) -> dict[str, Any]:
        """Poll ``GET /missions/{id}/report`` until the checker stored its final report (a
        report stored during the flight has ``"final": false``)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                report = self.http("GET", f"/missions/{self.mission_id}/report")
                if report.get("final", True):
                    return report
            except DemoError as exc:
                if "HTTP 404" not in str(exc):
                    raise
            time.sleep(0.2)
        raise DemoError(f"no final report for mission {self.mission_id} within {timeout_s} s")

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
        for f in self._logs:
            f.close()
        self._logs.clear()


def _scenario_agent_count(scenario: dict[str, Any]) -> int:
    """How many agents a scenario dict has (listed positions or ``generate.count``)."""
    agents = scenario.get("agents") if isinstance(scenario, dict) else None
    if isinstance(agents, dict):
        if isinstance(agents.get("positions"), list):
            return len(agents["positions"])
        gen = agents.get("generate")
        if isinstance(gen, dict) and isinstance(gen.get("count"), int):
            return int(gen["count"])
    raise DemoError(
        "scenario: cannot tell how many agents it has (agents.positions or "
        "agents.generate.count), so its agents cannot be enrolled on the secured bus"
    )


def _wait_port(port: int, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise DemoError(f"{what} is not listening on port {port} after {timeout_s} s")


def write_demo_outputs(
    out_dir: Path,
    plan: PlanDocument,
    report: dict[str, Any],
    recorder: TelemetryRecorder | None,
    start_time_unix_s: float,
) -> list[Path]:
    """Write the demo's report, plan, the plan's figures and the flown-telemetry figure."""
    from service.plots import write_plan_figures, write_telemetry_overlay

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, obj in (("report.json", report), ("plan.json", plan.to_json_dict())):
        (out_dir / name).write_text(json.dumps(obj, indent=1, sort_keys=True))
        written.append(out_dir / name)
    written += write_plan_figures(plan, out_dir)
    if recorder is not None:
        trace = out_dir / "telemetry.jsonl"
        if recorder.write(trace):
            written.append(trace)
            written.append(
                write_telemetry_overlay(
                    plan, trace, out_dir / "flight.png", start_time_unix_s=start_time_unix_s
                )
            )
    return written


def follow_flight(
    start_time_unix_s: float,
    duration_s: float,
    watch: AliveWatch,
    say: Say,
    noun: str,
    period_s: float,
) -> None:
    """Print progress (time, live count, new violations) every period_s (s) until a second
    after the mission's end (start_time_unix_s + duration_s, s)."""
    end = start_time_unix_s + duration_s + 1.0
    shown = 0
    while time.time() < end:
        t = time.time() - start_time_unix_s
        new = watch.violations[shown:]
        shown += len(new)
        for v in new:
            say(f"demo: VIOLATION {v.check} {','.join(v.agents)}: {v.message}")
        say(
            f"demo: t = {t:5.2f} s of {duration_s:.2f} s, {watch.count()} {noun} alive, "
            f"{len(watch.violations)} violations"
        )
        time.sleep(min(period_s, max(0.05, end - time.time())))


def finish_demo(args: argparse.Namespace, report: dict[str, Any]) -> int:
    """Print a demo's report (JSON with --json, a summary unless --quiet); its exit status:
    1 on any violation, lost agent or agent outside the goal box, else 0."""
    from service.checker import summary_text

    if args.json:
        print(json.dumps(report, sort_keys=True))
    elif not args.quiet:
        print(summary_text(report))
        line = checking_text(report)
        if line:
            print(line)
    bad = report["violations"] or report["lost_agents"] or report.get("agents_not_in_goal")
    return 1 if bad else 0


def checking_text(report: dict[str, Any]) -> str:
    """The report's ``checking`` (:class:`service.monitor.CheckingStats`) as two lines for
    people: how far behind the fleet the checker judged, and its slowest-heard agent; "" when
    the report has none."""
    c = report.get("checking")
    if not isinstance(c, dict) or not c.get("samples"):
        return ""
    text = (
        f"checker lag      p50 {c['lag_p50_s'] * 1e3:.0f} ms, p99 {c['lag_p99_s'] * 1e3:.0f} ms, "
        f"max {c['lag_max_s'] * 1e3:.0f} ms over {c['samples']} samples"
    )
    start, at = report.get("start_time_unix_s"), c.get("lag_max_t_unix_s")
    if isinstance(start, float) and isinstance(at, float):
        text += f" (the max at t = {at - start:.2f} s)"
    if c.get("flight_samples"):
        text += (
            f"\n  in flight      p50 {c['flight_lag_p50_s'] * 1e3:.0f} ms, p99 "
            f"{c['flight_lag_p99_s'] * 1e3:.0f} ms, max {c['flight_lag_max_s'] * 1e3:.0f} ms over "
            f"{c['flight_samples']} samples (t >= 0)"
        )
    if c.get("min_agent_rate_hz") is not None:
        text += (
            f"\nslowest agent    {c['min_rate_agent']}: {c['min_agent_rate_hz']:.1f} samples/s "
            f"({c['agents']} agents heard)"
        )
    return text


@contextmanager
def demo_data_dir(data_dir: str | None, prefix: str) -> Iterator[Path]:
    """The server's data directory: data_dir (created if missing), or a temporary one named
    with prefix that is removed afterwards."""
    if data_dir:
        path = Path(data_dir)
        path.mkdir(parents=True, exist_ok=True)
        yield path
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        yield Path(tmp)


def progress_printer(quiet: bool) -> Say:
    """Prints progress lines on stderr, or nothing when quiet."""

    def say(text: str) -> None:
        if not quiet:
            print(text, file=sys.stderr, flush=True)

    return say


def run_demo(
    args: argparse.Namespace,
    new_run: Callable[[Path], DemoRun],
    fly: Callable[[DemoRun, Say], dict[str, Any]],
    *,
    what: str,
    prefix: str,
) -> int:
    """The frame of a demo: start the server, submit the scenario, fly, report.

    args: ``fleet demo``'s options (``data_dir``, ``router_port``, ``quiet``, ``json``).
    new_run: builds the run on a data directory; fly: flies a submitted run and returns the
    checker's report; what: how the plan's agents are named in the progress ("agents");
    prefix: the temporary data directory's name prefix.
    Returns the exit status: 0 clean, 1 on a violation (:func:`finish_demo`), 2 when a step
    failed.
    """
    say = progress_printer(args.quiet)
    with demo_data_dir(args.data_dir, prefix) as data_dir:
        run: DemoRun | None = None
        try:
            run = new_run(data_dir)
            if args.router_port:
                run.zenoh_port = args.router_port
            bus = (
                "mutual TLS, ACL of the run's enrolled identities"
                if run.secure
                else "INSECURE: plain TCP, no ACL (--insecure-zenoh)"
            )
            say(
                f"demo: starting fleet serve on {run.url} with its Zenoh router on "
                f"{run.endpoint} ({bus})"
            )
            run.start_server()
            plan = run.submit_plan()
            say(
                f"demo: mission {run.mission_id} planned: {run.n_agents()} {what}, "
                f"{plan.duration_s:.2f} s, certificate ok"
            )
            report = fly(run, say)
        except (DemoError, OSError, ValueError) as exc:
            print(f"fleet demo: {exc}", file=sys.stderr)
            return 2
        finally:
            if run is not None:
                run.stop()
    return finish_demo(args, report)
