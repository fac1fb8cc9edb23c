"""A MAVSDK-Python 4.x client run as a subprocess by test_mavlink_mavsdk_land.py.

    python mavsdk_takeoff_land_client.py PORT

Connects to a vehicle sending to udpin://127.0.0.1:PORT, arms (retrying while the vehicle
answers "temporarily rejected", as PX4 does until its health checks settle), takes off with
``action.takeoff()``, waits in the air, lands with ``action.land()`` and waits for the landed
state ON_GROUND and the auto-disarm.  Prints one JSON object per step on stdout; every wait is
bounded.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.telemetry import LandedState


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


def landed_name(value: object) -> str:
    """MAVSDK 4.x returns the landed state as a plain int; name it with its enum."""
    try:
        return LandedState(int(value)).name  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return str(value)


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
        answers: list[str] = []
        t0 = time.monotonic()
        for _ in range(60):
            try:
                await action.arm()
                answers.append("ok")
                break
            except Exception as exc:  # MAVSDK raises ActionError with the result's name
                answers.append(repr(exc))
                await asyncio.sleep(0.5)
        report("arm", answers=answers, after_s=time.monotonic() - t0)
        try:
            await action.takeoff()
            report("takeoff", ok=True)
        except Exception as exc:
            report("takeoff", ok=False, error=repr(exc))

        async def high():
            p = await tel.position()
            return p.relative_altitude_m if p.relative_altitude_m > 2.0 else None

        climbed = await until(high, 20.0)
        await asyncio.sleep(4.0)
        report(
            "in_air",
            climbed=climbed is not None,
            rel_alt=(await tel.position()).relative_altitude_m,
            in_air=await tel.in_air(),
            landed_state=landed_name(await tel.landed_state()),
        )
        try:
            await action.land()
            report("land", ok=True)
        except Exception as exc:
            report("land", ok=False, error=repr(exc))
            return 0
        t_land = time.monotonic()
        await asyncio.sleep(1.0)
        report("landing", landed_state=landed_name(await tel.landed_state()))

        async def on_ground_disarmed():
            ground = landed_name(await tel.landed_state()) == "ON_GROUND"
            return ground and not await tel.armed()

        done = await until(on_ground_disarmed, 30.0)
        p = await tel.position()
        report(
            "landed",
            ok=done is not None,
            after_s=time.monotonic() - t_land,
            rel_alt=p.relative_altitude_m,
            armed=await tel.armed(),
        )
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main(int(sys.argv[1]))))
