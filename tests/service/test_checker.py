"""service.checker on its own: the rules without Zenoh, and the report's summary for people."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import Polygon, box

from firmware_sim import wire
from firmware_sim.agent import AgentCore, AgentSpec
from firmware_sim.vehicles import PointMass2D
from service.checker import (
    CheckLimits,
    MonitorConfigError,
    Obstacle,
    TelemetryChecker,
    summary_text,
)
from tests.firmware_sim.stop_case import case_study, map_bytes, received, stop_bytes

T0 = 1_800_000_000.0


def _sample(agent: str, t: float, x: float, y: float) -> wire.TelemetrySample:
    return wire.TelemetrySample(
        agent_id=agent,
        t_unix_s=t,
        mission_id="m1",
        plan_version=1,
        state=wire.STATE_FLYING,
        position=(x, y),
        velocity=(0.0, 0.0),
        command=(0.5, 0.0),
        command_N=0.5,
        command_kind="force",
        setpoint_position=(x, y),
        setpoint_velocity=(0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0),
        tracking_error_m=0.0,
    )


def test_the_checker_imports_no_zenoh() -> None:
    code = "import sys, service.checker\nprint('zenoh' in sys.modules)\n"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"


def test_summary_text_gives_the_headline_figures_and_each_violation() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    new = checker.check([_sample("a00", T0 + 1.0, 0.0, 0.0), _sample("a01", T0 + 1.0, 0.05, 0.0)])
    assert [v.check for v in new] == ["separation"]
    text = summary_text(checker.report())
    lines = text.splitlines()
    assert lines[0] == "agents seen      2"
    assert lines[1] == "samples checked  2"
    assert "min separation   0.0500 m at t = 1.00 s (a00 / a01)  (limit 0.1 m)" in lines
    assert "max force        0.5000 N  (limit 2.0 N)" in lines
    assert "violations       1" in lines
    assert lines[-1].startswith("  separation a00,a01: t = 1.000 s: a00 and a01 are 0.05 m")
    assert not any(line.startswith("refused") for line in lines)
    checker.note_misaddressed("a01", "a00", T0 + 1.0)
    checker.check([_sample("a00", T0 + 1e6, 0.0, 0.0)], [T0 + 1.1])
    checker.violations_dropped = 4
    lines = summary_text(checker.report()).splitlines()
    assert "refused          2 messages (misaddressed 1, stamp 1)" in lines
    assert "violations       5 (1 listed)" in lines


def test_each_obstacle_violation_names_the_obstacle_that_was_touched() -> None:
    # two agents in two different obstacles in one batch: each episode's key and message carry
    # the obstacle that agent touched
    limits = CheckLimits(
        dim=2,
        min_separation_m=0.01,
        max_force_N=2.0,
        radius_m=0.1,
        obstacles=(
            Obstacle("west", box(-3.0, -1.0, -1.0, 1.0), None),
            Obstacle("east", box(1.0, -1.0, 3.0, 1.0), None),
        ),
    )
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    new = checker.check([_sample("a00", T0, -2.0, 0.0), _sample("a01", T0, 0.95, 0.0)])
    got = sorted((v.check, v.agents, v.message) for v in new)
    assert got == [
        ("obstacle", ("a00", "west"), "t = 0.000 s: a00 at (-2.000, 0.000) touches obstacle west "
         "(radius 0.1 m)"),
        ("obstacle", ("a01", "east"), "t = 0.000 s: a01 at (0.950, 0.000) touches obstacle east "
         "(radius 0.1 m)"),
    ]  # fmt: skip


def _stream(checker: TelemetryChecker, agent: str, t0: float, lag_s, n: int, x: float = 0.0):
    """n samples of one agent at 50 Hz from t0, each received lag_s(k) s after its stamp."""
    out = []
    for k in range(n):
        t = t0 + k * 0.02
        out += checker.check([_sample(agent, t, x, 0.0)], [t + lag_s(k)])
    return out


def test_a_clock_behind_is_a_clock_violation_and_jitter_is_not() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    # an honest agent: 1 ms latency with stalls of up to 0.4 s in every third sample
    assert _stream(checker, "good", T0, lambda k: 0.4 if k % 3 == 0 else 0.001, 60) == []
    # a clock 0.25 s behind: every sample looks 0.25 s old when it arrives
    new = _stream(checker, "skewed", T0, lambda k: 0.251, 30, x=5.0)
    assert [(v.check, v.agents) for v in new] == [("clock", ("skewed",))]
    v = new[0]
    assert v.value == pytest.approx(0.251) and v.limit == 0.1 and v.unit == "s"
    assert v.t_unix_s == pytest.approx(T0 + 9 * 0.02)  # the tenth sample fills the window
    assert "clock is behind" in v.message
    assert checker.report()["limits"]["clock_latency_s"] == 0.1


def test_a_backlog_flushed_after_a_partition_is_delivery_not_a_clock_behind() -> None:
    """A session the router kept through a 3 s cut sends its queue when the link is back: 150
    samples stamped over 3 s arrive within 20 ms. Their lags fall by 20 ms per sample, which no
    clock does; a clock behind by as much holds its lag steady (and is still caught)."""
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    assert _stream(checker, "a00", T0, lambda k: 0.002, 20) == []
    cut_end = T0 + 0.4 + 3.0
    backlog = _stream(checker, "a00", T0 + 0.4, lambda k: cut_end - (T0 + 0.4 + k * 0.02), 150)
    assert backlog == [], [v.message for v in backlog]
    assert _stream(checker, "a00", cut_end + 0.02, lambda k: 0.002, 20) == []
    # the same lag, held steady with up to 30 ms of jitter: a clock 0.5 s behind
    steady = _stream(checker, "late", T0, lambda k: 0.5 + 0.03 * (k % 2), 30, x=5.0)
    assert [(v.check, v.agents) for v in steady] == [("clock", ("late",))]


def test_a_clock_ahead_is_caught_at_its_first_sample_and_the_episode_ends_when_it_agrees() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    new = _stream(checker, "fast", T0, lambda k: -0.25, 5)
    assert len(new) == 1 and new[0].check == "clock" and new[0].value == pytest.approx(-0.25)
    assert "ahead" in new[0].message and new[0].t_unix_s == T0
    assert _stream(checker, "fast", T0 + 1.0, lambda k: 0.001, 5) == []  # fixed: episode closed
    again = _stream(checker, "fast", T0 + 2.0, lambda k: -0.25, 2)
    assert len(again) == 1  # a new episode


def test_without_receive_times_there_is_no_clock_check() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    assert checker.check([_sample("a00", T0 + 100.0, 0.0, 0.0)]) == []
    with pytest.raises(ValueError):
        checker.check([_sample("a00", T0, 0.0, 0.0)], [])  # one receive time per sample


def _state(agent: str, state: str, mission: str | None, x: float) -> wire.TelemetrySample:
    s = _sample(agent, T0, x, 0.0)
    return wire.TelemetrySample(**{**s.__dict__, "state": state, "mission_id": mission})


def test_readiness_names_each_agent_that_is_missing_busy_not_holding_or_out_of_place() -> None:
    from service.checker import readiness_problems

    ids = [f"a{i:02d}" for i in range(7)]
    setpoints = np.array([[float(i), 0.0] for i in range(7)])
    now = T0 + 0.1
    latest = {
        "a00": (_state("a00", wire.STATE_IDLE, None, 0.001), now),  # ready: idle, in place
        "a01": (_state("a01", wire.STATE_WAITING, "m1", 1.0), now),  # ready: waiting for m1
        # a02: nothing at all (missing); a03: a token but its telemetry is stale (silent)
        "a03": (_state("a03", wire.STATE_IDLE, None, 3.0), now - 5.0),
        "a04": (_state("a04", wire.STATE_FLYING, "other", 4.0), now),
        "a05": (_state("a05", wire.STATE_MISSED_START, "m1", 5.0), now),
        "a06": (_state("a06", wire.STATE_AT_GOAL, "old", 6.5), now),  # 0.5 m off
    }
    out = readiness_problems(
        ids,
        setpoints,
        latest,
        {"a00", "a01", "a03"},
        mission_id="m1",
        now_unix_s=now,
        budget_m=0.02,
        fresh_s=1.0,
    )
    got = {p.agent_id: p.problem for p in out}
    assert got == {
        "a02": "missing",
        "a03": "silent",
        "a04": "other_mission",
        "a05": "not_holding",
        "a06": "out_of_place",
    }
    off = next(p for p in out if p.agent_id == "a06")
    assert off.distance_m == pytest.approx(0.5) and off.budget_m == 0.02
    assert "out of place by 0.5 m against a budget of 0.02 m" in off.message
    # all in place: nothing to say
    ready = {k: v for k, v in latest.items() if k in ("a00", "a01")}
    assert (
        readiness_problems(
            ids[:2],
            setpoints[:2],
            ready,
            set(),
            mission_id="m1",
            now_unix_s=now,
            budget_m=0.02,
            fresh_s=1.0,
        )
        == []
    )


def test_a_resumed_checker_keeps_the_stored_report_and_shows_the_outage() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    first = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    first.check([_sample("a00", T0 + 1.0, 0.0, 0.0), _sample("a01", T0 + 1.0, 0.05, 0.0)])
    stored = first.report() | {"final": False, "checked_until_unix_s": T0 + 1.5}
    again = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    again.resume(stored, T0 + 1.5, T0 + 4.0)
    again.check([_sample("a00", T0 + 4.1, 0.0, 0.0), _sample("a01", T0 + 4.1, 0.5, 0.0)])
    rep = again.report()
    assert [v["check"] for v in rep["violations"]] == ["separation"]  # the stored one
    assert rep["violation_count"] == 1
    assert rep["samples_checked"] == 4
    assert rep["min_separation_m"] == pytest.approx(0.05)  # the stored figure is the worst
    assert rep["outages"] == [{"start_unix_s": T0 + 1.5, "end_unix_s": T0 + 4.0, "cause": "server"}]
    assert rep["final_positions"]["a01"] == [0.5, 0.0]  # the newest
    assert rep["agent_ids"] == ["a00", "a01"] and rep["server_restarts"] == 1
    # a later, worse figure replaces the stored one
    again.check([_sample("a00", T0 + 4.2, 0.0, 0.0), _sample("a01", T0 + 4.2, 0.01, 0.0)])
    assert again.report()["min_separation_m"] == pytest.approx(0.01)


# -- a stopped mission is judged against its stop ----------------------------------------------


def _stopped_mission_checker(cs, t_h: float) -> TelemetryChecker:
    checker = TelemetryChecker(
        CheckLimits.from_plan(cs.doc),
        mission_id="m1",
        start_time_unix_s=T0,
        motion_map=cs.motion_map,
        references={f"a{i:02d}": tuple(x) for i, x in enumerate(cs.X)},
    )
    stop = checker.stop(t_h)
    assert stop.t_h_s == t_h and checker.stopped is stop
    return checker


def _fly_case_study(cs, vms, t_to: float, checker: TelemetryChecker) -> None:
    """The case study's agents (each holding vms[i]) at 50 Hz from t = 0 to t_to, each tick's
    samples checked as one batch."""
    cores = [
        AgentCore(AgentSpec(f"a{i:02d}", tuple(x)), PointMass2D(0.2, 2.0), T0)
        for i, x in enumerate(cs.X)
    ]
    for k in range(round(t_to * 50) + 1):
        t = T0 + k / 50
        checker.check([core.tick(vm, t) for core, vm in zip(cores, vms, strict=True)])


def test_a_stopped_mission_that_follows_its_stop_has_no_violation() -> None:
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    checker = _stopped_mission_checker(cs, t_h)
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    _fly_case_study(cs, [stopped] * len(cs.X), t_h + 2.0, checker)
    assert checker.violations == []
    assert checker.report()["samples_checked"] == 16 * round((t_h + 2.0) * 50 + 1)


def test_an_agent_that_keeps_flying_the_map_after_a_stop_is_a_tracking_violation() -> None:
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    checker = _stopped_mission_checker(cs, t_h)
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    rogue = received(map_bytes(T0, T0 + 100.0))  # never got the stop: flies on, says "flying"
    vms = [rogue if i == 3 else stopped for i in range(len(cs.X))]
    _fly_case_study(cs, vms, t_h + 2.0, checker)
    tracking = [v for v in checker.violations if v.check == "tracking"]
    assert [v.agents for v in tracking] == [("a03",)]
    assert "off its stop setpoint" in tracking[0].message
    assert t_h < tracking[0].t_mission_s < t_h + 0.2
    assert all("a03" in v.agents for v in checker.violations)


def test_a_checker_without_the_map_cannot_judge_a_stop() -> None:
    cs = case_study()
    checker = TelemetryChecker(CheckLimits.from_plan(cs.doc), mission_id="m1")
    with pytest.raises(MonitorConfigError, match="motion_map, references, start_time_unix_s"):
        checker.stop(1.0)
    full = _stopped_mission_checker(cs, 3.0)
    assert full.stop(3.5).t_h_s == 3.0  # a later stop keeps the earlier t_h
    assert full.stop(2.0).t_h_s == 2.0


def test_the_reaction_is_called_once_on_the_first_violation_and_once_on_a_lost_agent() -> None:
    calls: list[tuple[str, str]] = []
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    checker = TelemetryChecker(
        limits,
        mission_id="m1",
        start_time_unix_s=T0,
        on_reaction=lambda event, v: calls.append((event, v.check)),
    )
    assert checker.check([_sample("a", T0, 0.0, 0.0), _sample("b", T0, 1.0, 0.0)]) == []
    assert calls == []
    # too close: a separation violation, and the reaction is called with it
    new = checker.check([_sample("a", T0 + 0.02, 0.0, 0.0), _sample("b", T0 + 0.02, 0.05, 0.0)])
    assert [v.check for v in new] == ["separation"] and calls == [("violation", "separation")]
    # a second violation (too much force) is reported, the reaction is not called again
    forceful = replace(_sample("c", T0 + 0.04, 5.0, 5.0), command=(3.0, 0.0), command_N=3.0)
    assert [v.check for v in checker.check([forceful])] == ["force"]
    assert calls == [("violation", "separation")]
    # a lost agent is its own event: once
    checker.check([_sample("a", T0 + 1.0, 0.0, 0.0), _sample("c", T0 + 1.0, 5.0, 5.0)])
    assert {v.check for v in checker.check_silence(T0 + 1.1)} == {"silent"}  # b went quiet
    checker.check_silence(T0 + 3.0)
    assert calls == [("violation", "separation"), ("agent_lost", "silent")]
    assert checker.reacted == {"violation", "agent_lost"}


def test_a_failing_reaction_does_not_stop_the_checking() -> None:
    def boom(event: str, v: wire.Violation) -> None:
        raise RuntimeError("publisher down")

    checker = TelemetryChecker(
        CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0), on_reaction=boom
    )
    new = checker.check([_sample("a", T0, 0.0, 0.0), _sample("b", T0, 0.05, 0.0)])
    assert [v.check for v in new] == ["separation"] and len(checker.violations) == 1


def test_a_map_that_lands_is_judged_in_the_goal_where_its_descent_begins() -> None:
    import json
    from pathlib import Path

    from firmware_sim.evaluator import evaluate
    from service.commands.common import reference_positions
    from service.distribution import motion_map_of
    from service.pipeline import safe_plan_document
    from service.scenario import LAND_PHASE

    root = Path(__file__).resolve().parents[2]
    raw = json.loads((root / "examples" / "paper_case_study_3d_px4.json").read_text())
    plan = safe_plan_document(raw)
    limits = CheckLimits.from_plan(plan)
    assert plan.phases[-1].name == LAND_PHASE and limits.goal_at_s == plan.phases[-1].t0_s
    m = motion_map_of(plan)
    X = [tuple(p) for p in reference_positions(plan).tolist()]

    def flown(t_end: float) -> TelemetryChecker:
        checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
        for k in range(0, int(t_end * 10) + 1):
            t = k / 10
            samples = []
            for i, Xi in enumerate(X):
                x, v, _ = evaluate(m, t, Xi)
                samples.append(
                    wire.TelemetrySample(
                        agent_id=f"a{i:02d}", t_unix_s=T0 + t, mission_id="m1", plan_version=1,
                        state=wire.STATE_FLYING, position=tuple(x), velocity=tuple(v),
                        command=(0.0, 0.0, 10.0), command_N=10.0, command_kind="thrust",
                        setpoint_position=tuple(x), setpoint_velocity=tuple(v),
                        setpoint_acceleration=(0.0, 0.0, 0.0), tracking_error_m=0.0,
                    )
                )  # fmt: skip
            checker.check(samples)
        return checker

    landed = flown(m.duration_s).report()
    assert landed["agents_in_goal"] == [f"a{i:02d}" for i in range(len(X))]
    # on the ground, below the goal box: judged where the descent began, not there
    low = max(p[2] for p in landed["final_positions"].values())
    assert low < raw["goal"]["center"][2] - raw["goal"]["size"][2] / 2
    # a flight that never reached the descent is judged where it is
    short = flown(0.5 * limits.goal_at_s).report()
    assert short["agents_in_goal"] == []


def test_vehicles_on_the_ground_before_take_off_and_after_landing_are_no_violation() -> None:
    import json
    from pathlib import Path

    from service.pipeline import safe_plan_document

    root = Path(__file__).resolve().parents[2]
    raw = json.loads((root / "examples" / "paper_case_study_3d_px4.json").read_text())
    plan = safe_plan_document(raw)
    limits = CheckLimits.from_plan(plan)
    assert limits.floor_free_until_s == plan.phases[0].duration_s
    assert limits.floor_free_after_s == plan.duration_s
    ground = (0.0, 0.0, 0.0)  # a vehicle standing on the floor: its disc reaches below it

    def sample(t: float, state: str, thrust: float) -> wire.TelemetrySample:
        return wire.TelemetrySample(
            agent_id="a00", t_unix_s=T0 + t, mission_id="m1", plan_version=1, state=state,
            position=ground, velocity=(0.0, 0.0, 0.0), command=(0.0, 0.0, thrust),
            command_N=thrust, command_kind="thrust", setpoint_position=ground,
            setpoint_velocity=(0.0, 0.0, 0.0), setpoint_acceleration=(0.0, 0.0, 0.0),
            tracking_error_m=0.0,
        )  # fmt: skip

    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    out = checker.check([sample(-6.0, wire.STATE_WAITING, 0.0)])  # disarmed, before t = 0
    out += checker.check([sample(plan.duration_s + 3.0, wire.STATE_AT_GOAL, 9.0)])  # landed
    # armed at t = 0 and still idling on the ground as the climb begins (PX4's take-off ramp)
    out += checker.check([sample(0.03, wire.STATE_FLYING, 0.02)])
    # PX4 at exactly its floor MPC_THR_MIN 0.12, relayed as a float32 normalised thrust
    floor32 = float(np.float32(0.12)) * 20.0
    assert floor32 < limits.min_thrust_N
    aloft = replace(sample(10.0, wire.STATE_FLYING, floor32), position=(0, 0, 5.0))
    out += checker.check([aloft])
    assert out == []
    # in the middle of the mission the floor and the thrust floor apply
    mid = plan.duration_s / 2
    bad = checker.check([sample(mid, wire.STATE_FLYING, 0.0)])
    assert {v.check for v in bad} >= {"domain", "thrust_min"}


def test_a_landing_is_judged_by_its_horizontal_error_and_not_by_thrust_and_reports_where() -> None:
    limits = CheckLimits(
        dim=3, min_separation_m=0.5, min_thrust_N=2.4, max_thrust_N=20.0, tracking_error_m=1.0
    )

    def sample(aid: str, t: float, state: str, z: float, err: float, thrust: float):
        p = (0.0 if aid == "a" else 5.0, 0.0, z)
        return wire.TelemetrySample(
            agent_id=aid, t_unix_s=T0 + t, mission_id="m1", plan_version=1, state=state,
            position=p, velocity=(0.0, 0.0, -0.7), command=(0.0, 0.0, thrust),
            command_N=thrust, command_kind="thrust", setpoint_position=(p[0], 0.0, 0.0),
            setpoint_velocity=(0.0, 0.0, 0.0), setpoint_acceleration=(0.0, 0.0, 0.0),
            tracking_error_m=err,
        )  # fmt: skip

    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    # throttled down while landing, then disarmed: no thrust violation; on its xy: no tracking
    out = checker.check([sample("a", 10.0, wire.STATE_LANDING, 1.5, 0.2, 1.0)])
    out += checker.check([sample("b", 10.0, wire.STATE_LANDING, 1.5, 0.3, 1.0)])
    out += checker.check([sample("a", 13.0, wire.STATE_LANDED, 0.0, 0.25, 0.0)])
    assert out == []
    assert not checker.all_landed()  # b is still landing
    drift = checker.check([sample("b", 12.0, wire.STATE_LANDING, 0.5, 1.4, 1.0)])
    assert [v.check for v in drift] == ["tracking"]  # blown 1.4 m aside while landing
    checker.check([sample("b", 14.0, wire.STATE_LANDED, 0.0, 0.9, 0.0)])
    assert checker.all_landed()
    rep = checker.report()
    assert rep["landed"] == {"a": [0.0, 0.0, 0.0], "b": [5.0, 0.0, 0.0]}
    assert rep["final_states"] == {"a": "landed", "b": "landed"}
    assert rep["max_tracking_error_m"] == 1.4
    assert TelemetryChecker(limits).all_landed() is False  # nobody seen: not landed


def test_an_agent_outside_the_mission_is_refused_not_checked_and_named_once() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    c = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0,
                         references={"a00": (0.0, 0.0)})  # fmt: skip
    ghosts = [_sample(f"ghost{k}", T0 + 0.01 * k, 0.0, 0.0) for k in range(500)]
    out = c.check([_sample("a00", T0, 0.0, 0.0), *ghosts])  # each a collision with a00
    assert out == []
    rep = c.report()
    assert rep["agent_ids"] == ["a00"] and rep["samples_checked"] == 1
    assert rep["refused"]["unknown_agent"]["count"] == 500
    assert len(rep["refused"]["unknown_agent"]["by_agent"]) == 20  # named, within a bound
    other = replace(_sample("b07", T0, 1.0, 0.0), mission_id="m0")  # another mission's agent
    c.check([other])
    assert c.report()["refused"]["unknown_agent"]["count"] == 500  # not this mission's to judge


def test_a_sample_dated_far_from_its_arrival_is_refused_so_a_silence_is_still_seen() -> None:
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    c = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    c.check([_sample("a07", T0, 0.0, 0.0)], [T0 + 0.003])
    # a hijacker's sample dated 10^6 s ahead would make a07's newest time unreachable
    c.check([_sample("a07", T0 + 1e6, 0.0, 0.0)], [T0 + 0.1])
    assert c.report()["refused"]["stamp"] == {"count": 1, "by_agent": {"a07": 1}}
    silent = c.check_silence(T0 + 2.0)
    assert [v.check for v in silent] == ["silent"] and silent[0].agents == ("a07",)


def test_an_agent_flooding_samples_is_rate_limited() -> None:
    from service.checker import MAX_RATE_HZ, RATE_BURST

    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    c = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    n = 2000
    flood = [_sample("a01", T0 + k * 5e-5, 0.0, 0.0) for k in range(n)]  # 20 kHz for 0.1 s
    c.check(flood, [s.t_unix_s + 0.002 for s in flood])
    kept = c.samples_checked
    expected = RATE_BURST + 0.1 * MAX_RATE_HZ
    assert abs(kept - expected) <= 2, kept
    assert c.report()["refused"]["rate"]["count"] == n - kept
    steady = [_sample("a02", T0 + k * 0.02, 1.0, 0.0) for k in range(200)]  # 50 Hz: all kept
    c.check(steady, [s.t_unix_s + 0.002 for s in steady])
    assert c.samples_checked == kept + 200


def test_the_report_lists_a_bounded_number_of_violations_and_counts_them_all(monkeypatch) -> None:
    import service.checker as checker_module

    monkeypatch.setattr(checker_module, "MAX_VIOLATIONS_KEPT", 3)
    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0))
    for k in range(5):  # five force episodes: above, back within, above again ...
        high = replace(_sample("a00", T0 + 2 * k, 0.0, 0.0), command_N=5.0, command=(5.0, 0.0))
        c.check([high, _sample("a00", T0 + 2 * k + 1, 0.0, 0.0)])
    rep = c.report()
    assert rep["violation_count"] == 5 and len(rep["violations"]) == 3
    assert rep["violations_dropped"] == 2


# -- a report of bounded size under hostile input (issue 15, item 2) ------------------------------

REPORT_BOUND_BYTES = 1_000_000
"""The bound docs/zenoh.md states for a mission of up to 16 agents' report, bytes of JSON."""


def _filled_to_every_bound(n_agents: int = 16) -> TelemetryChecker:
    """A checker whose every bounded list is full, with the longest names the wire allows."""
    roster = {f"a{k:02d}": (float(k), 0.0) for k in range(n_agents)}
    c = TelemetryChecker(
        CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0),
        mission_id="m1",
        start_time_unix_s=T0,
        references=roster,
    )
    long = "x" * 5000
    t = T0
    for _ in range(140):  # 16 force episodes a round: past the 2,000 violations listed
        t += 0.01
        high = [
            replace(_sample(a, t, x, 0.0), command_N=9.0, command=(9.0, 0.0))
            for a, (x, _) in roster.items()
        ]
        c.check(high, [t] * len(high))
        t += 0.01
        low = [_sample(a, t, x, 0.0) for a, (x, _) in roster.items()]
        c.check(low, [t] * len(low))
    ghosts = [_sample(f"{long}{k}", t, 0.0, 0.0) for k in range(100)]
    c.check(ghosts, [t] * len(ghosts))
    far = [_sample(a, t + 1e6, 0.0, 0.0) for a in roster]
    c.check(far, [t] * len(far))
    burst = [_sample("a00", t, 0.0, 0.0)] * 1000
    c.check(burst, [t] * len(burst))
    for k in range(100):
        c.note_misaddressed(f"{long}{k}", long, t)
        c.agent_alive(f"{long}token{k}", t)
        c.note_rejection(
            wire.MapRejected(agent_id="a01", t_unix_s=t, mission_id=long, plan_version=1,
                             reason=long, detail=long)
        )  # fmt: skip
    for k in range(300):
        c.note_rejection(wire.MapRejected("a02", t, "m1", 1, "bad_signature", ""))
        c.set_connected(k % 2 == 1, t + k)
    return c


def test_the_report_stays_within_its_bound_with_every_list_full() -> None:
    import json

    from service.checker import (
        MAX_OUTAGES_KEPT,
        MAX_REJECTIONS_KEPT,
        MAX_VIOLATIONS_KEPT,
        REFUSED_NAMED,
    )

    c = _filled_to_every_bound()
    rep = c.report()
    size = len(json.dumps(rep))
    assert size <= REPORT_BOUND_BYTES, size
    assert len(rep["violations"]) == MAX_VIOLATIONS_KEPT
    assert rep["violation_count"] == 140 * 16
    assert len(rep["map_rejections"]) == MAX_REJECTIONS_KEPT
    assert rep["map_rejections_dropped"] == 400 - MAX_REJECTIONS_KEPT
    assert len(rep["outages"]) == MAX_OUTAGES_KEPT
    assert rep["outages_dropped"] == 150 - MAX_OUTAGES_KEPT
    assert rep["outages"][-1]["start_unix_s"] == c.outages[-1]["start_unix_s"]  # the newest
    refused = rep["refused"]
    assert refused["unknown_agent"]["count"] == 200  # 100 samples, 100 tokens
    assert refused["stamp"]["count"] == 16 and refused["rate"]["count"] > 0
    assert refused["misaddressed"]["count"] == 100
    for entry in refused.values():
        assert len(entry["by_agent"]) <= REFUSED_NAMED
        assert all(len(name) <= 64 for name in entry["by_agent"])
    assert rep["agent_ids"] == sorted(c.references or {})  # no ghost among them
    # a restarted server's checker resumes from it: the merged report keeps the same bounds
    again = _filled_to_every_bound()
    again.resume(rep, T0 + 10.0, T0 + 20.0)
    merged = again.report()
    assert len(json.dumps(merged)) <= REPORT_BOUND_BYTES
    assert len(merged["violations"]) == MAX_VIOLATIONS_KEPT
    assert merged["violation_count"] == 2 * 140 * 16
    assert merged["refused"]["unknown_agent"]["count"] == 400
    assert len(merged["outages"]) == MAX_OUTAGES_KEPT


def test_a_resumed_report_drops_a_stored_floods_agents() -> None:
    """A report stored before the bounds existed named 39,072 invented agents: a resumed
    checker with the mission's roster keeps only the mission's agents."""
    roster = {"a00": (0.0, 0.0), "a01": (1.0, 0.0)}
    ghosts = [f"g{k}" for k in range(5000)]
    previous = {
        "agent_ids": ["a00", *ghosts],
        "final_positions": {a: [0.0, 0.0] for a in ["a00", *ghosts]},
        "lost_agents": ghosts,
        "violations": [],
        "misaddressed": {"count": 7, "by_key": {"a00": 7}, "first": []},  # before refused
    }
    c = TelemetryChecker(
        CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0), mission_id="m1",
        start_time_unix_s=T0, references=roster,
    )  # fmt: skip
    c.resume(previous, T0, T0 + 1.0)
    c.check([_sample("a01", T0 + 1.0, 1.0, 0.0)], [T0 + 1.0])
    rep = c.report()
    assert rep["agent_ids"] == ["a00", "a01"] and rep["lost_agents"] == []
    assert set(rep["final_positions"]) == {"a00", "a01"}
    assert rep["refused"]["misaddressed"]["count"] == 7 and "misaddressed" not in rep


def test_without_a_roster_the_checker_tracks_a_bounded_number_of_agents() -> None:
    from service.checker import MAX_AGENTS_UNLISTED

    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.01, max_force_N=2.0))
    flood = [_sample(f"g{k}", T0, 0.01 * k, 0.0) for k in range(MAX_AGENTS_UNLISTED + 500)]
    c.check(flood, [T0] * len(flood))
    c.check([_sample("y" * 65, T0, 0.0, 5.0)], [T0])  # a name too long to be tracked
    rep = c.report()
    assert rep["agents_seen"] == MAX_AGENTS_UNLISTED
    assert rep["refused"]["unknown_agent"]["count"] == 501
    assert len(c.agents) == MAX_AGENTS_UNLISTED  # nothing kept per refused agent


def test_silence_is_judged_from_arrival_so_a_stamp_ahead_does_not_hold_it_off() -> None:
    """A sample stamped 4 s ahead (within the 5 s refusal bound) made the agent's newest time
    4 s in the future; its silence is still seen 0.5 s after its samples stop arriving."""
    limits = CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0)
    c = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0,
                         references={"a07": (0.0, 0.0)}, silent_after_s=0.5)  # fmt: skip
    c.agent_alive("a07", T0)  # (a rogue may hold the token: it stays)
    for k in range(10):
        c.check([_sample("a07", T0 + 0.02 * k, 0.0, 0.0)], [T0 + 0.02 * k + 0.002])
    c.check([_sample("a07", T0 + 4.2, 0.0, 0.0)], [T0 + 0.2])  # a clock violation
    assert c.check_silence(T0 + 0.6) == []
    silent = c.check_silence(T0 + 0.75)
    assert [v.check for v in silent] == ["silent"] and silent[0].agents == ("a07",)
    c.check_silence(T0 + 1.3)
    assert c.report()["lost_agents"] == ["a07"]


def _flight(seed: int) -> list[list[wire.TelemetrySample]]:
    """Eight agents, 40 drains of one to three samples each: forces above the limit, tracking
    errors, a walk out of the domain and into an obstacle, two agents closing in."""
    rng = np.random.default_rng(seed)
    drains = []
    for k in range(40):
        drain = []
        for rep in range(int(rng.integers(1, 4))):
            t = T0 + 0.02 * (3 * k + rep)
            for i in range(8):
                x = -2.0 + 0.5 * i + (0.012 * k if i == 1 else 0.0)  # a01 closes in on a02
                y = 0.0 + (0.1 * k if i == 5 else 0.0)  # a05 walks out of the domain
                if i == 6 and 15 <= k < 25:
                    x, y = 2.5, 2.5  # a06 inside the obstacle for a while
                s = replace(
                    _sample(f"a{i:02d}", t, x, y),
                    command_N=float(rng.choice([0.5, 3.0], p=[0.8, 0.2])),
                    tracking_error_m=float(rng.choice([0.0, 0.02], p=[0.85, 0.15])),
                )
                drain.append(s)
        drains.append(drain)
    return drains


def _flight_checker() -> TelemetryChecker:
    limits = CheckLimits(
        dim=2,
        min_separation_m=0.2,
        max_force_N=2.0,
        tracking_error_m=0.01,
        domain=box(-3, -3, 3, 3),
        obstacles=(Obstacle("O1", box(2, 2, 3, 3), None),),
    )
    return TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_batches_on_the_wire_and_single_samples_give_the_same_report(seed: int) -> None:
    """The same flight as per-sample messages (check) and as telemetry batches of two
    processes (parsed from their bytes, check_batches): the same violations and figures."""
    one, many = _flight_checker(), _flight_checker()
    for drain in _flight(seed):
        rx = [s.t_unix_s + 0.01 for s in drain]
        one.check(drain, rx)
        parts, part_rx = [], []
        # each tick's samples, split over two agent processes
        for t in sorted({s.t_unix_s for s in drain}):
            tick = [s for s in drain if s.t_unix_s == t]
            for name, group in (("p0", tick[:3]), ("p1", tick[3:])):
                parts.append(wire.parse_telemetry_batch(wire.build_telemetry_batch(group, name)))
                part_rx.append(t + 0.01)
        many.check_batches(parts, part_rx)
    a, b = one.report(), many.report()
    assert a["violation_count"] > 10
    assert {v["check"] for v in a["violations"]} >= {"force", "tracking", "domain", "obstacle"}
    assert sorted(map(str, a["violations"])) == sorted(map(str, b["violations"]))
    for key in ("samples_checked", "min_separation", "max_force", "max_tracking_error"):
        assert a[key] == b[key], key
    assert a["final_positions"] == b["final_positions"]


def test_several_samples_of_one_agent_in_a_drain_open_and_close_episodes_in_time_order() -> None:
    """Bad, good, bad in one drain (given out of order): two force episodes, each at its first
    bad sample."""
    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0))
    s = _sample("a00", T0, 0.0, 0.0)
    drain = [
        replace(s, t_unix_s=T0 + 0.04, command_N=3.0),
        replace(s, t_unix_s=T0, command_N=3.0),
        replace(s, t_unix_s=T0 + 0.02, command_N=1.0),
        replace(s, t_unix_s=T0 + 0.06, command_N=3.5),
    ]
    got = c.check(drain)
    assert [(v.check, v.t_unix_s) for v in got] == [("force", T0), ("force", T0 + 0.04)]
    assert c.agents["a00"].t == T0 + 0.06 and c.report()["max_force_N"] == 3.5
    # the episode is still open after the drain: a bad sample next drain is no new one
    assert c.check([replace(s, t_unix_s=T0 + 0.08, command_N=3.0)]) == []


def test_the_report_states_the_separation_bound_it_used() -> None:
    c = TelemetryChecker(
        CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0), speed_bound_mps=2.0
    )
    for k in range(5):
        c.check([_sample("a00", T0 + 0.05 * k, 0.0, 0.0), _sample("a01", T0 + 0.05 * k, 1.0, 0.0)])
    sb = c.report()["separation_bound"]
    assert sb["v_max_mps"] == 2.0 and sb["v_max_source"] == "given"
    assert sb["dt_s"] == pytest.approx(0.05, abs=1e-6)  # (stamps near 1.8e9 s: 2.4e-7 s apart)
    assert sb["margin_m"] == pytest.approx(0.2, abs=1e-5)  # 2 v_max dt
    assert sb["min_separation_proven_m"] == pytest.approx(0.8, abs=1e-5) and sb["proven"] is True
    no_bound = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0))
    assert no_bound.report()["separation_bound"]["v_max_mps"] is None


# -- separation by a grid of cells (issue 16: the pair search at 10^6 samples a second) --------


def _brute_pairs(pts: np.ndarray, r: float) -> dict[tuple[int, int], float]:
    """Every pair closer than r by the checker's own distance formula, all n^2 / 2 of them."""
    from service.checker import _norms

    out = {}
    for i in range(len(pts) - 1):
        d = _norms(pts[i] - pts[i + 1 :])
        for j in np.flatnonzero(d < r).tolist():
            out[(i, i + 1 + j)] = float(d[j])
    return out


def _layout(kind: str, dim: int, rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(64, 900))
    if kind == "random":
        return rng.random((n, dim)) * float(rng.choice([0.2, 1.0, 30.0]))
    if kind == "lattice":  # exact distances, pairs on cell edges, duplicates
        return np.round(rng.random((n, dim)) * 20) * 0.05
    if kind == "clusters":  # many points a cell: the points not kept, and their own tree
        centres = np.repeat(rng.random((n // 8, dim)), 8, axis=0)
        return centres + rng.normal(0.0, 1e-3, centres.shape)
    if kind == "flat":  # a 3-D fleet at one altitude: one cell high
        p = rng.random((n, dim))
        p[:, -1] = 12.5
        return p
    if kind == "far":  # ENU coordinates far from the origin, a sparse fleet: large cells
        return 5e4 + rng.random((n, dim)) * 3e3
    k = int(np.ceil(n ** (1 / dim)))  # a regular formation at exactly the radius
    grid = np.stack(np.meshgrid(*[np.arange(k)] * dim), -1).reshape(-1, dim)[:n]
    return grid * 0.05 - 7.0


@pytest.mark.parametrize("kind", ["random", "lattice", "clusters", "flat", "far", "formation"])
@pytest.mark.parametrize("dim", [2, 3])
def test_the_separation_grid_finds_exactly_the_pairs_a_search_of_all_pairs_finds(
    kind: str, dim: int
) -> None:
    """The grid (cells at least the radius, one kept point a cell, the rest by a tree) against
    every pair: the same pairs, the same distances, in order, at radii around the spacing."""
    from service.checker import _pairs_closer

    rng = np.random.default_rng(abs(hash((kind, dim))) % 2**32)
    for _ in range(4):
        pts = _layout(kind, dim, rng)
        for r in (1e-3, 0.0499999, 0.05, 0.0500001, 0.1, 40.0):
            pairs, d = _pairs_closer(pts, r, grid_from=64)  # (the grid, on few points)
            want = _brute_pairs(pts, r)
            assert dict(zip(map(tuple, pairs.tolist()), d.tolist(), strict=True)) == want
            assert len(pairs) == len(want)
            assert (np.lexsort((pairs[:, 1], pairs[:, 0])) == np.arange(len(pairs))).all()


def _crowd(n_side: int, spacing: float, t: float) -> list[wire.TelemetrySample]:
    return [
        _sample(f"a{i * n_side + j:04d}", t, i * spacing, j * spacing)
        for i in range(n_side)
        for j in range(n_side)
    ]


def test_a_close_pair_in_a_large_spread_fleet_is_caught_where_the_grid_skips_the_tree() -> None:
    """2,116 agents 1 m apart (enough for the grid's path: no pair nearer than the spacing),
    then one agent moved next to another (across a cell edge), and two agents in one spot: each
    a violation, the smallest separation the planted one."""
    from service.checker import _GRID_FROM

    side = 46
    assert side * side >= _GRID_FROM  # (the grid's path, not the tree's)
    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0))
    assert c.check(_crowd(side, 1.0, T0)) == []
    assert c.report()["min_separation_m"] == pytest.approx(1.0)
    assert c.check(_crowd(side, 1.0, T0 + 0.05)) == []
    crowd = _crowd(side, 1.0, T0 + 0.1)
    x, y = crowd[124].position
    crowd[123] = replace(crowd[123], position=(x + 0.0999, y - 1e-9))  # beside a0124
    crowd[300] = replace(crowd[300], position=crowd[301].position)
    got = sorted((v.check, v.agents) for v in c.check(crowd))
    assert got == [("separation", ("a0123", "a0124")), ("separation", ("a0300", "a0301"))]
    rep = c.report()
    assert rep["min_separation_m"] == 0.0 and rep["min_separation"]["agents"] == ["a0300", "a0301"]
    # the episodes last while the pairs stay close, and end when they part
    assert c.check([replace(s, t_unix_s=T0 + 0.15) for s in crowd]) == []
    assert c.check(_crowd(side, 1.0, T0 + 0.2)) == []
    assert [v.agents for v in c.check([replace(s, t_unix_s=T0 + 0.25) for s in crowd])] == [
        ("a0123", "a0124"),
        ("a0300", "a0301"),
    ]


def test_an_agent_beyond_1e150_m_leaves_the_separation_check_only() -> None:
    """A position of 1e300 m, or one extrapolated past the float range by a velocity of
    1e308 m/s (finite numbers: the wire takes them), is nowhere: the others are still checked
    (a close pair among them is caught), and the check does not fail on the overflow."""
    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0))
    crowd = _crowd(10, 1.0, T0)
    crowd[0] = replace(crowd[0], position=(1e300, -1e300))
    crowd[1] = replace(crowd[1], velocity=(1e308, 0.0))
    crowd[50] = replace(crowd[50], position=(crowd[51].position[0], crowd[51].position[1] - 0.05))
    got = c.check(crowd)
    assert [(v.check, v.agents) for v in got] == [("separation", ("a0050", "a0051"))]
    assert c.report()["min_separation"]["agents"] == ["a0050", "a0051"]
    later = [replace(s, t_unix_s=T0 + 0.05) for s in crowd]
    later[1] = replace(later[1], t_unix_s=T0)  # extrapolated by 0.05 s: past the float range
    assert c.check(later) == []  # (the pair's episode is open)
    assert c.report()["min_separation_m"] == pytest.approx(0.05)


@pytest.mark.parametrize(
    "domain",
    [
        box(-2.0, -1.0, 3.0, 2.0),  # its own inner box
        Polygon([(0, 0), (4, 0), (4, 1), (1, 1), (1, 4), (0, 4)]),  # an L: a notch in its box
        Polygon([(0, 0), (4, 2), (0, 4), (1, 2)]),  # an arrow head
    ],
)
def test_the_domain_rule_agrees_with_shapely_for_every_agent_inner_box_or_not(domain) -> None:
    """The domain test answers from a box inside the domain where it can: over 900 agents
    spread over and past the domain (and on its box's edges), the agents judged outside are
    exactly those shapely finds not inside the domain shrunk by the radius."""
    import shapely

    r = 0.05
    c = TelemetryChecker(
        CheckLimits(dim=2, min_separation_m=1e-9, max_force_N=2.0, radius_m=r, domain=domain)
    )
    x0, y0, x1, y1 = domain.bounds
    rng = np.random.default_rng(7)
    xs = rng.uniform(x0 - 0.5, x1 + 0.5, 900)
    ys = rng.uniform(y0 - 0.5, y1 + 0.5, 900)
    inner = domain.buffer(-r)
    b0, c0, b1, c1 = inner.bounds
    xs[:4], ys[:4] = (b0, b1, (b0 + b1) / 2, (b0 + b1) / 2), ((c0 + c1) / 2, (c0 + c1) / 2, c0, c1)
    samples = [
        _sample(f"a{i:03d}", T0, float(x), float(y))
        for i, (x, y) in enumerate(zip(xs, ys, strict=True))
    ]
    got = {v.agents[0] for v in c.check(samples) if v.check == "domain"}
    want = {f"a{i:03d}" for i in np.flatnonzero(~shapely.contains_xy(inner, xs, ys)).tolist()}
    assert got == want and len(want) > 100 and {"a000", "a001", "a002", "a003"} <= got
    assert c._inner is not None  # (the shortcut was taken)


def _accelerating(agent: str, t: float, t0: float, x0: float, a: float) -> wire.TelemetrySample:
    """An agent at rest at x = x0 (m) at t0 (s), accelerating at a (m/s^2) along x, sampled at
    t (s)."""
    dt = t - t0
    x, v = x0 + 0.5 * a * dt * dt, a * dt
    return replace(
        _sample(agent, t, x, 0.0),
        velocity=(v, 0.0),
        setpoint_position=(x, 0.0),
        setpoint_velocity=(v, 0.0),
        setpoint_acceleration=(a, 0.0),
    )


@pytest.mark.parametrize("gap_m", [0.03, 0.015])
def test_an_older_sample_is_extrapolated_with_its_acceleration(gap_m: float) -> None:
    """Two agents one behind the other, gap_m apart, accelerating together at 7 m/s^2: the
    leader's process's newest batch is 60 ms older than the follower's at each check (its batch
    of the same instant is still on the way).  With the velocity alone the leader would be
    placed 12.6 mm behind where it is, 17.4 mm from the follower at a gap of 30 mm: a false
    alarm (limit 20 mm).  With the map's acceleration the pair is judged at its true distance:
    no alarm at 30 mm, an alarm at 15 mm."""
    limits = CheckLimits(dim=2, min_separation_m=0.02, max_force_N=2.0, tracking_error_m=0.01)
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    t0 = T0 + 1.0
    for k in range(1, 12):
        t_new = t0 + 0.06 * k
        old = wire.build_telemetry_batch([_accelerating("b", t_new - 0.06, t0, gap_m, 7.0)], "p1")
        new = wire.build_telemetry_batch([_accelerating("a", t_new, t0, 0.0, 7.0)], "p0")
        checker.check_batches(
            [wire.parse_telemetry_batch(old), wire.parse_telemetry_batch(new)],
            [t_new + 0.001, t_new + 0.001],
        )
    report = checker.report()
    assert report["min_separation_m"] == pytest.approx(gap_m, abs=1e-6)
    assert (report["violation_count"] > 0) == (gap_m < 0.02)


def test_the_clock_rule_matches_its_definition_sample_by_sample() -> None:
    """Six agents' lags (steady behind, jitter about the bound, a backlog flushed, ahead, on
    time) through the vectorised rule, which reads an agent's window only for a sample later
    than the bound: the same clock violations, at the same samples, as the rule written out
    (behind: a full window all later than the bound and steady within it; ahead: one sample)."""
    w, bound, ahead = 10, 0.1, 0.05
    c = TelemetryChecker(
        CheckLimits(dim=2, min_separation_m=0.01, max_force_N=2.0),
        clock_window=w,
        clock_latency_s=bound,
        clock_ahead_s=ahead,
    )
    rng = np.random.default_rng(16)
    ticks = 120

    def lags(kind: str) -> np.ndarray:
        k = np.arange(ticks)
        if kind == "behind":
            return 0.3 + rng.uniform(-0.02, 0.02, ticks)
        if kind == "jitter":
            return bound + rng.uniform(-0.03, 0.03, ticks)
        if kind == "backlog":  # queued 1.5 s, flushed at once: the lag falls by 20 ms a sample
            return np.where(k < 60, 0.01, np.maximum(0.01, 1.5 - 0.02 * (k - 60)))
        if kind == "ahead":
            return np.where(k % 37 == 5, -0.2, 0.01)
        if kind == "late_then_steady":
            return np.where(k < 50, 0.01, 0.25 + rng.uniform(-0.05, 0.05, ticks))
        return rng.uniform(0.0, 0.05, ticks)

    kinds = ["behind", "jitter", "backlog", "ahead", "late_then_steady", "on_time"]
    table = {kind: lags(kind) for kind in kinds}
    want, got = [], []
    window: dict[str, list[float]] = {k: [] for k in kinds}
    is_open = dict.fromkeys(kinds, False)
    for i in range(ticks):
        t = T0 + 0.02 * i
        batch = [_sample(kind, t, 10.0 * n, 0.0) for n, kind in enumerate(kinds)]
        got += [(v.agents[0], v.t_unix_s) for v in c.check(batch, [t + table[k][i] for k in kinds])]
        for kind in kinds:
            lag = (t + table[kind][i]) - t
            window[kind] = (window[kind] + [lag])[-w:]
            win = window[kind]
            act = lag < -ahead or (
                len(win) == w and min(win) > bound and max(win) - min(win) <= bound
            )
            if act and not is_open[kind]:
                want.append((kind, t))
            is_open[kind] = act
    assert sorted(got) == sorted(want)
    assert {a for a, _ in want} >= {"behind", "ahead", "late_then_steady"}
    assert "on_time" not in {a for a, _ in want} and "backlog" not in {a for a, _ in want}


@pytest.mark.parametrize("dim", [2, 3])
def test_row_gathers_and_writes_equal_numpy_fancy_indexing(dim: int) -> None:
    """The table's row helpers (take, one row written as one item) against fancy indexing,
    on contiguous tables and on a strided view (the fallback)."""
    from service.checker import _put_rows, _take_rows

    rng = np.random.default_rng(dim)
    a = rng.random((300, dim))
    idx = rng.permutation(300)[:170]
    rows = rng.random((170, dim))
    assert np.array_equal(_take_rows(a, idx), a[idx])
    b, want = a.copy(), a.copy()
    _put_rows(b, idx, rows)
    want[idx] = rows
    assert np.array_equal(b, want)
    wide = rng.random((300, dim + 4))
    view, expect = wide[:, 1 : 1 + dim], wide.copy()[:, 1 : 1 + dim]
    _put_rows(view, idx, rows.T.copy().T)  # a strided target and strided rows
    expect[idx] = rows
    assert np.array_equal(view, expect)


def test_a_domain_narrower_than_the_agents_puts_every_agent_outside() -> None:
    """A domain that the radius shrinks to nothing (no inner box to find): every agent is
    outside, none inside by a shortcut."""
    limits = CheckLimits(
        dim=2, min_separation_m=0.01, max_force_N=2.0, radius_m=0.6, domain=box(0, 0, 1, 1)
    )
    c = TelemetryChecker(limits)
    got = c.check([_sample("a00", T0, 0.5, 0.5), _sample("a01", T0, 0.2, 0.8)])
    assert sorted((v.check, v.agents) for v in got) == [("domain", ("a00",)), ("domain", ("a01",))]


def test_a_drain_of_batches_of_several_missions_checks_only_the_checkers_own() -> None:
    """Batches naming one map each (the shortcut when all name the same one) and batches of
    another mission or with an idle agent (the map table merged): only the checker's mission
    and the idle agents are checked."""
    c = TelemetryChecker(CheckLimits(dim=2, min_separation_m=0.1, max_force_N=2.0), mission_id="m1")

    def batch(name: str, *samples: wire.TelemetrySample) -> wire.TelemetryColumns:
        return wire.parse_telemetry_batch(wire.build_telemetry_batch(list(samples), name))

    idle = replace(_sample("c00", T0, 5.0, 5.0), mission_id=None, plan_version=None)
    same = [batch("p0", _sample("a00", T0, 0.0, 0.0)), batch("p1", _sample("a01", T0, 0.05, 0))]
    assert [v.agents for v in c.check_batches(same, [T0, T0])] == [("a00", "a01")]
    mixed = [
        batch("p0", _sample("a00", T0 + 0.05, 0.0, 0.0)),
        batch("p2", replace(_sample("b00", T0 + 0.05, 0.0, 0.01), mission_id="m2", command_N=9.0)),
        batch("p3", replace(idle, t_unix_s=T0 + 0.05), _sample("a02", T0 + 0.05, 5.0, 5.03)),
    ]
    got = c.check_batches(mixed, [T0 + 0.05] * 3)
    assert [(v.check, v.agents) for v in got] == [("separation", ("a02", "c00"))]
    assert sorted(c.agents) == ["a00", "a01", "a02", "c00"]  # b00 (mission m2) skipped


def test_the_goal_box_of_the_report_is_judged_agent_by_agent_as_in_goal_says() -> None:
    """The report judges every agent's goal position at once (array expressions): the same
    answers as in_goal, one position at a time, for a rotated box grown by the tracking
    limit, with agents inside, on the grown edge, outside and with a non-finite position."""
    limits = CheckLimits(
        dim=2,
        min_separation_m=0.1,
        max_force_N=10.0,
        tracking_error_m=0.05,
        goal_center=(10.0, 5.0),
        goal_size=(4.0, 2.0),
        goal_yaw_rad=math.radians(30.0),
    )
    checker = TelemetryChecker(limits, mission_id="m1", start_time_unix_s=T0)
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    grown = 2.0 + checker.limits.tracking_limit_m

    def at(u: float, v: float) -> tuple[float, float]:  # box-local coordinates to world
        return (10.0 + c * u - s * v, 5.0 + s * u + c * v)

    where = {
        "in": at(1.0, 0.5),
        "edge": at(grown - 1e-9, 0.0),
        "past_edge": at(grown + 1e-6, 0.0),
        "far": (-3.0, 40.0),
        "nan": (math.nan, 5.0),
    }
    for k, (aid, p) in enumerate(where.items()):
        checker.check([_sample(aid, T0 + 0.01 * k, p[0], p[1])])
    rep = checker.report()
    assert rep["agents_in_goal"] == ["edge", "in"]
    assert rep["agents_not_in_goal"] == ["far", "nan", "past_edge"]
    for aid, p in rep["goal_positions"].items():
        assert (aid in rep["agents_in_goal"]) == checker.in_goal(p)
        assert p == pytest.approx(list(where[aid]), nan_ok=True)
    assert repr(rep["final_positions"]) == repr(rep["goal_positions"])  # (NaN != NaN)
    assert set(rep["final_states"]) == set(where)
