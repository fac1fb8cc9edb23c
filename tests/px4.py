"""PX4 SITL for the tests: the shared helper :mod:`service.px4_sitl` (find the real PX4 flight
stack, start N instances, stop them by process id) plus the tests' rule for a machine without
it: :func:`require_px4` skips the test and says why, unless ``FLEET_REQUIRE_PX4=1``, when it
fails with the same reason (a machine that must fly it sets it: there a skip would hide a lost
autopilot).  ``fleet demo --px4`` uses the same module.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.px4_sitl import (
    API_PORT_BASE,
    DEFAULT_BINARY,
    ENV_BINARY,
    ENV_REQUIRE,
    ENVIRONMENT,
    MAX_INSTANCES,
    PX4_PORT_BASES,
    READY_MARK,
    READY_TIMEOUT_S,
    ROOT,
    STOP_TIMEOUT_S,
    Px4Build,
    Px4Instance,
    find_px4,
    instance_ports,
    stop_instance,
)
from service.px4_sitl import start_px4 as _start_px4

__all__ = [
    "API_PORT_BASE",
    "DEFAULT_BINARY",
    "ENVIRONMENT",
    "ENV_BINARY",
    "ENV_REQUIRE",
    "MAX_INSTANCES",
    "PX4_PORT_BASES",
    "READY_MARK",
    "READY_TIMEOUT_S",
    "ROOT",
    "STOP_TIMEOUT_S",
    "Px4Build",
    "Px4Instance",
    "find_px4",
    "instance_ports",
    "px4_required",
    "require_px4",
    "start_px4",
    "stop_instance",
]


def px4_required() -> bool:
    """Whether a missing PX4 must fail the test (``FLEET_REQUIRE_PX4=1``)."""
    return os.environ.get(ENV_REQUIRE, "").strip() == "1"


def require_px4() -> Px4Build:
    """The build; skips the calling test (fails it under ``FLEET_REQUIRE_PX4=1``) without."""
    build, why = find_px4()
    if build is None:
        if px4_required():
            pytest.fail(f"{ENV_REQUIRE}=1 and {why}", pytrace=False)
        pytest.skip(why)
    return build


@contextlib.contextmanager
def start_px4(
    count: int,
    base_dir: Path,
    *,
    build: Px4Build | None = None,
    ready_timeout_s: float = READY_TIMEOUT_S,
) -> Iterator[list[Px4Instance]]:
    """:func:`service.px4_sitl.start_px4` with the build from :func:`require_px4` by default
    (skipped, or failed under ``FLEET_REQUIRE_PX4=1``, without one)."""
    with _start_px4(
        count, base_dir, build=build or require_px4(), ready_timeout_s=ready_timeout_s
    ) as instances:
        yield instances
