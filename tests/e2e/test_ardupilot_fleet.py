"""End to end against real ArduCopter autopilots (ArduCopter SITL), from the ground to landing
(issue 20): 4 ArduCopters, and a mixed fleet of 2 PX4 and 2 ArduCopters flying one map.

``fleet serve`` (router, checker), the SITL instances (``tests/ardupilot.py``,
``tests/px4.py``: skipped where the binaries are absent, failures under
``FLEET_REQUIRE_ARDUPILOT=1`` / ``FLEET_REQUIRE_PX4=1``) and one ``fleet bridge`` each, flown
by the code of ``fleet demo --ardupilot`` and ``fleet demo --px4 --ardupilot``
(:func:`service.commands.demo_px4.fly`).  Each bridge picks its vehicle's dialect from the
HEARTBEAT.  An ArduCopter stands disarmed on the ground; its bridge arms it in GUIDED 6 s before
t = 0 and sends NAV_TAKEOFF to 1 m (a landed ArduCopter follows no setpoint); the map's
setpoints take over once it is off the ground and the map's climb has reached it; at the end of
the certified descent the bridge asks for LAND and the vehicle disarms itself on the ground.

What is asserted, for each fleet: 0 violations (the checker's reaction is ``report``, so the
flight goes on whatever it finds), no lost agent, every vehicle in the goal box and landed under
its final pose, the worst tracking error within the plan's budget, each bridge on the dialect
of its vehicle, ArduCopters' GUID_TIMEOUT set to 1 s and read back, and their flight links
signed (a key of their own each, loaded over SERIAL0: service/ardupilot_sitl.py).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from firmware_sim import wire
from service.ardupilot_sitl import start_ardupilot
from service.commands import demo_px4
from service.commands.demo_harness import DemoRun
from service.px4_sitl import start_px4
from tests.ardupilot import require_ardupilot
from tests.e2e.test_px4_fleet import Tracking, by_phase
from tests.px4 import require_px4

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("n_px4", "n_ardupilot", "example"),
    [(0, 4, "paper_case_study_3d_ardupilot"), (2, 2, "paper_case_study_3d_mixed")],
    ids=["ardupilot", "mixed"],
)
def test_real_autopilots_fly_the_case_study_from_the_ground_to_landing(
    tmp_path, n_px4: int, n_ardupilot: int, example: str
) -> None:
    count = n_px4 + n_ardupilot
    px4_build = require_px4() if n_px4 else None
    ap_build = require_ardupilot()
    scenario = demo_px4.subset_scenario(
        json.loads((ROOT / "examples" / f"{example}.json").read_text()), count
    )
    run = DemoRun(scenario, tmp_path / "data", fleet="apfleet")
    lines: list[str] = []
    tracking: Tracking | None = None

    def say(text: str) -> None:
        lines.append(text)
        if tracking is not None and tracking.start is None and run.start_time_unix_s:
            tracking.start = run.start_time_unix_s

    try:
        run.start_server()
        created = run.submit()
        assert created["certificate"]["ok"], created["certificate"]
        tracking = Tracking(run.endpoint, run.fleet, run.checker_credentials)
        with contextlib_stack(n_px4, n_ardupilot, tmp_path, px4_build, ap_build) as instances:
            report = demo_px4.fly(run, instances, say=say, log_dir=tmp_path)
    finally:
        if tracking is not None:
            tracking.close()
        run.stop()
    print("\n".join(lines))
    plan = json.loads((run.data_dir / "demo-plan.json").read_text())
    assert tracking is not None
    for name, worst_m, p95_m, n in by_phase(tracking.rows, plan.get("phases", [])):
        print(f"phase {name:<10} worst {worst_m:.3f} m, p95 {p95_m:.3f} m over {n} samples")
    worst = report["max_tracking_error_m"]
    budget = report["limits"]["tracking_budget_m"]
    print(
        f"{example}: {report['violation_count']} violations, worst tracking error {worst:.3f} m "
        f"(budget {budget} m), min separation {report['min_separation_m']:.3f} m, thrust max "
        f"{report.get('max_thrust_N')} N, in goal {report['agents_in_goal']}"
    )
    logs = {Path(p).stem: Path(p).read_text(errors="replace") for p in report["bridge_logs"]}
    assert report["violation_count"] == 0, report["violations"][:10]
    assert report["lost_agents"] == []
    assert report["agents_seen"] == count
    assert len(report["agents_in_goal"]) == count
    assert worst <= budget
    ids = run.agent_ids()
    for k, aid in enumerate(ids):
        text = logs[f"bridge_{aid}"]
        assert "joined mission" in text, text[-3000:]
        if k < n_px4:
            assert "armed and in OFFBOARD" in text, text[-3000:]
        else:
            assert "NAV_TAKEOFF accepted" in text, text[-3000:]
            assert "off the ground; armed and in GUIDED" in text, text[-3000:]
            assert "GUID_TIMEOUT = 1 s confirmed" in text, text[-3000:]
            # its flight link is signed: ArduPilot takes only the frames its bridge signs
            assert "MAVLink 2 signing on" in text, text[-3000:]
            assert "refused by signing" not in text, text[-3000:]
    landed = report["landed"]
    assert set(report["final_states"].values()) == {wire.STATE_LANDED}, report["final_states"]
    final = report["final_positions"]
    for aid in ids:
        p = landed[aid]
        assert p is not None, aid
        assert math.dist(p[:2], final[aid][:2]) < 1.0 + budget, (aid, p, final[aid])
        assert p[2] < final[aid][2] + 0.6, (aid, p, final[aid])


def contextlib_stack(n_px4, n_ardupilot, base, px4_build, ap_build):
    """PX4 instances first, then ArduCopter ones (agents in that order), all stopped on exit."""
    import contextlib

    @contextlib.contextmanager
    def both():
        with contextlib.ExitStack() as stack:
            out = []
            if n_px4:
                out += stack.enter_context(start_px4(n_px4, base / "px4", build=px4_build))
            keys = [os.urandom(32) for _ in range(n_ardupilot)]
            out += stack.enter_context(
                start_ardupilot(n_ardupilot, base / "ardupilot", build=ap_build, signing_keys=keys)
            )
            yield out

    return both()
