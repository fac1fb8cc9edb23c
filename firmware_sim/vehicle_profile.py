"""Vehicle profiles: what a real vehicle type's controller can follow, and how well it tracks.

A profile is a JSON file per vehicle type, ``firmware_sim/vehicle_profiles/<name>.json``, named
by a scenario's ``"vehicle": "<name>"``.  It holds the airframe's mass and total thrust, its
autopilot's limits (PX4's tilt, velocity and acceleration limits), the tracking budget that the
certificate inflates every clearance and separation by, the autopilot parameters the figures come
from, and how the budget was measured.  The planner takes a scenario's limits from it where the
scenario does not give them, and refuses limits beyond it (:mod:`service.scenario`); the bridge
reads the thrust from it.

The file (``format`` ``continuum-fleet/vehicle-profile``, ``version`` 1)::

    {"format": "continuum-fleet/vehicle-profile", "version": 1,
     "name": "px4_sih_quadx", "description": "...",
     "mass_kg": 1.0, "max_thrust_N": 20.0, "min_thrust_N": 2.4, "max_tilt_deg": 45.0,
     "max_speed_xy_mps": 12.0, "max_speed_up_mps": 3.0, "max_speed_down_mps": 1.5,
     "max_acc_xy_mps2": 3.0, "tracking_error_m": 1.0,
     "params": {"SIH_MASS": 1.0, ...}, "budget_source": "..."}

Every key is required except ``description``; unknown keys are refused.  Numbers are finite,
lengths and limits > 0, the tilt in (0, 90) deg, the thrust range must hover the mass
(min < m g < max), the budget >= 0.  This module is numpy-free and imports nothing of the
server, so that a bridge or vehicle process can load a profile.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PROFILE_FORMAT = "continuum-fleet/vehicle-profile"
"""The ``format`` tag of a profile file."""

PROFILE_VERSION = 1
"""The profile file layout version."""

PROFILES_DIR = Path(__file__).resolve().parent / "vehicle_profiles"
"""Where named profiles live: ``<name>.json``."""

GRAVITY_MPS2 = 9.80665
"""Standard gravity, m/s^2 (the thrust range must hover the mass)."""

NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_]{0,63}$")
"""A profile's name: lower-case letters, digits and underscores (it is a file name)."""

_NUMBERS = (
    "mass_kg",
    "max_thrust_N",
    "min_thrust_N",
    "max_tilt_deg",
    "max_speed_xy_mps",
    "max_speed_up_mps",
    "max_speed_down_mps",
    "max_acc_xy_mps2",
    "tracking_error_m",
)
_REQUIRED = frozenset({"format", "version", "name", "params", "budget_source", *_NUMBERS})
_OPTIONAL = frozenset({"description", "tracking_budgets", "calibration"})

BUDGET_LIMIT_KEYS = (
    "max_acc_xy_mps2",
    "max_tilt_deg",
    "max_speed_xy_mps",
    "max_speed_up_mps",
    "max_speed_down_mps",
)
"""The scenario limits a ``tracking_budgets`` entry covers (a calibration level sets them)."""


class VehicleProfileError(ValueError):
    """A profile cannot be found or is malformed; :attr:`field` names the offending key."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        """The key at fault (``file`` for the file itself)."""
        self.problem = problem
        """What is wrong with it."""


@dataclass(frozen=True)
class TrackingBudget:
    """A measured tracking budget and the limits it holds within (one calibration level)."""

    level: str
    """The calibration level's name."""
    limits: dict[str, float]
    """The limits the plans of that level stayed within: :data:`BUDGET_LIMIT_KEYS`, m/s, m/s^2,
    deg."""
    tracking_error_m: float
    """The budget: the worst error measured at that level with its margin, m."""

    def covers(self, limits: dict[str, float]) -> bool:
        """Whether a plan within limits (same keys and units; a key missing is unbounded) stays
        within this entry's limits."""
        return limits_cover(self.limits, limits)


CONTROLLER_LIMIT_PARAMS = (
    ("MPC_TILTMAX_AIR", "tilt", "deg"),
    ("MPC_XY_VEL_MAX", "horizontal speed", "m/s"),
    ("MPC_Z_VEL_MAX_UP", "climb rate", "m/s"),
    ("MPC_Z_VEL_MAX_DN", "descent rate", "m/s"),
)
"""PX4's position-controller limits a plan must stay within, each (parameter, what it limits,
unit): mc_pos_control clamps its velocity setpoint and its tilt to them in offboard too, so a
plan beyond them is flown late, metres off.  The bridge reads them from the vehicle
(PARAM_REQUEST_READ) and compares them with the plan's proven peaks."""

ARDUPILOT_LIMIT_PARAMS = (
    ("ANGLE_MAX", "tilt", "cdeg", "MPC_TILTMAX_AIR", 100.0),
    ("WPNAV_SPEED", "horizontal speed", "cm/s", "MPC_XY_VEL_MAX", 100.0),
    ("WPNAV_SPEED_UP", "climb rate", "cm/s", "MPC_Z_VEL_MAX_UP", 100.0),
    ("WPNAV_SPEED_DN", "descent rate", "cm/s", "MPC_Z_VEL_MAX_DN", 100.0),
)
"""ArduCopter's counterparts, each (parameter, what it limits, its unit, the PX4 parameter whose
need it takes, the factor from that need's unit to its own): GUIDED sets its position
controller's speed limits from WPNAV_SPEED, WPNAV_SPEED_UP and WPNAV_SPEED_DN, and the attitude
controller keeps the lean within ANGLE_MAX."""


def ardupilot_needs(needs: dict[str, float]) -> dict[str, float]:
    """The plan's needs (PX4 parameter -> peak, its unit) as ArduCopter's (parameter -> peak in
    that parameter's unit: cdeg, cm/s)."""
    return {
        name: needs[px4] * scale
        for name, _what, _unit, px4, scale in ARDUPILOT_LIMIT_PARAMS
        if px4 in needs
    }


def controller_limit_problems(
    params: dict[str, float],
    needs: dict[str, float],
    rel_tol: float = 1e-6,
    table: tuple[tuple[str, str, str], ...] = CONTROLLER_LIMIT_PARAMS,
) -> list[str]:
    """Why the vehicle's controller cannot follow the plan: one line per parameter of table
    (default :data:`CONTROLLER_LIMIT_PARAMS`; ArduCopter: the first three columns of
    :data:`ARDUPILOT_LIMIT_PARAMS`) that the vehicle reported (params: name -> value, the
    parameter's unit) below the plan's proven peak (needs: name -> peak, same unit); a parameter
    not reported, or not needed, is no problem (a vehicle of another kind may not have it)."""
    out = []
    for name, what, unit in table:
        have, need = params.get(name), needs.get(name)
        if have is None or need is None or not math.isfinite(have):
            continue
        if have < need * (1.0 - rel_tol):
            out.append(
                f"the vehicle's {name} is {have:g} {unit}, below the plan's {what} of "
                f"{need:.4g} {unit}: raise {name} to at least {need:.4g}, or plan within it"
            )
    return out


def limits_cover(outer: dict[str, float], inner: dict[str, float]) -> bool:
    """Whether the limits outer contain inner: each :data:`BUDGET_LIMIT_KEYS` value of outer
    bounds inner's (inner missing it is unbounded, so not contained; outer missing it bounds
    nothing)."""
    for key in BUDGET_LIMIT_KEYS:
        if key not in outer:
            continue
        if key not in inner or inner[key] > outer[key] * (1.0 + 1e-12):
            return False
    return True


@dataclass(frozen=True)
class VehicleProfile:
    """What one vehicle type can follow (SI units)."""

    name: str
    """The profile's name (its file's stem)."""
    mass_kg: float
    """The airframe's mass, kg."""
    max_thrust_N: float
    """The airframe's total maximum thrust (every rotor at full thrust), N."""
    min_thrust_N: float
    """The smallest total thrust the controller commands in flight, N."""
    max_tilt_deg: float
    """Largest tilt of the thrust from the vertical the controller allows, deg."""
    max_speed_xy_mps: float
    """Largest horizontal speed the position controller commands, m/s."""
    max_speed_up_mps: float
    """Largest climb rate, m/s."""
    max_speed_down_mps: float
    """Largest descent rate, m/s."""
    max_acc_xy_mps2: float
    """Largest horizontal acceleration the position controller commands, m/s^2."""
    tracking_error_m: float
    """The tracking budget: how far the vehicle may stray from a plan within these limits, m."""
    params: dict[str, float]
    """The autopilot parameters (name: value) the figures come from."""
    budget_source: str
    """How the tracking budget was found (measured, provisional, by what)."""
    description: str = ""
    """What the profile is for."""
    tracking_budgets: tuple[TrackingBudget, ...] = ()
    """Measured budgets by the limits they hold within (``fleet calibrate``); empty: the single
    :attr:`tracking_error_m` for every plan within the profile's limits."""
    calibration: str = ""
    """The calibration data behind :attr:`tracking_budgets` (a path relative to
    :data:`PROFILES_DIR`), "" when none."""

    def budget_for(self, limits: dict[str, float]) -> TrackingBudget | None:
        """The smallest measured budget whose limits contain limits (m/s, m/s^2, deg; keys of
        :data:`BUDGET_LIMIT_KEYS`), or None when no calibrated level does (then a plan within
        those limits was never measured: :attr:`tracking_error_m` is all there is)."""
        fits = [b for b in self.tracking_budgets if b.covers(limits)]
        return min(fits, key=lambda b: b.tracking_error_m, default=None)

    @property
    def hover_thrust_N(self) -> float:
        """m g, N."""
        return self.mass_kg * GRAVITY_MPS2


def profile_path(name: str) -> Path:
    """The file of the named profile (raises :class:`VehicleProfileError` for a bad name)."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise VehicleProfileError(
            "name",
            f"{name!r} is not a profile name (lower-case letters, digits and underscores)",
        )
    return PROFILES_DIR / f"{name}.json"


def profile_names() -> list[str]:
    """The names of the profiles shipped in :data:`PROFILES_DIR`, sorted."""
    return sorted(p.stem for p in PROFILES_DIR.glob("*.json"))


def load_profile(name_or_path: str | Path) -> VehicleProfile:
    """A profile by name (``px4_sih_quadx``: :data:`PROFILES_DIR`) or by file path.

    A string without a path separator and without a ``.json`` suffix is a name; anything else a
    path.  Raises :class:`VehicleProfileError` naming the field: ``file`` when it cannot be read
    or is not JSON (an unknown name lists the known ones), the key otherwise.
    """
    text = str(name_or_path)
    by_name = isinstance(name_or_path, str) and "/" not in text and not text.endswith(".json")
    path = profile_path(text) if by_name else Path(name_or_path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"), parse_constant=_refuse_constant)
    except FileNotFoundError:
        known = ", ".join(profile_names()) or "none"
        what = f"no vehicle profile {text!r}" if by_name else f"no profile file {text}"
        raise VehicleProfileError("file", f"{what} (known profiles: {known})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise VehicleProfileError("file", f"cannot read {path.name}: {e}") from None
    except ValueError as e:  # JSONDecodeError, or NaN/Infinity
        raise VehicleProfileError("file", f"{path.name} is not valid JSON: {e}") from None
    profile = profile_from_dict(raw)
    if by_name and profile.name != text:
        raise VehicleProfileError(
            "name", f"the file {path.name} names the profile {profile.name!r}, not {text!r}"
        )
    return profile


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def _number(raw: dict[str, Any], key: str) -> float:
    v = raw[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise VehicleProfileError(key, f"expected a finite number, got {v!r}")
    return float(v)


def profile_from_dict(raw: Any) -> VehicleProfile:
    """Validate a decoded profile file (module doc); raises :class:`VehicleProfileError`."""
    if not isinstance(raw, dict):
        raise VehicleProfileError("file", "a vehicle profile must be a JSON object")
    missing = sorted(_REQUIRED - set(raw))
    if missing:
        raise VehicleProfileError(missing[0], "required (missing: " + ", ".join(missing) + ")")
    extra = sorted(set(raw) - _REQUIRED - _OPTIONAL)
    if extra:
        raise VehicleProfileError(extra[0], "unknown key (a typo?)")
    if raw["format"] != PROFILE_FORMAT:
        raise VehicleProfileError("format", f"expected {PROFILE_FORMAT!r}, got {raw['format']!r}")
    if raw["version"] != PROFILE_VERSION or isinstance(raw["version"], bool):
        raise VehicleProfileError(
            "version", f"version {raw['version']!r} is not supported (this build reads 1)"
        )
    name = raw["name"]
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise VehicleProfileError(
            "name", f"{name!r} is not a profile name (lower-case letters, digits, underscores)"
        )
    nums = {key: _number(raw, key) for key in _NUMBERS}
    for key in _NUMBERS:
        if key in ("tracking_error_m", "min_thrust_N"):
            if nums[key] < 0.0:
                raise VehicleProfileError(key, f"must be >= 0, got {nums[key]!r}")
        elif nums[key] <= 0.0:
            raise VehicleProfileError(key, f"must be > 0, got {nums[key]!r}")
    if not nums["max_tilt_deg"] < 90.0:
        raise VehicleProfileError(
            "max_tilt_deg", f"must be below 90 deg, got {nums['max_tilt_deg']}"
        )
    hover = nums["mass_kg"] * GRAVITY_MPS2
    if not nums["min_thrust_N"] < hover < nums["max_thrust_N"]:
        raise VehicleProfileError(
            "max_thrust_N",
            f"the thrust range [{nums['min_thrust_N']:g}, {nums['max_thrust_N']:g}] N cannot "
            f"hover {nums['mass_kg']:g} kg (needs {hover:.4g} N strictly inside)",
        )
    params = raw["params"]
    if not isinstance(params, dict) or not params:
        raise VehicleProfileError("params", "expected an object of parameter names and values")
    for key, v in params.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise VehicleProfileError(f"params.{key}", f"expected a finite number, got {v!r}")
    source = raw["budget_source"]
    if not isinstance(source, str) or not source.strip():
        raise VehicleProfileError("budget_source", "say how the tracking budget was found")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise VehicleProfileError("description", "expected text")
    calibration = raw.get("calibration", "")
    if not isinstance(calibration, str):
        raise VehicleProfileError("calibration", "expected a file name (relative to the profile)")
    budgets = _budgets(raw.get("tracking_budgets", []), nums)
    return VehicleProfile(
        name=name,
        params={str(k): float(v) for k, v in params.items()},
        budget_source=source,
        description=description,
        tracking_budgets=budgets,
        calibration=calibration,
        **nums,
    )


def _budgets(raw: Any, nums: dict[str, float]) -> tuple[TrackingBudget, ...]:
    """The ``tracking_budgets`` entries, validated: each a level name, limits (known keys,
    finite, > 0, within the profile's own) and a budget >= 0; the entry at the profile's own
    limits, if any, must not claim less than ``tracking_error_m``."""
    if not isinstance(raw, list):
        raise VehicleProfileError("tracking_budgets", "expected a list of entries")
    out = []
    for k, entry in enumerate(raw):
        where = f"tracking_budgets[{k}]"
        if not isinstance(entry, dict) or set(entry) != {"level", "limits", "tracking_error_m"}:
            raise VehicleProfileError(where, "expected {level, limits, tracking_error_m}")
        level, limits = entry["level"], entry["limits"]
        if not isinstance(level, str) or not level:
            raise VehicleProfileError(f"{where}.level", "expected a name")
        if not isinstance(limits, dict) or not limits or set(limits) - set(BUDGET_LIMIT_KEYS):
            raise VehicleProfileError(
                f"{where}.limits", f"expected some of {', '.join(BUDGET_LIMIT_KEYS)}"
            )
        checked: dict[str, float] = {}
        for key, v in limits.items():
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise VehicleProfileError(f"{where}.limits.{key}", f"expected a number, got {v!r}")
            if not 0.0 < v <= nums[key] * (1.0 + 1e-12):
                raise VehicleProfileError(
                    f"{where}.limits.{key}", f"must be in (0, {nums[key]:g}] (the profile's)"
                )
            checked[key] = float(v)
        budget = entry["tracking_error_m"]
        if isinstance(budget, bool) or not isinstance(budget, int | float) or not budget >= 0.0:
            raise VehicleProfileError(f"{where}.tracking_error_m", "expected a number >= 0")
        if not math.isfinite(budget):
            raise VehicleProfileError(f"{where}.tracking_error_m", "expected a finite number")
        out.append(TrackingBudget(level, checked, float(budget)))
    own = {key: nums[key] for key in BUDGET_LIMIT_KEYS}
    for k, b in enumerate(out):
        if limits_cover(b.limits, own) and b.tracking_error_m > nums["tracking_error_m"]:
            raise VehicleProfileError(
                f"tracking_budgets[{k}]",
                f"covers the profile's own limits with {b.tracking_error_m:g} m, more than its "
                f"tracking_error_m {nums['tracking_error_m']:g} m: raise tracking_error_m",
            )
    return tuple(out)
