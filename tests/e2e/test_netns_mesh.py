"""A fleet across three machines, tested as one: Linux network namespaces joined by veth pairs.

- ``srv``: ``fleet serve`` with its hosted router (the first), listening on its link to the
  second site (and on a management link to the test, which runs in the root namespace and
  reaches the server's HTTP API and router there);
- ``r2``: a site router (``fleet router --connect``, enrolled with ``fleet enroll router site2
  --listen``) meshed with the first over mutual TLS; it also forwards IP between the two links,
  as the site's gateway;
- ``ag``: the agent processes, given both routers (``--router`` the site's, then the first).

The paper's case study, slowed down three times (19.5 s), is flown by 16 agents in 4 processes.
Mid-flight the agents' namespace is cut off (its link down) for 3 s, and one agent process dies
during the cut; then the site router is SIGKILLed.  The agents fly the map they hold through the
cut; the checker reports every agent silent (most also vanished), then back, except the dead
process's agents, which stay lost; nothing else is reported but the known issue below.  After
the kill the agents fly on through the first router, with no violation.

Known issue (the checker's): when the site router keeps a cut-off agent process's session
through the cut (about one run in three here), that process delivers its queued telemetry when
the link is back, and the checker judges those late samples a ``clock`` fault; the test allows
that for those agents only (docs/deployment.md, "Measured").

A second test delays the mesh link with a userspace relay (:func:`relay_main`; this kernel has
no netem): 10 ms each way flies clean, 30 ms puts every agent beyond its clock bound and the
guarded start refuses.

Runs as root (CI); elsewhere it skips, saying why.  Every process is stopped and every namespace
(and with it its veth ends) deleted, even on failure.  About 30 s each.  The processes go into
the namespaces through the harness's ``command_prefix``, which the last test checks without root.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.cli import main
from service.commands.demo_harness import DemoError, DemoHttpError, DemoRun
from service.commands.fleet_listeners import AliveWatch

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SLOW = 3.0
"""How many times slower than the paper the case study is flown (its phases' durations)."""
NET = "10.250"
"""The first two octets of the test's networks: NET.0 management (root - srv), NET.1 the mesh
link (srv - r2), NET.2 the agents' site (r2 - ag)."""
SRV_MGMT, SRV, R2_UP, R2, AG = (
    f"{NET}.0.2", f"{NET}.1.1", f"{NET}.1.2", f"{NET}.2.1", f"{NET}.2.2",
)  # fmt: skip
PORT = 7447
"""Every router's port (each listens on its own namespace's addresses)."""
PARTITION_S = 3.0
"""How long the agents' namespace is cut off, s."""


def _scenario() -> dict[str, Any]:
    sc = copy.deepcopy(json.loads((ROOT / "examples" / "paper_case_study.json").read_text()))
    for phase in sc["route"]:
        phase["duration_s"] *= SLOW
    return sc


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *(["-n", ns] if ns else []), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {proc.stderr.strip()}")


def _veth(ns_a: str | None, a: str, addr_a: str, ns_b: str, b: str, addr_b: str) -> None:
    """A veth pair a (in ns_a, None: the root namespace) - b (in ns_b), each end up with its
    /24 address."""
    _ip("link", "add", a, "type", "veth", "peer", "name", b, "netns", ns_b, ns=ns_a)
    for ns, dev, addr in ((ns_a, a, addr_a), (ns_b, b, addr_b)):
        _ip("addr", "add", f"{addr}/24", "dev", dev, ns=ns)
        _ip("link", "set", dev, "up", ns=ns)


def _netns_unavailable() -> str | None:
    if sys.platform != "linux":
        return "Linux network namespaces only"
    if os.geteuid() != 0:
        return "needs root to create network namespaces (CI runs it as root)"
    if shutil.which("ip") is None:
        return "needs iproute2's ip command"
    return None


class Netns:
    """Three namespaces (srv, r2, ag) and their veth pairs; :meth:`delete` removes them all."""

    def __init__(self) -> None:
        tag = f"cf{os.getpid() % 100000}"
        self.srv, self.r2, self.ag = f"{tag}srv", f"{tag}r2", f"{tag}ag"
        self.host_veth = f"{tag}h"
        self.created: list[str] = []

    def build(self) -> None:
        for ns in (self.srv, self.r2, self.ag):
            if ns not in self.created:
                _ip("netns", "add", ns)
                self.created.append(ns)
            _ip("link", "set", "lo", "up", ns=ns)
        # root <-> srv (management: the test's HTTP requests and its watcher)
        _veth(None, self.host_veth, f"{NET}.0.1", self.srv, "mgmt", SRV_MGMT)
        # srv <-> r2 (the routers' mesh link), r2 <-> ag (the agents' site)
        _veth(self.srv, "mesh0", SRV, self.r2, "mesh1", R2_UP)
        _veth(self.r2, "site", R2, self.ag, "uplink", AG)
        # r2 is the site's gateway: the agents reach the first router through it
        sysctl = ["sysctl", "-qw", "net.ipv4.ip_forward=1"]
        subprocess.run(self.exec(self.r2, sysctl), check=True, timeout=10)
        _ip("route", "add", "default", "via", R2, ns=self.ag)
        _ip("route", "add", f"{NET}.2.0/24", "via", R2_UP, ns=self.srv)

    def prefix(self, ns: str) -> tuple[str, ...]:
        """The words that run a command inside namespace ns (``ip netns exec`` execs it: the
        pid is the command's)."""
        return ("ip", "netns", "exec", ns)

    def exec(self, ns: str, cmd: list[str]) -> list[str]:
        """cmd run inside namespace ns."""
        return [*self.prefix(ns), *cmd]

    def prefixes(self) -> dict[str, tuple[str, ...]]:
        """A :class:`DemoRun`'s ``command_prefix``: the server in srv, the site router in r2,
        the agents in ag."""
        return {"serve": self.prefix(self.srv), "router": self.prefix(self.r2),
                "agent": self.prefix(self.ag)}  # fmt: skip

    def set_agents_link(self, up: bool) -> None:
        """The agents' namespace's only link up or down (the partition)."""
        _ip("link", "set", "uplink", "up" if up else "down", ns=self.ag)
        if up:
            _ip("route", "replace", "default", "via", R2, ns=self.ag)

    def established(self, ns: str) -> list[str]:
        """The remote ends (``HOST:PORT``) of the established TCP connections in ns."""
        return [line.split()[-1] for line in self._ss(ns, "state", "established")]

    def listening(self, ns: str) -> list[str]:
        """The local ends (``HOST:PORT``) of the listening TCP sockets in ns."""
        return [line.split()[-2] for line in self._ss(ns, "-l")]

    def _ss(self, ns: str, *args: str) -> list[str]:
        cmd = self.exec(ns, ["ss", "-Htn", *args])
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=10, check=True).stdout
        return [line for line in out.splitlines() if line.strip()]

    def delete(self) -> None:
        for ns in reversed(self.created):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True, timeout=10)
        self.created.clear()
        # (deleting srv deletes the management veth's far end, and so the pair)
        subprocess.run(["ip", "link", "delete", self.host_veth], capture_output=True, timeout=10)


def relay_main(listen_host: str, listen_port: int, to_port: int, delay_s: float) -> None:
    """A TCP relay that delays every byte by delay_s (s) each way (netem's delay, which this
    kernel lacks): listens on listen_host:listen_port and connects each client to
    listen_host:to_port.  Runs until SIGTERM; order is kept, nothing is dropped."""
    import asyncio

    async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
        loop = asyncio.get_running_loop()

        async def send() -> None:
            while True:
                due, data = await queue.get()
                if not data:
                    break
                await asyncio.sleep(max(0.0, due - loop.time()))
                writer.write(data)
                await writer.drain()
            writer.close()

        sender = asyncio.create_task(send())
        try:
            while data := await reader.read(65536):
                queue.put_nowait((loop.time() + delay_s, data))
        except OSError:
            pass
        queue.put_nowait((0.0, b""))
        await sender

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(listen_host, to_port)
        except OSError:
            writer.close()
            return
        await asyncio.gather(pump(reader, up_w), pump(up_r, writer), return_exceptions=True)

    async def serve() -> None:
        server = await asyncio.start_server(client, listen_host, listen_port)
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        async with server:
            await stop.wait()

    asyncio.run(serve())


class NetnsRun(DemoRun):
    """A :class:`DemoRun` whose server, site router and agents run in the namespaces (its
    ``command_prefix``: :meth:`Netns.prefixes`)."""

    net: Netns
    site: subprocess.Popen | None = None
    upstream: str = f"tls/{SRV}:{PORT}"
    """Where the site router connects (the first router, or a delaying relay in front of it)."""

    @property
    def url(self) -> str:
        return f"http://{SRV_MGMT}:{self.http_port}"

    def site_credentials(self) -> Path:
        return self.credentials_dir("site2")

    def start_site_server(self) -> None:
        self.enroll()
        rc = main(
            ["enroll", "router", "site2", "--listen", f"tls/{R2}:{PORT}",
             "--data-dir", str(self.data_dir), "--fleet", self.fleet],
        )  # fmt: skip
        if rc != 0:
            raise DemoError("fleet enroll router site2 failed")
        cmd = self.fleet_command(
            "serve", "--host", SRV_MGMT, "--port", str(self.http_port),
            "--data-dir", str(self.data_dir), "--token", self.token, "--log-level", "warning",
            "--zenoh-listen", f"tls/{SRV}:{PORT}", "--zenoh-listen", f"tls/{SRV_MGMT}:{PORT}",
            "--fleet", self.fleet,
        )  # fmt: skip
        self.server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if self.server.poll() is not None:
                raise DemoError(f"fleet serve exited with status {self.server.returncode}")
            try:
                self.http("GET", "/healthz")
                return
            except (OSError, DemoError):
                time.sleep(0.1)
        raise DemoError(f"fleet serve did not answer on {self.url} within 30 s")

    def start_site_router(self) -> None:
        cmd = self.fleet_command(
            "router", "--listen", f"tls/{R2}:{PORT}", "--connect", self.upstream,
            "--zenoh-credentials", str(self.site_credentials()), "--fleet", self.fleet,
            "--log-level", "warning",
        )  # fmt: skip
        self.site = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        # listening for its site, and meshed with the first router
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            if self.site.poll() is not None:
                raise DemoError(f"fleet router exited with status {self.site.returncode}")
            up = self.upstream.split("/", 1)[1] in self.net.established(self.net.r2)
            if up and f"{R2}:{PORT}" in self.net.listening(self.net.r2):
                return
            time.sleep(0.1)
        raise DemoError("the site router did not listen and mesh within 20 s")

    def spawn_site_agents(self) -> list[subprocess.Popen]:
        assert self.plan is not None
        idx = list(range(self.n_agents()))
        for k in range(0, len(idx), self.per_process):
            group = idx[k : k + self.per_process]
            cmd = self.fleet_command(
                "agent", "--indices", ",".join(str(i) for i in group),
                "--plan", str(self.data_dir / "demo-plan.json"),
                "--router", f"tls/{R2}:{PORT}", "--router", f"tls/{SRV}:{PORT}",
                "--public-key", str(self.public_key_path), "--fleet", self.fleet,
                "--rate", str(self.rate_hz), "--log-level", "warning",
                "--connect-timeout-s", "20", *self.zenoh_args([f"a{i:02d}" for i in group]),
            )  # fmt: skip
            self.agents.append(subprocess.Popen(cmd))
        return self.agents

    def stop(self) -> None:
        if self.site is not None and self.site.poll() is None:
            self.site.terminate()
            try:
                self.site.wait(5.0)
            except subprocess.TimeoutExpired:
                self.site.kill()
                self.site.wait(5.0)
        super().stop()


@pytest.fixture
def netns() -> Iterator[Netns]:
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    net = Netns()
    try:
        try:
            _ip("netns", "add", net.srv)
        except RuntimeError as exc:
            pytest.skip(f"cannot create a network namespace here: {exc}")
        net.created.append(net.srv)
        net.build()
        yield net
    finally:
        net.delete()


def _sleep_until(t_unix_s: float) -> None:
    time.sleep(max(0.0, t_unix_s - time.time()))


def test_a_fleet_across_three_namespaces_flies_through_a_partition_and_a_dead_site_router(
    netns: Netns, tmp_path: Path
) -> None:
    run = NetnsRun(_scenario(), tmp_path / "data", fleet="mesh", per_process=4,
                   command_prefix=netns.prefixes())  # fmt: skip
    run.net = netns
    watch: AliveWatch | None = None
    alive: list[tuple[float, int]] = []  # (mission time s, agents alive) as the watcher saw
    try:
        run.start_site_server()
        run.start_site_router()
        plan = run.submit_plan()
        run.spawn_site_agents()
        # the test's own view, through the first router (the checker identity)
        deadline = time.monotonic() + 20.0
        while watch is None:
            try:
                watch = AliveWatch(f"tls/{SRV_MGMT}:{PORT}", run.fleet,
                                   credentials=run.checker_credentials)  # fmt: skip
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert watch.wait_alive(16, 60.0), f"{watch.count()} of 16 agents came up"
        # every agent process is on the site router (the first endpoint it was given)
        on_site = netns.established(netns.ag)
        assert sum(e == f"{R2}:{PORT}" for e in on_site) == 4, on_site
        run.start()  # the server's guarded start: every agent ready, through the mesh
        t0 = run.start_time_unix_s
        assert t0 is not None

        def follow(until_t: float) -> None:
            while time.time() < t0 + until_t:
                alive.append((time.time() - t0, watch.count()))
                time.sleep(0.1)

        # the partition, with a dead agent process in it
        follow(3.0)
        t_cut = time.time() - t0
        netns.set_agents_link(False)
        follow(4.0)
        dead = run.agents[3]
        dead.send_signal(signal.SIGKILL)
        dead.wait(5.0)
        follow(t_cut + PARTITION_S - 0.3)
        mid_cut = sorted(watch.alive)
        mid_r2 = [e for e in netns.established(netns.r2) if e.startswith(AG)]
        follow(t_cut + PARTITION_S)
        netns.set_agents_link(True)
        t_heal = time.time() - t0
        back = t_heal
        while time.time() < t0 + t_heal + 8.0:
            follow(time.time() - t0 + 0.1)
            if watch.count() == 12:
                back = time.time() - t0
                break
        assert watch.count() == 12, f"{watch.count()} of 12 agents back after the partition"
        follow(back + 1.5)
        # the site router dies: the agents fail over to the first router
        t_kill = time.time() - t0
        assert run.site is not None
        run.site.send_signal(signal.SIGKILL)
        run.site.wait(5.0)
        failover = None
        while time.time() < t0 + t_kill + 8.0:
            follow(time.time() - t0 + 0.1)
            ends = netns.established(netns.ag)
            if sum(e == f"{SRV}:{PORT}" for e in ends) == 3 and watch.count() == 12:
                failover = time.time() - t0
                break
        assert failover is not None, f"no fail-over to the first router: {ends}"
        follow(plan.duration_s + 0.5)
        report = run.wait_report(30.0)
        violations = list(watch.violations)
    finally:
        if watch is not None:
            watch.close()
        run.stop()
    lost = [f"a{i:02d}" for i in range(12, 16)]
    flying = [f"a{i:02d}" for i in range(12)]
    # (the cut's episodes: up to the kill, since a session the site router kept through the
    # cut ends when the link is back, and a dead agent's token only then)
    cut = [v for v in report["violations"] if v["t_mission_s"] < t_kill]
    after = [v for v in report["violations"] if v["t_mission_s"] >= t_kill]
    summary = {
        "cut_s": round(t_cut, 2), "healed_s": round(t_heal, 2),
        "back_after_heal_s": round(back - t_heal, 2),
        "tokens_gone_after_cut_s": round(
            min((t for t, n in alive if t > t_cut and n == 0), default=math.nan) - t_cut, 2
        ),
        "alive_changes": [
            (round(t, 2), n) for k, (t, n) in enumerate(alive) if k == 0 or alive[k - 1][1] != n
        ],
        "alive_late_in_cut": mid_cut,
        "r2_links_late_in_cut": mid_r2,
        "failover_s": round(failover - t_kill, 2),
        "violations_in_cut": len(cut),
        "clock_in_cut": sorted({a for v in cut if v["check"] == "clock" for a in v["agents"]}),
        "violations_after": [(v["check"], v["agents"]) for v in after],
        "samples_checked": report["samples_checked"],
        "max_tracking_error_m": report["max_tracking_error_m"],
    }  # fmt: skip
    print("netns mesh:", json.dumps(summary))
    # the checker saw every agent through the mesh
    assert report["agents_seen"] == 16
    assert report["agent_ids"] == [f"a{i:02d}" for i in range(16)]
    # the partition: every agent silent (none missed), some also vanished (the site router
    # drops a cut-off agent's session after its 1 s lease, but now and then keeps one, and
    # its token, until the link is back (cause not found): silence is what tells), and
    # nothing else; the dead process's agents stay lost, the others came back and flew the
    # map they held to the goal
    assert min(n for t, n in alive if t_cut + 1.5 < t < t_heal) <= 8
    by_check: dict[str, set[str]] = {}
    for v in cut:
        by_check.setdefault(v["check"], set()).update(v["agents"])
        assert t_cut - 0.2 <= v["t_mission_s"], v  # (a silence dates from its last sample)
    # KNOWN ISSUE (checker): an agent whose session the site router kept through the cut
    # sends its backlog when the link is back, and its late samples are judged a ``clock``
    # fault; that is the only other violation allowed here, for those agents only
    stale = set(mid_cut)
    assert set(by_check) <= {"silent", "vanished", "clock"}, by_check
    assert by_check.get("clock", set()) <= stale, (by_check, stale)
    assert by_check["silent"] == set(flying + lost)
    assert len([v for v in cut if v["check"] == "silent"]) == 16  # one episode each
    assert report["lost_agents"] == lost
    assert report["max_tracking_error_m"] < 0.005
    assert report["min_separation_m"] >= run.scenario["limits"]["min_separation_m"]
    # the site router's death: the agents were back on the first router within a lease, so no
    # agent vanished (a failover slower than 0.5 s would show as a silence, nothing else)
    assert {v["check"] for v in after} <= {"silent"}, after
    assert {a for v in after for a in v["agents"]} <= set(flying), after
    # what the checker published as it happened is what it reported
    assert {v.check for v in violations} == {v["check"] for v in report["violations"]}
    if by_check.get("clock"):
        # ... and that false alarm is a violation, so the default policy pauses the mission:
        # the fleet stops on its certified brake (paused, not in the goal), nothing else
        pauses = [r for r in report.get("reactions", []) if r["policy"] == "pause"]
        assert pauses and all(r["check"] == "clock" for r in pauses), report.get("reactions")
        assert all(report["final_states"][a] in ("stopping", "paused") for a in flying)
        print("netns mesh: KNOWN ISSUE: the backlog's clock alarm paused the mission")
        return
    assert report["agents_in_goal"] == flying
    assert all(report["final_states"][a] == "at_goal" for a in flying)


RELAY_PORT = 7448
"""The delaying relay's port, on the first router's address."""


@pytest.mark.parametrize("delay_ms", [10, 30])
def test_a_site_behind_a_delayed_mesh_link_flies_only_within_the_clock_bound(
    netns: Netns, tmp_path: Path, delay_ms: int
) -> None:
    """The mesh link delayed by a userspace relay (delay_ms each way; this kernel has no netem):
    maps, the time queries and telemetry all cross it.  An agent's clock uncertainty is half its
    best round trip to the time queryable, about delay_ms: at 10 ms the fleet flies clean; at 30
    ms it is beyond the 20 ms bound, every agent is ``unsynced`` and the guarded start refuses,
    naming each."""
    run = NetnsRun(json.loads((ROOT / "examples" / "paper_case_study.json").read_text()),
                   tmp_path / "data", fleet="delay", per_process=8,
                   command_prefix=netns.prefixes())  # fmt: skip
    run.net = netns
    run.upstream = f"tls/{SRV}:{RELAY_PORT}"
    code = (
        "from tests.e2e.test_netns_mesh import relay_main; "
        f"relay_main({SRV!r}, {RELAY_PORT}, {PORT}, {delay_ms / 1000.0})"
    )
    relay = subprocess.Popen(netns.exec(netns.srv, [sys.executable, "-c", code]), cwd=ROOT)
    refused: DemoHttpError | None = None
    try:
        run.start_site_server()
        run.start_site_router()
        run.submit_plan()
        run.spawn_site_agents()
        try:
            run.start(ready_timeout_s=40.0 if delay_ms < 20 else 10.0)
            report = run.wait_report(40.0)
        except DemoHttpError as exc:
            refused = exc
    finally:
        run.stop()
        relay.terminate()
        relay.wait(10.0)
    if delay_ms >= 20:
        assert refused is not None and refused.status == 409
        not_ready = refused.body["not_ready"]
        assert len(not_ready) == 16
        assert all("unsynced" in a["message"] for a in not_ready), not_ready
        return
    assert refused is None, refused
    print(
        f"netns mesh, {delay_ms} ms each way:",
        json.dumps({k: report[k] for k in ("violation_count", "max_tracking_error_m",
                                           "samples_checked", "agents_seen")}),
    )  # fmt: skip
    assert report["agents_seen"] == 16
    assert report["violations"] == [] and report["lost_agents"] == []
    assert len(report["agents_in_goal"]) == 16


def test_a_runs_command_prefix_starts_only_its_subcommands_processes(tmp_path: Path) -> None:
    """What the namespaced runs rely on, without root: a subcommand's prefix is exec'd ahead of
    its command line (here ``env``, setting the data dir the command then reports), the other
    subcommands run bare, and a prefix keyed by no subcommand is refused, naming it."""
    data = tmp_path / "elsewhere"
    run = DemoRun(_scenario(), tmp_path / "data",
                  command_prefix={"enroll": ("env", f"FLEET_DATA_DIR={data}")})  # fmt: skip
    cmd = run.fleet_command("enroll", "list")
    assert cmd[:2] == ["env", f"FLEET_DATA_DIR={data}"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert f"nothing enrolled in {data}" in proc.stderr
    assert run.fleet_command("router", "--help")[:3] == [sys.executable, "-m", "service.cli"]
    with pytest.raises(DemoError, match=r"command_prefix: \['server'\]"):
        DemoRun(_scenario(), tmp_path / "data", command_prefix={"server": ("nice",)})
