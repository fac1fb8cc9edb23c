#!/usr/bin/env python3
"""Benchmark the mission server over HTTP on loopback; prints figures (markdown rows).

    .venv/bin/python scripts/bench_api.py [--posts 50] [--big-posts 5] [--clients 4] [--seconds 5]

Starts a real ``fleet serve`` (uvicorn, one worker process) on a free loopback port with a
temporary data directory, then measures:

- ``POST /missions`` latency for the paper's case study (p50, p99, in ms), sequential requests;
- ``POST /missions`` latency for a 10^5-agent scenario (agents from ``generate``), in ms;
- ``GET /healthz`` latency while one such POST is planning (planning must not block the loop);
- ``GET /missions/{id}/plan`` requests per second with ``--clients`` concurrent keep-alive
  clients (threads in this process, so the client's own CPU cost is included).

Client and server share the machine's cores; the figures are end-to-end, not server-only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "bench-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def case_study() -> bytes:
    """The paper's case study scenario, as bytes."""
    return (ROOT / "examples" / "paper_case_study.json").read_bytes()


def big_scenario(n: int) -> bytes:
    """The case study's route with n agents from ``generate`` (random layout in the 2 m box)."""
    raw = json.loads(case_study())
    spacing = min(2.0 / (np.sqrt(n) - 1) * 0.999, 0.5)
    raw["agents"] = {
        "generate": {"count": n, "layout": "random", "min_spacing_m": spacing * 0.5, "seed": 1},
        "radius_m": 0.0001,
        "mass_kg": 0.2,
    }
    raw["limits"]["min_separation_m"] = spacing * 0.5 * 0.45 * 0.99
    return json.dumps(raw).encode()


def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(data_dir: Path, port: int) -> subprocess.Popen[bytes]:
    """``fleet serve`` on 127.0.0.1:port; waits (at most 30 s) until /healthz answers."""
    fleet = Path(sys.executable).parent / "fleet"
    cmd = [str(fleet) if fleet.exists() else sys.executable]
    if not fleet.exists():
        cmd += ["-m", "service.cli"]
    helptext = subprocess.run([*cmd, "serve", "--help"], capture_output=True, text=True)
    cmd += ["serve", "--data-dir", str(data_dir), "--port", str(port), "--log-level", "warning"]
    if "--no-zenoh" in helptext.stdout:  # measure the REST layer alone; keep port 7447 free
        cmd.append("--no-zenoh")
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLEET_")}
    env["FLEET_TOKEN"] = TOKEN
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1.0).status_code == 200:
                return proc
        except httpx.TransportError:
            time.sleep(0.05)
    proc.kill()
    raise RuntimeError("the server did not start within 30 s")


def post_latencies(client: httpx.Client, body: bytes, count: int) -> list[float]:
    """Wall time of count sequential POST /missions, s each."""
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        r = client.post("/missions", content=body, headers=AUTH)
        out.append(time.perf_counter() - t0)
        if r.status_code != 201:
            raise RuntimeError(f"POST /missions: {r.status_code} {r.text[:300]}")
    return out


def healthz_during(url: str, body: bytes) -> tuple[float, float, int]:
    """(POST wall time s, worst /healthz latency s, /healthz answers) while one big POST plans:
    shows that planning runs off the event loop."""
    done = threading.Event()
    post_s = [0.0]

    def post() -> None:
        with httpx.Client(base_url=url, timeout=120.0) as c:
            t0 = time.perf_counter()
            r = c.post("/missions", content=body, headers=AUTH)
            post_s[0] = time.perf_counter() - t0
            if r.status_code != 201:
                raise RuntimeError(f"POST /missions: {r.status_code}")
        done.set()

    worst, answers = 0.0, 0
    thread = threading.Thread(target=post)
    with httpx.Client(base_url=url, timeout=30.0) as c:
        thread.start()
        while not done.is_set():
            t0 = time.perf_counter()
            c.get("/healthz").raise_for_status()
            worst = max(worst, time.perf_counter() - t0)
            answers += 1
    thread.join()
    return post_s[0], worst, answers


def plan_rps(url: str, mission_id: str, clients: int, seconds: float) -> tuple[float, int]:
    """(requests per second, bytes per response) of GET /missions/{id}/plan under load."""
    stop = time.monotonic() + seconds
    counts = [0] * clients
    size = [0]
    errors: list[str] = []

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=30.0) as c:
            while time.monotonic() < stop:
                r = c.get(f"/missions/{mission_id}/plan")
                if r.status_code != 200:
                    errors.append(f"{r.status_code}")
                    return
                size[0] = len(r.content)
                counts[k] += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    if errors:
        raise RuntimeError(f"GET plan failed: {errors[:3]}")
    return sum(counts) / elapsed, size[0]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--posts", type=int, default=50, help="case-study submissions timed")
    ap.add_argument("--big-posts", type=int, default=5, help="10^5-agent submissions timed")
    ap.add_argument("--big-n", type=int, default=100_000, help="agents in the big scenario")
    ap.add_argument("--clients", type=int, default=4, help="concurrent GET plan clients")
    ap.add_argument("--seconds", type=float, default=5.0, help="duration of the GET plan load, s")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        proc = start_server(Path(tmp) / "data", port)
        url = f"http://127.0.0.1:{port}"
        try:
            with httpx.Client(base_url=url, timeout=120.0) as c:
                post_latencies(c, case_study(), 3)  # warm-up
                lat = np.array(post_latencies(c, case_study(), args.posts)) * 1e3
                print(
                    f"| POST /missions, case study (16 agents), {args.posts} sequential | "
                    f"p50 {np.percentile(lat, 50):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms |"
                )
                big = big_scenario(args.big_n)
                blat = np.array(post_latencies(c, big, args.big_posts)) * 1e3
                print(
                    f"| POST /missions, {args.big_n} agents (generate), {args.big_posts} "
                    f"sequential | p50 {np.percentile(blat, 50):.0f} ms, "
                    f"max {blat.max():.0f} ms |"
                )
                mid = c.get("/missions", params={"limit": 1}).json()["items"][0]["id"]
            post_s, worst, answers = healthz_during(url, big)
            print(
                f"| GET /healthz while one {args.big_n}-agent POST plans ({post_s * 1e3:.0f} ms) | "
                f"{answers} answers, worst {worst * 1e3:.1f} ms |"
            )
            rps, size = plan_rps(url, mid, args.clients, args.seconds)
            print(
                f"| GET /missions/{{id}}/plan ({size} bytes), {args.clients} concurrent clients, "
                f"{args.seconds:g} s | {rps:.0f} requests/s |"
            )
        finally:
            proc.kill()
            proc.wait(timeout=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
