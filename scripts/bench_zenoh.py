#!/usr/bin/env python3
"""Benchmark the Zenoh side: map size vs N, publish-to-all latency, checker throughput, agent cost.

Usage: ``.venv/bin/python scripts/bench_zenoh.py [--quick] [--json] [--checker-only]``.  Prints
a Markdown table per figure (what ``docs/benchmarks.md`` records under "Zenoh and agents").

1. Map envelope bytes for N agents (constant), beside a per-agent trajectory upload: every
   agent's setpoint (position, velocity, acceleration, float64) at 50 Hz for the whole plan.
2. Publish-to-all-agents latency: the server (hosted router) signs and puts a map; S client
   sessions (one per simulated agent, spread over worker processes) each verify and adopt it.
   Latency per publish = the last session's adoption time minus the put time, same clock.
3. Checker throughput with >= 1000 simulated agents (CPU time of one thread): telemetry bytes
   parsed and checked one tick at a time, agent-samples per second, both as one message per
   sample and as telemetry batches (32 agents a batch for 1024 agents, 256 for 4096, 250 for
   10,000), a tick's batches checked together as the Zenoh loop checks a drain; then 10,000
   agents in batches of 250 at 20 Hz as a live fleet sends them (``--checker-only`` runs just
   this section).
4. One agent process (``fleet agent``, 50 Hz) flying the case study: resident memory and CPU
   share of one core, from /proc.
5. Wire codecs, per message (``--wire-only`` runs just this): telemetry encode and decode, the
   same through the standard library's generic ``json`` (the baseline), and the case study's map
   envelope built (signed) and opened (parsed and verified).  Best of 5 repetitions.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASE_STUDY = ROOT / "examples" / "paper_case_study.json"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scenario_with(n: int) -> dict:
    sc = json.loads(CASE_STUDY.read_text())
    if n != 16:
        sc = copy.deepcopy(sc)
        sc["agents"] = {
            "generate": {"count": n, "layout": "grid", "min_spacing_m": 2.0 / (n**0.5 + 1)},
            "radius_m": 0.01 if n <= 400 else 0.001,
            "mass_kg": 0.2,
        }
        if n > 400:  # a denser grid: scale the spacing rule with it (case-study route kept)
            sc["limits"]["min_separation_m"] = 0.3 * 2.0 / n**0.5
    return sc


def plan_for(n: int) -> dict:
    from service.pipeline import plan_document

    return plan_document(scenario_with(n))


# -- 1. map size -----------------------------------------------------------------------------


def bench_map_size(ns: list[int]) -> list[dict]:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from firmware_sim import wire
    from firmware_sim.motion_map import MotionMap

    key = Ed25519PrivateKey.generate()
    rows = []
    for n in ns:
        doc = plan_for(n)
        m = MotionMap.from_dict(doc["motion_map"])
        env = wire.build_map_envelope(
            m,
            fleet="demo",
            mission_id="00000000-0000-4000-8000-000000000000",
            plan_version=1_800_000_000_000,
            start_time_unix_s=1_800_000_000.0,
            valid_until_unix_s=1_800_000_606.5,
            private_key=key,
        )
        samples = int(m.duration_s * 50) + 1
        per_agent = samples * 3 * m.dim * 8
        rows.append({"agents": n, "map_bytes": len(env), "per_agent_upload_bytes": per_agent * n})
    return rows


# -- 2. publish-to-all latency -----------------------------------------------------------------


def worker(
    endpoint: str, sessions: int, publishes: int, pubkey: str, timeout_s: float, creds: str
) -> None:
    """Worker process: S client sessions, each a MapReceiver; prints adoption times as JSON.

    creds: a credentials directory (the secured bus), or "-" (plain TCP)."""
    from firmware_sim import wire, zlink
    from firmware_sim.zenoh_tls import ZenohCredentials

    key = wire.decode_public_key(pubkey)
    credentials = None if creds == "-" else ZenohCredentials.from_dir(creds)
    got: list[tuple[int, int, float]] = []
    opened = []
    receivers = []
    for s in range(sessions):
        sess = zlink.open_client([endpoint], credentials=credentials, retry_for_s=10)
        opened.append(sess)

        def on_change(vm, s=s) -> None:
            got.append((s, vm.plan_version, time.time()))

        r = zlink.MapReceiver(sess, "bench", key, on_change=on_change)
        r.start(query_timeout_s=0.2)
        receivers.append(r)
    print("ready", flush=True)
    deadline = time.time() + timeout_s
    while len(got) < sessions * publishes and time.time() < deadline:
        time.sleep(0.01)
    for r in receivers:
        r.close()
    for sess in opened:
        sess.close()
    print(json.dumps(got), flush=True)


def _bench_bus(tmp: str, secure: bool) -> tuple[str, str]:
    """(router endpoint, credentials dir or "-") of a bench's bus: mutual TLS with the ACL
    (fleet serve's default; one enrolled agent identity that every session uses), or plain."""
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}"
    if not secure:
        return endpoint, "-"
    from service.zenoh_security import FleetPki, Identity

    creds = FleetPki(Path(tmp)).enroll(Identity("agent-a00", "agent", ("a00",)))
    return endpoint, str(creds)


def bench_latency(n_agents: int, publishes: int, per_worker: int = 4, secure: bool = True) -> dict:
    from service.distribution import DistributionSettings, Distributor
    from service.schemas.plan import parse_plan_document

    doc = parse_plan_document(plan_for(16))  # what the server publishes: a parsed plan
    with tempfile.TemporaryDirectory() as tmp:
        endpoint, creds = _bench_bus(tmp, secure)
        dist = Distributor(
            DistributionSettings(
                data_dir=Path(tmp), fleet="bench", listen=(endpoint,), secure=secure
            )
        )
        dist.open()
        procs = []
        try:
            left = n_agents
            while left > 0:
                k = min(per_worker, left)
                left -= k
                procs.append(
                    subprocess.Popen(
                        [
                            sys.executable,
                            __file__,
                            "--worker",
                            endpoint,
                            str(k),
                            str(publishes),
                            dist.public_key_text,
                            creds,
                        ],
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                )
            for p in procs:
                assert p.stdout.readline().strip() == "ready"
            time.sleep(0.5)
            put_at: dict[int, float] = {}
            for _ in range(publishes):
                t = time.time()
                res = dist.publish("lat", doc, t + 60.0)
                put_at[res["plan_version"]] = t
                time.sleep(0.1)
            results = []
            for p in procs:
                out = p.stdout.readline()
                p.wait(30)
                results.extend(json.loads(out))
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            dist.close()
    per_publish: dict[int, list[float]] = {}
    for _s, version, t in results:
        if version in put_at:
            per_publish.setdefault(version, []).append(t - put_at[version])
    complete = [max(v) for v in per_publish.values() if len(v) == n_agents]
    each = sorted(x for v in per_publish.values() for x in v)
    complete.sort()

    def pct(xs: list[float], q: float) -> float:
        return xs[min(len(xs) - 1, round(q * (len(xs) - 1)))] * 1000.0

    return {
        "bus": "mutual TLS + ACL" if secure else "plain TCP",
        "agents": n_agents,
        "processes": len(procs),
        "publishes": publishes,
        "complete": len(complete),
        "all_p50_ms": pct(complete, 0.5),
        "all_p99_ms": pct(complete, 0.99),
        "each_p50_ms": pct(each, 0.5),
        "each_p99_ms": pct(each, 0.99),
    }


# -- 3. checker throughput ----------------------------------------------------------------------


def bench_checker(
    n: int,
    ticks: int,
    per_process: int = 32,
    rate_hz: float | None = None,
    per_sample: bool = True,
) -> dict:
    """Section 3 (CPU time of the benchmark's thread, one core): n agents x ticks telemetry
    ticks, checked one tick at a time, both ways:
    the per-sample path (n JSON messages per tick, parsed one by one into TelemetrySample and
    given to TelemetryChecker.check; skipped when per_sample is False) and the batched path
    (n / per_process telemetry batches per tick, parsed into columns and given to
    TelemetryChecker.check_batches together, as the Zenoh loop checks a drain).

    rate_hz None: the ticks spread evenly over the whole mission, every batch stamped at the
    tick and received at its stamp.  A rate (Hz): the ticks at that rate from the middle of the
    mission, as a live fleet sends them: each process's batch stamped at its own phase within
    the tick (process j of P at j / (P rate_hz) s), its samples there, received 2 to 12 ms after
    its stamp (uniform, seeded)."""

    import numpy as np

    from firmware_sim import wire
    from firmware_sim.evaluator import affine_state
    from service.checker import CheckLimits, TelemetryChecker
    from service.pipeline import load_plan_document
    from service.schemas.plan import parse_plan_document

    doc = parse_plan_document(plan_for(n))
    lp = load_plan_document(doc)
    T = doc.duration_s
    t0 = 1_800_000_000.0
    if rate_hz is None:
        ts = [T * k / (ticks - 1) for k in range(ticks)]
    else:
        ts = [min(T, 0.5 * T + k / rate_hz) for k in range(ticks)]
    ids = [f"a{i:04d}" for i in range(n)]
    starts = list(range(0, n, per_process))
    procs = len(starts)
    rng = np.random.default_rng(16)
    # per process: its stamps (the tick plus its phase) and its agents' states there
    states = []
    for j, lo in enumerate(starts):
        phase = 0.0 if rate_hz is None else j / (procs * rate_hz)
        tj = [min(T, t + phase) for t in ts]
        x, v, a = affine_state(lp.motion_map, tj).apply(
            lp.reference_positions[lo : lo + per_process]
        )
        states.append((tj, x, v, a))
    singles, batches, rx_single, rx_batch = [], [], [], []
    for k in range(ticks):
        tick_singles, tick_batches, tick_rx, tick_brx = [], [], [], []
        for j, lo in enumerate(starts):
            tj, x, v, a = states[j]
            samples = []
            for i in range(x.shape[1]):
                p = tuple(x[k, i].tolist())
                samples.append(
                    wire.TelemetrySample(
                        agent_id=ids[lo + i],
                        t_unix_s=t0 + tj[k],
                        mission_id="m",
                        plan_version=1,
                        state="flying",
                        position=p,
                        velocity=tuple(v[k, i].tolist()),
                        command=tuple((0.2 * a[k, i]).tolist()),
                        command_N=float(0.2 * (a[k, i] ** 2).sum() ** 0.5),
                        command_kind="force",
                        setpoint_position=p,
                        setpoint_velocity=tuple(v[k, i].tolist()),
                        setpoint_acceleration=tuple(a[k, i].tolist()),
                        tracking_error_m=0.0,
                        clock_offset_s=0.0004,  # a flying agent is synchronised (else unsynced)
                        clock_uncertainty_s=0.0002,
                    )
                )
            latency = 0.0 if rate_hz is None else 0.002 + 0.01 * float(rng.random())
            if per_sample:
                tick_singles += [wire.build_telemetry(s) for s in samples]
                tick_rx += [t0 + tj[k] + latency] * len(samples)
            tick_batches.append(wire.build_telemetry_batch(samples, f"agents-{lo}"))
            tick_brx.append(t0 + tj[k] + latency)
        singles.append(tick_singles)
        batches.append(tick_batches)
        rx_single.append(tick_rx)
        rx_batch.append(tick_brx)

    def checker() -> TelemetryChecker:
        # the server's checker: the plan's roster (every agent known) and its map
        return TelemetryChecker(
            CheckLimits.from_plan(doc),
            mission_id="m",
            start_time_unix_s=t0,
            motion_map=lp.motion_map,
            references=dict(zip(ids, map(tuple, lp.reference_positions.tolist()), strict=True)),
        )

    clock = time.thread_time  # CPU time of this thread: the machine is shared, wall time is not
    samples = n * ticks
    out = {
        "agents": n,
        "ticks": ticks,
        "samples": samples,
        "per_process": per_process,
        "rate_hz": rate_hz,
    }
    if per_sample:
        c1 = checker()
        t_parse = t_check = 0.0
        violations = 0
        for k, tick in enumerate(singles):
            a0 = clock()
            batch = [wire.parse_agent_message(b) for b in tick]
            a1 = clock()
            violations += len(c1.check(batch, rx_single[k]))
            a2 = clock()
            t_parse += a1 - a0
            t_check += a2 - a1
        out |= {
            "violations": violations,
            "samples_per_s_parse_and_check": samples / (t_parse + t_check),
            "samples_per_s_check_only": samples / t_check,
            "single_bytes_per_sample": sum(map(len, singles[0])) / n,
        }
    c2 = checker()
    b_parse = b_check = 0.0
    b_violations = 0
    for k, tick in enumerate(batches):
        a0 = clock()
        cols = [wire.parse_telemetry_batch(b) for b in tick]
        a1 = clock()
        # as the Zenoh loop checks a drain: the batches together, one receive time each
        b_violations += len(c2.check_batches(cols, rx_batch[k]))
        a2 = clock()
        b_parse += a1 - a0
        b_check += a2 - a1
    rep = c2.report()
    return out | {
        "batched_violations": b_violations,
        "batched_samples_per_s_parse_and_check": samples / (b_parse + b_check),
        "batched_samples_per_s_check_only": samples / b_check,
        "batched_samples_per_s_parse_only": samples / b_parse,
        "batch_bytes_per_sample": sum(map(len, batches[0])) / n,
        "batched_min_separation_m": rep["min_separation_m"],
        "batched_samples_checked": rep["samples_checked"],
    }


# -- 4. one agent process --------------------------------------------------------------------------


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def bench_agent(
    window_s: float, entry: str = "service.cli", env: dict | None = None, secure: bool = True
) -> dict:
    from firmware_sim import wire
    from service.distribution import DistributionSettings, Distributor
    from service.pipeline import load_plan_document
    from service.schemas.plan import parse_plan_document

    doc = parse_plan_document(plan_for(16))
    X = load_plan_document(doc).reference_positions[0].tolist()
    with tempfile.TemporaryDirectory() as tmp:
        endpoint, creds = _bench_bus(tmp, secure)
        dist = Distributor(
            DistributionSettings(
                data_dir=Path(tmp), fleet="bench", listen=(endpoint,), secure=secure
            )
        )
        dist.open()
        got = []
        sub = dist.session.declare_subscriber(
            wire.all_batches_key("bench"), lambda s: got.append(1)
        )  # (one batch per telemetry tick; the agent hosts one agent here)
        agent = subprocess.Popen(
            [
                sys.executable,
                "-m",
                entry,
                "agent",
                "--id",
                "a00",
                "--reference",
                *map(str, X),
                "--mass-kg",
                "0.2",
                "--max-force-N",
                "2.0",
                "--router",
                endpoint,
                "--public-key",
                dist.public_key_text,
                "--fleet",
                "bench",
                "--rate",
                "50",
                "--log-level",
                "warning",
                *(["--insecure-zenoh"] if creds == "-" else ["--zenoh-credentials", creds]),
            ],
            cwd=ROOT,
            env={**os.environ, **(env or {})},
        )
        try:
            time.sleep(2.0)
            # keep the agent flying for the whole window: repeat the case study
            dist.publish("cost", doc, time.time() + 0.2)
            time.sleep(0.5)
            c0, w0, n0 = _proc_cpu_s(agent.pid), time.monotonic(), len(got)
            time.sleep(window_s)
            c1, w1, n1 = _proc_cpu_s(agent.pid), time.monotonic(), len(got)
            rss = _proc_rss_mb(agent.pid)
        finally:
            agent.terminate()
            agent.wait(10)
            sub.undeclare()
            dist.close()
    return {
        "bus": "mutual TLS + ACL" if secure else "plain TCP",
        "rss_mb": rss,
        "cpu_percent_of_one_core": 100.0 * (c1 - c0) / (w1 - w0),
        "telemetry_hz": (n1 - n0) / (w1 - w0),
        "window_s": window_s,
    }


# -- 5. wire codecs ------------------------------------------------------------------------------


def _per_call_us(fn, number: int, repeat: int = 5) -> float:
    """Best-of-repeat time of one call of fn, us."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, time.perf_counter() - t0)
    return best / number * 1e6


def bench_wire(number: int) -> dict:
    """Per-message cost of the wire codecs, us (number: calls per repetition)."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from firmware_sim import wire
    from firmware_sim.motion_map import MotionMap

    sample = wire.TelemetrySample(
        agent_id="a0003",
        t_unix_s=1_800_000_001.52,
        mission_id="0b6f2f4e-3c1d-4a8e-9d2b-5f7a1c9e0d42",
        plan_version=1_800_000_000_000,
        state=wire.STATE_FLYING,
        position=(1.2512345678901, -0.5034567890123),
        velocity=(0.7512345678901, 0.0123456789012),
        command=(0.3012345678901, -0.0125678901234),
        command_N=0.3014967890123,
        command_kind=wire.COMMAND_FORCE,
        setpoint_position=(1.2523456789012, -0.5045678901234),
        setpoint_velocity=(0.7523456789012, 0.0134567890123),
        setpoint_acceleration=(1.5012345678901, -0.0625678901234),
        tracking_error_m=0.0015678901234,
    )
    data = wire.build_telemetry(sample)
    assert wire.parse_agent_message(data) == sample
    m = MotionMap.from_dict(plan_for(16)["motion_map"])
    key = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))

    def build_env() -> bytes:
        return wire.build_map_envelope(
            m,
            fleet="demo",
            mission_id="0b6f2f4e-3c1d-4a8e-9d2b-5f7a1c9e0d42",
            plan_version=1_800_000_000_000,
            start_time_unix_s=1_800_000_000.0,
            valid_until_unix_s=1_800_000_606.5,
            private_key=key,
        )

    env = build_env()
    public = key.public_key()

    def open_env() -> None:
        wire.verify_map_envelope(wire.parse_map_envelope(env), public)

    return {
        "telemetry_bytes": len(data),
        "telemetry_encode_us": _per_call_us(lambda: wire.build_telemetry(sample), number),
        "telemetry_decode_us": _per_call_us(lambda: wire.parse_agent_message(data), number),
        "stdlib_json_dumps_us": _per_call_us(
            lambda: json.dumps(
                wire.telemetry_dict(sample), sort_keys=True, separators=(",", ":")
            ).encode(),
            number,
        ),
        "stdlib_json_loads_us": _per_call_us(lambda: json.loads(data), number),
        "envelope_bytes": len(env),
        "envelope_build_us": _per_call_us(build_env, max(1, number // 20)),
        "envelope_open_us": _per_call_us(open_env, max(1, number // 20)),
    }


def print_wire(w: dict) -> None:
    print("| message | bytes | encode, us | decode, us |")
    print("|---|---:|---:|---:|")
    print(
        f"| telemetry sample (wire.py) | {w['telemetry_bytes']} | "
        f"{w['telemetry_encode_us']:.2f} | {w['telemetry_decode_us']:.2f} |"
    )
    print(
        f"| telemetry sample, stdlib json.dumps / json.loads, no checks | {w['telemetry_bytes']} | "
        f"{w['stdlib_json_dumps_us']:.2f} | {w['stdlib_json_loads_us']:.2f} |"
    )
    print(
        f"| case-study map envelope: build and sign / parse and verify | {w['envelope_bytes']} | "
        f"{w['envelope_build_us']:.1f} | {w['envelope_open_us']:.1f} |"
    )


def checker_rows(quick: bool) -> list[dict]:
    """Section 3's rows: 1,024 agents in batches of 32, 4,096 in batches of 256 and 10,000 in
    batches of 250 (the live fleet of issue 16: 40 processes), ticks over the whole mission;
    then 10,000 in batches of 250 at 20 Hz (phases and latencies as a live fleet's), batched
    only."""
    q = quick
    return [
        bench_checker(1024, 20 if q else 60),
        bench_checker(4096, 12 if q else 30, per_process=256),
        bench_checker(10000, 8 if q else 30, per_process=250),
        bench_checker(10000, 20 if q else 100, per_process=250, rate_hz=20.0, per_sample=False),
    ]


def print_checker(rows: list[dict]) -> None:
    for c in rows:
        how = "ticks over the mission" if c["rate_hz"] is None else f"ticks at {c['rate_hz']:g} Hz"
        if "samples_per_s_parse_and_check" in c:
            print(
                f"checker: {c['agents']} agents x {c['ticks']} ticks = {c['samples']} samples "
                f"({how}), CPU of one core: {c['samples_per_s_parse_and_check']:,.0f} "
                f"agent-samples/s parsed and checked one message per sample, "
                f"{c['samples_per_s_check_only']:,.0f}/s checking only ({c['violations']} "
                f"violations; {c['single_bytes_per_sample']:.0f} bytes a sample)"
            )
        print(
            f"checker, batched ({c['agents']} agents x {c['ticks']} ticks, {how}, "
            f"{c['per_process']} agents a batch): "
            f"{c['batched_samples_per_s_parse_and_check']:,.0f} agent-samples/s parsed and "
            f"checked, {c['batched_samples_per_s_check_only']:,.0f}/s checking only, "
            f"{c['batched_samples_per_s_parse_only']:,.0f}/s parsing only "
            f"({c['batched_violations']} violations; {c['batch_bytes_per_sample']:.0f} bytes a "
            f"sample; min separation {c['batched_min_separation_m']:.5f} m)"
        )


# -- main ------------------------------------------------------------------------------------------


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], 60.0, sys.argv[6])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--json", action="store_true", help="print all figures as one JSON object")
    ap.add_argument("--wire-only", action="store_true", help="only the wire codecs (section 5)")
    ap.add_argument(
        "--checker-only", action="store_true", help="only the checker throughput (section 3)"
    )
    args = ap.parse_args()
    q = args.quick
    if args.checker_only:
        rows = checker_rows(q)
        if args.json:
            print(json.dumps({"checker": rows}, indent=2))
        else:
            print_checker(rows)
        return 0
    if args.wire_only:
        w = bench_wire(2000 if q else 20000)
        if args.json:
            print(json.dumps({"wire": w}, indent=2))
        else:
            print_wire(w)
        return 0
    out = {
        "map_size": bench_map_size([16, 64, 256, 1024] if q else [16, 64, 256, 1024, 4096]),
        "latency": [
            bench_latency(n, 20 if q else 100, secure=secure)
            for n in (16, 64)
            for secure in (True, False)
        ],
        "checker": checker_rows(q),
        "agent": [
            bench_agent(5.0 if q else 20.0, "service.cli", secure=sec) for sec in (True, False)
        ],
        "wire": bench_wire(2000 if q else 20000),
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        "| agents N | map envelope, bytes | per-agent upload (x, v, a at 50 Hz, float64), bytes |"
    )
    print("|---:|---:|---:|")
    for r in out["map_size"]:
        print(f"| {r['agents']} | {r['map_bytes']} | {r['per_agent_upload_bytes']:,} |")
    print()
    print(
        "| bus | agents | processes | publishes | all agents have it, p50 / p99 ms | "
        "each agent, p50 / p99 ms |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for r in out["latency"]:
        print(
            f"| {r['bus']} | {r['agents']} | {r['processes']} | {r['publishes']} "
            f"({r['complete']} complete)"
            f" | {r['all_p50_ms']:.2f} / {r['all_p99_ms']:.2f} | "
            f"{r['each_p50_ms']:.2f} / {r['each_p99_ms']:.2f} |"
        )
    print()
    print_checker(out["checker"])
    for a in out["agent"]:
        print(
            f"fleet agent (python -m service.cli agent, as fleet demo starts it, {a['bus']}): "
            f"RSS {a['rss_mb']:.1f} MB, CPU {a['cpu_percent_of_one_core']:.2f} % of one core, "
            f"telemetry {a['telemetry_hz']:.1f} Hz over {a['window_s']:g} s"
        )
    print()
    print_wire(out["wire"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
