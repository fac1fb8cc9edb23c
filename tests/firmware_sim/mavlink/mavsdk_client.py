"""A MAVSDK-Python 4.x client run as a subprocess by test_mavlink_mavsdk.py.

    python mavsdk_client.py PORT

Connects to a vehicle sending to udpin://127.0.0.1:PORT, reads telemetry, arms, starts offboard
with a position setpoint, waits to get there, then stops the setpoints (destroys the offboard
plugin, which stops MAVSDK's 20 Hz resend) and watches the flight mode.  Prints one JSON object
per step on stdout; every wait is bounded.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.telemetry import FlightMode

TARGET_NED = (2.0, 1.0, -3.0)  # m: 2 north, 1 east, 3 up


def mode_name(value: object) -> str:
    """MAVSDK 4.x returns the flight mode as a plain int; name it with its enum."""
    try:
        return FlightMode(int(value)).name  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return str(value)


def report(step: str, **data: object) -> None:
    print(json.dumps({"step": step, "t": time.monotonic(), **data}, default=str), flush=True)


async def until(predicate, timeout_s: float, period_s: float = 0.1):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = await predicate()
        if value:
            return value
        await asyncio.sleep(period_s)
    return None


async def main(port: int) -> int:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10)
        report("connected", ok=system is not None)
        if system is None:
            return 1
        tel = TelemetryAsync(system)
        action = ActionAsync(system)
        offboard = OffboardAsync(system)

        async def healthy():
            h = await tel.health()
            return h if h.is_armable and h.is_home_position_ok and h.is_global_position_ok else None

        h = await until(healthy, 10.0)
        report("health", ok=h is not None, health=str(h))
        pos = await tel.position()
        report(
            "position", lat=pos.latitude_deg, lon=pos.longitude_deg, rel_alt=pos.relative_altitude_m
        )
        report("flight_mode", mode=mode_name(await tel.flight_mode()), armed=await tel.armed())
        try:
            version = await InfoAsync(system).get_version()
            report("version", major=version.flight_sw_major, minor=version.flight_sw_minor)
        except Exception as exc:
            report("version", error=repr(exc))
        try:
            loss = await ParamAsync(system).get_param_float("COM_OF_LOSS_T")
            report("param", COM_OF_LOSS_T=loss)
        except Exception as exc:
            report("param", error=repr(exc))

        await action.arm()
        report("armed", armed=await until(tel.armed, 5.0))
        await offboard.set_position_ned(PositionNedYaw(*TARGET_NED, 0.0))
        await asyncio.sleep(1.0)  # MAVSDK streams the setpoint at 20 Hz meanwhile
        await offboard.start()
        report("offboard_started", mode=mode_name(await tel.flight_mode()))

        async def there():
            pv = await tel.position_velocity_ned()
            p = pv.position
            v = pv.velocity
            d = math.dist((p.north_m, p.east_m, p.down_m), TARGET_NED)
            speed = math.hypot(v.north_m_s, v.east_m_s, v.down_m_s)
            ok = d < 0.05 and speed < 0.05
            return {"distance_m": d, "speed_mps": speed} if ok else None

        got = await until(there, 15.0)
        report("reached", ok=got is not None, detail=got, mode=mode_name(await tel.flight_mode()))

        offboard.destroy()  # stops the 20 Hz resend, leaves the mode alone
        t_stop = time.monotonic()

        async def left_offboard():
            mode = mode_name(await tel.flight_mode())
            return mode if mode != "OFFBOARD" else None

        mode = await until(left_offboard, 5.0, period_s=0.05)
        report("failsafe", mode=mode, after_s=time.monotonic() - t_stop, armed=await tel.armed())
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main(int(sys.argv[1]))))
