"""A real client nobody here wrote: MAVSDK-Python 4.x flies a `fleet vehicle` subprocess.

Both run as subprocesses (the vehicle through the real ``fleet`` command line, MAVSDK through
``mavsdk_client.py``) on 127.0.0.1, bounded by timeouts and killed in ``finally``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import free_udp_port

pytest.importorskip("mavsdk")

HERE = Path(__file__).resolve().parent


def _stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


@pytest.mark.slow
def test_mavsdk_arms_flies_offboard_and_failsafe_holds() -> None:
    port = free_udp_port()
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "vehicle", "--mavlink",
         f"udpout:127.0.0.1:{port}", "--sysid", "1", "--duration-s", "40"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    client = None
    try:
        client = subprocess.run(
            [sys.executable, str(HERE / "mavsdk_client.py"), str(port)],
            capture_output=True, text=True, timeout=45,
        )  # fmt: skip
    finally:
        _stop(vehicle)
        _, v_err = vehicle.communicate(timeout=5)
    assert client is not None and client.returncode == 0, client.stdout + client.stderr[-2000:]
    steps = {}
    for line in client.stdout.splitlines():
        if line.startswith("{"):
            d = json.loads(line)
            steps[d["step"]] = d
    assert steps["connected"]["ok"]
    assert steps["health"]["ok"], steps["health"]  # armable, GPS, home: all from our telemetry
    assert steps["position"]["lat"] == pytest.approx(47.397742, abs=1e-6)
    assert steps["position"]["rel_alt"] == pytest.approx(0.0, abs=0.01)
    assert steps["flight_mode"]["mode"] == "HOLD" and steps["flight_mode"]["armed"] is False
    assert (steps["version"]["major"], steps["version"]["minor"]) == (1, 15)
    assert steps["param"]["COM_OF_LOSS_T"] == pytest.approx(1.0)
    assert steps["armed"]["armed"] is True
    assert steps["reached"]["ok"], steps["reached"]
    assert steps["reached"]["mode"] == "OFFBOARD"
    # setpoints stopped: the vehicle left OFFBOARD for HOLD after COM_OF_LOSS_T (1 s), seen
    # through a 1 Hz heartbeat, and stayed armed
    fs = steps["failsafe"]
    assert fs["mode"] == "HOLD" and fs["armed"] is True
    # never before the timeout; how soon after it is a matter of load (the exact timing is
    # tested on a simulated clock in test_mavlink_vehicle.py)
    assert fs["after_s"] >= 0.9
    # the vehicle's own account: it dropped nothing MAVSDK sent, and lost offboard once
    assert vehicle.returncode == 0, v_err
    assert "0 dropped" in v_err and "offboard losses 1" in v_err, v_err
