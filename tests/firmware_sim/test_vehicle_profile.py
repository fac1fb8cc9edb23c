"""Vehicle profiles: the shipped ones load, and every malformed file is refused naming its key."""

import copy
import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.vehicle_profile import (
    BUDGET_LIMIT_KEYS,
    GRAVITY_MPS2,
    PROFILE_FORMAT,
    VehicleProfileError,
    load_profile,
    profile_from_dict,
    profile_names,
    profile_path,
)

PX4 = "px4_sih_quadx"


def vp_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "firmware_sim" / "vehicle_profiles"


def _raw(name: str = PX4) -> dict:
    path = Path(__file__).resolve().parents[2] / "firmware_sim" / "vehicle_profiles"
    return json.loads((path / f"{name}.json").read_text())


def test_the_px4_sih_quadx_profile_is_shipped_and_loads() -> None:
    assert PX4 in profile_names()
    p = load_profile(PX4)
    assert p.name == PX4
    # the SIH quadx: four rotors of SIH_T_MAX each, 45 deg tilt, a provisional budget of metres
    assert p.max_thrust_N == pytest.approx(4 * p.params["SIH_T_MAX"])
    assert p.mass_kg == p.params["SIH_MASS"]
    assert p.max_tilt_deg == p.params["MPC_TILTMAX_AIR"]
    # the speed the vehicle can follow (fleet calibrate: the lag grows with it), below PX4's cap
    assert p.max_speed_xy_mps <= p.params["MPC_XY_VEL_MAX"]
    # the climb it follows from the ground: PX4's take-off speed, below its climb cap
    assert p.max_speed_up_mps == p.params["MPC_TKO_SPEED"] <= p.params["MPC_Z_VEL_MAX_UP"]
    assert p.max_speed_down_mps == p.params["MPC_Z_VEL_MAX_DN"]
    assert p.max_acc_xy_mps2 == p.params["MPC_ACC_HOR"]
    assert p.min_thrust_N == pytest.approx(p.params["MPC_THR_MIN"] * p.max_thrust_N)
    assert p.min_thrust_N < p.hover_thrust_N < p.max_thrust_N
    # measured by fleet calibrate: a budget per level, the profile's own at its own limits
    assert p.budget_source.startswith("measured by fleet calibrate")
    assert p.calibration and (vp_dir() / p.calibration).is_file()
    own = {k: getattr(p, k) for k in BUDGET_LIMIT_KEYS}
    assert (
        p.budget_for(own) is not None and p.budget_for(own).tracking_error_m == p.tracking_error_m
    )
    assert all(b.tracking_error_m <= p.tracking_error_m for b in p.tracking_budgets)


@pytest.mark.parametrize("name", profile_names())
def test_every_shipped_profile_loads_by_name_and_by_path(name: str, tmp_path: Path) -> None:
    p = load_profile(name)
    path = tmp_path / "copy.json"
    path.write_text(json.dumps(_raw(name)))
    assert load_profile(path) == p
    assert load_profile(str(path)) == p


def test_an_unknown_name_is_refused_listing_the_known_ones() -> None:
    with pytest.raises(VehicleProfileError, match=PX4) as e:
        load_profile("no_such_vehicle")
    assert e.value.field == "file"


@pytest.mark.parametrize("name", ["..", "PX4", "a b", "", "x" * 65, "-x"])
def test_a_name_that_is_not_a_file_stem_is_refused(name: str) -> None:
    with pytest.raises(VehicleProfileError) as e:
        profile_path(name)
    assert e.value.field == "name"
    with pytest.raises(VehicleProfileError) as e:
        load_profile(name)
    assert e.value.field == "name"


def test_a_path_is_read_as_a_file_not_a_name() -> None:
    with pytest.raises(VehicleProfileError, match="no profile file") as e:
        load_profile("no/such/dir/profile")
    assert e.value.field == "file"


def test_a_file_naming_another_profile_is_refused(tmp_path: Path, monkeypatch) -> None:
    import firmware_sim.vehicle_profile as vp

    raw = _raw()
    raw["name"] = "other"
    (tmp_path / f"{PX4}.json").write_text(json.dumps(raw))
    monkeypatch.setattr(vp, "PROFILES_DIR", tmp_path)
    with pytest.raises(VehicleProfileError, match="names the profile 'other'") as e:
        vp.load_profile(PX4)
    assert e.value.field == "name"


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.pop("mass_kg"), "mass_kg"),
        (lambda d: d.pop("budget_source"), "budget_source"),
        (lambda d: d.update(max_trust_N=1.0), "max_trust_N"),
        (lambda d: d.update(format="other"), "format"),
        (lambda d: d.update(version=2), "version"),
        (lambda d: d.update(version=True), "version"),
        (lambda d: d.update(mass_kg="1"), "mass_kg"),
        (lambda d: d.update(mass_kg=True), "mass_kg"),
        (lambda d: d.update(mass_kg=0.0), "mass_kg"),
        (lambda d: d.update(max_speed_xy_mps=-1.0), "max_speed_xy_mps"),
        (lambda d: d.update(tracking_error_m=-0.1), "tracking_error_m"),
        (lambda d: d.update(max_tilt_deg=90.0), "max_tilt_deg"),
        (lambda d: d.update(max_thrust_N=5.0), "max_thrust_N"),  # cannot hover 1 kg
        (lambda d: d.update(min_thrust_N=15.0), "max_thrust_N"),
        (lambda d: d.update(params={}), "params"),
        (lambda d: d["params"].update(SIH_MASS="heavy"), "params.SIH_MASS"),
        (lambda d: d.update(budget_source="  "), "budget_source"),
        (lambda d: d.update(name="Bad Name"), "name"),
        (lambda d: d.update(description=3), "description"),
    ],
)
def test_a_malformed_profile_is_refused_naming_the_field(mutate, field: str) -> None:
    raw = copy.deepcopy(_raw())
    mutate(raw)
    with pytest.raises(VehicleProfileError) as e:
        profile_from_dict(raw)
    assert e.value.field == field
    assert isinstance(e.value, ValueError)


@pytest.mark.parametrize("text", ["", "[1]", '{"mass_kg": NaN}', "{"])
def test_a_file_that_is_not_a_profile_object_is_refused(text: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(VehicleProfileError) as e:
        load_profile(path)
    assert e.value.field == "file"


_positive = st.floats(1e-3, 1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=80, deadline=None)
@given(
    mass=st.floats(0.01, 100.0),
    lo=st.floats(0.0, 0.99),
    hi=st.floats(1.01, 10.0),
    tilt=st.floats(0.5, 89.5),
    vxy=_positive,
    vup=_positive,
    vdn=_positive,
    acc=_positive,
    budget=st.floats(0.0, 100.0),
)
def test_any_consistent_profile_reads_back_exactly(
    mass, lo, hi, tilt, vxy, vup, vdn, acc, budget
) -> None:
    hover = mass * GRAVITY_MPS2
    raw = {
        "format": PROFILE_FORMAT,
        "version": 1,
        "name": "generated",
        "mass_kg": mass,
        "max_thrust_N": hi * hover,
        "min_thrust_N": lo * hover,
        "max_tilt_deg": tilt,
        "max_speed_xy_mps": vxy,
        "max_speed_up_mps": vup,
        "max_speed_down_mps": vdn,
        "max_acc_xy_mps2": acc,
        "tracking_error_m": budget,
        "params": {"P": 1},
        "budget_source": "generated",
    }
    p = profile_from_dict(json.loads(json.dumps(raw)))
    assert (p.mass_kg, p.max_thrust_N, p.min_thrust_N) == (mass, hi * hover, lo * hover)
    assert (p.max_speed_xy_mps, p.max_speed_up_mps, p.max_speed_down_mps) == (vxy, vup, vdn)
    assert (p.max_acc_xy_mps2, p.tracking_error_m, p.max_tilt_deg) == (acc, budget, tilt)
    assert math.isclose(p.hover_thrust_N, hover)


def _with_budgets(*entries: dict) -> dict:
    raw = copy.deepcopy(_raw())
    raw["tracking_budgets"] = list(entries)
    return raw


def _entry(level: str, fraction: float, budget: float) -> dict:
    keys = ("max_acc_xy_mps2", "max_tilt_deg", "max_speed_xy_mps", "max_speed_up_mps",
            "max_speed_down_mps")  # fmt: skip
    raw = _raw()
    return {
        "level": level,
        "limits": {k: raw[k] * fraction for k in keys},
        "tracking_error_m": budget,
    }


def test_the_smallest_calibrated_budget_whose_limits_contain_the_plan_s_is_picked() -> None:
    raw = _with_budgets(_entry("half", 0.5, 0.8), _entry("most", 0.75, 1.1))
    raw["tracking_error_m"] = max(raw["tracking_error_m"], 1.1)
    p = profile_from_dict(raw)
    half = raw["tracking_budgets"][0]["limits"]
    assert p.budget_for(half).level == "half"
    assert p.budget_for({k: v * 0.9 for k, v in half.items()}).tracking_error_m == 0.8
    assert p.budget_for({**half, "max_tilt_deg": half["max_tilt_deg"] * 1.2}).level == "most"
    own = {k: raw[k] for k in half}
    assert p.budget_for(own) is None  # beyond every level: the profile's own budget holds
    assert p.budget_for({k: v for k, v in half.items() if k != "max_tilt_deg"}) is None


@pytest.mark.parametrize(
    ("entry", "field"),
    [
        ({"level": "x", "limits": {}, "tracking_error_m": 1.0}, "tracking_budgets[0].limits"),
        ({"level": "", "limits": {"max_tilt_deg": 10.0}, "tracking_error_m": 1.0},
         "tracking_budgets[0].level"),
        ({"level": "x", "limits": {"max_jerk": 1.0}, "tracking_error_m": 1.0},
         "tracking_budgets[0].limits"),
        ({"level": "x", "limits": {"max_tilt_deg": 50.0}, "tracking_error_m": 1.0},
         "tracking_budgets[0].limits.max_tilt_deg"),  # beyond the profile's 45
        ({"level": "x", "limits": {"max_tilt_deg": math.nan}, "tracking_error_m": 1.0},
         "tracking_budgets[0].limits.max_tilt_deg"),
        ({"level": "x", "limits": {"max_tilt_deg": 10.0}, "tracking_error_m": -1.0},
         "tracking_budgets[0].tracking_error_m"),
        ({"level": "x", "limits": {"max_tilt_deg": 10.0}, "tracking_error_m": math.inf},
         "tracking_budgets[0].tracking_error_m"),
        ({"level": "x", "limits": {"max_tilt_deg": 10.0}}, "tracking_budgets[0]"),
        ("half", "tracking_budgets[0]"),
    ],
)  # fmt: skip
def test_a_malformed_budget_entry_is_refused_naming_it(entry, field: str) -> None:
    with pytest.raises(VehicleProfileError) as e:
        profile_from_dict(_with_budgets(entry))
    assert e.value.field == field


def test_the_profile_s_own_budget_is_at_least_its_calibrated_one_at_its_own_limits() -> None:
    raw = _with_budgets(_entry("profile", 1.0, 9.0))
    with pytest.raises(VehicleProfileError, match="raise tracking_error_m") as e:
        profile_from_dict(raw)
    assert e.value.field == "tracking_budgets[0]"
    raw["tracking_error_m"] = 9.0
    assert (
        profile_from_dict(raw)
        .budget_for({k: raw[k] for k in raw["tracking_budgets"][0]["limits"]})
        .tracking_error_m
        == 9.0
    )
