"""``fleet vehicle --signing-key`` as a process: the issue's attack refused and counted, the
warning without a key, and ``--write-signing-key`` (issue 15, item 4).

The attack measured on main: any UDP peer (system 200) switched the vehicle to OFFBOARD, armed
it, flew it to 5 m and force-disarmed it in the air; every command was ACCEPTED.  Here the
vehicle listens (``udpin``) and the attacker plays the whole sequence at it.
"""

from __future__ import annotations

import re
import select
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink import signing as sg
from tests.helpers import free_port

ROOT = Path(__file__).resolve().parents[3]
mav = pk.mav


def fleet(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


def start_vehicle(port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        fleet("vehicle", "--mavlink", f"udpin:127.0.0.1:{port}", "--sysid", "1",
              "--duration-s", "30", *extra),
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def finish(p: subprocess.Popen) -> str:
    if p.poll() is None:
        p.terminate()
    try:
        _out, err = p.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        _out, err = p.communicate(timeout=5)
    return err or ""


def attack(port: int, signing: sg.LinkSigning | None = None) -> list[pk.Message]:
    """System 200's attack on a listening vehicle; returns what the vehicle sent back."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    got: list[pk.Message] = []
    seq = 0

    def send(msg: pk.Message) -> None:
        nonlocal seq
        frame = pk.encode(msg, pk.LinkHeader(200, 190, seq))
        seq = (seq + 1) & 0xFF
        s.sendto(frame if signing is None else signing.sign(frame), ("127.0.0.1", port))

    def pump(dt: float) -> None:
        end = time.monotonic() + dt
        while (left := end - time.monotonic()) > 0:
            r, _, _ = select.select([s], [], [], min(left, 0.02))
            if r:
                data, _ = s.recvfrom(65536)
                got.extend(mav.MAVLink(None).parse_buffer(bytearray(data)) or [])

    try:
        # the vehicle sends only after it heard someone: a heartbeat first, until it answers
        for _ in range(100):
            send(pk.build_heartbeat_companion())
            pump(0.1)
            if got:
                break
        for k in range(80):  # 4 s at 20 Hz
            send(pk.build_set_position_target_local_ned(k * 50, 1, 1, (0.0, 0.0, -5.0)))
            if k == 15:
                send(pk.build_set_mode(1, 1, pk.OFFBOARD))
            if k == 18:
                send(pk.build_arm(1, 1, True))
            pump(0.05)
        send(pk.build_arm(1, 1, False, force=True))
        pump(1.5)
    finally:
        s.close()
    return got


def _acks(got: list[pk.Message]) -> list[pk.CommandAck]:
    return [pk.parse_command_ack(m) for m in got if m.get_type() == "COMMAND_ACK"]


def _highest(got: list[pk.Message]) -> float:
    """The highest the vehicle reported itself, m above home."""
    return max(
        (-pk.parse_local_position_ned(m).position[2] for m in got
         if m.get_type() == "LOCAL_POSITION_NED"),
        default=0.0,
    )  # fmt: skip


@pytest.mark.slow  # a fleet vehicle process, about 7 s
def test_with_a_key_the_issue_s_attack_is_ignored_counted_and_reported(tmp_path) -> None:
    key = tmp_path / "uav1.key"
    sg.write_signing_key(key)
    port = free_port(socket.SOCK_DGRAM)
    vehicle = start_vehicle(port, "--signing-key", str(key))
    try:
        time.sleep(1.0)
        got = attack(port)
    finally:
        err = finish(vehicle)
    assert vehicle.returncode == 0, err
    # a udpin link sends its telemetry to whoever it hears (signed: the attacker can read it,
    # not forge it), but nothing the attacker sent was taken: no command acknowledged
    assert got and all(m.get_header().incompat_flags & sg.IFLAG_SIGNED for m in got)
    assert _acks(got) == []
    assert _highest(got) < 0.01
    texts = [pk.parse_statustext(m).text for m in got if m.get_type() == "STATUSTEXT"]
    assert any(t.startswith("Signing: ignored") and t.endswith("last sys 200") for t in texts)
    assert "WARNING: no --signing-key" not in err
    last = err.strip().splitlines()[-1]
    print(last, texts[-1])
    m = re.search(r"signing on: ignored (\d+) unsigned and 0 badly signed", last)
    assert m and int(m.group(1)) >= 83, last  # heartbeats, 80 setpoints, 3 commands
    assert "setpoints 0 flown" in last
    assert key.read_text().strip() not in err  # never the key


@pytest.mark.slow  # a fleet vehicle process, about 7 s
def test_without_a_key_the_vehicle_warns_and_obeys_the_attacker_as_before() -> None:
    port = free_port(socket.SOCK_DGRAM)
    vehicle = start_vehicle(port)
    try:
        time.sleep(1.0)
        got = attack(port)
    finally:
        err = finish(vehicle)
    assert "WARNING: no --signing-key: MAVLink is unsigned" in err
    acks = _acks(got)
    assert [a.result for a in acks] == [mav.MAV_RESULT_ACCEPTED] * 3  # OFFBOARD, arm, disarm
    assert _highest(got) > 1.0  # it climbed toward 5 m before the forced disarm
    assert "; unsigned; " in err.strip().splitlines()[-1]


def test_write_signing_key_makes_a_0600_key_and_never_overwrites(tmp_path) -> None:
    path = tmp_path / "k"
    out = subprocess.run(fleet("vehicle", "--write-signing-key", str(path)), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = sg.load_signing_key(path)
    assert key.hex() not in out.stderr and sg.key_fingerprint(key) in out.stderr
    again = subprocess.run(fleet("vehicle", "--write-signing-key", str(path)), cwd=ROOT,
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    assert again.returncode == 2 and "exists" in again.stderr
    assert sg.load_signing_key(path) == key
    path.chmod(0o640)
    bad = subprocess.run(
        fleet("vehicle", "--mavlink", "udpin:127.0.0.1:9", "--signing-key", str(path)),
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "chmod 600" in bad.stderr
    missing = subprocess.run(fleet("vehicle"), cwd=ROOT, capture_output=True, text=True,
                             timeout=60)  # fmt: skip
    assert missing.returncode == 2 and "--mavlink: required" in missing.stderr
