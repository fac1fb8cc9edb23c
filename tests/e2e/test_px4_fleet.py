"""End to end against 4 real PX4 autopilots (PX4 SITL), from the ground to landing (issue 14).

``fleet serve`` (router, checker), 4 PX4 SITL instances (``tests/px4.py``: skipped where PX4 is
not installed, a failure under ``FLEET_REQUIRE_PX4=1``) and 4 ``fleet bridge`` processes, flown
by the same code as ``fleet demo --px4`` (:func:`service.commands.demo_px4.fly`).  The vehicles
boot disarmed on the ground; each bridge learns where its vehicle stands (the agent's first
setpoint, at ground height), arms it 3 s before t = 0 and streams the map from t = 0: a
certified vertical climb from the ground configuration, the mission, a descent to just above
the ground and, when the plan says ``"end": "land"``, PX4's own landing and disarm.

The scenario is ``examples/paper_case_study_3d_px4.json`` where it is committed (the case study
for the PX4 SIH profile), else the one below: four vehicles on a 6 m square on the ground climb
5 m, translate 8.9 m and descend to 0.7 m above the ground.

What is asserted: no ``silent`` report, no lost agent, no ``clock`` violation (the checker
watched real PX4 clocks through the bridges' fits); every vehicle stood on the ground, was armed
and flew the map from t = 0; with a landing map, every vehicle landed, near its final pose's xy;
the only ``thrust_min`` and ``domain`` violations are those of vehicles standing on the ground
before t = 0 (the checker judges 'waiting' samples as flying ones: a disarmed vehicle's 0 N and
its centre at the ground configuration's z = 0, the domain's floor).  The worst tracking error,
overall and per phase, is recorded (printed; docs/benchmarks.md, "PX4 SITL flights") and
asserted against the plan's own budget, which the profile says was measured against PX4
(``fleet calibrate``).  The checker's reaction is ``report``, so the flight goes on to
its landing whatever it finds.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from firmware_sim import wire
from service.commands import demo_px4
from service.commands.demo_harness import DemoRun
from service.commands.fleet_listeners import FleetListener

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "paper_case_study_3d_px4.json"

SQUARE: dict[str, Any] = {
    "name": "px4_ground_square",
    "description": "Four PX4 SITL quadrotors (SIH quadx, about 1 kg, 20 N) on a 6 m square on "
    "the ground climb 5 m in 10 s, translate 8.9 m in 14 s and descend to 0.7 m above the ground "
    "in 10 s (peaks about 1 m/s): far inside PX4's limits; a 1.5 m tracking budget covers PX4's "
    "hover with GPS and EKF noise, and the 6 m spacing covers twice the budget.",
    "dim": 3,
    "agents": {
        "positions": [[-3.0, -3.0, 0.3], [3.0, -3.0, 0.3], [-3.0, 3.0, 0.3], [3.0, 3.0, 0.3]],
        "radius_m": 0.25,
        "mass_kg": 1.0,
    },
    "limits": {
        "min_thrust_N": 2.0,
        "max_thrust_N": 20.0,
        "min_separation_m": 1.0,
        "tracking_error_m": 1.5,
    },
    "start": {"center": [0.0, 0.0, 0.3], "size": [6.2, 6.2, 0.2], "yaw_deg": 0.0},
    "goal": {"center": [8.0, 4.0, 1.0], "size": [6.2, 6.2, 0.2], "yaw_deg": 0.0},
    "obstacles": [],
    "domain": {
        "polygon": [[-15.0, -15.0], [25.0, -15.0], [25.0, 20.0], [-15.0, 20.0]],
        "z_range": [-3.0, 20.0],
    },
    "route": [
        {"name": "climb", "move_to": [0.0, 0.0, 5.3], "duration_s": 10.0},
        {"name": "translate", "move_to": [8.0, 4.0, 5.3], "duration_s": 14.0},
        {"name": "descend", "move_to": [8.0, 4.0, 1.0], "duration_s": 10.0},
    ],
}
"""The scenario flown where the case study for PX4 is not committed; ``"end": "land"`` is added
where the scenario schema has it."""


class Tracking(FleetListener):
    """(mission time s, agent, state, tracking error m, thrust N, z m) of every sample."""

    def __init__(self, endpoint: str, fleet: str, credentials: Any = None) -> None:
        super().__init__(endpoint, fleet, credentials=credentials)
        self.rows: list[tuple[float, str, str, float, float, float]] = []
        self.start: float | None = None

        def keep(s: wire.TelemetrySample, _payload: bytes) -> None:
            if self.start is not None and s.mission_id is not None:
                self.rows.append((s.t_unix_s - self.start, s.agent_id, s.state,
                                  s.tracking_error_m, s.command_N, s.position[2]))  # fmt: skip

        self._subscribe_telemetry(keep)


def by_phase(rows, phases) -> list[tuple[str, float, float, int]]:
    """(phase name, worst error m, 95th percentile m, samples) of the flying samples."""
    out = []
    for ph in phases:
        t0, t1 = ph["t0_s"], ph["t0_s"] + ph["duration_s"]
        errs = sorted(r[3] for r in rows if r[2] == wire.STATE_FLYING and t0 <= r[0] < t1)
        if errs:
            out.append((ph["name"], errs[-1], errs[int(0.95 * (len(errs) - 1))], len(errs)))
    return out


def _scenario(count: int) -> dict[str, Any]:
    from service.schemas.scenario import ScenarioModel

    if EXAMPLE.is_file():
        return demo_px4.subset_scenario(json.loads(EXAMPLE.read_text()), count)
    sc = json.loads(json.dumps(SQUARE))
    if "end" in ScenarioModel.model_fields:
        sc["end"] = "land"
    return sc


def test_four_px4_vehicles_fly_from_the_ground_to_landing(tmp_path, px4_sitl) -> None:
    count = 4
    instances = px4_sitl(count)
    scenario = _scenario(count)
    run = DemoRun(scenario, tmp_path / "data", fleet="px4fleet")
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
        report = demo_px4.fly(run, instances, say=say, log_dir=tmp_path)
    finally:
        if tracking is not None:
            tracking.close()
        run.stop()
    print("\n".join(lines))
    plan = json.loads((run.data_dir / "demo-plan.json").read_text())
    phases = plan.get("phases", [])
    assert tracking is not None
    for name, worst_m, p95_m, n in by_phase(tracking.rows, phases):
        print(f"phase {name:<10} worst {worst_m:.3f} m, p95 {p95_m:.3f} m over {n} samples")
    logs = {Path(p).stem: Path(p).read_text(errors="replace") for p in report["bridge_logs"]}
    checks = sorted({v["check"] for v in report["violations"]})
    worst = report["max_tracking_error_m"]
    budget = report["limits"]["tracking_budget_m"]
    print(
        f"scenario {scenario['name']}: {report['violation_count']} violations {checks}, worst "
        f"tracking error {worst:.3f} m (budget {budget} m) at "
        f"{report['max_tracking_error']['t_mission_s']} s, min separation "
        f"{report['min_separation_m']:.3f} m, thrust max {report.get('max_thrust_N')} N, "
        f"in goal {report['agents_in_goal']}, landed {report['landed']}"
    )
    for name, text in logs.items():
        tail = [ln for ln in text.splitlines() if "stopped after" in ln or "landed" in ln]
        print(name, tail[-2:])

    # no false silent or lost report: the checker saw every vehicle on one clock
    assert "silent" not in checks and "clock" not in checks, report["violations"][:10]
    assert report["lost_agents"] == []
    assert report["agents_seen"] == count
    # every vehicle armed shortly before t = 0 and flew the map from the ground
    for name, text in logs.items():
        assert "is at ground height" in text, f"{name}: not a ground start\n{text[-2000:]}"
        assert "vehicle link active: armed and in OFFBOARD" in text, text[-3000:]
        assert "joined mission" in text, text[-3000:]
        assert "max thrust 20 N" in text, text[-3000:]  # the airframe's, honest newtons
    if plan["motion_map"].get("end") == "land":
        landed = report["landed"]
        assert sorted(landed) == sorted(run.agent_ids())
        # every vehicle reported itself landed, and the checker watched it land
        assert set(report["final_states"].values()) == {wire.STATE_LANDED}, report["final_states"]
        assert all(p is not None for p in landed.values()), landed
        final = report["final_positions"]
        for aid, p in landed.items():
            assert p is not None
            # on the ground under where the map ended (PX4 lands where it is)
            assert math.dist(p[:2], final[aid][:2]) < 1.0 + budget, (aid, p, final[aid])
            # (its height estimate drifts 0.2 to 0.6 m on the ground, docs/mavlink.md: the
            # position when it reported itself landed may sit that much above the last one;
            # 0.23 m was seen in a CI run)
            assert p[2] < final[aid][2] + 0.6, (aid, p, final[aid])
    # the only other violations allowed: those of a vehicle standing on the ground before its
    # take-off (the checker judges thrust and the domain in 'waiting': a disarmed vehicle's
    # 0 N, its centre at the ground configuration's z = 0 with the domain's floor there)
    takeoff_end = phases[0]["t0_s"] + phases[0]["duration_s"] if phases else 0.0
    for v in report["violations"]:
        if v["check"] in ("thrust_min", "domain"):
            assert v["t_mission_s"] < min(0.5, takeoff_end), v
    name = plan["scenario"].get("vehicle")
    if name:
        from firmware_sim.vehicle_profile import load_profile

        profile = load_profile(name)
        # the budget was measured against PX4 (fleet calibrate): the flight must meet it
        assert profile.budget_source.startswith("measured"), profile.budget_source
        assert worst <= budget + report["limits"]["tracking_slack_m"], worst
        assert "tracking" not in checks, report["violations"][:10]
    assert len(report["final_positions"]) == count
