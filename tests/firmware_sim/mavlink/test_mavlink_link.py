"""The link plumbing (firmware_sim.mavlink.link): sequence numbers, draining, and who imports it."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink.link import LinkStats, Outbox, open_link, receive_all, wait_readable
from tests.helpers import free_udp_port


def _heartbeat() -> pk.Message:
    return pk.build_heartbeat_px4(armed=False, mode=pk.HOLD, system_status=3)


def test_outbox_numbers_packets_under_its_header_and_wraps_the_sequence() -> None:
    written: list[bytes] = []
    out = Outbox(7, 1, written.append)
    out.seq = 254
    out.send([_heartbeat(), _heartbeat(), _heartbeat()])
    # MAVLink 2: magic, payload length, incompat, compat, seq, sysid, compid
    assert [(b[0], b[4], b[5], b[6]) for b in written] == [
        (0xFD, 254, 7, 1),
        (0xFD, 255, 7, 1),
        (0xFD, 0, 7, 1),
    ]
    assert out.sent == 3 and out.seq == 1


def test_receive_all_drains_what_arrived_and_counts_garbage_apart() -> None:
    port = free_udp_port()
    conn = open_link(f"udpin:127.0.0.1:{port}", 255, 190)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            frame = pk.encode(_heartbeat(), pk.LinkHeader(1, 1, 0))
            bad = bytearray(frame)
            bad[-1] ^= 0xFF  # a broken CRC
            for data in (frame, bytes(bad), frame):
                tx.sendto(data, ("127.0.0.1", port))
        stats = LinkStats()
        got: list[pk.Message] = []
        deadline = time.monotonic() + 5.0
        while len(got) < 2 and time.monotonic() < deadline:
            wait_readable(conn, 0.1)
            got.extend(receive_all(conn, stats))
        assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"]
        assert stats.packets_received == 2 and stats.bad_packets >= 1
    finally:
        conn.close()


def test_the_offboard_client_and_the_bridge_do_not_load_the_simulated_autopilot() -> None:
    code = (
        "import sys\n"
        "import firmware_sim.bridge, firmware_sim.mavlink.offboard\n"
        "print('SIM' if 'firmware_sim.mavlink.vehicle' in sys.modules else 'NO SIM')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "NO SIM"
