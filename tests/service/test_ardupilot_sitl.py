"""``service.ardupilot_sitl`` and ``fleet demo --ardupilot`` where ArduCopter SITL is not
installed, and the launcher's checks of its arguments: it says why, exits 2 and starts nothing
(the flights are tests/e2e/test_ardupilot_sitl.py and test_ardupilot_fleet.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.ardupilot_sitl import (
    ENV_BINARY,
    ArduPilotUnavailableError,
    find_ardupilot,
    instance_ports,
    need_ardupilot,
    start_ardupilot,
)
from service.commands.demo_px4 import DEFAULT_SCENARIO_ARDUPILOT, DEFAULT_SCENARIO_MIXED

ROOT = Path(__file__).resolve().parents[2]


def test_without_ardupilot_the_demo_names_the_setting_and_exits_2(tmp_path) -> None:
    missing = tmp_path / "nowhere" / "arducopter"
    env = {**os.environ, ENV_BINARY: str(missing)}
    done = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--ardupilot", "-q"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "fleet demo --ardupilot" in done.stderr
    assert f"{ENV_BINARY}={missing}" in done.stderr and "README.md" in done.stderr


def test_need_ardupilot_raises_with_the_reason(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv(ENV_BINARY, str(tmp_path / "arducopter"))
    assert find_ardupilot()[0] is None
    with pytest.raises(ArduPilotUnavailableError, match="no ArduCopter SITL") as exc:
        need_ardupilot()
    assert exc.value.reasons[0].field == ENV_BINARY
    # the demos' default scenarios are committed
    assert (ROOT / DEFAULT_SCENARIO_ARDUPILOT).is_file() and (
        ROOT / DEFAULT_SCENARIO_MIXED
    ).is_file()


def test_the_launcher_checks_its_arguments_before_starting_anything(tmp_path) -> None:
    with pytest.raises(ValueError, match="count"), start_ardupilot(0, tmp_path):
        pass
    build = find_ardupilot()[0]
    if build is None:
        pytest.skip("the signing-key check is reached with a build only")
    keys = [bytes(32)]
    with (
        pytest.raises(ValueError, match="signing_keys"),
        start_ardupilot(2, tmp_path, build=build, signing_keys=keys),
    ):
        pass
    assert not list(tmp_path.iterdir())  # nothing was started


def test_instance_ports_do_not_overlap_between_instances() -> None:
    seen: set[tuple[str, int]] = set()
    for i in range(20):
        udp, tcp = instance_ports(i)
        ports = {("udp", p) for p in udp} | {("tcp", p) for p in tcp}
        assert not ports & seen, i
        seen |= ports
