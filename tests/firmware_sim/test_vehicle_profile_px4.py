"""The px4_sih_quadx profile's parameters are the running PX4 SITL's (slow: starts one instance).

Skips where PX4 SITL is absent (tests/px4.py says why; ``FLEET_REQUIRE_PX4=1`` fails instead).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from firmware_sim.vehicle_profile import load_profile
from tests.px4 import start_px4

pytestmark = pytest.mark.slow

_VALUE = re.compile(r"^\s*[x ]?\s*[*+ ]?\s*(?P<name>[A-Z0-9_]+)\s+\[[^\]]*\]\s*:\s*(?P<value>\S+)")


def read_param(px4_param: Path, instance: int, name: str) -> float:
    """One parameter of a running instance, through PX4's own ``px4-param show NAME``."""
    out = subprocess.run(
        [str(px4_param), "--instance", str(instance), "show", name],
        capture_output=True,
        text=True,
        timeout=20,
        check=True,
    ).stdout
    for line in out.splitlines():
        m = _VALUE.match(line)
        if m and m.group("name") == name:
            return float(m.group("value"))
    raise AssertionError(f"px4-param show {name} printed no value:\n{out}")


def test_the_profile_s_parameters_are_the_running_sitl_s(tmp_path: Path) -> None:
    profile = load_profile("px4_sih_quadx")
    with start_px4(1, tmp_path) as (inst,):
        px4_param = tmp_path / "bin" / "px4-param"
        got = {name: read_param(px4_param, inst.index, name) for name in profile.params}
    assert got == pytest.approx(profile.params, rel=1e-6)
    # and the figures follow from them
    p = profile.params
    assert profile.mass_kg == pytest.approx(p["SIH_MASS"])
    assert profile.max_thrust_N == pytest.approx(4 * p["SIH_T_MAX"])
    assert profile.min_thrust_N == pytest.approx(p["MPC_THR_MIN"] * profile.max_thrust_N)
    assert profile.max_tilt_deg == pytest.approx(p["MPC_TILTMAX_AIR"])
    # the speeds it follows (fleet calibrate), within PX4's own caps: horizontally below
    # MPC_XY_VEL_MAX, and climbing at PX4's take-off speed, below MPC_Z_VEL_MAX_UP
    assert profile.max_speed_xy_mps <= p["MPC_XY_VEL_MAX"]
    assert profile.max_speed_up_mps == pytest.approx(p["MPC_TKO_SPEED"])
    assert profile.max_speed_up_mps <= p["MPC_Z_VEL_MAX_UP"]
    assert profile.max_speed_down_mps == pytest.approx(p["MPC_Z_VEL_MAX_DN"])
    assert profile.max_acc_xy_mps2 == pytest.approx(p["MPC_ACC_HOR"])
