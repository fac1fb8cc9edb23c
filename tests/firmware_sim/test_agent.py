"""The agent loop: its states on a controlled clock, and K agents over a real Zenoh router."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire, zlink
from firmware_sim.agent import AgentConfigError, AgentCore, AgentRunner, AgentSpec
from firmware_sim.evaluator import evaluate
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from firmware_sim.vehicles import Multirotor3D, PointMass2D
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


def verified(start: float, until: float, dim: int = 2, version: int = 1) -> zlink.VerifiedMap:
    data = wire.build_map_envelope(
        move_map(dim),
        fleet="t",
        mission_id="m1",
        plan_version=version,
        start_time_unix_s=start,
        valid_until_unix_s=until,
        private_key=KEY,
    )
    r = zlink.MapReceiver(None, "t", KEY.public_key(), clock=lambda: start)
    vm = r.offer(data)
    assert isinstance(vm, zlink.VerifiedMap)
    return vm


def fly(core: AgentCore, vm, t_from: float, t_to: float, rate_hz: float = 50.0):
    samples = []
    n = round((t_to - t_from) * rate_hz)
    for k in range(n + 1):
        samples.append(core.tick(vm, t_from + k / rate_hz))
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


def test_agent_holds_where_it_is_when_validity_ends_mid_flight() -> None:
    core = AgentCore(AgentSpec("a1", (0.5, 0.5)), PointMass2D(1.0, 30.0), T0)
    vm = verified(T0, T0 + 1.0)  # valid for one second of a two-second map
    samples = fly(core, vm, T0, T0 + 3.0)
    expired = [s for s in samples if s.state == wire.STATE_EXPIRED]
    assert expired and expired[0].t_unix_s == pytest.approx(T0 + 1.02)
    hold = expired[0].setpoint_position
    assert all(s.setpoint_position == hold for s in expired)
    assert math.dist(samples[-1].position, hold) < 1e-2
    goal = evaluate(vm.motion_map, 5.0, (0.5, 0.5))[0]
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
    lock = threading.Lock()

    def on_sample(sample) -> None:
        msg = wire.parse_agent_message(sample.payload.to_bytes())
        with lock:
            got.setdefault(msg.agent_id, []).append(msg)

    sub = rsession.declare_subscriber(wire.all_telemetry_key("t"), on_sample)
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
        q.undeclare()
        client.close()
    assert sorted(got) == [s.agent_id for s in specs]
    assert 40 <= runner.ticks <= 80  # 1.5 s at 50 Hz
    for spec in specs:
        msgs = got[spec.agent_id]
        samples = [m for m in msgs if isinstance(m, wire.TelemetrySample)]
        rejected = [m for m in msgs if isinstance(m, wire.MapRejected)]
        assert len(samples) >= 40
        assert {s.state for s in samples} >= {wire.STATE_WAITING, wire.STATE_FLYING}
        assert all(s.plan_version == 5 for s in samples)  # the forged map was never flown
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
