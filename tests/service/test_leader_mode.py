"""Leaders mode on the server: the followers' bound in the certificate, refusals, the plan
document's leaders section (re-derived, never trusted)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.errors import ScenarioError
from service.pipeline import certify_document, plan_scenario, plan_to_document

ROOT = Path(__file__).resolve().parents[2]


def _scenario(name: str, **leaders) -> dict:
    sc = json.loads((ROOT / "examples" / name).read_text())
    sc["mode"] = "leaders"
    if leaders:
        sc["leaders"] = leaders
    return sc


def test_the_case_study_is_certified_with_the_followers_budget() -> None:
    p = plan_scenario(_scenario("paper_case_study.json"))
    lp = p.leaders
    assert p.certificate.ok and lp is not None
    assert lp.agents == (0, 3, 12, 15) and lp.amplification == pytest.approx(3.0)
    assert lp.horizon_s == pytest.approx(0.05)
    assert lp.extrapolation_m == pytest.approx(lp.accel_bound_mps2 * 0.05**2)
    assert lp.follower_budget_m == pytest.approx(
        lp.tracking_error_m + lp.amplification * lp.extrapolation_m, abs=1e-8
    )
    # the separation is proven with that budget: sigma_min x spacing - 2 x budget
    assert p.certificate.min_separation_m == pytest.approx(0.3 - 2 * lp.follower_budget_m, abs=1e-6)


def test_a_bound_that_does_not_fit_is_refused_with_what_would_shrink_it() -> None:
    p = plan_scenario(_scenario("paper_case_study_3d.json", count=4))  # amplification 3
    assert not p.certificate.ok
    v = p.certificate.violations[0]
    assert v.constraint == "separation" and "leaders.latency_s" in v.fix
    three = plan_scenario(_scenario("paper_case_study_3d.json", count=3))
    assert three.certificate.ok and three.leaders.amplification == pytest.approx(2.0)


def test_leaders_without_leaders_mode_and_impossible_counts_are_refused() -> None:
    sc = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    sc["leaders"] = {"count": 3}
    with pytest.raises(ScenarioError, match="leaders"):
        plan_scenario(sc)
    with pytest.raises(ScenarioError, match=r"leaders\.count"):
        plan_scenario(_scenario("paper_case_study.json", count=5))


def test_a_plan_whose_leaders_section_was_edited_fails_its_certificate() -> None:
    doc = plan_to_document(plan_scenario(_scenario("paper_case_study.json")))
    assert certify_document(doc).ok
    doc["leaders"]["horizon_s"] = 0.01  # a smaller bound than the stream allows
    cert = certify_document(doc)
    assert not cert.ok and cert.violations[-1].constraint == "leaders"


def test_without_a_count_the_server_takes_r_plus_2_leaders_when_they_fit_else_r_plus_1() -> None:
    two_d = plan_scenario(_scenario("paper_case_study.json"))
    assert len(two_d.leaders.agents) == 4  # fits: a follower survives a silent leader
    three_d = plan_scenario(_scenario("paper_case_study_3d.json"))  # flat: r = 2
    assert three_d.certificate.ok and len(three_d.leaders.agents) == 3
    tight = _scenario("paper_case_study_3d.json", latency_s=0.5)
    refused = plan_scenario(tight)  # neither fits: the refusal of the smaller budget
    assert not refused.certificate.ok and len(refused.leaders.agents) == 3


def test_the_checker_judges_the_leaders_stream_and_every_sample_from_the_plan() -> None:
    """A leader streaming off its map is a leader_stream violation (once); a follower whose
    reported error is small but whose position is off the plan is a tracking violation."""
    import numpy as np

    from firmware_sim import wire
    from firmware_sim.leader_wire import LeaderStateMessage, streamed_setpoint
    from firmware_sim.motion_map import MotionMap
    from service.checker import CheckLimits, TelemetryChecker
    from service.pipeline import plan_document_of

    p = plan_scenario(_scenario("paper_case_study.json"))
    doc = plan_document_of(p)
    limits = CheckLimits.from_plan(doc)
    assert limits.judge_from_plan and limits.tracking_error_m == p.leaders.follower_budget_m
    m = MotionMap.from_dict(doc.motion_map.to_wire())
    X = p.scenario.positions
    refs = {f"a{i:02d}": tuple(X[i]) for i in range(len(X))}
    leaders = {k: (f"a{i:02d}", tuple(X[i])) for k, i in enumerate(p.leaders.agents)}
    checker = TelemetryChecker(
        limits,
        mission_id="m1",
        start_time_unix_s=1000.0,
        motion_map=m,
        references=refs,
        leaders=frozenset(a for a, _ in leaders.values()),
        leader_references=leaders,
    )
    pos, vel, acc = streamed_setpoint(m, None, leaders[3][1], 2.0)
    honest = LeaderStateMessage("m1", 1, 3, 2.0, pos, vel, acc, wire.STATE_FLYING)
    assert checker.check_leader_state(honest, 1002.0) == []
    lie = LeaderStateMessage("m1", 1, 3, 2.0, (pos[0] + 0.1, pos[1]), vel, acc, "flying")
    (v,) = checker.check_leader_state(lie, 1002.0)
    assert v.check == "leader_stream" and v.agents == ("a15",) and abs(v.value - 0.1) < 1e-9
    assert checker.check_leader_state(lie, 1002.02) == []  # once per leader
    # a follower 0.2 m off the plan that reports 1 mm of tracking error: judged from the plan
    x = np.array(streamed_setpoint(m, None, refs["a05"], 2.0)[0]) + np.array([0.2, 0.0])
    sample = wire.TelemetrySample(
        agent_id="a05", t_unix_s=1002.0, mission_id="m1", plan_version=1,
        state=wire.STATE_FLYING, position=tuple(x), velocity=(0.0, 0.0),
        command=(0.0, 0.0), command_N=0.0, command_kind=wire.COMMAND_FORCE,
        setpoint_position=tuple(x), setpoint_velocity=(0.0, 0.0),
        setpoint_acceleration=(0.0, 0.0), tracking_error_m=0.001,
        clock_offset_s=0.0, clock_uncertainty_s=0.001,
    )  # fmt: skip
    found = checker.check_batches([wire.TelemetryColumns.from_samples([sample])], [1002.01])
    assert [f.check for f in found] == ["tracking"]
    assert abs(found[0].value - 0.2) < 1e-6


def test_a_non_finite_acceleration_bound_never_shrinks_the_budget(monkeypatch) -> None:
    """A NaN in the path bounds must not be dropped by max(): the plan's bound is then inf and
    the actuators' bound (F / m) is used; without one either, the budget is inf and refused."""
    import math

    import service.leader_mode as lm

    p = plan_scenario(_scenario("paper_case_study.json"))
    real = lm.path_bounds

    def poisoned(ph, Y):
        pb = real(ph, Y)
        return type(pb)(p1=pb.p1 * math.nan, p2=pb.p2, p3=pb.p3)

    monkeypatch.setattr(lm, "path_bounds", poisoned)
    lp = lm.leader_plan(p.scenario, p.motion_map, p.stats, p.scenario.leaders)
    assert lp.accel_bound_source == "actuators" and lp.accel_bound_mps2 == pytest.approx(10.0)
    # (a 2-D scenario always has a force limit; the leader plan alone without one:)
    no_limit = lm.replace(p.scenario, limits=lm.replace(p.scenario.limits, max_force_N=None))
    lp = lm.leader_plan(no_limit, p.motion_map, p.stats, p.scenario.leaders)
    assert math.isinf(lp.follower_budget_m)
    from service.certificate import certify

    cert = certify(lm.with_follower_budget(p.scenario, lp.follower_budget_m), p.motion_map, p.stats)
    assert not cert.ok  # an infinite budget proves nothing
