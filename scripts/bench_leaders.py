"""Leaders mode against map mode on the case study.

Default: the followers' worst distance from the plan for a stream delayed by 0 to 90 ms (a
delay relay in front of every leader state), on the fake clock of
tests/firmware_sim/test_follower.py (the real FollowerBlock and vehicle model), and the
certified bound.  Writes docs/img/leaders_latency.png.

--live: ``fleet demo`` of the 2-D and the 3-D case study in both modes (16 agent processes, the
same agents), with a Zenoh subscriber on the demo's router counting the bytes put on each kind
of key (maps, briefs, leaders' states, telemetry batches): the report's figures side by side.

Run: .venv/bin/python scripts/bench_leaders.py [--live]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from firmware_sim import wire  # noqa: E402
from service.pipeline import plan_scenario  # noqa: E402
from tests.firmware_sim.test_follower import fly  # noqa: E402


def live() -> int:
    """The --live table (module doc)."""
    import socket
    import subprocess
    import threading
    import time
    from collections import Counter

    from firmware_sim import zlink

    rows = []
    for name in ("paper_case_study.json", "paper_case_study_3d.json"):
        for mode in ("map", "leaders"):
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                port = sock.getsockname()[1]
            proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "demo", "--json", "--quiet",
                 "--scenario", str(ROOT / "examples" / name), "--mode", mode,
                 "--insecure-zenoh", "--router-port", str(port), "--fleet", "bench"],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            )  # fmt: skip
            counts: Counter[str] = Counter()
            lock = threading.Lock()

            def count(sample, counts=counts, lock=lock) -> None:
                kind = str(sample.key_expr).split("/")[2]
                with lock:
                    counts[kind] += len(sample.payload.to_bytes())

            session = zlink.open_client([f"tcp/127.0.0.1:{port}"], retry_for_s=60.0)
            sub = session.declare_subscriber("fleet/bench/**", count)
            t0 = time.time()
            out, _ = proc.communicate(timeout=600)
            sub.undeclare()
            session.close()
            report = json.loads(out)
            rows.append((name, mode, report, dict(counts), time.time() - t0))
    print(
        "| scenario | mode | violations | in goal | min separation, m | max tracking, mm "
        "(agent) | map (and stops), B | briefs, B | leader states, kB | telemetry, kB |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, mode, r, c, _wall in rows:
        worst = r["max_tracking_error"]
        print(
            f"| {'3-D' if '3d' in name else '2-D'} | {mode} | {r['violation_count']} | "
            f"{len(r['agents_in_goal'])} of {r['agents_seen']} | {r['min_separation_m']:.4f} | "
            f"{r['max_tracking_error_m'] * 1e3:.2f} ({worst['agents'][0]}) | "
            f"{c.get('missions', 0)} | {c.get('briefs', 0)} | {c.get('leaders', 0) / 1e3:.1f} | "
            f"{c.get('batches', 0) / 1e3:.0f} |"
        )
    return 0


def main() -> int:
    if "--live" in sys.argv[1:]:
        return live()
    sc = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    sc["mode"] = "leaders"
    p = plan_scenario(sc)
    lp = p.leaders
    assert lp is not None
    delays = [0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.09]
    rows = []
    for d in delays:
        block, worst, states = fly(p, latency_s=d)
        rows.append((d, worst, wire.STATE_LEADERS_LOST in states, block.joined is not None))
        print(
            f"delay {d * 1e3:5.1f} ms: followers' worst {worst * 1e3:7.2f} mm, joined "
            f"{block.joined is not None}, lost {wire.STATE_LEADERS_LOST in states}"
        )
    _, silent_one, _ = fly(p, silent={2}, silent_from_s=2.0)
    print(f"one leader of 4 silent from t = 2 s: worst {silent_one * 1e3:.2f} mm")
    map_bytes = len(json.dumps(p.motion_map.to_dict()).encode())
    print(
        f"certified bound {lp.follower_budget_m * 1e3:.1f} mm (A {lp.accel_bound_mps2:.2f} "
        f"m/s^2, H {lp.horizon_s * 1e3:.0f} ms, amplification {lp.amplification:.2f})"
    )
    per_state = 171
    rate_hz = 1 / lp.stream_period_s
    stream_kb_s = len(lp.agents) * per_state * rate_hz / 1e3
    print(
        f"wire: map mode one map of about {map_bytes} B per version (+ envelope); leaders "
        f"mode a 510 B brief + {len(lp.agents)} x {per_state} B x {rate_hz:.0f} Hz = "
        f"{stream_kb_s:.1f} kB/s"
    )
    fig, ax = plt.subplots(figsize=(6, 3.6))
    joined = [r for r in rows if r[3] and not r[2]]  # a lost follower stopped: off the plan
    ax.plot([r[0] * 1e3 for r in joined], [r[1] * 1e3 for r in joined], "o-", label="followers")
    ax.axhline(lp.follower_budget_m * 1e3, color="r", ls="--", label="certified budget")
    ax.axvline(lp.latency_s * 1e3, color="g", ls=":", label="latency bound")
    ax.set_xlabel("stream delay, ms")
    ax.set_ylabel("worst distance from the plan, mm")
    ax.set_title("Case study, 4 leaders, 12 followers")
    ax.legend()
    fig.tight_layout()
    fig.savefig(ROOT / "docs" / "img" / "leaders_latency.png", dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
