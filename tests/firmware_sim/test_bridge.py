"""The MAVLink bridge: `fleet bridge` and `fleet vehicle` as real processes, a real Zenoh router.

The router is hosted by this test process (router mode, multicast scouting off, a free port);
maps are signed here with a test key and put on the fleet's map key, as the server does.  Each
bridge listens on a free UDP port on 127.0.0.1; its vehicle sends there.  Where the test must see
what reaches the vehicle, a small UDP relay in this process sits between the two and records
every packet the bridge sends, with its arrival time.
"""

from __future__ import annotations

import itertools
import json
import math
import socket
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire
from firmware_sim.bridge import (
    Approach,
    BridgeConfig,
    BridgeConfigError,
    BridgeCore,
    BridgeRunner,
    local_to_plan,
    plan_to_local,
    sample_time,
    thrust_vector_enu,
)
from firmware_sim.evaluator import evaluate
from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.frames import rotation_to_quaternion, thrust_to_rotation
from firmware_sim.mavlink.offboard import OffboardConfig
from firmware_sim.mavlink.timesync import VehicleClockFit
from firmware_sim.mavlink.vehicle import VehicleConfig, run_vehicle
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from firmware_sim.stop import plan_stop
from firmware_sim.zlink import MapReceiver, VerifiedMap, open_client
from service.time_service import declare_time_queryable
from tests.firmware_sim.stop_case import case_study, map_bytes, received, stop_bytes
from tests.helpers import free_port, wait_for

ROOT = Path(__file__).resolve().parents[2]
KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
FORGER = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))
FLEET = "bt"
ALT = 1.0  # flight altitude, m (low, so the take-off approach is short)
SET_POSITION_TARGET_LOCAL_NED = 84
mav = pk.mav


def line_map(dx: float = 1.5, duration_s: float = 2.0) -> MotionMap:
    a = BoxPose(center=(0.0, 0.0, ALT), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    b = BoxPose(center=(dx, 0.0, ALT), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    return MotionMap(
        dim=3,
        reference_center=(0.0, 0.0, ALT),
        reference_yaw_rad=0.0,
        phases=(Phase(t0_s=0.0, duration_s=duration_s, profile="min_jerk", start=a, end=b),),
    )


def round_trip_map(dx: float = 1.0, leg_s: float = 1.0) -> MotionMap:
    """Out to (dx, 0, ALT) and back: it ends where it began, at the reference positions."""
    a = BoxPose(center=(0.0, 0.0, ALT), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    b = BoxPose(center=(dx, 0.0, ALT), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    return MotionMap(
        dim=3,
        reference_center=(0.0, 0.0, ALT),
        reference_yaw_rad=0.0,
        phases=(
            Phase(t0_s=0.0, duration_s=leg_s, profile="min_jerk", start=a, end=b),
            Phase(t0_s=leg_s, duration_s=leg_s, profile="min_jerk", start=b, end=a),
        ),
    )


def envelope(start: float, *, key=KEY, version: int = 1, mission: str = "m1", m=None) -> bytes:
    return wire.build_map_envelope(
        m or line_map(),
        fleet=FLEET,
        mission_id=mission,
        plan_version=version,
        start_time_unix_s=start,
        valid_until_unix_s=start + 600.0,
        private_key=key,
    )


class Router:
    """A router session in this process, with a telemetry and liveliness tap."""

    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/delay", "0")
        self.session = zenoh.open(conf)
        self.samples: list[wire.TelemetrySample] = []
        self.arrivals: list[tuple[float, wire.TelemetrySample]] = []
        """(arrival s since the epoch, sample) of each telemetry sample."""
        self.rejections: list[wire.MapRejected] = []
        self.alive: dict[str, bool] = {}
        self._lock = threading.Lock()

        def on_telemetry(sample) -> None:
            rx = time.time()
            msg = wire.parse_agent_message(sample.payload.to_bytes())
            with self._lock:
                if isinstance(msg, wire.MapRejected):
                    self.rejections.append(msg)
                else:
                    self.samples.append(msg)
                    self.arrivals.append((rx, msg))

        def on_live(sample) -> None:
            aid = wire.agent_from_key(str(sample.key_expr))
            with self._lock:
                self.alive[aid] = sample.kind == zenoh.SampleKind.PUT

        self._subs = [
            self.session.declare_subscriber(wire.all_telemetry_key(FLEET), on_telemetry),
            self.session.liveliness().declare_subscriber(
                wire.all_alive_key(FLEET), on_live, history=True
            ),
        ]
        self._stored: bytes | None = None

        def on_query(query) -> None:
            if self._stored is not None:
                query.reply(wire.map_key(FLEET, "m1"), self._stored)

        self._subs.append(self.session.declare_queryable(wire.all_maps_key(FLEET), on_query))
        self._subs.append(declare_time_queryable(self.session, FLEET))  # the server's clock

    def publish(self, payload: bytes, mission: str = "m1", *, store: bool = True) -> None:
        if store:
            self._stored = payload
        self.session.put(wire.map_key(FLEET, mission), payload)

    def telemetry(self) -> list[wire.TelemetrySample]:
        with self._lock:
            return list(self.samples)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


class Relay:
    """UDP between vehicle and bridge; records what the bridge sends to the vehicle.

    The vehicle sends to ``vehicle_port`` (``--mavlink udpout:127.0.0.1:<vehicle_port>``); the
    relay forwards to the bridge on ``bridge_port`` and sends the bridge's replies back to the
    vehicle's address.  ``to_vehicle`` holds (arrival time s, MAVLink message id) per packet.
    """

    def __init__(self, bridge_port: int) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.vehicle_port = self.front.getsockname()[1]
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.bridge = ("127.0.0.1", bridge_port)
        self.vehicle_addr = None
        self.to_vehicle: list[tuple[float, int]] = []
        self.from_vehicle: list[bytes] = []
        self.cut = False  # True: drop everything (the vehicle "disappears")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in ready:
                data, addr = s.recvfrom(65536)
                if self.cut:
                    continue
                if s is self.front:
                    self.vehicle_addr = addr
                    self.from_vehicle.append(data)
                    self.back.sendto(data, self.bridge)
                elif self.vehicle_addr is not None:
                    if data[:1] == b"\xfd" and len(data) >= 10:
                        msg_id = int.from_bytes(data[7:10], "little")
                        self.to_vehicle.append((time.time(), msg_id))
                    self.front.sendto(data, self.vehicle_addr)

    def inject(self, data: bytes) -> None:
        """Send bytes to the vehicle as another MAVLink peer on its link would (a pilot)."""
        assert self.vehicle_addr is not None
        self.front.sendto(data, self.vehicle_addr)

    def setpoint_times(self) -> list[float]:
        return [t for t, m in self.to_vehicle if m == SET_POSITION_TARGET_LOCAL_NED]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.front.close()
        self.back.close()


def fleet(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


def start_vehicle(port: int, start: str = "0,0,0", *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        fleet("vehicle", "--mavlink", f"udpout:127.0.0.1:{port}", "--sysid", "1",
              "--start", start, "--mass-kg", "0.5", "--min-thrust-N", "2",
              "--max-thrust-N", "15", "--duration-s", "60", "-q", *extra),
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def start_bridge(port: int, router: Router, key_file: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        fleet("bridge", "--mavlink", f"udpin:127.0.0.1:{port}", "--agent-id", "b00",
              "--reference", f"0,0,{ALT}", "--router", router.endpoint,
              "--public-key", str(key_file), "--fleet", FLEET, "--max-thrust-N", "15",
              "--insecure-zenoh",
              "--tracking-budget-m", "0.05", "--duration-s", "60", "--log-level", "info",
              *extra),
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def stop(*procs: subprocess.Popen) -> list[str]:
    errs = []
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            _out, err = p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            _out, err = p.communicate(timeout=5)
        errs.append(err or "")
    return errs


@pytest.fixture()
def router():
    r = Router()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture()
def key_file(tmp_path) -> Path:
    p = tmp_path / "fleet_ed25519.pub"
    p.write_text(wire.encode_public_key(KEY) + "\n")
    return p


def settled_at_reference(router: Router, reference=(0.0, 0.0, ALT)) -> bool:
    s = router.telemetry()
    return (
        bool(s)
        and s[-1].state == wire.STATE_IDLE
        and math.dist(s[-1].position, reference) < 0.01
        and abs(s[-1].velocity[2]) < 0.01
    )


# -- pure parts -----------------------------------------------------------------------------------


def test_frames_thrust_and_approach_are_consistent() -> None:
    o = (2.0, -1.0, 0.5)
    p = (3.0, 4.0, 5.0)
    assert local_to_plan(plan_to_local(p, o), o) == pytest.approx(p)
    assert plan_to_local(p, o) == pytest.approx((1.0, 5.0, 4.5))
    # a thrust vector -> attitude quaternion (as the vehicle sends it) -> thrust vector
    for t_enu in [(0.0, 0.0, 4.9), (1.0, -2.0, 6.0), (-3.0, 0.5, 3.0)]:
        q = rotation_to_quaternion(thrust_to_rotation(t_enu, 0.3))
        back = thrust_vector_enu(q, math.dist(t_enu, (0, 0, 0)))
        assert back == pytest.approx(t_enu, abs=1e-9)
    a = Approach.plan((0, 0, 0), (0, 0, 5), 10.0, 1.5, 1.0)
    assert a.at(10.0) == ((0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert a.at(a.t0_s + a.duration_s)[0] == pytest.approx((0, 0, 5))
    peak = max(abs(a.at(10.0 + a.duration_s * k / 1000)[2][2]) for k in range(1001))
    assert peak == pytest.approx(1.5, rel=1e-3)


def test_core_follows_the_agent_state_rules_and_ends_the_stream() -> None:
    core = BridgeCore(BridgeConfig("b0", (0.0, 0.0, ALT), origin_enu=(0.0, 0.0, 0.5)))
    env = wire.parse_map_envelope(envelope(100.0))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    core.vehicle_position = (0.0, 0.0, 0.5)
    assert core.decide(None, 50.0)[0] == wire.STATE_IDLE
    # not yet active: the stream holds where the vehicle is, in the local frame
    assert core.source(None, 50.0)[0] == pytest.approx((0.0, 0.0, 0.0))
    core.engaged(50.0)
    assert core.approach is not None and core.approach.end == (0.0, 0.0, ALT)
    state, sp, stream = core.decide(vm, 99.0)
    assert (state, stream) == (wire.STATE_WAITING, True)
    assert sp[0] == pytest.approx((0.0, 0.0, ALT))  # the take-off's end
    core.vehicle_position = (0.0, 0.0, ALT)  # it got there
    assert core.decide(vm, 100.0)[0] == wire.STATE_FLYING  # joined at t = 0
    state, sp, _ = core.decide(vm, 101.0)

    assert state == wire.STATE_FLYING and sp[0][0] == pytest.approx(0.75)
    assert core.source(vm, 101.0)[0] == pytest.approx((0.75, 0.0, ALT - 0.5))
    assert core.decide(vm, 102.0 + 1e-6)[0] == wire.STATE_AT_GOAL
    assert core.source(vm, 102.0 + 1e-6) is None
    assert not core.has_work(vm, 103.0)
    withdraw = wire.parse_map_envelope(
        wire.build_withdraw_envelope(
            fleet=FLEET, mission_id="m1", plan_version=2, issued_unix_s=101.0, private_key=KEY
        )
    )
    wvm = VerifiedMap(withdraw, None, 0.0)
    core.vehicle_position = (0.7, 0.0, ALT)
    state, sp, stream = core.decide(wvm, 101.0)
    assert (state, stream, sp[0]) == (wire.STATE_WITHDRAWN, False, (0.7, 0.0, ALT))
    expired = core.decide(vm, 100.0 + 601.0)
    assert expired[0] == wire.STATE_EXPIRED and expired[2] is False
    with pytest.raises(BridgeConfigError, match="rate_hz"):
        BridgeConfig("b0", (0, 0, 1), rate_hz=10.0)
    with pytest.raises(BridgeConfigError, match="reference_position"):
        BridgeConfig("b0", (0, 0))


def test_core_off_its_setpoint_at_t0_misses_the_start_and_holds() -> None:
    """On the ground at t = 0 (no take-off): missed_start, the stream ends, PX4 holds there."""
    core = BridgeCore(BridgeConfig("b0", (0.0, 0.0, ALT), tracking_budget_m=0.05))
    env = wire.parse_map_envelope(envelope(100.0))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    core.vehicle_position = (0.0, 0.0, 0.0)
    state, sp, stream = core.decide(vm, 99.0)
    assert (state, sp[0], stream) == (wire.STATE_WAITING, (0.0, 0.0, 0.0), True)  # holds
    state, sp, stream = core.decide(vm, 100.02)
    assert (state, sp[0], stream) == (wire.STATE_MISSED_START, (0.0, 0.0, 0.0), False)
    assert core.decide(vm, 101.0)[0] == wire.STATE_MISSED_START  # for the rest of the mission
    assert core.source(vm, 101.0) is None and not core.has_work(vm, 101.0)
    # within the budget (4 cm off the setpoint) it joins
    near = BridgeCore(BridgeConfig("b1", (0.0, 0.0, ALT), tracking_budget_m=0.05))
    near.vehicle_position = (0.04, 0.0, ALT)
    assert near.decide(vm, 100.0)[0] == wire.STATE_FLYING and near.joined == "m1"


def test_core_takes_off_once_only_before_the_start_and_never_flies_back() -> None:
    env = wire.parse_map_envelope(envelope(100.0))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    # a take-off that would end after the start is not flown
    late = BridgeCore(BridgeConfig("b0", (0.0, 0.0, ALT)))
    late.vehicle_position = (0.0, 0.0, 0.0)
    late.engaged(99.5, vm)
    assert late.approach is None and late.took_off
    assert late.decide(vm, 99.8)[1][0] == (0.0, 0.0, 0.0)  # holds on the ground
    # one that ends before it is
    core = BridgeCore(BridgeConfig("b1", (0.0, 0.0, ALT)))
    core.vehicle_position = (0.0, 0.0, 0.0)
    core.engaged(90.0, vm)
    assert core.approach is not None and core.approach.t0_s + core.approach.duration_s < 100.0
    core.vehicle_position = (0.0, 0.0, ALT)
    assert core.decide(vm, 100.0)[0] == wire.STATE_FLYING
    assert core.decide(vm, 103.0)[0] == wire.STATE_AT_GOAL
    # after the mission, at (1.5, 0, ALT): a new engagement for mission m2 plans no approach
    # back to the reference, and the vehicle holds where it is while waiting
    core.vehicle_position = (1.5, 0.0, ALT)
    core.approach = None
    env2 = wire.parse_map_envelope(envelope(200.0, version=2, mission="m2"))
    vm2 = VerifiedMap(env2, env2.motion_map(), 0.0)
    core.engaged(150.0, vm2)
    assert core.approach is None
    state, sp, stream = core.decide(vm2, 199.0)
    assert (state, sp[0], stream) == (wire.STATE_WAITING, (1.5, 0.0, ALT), True)
    assert core.decide(vm2, 200.0)[0] == wire.STATE_MISSED_START  # X_i is 1.5 m away


def test_core_without_a_good_clock_neither_takes_off_nor_joins() -> None:
    from firmware_sim.clock import EXACT, ClockEstimate

    env = wire.parse_map_envelope(envelope(100.0))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    core = BridgeCore(BridgeConfig("b0", (0.0, 0.0, ALT)))
    core.vehicle_position = (0.0, 0.0, 0.0)
    core.clock = None
    assert core.decide(None, 50.0)[0] == wire.STATE_UNSYNCED
    core.engaged(50.0, vm)
    assert core.approach is None and not core.took_off  # asked again once the clock is good
    core.clock = ClockEstimate(0.25, 0.001)
    assert core.decide(vm, 99.0)[0] == wire.STATE_UNSYNCED
    assert "+250.0 ms" in core.refusal
    core.clock = EXACT
    core.engaged(60.0, vm)
    assert core.approach is not None
    # the telemetry reports the clock it flew on
    from firmware_sim.mavlink.offboard import VehicleTelemetry

    core.clock = ClockEstimate(-0.002, 0.0005)
    vt = VehicleTelemetry(
        time_s=61.0,
        time_boot_ms=1000,
        position=(0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0),
        thrust_normalized=0.3,
        thrust_N=4.9,
        armed=True,
        mode="OFFBOARD",
    )
    s = core.telemetry(vt, 61.0, (0.0, 0.0, 4.9), vm)
    assert (s.clock_offset_s, s.clock_uncertainty_s) == (-0.002, 0.0005)


def test_sample_time_maps_the_vehicle_clock_through_the_fit_never_after_arrival() -> None:
    # the vehicle's clock runs at 0.985 of ours and read 10 s at our 1000 s
    fit = VehicleClockFit(
        t0_s=1000.0, v0_s=10.0, rate=0.985, rate_known=True, uncertainty_s=0.001,
        rate_stderr=1e-5, exchanges=20, rejected=0, span_s=5.0, median_rtt_s=0.001,
    )  # fmt: skip
    # a sample taken at our 1100 s reads 10 + 0.985 * 100 = 108.5 s on the vehicle; it arrived
    # 3 ms later: it is stamped when it was taken, not 1.5 s late as at wall rate
    assert sample_time(fit, 1100.003, 108_500, 0.02) == pytest.approx(1100.0, abs=1e-9)
    # a stamp the fit puts after the arrival is clamped to the arrival
    assert sample_time(fit, 1099.9, 108_500, 0.02) == 1099.9
    # without a fit, or with one beyond the bound: the arrival time
    assert sample_time(None, 1100.003, 108_500, 0.02) == 1100.003
    assert sample_time(replace(fit, uncertainty_s=0.05), 1100.003, 108_500, 0.02) == 1100.003


def test_a_vehicle_whose_clock_runs_slow_is_stamped_on_the_fleets_clock(router) -> None:
    """The simulated autopilot's clock runs at 0.95 of wall time (PX4 SITL's ran at 0.985).
    Its samples reach the fleet stamped when they were taken: within a few ms of their arrival
    for the whole run, where a stamp that trusts time_boot_ms to run at wall rate falls 50 ms
    further behind every second (0.5 s behind is a false `silent`).  Real UDP MAVLink, a real
    Zenoh router and time service, the bridge's and the vehicle's real link loops."""
    port = free_port(socket.SOCK_DGRAM)
    stop_vehicle = threading.Event()
    done: dict[str, object] = {}

    def vehicle() -> None:
        cfg = VehicleConfig(mass_kg=0.5, min_thrust_N=2.0, max_thrust_N=15.0, clock_rate=0.95)
        done["px4"], _ = run_vehicle(
            f"udpout:127.0.0.1:{port}", cfg, clock=time.time, duration_s=10.0,
            should_stop=stop_vehicle.is_set,
        )  # fmt: skip

    session = open_client([router.endpoint], retry_for_s=2.0)
    try:
        receiver = MapReceiver(session, FLEET, KEY.public_key())
        config = BridgeConfig(
            "b00", (0.0, 0.0, ALT), offboard=OffboardConfig(max_thrust_N=15.0),
        )  # fmt: skip
        runner = BridgeRunner(session, FLEET, config, receiver, clock=time.time)
        t = threading.Thread(target=vehicle, daemon=True)
        t.start()
        try:
            stats = runner.run(f"udpin:127.0.0.1:{port}", duration_s=2.5)
        finally:
            stop_vehicle.set()
            t.join(5.0)
    finally:
        session.close()
    assert not t.is_alive()
    fit = stats.vehicle_clock
    assert fit is not None and fit.rate_known
    assert fit.rate == pytest.approx(0.95, abs=0.003)
    assert fit.uncertainty_s < 0.005
    # the vehicle asked at 10 Hz (TIMESYNC) and 1 Hz (PING) over the 2.5 s, fewer when a busy
    # machine delays its start (a CI run answered 14 and 1)
    assert stats.link_clock.timesync_answered >= 10
    assert stats.link_clock.pings_answered >= 1
    with router._lock:
        arrivals = list(router.arrivals)
    assert len(arrivals) > 30
    lags = [rx - s.t_unix_s for rx, s in arrivals]
    # never stamped after its arrival, and never more than the link's latency before it
    assert min(lags) > -0.002
    assert max(lags) < 0.02, max(lags)
    # the run lasted long enough for the wall-rate assumption to have been 50+ ms off
    assert arrivals[-1][0] - arrivals[0][0] > 1.5


# -- against real processes -----------------------------------------------------------------------


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_vehicle_takes_off_and_follows_the_map_and_the_telemetry_reads_like_an_agent(
    router, key_file
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file)
    vehicle = start_vehicle(port)
    try:
        assert wait_for(lambda: router.alive.get("b00"), 15.0), "bridge token"
        assert wait_for(lambda: settled_at_reference(router), 20.0), "took off to the reference"
        start = time.time() + 1.0
        router.publish(envelope(start))
        assert wait_for(lambda: time.time() > start + 3.0, 10.0)
    finally:
        errs = stop(bridge, vehicle)
    assert bridge.returncode == 0, errs[0][-2000:]
    s = [x for x in router.telemetry() if x.mission_id == "m1"]
    states = [x.state for x in s]
    assert states[0] == wire.STATE_WAITING and states[-1] == wire.STATE_AT_GOAL
    assert wire.STATE_FLYING in states
    flying = [x for x in s if x.state == wire.STATE_FLYING]
    t = [x.t_unix_s for x in flying]
    assert t[0] - start < 0.1 and start + 2.0 - t[-1] < 0.1
    assert len(flying) > 2.0 * 25  # the vehicle's 30 Hz position stream, relayed
    # the simulated autopilot flies up to about 45 ms ahead of its setpoints (docs/mavlink.md):
    # 6.3 cm at this map's peak speed, 1.875 * 1.5 m / 2 s = 1.4 m/s
    assert max(x.tracking_error_m for x in flying) < 0.08
    for x in s:
        assert x.command_kind == wire.COMMAND_THRUST and 2.0 <= x.command_N <= 15.0
        assert x.tracking_error_m == pytest.approx(math.dist(x.position, x.setpoint_position))
    mid = min(flying, key=lambda x: abs(x.t_unix_s - (start + 1.0)))
    assert mid.position == pytest.approx((0.75, 0.0, ALT), abs=0.08)
    assert mid.velocity[0] == pytest.approx(1.40625, abs=0.05)
    assert s[-1].position == pytest.approx((1.5, 0.0, ALT), abs=0.02)
    assert "approach from" in errs[0]


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_a_newer_mission_from_where_the_vehicle_is_is_flown_and_one_from_elsewhere_missed(
    router, key_file
) -> None:
    """m1 goes out and back, so the vehicle ends at X_i; m2 starts at X_i: a new engagement
    flies it, to (1, 0, ALT).  m3 starts at X_i again, 1 m away: the vehicle does not fly back
    on its own (the old bridge did, in a straight unchecked line); it misses the start and holds.
    """
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file)
    vehicle = start_vehicle(port)
    try:
        assert wait_for(lambda: settled_at_reference(router), 25.0)
        start1 = time.time() + 0.5
        router.publish(envelope(start1, m=round_trip_map(dx=1.0, leg_s=1.0)))
        assert wait_for(lambda: time.time() > start1 + 2.5, 10.0)
        start2 = time.time() + 2.0
        router.publish(envelope(start2, version=2, mission="m2", m=line_map(dx=1.0,
                                duration_s=1.0)), "m2")  # fmt: skip
        assert wait_for(lambda: time.time() > start2 + 1.5, 12.0)
        start3 = time.time() + 1.5
        router.publish(envelope(start3, version=3, mission="m3", m=line_map(dx=1.0,
                                duration_s=1.0)), "m3")  # fmt: skip
        assert wait_for(lambda: time.time() > start3 + 1.5, 12.0)
    finally:
        errs = stop(bridge, vehicle)
    assert bridge.returncode == 0, errs[0][-2000:]
    assert errs[0].count("new map to fly; engaging again") == 2
    # (m3 is missed before the new client is active: its stream ends before OFFBOARD, and
    # the vehicle stays in the HOLD it was left in after m2)
    assert errs[0].count("vehicle link done: source ended") == 3
    assert errs[0].count("approach from") == 1  # the take-off only
    s2 = [x for x in router.telemetry() if x.mission_id == "m2"]
    first_flying = next(x for x in s2 if x.state == wire.STATE_FLYING)
    assert first_flying.position == pytest.approx((0.0, 0.0, ALT), abs=0.03)
    assert max(x.tracking_error_m for x in s2 if x.state == wire.STATE_FLYING) < 0.08
    assert s2[-1].state == wire.STATE_AT_GOAL
    assert s2[-1].position == pytest.approx((1.0, 0.0, ALT), abs=0.02)
    s3 = [x for x in router.telemetry() if x.mission_id == "m3"]
    assert {x.state for x in s3} == {wire.STATE_WAITING, wire.STATE_MISSED_START}
    assert all(x.position == pytest.approx((1.0, 0.0, ALT), abs=0.03) for x in s3)  # held
    assert "missed the start of mission m3" in errs[0]


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_origin_maps_the_vehicle_local_frame_into_the_plan_frame(router, key_file) -> None:
    from firmware_sim.mavlink import packets as pk

    bridge_port = free_port(socket.SOCK_DGRAM)
    relay = Relay(bridge_port)
    # the vehicle's home lies at (2, 1, 0) in the plan's frame; it boots there (local 0, 0, 0)
    bridge = start_bridge(bridge_port, router, key_file, f"--reference=2,1,{ALT}",
                          "--origin=2,1,0")  # fmt: skip
    vehicle = start_vehicle(relay.vehicle_port)
    try:
        assert wait_for(lambda: settled_at_reference(router, (2.0, 1.0, ALT)), 25.0)
    finally:
        stop(bridge, vehicle)
        relay.close()
    local = [
        m for data in relay.from_vehicle[-60:] for m in pk.decode(data)
        if m.get_type() == "LOCAL_POSITION_NED"
    ]  # fmt: skip
    ned = pk.parse_local_position_ned(local[-1]).position
    assert ned == pytest.approx((0.0, 0.0, -ALT), abs=0.01)  # what the autopilot says (NED)
    last = router.telemetry()[-1]
    assert last.position == pytest.approx((2.0, 1.0, ALT), abs=0.01)  # what the fleet sees
    # (the take-off approach may still be within a millimetre of its end)
    assert last.setpoint_position == pytest.approx((2.0, 1.0, ALT), abs=0.005)


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_forged_map_is_rejected_and_never_flown(router, key_file) -> None:
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file)
    vehicle = start_vehicle(port)
    try:
        assert wait_for(lambda: settled_at_reference(router), 25.0)
        router.publish(envelope(time.time() + 0.2, key=FORGER), store=False)
        assert wait_for(lambda: router.rejections, 5.0)
        time.sleep(2.5)
    finally:
        errs = stop(bridge, vehicle)
    assert bridge.returncode == 0, errs[0][-2000:]
    assert [r.reason for r in router.rejections] == ["wrong_key"]
    assert router.rejections[0].agent_id == "b00"
    after = [x for x in router.telemetry() if x.t_unix_s > router.rejections[0].t_unix_s]
    assert after and all(x.state == wire.STATE_IDLE and x.mission_id is None for x in after)
    assert all(math.dist(x.position, (0, 0, ALT)) < 0.01 for x in after)  # did not move


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_no_setpoint_reaches_the_vehicle_after_the_map_ends_and_it_holds(router, key_file) -> None:
    bridge_port = free_port(socket.SOCK_DGRAM)
    relay = Relay(bridge_port)
    bridge = start_bridge(bridge_port, router, key_file)
    vehicle = start_vehicle(relay.vehicle_port)
    try:
        assert wait_for(lambda: settled_at_reference(router), 25.0)
        start = time.time() + 0.5
        router.publish(envelope(start, m=line_map(dx=1.0, duration_s=1.0)))
        end = start + 1.0
        assert wait_for(lambda: time.time() > end + 2.0, 10.0)
    finally:
        errs = stop(bridge, vehicle)
        relay.close()
    assert bridge.returncode == 0, errs[0][-2000:]
    sp = relay.setpoint_times()
    assert len(sp) > 20
    before = [t for t in sp if t < end]
    gaps = [b - a for a, b in itertools.pairwise(before)]
    # 20 Hz; the worst gap only has to respect PX4's 2 Hz offboard rule (this machine is shared,
    # so a scheduling hiccup of a few tens of ms is not a failure; the benchmark measures gaps)
    assert statistics.median(gaps) == pytest.approx(0.05, rel=0.1)
    assert max(gaps) < 0.5
    after = [t for t in sp if t >= end]
    # at most one setpoint in flight at the end, none streamed on after it
    assert len(after) <= 1 and sp[-1] < end + 0.2, f"setpoints after the end: {after}"
    late = [x for x in router.telemetry() if x.t_unix_s > end + 1.2]  # past the 1 s loss timeout
    assert late and all(x.state == wire.STATE_AT_GOAL for x in late)
    assert all(math.dist(x.position, (1.0, 0.0, ALT)) < 0.02 for x in late)  # holding there
    assert "source ended" in errs[0] and "done" in errs[0]


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_vehicle_taken_out_of_offboard_mid_flight_is_reengaged_and_flies_on(
    router, key_file
) -> None:
    from firmware_sim.mavlink import packets as pk

    bridge_port = free_port(socket.SOCK_DGRAM)
    relay = Relay(bridge_port)
    bridge = start_bridge(bridge_port, router, key_file)
    vehicle = start_vehicle(relay.vehicle_port)
    try:
        assert wait_for(lambda: settled_at_reference(router), 25.0)
        start = time.time() + 0.5
        router.publish(envelope(start, m=line_map(dx=3.0, duration_s=4.0)))
        assert wait_for(lambda: time.time() > start + 1.0, 5.0)
        # a pilot (system 255, a ground station) switches the vehicle to HOLD in flight
        hold = pk.build_set_mode(1, 1, pk.HOLD)
        relay.inject(pk.encode(hold, pk.LinkHeader(255, 190, 0)))
        t_hold = time.time()
        assert wait_for(lambda: time.time() > start + 5.5, 10.0)
    finally:
        errs = stop(bridge, vehicle)
        relay.close()
    assert bridge.returncode == 0, errs[0][-2000:]
    assert "recovering: vehicle left OFFBOARD (now HOLD); asking again (1/3)" in errs[0]
    after = errs[0].split("recovering:", 1)[1]
    assert "vehicle link active: armed and in OFFBOARD" in after
    s = [x for x in router.telemetry() if x.mission_id == "m1"]
    # while it held, the map moved on: the telemetry shows it, then the vehicle catches up
    during = [x for x in s if t_hold < x.t_unix_s < t_hold + 2.0]
    assert max(x.tracking_error_m for x in during) > 0.2
    assert s[-1].state == wire.STATE_AT_GOAL
    assert s[-1].position == pytest.approx((3.0, 0.0, ALT), abs=0.02)


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_vehicle_that_does_not_answer_is_retried_within_bounds_then_reported(
    router, key_file
) -> None:
    port = free_port(socket.SOCK_DGRAM)  # nobody sends here
    bridge = start_bridge(port, router, key_file, "--vehicle-timeout-s", "1",
                          "--max-restarts", "1")  # fmt: skip
    try:
        assert wait_for(lambda: router.alive.get("b00"), 15.0)
        bridge.wait(20.0)  # raises if it never gives up
    finally:
        (err,) = stop(bridge)
    assert bridge.returncode == 4, err[-2000:]
    # the first try and one retry, each logged when it failed
    assert err.count("vehicle link failed: no HEARTBEAT from system 1 within 1.0 s") == 2
    assert "restarting the offboard sequence (1/1)" in err
    assert "gave up on the vehicle" in err
    assert wait_for(lambda: router.alive.get("b00") is False, 3.0)  # its token is gone
    assert router.telemetry() == []  # nothing invented without a vehicle


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_arming_refused_twice_is_retried_then_the_vehicle_flies(router, key_file) -> None:
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file)
    vehicle = start_vehicle(port, "0,0,0", "--refuse-arming", "2")
    try:
        assert wait_for(lambda: settled_at_reference(router), 25.0)
    finally:
        errs = stop(bridge, vehicle)
    assert "vehicle link active: armed and in OFFBOARD" in errs[0]
    assert "restarting" not in errs[0]  # the client's own retries were enough


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_arming_refused_for_good_is_retried_within_bounds_and_the_vehicle_stays_put(
    router, key_file
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file, "--max-restarts", "1")
    vehicle = start_vehicle(port, "0,0,0", "--refuse-arming", "-1")
    try:
        bridge.wait(30.0)
    finally:
        errs = stop(bridge, vehicle)
    assert bridge.returncode == 4, errs[0][-2000:]
    assert errs[0].count("vehicle link failed: arm failed after 5 attempts: DENIED") == 2
    assert "gave up on the vehicle" in errs[0]
    s = router.telemetry()
    assert s, "the telemetry of a vehicle that is there is relayed"
    # it never left the ground, and the telemetry says how far it is from where it should be
    # (unsynced only for as long as its first clock exchange takes)
    assert all(x.state in (wire.STATE_IDLE, wire.STATE_UNSYNCED) for x in s)
    assert all(x.position[2] < 0.01 for x in s)
    # and it holds where it is: its setpoint is the ground, not the reference it cannot reach
    assert all(x.tracking_error_m < 0.01 for x in s)
    assert all(x.setpoint_position[2] < 0.01 for x in s)


# -- the certified stop over the bridge (fake clock) --------------------------------------------


def _flown(core: BridgeCore, vm_at, t_from: float, t_to: float, start: float):
    """(mission time, state, setpoint, stream) at 50 Hz; the vehicle is where it was told."""
    out = []
    for k in range(round((t_to - t_from) * 50) + 1):
        t = t_from + k / 50
        state, sp, stream = core.decide(vm_at(t), start + t)
        if stream:
            core.vehicle_position = sp[0]
        out.append((t, state, sp, stream))
    return out


@pytest.mark.parametrize("late_by", [-0.5, 0.2])
def test_core_flies_a_signed_stop_to_rest_on_its_path_then_ends_the_stream(late_by) -> None:
    cs = case_study("paper_case_study_3d")
    t_h = cs.peak_of_leg_2_s
    start = 1000.0
    flying = received(map_bytes(start, start + 100.0, example="paper_case_study_3d"))
    stopped = received(
        map_bytes(start, start + 100.0, example="paper_case_study_3d"), stop_bytes(t_h)
    )
    stop = plan_stop(cs.motion_map, t_h)
    assert stop.kind == "brake" and stop.duration_s <= cs.doc.stop.worst_stop_time_s
    X = tuple(cs.X[5])
    core = BridgeCore(BridgeConfig("b5", X))
    core.vehicle_position = X
    runs = _flown(core, lambda t: stopped if t >= t_h + late_by else flying, 0.0, t_h + 3.0, start)
    settle = core.config.end_settle_s
    for t, state, sp, stream in runs:
        if t <= t_h or t < t_h + late_by:
            assert state == wire.STATE_FLYING and stream
            continue
        want = stop.setpoint(cs.motion_map, t, X)
        assert sp[0] == pytest.approx(want[0], abs=1e-12)
        assert sp[1] == pytest.approx(want[1], abs=1e-12)
        if t < stop.t_rest_s:
            assert state == wire.STATE_STOPPING and stream
        else:
            assert state == wire.STATE_PAUSED and sp[1] == (0.0, 0.0, 0.0)
            assert stream == (t < stop.t_rest_s + settle)
    assert not runs[-1][3] and core.source(stopped, start + t_h + 3.0) is None
    assert not core.has_work(stopped, start + t_h + 3.0)


def test_core_performs_the_stop_itself_when_its_map_expires() -> None:
    cs = case_study("paper_case_study_3d")
    t_exp = cs.peak_of_leg_2_s
    start = 1000.0
    vm = received(map_bytes(start, start + t_exp, example="paper_case_study_3d"))
    X = tuple(cs.X[0])
    core = BridgeCore(BridgeConfig("b0", X))
    core.vehicle_position = X
    runs = _flown(core, lambda t: vm, 0.0, t_exp + 3.0, start)
    stop = plan_stop(cs.motion_map, t_exp)
    after = [r for r in runs if r[0] > t_exp + 1e-9]
    assert {r[1] for r in after} == {wire.STATE_EXPIRED}
    for t, _state, sp, stream in after:
        assert sp[0] == pytest.approx(stop.setpoint(cs.motion_map, t, X)[0], abs=1e-12)
        assert stream == (t < stop.t_rest_s + core.config.end_settle_s)
    goal = evaluate(cs.motion_map, 99.0, X)[0]
    assert math.dist(after[-1][2][0], goal) > 0.5  # stopped on its path, not at the goal


# -- take-off from the ground, landing, honest thrust (issue 14; fake clock) ----------------------

GROUND = 0.0


def climb_map(height: float = 3.0, duration_s: float = 4.0) -> MotionMap:
    """A vertical climb from a start box at ground height (the take-off's first phase)."""
    a = BoxPose(center=(0.0, 0.0, GROUND), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    b = BoxPose(center=(0.0, 0.0, GROUND + height), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    return MotionMap(
        dim=3,
        reference_center=(0.0, 0.0, GROUND),
        reference_yaw_rad=0.0,
        phases=(Phase(t0_s=0.0, duration_s=duration_s, profile="min_jerk", start=a, end=b),),
    )


def _vt(position, *, armed: bool | None, t: float = 0.0, thrust_N: float | None = 9.8):
    from firmware_sim.mavlink.offboard import VehicleTelemetry

    return VehicleTelemetry(
        time_s=t,
        time_boot_ms=int(t * 1000),
        position=position,
        velocity=(0.0, 0.0, 0.0),
        thrust_normalized=None if thrust_N is None else thrust_N / 20.0,
        thrust_N=thrust_N,
        armed=armed,
        mode="HOLD",
    )


def test_a_ground_start_learns_its_origin_arms_late_and_flies_the_map_from_t0() -> None:
    X = (2.0, -1.0, GROUND)
    env = wire.parse_map_envelope(envelope(100.0, m=climb_map()))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    core = BridgeCore(BridgeConfig("g0", X, learn_origin=True, tracking_budget_m=0.5))
    assert core.ground_start and core.took_off  # no approach of its own
    # PX4 on the ground: local z 0.4 m, xy 0.2 m off its origin, EKF noise of +-1 cm
    local = [(0.2 + 0.01 * (-1) ** k, -0.1, 0.4 - 0.01 * (-1) ** k) for k in range(40)]
    core.telemetry(_vt(local[0], armed=None), 50.0, (0.0, 0.0, 9.8), None)
    assert core.ground_local is None  # armed or not unknown before a HEARTBEAT
    for p in local:
        core.telemetry(_vt(p, armed=False), 50.0, (0.0, 0.0, 0.0), None)
    assert core.ground_local == pytest.approx((0.2, -0.1, 0.4), abs=1e-9)
    assert core.vehicle_position == pytest.approx(X, abs=0.011)
    assert core.origin == pytest.approx((1.8, -0.9, -0.4), abs=1e-9)
    # no arming without a map, nor before arm_lead_s ahead of its t = 0
    assert not core.may_engage(None, 50.0)
    assert not core.may_engage(vm, 100.0 - 3.0 - 0.01)
    assert core.may_engage(vm, 100.0 - 3.0 + 0.01)
    core.engaged(97.5, vm)
    assert core.approach is None
    # armed: the origin is frozen, whatever the EKF says next
    core.telemetry(_vt((0.5, 0.5, 0.4), armed=True), 98.0, (0.0, 0.0, 9.8), vm)
    assert core.origin == pytest.approx((1.8, -0.9, -0.4), abs=1e-9)
    assert core.vehicle_position == pytest.approx((2.3, -0.4, GROUND), abs=1e-9)
    state, sp, stream = core.decide(vm, 99.0)
    assert (state, stream) == (wire.STATE_WAITING, True)
    assert sp[0] == pytest.approx((2.3, -0.4, GROUND), abs=1e-9)  # holds where it stands
    core.telemetry(_vt((0.2, -0.1, 0.4), armed=True), 99.0, (0.0, 0.0, 9.8), vm)
    assert core.decide(vm, 100.0)[0] == wire.STATE_FLYING  # joined at t = 0
    # the stream carries the map from t = 0 in the local frame: 1 s into the climb
    want = evaluate(vm.motion_map, 1.0, X)[0]
    assert core.source(vm, 101.0)[0] == pytest.approx(plan_to_local(want, core.origin))
    assert core.end_action(vm, 104.5) == "hold"  # the map says hold (the default)
    # a reference in the air is no ground start: it arms at once and approaches
    air = BridgeCore(BridgeConfig("a0", (0.0, 0.0, 3.0), learn_origin=True))
    assert not air.ground_start and air.may_engage(None, 0.0)
    air.telemetry(_vt((0.2, 0.0, 0.4), armed=False), 1.0, (0.0, 0.0, 0.0), None)
    assert air.origin == (0.0, 0.0, 0.0) and air.ground_local is None


def test_the_end_of_a_landing_map_lands_and_a_hold_map_holds() -> None:
    m = climb_map()
    land = replace(m, end="land")
    X = (0.0, 0.0, GROUND)
    for mm, want in ((m, "hold"), (land, "land")):
        env = wire.parse_map_envelope(envelope(100.0, m=mm))
        vm = VerifiedMap(env, env.motion_map(), 0.0)
        core = BridgeCore(BridgeConfig("g0", X, learn_origin=True))
        core.vehicle_position = X
        assert core.decide(vm, 100.0)[0] == wire.STATE_FLYING
        assert core.end_action(vm, 102.0) == "hold"  # not at its end yet
        assert core.end_action(vm, 104.0 + 1e-6) == want
        assert core.source(vm, 104.0 + 1e-6) is None  # the stream ends; the client lands


def test_after_a_landing_map_s_end_telemetry_says_landing_then_landed_with_a_horizontal_error() -> (
    None
):
    land = replace(climb_map(), end="land")
    X = (0.0, 0.0, GROUND)
    env = wire.parse_map_envelope(envelope(100.0, m=land))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    core = BridgeCore(BridgeConfig("g0", X, learn_origin=False))
    final = evaluate(land, land.duration_s, X)[0]
    above = (final[0] + 0.3, final[1] - 0.4, final[2] - 1.0)  # 1 m down, 0.5 m aside
    s = core.telemetry(_vt(X, armed=True), 100.0, (0.0, 0.0, 9.8), vm)
    assert s is not None and s.state == wire.STATE_FLYING  # joined at t = 0
    s = core.telemetry(_vt(above, armed=True), 110.0, (0.0, 0.0, 9.0), vm)
    assert s is not None and s.state == wire.STATE_AT_GOAL  # LAND not accepted yet
    assert s.tracking_error_m == pytest.approx(math.dist(above, final))
    core.landing_of = (vm.mission_id, vm.plan_version)
    s = core.telemetry(_vt(above, armed=True), 111.0, (0.0, 0.0, 6.0), vm)
    assert s is not None and s.state == wire.STATE_LANDING
    assert s.tracking_error_m == pytest.approx(0.5)  # horizontal: the descent is PX4's
    assert s.setpoint_position == pytest.approx((final[0], final[1], GROUND))
    assert s.setpoint_velocity == (0.0, 0.0, 0.0)
    core.landed = (final[0], final[1], GROUND)
    s = core.telemetry(_vt((final[0], final[1], GROUND), armed=False), 115.0, (0, 0, 0.0), vm)
    assert s is not None and s.state == wire.STATE_LANDED and s.tracking_error_m == 0.0
    # a later plan version is not the one that landed: no landing state for it
    core.landing_of = (vm.mission_id, vm.plan_version - 1)
    s = core.telemetry(_vt(above, armed=True), 116.0, (0.0, 0.0, 9.0), vm)
    assert s is not None and s.state == wire.STATE_AT_GOAL


class ScriptedPx4:
    """PX4's answers to the offboard client, as real MAVLink 2 bytes from system 1 (a fake
    clock drives both; the real PX4 is flown in tests/e2e/test_px4_*.py)."""

    def __init__(self) -> None:
        self.armed = False
        self.mode = pk.HOLD
        self.landed = mav.MAV_LANDED_STATE_ON_GROUND
        self.seq = 0
        self.commands: list[int] = []
        self.param_requests: list[str] = []
        self.xy_vel_max = 12.0

    def _wire(self, msg):
        self.seq = (self.seq + 1) % 256
        (back,) = pk.decode(pk.encode(msg, pk.LinkHeader(1, 1, self.seq)))
        return back

    def heartbeat(self):
        return self._wire(pk.build_heartbeat_px4(armed=self.armed, mode=self.mode, system_status=3))

    def sys_state(self):
        return self._wire(pk.build_extended_sys_state(False, self.landed))

    def answer(self, sent) -> list:
        out = []
        for m in sent:
            (m,) = pk.decode(pk.encode(m, pk.LinkHeader(245, 191, 0)))
            kind = m.get_type()
            if kind == "PARAM_REQUEST_READ":
                self.param_requests.append(m.param_id)
                # PX4 SITL's values (px4-param show): 5 N per rotor, 4 rotors
                known = {"SIH_T_MAX": (5.0, pk.PARAM_REAL32), "CA_ROTOR_COUNT": (4, pk.PARAM_INT32),
                         "MPC_XY_VEL_MAX": (self.xy_vel_max, pk.PARAM_REAL32),
                         "MPC_TILTMAX_AIR": (45.0, pk.PARAM_REAL32)}  # fmt: skip
                if m.param_id in known:
                    value, kind_ = known[m.param_id]
                    out.append(self._wire(pk.build_param_value(
                        pk.ParamValue(m.param_id, value, kind_, 900, 12))))  # fmt: skip
            if kind != "COMMAND_LONG":
                continue
            cmd = pk.parse_command(m)
            self.commands.append(cmd.command)
            if cmd.command == mav.MAV_CMD_DO_SET_MODE:
                self.mode = pk.Px4Mode(int(cmd.params[1]), int(cmd.params[2]))
            elif cmd.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = cmd.params[0] == 1.0
            elif cmd.command == mav.MAV_CMD_NAV_LAND:
                self.mode = pk.Px4Mode(4, 6)  # AUTO.LAND
                self.landed = mav.MAV_LANDED_STATE_LANDING
            out.append(self._wire(pk.build_command_ack(cmd.command, 0, 245, 191)))
        return out


def test_the_client_arms_only_when_let_lands_at_the_end_and_reads_the_thrust_parameter() -> None:
    from firmware_sim.mavlink.offboard import ClientState, OffboardClient

    px4 = ScriptedPx4()
    gate = {"open": False, "end": False}
    telemetry = []

    def source(t):
        return None if gate["end"] else ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    client = OffboardClient(
        source,
        OffboardConfig(fallback_max_thrust_N=15.0),
        now_s=0.0,
        engage_when=lambda t: gate["open"],
        end_action=lambda: "land",
        on_telemetry=telemetry.append,
    )
    t = 0.0

    def run(seconds: float) -> None:
        nonlocal t
        for _ in range(round(seconds / 0.02)):
            t += 0.02
            inbox = [px4.heartbeat(), px4.sys_state()] if round(t * 50) % 25 == 0 else []
            for m in inbox + px4.answer(client.tick(t)):
                client.handle(m, t)

    assert client.max_thrust_N == 15.0  # the plan's, until the vehicle answers
    run(5.0)
    assert client.state == ClientState.PRESTREAM and not px4.armed  # on the ground, waiting
    assert px4.commands == [] and client.stream.sent > 50
    # the airframe's maximum from PX4 SIH's per-rotor parameter times its rotors: 5 N x 4
    assert px4.param_requests[:2] == ["SIH_T_MAX", "CA_ROTOR_COUNT"]
    assert client.max_thrust_N == 20.0
    assert client.vehicle.max_thrust_source == "parameters SIH_T_MAX = 5 N x CA_ROTOR_COUNT = 4"
    at = pk.build_attitude_target(1, (1.0, 0.0, 0.0, 0.0), 0.49)
    client.handle(px4._wire(at), t)
    client.handle(px4._wire(pk.build_local_position_ned(1, (0.0, 0.0, -0.3), (0, 0, 0))), t)
    assert telemetry[-1].thrust_N == pytest.approx(0.49 * 20.0)
    assert telemetry[-1].landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    gate["open"] = True
    run(2.0)
    assert client.state == ClientState.ACTIVE and px4.armed and px4.mode == pk.OFFBOARD
    px4.landed = mav.MAV_LANDED_STATE_IN_AIR
    run(1.0)
    gate["end"] = True
    run(1.0)
    assert client.state == ClientState.LANDING and px4.commands[-1] == mav.MAV_CMD_NAV_LAND
    sent = client.stream.sent
    run(3.0)
    assert client.state == ClientState.LANDING and client.stream.sent == sent  # no setpoints
    client.handle(px4._wire(pk.build_local_position_ned(2, (0.1, 0.2, 0.05), (0, 0, 0))), t)
    px4.landed = mav.MAV_LANDED_STATE_ON_GROUND  # PX4's land detector
    run(1.0)
    assert client.state == ClientState.DONE and not px4.armed, client.status
    assert px4.commands[-1] == mav.MAV_CMD_COMPONENT_ARM_DISARM
    assert client.landed is not None and client.landed[1] == pytest.approx((0.2, 0.1, -0.05))
    assert client.status.reason == "landed and disarmed"


def test_a_landing_that_never_touches_down_ends_within_its_bound() -> None:
    from firmware_sim.mavlink.offboard import ClientState, OffboardClient

    px4 = ScriptedPx4()
    px4.armed, px4.mode, px4.landed = True, pk.OFFBOARD, mav.MAV_LANDED_STATE_IN_AIR
    ended = {"v": False}
    client = OffboardClient(
        lambda t: None if ended["v"] else ((0.0, 0.0, 3.0), (0.0,) * 3, (0.0,) * 3),
        OffboardConfig(land_timeout_s=5.0, max_thrust_N=20.0),
        now_s=0.0,
        end_action=lambda: "land",
    )
    t = 0.0
    for k in range(1000):
        t = k * 0.02
        if t > 3.0:
            ended["v"] = True
        inbox = [px4.heartbeat(), px4.sys_state()] if k % 25 == 0 else []
        for m in inbox + px4.answer(client.tick(t)):
            client.handle(m, t)
        if client.finished:
            break
    assert client.state == ClientState.DONE and px4.armed
    assert "did not report being on the ground within 5 s" in client.status.reason
    assert px4.param_requests == []  # the maximum thrust was given: nothing asked
    assert t < 3.0 + 5.0 + 1.0


def test_a_map_that_starts_below_its_reference_is_a_ground_start_once_it_is_held() -> None:
    """The take-off form of a plan: the reference configuration at 3 m, the map's first pose
    (its ``start``) the same configuration translated down to the ground."""
    up = BoxPose(center=(0.0, 0.0, 3.0), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    ground = BoxPose(center=(0.0, 0.0, GROUND), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    m = MotionMap(
        dim=3,
        reference_center=(0.0, 0.0, 3.0),
        reference_yaw_rad=0.0,
        phases=(Phase(t0_s=0.0, duration_s=4.0, profile="min_jerk", start=ground, end=up),),
        start=ground,
    )
    env = wire.parse_map_envelope(envelope(100.0, m=m))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    X = (1.0, 0.5, 3.0)
    core = BridgeCore(BridgeConfig("g1", X, learn_origin=True))
    assert not core.ground_start  # nothing says where the map starts yet
    known = BridgeCore(BridgeConfig("g2", X, learn_origin=True, start_position=(1.0, 0.5, 0.0)))
    assert known.ground_start and known.took_off  # fleet bridge --plan knows it ahead
    core.telemetry(_vt((0.0, 0.0, -0.3), armed=False), 97.0, (0.0, 0.0, 0.0), vm)
    assert core.ground_start and core.start_point == pytest.approx((1.0, 0.5, GROUND))
    core.telemetry(_vt((0.0, 0.0, -0.3), armed=False), 97.1, (0.0, 0.0, 0.0), vm)
    assert core.vehicle_position == pytest.approx((1.0, 0.5, GROUND))
    assert core.may_engage(vm, 97.5) and not core.may_engage(vm, 96.0)
    assert core.decide(vm, 100.0)[0] == wire.STATE_FLYING


def test_a_vehicle_clock_whose_rate_changes_is_stamped_from_its_latest_reading() -> None:
    """PX4 SITL's lockstep clock slows when the machine is loaded: 0.988 of ours for 8 s, then
    0.970.  The least-squares line through the window's centre stamps the samples of the slow
    stretch 33 to 38 ms too early (against 4 PX4 on a loaded machine such drift reached 0.103 s:
    false 'clock' reports); through the latest readings, 7 to 11 ms."""
    from firmware_sim.mavlink.timesync import TimesyncExchange, VehicleClock

    def vehicle(t: float) -> float:  # the vehicle's clock at our t, s
        return 100.0 + 0.988 * min(t, 8.0) + 0.970 * max(t - 8.0, 0.0)

    clock = VehicleClock()
    for k in range(33):
        t = 0.5 * k
        clock.add(TimesyncExchange(t, vehicle(t + 0.0005), t + 0.001))
    fit = clock.fit(16.0)
    assert fit is not None and fit.rate_known
    for t in (16.0, 16.3, 16.5):  # a sample taken at our t, stamped through the fit
        assert abs(fit.to_local(vehicle(t)) - t) < 0.015
    assert fit.uncertainty_s < 0.1


def test_the_client_reads_the_controller_limits_it_is_asked_for_whatever_the_thrust() -> None:
    from firmware_sim.mavlink.offboard import OffboardClient

    px4 = ScriptedPx4()
    px4.xy_vel_max = 3.0
    names = ("MPC_TILTMAX_AIR", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP")
    client = OffboardClient(
        lambda t: ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        OffboardConfig(max_thrust_N=20.0, limit_params=names, param_attempts=3),
        now_s=0.0,
        engage_when=lambda t: False,
    )
    t = 0.0
    for _ in range(round(6.0 / 0.02)):
        t += 0.02
        inbox = [px4.heartbeat()] if round(t * 50) % 25 == 0 else []
        for m in inbox + px4.answer(client.tick(t)):
            client.handle(m, t)
    assert client.vehicle.params["MPC_XY_VEL_MAX"] == 3.0
    assert client.vehicle.params["MPC_TILTMAX_AIR"] == 45.0
    assert "MPC_Z_VEL_MAX_UP" not in client.vehicle.params  # this vehicle has none
    # the thrust was given: only the limits are asked, each answered one once, the absent one
    # at most param_attempts times
    assert px4.param_requests.count("MPC_XY_VEL_MAX") == 1
    assert px4.param_requests.count("MPC_Z_VEL_MAX_UP") == 3
    assert "SIH_T_MAX" not in px4.param_requests


def test_a_vehicle_whose_controller_cannot_follow_the_plan_is_not_armed_and_misses_the_start() -> (
    None
):
    from firmware_sim.vehicle_profile import controller_limit_problems

    needs = {"MPC_XY_VEL_MAX": 4.0, "MPC_TILTMAX_AIR": 8.7}
    assert controller_limit_problems({"MPC_XY_VEL_MAX": 12.0, "MPC_TILTMAX_AIR": 45.0}, needs) == []
    assert controller_limit_problems({}, needs) == []  # not reported: not PX4, no problem
    (why,) = controller_limit_problems({"MPC_XY_VEL_MAX": 3.0, "MPC_TILTMAX_AIR": 45.0}, needs)
    assert "MPC_XY_VEL_MAX is 3 m/s" in why and "4 m/s" in why and "raise MPC_XY_VEL_MAX" in why
    assert controller_limit_problems({"MPC_XY_VEL_MAX": 4.0 * (1 - 1e-9)}, needs) == []
    env = wire.parse_map_envelope(envelope(100.0, m=climb_map()))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    X = (0.0, 0.0, GROUND)
    core = BridgeCore(BridgeConfig("g0", X, learn_origin=False))
    core.vehicle_position = X
    assert core.may_engage(vm, 100.0 - 1.0)
    core.vehicle_problems = [why]
    assert not core.may_engage(vm, 100.0 - 1.0)  # never armed for this plan
    assert core.decide(vm, 99.0)[0] == wire.STATE_WAITING
    state, _sp, stream = core.decide(vm, 100.0)
    assert (state, stream) == (wire.STATE_MISSED_START, False)


def test_the_client_asks_the_vehicle_to_stop_the_streams_it_does_not_use() -> None:
    from firmware_sim.mavlink.offboard import OffboardClient

    px4 = ScriptedPx4()
    client = OffboardClient(
        lambda t: ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        OffboardConfig(max_thrust_N=20.0, quiet_unused=True),
        now_s=0.0,
        engage_when=lambda t: False,
    )
    imu = px4._wire(mav.MAVLink_highres_imu_message(0, *([0.0] * 13), 0))
    other = mav.MAVLink_highres_imu_message(0, *([0.0] * 13), 0)
    (other,) = pk.decode(pk.encode(other, pk.LinkHeader(7, 1, 0)))  # another system's
    sent = []
    t = 0.0
    for _ in range(round(5.0 / 0.02)):
        t += 0.02
        out = client.tick(t)
        sent += [pk.parse_command(m) for m in out if m.get_type() == "COMMAND_LONG"]
        inbox = [px4.heartbeat(), px4.sys_state(), imu, other] if round(t * 50) % 25 == 0 else []
        for m in inbox + px4.answer(out):
            client.handle(m, t)
    stops = sorted((c.params[0], c.params[1]) for c in sent
                   if c.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL)  # fmt: skip
    # HIGHRES_IMU (not read) asked off twice (UDP); HEARTBEAT, EXTENDED_SYS_STATE and
    # COMMAND_ACK (read) never; another system's stream is not this vehicle's to stop
    assert stops == [(float(mav.MAVLINK_MSG_ID_HIGHRES_IMU), -1.0)] * 2
    assert client.quieted == [mav.MAVLINK_MSG_ID_HIGHRES_IMU]
    assert client.state.value == "prestream"  # the ACKs of those commands changed nothing


class _Estimates:
    """A clock-offset source on a script (the runner's clock_sync: ``estimate(now)``)."""

    def __init__(self) -> None:
        from firmware_sim.clock import ClockEstimate

        self.now: ClockEstimate | None = ClockEstimate(0.012, 0.001)

    def estimate(self, now: float):
        return self.now


def test_a_joined_bridge_slews_its_clock_and_never_steps_its_setpoints() -> None:
    """The bridge streams the map's setpoints at mission time (local + offset): once joined, a
    new offset estimate is slewed in at SLEW_RATE (a step would step the position setpoint
    streamed to the autopilot by v x the step), and an estimate lost keeps the one flown.
    Before joining, the newest estimate is taken as it is."""
    from firmware_sim.clock import SLEW_RATE, ClockEstimate

    sync = _Estimates()
    runner = BridgeRunner(
        None,
        FLEET,
        BridgeConfig("b0", (0.0, 0.0, ALT)),
        MapReceiver(None, FLEET, KEY.public_key()),
        clock=lambda: 0.0,
        clock_sync=sync,
    )
    assert runner._clock_to_fly(100.0).offset_s == 0.012  # not joined: taken at once
    sync.now = ClockEstimate(0.0, 0.001)
    assert runner._clock_to_fly(100.02).offset_s == 0.0
    runner.core.clock = ClockEstimate(0.012, 0.001)
    runner.core.joined = "m1"
    flown = runner.core.clock = runner._clock_to_fly(100.04)
    assert flown.offset_s == pytest.approx(0.012 - SLEW_RATE * 0.02)
    assert flown.uncertainty_s == pytest.approx(0.001 + flown.offset_s)  # the gap left
    sync.now = None
    assert runner._clock_to_fly(100.06) is flown  # lost: the one flown is kept
