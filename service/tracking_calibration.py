"""Tracking calibration: how far a real autopilot strays from the plan, as a function of what the
plan asks of it.

``fleet calibrate`` (:mod:`service.commands.calibrate`) flies a set of *levels* against PX4 SITL:
the same scenario planned at minimum time within each level's limits (horizontal acceleration,
tilt, speeds), so that every level's plan reaches its limits.  Each vehicle's telemetry sample
carries its position, the setpoint of the same instant (position, velocity, acceleration feed-
forward) and the tracking error ``|position - setpoint|``; this module turns those samples into

- per sample: the error and the plan's demand at that instant: horizontal acceleration, tilt of
  the thrust the plan needs (``atan(|a_xy| / (g + a_z))``), jerk (the finite difference of the
  acceleration feed-forward between an agent's consecutive samples) and speed;
- per level: the worst error, its quantiles, where it happened, the error binned by tilt, by
  acceleration, by jerk and by speed, and the budget: the worst error times (1 + margin),
  rounded up to a step;
- the profile's ``tracking_budgets``: one entry per level, the limits it covers and its budget,
  made monotone (a level whose limits contain another's gets at least that one's budget, since a
  gentler plan is no harder to follow).

Pure functions of the samples: no I/O, no clock.  Units SI; angles in degrees where named
``_deg``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from firmware_sim import wire
from firmware_sim.vehicle_profile import BUDGET_LIMIT_KEYS, GRAVITY_MPS2, limits_cover

LEVEL_LIMIT_KEYS = BUDGET_LIMIT_KEYS
"""The scenario limits a calibration level sets (and a budget entry covers)."""

TILT_BIN_DEG = 5.0
"""Width of the tilt bins, deg."""
ACC_BIN_MPS2 = 0.5
"""Width of the horizontal-acceleration bins, m/s^2."""
JERK_BIN_MPS3 = 0.5
"""Width of the jerk bins, m/s^3."""
SPEED_BIN_MPS = 1.0
"""Width of the speed bins, m/s (PX4's lag along the track grows with the speed)."""
MAX_JERK_DT_S = 0.5
"""Consecutive samples of one agent farther apart than this give no jerk (a gap), s."""

FLYING_STATES = frozenset({wire.STATE_FLYING})
"""The states whose samples are calibrated: the vehicle tracks the map."""


class CalibrationError(ValueError):
    """The samples cannot be calibrated (none flying, a bad margin); the message says why."""


@dataclass(frozen=True)
class TrackingPoint:
    """One flying sample: the error and the plan's demand at its instant."""

    agent_id: str
    """The agent."""
    t_s: float
    """Mission time, s (the sample's time minus the mission's t = 0)."""
    error_m: float
    """|position - setpoint position|, m."""
    acc_xy_mps2: float
    """The plan's horizontal acceleration, m/s^2."""
    tilt_deg: float
    """The tilt of the thrust the plan needs, deg."""
    jerk_mps3: float | None
    """|d(acceleration)/dt| of the plan from the agent's previous sample, m/s^3 (None: first
    sample, or after a gap)."""
    speed_mps: float
    """The plan's speed, m/s."""
    altitude_m: float
    """The setpoint's height z, m (ENU)."""


def plan_tilt_deg(acc: Sequence[float]) -> float:
    """The tilt from the vertical of the thrust that gives the acceleration acc (m/s^2, ENU,
    shape (3,)), deg: atan(|a_xy| / (g + a_z)); 90 when the plan asks to fall faster than g."""
    up = GRAVITY_MPS2 + acc[2]
    horizontal = math.hypot(acc[0], acc[1])
    if up <= 0.0:
        return 90.0
    return math.degrees(math.atan2(horizontal, up))


def tracking_points(
    samples: Iterable[wire.TelemetrySample], start_time_unix_s: float
) -> list[TrackingPoint]:
    """The flying samples as points, in each agent's time order.

    samples: telemetry of 3-D agents (any order, any states; only ``flying`` ones are kept).
    start_time_unix_s: the mission's t = 0, s since the Unix epoch.
    """
    by_agent: dict[str, list[wire.TelemetrySample]] = {}
    for s in samples:
        if s.state in FLYING_STATES and s.dim == 3:
            by_agent.setdefault(s.agent_id, []).append(s)
    points: list[TrackingPoint] = []
    for aid in sorted(by_agent):
        prev: wire.TelemetrySample | None = None
        for s in sorted(by_agent[aid], key=lambda x: x.t_unix_s):
            acc = s.setpoint_acceleration
            jerk = None
            if prev is not None and 0.0 < s.t_unix_s - prev.t_unix_s <= MAX_JERK_DT_S:
                dt = s.t_unix_s - prev.t_unix_s
                jerk = math.dist(acc, prev.setpoint_acceleration) / dt
            points.append(
                TrackingPoint(
                    agent_id=aid,
                    t_s=s.t_unix_s - start_time_unix_s,
                    error_m=float(s.tracking_error_m),
                    acc_xy_mps2=math.hypot(acc[0], acc[1]),
                    tilt_deg=plan_tilt_deg(acc),
                    jerk_mps3=jerk,
                    speed_mps=math.sqrt(sum(v * v for v in s.setpoint_velocity)),
                    altitude_m=float(s.setpoint_position[2]),
                )
            )
            prev = s
    return points


def quantile(values: Sequence[float], q: float) -> float:
    """The q-quantile (0..1) of values, by linear interpolation between order statistics."""
    if not values:
        raise CalibrationError("no values")
    v = sorted(values)
    pos = q * (len(v) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def binned(points: Sequence[TrackingPoint], key: str, width: float) -> list[dict[str, float]]:
    """The error binned by one demand (``tilt_deg``, ``acc_xy_mps2``, ``jerk_mps3`` or
    ``speed_mps``): per
    non-empty bin of that width, its range, the sample count, the worst and the 95 % error (m)."""
    bins: dict[int, list[float]] = {}
    for p in points:
        v = getattr(p, key)
        if v is None:
            continue
        bins.setdefault(int(v // width), []).append(p.error_m)
    return [
        {
            "from": k * width,
            "to": (k + 1) * width,
            "samples": len(errs),
            "worst_error_m": max(errs),
            "p95_error_m": quantile(errs, 0.95),
        }
        for k, errs in sorted(bins.items())
    ]


def round_up(value: float, step: float) -> float:
    """value rounded up to a multiple of step (both > 0), printed cleanly."""
    return round(math.ceil(value / step - 1e-9) * step, 6)


def level_summary(
    points: Sequence[TrackingPoint], *, margin: float, step_m: float = 0.05
) -> dict[str, Any]:
    """One level's figures: the samples and agents, the plan's peak demand, the error's worst
    (with its agent, time and the demand then), median, 95 % and 99 %, the bins, and the budget
    ``worst x (1 + margin)`` rounded up to step_m (m).  margin: >= 0, a fraction."""
    if not points:
        raise CalibrationError("no flying samples: did the vehicles fly the map?")
    if not (math.isfinite(margin) and margin >= 0.0):
        raise CalibrationError(f"margin: must be a fraction >= 0, got {margin!r}")
    errors = [p.error_m for p in points]
    worst = max(points, key=lambda p: p.error_m)
    jerks = [p.jerk_mps3 for p in points if p.jerk_mps3 is not None]
    return {
        "samples": len(points),
        "agents": len({p.agent_id for p in points}),
        "plan_peak": {
            "acc_xy_mps2": max(p.acc_xy_mps2 for p in points),
            "tilt_deg": max(p.tilt_deg for p in points),
            "jerk_mps3": max(jerks) if jerks else None,
            "speed_mps": max(p.speed_mps for p in points),
        },
        "error_m": {
            "worst": worst.error_m,
            "median": quantile(errors, 0.5),
            "p95": quantile(errors, 0.95),
            "p99": quantile(errors, 0.99),
        },
        "worst_at": {
            "agent_id": worst.agent_id,
            "t_s": worst.t_s,
            "acc_xy_mps2": worst.acc_xy_mps2,
            "tilt_deg": worst.tilt_deg,
            "speed_mps": worst.speed_mps,
            "altitude_m": worst.altitude_m,
        },
        "by_tilt_deg": binned(points, "tilt_deg", TILT_BIN_DEG),
        "by_acc_xy_mps2": binned(points, "acc_xy_mps2", ACC_BIN_MPS2),
        "by_jerk_mps3": binned(points, "jerk_mps3", JERK_BIN_MPS3),
        "by_speed_mps": binned(points, "speed_mps", SPEED_BIN_MPS),
        "margin": margin,
        "budget_m": round_up(worst.error_m * (1.0 + margin), step_m),
    }


def budget_table(levels: Sequence[tuple[str, Mapping[str, float], float]]) -> list[dict[str, Any]]:
    """The profile's ``tracking_budgets`` from (level name, its limits, its measured budget m),
    sorted by budget; each entry's budget raised to the largest of the levels it covers (a plan
    within gentler limits is no harder to follow, so a measured dip is noise, not a licence)."""
    table = []
    for name, limits, budget in levels:
        inherited = max(b for _n, lim, b in levels if limits_cover(dict(limits), dict(lim)))
        table.append(
            {
                "level": name,
                "limits": {k: float(limits[k]) for k in LEVEL_LIMIT_KEYS if k in limits},
                "tracking_error_m": max(budget, inherited),
            }
        )
    return sorted(table, key=lambda e: (e["tracking_error_m"], e["level"]))
