"""A pop-up obstacle on a started mission: fly on, or stop and fly around it.

When an obstacle appears while a mission flies (``POST /missions/{id}/obstacles``), the server
decides with these pure functions (no I/O, no clocks: the caller gives the mission times):

1. :func:`assess`: is the rest of the swept path, from mission time t (the pose the fleet is
   at now) to the plan's end, clear of the new obstacle by the certificate's margin (agent
   radius plus the tracking budget, plus the proof's rounding margin)?  The proof is the
   certificate's own obstacle proof (:func:`service.certificate.clearance_violations`) over the
   poses the plan flies from t.  Clear: the mission flies on unchanged.
2. Otherwise the fleet stops (the certified stop at t_h, :mod:`firmware_sim.stop`: a time
   scaling of the same path).  The stop flies a part of that path, from t_h until the plan
   would have reached the stop's rest point (:func:`stop_path_end_s`): :func:`assess` with
   ``t_to_s`` says whether that part is clear.  When the obstacle lies within the stopping
   distance it is not, and nothing certified can do better: the reply says so.
3. :func:`replan_after_stop`: the route planner from the rest pose to the goal, with every
   obstacle (the scenario's and the pop-ups'), certified with brakes: the mission's next plan
   version, flown from rest once the swarm is at rest.  No route: NoRouteError with its
   reasons, and the fleet holds where its stop left it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.motion_map import BoxPose, MotionMap
from firmware_sim.stop import BRAKE, plan_stop, stop_pose
from service.certificate import Violation, clearance_violations
from service.geometry import World
from service.planner import Plan, plan
from service.resume import PlanLike, plan_parts, reference_box_document, with_obstacles
from service.scenario import DEFAULT_CAPS, ScenarioCaps, load_scenario, parse_obstacle


@dataclass(frozen=True)
class PathAssessment:
    """Whether a part of a plan's path is clear of pop-up obstacles (proven), and by how much."""

    clear: bool
    """True: every pose flown in the interval keeps the certificate's margin (proven)."""
    min_clearance_m: float | None
    """Proven lower bound of the clearance beyond the inflation, m (negative: inside the
    margin); None when nothing was flown in the interval."""
    closest_obstacle: str | None
    """The obstacle it binds on."""
    violations: list[Violation]
    """The proof's failures (empty when clear)."""


def assess(
    plan_or_doc: PlanLike,
    obstacles: list[dict[str, Any]],
    t_from_s: float,
    t_to_s: float | None = None,
) -> PathAssessment:
    """Prove the plan's swept path over [t_from_s, t_to_s] (s since its map's start; None: to
    the end) clear of ``obstacles`` (scenario form), or say where it is not.

    After the plan's end the fleet rests at its final pose: the interval then is that instant.
    Raises ScenarioError naming the field of an obstacle that is not valid.
    """
    scenario, m = plan_parts(plan_or_doc)
    world = World(
        dim=scenario.dim,
        obstacles=tuple(
            parse_obstacle(ob, scenario.dim, f"obstacles[{k}]") for k, ob in enumerate(obstacles)
        ),
        domain=None,
    )
    t_end = m.duration_s
    a = min(max(t_from_s, 0.0), t_end)
    b = t_end if t_to_s is None else min(max(t_to_s, a), t_end)
    if b <= a:  # one instant (at rest at the end, or a stop already at rest): its box
        b = min(a + 1e-9, t_end)
        a = b - 1e-9 if b - 1e-9 >= 0.0 else 0.0
    proof = clearance_violations(scenario, m, world, a, b)
    return PathAssessment(
        proof.clear, proof.min_obstacle_clearance_m, proof.closest_obstacle, proof.violations
    )


def pose_at(m: MotionMap, t_s: float) -> BoxPose:
    """The containment box's pose at mission time t_s, s since the map's start (before the
    start: the first pose; after the end: the final pose)."""
    if t_s >= m.duration_s:
        return m.final_pose
    if t_s <= 0.0:
        return m.initial_pose
    k = bisect.bisect_right(m._starts, t_s) - 1  # the phase t_s is in, and its progress there
    ph = m.phases[k]
    s = float(ph.timing.derivatives((t_s - ph.t0_s) / ph.duration_s)[0])
    return ph.pose(s)


def stop_path_end_s(m: MotionMap, t_h_s: float) -> float:
    """The mission time, s, at which the plan itself reaches the point where a stop at t_h_s
    comes to rest: the stop flies the plan's path over [t_h_s, this] (slower), so that is the
    part of the path whose clearance the stop needs."""
    stop = plan_stop(m, t_h_s)
    if stop.kind != BRAKE:  # at rest already, or it finishes the phase as planned
        return min(max(t_h_s, 0.0), m.duration_s) if stop.duration_s == 0.0 else stop.t_rest_s
    ph = m.phases[stop.phase]
    target = stop.s_f
    # a brake across moving phase boundaries may rest on a later phase than t_h's
    lo, hi = max((t_h_s - ph.t0_s) / ph.duration_s, 0.0), 1.0
    for _ in range(60):  # bisection on the monotone timing profile s(tau): to float precision
        mid = 0.5 * (lo + hi)
        if ph.timing.derivatives_array(np.array([mid]))[0][0] < target:
            lo = mid
        else:
            hi = mid
    return ph.t0_s + hi * ph.duration_s


def replan_after_stop(
    plan_or_doc: PlanLike,
    t_h_s: float,
    obstacles: list[dict[str, Any]],
    *,
    caps: ScenarioCaps = DEFAULT_CAPS,
    expired: Any = None,
) -> Plan:
    """The plan from where a stop at t_h_s rests to the scenario's goal, around ``obstacles``.

    plan_or_doc: the stopped plan (or its document); t_h_s: the stop's switching time, s since
    its map's start; obstacles: the pop-up obstacles (scenario form), added to the scenario's.
    The route planner searches from the rest pose (a chained start: the same reference box and
    agents); the plan is timed at minimum time, certified, with brakes.  Its t = 0 is whenever
    the server hands over (once the swarm is at rest).  expired: the route search's budget
    (see :func:`service.route_planner.plan_route`).  Raises NoRouteError (no route: the fleet
    holds), ScenarioError (the rest pose itself is not clear of the obstacles, naming it).
    """
    scenario, m = plan_parts(plan_or_doc)
    rest = stop_pose(m, t_h_s) if t_h_s < m.duration_s else m.final_pose
    doc = with_obstacles(scenario.document, obstacles)
    start: dict[str, Any] = {"pose": rest.to_dict(), "reference": reference_box_document(scenario)}
    if "from_mission" in doc["start"]:
        start["from_mission"] = doc["start"]["from_mission"]
    doc["start"] = start
    doc.pop("route", None)
    sc = load_scenario(doc, caps=caps, ignore_route=True)
    kwargs = {} if expired is None else {"expired": expired}
    return plan(sc, brakes=True, **kwargs)


def obstacle_reasons(a: PathAssessment, what: str) -> list[dict[str, Any]]:
    """The assessment's failures as API reasons (``field``, ``message``, ``fix``)."""
    out = []
    for v in a.violations:
        value = "nan" if math.isnan(v.value) else f"{v.value:.3g} m"
        out.append(
            {
                "field": v.constraint,
                "message": f"{what}: {v.binding} at t = {v.t_s:.3f} s, clearance {value} "
                f"({v.status})",
                "fix": None,
            }
        )
    return out
