"""The offboard client against the real ArduCopter SITL (issue 20): the ArduPilot dialect picked
from the HEARTBEAT, GUIDED, arm, its own NAV_TAKEOFF, the hand-over to the setpoints, the
setpoint-loss timeout GUID_TIMEOUT set and confirmed, LAND and the disarm.

Slow (about 70 s: the SITL's EKF needs about 40 s before it can arm); skipped without the
binary (``FLEET_ARDUPILOT_SITL``), failed then under ``FLEET_REQUIRE_ARDUPILOT=1`` (CI).
"""

from __future__ import annotations

import time

import pytest

from firmware_sim.mavlink.offboard import (
    ClientState,
    OffboardClient,
    OffboardConfig,
    run_offboard,
)
from firmware_sim.vehicle_profile import load_profile
from tests.ardupilot import start_ardupilot

pytestmark = pytest.mark.slow

CLIMB_MPS = 1.0
TOP_M = 4.0


def test_client_flies_arducopter_from_the_ground_to_landing(tmp_path) -> None:
    with start_ardupilot(1, tmp_path) as (inst,):
        t0: list[float] = []

        def source(t: float):
            if not t0:
                t0.append(t)
            s = t - t0[0]
            climb = TOP_M / CLIMB_MPS
            if s < climb:
                return (0.0, 0.0, CLIMB_MPS * s), (0.0, 0.0, CLIMB_MPS), (0.0, 0.0, 0.0)
            if s < climb + 4.0:
                return (0.0, 0.0, TOP_M), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
            return None

        profile = load_profile(inst.profile)
        config = OffboardConfig(
            limit_params=tuple(profile.params),  # read back: the profile's figures are its
            target_system=inst.system_id,
            rate_hz=20.0,
            connect_timeout_s=10.0,
            land_timeout_s=30.0,
        )
        heights: list[float] = []
        thrusts: list[float] = []

        def telemetry(vt) -> None:
            heights.append(vt.position[2])
            if vt.thrust_normalized is not None and vt.position[2] > 3.0:
                thrusts.append(vt.thrust_normalized)

        client = OffboardClient(
            source,
            config,
            now_s=time.monotonic(),
            on_telemetry=telemetry,
            end_action=lambda: "land",
        )
        run_offboard(inst.url, client, duration_s=90.0, linger_s=2.0)
        states = [s.state for s in client.history]
        assert client.autopilot is not None and client.autopilot.name == "ardupilot"
        assert client.loss_timeout_confirmed == pytest.approx(1.0)  # GUID_TIMEOUT, read back
        assert ClientState.TAKEOFF in states and ClientState.ACTIVE in states, client.history
        assert states.index(ClientState.TAKEOFF) < states.index(ClientState.ACTIVE)
        assert client.stream.withheld > 0  # the autopilot's own take-off ran first
        assert max(heights) == pytest.approx(TOP_M, abs=0.6)
        # the frame hovers at half throttle (service.ardupilot_sitl.FRAME)
        assert 0.4 < sorted(thrusts)[len(thrusts) // 2] < 0.6
        assert ClientState.LANDING in states
        assert client.state == ClientState.DONE, client.status
        assert client.landed is not None and abs(heights[-1]) < 0.5
        assert client.status.vehicle_armed is False
        assert client.status.vehicle_mode == "LAND"
        # the profile's parameters are the running SITL's (MOT_THST_HOVER is learned in flight)
        got = client.vehicle.params
        assert set(profile.params) <= set(got), sorted(set(profile.params) - set(got))
        for name, value in profile.params.items():
            if name != "MOT_THST_HOVER":
                assert got[name] == pytest.approx(value, rel=1e-6), name
        assert 0.3 < got["MOT_THST_HOVER"] < 0.7
