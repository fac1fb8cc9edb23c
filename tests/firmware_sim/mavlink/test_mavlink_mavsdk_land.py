"""A real client nobody here wrote takes off and lands `fleet vehicle`: MAVSDK-Python 4.x's
``action.arm()`` (refused while health settles), ``action.takeoff()`` and ``action.land()``,
then the landed state and the auto-disarm, as against PX4 (docs/mavlink.md, "fleet vehicle
against PX4").

Both run as subprocesses (the vehicle through the real ``fleet`` command line, MAVSDK through
``mavsdk_takeoff_land_client.py``) on 127.0.0.1, bounded by timeouts and stopped in ``finally``.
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
def test_mavsdk_takes_off_and_lands_and_the_vehicle_disarms() -> None:
    port = free_udp_port()
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "vehicle", "--mavlink",
         f"udpout:127.0.0.1:{port}", "--sysid", "1", "--duration-s", "60",
         "--health-settle-s", "3", "--disarm-land-s", "2", "--ground-z-m", "0.3"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    client = None
    try:
        client = subprocess.run(
            [sys.executable, str(HERE / "mavsdk_takeoff_land_client.py"), str(port)],
            capture_output=True, text=True, timeout=65,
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
    arm = steps["arm"]
    assert arm["answers"][-1] == "ok", arm
    # refused while the health checks settle (3 s): MAVSDK 4.x reports the vehicle's
    # TEMPORARILY_REJECTED as COMMAND_DENIED
    assert len(arm["answers"]) > 1 and "COMMAND_DENIED" in arm["answers"][0], arm
    assert arm["after_s"] > 1.0
    assert steps["takeoff"]["ok"], steps["takeoff"]
    air = steps["in_air"]
    assert air["climbed"] and air["in_air"] is True and air["landed_state"] == "IN_AIR", air
    assert air["rel_alt"] == pytest.approx(2.5, abs=0.2)  # MIS_TAKEOFF_ALT above the ground
    assert steps["land"]["ok"], steps["land"]  # was COMMAND_UNSUPPORTED before issue 14
    assert steps["landing"]["landed_state"] == "LANDING", steps["landing"]
    landed = steps["landed"]
    assert landed["ok"] and landed["armed"] is False, landed
    assert landed["rel_alt"] == pytest.approx(0.0, abs=0.1)
    assert vehicle.returncode == 0, v_err
