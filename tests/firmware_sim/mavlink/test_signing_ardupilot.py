"""Our MAVLink 2 signing against a real autopilot's: ArduCopter SITL (issue 15, item 4).

The key goes in as docs/mavlink.md ("Loading the key into a real autopilot") says: one
SETUP_SIGNING (built by :func:`firmware_sim.mavlink.packets.build_setup_signing`) on SERIAL0,
the link ArduPilot trusts (USB on a board; TCP 5760 + 10 i in SITL).  Then, on its other links:
every frame it sends is signed and passes :class:`firmware_sim.mavlink.signing.LinkSigning`'s
check with our key; a command we sign is ACCEPTED; the same command unsigned, or signed with
another key, is ignored.  The binary is ``FLEET_ARDUPILOT_SITL`` (default
``../shared/ardupilot-sitl/bin/arducopter`` from the repository); skipped without it.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink import signing as sg
from firmware_sim.mavlink.link import LinkSecurity, Outbox, open_link

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[3]
BINARY = Path(
    os.environ.get("FLEET_ARDUPILOT_SITL", ROOT.parent / "shared/ardupilot-sitl/bin/arducopter")
)
KEY = bytes(range(100, 132))


def _free_instance() -> int:
    """An ArduPilot SITL instance number whose ports (TCP 5760/5762/5763 + 10 i, UDP 5501 +
    10 i) are free now."""
    for i in range(23, 60):
        ports = (5760 + 10 * i, 5762 + 10 * i, 5763 + 10 * i, 5501 + 10 * i)
        try:
            for port in ports:
                for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
                    with socket.socket(socket.AF_INET, kind) as s:
                        s.bind(("127.0.0.1", port))
        except OSError:
            continue
        return i
    pytest.skip("no free ArduPilot SITL instance ports")


def _drain(conn, seconds: float) -> list[pk.Message]:
    got = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_msg()
        if m is None:
            time.sleep(0.005)
        elif m.get_type() != "BAD_DATA":
            got.append(m)
    return got


def _acked(msgs: list[pk.Message], command: int) -> bool:
    return any(
        m.get_type() == "COMMAND_ACK"
        and pk.parse_command_ack(m).command == command
        and pk.parse_command_ack(m).accepted
        for m in msgs
    )


def _signed(m: pk.Message) -> bool:
    return bool(m.get_header().incompat_flags & sg.IFLAG_SIGNED)


def test_ardupilot_takes_our_key_signs_with_it_and_obeys_only_frames_we_sign(tmp_path) -> None:
    if not BINARY.is_file():
        pytest.skip(f"no ArduPilot SITL at {BINARY} (set FLEET_ARDUPILOT_SITL)")
    i = _free_instance()
    proc = subprocess.Popen(
        [str(BINARY), "--model", "+", "--speedup", "1", "--defaults",
         str(BINARY.parent.parent / "copter.parm"), f"-I{i}", "--sysid", "1", "-w"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    links = []
    try:
        time.sleep(1.0)
        serial0 = open_link(f"tcp:127.0.0.1:{5760 + 10 * i}", 245, 190)
        links.append(serial0)
        Outbox(245, 190, serial0.write).send([pk.build_heartbeat_companion()])
        before = _drain(serial0, 4.0)
        assert before and not any(_signed(m) for m in before)  # no key yet
        stamp = sg.signing_timestamp(time.time())
        Outbox(245, 190, serial0.write).send([pk.build_setup_signing(1, 0, KEY, stamp)])
        assert all(_signed(m) for m in _drain(serial0, 1.5))
        # SERIAL1: our signed link (a bridge's); SERIAL2: an attacker's
        security = LinkSecurity()
        ours = open_link(f"tcp:127.0.0.1:{5762 + 10 * i}", 245, 191,
                         signing=sg.LinkSigning(KEY), security=security)  # fmt: skip
        theirs = open_link(f"tcp:127.0.0.1:{5763 + 10 * i}", 200, 190)
        links += [ours, theirs]
        out = Outbox(245, 191, ours.write, sg.LinkSigning(KEY, link_id=2))
        attacker = Outbox(200, 190, theirs.write)
        forger = Outbox(200, 190, theirs.write, sg.LinkSigning(bytes(31) + b"\x01", link_id=3))
        out.send([pk.build_heartbeat_companion()])
        attacker.send([pk.build_heartbeat_companion()])
        heard = _drain(ours, 3.0)
        assert heard and security.refused == 0  # every frame ArduPilot sent checks with our key
        attacker.send([pk.build_request_message(1, 1, 148)])
        to_attacker = _drain(theirs, 2.0)
        assert to_attacker and all(_signed(m) for m in to_attacker)
        assert not _acked(to_attacker, 512)  # unsigned: ignored
        forger.send([pk.build_request_message(1, 1, 148)])
        assert not _acked(_drain(theirs, 2.0), 512)  # another key: ignored
        out.send([pk.build_request_message(1, 1, 148)])
        answered = _drain(ours, 2.0)
        assert _acked(answered, 512)  # ours: ACCEPTED
        assert any(m.get_type() == "AUTOPILOT_VERSION" for m in answered)
        assert security.refused == 0
    finally:
        for link in links:
            link.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
