"""Fixtures of the end-to-end tests: the real PX4 autopilot (``tests/px4.py``)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.px4 import Px4Instance, start_px4


@pytest.fixture()
def px4_sitl(tmp_path: Path) -> Iterator[Callable[[int], list[Px4Instance]]]:
    """A function that starts N PX4 SITL instances (each in its own directory under tmp_path)
    and returns them once ready.  The test skips when PX4 SITL is not installed (fails under
    ``FLEET_REQUIRE_PX4=1``); every instance is stopped by its process id when the test ends."""
    with contextlib.ExitStack() as stack:
        runs = 0

        def start(count: int = 1) -> list[Px4Instance]:
            nonlocal runs
            runs += 1
            base = tmp_path / f"px4_run{runs}"
            base.mkdir()
            return stack.enter_context(start_px4(count, base))

        yield start
