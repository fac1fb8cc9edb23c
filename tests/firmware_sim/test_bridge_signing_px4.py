"""``fleet bridge --signing-key`` against the real PX4 SITL (issue 15, item 4).

The PX4 build here (``main`` of 2026-03-02, docs/mavlink.md "Signing") has no message signing:
no ``MAV_SIGN_CFG``, and a SETUP_SIGNING is ignored (it goes on sending unsigned frames and
taking unsigned commands; measured in the first test).  So the bridge with a key must never fly
it: it never pins the unsigned autopilot, sends it nothing, gives up within its bounds (exit 4)
and says that the autopilot does not sign with its key.  (Without a key the bridge pins PX4
and flies it: tests/e2e/test_px4_sitl.py.)  Skipped without the PX4 binary (failed under
``FLEET_REQUIRE_PX4=1``).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim import wire
from firmware_sim.mavlink import packets as pk
from firmware_sim.mavlink import signing as sg
from firmware_sim.mavlink.link import Outbox, open_link
from tests.firmware_sim.test_bridge import KEY, Router
from tests.px4 import start_px4

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SIGNING_KEY = bytes(range(100, 132))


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


def test_this_px4_ignores_setup_signing_and_a_signed_bridge_never_flies_it(tmp_path) -> None:
    key = tmp_path / "px4.key"
    sg.write_signing_key(key, SIGNING_KEY)
    pub = tmp_path / "fleet_ed25519.pub"
    pub.write_text(wire.encode_public_key(KEY) + "\n")
    router = Router()
    try:
        with start_px4(1, tmp_path / "px4") as (px4,):
            assert px4.param("MAV_SIGN_CFG") is None  # no such parameter in this build
            # 1. SETUP_SIGNING is ignored: PX4 goes on unsigned and takes unsigned commands
            conn = open_link(px4.url, 245, 191)
            out = Outbox(245, 191, conn.write)
            try:
                out.send([pk.build_heartbeat_companion()])
                _drain(conn, 1.0)
                stamp = sg.signing_timestamp(time.time())
                out.send([pk.build_setup_signing(px4.system_id, 1, SIGNING_KEY, stamp)])
                after = _drain(conn, 1.5)
                out.send([pk.build_request_message(px4.system_id, 1, 148)])
                acks = [
                    pk.parse_command_ack(m)
                    for m in _drain(conn, 1.0)
                    if m.get_type() == "COMMAND_ACK"
                ]
            finally:
                conn.close()
            signed = [m for m in after if m.get_header().incompat_flags & sg.IFLAG_SIGNED]
            print(f"PX4 after SETUP_SIGNING: {len(after)} frames in 1.5 s, {len(signed)} signed")
            assert after and not signed
            assert any(a.command == 512 and a.accepted for a in acks)
            # 2. the bridge with a key never pins it, sends nothing, gives up and says why
            bridge = subprocess.run(
                [sys.executable, "-m", "service.cli", "bridge", "--mavlink", px4.url,
                 "--agent-id", "p00", "--reference", "0,0,2", "--sysid", str(px4.system_id),
                 "--router", router.endpoint, "--insecure-zenoh", "--public-key", str(pub),
                 "--fleet", "bt", "--max-thrust-N", "20", "--signing-key", str(key),
                 "--vehicle-timeout-s", "3", "--max-restarts", "1", "--duration-s", "40"],
                cwd=ROOT, capture_output=True, text=True, timeout=120,
            )  # fmt: skip
    finally:
        router.close()
    err = bridge.stderr
    assert bridge.returncode == 4, err[-3000:]
    assert "the autopilot does not sign with this --signing-key" in err
    last = err.strip().splitlines()[-1]
    assert "0 setpoints sent" in last and "0 samples relayed" in last
    assert "signed; refused " in last and "link: pinned" not in last
    assert SIGNING_KEY.hex() not in err
