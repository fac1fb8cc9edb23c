"""From a validated scenario to a timed, certified motion map.  Pure: no I/O, no clocks.

A hand-made route is a list of box poses; phase k moves the box from pose k-1 (pose -1 is the
start pose: the start box, or for a chained scenario where the fleet is) to pose k.  Scales are
relative to the reference box (the first mission's start box) throughout.  A phase with
``duration_s`` keeps it; one without gets the minimum time under the actuator limits and the
speed and acceleration limits (:mod:`service.timing`).  A scenario with ``takeoff`` gets a first
phase climbing straight up from the ground pose to the start pose; one with ``"end": "land"`` a
last phase descending straight down from the goal to the landing altitude of
:func:`service.landing.landing_geometry` (found on the plan up to the goal, planned first).  The
plan is then certified (:mod:`service.certificate`); minimum-time
phases whose proof is left within its slack are lengthened slightly and certified again.  Last,
each phase gets its certified brake rate (:mod:`service.stop_certificate`) when ``brakes`` is on,
and the plan the worst stopping time and distance from any instant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

from firmware_sim.motion_map import BoxPose, MotionMap
from service.blending import BlendError, blend_route, optimal_time_s
from service.certificate import Certificate, certify, clearance_violations
from service.errors import Reason, ScenarioError
from service.leader_mode import LeaderPlan, certify_with_leaders
from service.route_planner import RouteResult, plan_route
from service.route_timing import build_map, phase_timings, route_poses
from service.scenario import LAND_PHASE, MIN_PHASE_MOTION_M, TAKEOFF_PHASE, Scenario
from service.stop_certificate import (
    StopFigures,
    brake_rates,
    stop_figures,
    with_stop_proof,
)
from service.swarm import ReferenceStats
from service.timing import TIMING_MARGIN

_RETRIES = 3

TIMED_CONSTRAINTS = frozenset(
    {"force", "max_thrust", "min_thrust", "tilt", "speed_xy", "speed_up", "speed_down", "acc_xy"}
)
"""The constraints a phase's minimum time is chosen for: a minimum-time phase whose proof of one
of them is left within its slack is lengthened slightly and proven again."""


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
    blend_note: str | None = None
    """With ``plan(..., blend=True)``: how the route was blended, or why it was not."""
    leaders: LeaderPlan | None = None
    """A ``"mode": "leaders"`` plan's leaders and followers' bound (its certificate and stop
    figures are then proven with the followers' budget, :mod:`service.leader_mode`)."""


def plan(
    scenario: Scenario,
    *,
    expired: Callable[[], bool] = lambda: False,
    brakes: bool = False,
    blend: bool = False,
) -> Plan:
    """Time and certify a scenario's route, searching one first when it has none.

    expired: the route search's budget (called between candidates; see
    :func:`service.route_planner.plan_route`).  brakes: attach each phase's certified brake
    rate to the map (a map with brakes is written as map version 2, which the plan document must
    accept; without, every stop finishes its phase).  A scenario with ``takeoff`` gets a first
    phase climbing from the ground pose to the route's start; one with ``"end": "land"`` a last
    phase descending from the goal to just above the ground (:func:`_landing_pose`).  Raises
    ScenarioError for an untimeable route, NoRouteError when no route can be found.

    blend (or the scenario's ``"blend": true``): fly the route through its corners
    (:mod:`service.blending`): one smooth path at
    minimum time, given durations ignored, kept only when certified and faster than the
    stop-and-go plan (which is returned otherwise, with ``blend_note`` saying why).  Not for a
    scenario with ``takeoff`` or ``"end": "land"`` (their climb and descent stay rest to rest).
    """
    search = None
    blending = (blend or scenario.blend) and scenario.takeoff is None and scenario.end != "land"
    if scenario.route is None:  # searched from where the fleet is (scenario.initial_pose)
        search = plan_route(scenario, expired=expired)
        if blending:
            search = _fastest_blended_route(scenario, search, expired)
        scenario = replace(scenario, route=search.steps)
    assert scenario.route is not None
    legs = [
        _Leg(step.name, step.profile, step.duration_s, f"route[{k}]")
        for k, step in enumerate(scenario.route)
    ]
    poses = route_poses(scenario)
    if scenario.takeoff is not None:
        ground = scenario.ground_pose
        assert ground is not None
        tk = scenario.takeoff
        legs.insert(0, _Leg(TAKEOFF_PHASE, tk.profile, tk.duration_s, "takeoff"))
        poses.insert(0, ground)
    if scenario.end == "land":
        before = _timed(replace(scenario, end="hold"), poses, legs, brakes=False)
        landed = _landing_pose(before)
        if landed is not None:
            legs.append(_Leg(LAND_PHASE, scenario.profile, None, "end"))
            poses.append(landed)
    p = _timed(scenario, poses, legs, brakes)
    p = replace(p, route_search=search)
    if blend or scenario.blend:
        p = _blended(p, poses, legs, brakes)
    if scenario.leaders is not None:
        mins: list[float | None] | None = (
            [ph.min_duration_s for ph in p.phases]
            if len(p.phases) == len(p.motion_map.phases)
            else None
        )
        lp, cert, stop = certify_with_leaders(p.scenario, p.motion_map, p.stats, mins)
        p = replace(p, certificate=cert, stop=stop, leaders=lp)
    return p


BLEND_ROUTE_MARGINS = (0.05, 0.15)
"""Extra clearances (fractions of the start box's smallest edge) the route search is run with
when the route is to be blended: a route further from the obstacles lets its corners be cut
wider, and is often faster blended though slower stop and go."""


BLEND_ROUTE_CANDIDATES = 16
"""Travelling shapes tried in each of those searches (the first ones: the search's own order
puts the most promising first; the full search runs once, without extra room)."""


def _fastest_blended_route(
    scenario: Scenario, search: RouteResult, expired: Callable[[], bool]
) -> RouteResult:
    """Of the searched route and those searched with :data:`BLEND_ROUTE_MARGINS`, the one
    whose blended flight is fastest (:func:`service.blending.optimal_time_s`, its score)."""
    edge = float(min(scenario.start.size))

    def clear(m: MotionMap, a: float, b: float) -> bool:
        return not clearance_violations(scenario, m, scenario.world, a, b).violations

    def score(r: RouteResult) -> float:
        routed = replace(scenario, route=r.steps)
        return optimal_time_s(routed, route_poses(routed), clear)

    best, best_s = search, score(search)
    for f in BLEND_ROUTE_MARGINS:
        if expired():
            break
        try:
            alt = plan_route(
                scenario,
                expired=expired,
                extra_margin_m=f * edge,
                max_candidates=BLEND_ROUTE_CANDIDATES,
            )
        except ScenarioError:  # no route keeps that much room: the others stand
            continue
        t = score(alt)
        if t < best_s:
            best, best_s = alt, t
    return best


def _blended(p: Plan, poses: list[BoxPose], legs: list[_Leg], brakes: bool) -> Plan:
    """The plan flown through its corners, when certified and faster than p; else p, with a
    note saying why not."""
    scenario = p.scenario
    if scenario.takeoff is not None or scenario.end == "land":
        return replace(p, blend_note="not blended: a take-off or landing stays rest to rest")
    if len(poses) < 3:
        return replace(p, blend_note="not blended: a route of one leg has no corner")
    try:
        res = blend_route(
            scenario,
            poses,
            lambda m: certify(scenario, m, p.stats),
            lambda m, a, b: not clearance_violations(scenario, m, scenario.world, a, b).violations,
        )
    except BlendError as e:
        return replace(p, blend_note=f"not blended: {e}")
    if not res.certificate.ok:
        why = "; ".join(f"{v.constraint} {v.status}" for v in res.certificate.violations[:3])
        return replace(p, blend_note=f"not blended: the blended plan is not certified ({why})")
    if res.motion_map.duration_s >= p.motion_map.duration_s:
        return replace(p, blend_note="not blended: the blended plan is not faster")
    m = res.motion_map
    if brakes:
        m = m.with_brakes(brake_rates(scenario, m, p.stats))
    names = []
    for k, corner in enumerate(res.corner_of_phase):
        if corner is not None:
            names.append(f"{legs[corner - 1].name} / {legs[corner].name}")
        else:
            names.append(legs[res.leg_of_phase[k]].name)
    phases = tuple(
        PhasePlan(n, "blended", ph.duration_s) for n, ph in zip(names, m.phases, strict=True)
    )
    stop = stop_figures(scenario, m, p.stats)
    note = (
        f"blended: {len(m.phases)} phases through {len(poses) - 2} corners, half-widths "
        f"{', '.join(f'{w:g}' for w in res.widths)} legs; stop-and-go "
        f"{p.motion_map.duration_s:.4f} s"
    )
    return replace(
        p,
        motion_map=m,
        phases=phases,
        certificate=with_stop_proof(res.certificate, stop),
        stop=stop,
        blend_note=note,
    )


@dataclass(frozen=True)
class _Leg:
    """One phase to time: its label, profile, given duration (s, or None) and scenario field."""

    name: str
    profile: str
    duration_s: float | None
    field: str


def _timed(scenario: Scenario, poses: list[BoxPose], legs: list[_Leg], brakes: bool) -> Plan:
    """The certified plan through ``poses`` (the map's first pose, then each leg's end pose),
    each leg at its given duration or at minimum time."""
    ref = scenario.reference_pose
    stats = scenario.stats
    profiles = [leg.profile for leg in legs]
    timings = phase_timings(scenario, poses, profiles, scenario.positions[stats.hull])
    durations: list[float] = []
    kinds: list[str] = []
    reasons = []
    for leg, tm in zip(legs, timings, strict=True):
        if leg.duration_s is not None:
            durations.append(leg.duration_s)
            kinds.append("given")
        elif tm.min_duration_s <= 0.0:
            reasons.append(
                Reason(
                    leg.field,
                    f"phase {leg.name!r} does not move the box, so it has no minimum time",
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
    end = scenario.end
    for attempt in range(_RETRIES + 1):
        m = build_map(scenario.dim, poses, durations, profiles, reference=ref, end=end)
        cert = certify(scenario, m, stats, mins)
        stretch = {
            v.phase
            for v in cert.violations
            if v.constraint in TIMED_CONSTRAINTS
            and v.phase is not None
            and kinds[v.phase] == "minimum"
        }
        if not stretch or attempt == _RETRIES:
            break
        for k in stretch:  # the proof's slack did not fit: lengthen a little and prove again
            durations[k] *= 1.0 + TIMING_MARGIN * 10.0 ** (attempt + 1)
    phases = tuple(
        PhasePlan(leg.name, kind, tm.min_duration_s)
        for leg, kind, tm in zip(legs, kinds, timings, strict=True)
    )
    if brakes:  # a stop keeps to the certified path, so the certificate above still holds
        m = build_map(
            scenario.dim,
            poses,
            durations,
            profiles,
            brake_rates(scenario, m, stats),
            reference=ref,
            end=end,
        )
    stop = stop_figures(scenario, m, stats)
    return Plan(scenario, m, stats, phases, with_stop_proof(cert, stop), None, stop)


def _landing_pose(before: Plan) -> BoxPose | None:
    """Where ``"end": "land"`` descends to from the goal: :func:`service.landing.landing_geometry`
    of the plan up to the goal (the lowest agent ``radius + tracking budget`` above the floor,
    with the landing's rounding margin), raised by the part of the scenario's own box below the
    vertically tightened box that geometry assumes (so the certificate's box keeps that clearance
    to the floor; nothing is raised for a start box as tight as the agents).  Raises
    None when the route already ends at or below that altitude (within
    :data:`service.scenario.MIN_PHASE_MOTION_M`: a resumed or an aborted plan's landing, which
    carries its own descent): the autopilots land from there."""
    from service.landing import landing_geometry  # the landing module plans with this one

    scenario = before.scenario
    try:
        g = landing_geometry(before, before.motion_map.duration_s)
    except ScenarioError as e:
        if [r.field for r in e.reasons] == ["t_h"]:  # already down
            return None
        raise
    s_z = float(g.landed.scale[2])
    extra = s_z * (float(scenario.start.size[2]) - float(g.reference["size"][2])) / 2.0
    c = g.landed.center
    z = c[2] + max(extra, 0.0)
    if g.rest.center[2] - z < MIN_PHASE_MOTION_M:
        return None  # already there (a resumed or aborted plan's own landing): land from it
    return BoxPose((c[0], c[1], z), g.landed.yaw_rad, g.landed.scale)
