"""MAVLink 2 signing: keys, frames byte for byte, the replay rules, and the simulated vehicle
over real UDP on 127.0.0.1 refusing an attacker (issue 15, item 4).

The attack measured on main: any UDP peer (system 200) switched ``fleet vehicle`` to OFFBOARD,
armed it, flew it to 5 m and force-disarmed it in the air; every command was ACCEPTED.  Here the
same peer plays it against a vehicle with a key (unsigned, then signed with a wrong key, then
replaying the rightful peer's own frames): nothing is acknowledged, the vehicle stays on the
ground, disarmed, and says so in its counters and a STATUSTEXT; the rightful peer, signing with
the key, flies it.  Without a key the vehicle behaves as before (the attack works).
"""

from __future__ import annotations

import hashlib
import os
import select
import socket
import stat
import time
from pathlib import Path

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink import signing as sg
from firmware_sim.mavlink.link import LinkSecurity
from firmware_sim.mavlink.vehicle import VehicleConfig
from tests.firmware_sim.mavlink.golden_cases import CASES
from tests.firmware_sim.mavlink.helpers import VehicleThread
from tests.helpers import free_port

mav = pk.mav
KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
GOLDEN = Path(__file__).parent / "golden"
GOLDEN_SIGNED = Path(__file__).parent / "golden_signing"
T_2026 = 1_780_000_000.0  # a fixed wall time, s since the epoch


# -- keys ----------------------------------------------------------------------------------------


def test_a_key_is_64_hex_characters_or_32_bytes_and_anything_else_is_refused() -> None:
    assert sg.parse_signing_key(KEY.hex().encode() + b"\n") == KEY
    assert sg.parse_signing_key(KEY) == KEY
    assert sg.parse_signing_key(KEY.hex().upper().encode()) == KEY
    for bad in (b"", b"00" * 31, b"zz" * 32, KEY + b"\x00"):
        with pytest.raises(sg.SigningKeyError, match="--signing-key: a MAVLink signing key is 32"):
            sg.parse_signing_key(bad)


def test_a_key_file_is_written_0600_never_overwritten_and_refused_when_others_can_read_it(
    tmp_path,
) -> None:
    path = tmp_path / "uav1.key"
    key = sg.write_signing_key(path)
    assert len(key) == 32 and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text() == key.hex() + "\n"
    assert sg.load_signing_key(path) == key
    with pytest.raises(sg.SigningKeyError, match="exists"):
        sg.write_signing_key(path)
    assert sg.load_signing_key(path) == key  # unchanged
    os.chmod(path, 0o644)
    with pytest.raises(sg.SigningKeyError, match=r"readable by its group or others.*chmod 600"):
        sg.load_signing_key(path)
    with pytest.raises(sg.SigningKeyError, match="cannot read"):
        sg.load_signing_key(tmp_path / "missing.key")
    # the fingerprint names the key without giving it away
    fp = sg.key_fingerprint(key)
    assert len(fp) == 8 and fp not in key.hex()
    assert key.hex() not in repr(sg.LinkSigning(key))


# -- frames --------------------------------------------------------------------------------------


def test_the_timestamp_counts_10_us_since_2015() -> None:
    assert sg.signing_timestamp(1_420_070_400.0) == 0
    assert sg.signing_timestamp(1_420_070_401.5) == 150_000
    assert sg.signing_timestamp(0.0) == 0


def _crc(buf: bytes) -> int:
    """CRC-16/MCRF4XX written out here, not pymavlink's."""
    crc = 0xFFFF
    for b in buf:
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return crc & 0xFFFF


def test_a_signed_heartbeat_is_byte_for_byte_the_golden_one_and_the_spec_s_layout() -> None:
    frame = pk.encode(pk.build_heartbeat_companion(), pk.LinkHeader(245, 191, 3))
    signed = sg.sign_frame(frame, KEY, 1, 0x0000_1234_5678)
    assert signed.hex() == (GOLDEN_SIGNED / "heartbeat_signed.hex").read_text().strip()
    n = signed[1]
    assert signed[2] == 0x01 and len(signed) == 10 + n + 2 + 13  # flag, header, CRC, block
    assert signed[3:][:7] == frame[3:10]  # compat, seq, system, component, message id
    crc_extra = mav.MAVLink_heartbeat_message.crc_extra
    assert int.from_bytes(signed[10 + n : 12 + n], "little") == _crc(
        signed[1 : 10 + n] + bytes([crc_extra])
    )
    block = signed[12 + n :]
    assert block[0] == 1 and int.from_bytes(block[1:7], "little") == 0x1234_5678
    assert block[7:] == hashlib.sha256(KEY + signed[:-6]).digest()[:6]
    # pymavlink, given the key, accepts it
    parser = mav.MAVLink(None)
    parser.signing.secret_key = KEY
    (m,) = parser.parse_buffer(bytearray(signed))
    assert m.get_type() == "HEARTBEAT" and m.get_signed() and m.get_link_id() == 1


def test_setup_signing_is_byte_for_byte_the_golden_one_and_reads_back() -> None:
    header, build = CASES["setup_signing"]
    frame = pk.encode(build(), header)
    assert frame.hex() == (GOLDEN / "setup_signing.hex").read_text().strip()
    payload = frame[10 : 10 + frame[1]]
    # the wire order is by size: initial_timestamp (uint64), then the two uint8, then the key
    assert payload == (0x0A0B0C0D).to_bytes(8, "little") + bytes([1, 1]) + KEY
    got = pk.parse_setup_signing(pk.decode(frame)[0])
    assert got == pk.SetupSigning(1, 1, KEY, 0x0A0B0C0D)
    with pytest.raises(pk.PacketError, match="secret_key: must be 32 bytes"):
        pk.build_setup_signing(1, 1, KEY[:16], 0)
    with pytest.raises(pk.PacketError, match="initial_timestamp"):
        pk.build_setup_signing(1, 1, KEY, -1)


def test_check_refuses_unsigned_wrongly_signed_altered_replayed_and_stale_frames() -> None:
    now = [T_2026]
    sender = sg.LinkSigning(KEY, clock=lambda: now[0])
    receiver = sg.LinkSigning(KEY, clock=lambda: now[0])
    frame = pk.encode(pk.build_arm(1, 1, True), pk.LinkHeader(200, 1, 0))
    good = sender.sign(frame)
    assert receiver.check(frame, 200, 1) == sg.UNSIGNED
    assert receiver.check(sg.sign_frame(frame, WRONG_KEY, 1, sender.next_timestamp()), 200, 1) == (
        sg.BAD_SIGNATURE
    )
    altered = bytearray(good)
    altered[12] ^= 0x01  # a payload byte
    assert receiver.check(bytes(altered), 200, 1) == sg.BAD_SIGNATURE
    assert receiver.check(good, 200, 1) is None
    assert receiver.check(good, 200, 1) == sg.STALE  # the same frame again: a replay
    assert receiver.check(sender.sign(frame), 200, 1) is None  # the next one is fine
    # a new stream more than a minute behind the receiver's clock is refused, within it taken
    old = sg.sign_frame(frame, KEY, 7, sg.signing_timestamp(now[0] - 61.0))
    assert receiver.check(old, 200, 1) == sg.STALE
    recent = sg.sign_frame(frame, KEY, 8, sg.signing_timestamp(now[0] - 59.0))
    assert receiver.check(recent, 200, 1) is None
    # a forged frame with a far-future timestamp does not lock the real stream out
    forged = sg.sign_frame(frame, WRONG_KEY, 1, sg.signing_timestamp(now[0] + 1e6))
    assert receiver.check(forged, 200, 1) == sg.BAD_SIGNATURE
    assert receiver.check(sender.sign(frame), 200, 1) is None
    # the sender's timestamps never go back, even when its clock does
    t1 = sender.next_timestamp()
    now[0] -= 10.0
    assert sender.next_timestamp() == t1 + 1


# -- the vehicle over UDP ------------------------------------------------------------------------


class Peer:
    """A MAVLink peer on UDP (a ground station or an attacker): the vehicle sends to its port."""

    def __init__(self, port: int, system_id: int, signing: sg.LinkSigning | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.system_id = system_id
        self.signing = signing
        self.seq = 0
        self.vehicle: tuple[str, int] | None = None
        self.received: list[pk.Message] = []
        self.sent: list[bytes] = []

    def pump(self, duration_s: float = 0.0) -> None:
        end = time.monotonic() + duration_s
        while True:
            r, _, _ = select.select(
                [self.sock], [], [], max(0.0, min(0.02, end - time.monotonic()))
            )
            if r:
                data, addr = self.sock.recvfrom(65536)
                self.vehicle = addr
                parser = mav.MAVLink(None)
                self.received.extend(parser.parse_buffer(bytearray(data)) or [])
            elif time.monotonic() >= end:
                return

    def send(self, msg: pk.Message, frame: bytes | None = None) -> bytes:
        assert self.vehicle is not None, "the vehicle has not sent anything yet"
        if frame is None:
            frame = pk.encode(msg, pk.LinkHeader(self.system_id, 190, self.seq))
            self.seq = (self.seq + 1) & 0xFF
            if self.signing is not None:
                frame = self.signing.sign(frame)
        self.sock.sendto(frame, self.vehicle)
        self.sent.append(frame)
        return frame

    def acks(self) -> list[pk.CommandAck]:
        return [pk.parse_command_ack(m) for m in self.received if m.get_type() == "COMMAND_ACK"]

    def texts(self) -> list[str]:
        return [pk.parse_statustext(m).text for m in self.received if m.get_type() == "STATUSTEXT"]

    def close(self) -> None:
        self.sock.close()


def attack(peer: Peer) -> None:
    """The issue's attack: a setpoint stream to 5 m, OFFBOARD, arm, then a forced disarm."""
    up = (0.0, 0.0, -5.0)  # NED: 5 m up
    for k in range(60):  # 3 s at 20 Hz
        peer.send(pk.build_set_position_target_local_ned(k * 50, 1, 1, up))
        if k == 15:
            peer.send(pk.build_set_mode(1, 1, pk.OFFBOARD))
        if k == 18:
            peer.send(pk.build_arm(1, 1, True))
        peer.pump(0.05)
    peer.send(pk.build_arm(1, 1, False, force=True))
    peer.pump(0.3)


@pytest.mark.parametrize("how", ["unsigned", "wrong key"])
def test_a_vehicle_with_a_key_ignores_an_attacker_and_says_so(how) -> None:
    port = free_port(socket.SOCK_DGRAM)
    peer = Peer(port, 200, None if how == "unsigned" else sg.LinkSigning(WRONG_KEY, link_id=0))
    security = LinkSecurity()
    try:
        with VehicleThread(port, VehicleConfig(), max_s=20.0, signing=sg.LinkSigning(KEY),
                           security=security) as v:  # fmt: skip
            peer.pump(0.5)
            attack(peer)
            peer.pump(1.2)
            px4 = v.px4
            assert px4 is not None
            assert not px4.armed and px4.mode == pk.HOLD and not px4.in_air
            assert px4.state.position[2] == pytest.approx(0.0, abs=1e-9)
            assert px4.counters.commands == 0 and px4.counters.setpoints_received == 0
            refused = len(peer.sent)
            if how == "unsigned":
                assert px4.counters.unsigned_refused == refused == security.unsigned
                assert px4.param("SIM_SIGN_UNSIG") == refused
            else:
                assert px4.counters.bad_signature_refused == refused == security.bad_signature
                assert px4.param("SIM_SIGN_BAD") == refused
            assert security.by_type["COMMAND_LONG"] == 3  # OFFBOARD, arm, forced disarm
            assert v.received == []  # nothing reached the state machine
    finally:
        peer.close()
    assert peer.acks() == []  # not one command acknowledged
    notices = [t for t in peer.texts() if t.startswith("Signing: ignored")]
    # rate-limited: at most one a second over the ~5 s of the attack
    assert 2 <= len(notices) <= 6
    assert notices[-1].endswith("; last sys 200")
    # everything the keyed vehicle sent is signed with its key
    assert peer.received
    assert all(sg.signature_matches(bytes(m.get_msgbuf()), KEY) for m in peer.received)


def test_a_vehicle_with_a_key_flies_for_the_rightful_peer_and_refuses_its_frames_replayed() -> None:
    port = free_port(socket.SOCK_DGRAM)
    peer = Peer(port, 245, sg.LinkSigning(KEY, link_id=1))
    security = LinkSecurity()
    try:
        with VehicleThread(port, VehicleConfig(), max_s=20.0, signing=sg.LinkSigning(KEY),
                           security=security) as v:  # fmt: skip
            peer.pump(0.5)
            up = (0.0, 0.0, -2.0)
            offboard = b""
            for k in range(40):
                peer.send(pk.build_set_position_target_local_ned(k * 50, 1, 1, up))
                if k == 15:
                    offboard = peer.send(pk.build_set_mode(1, 1, pk.OFFBOARD))
                if k == 18:
                    peer.send(pk.build_arm(1, 1, True))
                peer.pump(0.05)
            px4 = v.px4
            assert px4 is not None
            assert px4.armed and px4.mode == pk.OFFBOARD and px4.state.position[2] > 0.3
            assert {a.command for a in peer.acks() if a.accepted} == {
                mav.MAV_CMD_DO_SET_MODE,
                mav.MAV_CMD_COMPONENT_ARM_DISARM,
            }
            peer.send(pk.build_set_mode(1, 1, pk.HOLD))
            peer.pump(0.2)
            assert px4.mode == pk.HOLD
            # an eavesdropper replays the rightful peer's OFFBOARD frame, byte for byte
            peer.send(pk.build_heartbeat_companion(), frame=offboard)
            peer.pump(0.3)
            assert security.stale == 1 and px4.mode == pk.HOLD
            assert security.unsigned == security.bad_signature == 0
    finally:
        peer.close()


def test_without_a_key_the_vehicle_obeys_any_peer_as_before() -> None:
    port = free_port(socket.SOCK_DGRAM)
    peer = Peer(port, 200)
    try:
        with VehicleThread(port, VehicleConfig(), max_s=20.0) as v:
            peer.pump(0.5)
            attack(peer)
            px4 = v.px4
            assert px4 is not None and px4.counters.commands == 3
            assert not px4.armed and px4.in_air  # forced disarm in the air: it falls
    finally:
        peer.close()
    acks = peer.acks()
    assert [a.result for a in acks] == [mav.MAV_RESULT_ACCEPTED] * 3
