#!/usr/bin/env python3
"""Benchmark a live fleet on this machine: fleet demo at N agents in P processes, with the cost
of each part read from /proc while it flies (docs/benchmarks.md, "A live fleet").

    .venv/bin/python scripts/bench_fleet.py --fleet 1000x250 --fleet 4096x256 --fleet 10000x625

For each fleet (agents x agents per process) it runs ``fleet demo --agents N --per-process K
--min-spacing-m 0.06 --json`` and samples, every 0.5 s, the resident memory and CPU time of the
demo's agent processes and of its server (``fleet serve``: REST, the Zenoh router, the
checker).  Printed per fleet: the wall time of the whole demo; during the flight (mission time
0 to the map's end), the agent processes' CPU (cores), per agent (us of CPU per agent and
second) and memory (MB per process, and per agent beyond a process's first agent); the server's
CPU and memory; and from the checker's report, how far behind it judged (p50 / p99 / max), the
lowest sample rate of an agent, the violations and the agents in the goal box.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024
PROGRESS = re.compile(r"t = +(-?[0-9.]+) s of ([0-9.]+) s")


@dataclass
class Snapshot:
    """CPU seconds and resident kB of a set of processes at one instant."""

    t: float
    cpu_s: dict[int, float] = field(default_factory=dict)
    rss_kb: dict[int, int] = field(default_factory=dict)


def _children(root: int) -> dict[int, str]:
    """Every descendant of root: pid -> command line."""
    parent: dict[int, int] = {}
    cmd: dict[int, str] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd[int(d)] = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        parent[int(d)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = {}, [root]
    while frontier:
        p = frontier.pop()
        for c, pp in parent.items():
            if pp == p and c not in out:
                out[c] = cmd.get(c, "")
                frontier.append(c)
    return out


def _sample(pids: list[int]) -> Snapshot:
    snap = Snapshot(time.monotonic())
    for pid in pids:
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            rss = int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_KB
        except OSError:
            continue
        snap.cpu_s[pid] = (int(f[11]) + int(f[12])) / CLK_TCK
        snap.rss_kb[pid] = rss
    return snap


def _kind(cmdline: str) -> str | None:
    words = cmdline.split()
    if "agent" in words:
        return "agent"
    if "serve" in words:
        return "server"
    return None


def fly(agents: int, per_process: int, timeout_s: float) -> dict:
    """One demo run; returns its figures."""
    cmd = [
        str(ROOT / ".venv" / "bin" / "fleet"),
        "demo",
        "--agents",
        str(agents),
        "--per-process",
        str(per_process),
        "--min-spacing-m",
        "0.06",
        "--spawn-timeout-s",
        str(timeout_s),
        "--json",
    ]
    t0 = time.monotonic()
    # the report (a few MB at 10,000 agents) into a file: a pipe would block the demo's exit
    report_file = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (read after the run)
    proc = subprocess.Popen(cmd, stdout=report_file, stderr=subprocess.PIPE, text=True)
    marks: dict[str, float] = {}
    lines: list[str] = []

    def read_progress() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line.rstrip())
            m = PROGRESS.search(line)
            if m:
                t, duration = float(m.group(1)), float(m.group(2))
                if t >= 0.0 and "flying" not in marks:
                    marks["flying"] = time.monotonic()
                if t >= duration and "landed" not in marks:
                    marks["landed"] = time.monotonic()

    reader = threading.Thread(target=read_progress, daemon=True)
    reader.start()
    kinds: dict[int, str] = {}
    snaps: list[Snapshot] = []
    deadline = t0 + timeout_s + 120.0
    while proc.poll() is None and time.monotonic() < deadline:
        for pid, cmdline in _children(proc.pid).items():
            k = _kind(cmdline)
            if k is not None:
                kinds.setdefault(pid, k)
        snaps.append(_sample(list(kinds)))
        time.sleep(0.5)
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    report_file.seek(0)
    out = report_file.read()
    wall = time.monotonic() - t0
    reader.join(timeout=5.0)
    report = json.loads(out) if out.strip() else {}
    fig = {"agents": agents, "per_process": per_process, "wall_s": wall, "exit": proc.returncode}
    flying = [s for s in snaps if marks.get("flying", 1e18) <= s.t <= marks.get("landed", -1e18)]
    if len(flying) >= 2:
        a, b = flying[0], flying[-1]
        span = b.t - a.t
        for k in ("agent", "server"):
            pids = [p for p, kind in kinds.items() if kind == k and p in a.cpu_s and p in b.cpu_s]
            cpu = sum(b.cpu_s[p] - a.cpu_s[p] for p in pids) / span
            rss = [max(s.rss_kb.get(p, 0) for s in snaps) for p in pids]
            fig[f"{k}_processes"] = len(pids)
            fig[f"{k}_cores"] = cpu
            fig[f"{k}_rss_mb"] = sum(rss) / 1024
        fig["flight_window_s"] = span
    fig["report"] = {
        k: report.get(k)
        for k in (
            "violation_count",
            "samples_checked",
            "lost_agents",
            "checking",
            "start_time_unix_s",
        )
    } | {
        "in_goal": len(report.get("agents_in_goal", []) or []),
        "violation_checks": sorted({v.get("check", "?") for v in report.get("violations") or []}),
    }
    if not report:
        fig["stderr_tail"] = lines[-15:]
    return fig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--fleet",
        action="append",
        default=None,
        metavar="NxK",
        help="N agents, K per process (repeatable; default 1000x250)",
    )
    ap.add_argument("--timeout-s", type=float, default=300.0, help="spawn timeout, s")
    args = ap.parse_args()
    fleets = args.fleet or ["1000x250"]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; load average {os.getloadavg()[0]:.1f} at the start"
    )
    for spec in fleets:
        n, k = (int(v) for v in spec.lower().split("x"))
        fig = fly(n, k, args.timeout_s)
        print(json.dumps(fig, indent=None, sort_keys=True))
        if "agent_cores" in fig:
            per_agent_us = fig["agent_cores"] / n * 1e6
            procs = fig["agent_processes"]
            print(
                f"{n} agents in {procs} processes: wall {fig['wall_s']:.1f} s; flying: agents "
                f"{fig['agent_cores']:.2f} cores ({per_agent_us:.0f} us CPU per agent-second), "
                f"{fig['agent_rss_mb'] / max(procs, 1):.0f} MB a process "
                f"({fig['agent_rss_mb'] * 1024 / n:.0f} kB an agent); server "
                f"{fig['server_cores']:.2f} cores, {fig['server_rss_mb']:.0f} MB; "
                f"load average {os.getloadavg()[0]:.1f} after"
            )
        r = fig["report"]
        c = r.get("checking") or {}
        if c:
            print(
                f"  checker lag p50/p99/max {c['lag_p50_s'] * 1e3:.0f}/"
                f"{c['lag_p99_s'] * 1e3:.0f}/{c['lag_max_s'] * 1e3:.0f} ms (the max at t = "
                f"{(c.get('lag_max_t_unix_s') or 0) - (r.get('start_time_unix_s') or 0):.2f} s), "
                "slowest agent "
                f"{c.get('min_agent_rate_hz') or 0:.1f} samples/s; in flight p50/p99/max "
                f"{(c.get('flight_lag_p50_s') or 0) * 1e3:.0f}/"
                f"{(c.get('flight_lag_p99_s') or 0) * 1e3:.0f}/"
                f"{(c.get('flight_lag_max_s') or 0) * 1e3:.0f} ms; violations "
                f"{r['violation_count']} {r['violation_checks']}, in goal {r['in_goal']} of {n}, "
                f"exit {fig['exit']}"
            )
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
