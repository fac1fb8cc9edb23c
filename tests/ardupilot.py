"""ArduCopter SITL for the tests: :mod:`service.ardupilot_sitl` (find the real ArduPilot copter,
start N instances, stop them by process id) plus the tests' rule for a machine without it, as
``tests/px4.py`` for PX4: :func:`require_ardupilot` skips the test and says why, unless
``FLEET_REQUIRE_ARDUPILOT=1``, when it fails with the same reason.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.ardupilot_sitl import (
    ENV_REQUIRE,
    READY_TIMEOUT_S,
    ArduPilotBuild,
    ArduPilotInstance,
    find_ardupilot,
)
from service.ardupilot_sitl import start_ardupilot as _start_ardupilot

__all__ = ["ArduPilotInstance", "ardupilot_required", "require_ardupilot", "start_ardupilot"]


def ardupilot_required() -> bool:
    """Whether a missing ArduPilot must fail the test (``FLEET_REQUIRE_ARDUPILOT=1``)."""
    return os.environ.get(ENV_REQUIRE, "").strip() == "1"


def require_ardupilot() -> ArduPilotBuild:
    """The build; skips the calling test (fails it under ``FLEET_REQUIRE_ARDUPILOT=1``)."""
    build, why = find_ardupilot()
    if build is None:
        if ardupilot_required():
            pytest.fail(f"{ENV_REQUIRE}=1 and {why}", pytrace=False)
        pytest.skip(why)
    return build


@contextlib.contextmanager
def start_ardupilot(
    count: int, base_dir: Path, *, ready_timeout_s: float = READY_TIMEOUT_S
) -> Iterator[list[ArduPilotInstance]]:
    """:func:`service.ardupilot_sitl.start_ardupilot` with the build of
    :func:`require_ardupilot`."""
    with _start_ardupilot(
        count, base_dir, build=require_ardupilot(), ready_timeout_s=ready_timeout_s
    ) as instances:
        yield instances
