"""``fleet bridge --plan``: what the bridge takes from the plan document."""

import json
from pathlib import Path

import pytest

from service.commands.bridge import controller_needs
from service.pipeline import safe_plan_document

ROOT = Path(__file__).resolve().parents[3]


def test_the_controller_must_allow_the_plan_s_proven_tilt_and_speeds() -> None:
    raw = json.loads((ROOT / "examples" / "paper_case_study_3d_px4.json").read_text())
    doc = safe_plan_document(raw)
    needs = dict(controller_needs(doc))
    cert = doc.certificate
    assert needs == {
        "MPC_TILTMAX_AIR": pytest.approx(cert.max_tilt_deg),
        "MPC_XY_VEL_MAX": pytest.approx(cert.max_speed_xy_mps),
        "MPC_Z_VEL_MAX_UP": pytest.approx(cert.max_speed_up_mps),
        "MPC_Z_VEL_MAX_DN": pytest.approx(cert.max_speed_down_mps),
    }
    # within the scenario's limits (4 m/s, 1.5 up, 1.0 down, 30 deg), and far inside PX4's
    assert needs["MPC_XY_VEL_MAX"] <= raw["limits"]["max_speed_xy_mps"]
    assert needs["MPC_TILTMAX_AIR"] <= raw["limits"]["max_tilt_deg"]


def test_a_plan_without_speed_limits_needs_only_its_tilt() -> None:
    raw = json.loads((ROOT / "examples" / "paper_case_study_3d.json").read_text())
    names = [name for name, _ in controller_needs(safe_plan_document(raw))]
    assert names == ["MPC_TILTMAX_AIR"]
