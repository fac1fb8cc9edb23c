"""A scenario's ``vehicle``: limits from its profile, refused beyond it; speed and acceleration
limits in the minimum-time timing and in the certificate."""

import copy
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.evaluator import affine_state
from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS, load_profile
from service.certificate import certify
from service.errors import ScenarioError
from service.planner import plan
from service.route_timing import build_map, route_poses
from service.scenario import load_scenario

PX4 = load_profile("px4_sih_quadx")


def scenario(**limits: Any) -> dict[str, Any]:
    """Four PX4 quadcopters 10 m apart at 10 m (wider than 0.5 m + twice the profile's budgets
    of metres), flown 40 m east (minimum time)."""
    return {
        "name": "vehicle",
        "dim": 3,
        "vehicle": "px4_sih_quadx",
        "agents": {
            "positions": [[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [-5.0, 5.0, 10.0], [5.0, 5.0, 10]],
            "radius_m": 0.25,
        },
        "limits": {"min_separation_m": 0.5, **limits},
        "start": {"center": [0.0, 0.0, 10.0], "size": [11.0, 11.0, 0.5]},
        "goal": {"center": [40.0, 0.0, 10.0]},
        "domain": {"polygon": [[-40, -40], [100, -40], [100, 40], [-40, 40]], "z_range": [0, 50]},
        "route": [{"name": "east", "move_to": [40.0, 0.0, 10.0]}],
    }


def test_the_profile_fills_the_limits_and_the_mass_and_the_document_keeps_them() -> None:
    sc = load_scenario(scenario())
    lim = sc.limits
    assert sc.vehicle == PX4 and sc.mass_kg == PX4.mass_kg
    assert (lim.max_thrust_N, lim.min_thrust_N) == (PX4.max_thrust_N, PX4.min_thrust_N)
    assert lim.max_tilt_rad == pytest.approx(math.radians(PX4.max_tilt_deg))
    assert lim.max_speed_xy_mps == PX4.max_speed_xy_mps
    assert (lim.max_speed_up_mps, lim.max_speed_down_mps) == (
        PX4.max_speed_up_mps,
        PX4.max_speed_down_mps,
    )
    assert lim.max_acc_xy_mps2 == PX4.max_acc_xy_mps2
    assert lim.tracking_error_m == PX4.tracking_error_m
    doc = sc.document
    assert doc["agents"]["mass_kg"] == PX4.mass_kg
    assert doc["limits"]["max_speed_xy_mps"] == PX4.max_speed_xy_mps
    again = load_scenario(doc)  # a stored plan's scenario reads back to the same limits
    assert again.limits == lim and again.document == doc


CAPS = [
    ("max_thrust_N", PX4.max_thrust_N * 1.01, PX4.max_thrust_N * 0.9, "at most"),
    ("min_thrust_N", PX4.min_thrust_N * 0.5, PX4.min_thrust_N * 1.5, "at least"),
    ("max_tilt_deg", PX4.max_tilt_deg + 1.0, PX4.max_tilt_deg - 10.0, "at most"),
    ("max_speed_xy_mps", PX4.max_speed_xy_mps + 0.5, 2.0, "at most"),
    ("max_speed_up_mps", PX4.max_speed_up_mps + 0.5, 1.0, "at most"),
    ("max_speed_down_mps", PX4.max_speed_down_mps + 0.5, 0.5, "at most"),
    ("max_acc_xy_mps2", PX4.max_acc_xy_mps2 + 0.5, 1.0, "at most"),
    ("tracking_error_m", PX4.tracking_error_m / 2, PX4.tracking_error_m * 1.2, "at least"),
]


@pytest.mark.parametrize(("key", "beyond", "within", "fix"), CAPS, ids=[c[0] for c in CAPS])
def test_a_limit_beyond_the_profile_is_refused_naming_the_field_and_its_value(
    key: str, beyond: float, within: float, fix: str
) -> None:
    with pytest.raises(ScenarioError) as e:
        load_scenario(scenario(**{key: beyond}))
    (r,) = [r for r in e.value.reasons if r.field == f"limits.{key}"]
    mine = getattr(PX4, key)
    assert f"{mine:g}" in r.message and "px4_sih_quadx" in r.message
    assert r.fix == f"give {fix} {mine:g}"
    tighter = load_scenario(scenario(**{key: within}))  # tighter than the profile: accepted
    got = getattr(tighter.limits, key if key != "max_tilt_deg" else "max_tilt_rad")
    assert got == pytest.approx(within if key != "max_tilt_deg" else math.radians(within))


def test_a_mass_other_than_the_profile_s_is_refused() -> None:
    raw = scenario()
    raw["agents"]["mass_kg"] = PX4.mass_kg * 1.5
    with pytest.raises(ScenarioError) as e:
        load_scenario(raw)
    assert [r.field for r in e.value.reasons] == ["agents.mass_kg"]
    raw["agents"]["mass_kg"] = PX4.mass_kg
    assert load_scenario(raw).mass_kg == PX4.mass_kg


def test_an_unknown_vehicle_and_a_2d_vehicle_are_refused() -> None:
    raw = scenario()
    raw["vehicle"] = "no_such_vehicle"
    with pytest.raises(ScenarioError) as e:
        load_scenario(raw)
    assert "vehicle" in [r.field for r in e.value.reasons]
    assert any("px4_sih_quadx" in r.message for r in e.value.reasons)
    flat = {
        "name": "flat",
        "dim": 2,
        "vehicle": "px4_sih_quadx",
        "agents": {"positions": [[0, 0]], "radius_m": 0.1},
        "limits": {"max_force_N": 2.0},
        "start": {"center": [0, 0], "size": [1, 1]},
        "goal": {"center": [5, 0]},
        "route": [{"move_to": [5, 0]}],
    }
    with pytest.raises(ScenarioError) as e:
        load_scenario(flat)
    assert "vehicle" in [r.field for r in e.value.reasons]


def test_without_a_vehicle_the_mass_is_required() -> None:
    raw = scenario()
    del raw["vehicle"]
    raw["limits"].update(min_thrust_N=2.0, max_thrust_N=20.0)
    with pytest.raises(ScenarioError) as e:
        load_scenario(raw)
    assert [r.field for r in e.value.reasons] == ["agents.mass_kg"]


def test_vertical_speed_limits_are_3d_only() -> None:
    flat = {
        "name": "flat",
        "dim": 2,
        "agents": {"positions": [[0, 0]], "radius_m": 0.1, "mass_kg": 0.2},
        "limits": {"max_force_N": 2.0, "max_speed_up_mps": 1.0, "max_speed_xy_mps": 1.0},
        "start": {"center": [0, 0], "size": [1, 1]},
        "goal": {"center": [5, 0]},
        "route": [{"move_to": [5, 0]}],
    }
    with pytest.raises(ScenarioError) as e:
        load_scenario(flat)
    assert [r.field for r in e.value.reasons] == ["limits.max_speed_up_mps"]


def _peaks(p) -> dict[str, float]:
    """The flown peaks of a plan on a fine grid: horizontal speed, climb, descent, acc_xy."""
    m = p.motion_map
    t = np.linspace(0.0, m.duration_s, 20001)
    _, v, a = affine_state(m, t).apply(p.scenario.positions)
    vxy = np.linalg.norm(v[..., :2], axis=-1)
    return {
        "speed_xy": float(vxy.max()),
        "speed_up": float(v[..., 2].max()),
        "speed_down": float((-v[..., 2]).max()),
        "acc_xy": float(np.linalg.norm(a[..., :2], axis=-1).max()),
    }


def test_a_cycloid_translation_at_minimum_time_meets_the_speed_limit_exactly() -> None:
    # a cycloid's s' peaks at 2: T* = 2 l / v (speed binds: its T* exceeds the thrust's and
    # the acceleration's, 2 pi l / T^2 <= a_max)
    p = plan(load_scenario(scenario(max_speed_xy_mps=4.0)))
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    (ph,) = p.phases
    assert ph.timing == "minimum"
    assert ph.min_duration_s == pytest.approx(2 * 40.0 / 4.0, rel=1e-6)
    peaks = _peaks(p)
    assert peaks["speed_xy"] <= 4.0
    assert peaks["speed_xy"] == pytest.approx(4.0, rel=1e-3)
    c = p.certificate
    assert peaks["speed_xy"] <= c.max_speed_xy_mps <= 4.0
    assert peaks["acc_xy"] <= c.max_acc_xy_mps2 <= PX4.max_acc_xy_mps2
    assert c.to_dict()["max_speed_xy_mps"] == c.max_speed_xy_mps


def test_the_acceleration_limit_binds_a_short_hop() -> None:
    # a 2 m hop: T* = sqrt(2 pi l / a) = 2.05 s for a = 3, longer than speed's 2 l / 12
    raw = scenario(max_acc_xy_mps2=3.0)
    raw["route"] = [{"move_to": [2.0, 0.0, 10.0]}]
    raw["goal"] = {"center": [2.0, 0.0, 10.0]}
    p = plan(load_scenario(raw))
    assert p.certificate.ok
    assert p.phases[0].min_duration_s == pytest.approx(math.sqrt(2 * math.pi * 2.0 / 3.0), rel=1e-4)
    assert _peaks(p)["acc_xy"] <= 3.0


@pytest.mark.parametrize(
    ("limit", "value", "route", "constraint"),
    [
        ("max_speed_xy_mps", 4.0, {"move_to": [40.0, 0.0, 10.0], "duration_s": 10.0}, "speed_xy"),
        ("max_acc_xy_mps2", 3.0, {"move_to": [40.0, 0.0, 10.0], "duration_s": 7.0}, "acc_xy"),
        ("max_speed_up_mps", 1.0, {"move_to": [0.0, 0.0, 30.0], "duration_s": 20.0}, "speed_up"),
        (
            "max_speed_down_mps",
            0.5,
            {"move_to": [0.0, 0.0, 5.0], "duration_s": 10.0},
            "speed_down",
        ),
    ],
)
def test_a_hand_made_duration_too_short_is_a_violation_naming_the_limit(
    limit: str, value: float, route: dict, constraint: str
) -> None:
    raw = scenario(**{limit: value})
    raw["route"] = [route]
    raw["goal"] = {"center": route["move_to"]}
    p = plan(load_scenario(raw))
    assert not p.certificate.ok
    found = [v for v in p.certificate.violations if v.constraint == constraint]
    assert found and found[0].status == "violated"
    assert found[0].limit == value and found[0].value > value
    assert f"limits.{limit}" in found[0].fix
    # at the planner's minimum time the same route is safe
    del raw["route"][0]["duration_s"]
    assert plan(load_scenario(raw)).certificate.ok


@settings(max_examples=15, deadline=None)
@given(
    dx=st.floats(-30.0, 30.0),
    dy=st.floats(-10.0, 10.0),
    dz=st.floats(-4.0, 20.0),
    yaw=st.floats(-90.0, 90.0),
    vxy=st.floats(0.5, PX4.max_speed_xy_mps),
    vup=st.floats(0.3, PX4.max_speed_up_mps),
    vdn=st.floats(0.3, PX4.max_speed_down_mps),
    acc=st.floats(0.3, PX4.max_acc_xy_mps2),
)
def test_minimum_time_meets_every_kinematic_limit_and_a_tenth_less_breaks_one(
    dx, dy, dz, yaw, vxy, vup, vdn, acc
) -> None:
    if math.hypot(dx, dy) + abs(dz) + abs(yaw) < 1.0:
        return
    target = [dx + 20.0, dy, 10.0 + dz]
    raw = scenario(
        max_speed_xy_mps=vxy, max_speed_up_mps=vup, max_speed_down_mps=vdn, max_acc_xy_mps2=acc
    )
    raw["route"] = [{"move_to": target, "yaw_deg": yaw}]
    raw["goal"] = {"center": target}
    sc = load_scenario(raw)
    p = plan(sc)
    assert p.certificate.ok, [v.message() for v in p.certificate.violations]
    peaks = _peaks(p)
    limits = {"speed_xy": vxy, "speed_up": vup, "speed_down": vdn, "acc_xy": acc}
    for name, lim in limits.items():
        assert peaks[name] <= lim * (1 + 1e-9), name
    # 10 % faster than the minimum time breaks a limit (kinematic or thrust)
    T = p.motion_map.duration_s
    m = build_map(3, route_poses(sc), [0.9 * T], ["cycloid"], reference=sc.reference_pose)
    cert = certify(sc, m, sc.stats)
    assert not cert.ok
    assert {v.constraint for v in cert.violations} & {*limits, "max_thrust", "min_thrust", "tilt"}


def test_the_kinematic_figures_are_null_without_limits() -> None:
    raw = copy.deepcopy(scenario())
    del raw["vehicle"]
    raw["agents"]["mass_kg"] = 1.0
    raw["limits"].update(min_thrust_N=2.0, max_thrust_N=20.0)
    p = plan(load_scenario(raw))
    d = p.certificate.to_dict()
    assert d["max_speed_xy_mps"] is None and d["max_acc_xy_mps2"] is None
    assert d["max_speed_up_mps"] is None and d["max_speed_down_mps"] is None


def test_the_px4_case_study_takes_off_flies_at_minimum_time_within_its_limits_and_lands() -> None:
    from pathlib import Path

    from service.commands.planning import read_json_file

    path = Path(__file__).resolve().parents[2] / "examples" / "paper_case_study_3d_px4.json"
    raw = read_json_file(path, "scenario", ScenarioError)
    raw_limits = raw["limits"]
    sc = load_scenario(raw)
    # the budget measured at its limits (the calibration level case_study), below the
    # profile's own at its faster limits
    want = PX4.budget_for({k: raw_limits[k] for k in BUDGET_LIMIT_KEYS})
    assert want is not None and want.level == "case_study"
    assert sc.vehicle == PX4 and sc.limits.tracking_error_m == want.tracking_error_m
    assert want.tracking_error_m < PX4.tracking_error_m
    assert sc.takeoff is not None and sc.end == "land"
    p = plan(sc)
    c = p.certificate
    assert c.ok, [v.message() for v in c.violations]
    assert all(ph.timing == "minimum" for ph in p.phases)
    m = p.motion_map
    assert m.end == "land" and m.phases[0].start.center[2] == 0.0  # from the ground
    # metres, not centimetres: at least 2 budgets plus the separation between any two agents
    assert c.min_separation_m >= sc.limits.min_separation_m
    assert sc.stats.min_spacing_m * 0.45 >= 2 * sc.limits.tracking_error_m + 1.0
    peaks = _peaks(p)
    assert peaks["speed_xy"] <= sc.limits.max_speed_xy_mps
    assert peaks["speed_up"] <= sc.limits.max_speed_up_mps
    assert peaks["speed_down"] <= sc.limits.max_speed_down_mps
    assert peaks["acc_xy"] <= sc.limits.max_acc_xy_mps2


@settings(max_examples=60, deadline=None)
@given(k=st.integers(0, len(CAPS) - 1), factor=st.floats(0.5, 1.5))
def test_a_given_limit_is_accepted_exactly_when_it_is_within_the_profile(
    k: int, factor: float
) -> None:
    key, _, _, fix = CAPS[k]
    mine = getattr(PX4, key)
    value = mine * factor
    if key == "max_tilt_deg":
        value = min(value, 89.0)
    if key == "tracking_error_m":
        value = min(value, 4.7)  # the scenario's agents, 10 m apart, hold 0.5 m + 2 x 4.75 m
    within = value <= mine if fix == "at most" else value >= mine
    try:
        sc = load_scenario(scenario(**{key: value}))
    except ScenarioError as e:
        assert not within, [r.message for r in e.reasons]
        assert f"limits.{key}" in [r.field for r in e.reasons]
    else:
        assert within
        assert sc.limits.tracking_error_m >= PX4.tracking_error_m


@settings(max_examples=20, deadline=None)
@given(
    dx=st.floats(-30.0, 30.0),
    dz=st.floats(-4.0, 20.0),
    yaw=st.floats(-120.0, 120.0),
    sx=st.floats(0.6, 1.4),
    T=st.floats(2.0, 60.0),
    profile=st.sampled_from(["cycloid", "min_jerk"]),
)
def test_every_kinematic_figure_bounds_the_flown_peak_and_a_safe_verdict_holds(
    dx, dz, yaw, sx, T, profile
) -> None:
    target = [dx + 20.0, 0.0, 10.0 + dz]
    raw = scenario(max_speed_xy_mps=3.0, max_speed_up_mps=1.0, max_speed_down_mps=0.8)
    raw["route"] = [{"move_to": target, "yaw_deg": yaw, "scale": [sx, 1.0, 1.0], "duration_s": T}]
    raw["goal"] = {"center": target}
    raw["profile"] = profile
    p = plan(load_scenario(raw))
    c = p.certificate
    peaks = _peaks(p)
    figures = {
        "speed_xy": c.max_speed_xy_mps,
        "speed_up": c.max_speed_up_mps,
        "speed_down": c.max_speed_down_mps,
        "acc_xy": c.max_acc_xy_mps2,
    }
    limits = {"speed_xy": 3.0, "speed_up": 1.0, "speed_down": 0.8, "acc_xy": PX4.max_acc_xy_mps2}
    named = {v.constraint for v in c.violations}
    for name, fig in figures.items():
        assert fig is not None and fig >= peaks[name] - 1e-9, name  # a proven upper bound
        if peaks[name] > limits[name] * (1 + 1e-9):
            assert name in named  # a flown excess is always reported
    if c.ok:
        assert all(peaks[n] <= limits[n] * (1 + 1e-9) for n in limits)


def test_a_calibrated_profile_gives_a_plan_the_budget_measured_for_its_limits(
    tmp_path, monkeypatch
) -> None:
    import json
    from pathlib import Path

    import firmware_sim.vehicle_profile as vp

    raw = json.loads((Path(vp.PROFILES_DIR) / "px4_sih_quadx.json").read_text())
    half = {k: raw[k] * 0.5 for k in vp.BUDGET_LIMIT_KEYS}
    raw["tracking_budgets"] = [{"level": "half", "limits": half, "tracking_error_m": 0.8}]
    raw["tracking_error_m"] = 1.5
    (tmp_path / "px4_sih_quadx.json").write_text(json.dumps(raw))
    monkeypatch.setattr(vp, "PROFILES_DIR", tmp_path)
    assert load_scenario(scenario(**half)).limits.tracking_error_m == 0.8
    gentler = {k: v * 0.9 for k, v in half.items()}
    assert load_scenario(scenario(**gentler)).limits.tracking_error_m == 0.8
    faster = {**half, "max_speed_xy_mps": half["max_speed_xy_mps"] * 1.1}
    assert load_scenario(scenario(**faster)).limits.tracking_error_m == 1.5  # beyond the level
    with pytest.raises(ScenarioError) as e:
        load_scenario(scenario(**half, tracking_error_m=0.7))
    (r,) = e.value.reasons
    assert r.field == "limits.tracking_error_m"
    assert "0.8" in r.message and "calibration level 'half'" in r.message
    assert r.fix == "give at least 0.8"
    assert load_scenario(scenario(**half, tracking_error_m=0.9)).limits.tracking_error_m == 0.9
