"""AgentBlock: K agents in one vectorised evaluation and vehicle step per tick, what K
AgentCores (blocks of one) do, through starts, missed starts, late ticks, stops and resumes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim import wire
from firmware_sim.agent import AgentBlock, AgentConfigError, AgentCore, AgentSpec
from firmware_sim.clock import ClockEstimate
from firmware_sim.motion_map import MotionMap, Phase
from firmware_sim.stop import stop_pose
from firmware_sim.vehicles import Multirotor3D, PointMass2D, Px4Multirotor3D, VehicleConfigError
from tests.firmware_sim.stop_case import case_study, map_bytes, received, stop_bytes

T0 = 1_800_000_000.0
FIELDS = (
    "position",
    "velocity",
    "command",
    "setpoint_position",
    "setpoint_velocity",
    "setpoint_acceleration",
    "tracking_error_m",
    "command_N",
    "t_unix_s",
)


def _specs(X: np.ndarray, far: set[int] = frozenset(), off_m: float = 0.5) -> list[AgentSpec]:
    """One spec per reference position; the agents in far start off_m east of it."""
    out = []
    for i, x in enumerate(X):
        start = tuple(x + np.eye(len(x))[0] * off_m) if i in far else None
        out.append(AgentSpec(f"a{i:03d}", tuple(float(v) for v in x), start))
    return out


def _model(dim: int):
    return PointMass2D(0.2, 2.0) if dim == 2 else Multirotor3D(1.5, 2.0, 30.0)


def _same(blocks: list[AgentBlock], cores: list[AgentCore], vm, now: float, clock) -> None:
    """The blocks' columns equal the cores' samples of this tick: the same states, the same
    setpoints (the same evaluator arithmetic), the vehicles to 1e-9 (a block's vehicles whose
    command no limit touches are integrated in closed form)."""
    cols = wire.TelemetryColumns.concat([b.columns(vm, now, clock) for b in blocks])
    by_id = {c.spec.agent_id: c for c in cores}
    assert sorted(cols.agent_ids) == sorted(by_id)
    for i, aid in enumerate(cols.agent_ids):
        got = cols.sample(i)
        want = by_id[aid].columns(vm, now, clock).sample(0)
        assert got.state == want.state, (aid, now - T0)
        for f in FIELDS:
            g, w = getattr(got, f), getattr(want, f)
            assert g == pytest.approx(w, rel=1e-12, abs=1e-9), (aid, f, now - T0)


def _fly_both(specs, dim, vm_at, times, *, budget: float = 0.0, clock=None):
    """One block of all specs and one core per spec, ticked at the same times (agent clock,
    s); vm_at(t) is the map held at mission time t.  Returns the final blocks and cores."""
    clock = clock or ClockEstimate(offset_s=0.0, uncertainty_s=0.0)
    blocks = [AgentBlock(specs, _model(dim), times[0], tracking_budget_m=budget)]
    cores = [AgentCore(s, _model(dim), times[0], tracking_budget_m=budget) for s in specs]
    for now in times[1:]:
        vm = vm_at(now - T0)
        blocks = [part for b in blocks for part in b.advance(vm, now, clock)]
        for c in cores:
            c.tick(vm, now, clock)
        _same(blocks, cores, vm, now, clock)
    return blocks, cores


def _ticks(t_from: float, t_to: float, seed: int = 0) -> list[float]:
    """50 Hz ticks from t_from to t_to (mission time, s) with jitter and a few stalls (a
    descheduled process: late ticks are simulated in pieces)."""
    rng = np.random.default_rng(seed)
    out, t = [T0 + t_from], t_from
    while t < t_to:
        step = 0.02 + rng.uniform(-0.004, 0.004)
        if rng.random() < 0.02:
            step += rng.uniform(0.05, 0.4)
        t += step
        out.append(T0 + t)
    return out


def test_a_block_flies_the_case_study_as_its_agents_alone_through_a_pause_and_resume() -> None:
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    flying = received(map_bytes(T0, T0 + 100.0))
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    pose = stop_pose(cs.motion_map, t_h)
    resume_map = MotionMap(
        dim=2,
        reference_center=cs.motion_map.reference_center,
        reference_yaw_rad=cs.motion_map.reference_yaw_rad,
        phases=(
            Phase(
                t0_s=0.0,
                duration_s=3.0,
                profile="min_jerk",
                start=pose,
                end=cs.motion_map.phases[-1].end,
            ),
        ),
        start=pose,
    )
    resume_at = t_h + 3.0
    resumed = received(
        map_bytes(T0, T0 + 100.0),
        stop_bytes(t_h),
        map_bytes(T0 + resume_at, T0 + resume_at + 100.0, version=3, m=resume_map),
    )

    def vm_at(t: float):
        if t < t_h - 0.5:
            return flying
        return stopped if t < t_h + 1.5 else resumed

    blocks, cores = _fly_both(_specs(cs.X), 2, vm_at, _ticks(-0.3, resume_at + 4.0))
    assert len(blocks) == 1 and blocks[0].joined == "m1" and blocks[0].mode == wire.STATE_AT_GOAL
    assert {c.mode for c in cores} == {wire.STATE_AT_GOAL}


def test_a_join_some_agents_miss_splits_the_block_and_each_part_goes_its_way(caplog) -> None:
    cs = case_study()
    flying = received(map_bytes(T0, T0 + 100.0))
    far = {1, 4, 5}
    blocks, _ = _fly_both(
        _specs(cs.X, far), 2, lambda t: flying, _ticks(-0.2, 2.0, seed=3), budget=0.01
    )
    assert [len(b) for b in blocks] == [len(cs.X) - len(far), len(far)]
    joined, missed = blocks
    assert joined.mode == wire.STATE_FLYING and joined.joined == "m1"
    assert missed.mode == wire.STATE_MISSED_START and missed.missed == {"m1"}
    assert {int(a[1:]) for a in missed.agent_ids} == far
    # the missed agents hold where they started, 0.5 m from their reference
    for j, aid in enumerate(missed.agent_ids):
        x = cs.X[int(aid[1:])]
        p = [float(c[j]) for c in missed.position]
        assert math.dist(p, x) == pytest.approx(0.5, abs=1e-9)
    assert "missed the start of mission m1" in caplog.text


def test_a_3d_block_flies_as_its_agents_alone_with_a_clock_offset() -> None:
    cs = case_study("paper_case_study_3d")
    flying = received(map_bytes(T0, T0 + 100.0, example="paper_case_study_3d"))
    clock = ClockEstimate(offset_s=0.0123, uncertainty_s=0.001)
    blocks, _ = _fly_both(_specs(cs.X), 3, lambda t: flying, _ticks(-0.1, 3.0, 5), clock=clock)
    assert len(blocks) == 1 and blocks[0].mode == wire.STATE_FLYING


def test_an_unknown_clock_holds_every_agent_of_the_block() -> None:
    cs = case_study()
    flying = received(map_bytes(T0, T0 + 100.0))
    block = AgentBlock(_specs(cs.X), _model(2), T0)
    for k in range(1, 20):
        (block,) = block.advance(flying, T0 + 0.02 * k, None)
    assert block.mode == wire.STATE_UNSYNCED and block.joined is None
    cols = block.columns(flying, T0 + 0.38, None)
    assert np.isnan(cols.clock_offset_s).all()
    assert np.array_equal(cols.position, cs.X)


def test_block_arguments_name_the_field() -> None:
    X = np.zeros((2, 2))
    with pytest.raises(AgentConfigError, match="at least one agent"):
        AgentBlock([], _model(2), T0)
    with pytest.raises(AgentConfigError, match="unique"):
        AgentBlock([AgentSpec("a", (0.0, 0.0)), AgentSpec("a", (1.0, 0.0))], _model(2), T0)
    with pytest.raises(AgentConfigError, match="reference_position of a000"):
        AgentBlock(_specs(np.zeros((1, 3))), _model(2), T0)
    with pytest.raises(AgentConfigError, match="tracking_budget_m"):
        AgentBlock(_specs(X), _model(2), T0, tracking_budget_m=math.nan)
    block = AgentBlock(_specs(np.zeros((2, 3))), Px4Multirotor3D(1.5, 2.0, 30.0), T0)
    with pytest.raises(VehicleConfigError, match="integral"):
        block.advance(None, T0 + 0.02)
