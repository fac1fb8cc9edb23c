"""From a validated scenario to a timed, certified motion map.  Pure: no I/O, no clocks.

A hand-made route is a list of box poses; phase k moves the box from pose k-1 (pose -1 is the
start pose: the start box, or for a chained scenario where the fleet is) to pose k.  Scales are
relative to the reference box (the first mission's start box) throughout.  A phase with
``duration_s`` keeps it; one without gets the minimum time under the actuator limits
(:mod:`service.timing`).  The plan is then certified (:mod:`service.certificate`); minimum-time
phases whose proof is left within its slack are lengthened slightly and certified again.  Last,
each phase gets its certified brake rate (:mod:`service.stop_certificate`) when ``brakes`` is on,
and the plan the worst stopping time and distance from any instant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from firmware_sim.motion_map import MotionMap
from service.certificate import Certificate, certify
from service.errors import Reason, ScenarioError
from service.route_planner import RouteResult, plan_route
from service.route_timing import build_map, phase_timings, route_poses
from service.scenario import Scenario
from service.stop_certificate import StopFigures, brake_rates, stop_figures, with_stop_proof
from service.swarm import ReferenceStats
from service.timing import TIMING_MARGIN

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
    stop: StopFigures | None = None
    """What is proven about a stop from any instant (with the map's own brake rates)."""


def plan(
    scenario: Scenario, *, expired: Callable[[], bool] = lambda: False, brakes: bool = False
) -> Plan:
    """Time and certify a scenario's route, searching one first when it has none.

    expired: the route search's budget (called between candidates; see
    :func:`service.route_planner.plan_route`).  brakes: attach each phase's certified brake
    rate to the map (a map with brakes is written as map version 2, which the plan document must
    accept; without, every stop finishes its phase).  Raises ScenarioError for an untimeable route,
    NoRouteError when no route can be found.
    """
    search = None
    if scenario.route is None:  # searched from where the fleet is (scenario.initial_pose)
        search = plan_route(scenario, expired=expired)
        scenario = replace(scenario, route=search.steps)
    poses = route_poses(scenario)
    ref = scenario.reference_pose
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
    mins: list[float | None] = [tm.min_duration_s for tm in timings]
    actuator = {"force", "max_thrust", "min_thrust", "tilt"}
    for attempt in range(_RETRIES + 1):
        m = build_map(scenario.dim, poses, durations, profiles, reference=ref)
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
    if brakes:  # a stop keeps to the certified path, so the certificate above still holds
        m = build_map(
            scenario.dim, poses, durations, profiles, brake_rates(scenario, m, stats), reference=ref
        )
    stop = stop_figures(scenario, m, stats)
    return Plan(scenario, m, stats, phases, with_stop_proof(cert, stop), search, stop)
