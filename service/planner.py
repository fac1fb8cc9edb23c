"""From a validated scenario to a timed, certified motion map.  Pure: no I/O, no clocks.

A hand-made route is a list of box poses; phase k moves the box from pose k-1 (pose -1 is the
start box) to pose k.  A phase with ``duration_s`` keeps it; one without gets the minimum time
under the actuator limits (:mod:`service.timing`).  The plan is then certified
(:mod:`service.certificate`); minimum-time phases whose proof is left within its slack are
lengthened slightly and certified again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from service.certificate import Certificate, certify
from service.errors import Reason, ScenarioError
from service.route_planner import RouteResult, plan_route
from service.scenario import GRAVITY_MPS2, Scenario
from service.swarm import ReferenceStats
from service.timing import (
    TIMING_MARGIN,
    PhaseTiming,
    minimum_duration_2d,
    minimum_duration_3d,
    unit_accelerations,
)

_RETRIES = 3


@dataclass(frozen=True, eq=False)
class PhasePlan:
    """How one phase was timed."""

    name: str
    """The phase's label."""
    timing: str
    """``given`` or ``minimum``."""
    min_duration_s: float
    """The shortest duration meeting the actuator limits, s."""


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned and certified scenario."""

    scenario: Scenario
    """The scenario."""
    motion_map: MotionMap
    """The map agents fly."""
    stats: ReferenceStats
    """Reference configuration figures."""
    phases: tuple[PhasePlan, ...]
    """Timing of each phase."""
    certificate: Certificate
    """What was proven."""
    route_search: RouteResult | None = None
    """How the route was found, when the planner searched it."""


def route_poses(scenario: Scenario) -> list[BoxPose]:
    """Box poses: the start pose, then the end pose of every route phase."""
    if scenario.route is None:
        raise ScenarioError(
            Reason(
                "route",
                "the scenario has no route, and automatic route planning is not available yet",
                "add a route: a list of phases with move_to, scale and/or yaw_deg",
            )
        )
    poses = [
        BoxPose(tuple(scenario.start.center.tolist()), scenario.start.yaw_rad,
                (1.0,) * scenario.dim)
    ]
    for step in scenario.route:
        poses.append(BoxPose(tuple(step.center.tolist()), step.yaw_rad,
                             tuple(step.scale.tolist())))
    return poses


def build_map(
    dim: int, poses: list[BoxPose], durations: list[float], profiles: list[str]
) -> MotionMap:
    """The motion map through ``poses`` with phase durations (s) and profile names, one each."""
    phases = []
    t = 0.0
    for k, (T, prof) in enumerate(zip(durations, profiles, strict=True)):
        phases.append(Phase(t, T, prof, poses[k], poses[k + 1]))
        t += T
    return MotionMap(
        dim=dim,
        reference_center=poses[0].center,
        reference_yaw_rad=poses[0].yaw_rad,
        phases=tuple(phases),
    )


def phase_timings(
    scenario: Scenario, poses: list[BoxPose], profiles: list[str], hull_X: np.ndarray
) -> list[PhaseTiming]:
    """Minimum durations of every phase (see :mod:`service.timing`).

    poses: start pose then each phase's end pose; profiles: one name per phase;
    hull_X: the hull vertices' reference positions, m, shape (H, dim).
    """
    unit = build_map(scenario.dim, poses, [1.0] * (len(poses) - 1), profiles)
    A = unit_accelerations(unit, hull_X)
    lim = scenario.limits
    out = []
    for k in range(len(poses) - 1):
        if scenario.dim == 2:
            assert lim.max_force_N is not None
            out.append(minimum_duration_2d(A[k], scenario.mass_kg, lim.max_force_N))
        else:
            assert lim.min_thrust_N is not None and lim.max_thrust_N is not None
            out.append(
                minimum_duration_3d(
                    A[k], scenario.mass_kg, lim.min_thrust_N, lim.max_thrust_N, GRAVITY_MPS2,
                    lim.max_tilt_rad,
                )
            )
    return out


def plan(
    scenario: Scenario, *, expired: Callable[[], bool] = lambda: False
) -> Plan:
    """Time and certify a scenario's route, searching one first when it has none.

    expired: the route search's budget (called between candidates; see
    :func:`service.route_planner.plan_route`).  Raises ScenarioError for an untimeable route,
    NoRouteError when no route can be found.
    """
    search = None
    if scenario.route is None:
        search = plan_route(scenario, expired=expired)
        scenario = replace(scenario, route=search.steps)
    poses = route_poses(scenario)
    assert scenario.route is not None
    stats = scenario.stats
    profiles = [step.profile for step in scenario.route]
    timings = phase_timings(scenario, poses, profiles, scenario.positions[stats.hull])
    durations: list[float] = []
    kinds: list[str] = []
    reasons = []
    for k, (step, tm) in enumerate(zip(scenario.route, timings, strict=True)):
        if step.duration_s is not None:
            durations.append(step.duration_s)
            kinds.append("given")
        elif tm.min_duration_s <= 0.0:
            reasons.append(
                Reason(
                    f"route[{k}]",
                    f"phase {step.name!r} does not move the box, so it has no minimum time",
                    "give it a duration_s (to hold) or remove it",
                )
            )
            durations.append(1.0)
            kinds.append("given")
        else:
            durations.append(tm.min_duration_s * (1.0 + TIMING_MARGIN))
            kinds.append("minimum")
    if reasons:
        raise ScenarioError(reasons)
    mins = [tm.min_duration_s for tm in timings]
    actuator = {"force", "max_thrust", "min_thrust", "tilt"}
    for attempt in range(_RETRIES + 1):
        m = build_map(scenario.dim, poses, durations, profiles)
        cert = certify(scenario, m, stats, mins)
        stretch = {
            v.phase
            for v in cert.violations
            if v.constraint in actuator and v.phase is not None and kinds[v.phase] == "minimum"
        }
        if not stretch or attempt == _RETRIES:
            break
        for k in stretch:  # the proof's slack did not fit: lengthen a little and prove again
            durations[k] *= 1.0 + TIMING_MARGIN * 10.0 ** (attempt + 1)
    phases = tuple(
        PhasePlan(step.name, kind, tm.min_duration_s)
        for step, kind, tm in zip(scenario.route, kinds, timings, strict=True)
    )
    return Plan(scenario, m, stats, phases, cert, search)
