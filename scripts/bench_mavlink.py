"""Benchmark: MAVLink setpoint streaming and how many vehicle + bridge pairs this machine carries.

    .venv/bin/python scripts/bench_mavlink.py [--budget-s 60] [--pairs 1,16,32,40,48]

Each pair is one worker process holding a simulated vehicle (:func:`run_vehicle`, its own
thread) and an offboard client (:func:`run_offboard`) streaming a moving setpoint at 20 Hz over
UDP on 127.0.0.1, armed and in OFFBOARD.  All pairs of a round start together.  Measured over a
window that begins once every pair is flying:

- stream rate per bridge, Hz (setpoints arriving at the vehicle / window);
- deadline misses: a gap between setpoints at the vehicle longer than 1.5 periods (75 ms at
  20 Hz) is one missed deadline; the worst gap is reported too;
- CPU per vehicle and per bridge: thread CPU time / wall time of each loop, in % of one core.

A round passes when every pair is ACTIVE, no pair lost OFFBOARD, and at most 1 % of a pair's
setpoints missed their deadline.  The sweep stops at the first failing round or when the time
budget would be exceeded.  Figures are printed; nothing is written.
"""

from __future__ import annotations

import argparse
import itertools
import math
import multiprocessing as mp
import os
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_sim.mavlink.offboard import ClientState, OffboardConfig, run_offboard
from firmware_sim.mavlink.vehicle import VehicleConfig, run_vehicle

RATE_HZ = 20.0
WARMUP_S = 3.0  # connect, prestream 1 s, OFFBOARD, arm, settle


def _free_ports(n: int) -> list[int]:
    """n distinct UDP ports on 127.0.0.1 that were free a moment ago (held open while chosen)."""
    import socket

    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _pair(port: int, t_start: float, window_s: float, rate_hz: float, out: mp.Queue) -> None:
    """One vehicle + one bridge on a UDP port; puts a dict of figures on out."""
    stop = threading.Event()
    arrivals: list[float] = []
    result: dict = {}

    def vehicle() -> None:
        px4, stats = run_vehicle(
            f"udpout:127.0.0.1:{port}",
            VehicleConfig(),
            should_stop=stop.is_set,
            duration_s=WARMUP_S + window_s + 10.0,
            on_message=lambda m, t: (
                arrivals.append(t) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" else None
            ),
        )
        result["vehicle_cpu"] = stats.cpu_s / max(stats.wall_s, 1e-9)
        result["losses"] = px4.counters.offboard_losses

    while time.monotonic() < t_start:
        time.sleep(0.005)
    th = threading.Thread(target=vehicle, daemon=True)
    th.start()
    end = t_start + WARMUP_S + window_s

    def source(t: float):
        w = 0.5
        s = t - t_start
        return (
            (2.0 * math.cos(w * s), 2.0 * math.sin(w * s), 3.0),
            (-2.0 * w * math.sin(w * s), 2.0 * w * math.cos(w * s), 0.0),
            (-2.0 * w * w * math.cos(w * s), -2.0 * w * w * math.sin(w * s), 0.0),
        )

    client, cstats = run_offboard(
        f"udpin:127.0.0.1:{port}",
        source,
        OffboardConfig(rate_hz=rate_hz, connect_timeout_s=10.0),
        duration_s=end - time.monotonic(),
    )
    stop.set()
    th.join(5.0)
    w0 = t_start + WARMUP_S
    inside = [t for t in arrivals if w0 <= t <= end]
    gaps = [b - a for a, b in itertools.pairwise(inside)]
    period = 1.0 / rate_hz
    result.update(
        state=client.state.value,
        rate_hz=(len(inside) - 1) / (inside[-1] - inside[0]) if len(inside) > 1 else 0.0,
        misses=sum(1 for g in gaps if g > 1.5 * period),
        count=len(inside),
        worst_gap_s=max(gaps, default=math.inf),
        client_cpu=cstats.cpu_s / max(cstats.wall_s, 1e-9),
        late=client.stream.late,
        active=client.state == ClientState.ACTIVE,
    )
    out.put(result)


def run_round(n: int, window_s: float, rate_hz: float = RATE_HZ) -> dict:
    """Run n pairs together; returns the round's figures."""
    ctx = mp.get_context("fork")
    q: mp.Queue = ctx.Queue()
    t_start = time.monotonic() + 0.5 + 0.02 * n
    procs = [
        ctx.Process(target=_pair, args=(port, t_start, window_s, rate_hz, q))
        for port in _free_ports(n)
    ]
    for p in procs:
        p.start()
    results = []
    deadline = t_start + WARMUP_S + window_s + 20.0
    try:
        for _ in range(n):
            results.append(q.get(timeout=max(deadline - time.monotonic(), 0.1)))
    except Exception:
        pass
    finally:
        for p in procs:
            p.join(max(deadline - time.monotonic(), 0.1))
            if p.is_alive():
                p.kill()
                p.join(1.0)
    ok = (
        len(results) == n
        and all(r["active"] and r["losses"] == 0 for r in results)
        and all(r["misses"] <= 0.01 * max(r["count"], 1) for r in results)
    )
    return {
        "n": n,
        "ok": ok,
        "returned": len(results),
        "rate_min": min((r["rate_hz"] for r in results), default=0.0),
        "rate_med": statistics.median([r["rate_hz"] for r in results]) if results else 0.0,
        "misses": sum(r["misses"] for r in results),
        "setpoints": sum(r["count"] for r in results),
        "worst_gap_ms": 1000 * max((r["worst_gap_s"] for r in results), default=math.inf),
        "vehicle_cpu": statistics.mean([r["vehicle_cpu"] for r in results]) if results else 0.0,
        "client_cpu": statistics.mean([r["client_cpu"] for r in results]) if results else 0.0,
        "states": sorted({r["state"] for r in results}),
        "losses": sum(r["losses"] for r in results),
        "short": sum(1 for r in results if r["count"] < 0.9 * window_s * rate_hz),
    }


def max_stream_rate(seconds: float = 3.0) -> float:
    """Highest setpoint rate one bridge reaches when asked for 1000 Hz, Hz (at the vehicle)."""
    ctx = mp.get_context("fork")
    q: mp.Queue = ctx.Queue()
    (port,) = _free_ports(1)
    p = ctx.Process(target=_pair, args=(port, time.monotonic() + 0.2, seconds, 1000.0, q))
    p.start()
    try:
        r = q.get(timeout=WARMUP_S + seconds + 15.0)
    finally:
        p.join(5.0)
        if p.is_alive():
            p.kill()
    return r["rate_hz"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-s", type=float, default=60.0, help="total time bound, s")
    ap.add_argument("--window-s", type=float, default=5.0, help="measured window per round, s")
    ap.add_argument("--pairs", default="1,16,32,40,48", help="pair counts to try, in order")
    args = ap.parse_args()
    t0 = time.monotonic()
    from pymavlink import mavutil  # import once here, so forked workers do not each import it

    mavutil.set_dialect("common")
    print(f"# MAVLink benchmark on {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, "
          f"{RATE_HZ:.0f} Hz setpoints")  # fmt: skip
    best = clean = 0
    print("| pairs | pass | rate min/median, Hz | deadline misses | worst gap, ms "
          "| CPU/vehicle, % core | CPU/bridge, % core |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for n in [int(x) for x in args.pairs.split(",")]:
        needed = WARMUP_S + args.window_s + 2.0 + 0.05 * n
        if time.monotonic() - t0 + needed > args.budget_s - 6.0:
            print(f"# stopping: round of {n} would exceed the {args.budget_s:.0f} s budget")
            break
        r = run_round(n, args.window_s)
        print(
            f"| {n} | {'yes' if r['ok'] else 'NO'} | {r['rate_min']:.2f} / {r['rate_med']:.2f} "
            f"| {r['misses']} of {r['setpoints']} | {r['worst_gap_ms']:.0f} "
            f"| {100 * r['vehicle_cpu']:.1f} | {100 * r['client_cpu']:.1f} |",
            flush=True,
        )
        if not r["ok"]:
            print(
                f"#   {r['returned']}/{n} pairs reported; client states {r['states']}; "
                f"offboard losses {r['losses']}; pairs short of setpoints {r['short']}"
            )
            break
        best = n
        if r["misses"] == 0:
            clean = n
    if time.monotonic() - t0 < args.budget_s - WARMUP_S - 6.0:
        print(f"# one bridge asked for 1000 Hz streams {max_stream_rate():.0f} Hz")
    print(f"# carried at {RATE_HZ:.0f} Hz: {best} pairs with <= 1 % missed deadlines, {clean} "
          f"with none (largest rounds tried); took {time.monotonic() - t0:.0f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
