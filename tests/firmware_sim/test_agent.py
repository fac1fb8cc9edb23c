"""The agent loop: its states on a controlled clock, and K agents over a real Zenoh router."""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire, zlink
from firmware_sim.agent import AgentConfigError, AgentCore, AgentRunner, AgentSpec
from firmware_sim.clock import EXACT, ClockEstimate
from firmware_sim.evaluator import evaluate, evaluate_swarm
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from firmware_sim.stop import plan_stop, stop_pose
from firmware_sim.vehicles import Multirotor3D, PointMass2D
from service.checker import CheckLimits
from service.time_service import declare_time_queryable
from tests.firmware_sim.stop_case import case_study, map_bytes, received, stop_bytes
from tests.helpers import free_port

KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
FORGER = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))
T0 = 1_800_000_000.0


def move_map(dim: int = 2) -> MotionMap:
    z = (0.0,) * dim
    one = (1.0,) * dim
    a = BoxPose(center=z, yaw_rad=0.0, scale=one)
    b = BoxPose(center=(4.0, 2.0, 1.0)[:dim], yaw_rad=0.4, scale=(1.2, 0.8, 1.0)[:dim])
    return MotionMap(
        dim=dim,
        reference_center=z,
        reference_yaw_rad=0.0,
        phases=(Phase(t0_s=0.0, duration_s=2.0, profile="min_jerk", start=a, end=b),),
    )


def verified(
    start: float, until: float, dim: int = 2, version: int = 1, mission: str = "m1"
) -> zlink.VerifiedMap:
    data = wire.build_map_envelope(
        move_map(dim),
        fleet="t",
        mission_id=mission,
        plan_version=version,
        start_time_unix_s=start,
        valid_until_unix_s=until,
        private_key=KEY,
    )
    r = zlink.MapReceiver(None, "t", KEY.public_key(), clock=lambda: start)
    vm = r.offer(data)
    assert isinstance(vm, zlink.VerifiedMap)
    return vm


def fly(core: AgentCore, vm, t_from: float, t_to: float, rate_hz: float = 50.0, clock=EXACT):
    samples = []
    n = round((t_to - t_from) * rate_hz)
    for k in range(n + 1):
        samples.append(core.tick(vm, t_from + k / rate_hz, clock))
    return samples


@pytest.mark.parametrize("dim", [2, 3])
def test_agent_holds_reference_flies_the_map_and_holds_the_goal(dim: int) -> None:
    X = (1.0, -1.0, 2.0)[:dim]
    model = PointMass2D(1.0, 30.0) if dim == 2 else Multirotor3D(1.0, 1.0, 30.0)
    core = AgentCore(AgentSpec("a1", X), model, T0 - 1.0)
    vm = verified(T0, T0 + 100.0, dim)
    before = fly(core, vm, T0 - 1.0, T0 - 0.02)
    assert {s.state for s in before} == {wire.STATE_WAITING}
    assert max(s.tracking_error_m for s in before) < 1e-9
    during = fly(core, vm, T0, T0 + 1.98)
    assert {s.state for s in during[1:]} == {wire.STATE_FLYING}
    for s in during:
        sp = evaluate(vm.motion_map, s.t_unix_s - T0, X)[0]
        assert s.setpoint_position == pytest.approx(sp, abs=1e-12)
    assert max(s.tracking_error_m for s in during) < 0.02
    after = fly(core, vm, T0 + 2.0, T0 + 4.0)
    assert {s.state for s in after} == {wire.STATE_AT_GOAL}
    goal = evaluate(vm.motion_map, 99.0, X)[0]
    assert math.dist(after[-1].position, goal) < 1e-3
    assert after[-1].command_kind == (wire.COMMAND_FORCE if dim == 2 else wire.COMMAND_THRUST)
    if dim == 3:
        assert after[-1].command_N == pytest.approx(9.80665, rel=1e-3)  # hovering


def _fly_slewing(gap_s: float, X=(1.0, -1.0), n_agents: int = 1):
    """The move map flown with a clock whose estimate moves by gap_s at t = 0.3 s (slewed in,
    as the runner does); returns each agent's tracking error, m, per tick."""
    from firmware_sim.agent import AgentBlock
    from firmware_sim.clock import slewed

    specs = [AgentSpec(f"a{k}", (X[0] + 0.1 * k, X[1])) for k in range(n_agents)]
    block = (
        AgentCore(specs[0], PointMass2D(1.0, 30.0), T0 - 0.5)
        if n_agents == 1
        else AgentBlock(specs, PointMass2D(1.0, 30.0), T0 - 0.5)
    )
    vm = verified(T0, T0 + 100.0)
    flown, errors = None, []
    for k in range(round(3.5 * 50) + 1):
        local = T0 - 0.5 + k / 50
        estimate = ClockEstimate(gap_s if local >= T0 + 0.3 else 0.0, 0.001)
        flown = slewed(flown, estimate, 0.02 if flown is not None else 0.0)
        block.advance(vm, local, flown)
        errors.append(np.atleast_1d(block.columns(vm, local, flown).tracking_error_m))
    return np.array(errors)


def test_a_slewed_clock_warps_the_map_flown_without_lagging_it() -> None:
    """A clock estimate that moves mid-flight is slewed in (never stepped), and the vehicles are
    driven along the warped map with its derivatives in their own time.  Fed the map's own
    velocity and acceleration instead, a vehicle lags the warped map by about kd r v / kp: a
    10,000-agent demo had all 1,000 agents of one process 5.4 mm off their setpoints (above
    the 5 mm slack) after a 2 ms correction, and 15 ms at the former 1 % gave 4 cm."""
    from firmware_sim.clock import SLEW_RATE
    from firmware_sim.vehicles import DEFAULT_KD, DEFAULT_KP

    steady = _fly_slewing(0.0).max()
    slewing = _fly_slewing(0.02).max()
    v_peak = 1.875 * math.hypot(4.0, 2.0) / 2.0  # min_jerk over 2 s: 15/8 x distance / T
    unwarped_lag = DEFAULT_KD * SLEW_RATE * v_peak / DEFAULT_KP
    assert slewing - steady < 0.25 * unwarped_lag
    # K agents as arrays fly the same warp, agent for agent
    block = _fly_slewing(0.02, n_agents=3)
    assert np.allclose(block[:, 0], _fly_slewing(0.02)[:, 0], rtol=0, atol=1e-12)


def test_agent_stops_on_its_path_when_validity_ends_mid_flight() -> None:
    """Expiry mid-flight: the certified stop from the validity end, not a hold where it was."""
    X = (0.5, 0.5)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    braked = MotionMap(
        dim=2,
        reference_center=(0.0, 0.0),
        reference_yaw_rad=0.0,
        phases=(replace(move_map().phases[0], brake_s2=3.0),),
    )
    data = wire.build_map_envelope(
        braked,
        fleet="t",
        mission_id="m1",
        plan_version=1,
        start_time_unix_s=T0,
        valid_until_unix_s=T0 + 1.0,  # valid for one second of a two-second map
        private_key=KEY,
    )
    vm = zlink.MapReceiver(None, "t", KEY.public_key()).offer(data)
    samples = fly(core, vm, T0, T0 + 3.0)
    expired = [s for s in samples if s.state == wire.STATE_EXPIRED]
    assert expired and expired[0].t_unix_s == pytest.approx(T0 + 1.02)
    stop = plan_stop(braked, 1.0)
    assert stop.kind == "brake"
    for s in expired:
        want = stop.setpoint(braked, s.t_unix_s - T0, X)[0]
        assert s.setpoint_position == pytest.approx(want, abs=1e-12)
    rest = stop.setpoint(braked, 9.0, X)[0]
    assert math.dist(samples[-1].position, rest) < 1e-2
    assert max(s.tracking_error_m for s in samples) < 0.02
    goal = evaluate(braked, 5.0, X)[0]
    assert math.dist(samples[-1].position, goal) > 1.0  # it did not go on to the goal


def test_agent_holds_where_it_is_after_a_withdraw() -> None:
    core = AgentCore(AgentSpec("a1", (0.0, 0.0)), PointMass2D(1.0, 30.0), T0)
    vm = verified(T0, T0 + 100.0)
    fly(core, vm, T0, T0 + 1.0)
    w = zlink.MapReceiver(None, "t", KEY.public_key())
    w.offer(
        wire.build_map_envelope(
            move_map(),
            fleet="t",
            mission_id="m1",
            plan_version=1,
            start_time_unix_s=T0,
            valid_until_unix_s=T0 + 100,
            private_key=KEY,
        )
    )
    wv = w.offer(
        wire.build_withdraw_envelope(
            fleet="t", mission_id="m1", plan_version=2, issued_unix_s=T0 + 1.0, private_key=KEY
        )
    )
    samples = fly(core, wv, T0 + 1.02, T0 + 2.0)
    assert {s.state for s in samples} == {wire.STATE_WITHDRAWN}
    assert len({s.setpoint_position for s in samples}) == 1


def test_agent_without_a_map_is_idle_at_its_initial_position() -> None:
    core = AgentCore(
        AgentSpec("a1", (0.0, 0.0), initial_position=(3.0, 4.0)), PointMass2D(1.0, 30.0), T0
    )
    s = fly(core, None, T0, T0 + 0.5)[-1]
    assert s.state == wire.STATE_IDLE and s.position == pytest.approx((3.0, 4.0))
    assert s.mission_id is None


def test_bad_agent_arguments_name_the_field() -> None:
    with pytest.raises(AgentConfigError, match="reference_position"):
        AgentCore(AgentSpec("a1", (0.0, 0.0, 0.0)), PointMass2D(1.0, 30.0), T0)
    with pytest.raises(wire.KeyExprError, match="agent_id"):
        AgentSpec("a/1", (0.0, 0.0))
    with pytest.raises(AgentConfigError, match="rate_hz"):
        AgentRunner(
            None,
            "t",
            [AgentSpec("a", (0.0, 0.0))],
            lambda: PointMass2D(1.0, 30.0),
            zlink.MapReceiver(None, "t", KEY.public_key()),
            rate_hz=0.0,
        )


# -- over Zenoh: K agents in one process -------------------------------------------------------


@pytest.fixture()
def router():
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    session = zenoh.open(conf)
    try:
        yield session, f"tcp/127.0.0.1:{port}"
    finally:
        session.close()


def test_k_agents_in_one_process_publish_telemetry_liveliness_and_rejections(router) -> None:
    rsession, endpoint = router
    start = time.time() + 0.3
    data = wire.build_map_envelope(
        move_map(),
        fleet="t",
        mission_id="m1",
        plan_version=5,
        start_time_unix_s=start,
        valid_until_unix_s=start + 60,
        private_key=KEY,
    )
    q = rsession.declare_queryable(
        wire.all_maps_key("t"), lambda query: query.reply(wire.map_key("t", "m1"), data)
    )
    got: dict[str, list] = {}
    batch_keys: list[str] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:  # the rejected-map notices, on each agent's key
        msg = wire.parse_agent_message(sample.payload.to_bytes())
        with lock:
            got.setdefault(msg.agent_id, []).append(msg)

    def on_batch(sample) -> None:  # the telemetry: one batch of all four per telemetry tick
        cols = wire.parse_telemetry_batch(sample.payload.to_bytes())
        with lock:
            batch_keys.append(str(sample.key_expr))
            for s in cols.samples():
                got.setdefault(s.agent_id, []).append(s)

    clock_q = declare_time_queryable(rsession, "t")
    sub = rsession.declare_subscriber(wire.all_telemetry_key("t"), on_sample)
    bsub = rsession.declare_subscriber(wire.all_batches_key("t"), on_batch)
    alive: list[tuple[str, str]] = []
    live = rsession.liveliness().declare_subscriber(
        wire.all_alive_key("t"),
        lambda s: alive.append((wire.agent_from_key(str(s.key_expr)), str(s.kind))),
        history=True,
    )
    client = zlink.open_client([endpoint])
    specs = [AgentSpec(f"a{i}", (float(i), 0.0)) for i in range(4)]
    receiver = zlink.MapReceiver(client, "t", KEY.public_key())
    runner = AgentRunner(client, "t", specs, lambda: PointMass2D(1.0, 30.0), receiver, rate_hz=50.0)
    thread = threading.Thread(target=runner.run, kwargs={"duration_s": 1.5})
    try:
        thread.start()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and len({a for a, k in alive if "PUT" in k}) < 4:
            time.sleep(0.01)
        time.sleep(0.5)
        rsession.put(
            wire.map_key("t", "m1"),
            wire.build_map_envelope(
                move_map(),
                fleet="t",
                mission_id="m1",
                plan_version=6,
                start_time_unix_s=start,
                valid_until_unix_s=start + 60,
                private_key=FORGER,
            ),
        )
        thread.join(timeout=5.0)
        assert not thread.is_alive()
        time.sleep(0.2)
    finally:
        live.undeclare()
        sub.undeclare()
        bsub.undeclare()
        q.undeclare()
        clock_q.undeclare()
        client.close()
    assert sorted(got) == [s.agent_id for s in specs]
    assert 40 <= runner.ticks <= 80  # 1.5 s at 50 Hz
    # telemetry at 20 Hz (the default), apart from the 50 Hz control: 1.5 s is about 30 batches
    assert 20 <= runner.batches_sent <= 35
    assert set(batch_keys) == {"fleet/t/batches/agent-a0/telemetry"}  # named by its first agent
    for spec in specs:
        msgs = got[spec.agent_id]
        samples = [m for m in msgs if isinstance(m, wire.TelemetrySample)]
        rejected = [m for m in msgs if isinstance(m, wire.MapRejected)]
        assert 20 <= len(samples) <= 35
        assert {s.state for s in samples} >= {wire.STATE_WAITING, wire.STATE_FLYING}
        assert all(s.plan_version == 5 for s in samples)  # the forged map was never flown
        # the clock was measured through the server's time queryable (one machine: ~0)
        synced = [s for s in samples if s.clock_offset_s is not None]
        assert synced and all(abs(s.clock_offset_s) < 0.02 for s in synced)
        assert all(0 <= s.clock_uncertainty_s < 0.02 for s in synced)

        assert [r.reason for r in rejected] == ["wrong_key"]
        # each agent flew its own part of the map, from its own reference position
        last = samples[-1]
        sp = evaluate(
            receiver.current().motion_map, last.t_unix_s - start, spec.reference_position
        )[0]
        assert last.setpoint_position == pytest.approx(sp, abs=1e-9)
    puts = {a for a, k in alive if "PUT" in k}
    deletes = {a for a, k in alive if "DELETE" in k}
    assert puts == deletes == {s.agent_id for s in specs}


def test_processes_sample_in_step_on_the_servers_clock(router) -> None:
    """Two agent processes, one of them on a clock 13.7 ms fast: both tick on the fleet's grid
    of the server's clock and report the same instants (the checker compares positions of one
    instant, not positions up to a telemetry period apart)."""
    rsession, endpoint = router
    clock_q = declare_time_queryable(rsession, "t")
    stamps: dict[str, list[float]] = {}
    lock = threading.Lock()

    def on_batch(sample) -> None:
        cols = wire.parse_telemetry_batch(sample.payload.to_bytes())
        synced = ~np.isnan(cols.clock_offset_s)
        with lock:
            stamps.setdefault(cols.identity, []).extend(cols.t_unix_s[synced][:1].tolist())

    bsub = rsession.declare_subscriber(wire.all_batches_key("t"), on_batch)
    clients, threads = [], []
    try:
        for k, skew in enumerate((0.0, 0.0137)):
            client = zlink.open_client([endpoint])
            clients.append(client)
            runner = AgentRunner(
                client,
                "t",
                [AgentSpec(f"p{k}a{i}", (float(i), float(k))) for i in range(3)],
                lambda: PointMass2D(1.0, 30.0),
                zlink.MapReceiver(client, "t", KEY.public_key()),
                identity=f"proc{k}",
                clock=lambda skew=skew: time.time() + skew,
            )
            threads.append(threading.Thread(target=runner.run, kwargs={"duration_s": 2.0}))
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=6.0)
        assert not any(t.is_alive() for t in threads)
        time.sleep(0.2)
    finally:
        bsub.undeclare()
        clock_q.undeclare()
        for c in clients:
            c.close()
    a, b = (np.array(stamps[name]) for name in ("proc0", "proc1"))
    assert len(a) >= 15 and len(b) >= 15  # 20 Hz over the synchronised part of 2 s
    for t in (a, b):
        ticks = t / 0.02  # on the 50 Hz grid of the server's clock, to the clock's accuracy
        assert np.abs(ticks - np.round(ticks)).max() < 0.1, ticks
    common = set(np.round(a / 0.02).astype(int)) & set(np.round(b / 0.02).astype(int))
    assert len(common) >= 0.8 * min(len(a), len(b))


def test_a_stalled_process_does_not_throw_the_vehicle_off_its_map() -> None:
    """Ticks 20 ms apart, then a 300 ms stall: the gap is simulated against the map."""
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    smooth = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    stalled = AgentCore(AgentSpec("a2", X), PointMass2D(1.0, 30.0), T0)
    times = [T0 + k * 0.02 for k in range(101)]
    late = [t for t in times if not (T0 + 0.7 < t < T0 + 1.0)]  # mid-flight, at full speed
    worst = max(s.tracking_error_m for s in (stalled.tick(vm, t) for t in late))
    ref = max(s.tracking_error_m for s in (smooth.tick(vm, t) for t in times))
    assert worst < 2 * ref + 1e-4
    assert math.dist(stalled.state.position, smooth.state.position) < 1e-4


# -- hold unless certified ---------------------------------------------------------------------


def test_waiting_holds_where_it_is_and_a_start_off_the_setpoint_is_missed(caplog) -> None:
    """1 m from its reference: it never flies there on its own, and does not join at t = 0."""
    X = (1.0, -1.0)
    core = AgentCore(
        AgentSpec("a1", X, initial_position=(0.0, -1.0)),
        PointMass2D(1.0, 30.0),
        T0 - 1.0,
        tracking_budget_m=0.05,
    )
    vm = verified(T0, T0 + 100.0)
    before = fly(core, vm, T0 - 1.0, T0 - 0.02)
    assert {s.state for s in before} == {wire.STATE_WAITING}
    assert all(s.position == pytest.approx((0.0, -1.0), abs=1e-12) for s in before)
    assert all(s.setpoint_position == pytest.approx((0.0, -1.0)) for s in before)
    after = fly(core, vm, T0, T0 + 3.0)
    assert {s.state for s in after} == {wire.STATE_MISSED_START}
    assert all(s.position == pytest.approx((0.0, -1.0), abs=1e-12) for s in after)
    assert core.missed == {"m1"} and core.joined is None
    assert "missed the start of mission m1: 1.000 m" in caplog.text


def test_within_the_tracking_budget_at_t0_the_agent_joins() -> None:
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    near = (1.03, -1.0)  # 3 cm off
    ok = AgentCore(
        AgentSpec("a1", X, near), PointMass2D(1.0, 30.0), T0 - 0.5, tracking_budget_m=0.05
    )
    tight = AgentCore(AgentSpec("a2", X, near), PointMass2D(1.0, 30.0), T0 - 0.5)
    for core in (ok, tight):
        fly(core, vm, T0 - 0.5, T0 - 0.02)
    assert {s.state for s in fly(ok, vm, T0, T0 + 1.0)} == {wire.STATE_FLYING}
    # a budget of 0 (plus the 5 mm slack) does not admit 3 cm
    assert {s.state for s in fly(tight, vm, T0, T0 + 1.0)} == {wire.STATE_MISSED_START}


def test_a_first_map_after_the_start_is_missed_unless_the_vehicle_is_on_its_setpoint() -> None:
    """The late agent of issue 13: at its reference, 1 s into a 2 s map, does not join."""
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    late = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    fly(late, None, T0, T0 + 1.0)
    s = fly(late, vm, T0 + 1.02, T0 + 3.0)
    assert {x.state for x in s} == {wire.STATE_MISSED_START}
    assert all(math.dist(x.position, X) < 1e-12 for x in s)
    # a restarted process whose vehicle is in flight on its setpoint joins at once
    placed = AgentCore(AgentSpec("a2", X), PointMass2D(1.0, 30.0), T0)
    placed.place_on_map(vm, T0 + 1.0)
    s = fly(placed, vm, T0 + 1.02, T0 + 1.9)
    assert {x.state for x in s} == {wire.STATE_FLYING} and placed.joined == "m1"


def test_a_second_mission_is_not_flown_to_from_the_first_ones_goal() -> None:
    """Two missions in a row: after m1, the agent holds at m1's goal; m2 starts at X_i, far
    from there, so the agent misses m2's start instead of flying an unchecked line back."""
    X = (1.0, -1.0)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    m1 = verified(T0, T0 + 100.0)
    fly(core, m1, T0, T0 + 3.0)
    goal = core.state.position
    m2 = verified(T0 + 5.0, T0 + 100.0, version=2, mission="m2")
    waiting = fly(core, m2, T0 + 3.02, T0 + 4.98)
    assert {s.state for s in waiting} == {wire.STATE_WAITING}
    assert len({s.setpoint_position for s in waiting}) == 1  # one hold point: where it was
    after = fly(core, m2, T0 + 5.0, T0 + 7.5)
    assert {s.state for s in after} == {wire.STATE_MISSED_START}
    for s in waiting + after:
        assert math.dist(s.position, goal) < 1e-3 and math.dist(s.position, X) > 4.0


def test_a_new_plan_version_of_the_joined_mission_is_flown_on() -> None:
    X = (1.0, -1.0)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    fly(core, verified(T0, T0 + 100.0), T0, T0 + 1.0)
    s = fly(core, verified(T0, T0 + 200.0, version=2), T0 + 1.02, T0 + 1.5)
    assert {x.state for x in s} == {wire.STATE_FLYING}
    assert max(x.tracking_error_m for x in s) < 0.02


def test_an_unsynced_agent_does_not_fly_and_says_why(caplog) -> None:
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    for clock, why in (
        (None, "clock offset unknown"),
        (ClockEstimate(0.25, 0.001), "clock offset +250.0 ms is beyond the bound 20 ms"),
        (ClockEstimate(0.0, 0.05), "uncertainty 50.0 ms"),
    ):
        caplog.clear()
        core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0 - 0.5)
        s = fly(core, vm, T0 - 0.5, T0 + 1.5, clock=clock)
        assert {x.state for x in s} == {wire.STATE_UNSYNCED}
        assert all(x.position == pytest.approx(X, abs=1e-12) for x in s)
        assert why in caplog.text
        assert s[-1].clock_offset_s == (None if clock is None else clock.offset_s)
        assert s[-1].clock_uncertainty_s == (None if clock is None else clock.uncertainty_s)
    # without a map it is unsynced too (a readiness check sees it is not ready)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    assert core.tick(None, T0, None).state == wire.STATE_UNSYNCED
    # the bound is a setting
    loose = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0, max_clock_offset_s=0.3)
    assert loose.tick(vm, T0 - 0.5, ClockEstimate(0.25, 0.001)).state == wire.STATE_WAITING


def test_mission_time_and_timestamps_are_on_the_servers_clock() -> None:
    """An agent whose clock is 15 ms ahead (within the bound) flies the map on server time."""
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    ahead = ClockEstimate(-0.015, 0.001)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0 - 0.5 + 0.015)
    s = fly(core, vm, T0 - 0.5 + 0.015, T0 + 1.0 + 0.015, clock=ahead)
    at_start = next(x for x in s if x.state == wire.STATE_FLYING)
    assert at_start.t_unix_s == pytest.approx(T0, abs=1e-9)  # local T0 + 15 ms
    for x in s:
        assert x.clock_offset_s == -0.015
        if x.state == wire.STATE_FLYING:
            sp = evaluate(vm.motion_map, x.t_unix_s - T0, X)[0]
            assert x.setpoint_position == pytest.approx(sp, abs=1e-9)


def test_an_agent_in_flight_keeps_flying_when_its_estimate_lapses() -> None:
    """A mid-flight hold would be an uncertified stop: the agent flies on its last estimate."""
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    fly(core, vm, T0, T0 + 0.5)
    s = fly(core, vm, T0 + 0.52, T0 + 1.5, clock=None)
    assert {x.state for x in s} == {wire.STATE_FLYING}


def test_bad_budget_and_clock_bound_name_the_field() -> None:
    with pytest.raises(AgentConfigError, match="tracking_budget_m"):
        AgentCore(AgentSpec("a1", (0.0, 0.0)), PointMass2D(1.0, 30.0), T0, tracking_budget_m=-1)
    with pytest.raises(AgentConfigError, match="max_clock_offset_s"):
        AgentCore(AgentSpec("a1", (0.0, 0.0)), PointMass2D(1.0, 30.0), T0, max_clock_offset_s=0)


def test_place_on_map_evaluates_the_map_on_the_servers_clock() -> None:
    X = (1.0, -1.0)
    vm = verified(T0, T0 + 100.0)
    core = AgentCore(AgentSpec("a1", X), PointMass2D(1.0, 30.0), T0)
    ahead = ClockEstimate(-0.25, 0.001)  # this agent's clock is 0.25 s ahead
    core.place_on_map(vm, T0 + 1.25, ahead)
    assert core.state.position == pytest.approx(evaluate(vm.motion_map, 1.0, X)[0])
    assert core.t_unix_s == T0 + 1.25  # the simulation runs on the agent's clock


# -- the certified stop: pause, abort, expiry ---------------------------------------------------


def _case_agents(cs) -> list[AgentCore]:
    return [
        AgentCore(AgentSpec(f"a{i:02d}", tuple(x)), PointMass2D(0.2, 2.0), T0)
        for i, x in enumerate(cs.X)
    ]


def _planned_paths(cs, t_from: float, t_to: float) -> np.ndarray:
    """Every agent's planned path from t_from to t_to (s), densely sampled: m, shape
    (K, N, dim)."""
    ts = np.linspace(t_from, t_to, 4001)
    return np.array([evaluate_swarm(cs.motion_map, t, cs.X)[0] for t in ts])


def _fly_all(cores, vm_at, t_from: float, t_to: float) -> list[list[wire.TelemetrySample]]:
    """Every core from t_from to t_to (mission time, s) at 50 Hz; vm_at(t) is what it holds."""
    out: list[list[wire.TelemetrySample]] = [[] for _ in cores]
    n = round((t_to - t_from) * 50)
    for k in range(n + 1):
        t = t_from + k / 50
        vm = vm_at(t)
        for core, samples in zip(cores, out, strict=True):
            samples.append(core.tick(vm, T0 + t))
    return out


def test_a_pause_at_the_peak_of_leg_2_brings_every_agent_to_rest_on_its_path() -> None:
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    stop_doc = cs.doc.stop
    flying = received(map_bytes(T0, T0 + 100.0))
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    cores = _case_agents(cs)
    # the stop arrives 0.5 s before t_h (the server's lead)
    runs = _fly_all(cores, lambda t: stopped if t >= t_h - 0.5 else flying, 0.0, t_h + 2.5)
    stop = plan_stop(cs.motion_map, t_h)
    assert stop.kind == "brake" and stop.duration_s <= stop_doc.worst_stop_time_s
    budget = CheckLimits.from_plan(cs.doc).tracking_limit_m
    leg_2 = cs.motion_map.phases[2]
    paths = _planned_paths(cs, t_h, leg_2.t0_s + leg_2.duration_s)
    for i, samples in enumerate(runs):
        mt = [s.t_unix_s - T0 for s in samples]
        states = [s.state for s, t in zip(samples, mt, strict=True) if t > t_h + 1e-9]
        assert states[0] == wire.STATE_STOPPING and states[-1] == wire.STATE_PAUSED
        assert {s.state for s, t in zip(samples, mt, strict=True) if 0 < t <= t_h} == {
            wire.STATE_FLYING
        }
        for s, t in zip(samples, mt, strict=True):
            want = stop.setpoint(cs.motion_map, t, tuple(cs.X[i]))
            assert s.setpoint_position == pytest.approx(want[0], abs=1e-12)
            assert s.tracking_error_m <= budget, (i, t, s.tracking_error_m)
        # setpoints continuous through t_h: no step larger than the peak speed allows
        sp = np.array([s.setpoint_position for s in samples])
        steps = np.linalg.norm(np.diff(sp, axis=0), axis=1)
        v_peak = max(math.hypot(*s.setpoint_velocity) for s in samples)
        assert steps.max() <= v_peak / 50 * 1.01
        # at rest within the certificate's worst stop time, within its worst stop distance
        at_h = next(s for s, t in zip(samples, mt, strict=True) if t >= t_h - 1e-9)
        rest = [
            s for s, t in zip(samples, mt, strict=True) if t >= t_h + stop_doc.worst_stop_time_s
        ]
        assert rest and all(s.setpoint_velocity == (0.0, 0.0) for s in rest)
        assert math.hypot(*rest[-1].velocity) < 1e-3
        travelled = math.dist(rest[-1].position, at_h.position)
        assert travelled <= stop_doc.worst_stop_distance_m
        # on its own certified path, all the way
        after = np.array([s.setpoint_position for s, t in zip(samples, mt, strict=True) if t > t_h])
        off = np.linalg.norm(paths[:, i, None, :] - after[None, :, :], axis=2).min(axis=0)
        assert off.max() < 1e-3


def test_a_stop_received_after_t_h_is_flown_at_the_current_time() -> None:
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    flying = received(map_bytes(T0, T0 + 100.0))
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h, kind="abort"))
    late_by = 0.2
    cores = _case_agents(cs)[:4]
    runs = _fly_all(cores, lambda t: stopped if t >= t_h + late_by else flying, 0.0, t_h + 2.5)
    stop = plan_stop(cs.motion_map, t_h)
    for i, samples in enumerate(runs):
        after = [s for s in samples if s.t_unix_s - T0 >= t_h + late_by - 1e-9]
        assert after[0].state == wire.STATE_STOPPING and after[-1].state == wire.STATE_STOPPED
        for s in after:  # already on the braking curve: the stop's setpoint at this time
            want = stop.setpoint(cs.motion_map, s.t_unix_s - T0, tuple(cs.X[i]))
            assert s.setpoint_position == pytest.approx(want[0], abs=1e-12)
        # the late switch is a step onto the braking curve; the vehicle settles on it
        assert math.hypot(*after[-1].velocity) < 0.02
        final = stop.setpoint(cs.motion_map, t_h + 10.0, tuple(cs.X[i]))[0]
        assert math.dist(after[-1].position, final) < 0.01


def test_an_expired_map_performs_the_same_stop_by_itself() -> None:
    cs = case_study()
    t_exp = cs.peak_of_leg_2_s
    vm = received(map_bytes(T0, T0 + t_exp))  # validity ends at leg 2's peak, no renewal
    cores = _case_agents(cs)[:4]
    runs = _fly_all(cores, lambda t: vm, 0.0, t_exp + 2.5)
    stop = plan_stop(cs.motion_map, t_exp)
    for i, samples in enumerate(runs):
        after = [s for s in samples if s.t_unix_s - T0 > t_exp + 1e-9]
        assert {s.state for s in after} == {wire.STATE_EXPIRED}
        for s in after:
            want = stop.setpoint(cs.motion_map, s.t_unix_s - T0, tuple(cs.X[i]))
            assert s.setpoint_position == pytest.approx(want[0], abs=1e-12)
        assert math.hypot(*after[-1].velocity) < 1e-3
        goal = evaluate(cs.motion_map, 99.0, tuple(cs.X[i]))[0]
        assert math.dist(after[-1].position, goal) > 0.5  # it stopped; it did not fly on


def test_after_a_stop_a_newer_map_is_joined_only_from_where_the_stop_left_the_agent() -> None:
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    X = tuple(cs.X[0])
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    renewed = received(
        map_bytes(T0, T0 + 100.0), stop_bytes(t_h), map_bytes(T0, T0 + 200.0, version=3)
    )
    core = _case_agents(cs)[0]
    _fly_all([core], lambda t: stopped, 0.0, t_h + 2.0)
    rest = core.state.position
    # the original map again as a newer version: its setpoint is far ahead; never flown to
    s = _fly_all([core], lambda t: renewed, t_h + 2.02, t_h + 3.0)[0]
    assert {x.state for x in s} == {wire.STATE_MISSED_START}
    assert all(math.dist(x.position, rest) < 1e-3 for x in s)
    # a resume that starts at rest where the stop left the swarm is joined
    core2 = _case_agents(cs)[0]
    _fly_all([core2], lambda t: stopped, 0.0, t_h + 2.0)
    pose = stop_pose(cs.motion_map, t_h)
    last = cs.motion_map.phases[-1].end
    resume_map = MotionMap(
        dim=2,
        reference_center=cs.motion_map.reference_center,
        reference_yaw_rad=cs.motion_map.reference_yaw_rad,
        phases=(Phase(t0_s=0.0, duration_s=3.0, profile="min_jerk", start=pose, end=last),),
        start=pose,
    )
    resume_at = T0 + t_h + 3.0
    resumed = received(
        map_bytes(T0, T0 + 100.0),
        stop_bytes(t_h),
        map_bytes(resume_at, resume_at + 100.0, version=3, m=resume_map),
    )
    s = [core2.tick(resumed, T0 + t_h + 2.0 + k / 50) for k in range(1, 50)]
    # until the resume's t = 0 the agent keeps to its stop (at rest there)
    assert {x.state for x in s} == {wire.STATE_PAUSED}
    s = [core2.tick(resumed, resume_at + k / 50) for k in range(0, 200)]
    assert s[1].state == wire.STATE_FLYING and core2.joined == "m1"
    assert {x.state for x in s[1:]} <= {wire.STATE_FLYING, wire.STATE_AT_GOAL}
    assert max(x.tracking_error_m for x in s) < 0.02
    assert math.dist(s[-1].position, evaluate(resume_map, 5.0, X)[0]) < 0.05


def test_a_stop_between_two_ticks_is_flown_from_t_h_not_from_the_tick_before() -> None:
    """t_h half a tick after a control tick: the vehicle must not start braking at the tick
    before t_h (it would trail its setpoint by a x dt x t, about 6 mm in the case study)."""
    cs = case_study()
    t_h = cs.peak_of_leg_2_s + 0.0101  # between the 50 Hz ticks at 3.500 and 3.520 s
    flying = received(map_bytes(T0, T0 + 100.0))
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    cores = _case_agents(cs)
    runs = _fly_all(cores, lambda t: stopped if t >= t_h - 0.5 else flying, 0.0, t_h + 1.0)
    worst = max(
        s.tracking_error_m for samples in runs for s in samples if s.t_unix_s - T0 > t_h - 0.1
    )
    assert worst < 1e-3, worst


def test_a_plan_handed_over_mid_stop_is_waited_for_on_the_stop_itself() -> None:
    """A replan (pop-up obstacle) is published while the swarm still brakes: until its t = 0
    the agent flies the old map's certified stop (never a hold "here" from speed), then joins
    the new map from the stop's rest pose."""
    cs = case_study()
    t_h = cs.peak_of_leg_2_s
    X = tuple(cs.X[0])
    stop = plan_stop(cs.motion_map, t_h)
    pose = stop_pose(cs.motion_map, t_h)
    last = cs.motion_map.phases[-1].end
    replan = MotionMap(
        dim=2,
        reference_center=cs.motion_map.reference_center,
        reference_yaw_rad=cs.motion_map.reference_yaw_rad,
        phases=(Phase(t0_s=0.0, duration_s=3.0, profile="min_jerk", start=pose, end=last),),
        start=pose,
    )
    handover = T0 + stop.t_rest_s + 0.2
    stopped = received(map_bytes(T0, T0 + 100.0), stop_bytes(t_h))
    both = received(
        map_bytes(T0, T0 + 100.0),
        stop_bytes(t_h),
        map_bytes(handover, handover + 100.0, version=3, m=replan),
    )
    core = _case_agents(cs)[0]
    arrives = t_h + 0.2  # mid-brake
    early = _fly_all([core], lambda t: stopped, 0.0, arrives)[0]
    late = [
        core.tick(both, T0 + arrives + k / 50)
        for k in range(1, int((handover - T0 - arrives) * 50))
    ]
    assert {x.state for x in late} <= {wire.STATE_STOPPING, wire.STATE_PAUSED}
    for x in late:  # the stop's own setpoints, not a hold
        want = stop.setpoint(cs.motion_map, x.t_unix_s - T0, X)[0]
        assert x.setpoint_position == pytest.approx(want, abs=1e-12)
    assert max(x.tracking_error_m for x in early[-5:] + late) < 0.01
    after = [core.tick(both, handover + k / 50) for k in range(0, 200)]
    assert after[1].state == wire.STATE_FLYING and core.joined == "m1"
    assert max(x.tracking_error_m for x in after) < 0.02
    assert math.dist(after[-1].position, evaluate(replan, 5.0, X)[0]) < 0.05
