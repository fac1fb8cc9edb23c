"""The bridge streams and relays only what is sane, talks only to its pinned vehicle, and signs
(issue 15, items 4 and the bridge half of 5).

The attacks measured on main, each a test here:

- one junk datagram to ``fleet bridge``'s udpin port redirected its setpoint stream to the
  sender (pymavlink's udpin sends to every address it heard from): 31 packets/s to the attacker,
  13 to the vehicle.  Measured here in packets per second to each side;
- the bridge relayed 1e9 m positions and 2.9e10 N of thrust as agent telemetry, and positions
  from any peer using the vehicle's system id;
- a map whose setpoints leave the plan's domain was streamed as it was.

Pure parts drive :class:`BridgeCore` on a fake clock; the others run ``fleet bridge`` and
``fleet vehicle`` as processes on 127.0.0.1 with a Zenoh router in this process
(:class:`tests.firmware_sim.test_bridge.Router`).
"""

from __future__ import annotations

import math
import re
import select
import socket
import threading
import time
from pathlib import Path

import pytest

from firmware_sim import wire
from firmware_sim.bridge import (
    BridgeConfig,
    BridgeConfigError,
    BridgeCore,
    PlanDomain,
)
from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink import signing as sg
from firmware_sim.mavlink.link import PinnedUdpLink
from firmware_sim.mavlink.offboard import OffboardConfig, VehicleTelemetry
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from firmware_sim.zlink import VerifiedMap
from tests.firmware_sim.test_bridge import (
    ALT,
    KEY,
    SET_POSITION_TARGET_LOCAL_NED,
    Router,
    envelope,
    settled_at_reference,
    start_bridge,
    start_vehicle,
    stop,
)
from tests.helpers import free_port, wait_for

mav = pk.mav
BOX = PlanDomain(((-2.0, -2.0), (2.0, -2.0), (2.0, 2.0), (-2.0, 2.0)), (0.0, 3.0))
SIGNING_KEY = bytes(range(100, 132))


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


def far_map(dx: float = 10.0, duration_s: float = 2.0) -> MotionMap:
    """A line from (0, 0, ALT) to (dx, 0, ALT): it leaves the box BOX at x = 2."""
    a = BoxPose(center=(0.0, 0.0, ALT), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    b = BoxPose(center=(dx, 0.0, ALT), yaw_rad=0.0, scale=(1.0, 1.0, 1.0))
    return MotionMap(
        dim=3,
        reference_center=(0.0, 0.0, ALT),
        reference_yaw_rad=0.0,
        phases=(Phase(t0_s=0.0, duration_s=duration_s, profile="min_jerk", start=a, end=b),),
    )


def vt(position, thrust_N: float = 9.8, velocity=(0.0, 0.0, 0.0)) -> VehicleTelemetry:
    return VehicleTelemetry(
        time_s=0.0,
        time_boot_ms=0,
        position=position,
        velocity=velocity,
        thrust_normalized=thrust_N / 15.0,
        thrust_N=thrust_N,
        armed=True,
        mode="OFFBOARD",
    )


# -- pure parts -----------------------------------------------------------------------------------


def test_the_domain_measures_how_far_a_point_is_outside_it() -> None:
    assert BOX.distance_outside((0.0, 0.0, 1.0)) == 0.0
    assert BOX.distance_outside((2.0, 2.0, 3.0)) == 0.0  # on the boundary
    assert BOX.distance_outside((5.0, 0.0, 1.0)) == pytest.approx(3.0)
    assert BOX.distance_outside((5.0, 6.0, 1.0)) == pytest.approx(5.0)
    assert BOX.distance_outside((0.0, 0.0, -4.0)) == pytest.approx(4.0)
    assert BOX.distance_outside((5.0, 0.0, 7.0)) == pytest.approx(5.0)
    assert BOX.distance_outside((math.nan, 0.0, 1.0)) == math.inf
    # concave: an L whose notch is outside
    ell = PlanDomain(((0, 0), (4, 0), (4, 1), (1, 1), (1, 4), (0, 4)))
    assert ell.distance_outside((3.0, 3.0, 100.0)) == pytest.approx(2.0)  # no z range
    assert ell.distance_outside((0.5, 3.0, 0.0)) == 0.0
    with pytest.raises(BridgeConfigError, match=r"domain\.polygon: expected at least 3"):
        PlanDomain(((0, 0), (1, 1)))
    with pytest.raises(BridgeConfigError, match=r"domain\.z_range"):
        PlanDomain(BOX.polygon, (3.0, 0.0))
    with pytest.raises(BridgeConfigError, match="telemetry_margin_m"):
        BridgeConfig("b0", (0, 0, 1), telemetry_margin_m=-1.0)


def test_a_setpoint_outside_the_domain_is_never_streamed_the_vehicle_holds_at_the_last_one_in() -> (
    None
):
    core = BridgeCore(BridgeConfig("b0", (0.0, 0.0, ALT), domain=BOX, tracking_budget_m=0.05))
    env = wire.parse_map_envelope(envelope(100.0, m=far_map()))
    vm = VerifiedMap(env, env.motion_map(), 0.0)
    core.vehicle_position = (0.0, 0.0, ALT)
    core.took_off = True
    streamed = []
    for k in range(0, 200):  # t = 0 .. 1.99 s at 100 Hz (the map ends at 2 s)
        sp = core.source(vm, 100.0 + k * 0.01)
        assert sp is not None
        streamed.append(sp)
    xs = [sp[0][0] for sp in streamed]
    assert max(xs) <= 2.0 + 1e-6  # never outside
    first = xs.index(max(xs)) + 1  # the last setpoint inside was streamed as the map gave it
    held = streamed[first:]
    # the map crosses x = 2 at about t = 0.72 s; from then on every setpoint is the hold
    assert 0.6 < first * 0.01 < 0.85
    assert streamed[first - 1][1][0] > 5.0  # it was moving at over 5 m/s
    assert all(sp == (streamed[first - 1][0], (0.0,) * 3, (0.0,) * 3) for sp in held)
    assert core.sanity.setpoints_held == len(held)
    assert core.sanity.hold_episodes == 1
    assert "outside the plan's domain" in core.sanity.last_held
    # the map's own setpoint is still what the telemetry compares against (truthful error)
    state, sp, _ = core.decide(vm, 101.5)
    assert state == wire.STATE_FLYING and sp[0][0] > 2.0
    # held for the rest of this map version, even where the map would come back inside
    assert core.source(vm, 100.1)[0][0] == pytest.approx(max(xs))


def test_a_hold_in_place_before_engaging_is_not_refused_but_a_non_finite_one_is() -> None:
    core = BridgeCore(BridgeConfig("b0", (0.0, 0.0, ALT), domain=BOX))
    core.vehicle_position = (9.0, 0.0, 0.0)  # standing outside the domain, not engaged
    assert core.source(None, 1.0)[0] == (9.0, 0.0, 0.0)
    assert core.sanity.setpoints_held == 0
    core.vehicle_position = (math.nan, 0.0, 0.0)
    assert core.source(None, 1.1)[0] == (0.0, 0.0, ALT)  # the reference, never NaN
    assert core.sanity.setpoints_held == 1


def test_telemetry_is_relayed_only_when_finite_inside_the_margin_and_of_plausible_thrust() -> None:
    cfg = BridgeConfig(
        "b0",
        (0.0, 0.0, ALT),
        domain=BOX,
        telemetry_margin_m=50.0,
        thrust_limit_N=15.0,
        offboard=OffboardConfig(max_thrust_N=29.4),
    )
    core = BridgeCore(cfg)
    thrust = (0.0, 0.0, 9.8)
    assert core.telemetry(vt((0.0, 0.0, ALT)), 1.0, thrust, None) is not None
    assert core.telemetry(vt((40.0, 0.0, ALT)), 1.0, thrust, None) is not None  # 38 m out
    # the issue's: 1e9 m and 2.9e10 N (ATTITUDE_TARGET.thrust 1e9 of 29.4 N)
    assert core.telemetry(vt((1e9, -1e9, 1e9)), 1.0, thrust, None) is None
    assert core.telemetry(vt((0.0, 0.0, ALT)), 1.0, (0.0, 0.0, 2.94e10), None) is None
    assert core.telemetry(vt((0.0, 0.0, ALT)), 1.0, (0.0, 0.0, 30.1), None) is None  # > 2 x 15
    assert core.telemetry(vt((0.0, 0.0, ALT)), 1.0, (0.0, 0.0, 29.9), None) is not None
    assert core.telemetry(vt((math.nan, 0.0, ALT)), 1.0, thrust, None) is None
    assert core.telemetry(vt((0.0, 0.0, ALT), velocity=(math.inf, 0, 0)), 1.0, thrust, None) is None
    s = core.sanity
    assert (s.samples_outside, s.samples_thrust, s.samples_nonfinite) == (1, 2, 2)
    assert s.samples_dropped == 5
    # a dropped sample does not move the vehicle's position the bridge holds and plans from
    assert core.vehicle_position == (0.0, 0.0, ALT)
    # without a plan limit, twice the airframe's maximum
    core2 = BridgeCore(BridgeConfig("b0", (0, 0, 1), offboard=OffboardConfig(max_thrust_N=20.0)))
    assert core2.telemetry(vt((0.0, 0.0, 1.0)), 1.0, (0.0, 0.0, 41.0), None) is None
    assert core2.telemetry(vt((1e6, 0.0, 1.0)), 1.0, (0.0, 0.0, 9.8), None) is not None  # no domain


# -- the pinned link, in process -----------------------------------------------------------------


def _heartbeat(system: int, signing: sg.LinkSigning | None = None, seq: int = 0) -> bytes:
    frame = pk.encode(
        pk.build_heartbeat_px4(armed=False, mode=pk.HOLD, system_status=mav.MAV_STATE_STANDBY),
        pk.LinkHeader(system, 1, seq),
    )
    return frame if signing is None else signing.sign(frame)


def _drain(link: PinnedUdpLink, timeout_s: float = 0.3) -> list[pk.Message]:
    out = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = link.recv_msg()
        if m is None:
            time.sleep(0.01)
            continue
        out.append(m)
    return out


def test_the_link_pins_the_first_authenticated_vehicle_and_never_an_impostor() -> None:
    port = free_port(socket.SOCK_DGRAM)
    link = PinnedUdpLink("127.0.0.1", port, 1, signing=sg.LinkSigning(SIGNING_KEY))
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    impostor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    impostor.bind(("127.0.0.1", 0))
    try:
        # the impostor comes first: junk, an unsigned and a wrongly signed HEARTBEAT of system 1
        impostor.sendto(b"\x00junk\xfd\x01", ("127.0.0.1", port))
        impostor.sendto(_heartbeat(1), ("127.0.0.1", port))
        impostor.sendto(_heartbeat(1, sg.LinkSigning(bytes(32))), ("127.0.0.1", port))
        assert _drain(link) == [] and link.peer is None
        link.write(b"setpoint")  # nobody to send to
        assert link.security.unsent_before_pin == 1
        assert (link.security.unsigned, link.security.bad_signature) == (1, 1)
        own = sg.LinkSigning(SIGNING_KEY, link_id=0)
        vehicle.sendto(_heartbeat(1, own), ("127.0.0.1", port))
        got = _drain(link)
        assert [m.get_type() for m in got] == ["HEARTBEAT"]
        assert link.peer == vehicle.getsockname()
        # from then on the impostor's datagrams are dropped unread, whatever they carry
        impostor.sendto(_heartbeat(1, own, seq=1), ("127.0.0.1", port))  # even a copy of a good one
        vehicle.sendto(_heartbeat(1, own, seq=2), ("127.0.0.1", port))
        got = _drain(link)
        assert [m.get_seq() for m in got] == [2]
        assert link.security.foreign_datagrams == 1
        link.write(b"to the vehicle only")
        vehicle.settimeout(1.0)
        assert vehicle.recvfrom(100)[0] == b"to the vehicle only"
        r, _, _ = select.select([impostor], [], [], 0.2)
        assert r == []
    finally:
        link.close()
        vehicle.close()
        impostor.close()


# -- against real processes -----------------------------------------------------------------------


class Counter:
    """UDP between vehicle and bridge that counts the bridge's packets to the vehicle per
    second (and forwards both ways); ``vehicle_port`` is where the vehicle sends."""

    def __init__(self, bridge_port: int) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.vehicle_port = self.front.getsockname()[1]
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.bridge = ("127.0.0.1", bridge_port)
        self.vehicle_addr = None
        self.to_vehicle: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in ready:
                data, addr = s.recvfrom(65536)
                if s is self.front:
                    self.vehicle_addr = addr
                    self.back.sendto(data, self.bridge)
                elif self.vehicle_addr is not None:
                    self.to_vehicle.append((time.time(), _msg_id(data)))
                    self.front.sendto(data, self.vehicle_addr)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.front.close()
        self.back.close()


def _msg_id(data: bytes) -> int:
    return int.from_bytes(data[7:10], "little") if data[:1] == b"\xfd" and len(data) >= 10 else -1


def _rate(times: list[float], t0: float, t1: float) -> float:
    return sum(1 for t in times if t0 <= t < t1) / (t1 - t0)


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_a_stray_datagram_does_not_redirect_the_bridge_s_stream(router, key_file) -> None:
    port = free_port(socket.SOCK_DGRAM)
    counter = Counter(port)
    bridge = start_bridge(port, router, key_file)
    vehicle = start_vehicle(counter.vehicle_port)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    at_attacker: list[float] = []
    try:
        assert wait_for(lambda: settled_at_reference(router), 25.0), "took off to the reference"
        attacker.sendto(b"\xfe\x00junk", ("127.0.0.1", port))  # one junk datagram
        t0 = time.time()
        while time.time() < t0 + 3.0:
            r, _, _ = select.select([attacker], [], [], 0.05)
            if r:
                attacker.recvfrom(65536)
                at_attacker.append(time.time())
        t1 = time.time()
    finally:
        errs = stop(bridge, vehicle)
        counter.close()
        attacker.close()
    sp = [t for t, m in counter.to_vehicle if m == SET_POSITION_TARGET_LOCAL_NED]
    to_vehicle = _rate(sp, t0, t1)
    to_attacker = len(at_attacker) / (t1 - t0)
    print(f"after one stray datagram: {to_vehicle:.1f} setpoints/s to the vehicle, "
          f"{to_attacker:.1f} packets/s to the attacker")  # fmt: skip
    assert to_attacker == 0.0
    assert to_vehicle >= 18.0  # the 20 Hz stream, unchanged
    assert bridge.returncode == 0, errs[0][-2000:]
    last = errs[0].strip().splitlines()[-1]
    assert re.search(r"link: pinned to 127\.0\.0\.1:\d+, 1 datagram\(s\) from other peers", last)


class FakeVehicle:
    """A MAVLink peer that poses as system 1's autopilot and sends what the test gives it."""

    def __init__(self, bridge_port: int, system: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.dest = ("127.0.0.1", bridge_port)
        self.system = system
        self.seq = 0

    def send(self, msg: pk.Message) -> None:
        self.sock.sendto(pk.encode(msg, pk.LinkHeader(self.system, 1, self.seq)), self.dest)
        self.seq = (self.seq + 1) & 0xFF

    def telemetry(self, position_ned, thrust: float, t_ms: int, armed: bool = True) -> None:
        mode = pk.OFFBOARD if armed else pk.HOLD
        self.send(pk.build_heartbeat_px4(armed=armed, mode=mode, system_status=4))
        self.send(pk.build_attitude_target(t_ms, (1.0, 0.0, 0.0, 0.0), thrust))
        self.send(pk.build_local_position_ned(t_ms, position_ned, (0.0, 0.0, 0.0)))

    def close(self) -> None:
        self.sock.close()


@pytest.mark.slow  # starts a fleet bridge process
def test_absurd_telemetry_and_an_impostor_s_are_never_relayed(router, key_file) -> None:
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file, "--domain=-2,2,-2,2,0,3")
    own = FakeVehicle(port)
    impostor = FakeVehicle(port)
    try:
        assert wait_for(lambda: router.alive.get("b00"), 15.0), "bridge token"
        # the vehicle: first a sane sample, then the absurd ones; the impostor, later,
        # claims system 1 with a sane-looking position 1 m away
        for k in range(60):
            t_ms = 1000 + 50 * k
            if k < 20:
                own.telemetry((0.0, 0.0, -ALT), 0.6, t_ms)  # 0.6 x 15 N = 9 N
            elif k < 40:
                own.telemetry((1e9, -1e9, -1e9), 0.6, t_ms)  # 1e9 m
            else:
                own.telemetry((0.0, 0.0, -ALT), 1e9, t_ms)  # 1.5e10 N
                impostor.telemetry((1.0, 1.0, -ALT), 0.6, t_ms)
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        errs = stop(bridge)
        own.close()
        impostor.close()
    samples = router.telemetry()
    assert samples, errs[0][-2000:]
    for s in samples:
        assert s.position == pytest.approx((0.0, 0.0, ALT), abs=1e-6)
        assert s.command_N <= 30.0
    last = errs[0].strip().splitlines()[-1]
    print(last)
    m = re.search(r"(\d+) sample\(s\) dropped \((\d+) non-finite, (\d+) outside the domain, "
                  r"(\d+) thrust\)", last)  # fmt: skip
    assert m, last
    assert int(m.group(3)) >= 15 and int(m.group(4)) >= 15
    assert re.search(r"(\d+) datagram\(s\) from other peers dropped", last)
    foreign = int(re.search(r"(\d+) datagram\(s\) from other peers", last).group(1))
    assert foreign == 20 * 3  # every one of the impostor's datagrams


@pytest.mark.slow  # starts fleet bridge and fleet vehicle processes
def test_a_signed_bridge_and_vehicle_fly_and_an_unsigned_impostor_is_never_pinned(
    router, key_file, tmp_path
) -> None:
    key = tmp_path / "uav1.key"
    sg.write_signing_key(key, SIGNING_KEY)
    port = free_port(socket.SOCK_DGRAM)
    bridge = start_bridge(port, router, key_file, "--signing-key", str(key))
    impostor = FakeVehicle(port)
    vehicle = None
    try:
        assert wait_for(lambda: router.alive.get("b00"), 15.0), "bridge token"
        impostor.telemetry((5.0, 5.0, -ALT), 0.6, 100, armed=False)  # first, unsigned
        time.sleep(0.3)
        vehicle = start_vehicle(port, "0,0,0", "--signing-key", str(key))
        assert wait_for(lambda: settled_at_reference(router), 25.0), "took off to the reference"
        for k in range(10):
            impostor.telemetry((5.0, 5.0, -ALT), 0.6, 200 + 50 * k)
            time.sleep(0.05)
        start = time.time() + 1.0
        router.publish(envelope(start))
        assert wait_for(lambda: time.time() > start + 2.5, 10.0)
    finally:
        errs = stop(bridge, *([vehicle] if vehicle is not None else []))
        impostor.close()
    assert bridge.returncode == 0, errs[0][-2000:]
    s = [x for x in router.telemetry() if x.mission_id == "m1"]
    assert s and s[-1].state == wire.STATE_AT_GOAL
    assert s[-1].position == pytest.approx((1.5, 0.0, ALT), abs=0.03)
    assert all(math.dist(x.position, (5.0, 5.0, ALT)) > 1.0 for x in router.telemetry())
    last = errs[0].strip().splitlines()[-1]
    assert "link: pinned to 127.0.0.1:" in last
    m = re.search(r"signed; refused (\d+) unsigned, (\d+) badly signed", last)
    assert m and int(m.group(1)) == 3, last  # the impostor's first datagram, before the pin
    assert "MAVLink 2 signing on (key " in errs[0] and SIGNING_KEY.hex() not in errs[0]
    assert "WARNING: no --signing-key" not in errs[1]  # the vehicle was keyed (run with -q)


def test_the_bridge_command_refuses_a_key_others_can_read(tmp_path, key_file) -> None:
    import subprocess
    import sys

    key = tmp_path / "open.key"
    key.write_text(SIGNING_KEY.hex())
    key.chmod(0o644)
    out = subprocess.run(
        [sys.executable, "-m", "service.cli", "bridge", "--mavlink", "udpin:127.0.0.1:9",
         "--agent-id", "b00", "--reference", "0,0,1", "--public-key", str(key_file),
         "--insecure-zenoh", "--signing-key", str(key)],
        cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "--signing-key" in out.stderr and "chmod 600" in out.stderr
    assert SIGNING_KEY.hex() not in out.stderr
