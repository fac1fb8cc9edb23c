"""``fleet demo --px4`` where PX4 SITL is not installed: it says why and exits 2, starting
nothing (the flight itself is tests/e2e/test_px4_fleet.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.commands.demo_px4 import DEFAULT_SCENARIO_PX4
from service.px4_sitl import ENV_BINARY, Px4UnavailableError, need_px4

ROOT = Path(__file__).resolve().parents[2]


def test_without_px4_the_demo_names_the_setting_and_exits_2(tmp_path) -> None:
    missing = tmp_path / "nowhere" / "px4"
    env = {**os.environ, ENV_BINARY: str(missing)}
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--px4", "-q"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert f"{ENV_BINARY}={missing}" in done.stderr and "README.md" in done.stderr


def test_need_px4_raises_with_the_reason(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(ENV_BINARY, str(tmp_path / "px4"))
    with pytest.raises(Px4UnavailableError, match="no PX4 SITL binary") as exc:
        need_px4()
    assert exc.value.reasons[0].field == ENV_BINARY
    assert (ROOT / DEFAULT_SCENARIO_PX4).is_file()  # the demo's default scenario is committed
