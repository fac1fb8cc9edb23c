"""Plans that start where the fleet is: a chained mission, and the resume after a stop.

Both are ordinary plans of an ordinary scenario whose start is *chained*
(:class:`service.schemas.scenario.ChainedStart`): the reference box and the agents' reference
positions X_i stay those of the first mission, and the first pose is where the fleet rests (an
earlier plan's final pose, or the pose a certified stop comes to rest at,
:func:`firmware_sim.stop.stop_pose`).  The planner, the certificate and the brakes then apply
unchanged (the map is an affine image of the same X_i), so the fleet flies from one map to the
next with no uncertified motion: both maps hold the hand-over pose at rest.

- :func:`mission_end`: where a plan leaves the fleet (the server's ``from_mission`` resolver
  reads it off the stored plan);
- :func:`chained_plan`: plan a scenario starting where a previous plan left the fleet; one
  whose start is anywhere else is refused, naming the field;
- :func:`resume_plan`: the rest of a plan after a stop at t_h, from rest, at minimum time.

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import BoxPose, MotionMap
from firmware_sim.stop import plan_stop, stop_pose
from service.errors import Reason, ScenarioError
from service.planner import Plan, plan
from service.route_timing import route_poses
from service.scenario import (
    DEFAULT_CAPS,
    MIN_PHASE_MOTION_M,
    MissionEnd,
    Scenario,
    ScenarioCaps,
    load_scenario,
)

PlanLike = Plan | dict[str, Any]
"""A :class:`~service.planner.Plan`, or a plan document (what the server stores)."""

SLIGHT_REMAINDER_S = 0.1
"""Duration given to the rest of a stopped phase that moves the agents by less than
:data:`service.scenario.MIN_PHASE_MOTION_M` (a stop just before a phase's end), s: too slight to
be timed at minimum time, it accelerates the agents by at most about 2 pi x 1e-6 m / (0.1 s)^2 =
6e-4 m/s^2 (and is certified with the rest)."""


def plan_parts(plan_or_doc: PlanLike) -> tuple[Scenario, MotionMap]:
    """The scenario and the map of a plan or of a plan document (parsed and validated)."""
    if isinstance(plan_or_doc, Plan):
        return plan_or_doc.scenario, plan_or_doc.motion_map
    from service.pipeline import load_plan_document  # the pipeline imports the planner too

    lp = load_plan_document(plan_or_doc)
    return lp.scenario, lp.motion_map


_parts = plan_parts


def reference_box_document(scenario: Scenario) -> dict[str, Any]:
    """The scenario's reference box in scenario form (``center`` m, ``size`` m, ``yaw_deg``):
    its start box, or a chained start's ``reference``."""
    start = scenario.document["start"]
    return copy.deepcopy(start.get("reference", start))


def mission_end(plan_or_doc: PlanLike, t_stop_s: float | None = None) -> MissionEnd:
    """Where a plan leaves the fleet: its final pose, or where a stop at t_stop_s rests.

    t_stop_s: the stop's switching time, s since the map's start (a paused mission), or None
    for a finished one.  Returns the reference box, the agents and the rest pose, what
    ``{"from_mission": id}`` resolves to (:func:`service.scenario.load_scenario`).
    """
    scenario, m = _parts(plan_or_doc)
    pose = m.final_pose if t_stop_s is None else stop_pose(m, t_stop_s)
    return MissionEnd(
        reference=reference_box_document(scenario),
        agents=copy.deepcopy(scenario.document["agents"]),
        pose=pose,
    )


def _chain_reasons(scenario: Scenario, previous: Scenario, end: MissionEnd) -> list[Reason]:
    """Why a scenario does not start where the previous plan left the fleet (exactly)."""
    reasons = []
    pose = scenario.initial_pose
    if pose != end.pose:
        reasons.append(
            Reason(
                "start.pose" if scenario.chained else "start",
                f"the scenario starts at {pose.to_dict()}, not where the fleet is "
                f"({end.pose.to_dict()}): a scenario whose start is not where the fleet is "
                "cannot start",
                'start it with {"from_mission": "<id>"} (the pose is filled in), or give '
                "that pose exactly",
            )
        )
    ref, prev = scenario.start, previous.start
    if not (
        np.array_equal(ref.center, prev.center)
        and np.array_equal(ref.size, prev.size)
        and ref.yaw_rad == prev.yaw_rad
    ):
        reasons.append(
            Reason(
                "start.reference",
                "is not the previous mission's reference box",
                "omit it with from_mission (it is filled in)",
            )
        )
    if scenario.positions.shape != previous.positions.shape or not np.array_equal(
        scenario.positions, previous.positions
    ):
        reasons.append(
            Reason(
                "agents",
                "are not the previous mission's agents (their reference positions differ)",
                "omit agents with from_mission (they are filled in)",
            )
        )
    return reasons


def chained_plan(
    previous: PlanLike,
    raw: dict[str, Any],
    *,
    t_stop_s: float | None = None,
    caps: ScenarioCaps = DEFAULT_CAPS,
) -> Plan:
    """Plan and certify a scenario that starts where ``previous`` left the fleet.

    previous: the earlier plan (or its document); raw: the next scenario, whose start is
    ``{"from_mission": id}`` (filled from ``previous``: pose, reference box, agents) or given in
    full; t_stop_s: the earlier mission's stop time, s since its map's start, when it was paused
    (None: it finished).  The plan's first pose is exactly the rest pose.  Raises ScenarioError
    naming the field when the scenario does not start there (or is otherwise invalid),
    NoRouteError as :func:`service.planner.plan`.
    """
    end = mission_end(previous, t_stop_s)
    prev_scenario, _ = _parts(previous)
    scenario = load_scenario(raw, caps=caps, resolve_mission=lambda _id: end)
    reasons = _chain_reasons(scenario, prev_scenario, end)
    if reasons:
        raise ScenarioError(reasons)
    return plan(scenario, brakes=True)


def with_obstacles(document: dict[str, Any], obstacles: list[dict[str, Any]]) -> dict[str, Any]:
    """A scenario document with pop-up ``obstacles`` (scenario form) added; one with the name
    of an obstacle already there replaces it."""
    doc = copy.deepcopy(document)
    names = {ob["name"] for ob in obstacles}
    doc["obstacles"] = [ob for ob in doc.get("obstacles", []) if ob["name"] not in names]
    doc["obstacles"] += copy.deepcopy(obstacles)
    return doc


def resume_plan(
    plan_or_doc: PlanLike,
    t_h: float,
    *,
    caps: ScenarioCaps = DEFAULT_CAPS,
    obstacles: list[dict[str, Any]] | None = None,
) -> Plan:
    """The rest of a plan after a stop at t_h, from rest, at minimum time, certified.

    plan_or_doc: the stopped plan (or its document); t_h: the stop's switching time, s since its
    map's start.  The swarm rests at ``stop_pose(m, t_h)`` on phase k at path parameter s_f; the
    new plan flies the rest of phase k (a straight segment of the same certified poses, from the
    rest pose to phase k's end pose), then every later phase unchanged in shape, each re-timed at
    minimum time (a hold keeps its duration; a remainder too slight to time gets
    :data:`SLIGHT_REMAINDER_S`), certified as one map starting at the rest pose, with brakes.
    Its t = 0 is whenever the server resumes.  obstacles: pop-up obstacles (scenario form) the
    mission has gained since it was planned, added to the scenario (so the resumed plan is
    certified clear of them too).  Raises ScenarioError (field ``t_h``) when nothing is left.
    """
    scenario, m = _parts(plan_or_doc)
    stop = plan_stop(m, t_h)
    rest = stop_pose(m, t_h)
    first = stop.phase + 1 if stop.s_f >= 1.0 else stop.phase
    if first >= len(m.phases):
        raise ScenarioError(
            Reason(
                "t_h",
                f"the plan has reached its goal by t_h = {t_h!r} s: nothing is left to resume",
                'plan a new mission from its final pose ({"start": {"from_mission": id}})',
            )
        )
    doc = with_obstacles(scenario.document, obstacles or [])
    start: dict[str, Any] = {"pose": rest.to_dict(), "reference": reference_box_document(scenario)}
    if "from_mission" in doc["start"]:
        start["from_mission"] = doc["start"]["from_mission"]
    doc["start"] = start
    if m.blended:  # through the original route's corners still ahead, blended again
        route = _blended_route_from(scenario, m, stop.t_rest_s, rest)
        if route:
            doc["route"] = route
        else:  # a searched route: search one again from the rest pose
            doc.pop("route", None)
    else:
        doc["route"] = _route_from(scenario, m, first, rest)
    return plan(load_scenario(doc, caps=caps), brakes=True)


def _blended_route_from(
    scenario: Scenario, m: MotionMap, t_rest_s: float, rest: BoxPose
) -> list[dict[str, Any]]:
    """Route entries from ``rest`` through the corners of the route a blended map was planned
    through that it had not passed by t_rest_s (s), then its goal pose.

    A blended map does not pass its route's corners, it cuts them: a corner counts as passed
    when the plan is nearest to it (in centre, yaw and scale, sampled every 1 ms) before
    t_rest_s.  The scenario's own route gives the corners (a searched route's steps are not in
    the document: then there is none, and the resumed mission searches one again)."""
    route = scenario.document.get("route")
    if not isinstance(route, list) or not route:
        return []
    poses = route_poses(scenario)[1:]
    t = np.linspace(0.0, m.duration_s, max(2, int(m.duration_s / 0.001)))
    st = affine_state(m, t)
    flat = np.concatenate(
        [st.c, np.arctan2(st.Q[:, 1, 0], st.Q[:, 0, 0])[:, None]], axis=1
    )  # centre and yaw (the scale only breaks ties)
    entries = []
    t_prev = 0.0
    for k, (step, pose) in enumerate(zip(route, poses, strict=True)):
        target = np.array([*pose.center, pose.yaw_rad])
        later = t >= t_prev
        d = np.linalg.norm(flat[later] - target, axis=1)
        t_k = float(t[later][int(np.argmin(d))]) if k < len(poses) - 1 else m.duration_s
        t_prev = t_k
        if t_k <= t_rest_s and k < len(poses) - 1:
            continue  # passed before the swarm came to rest
        entry: dict[str, Any] = {"name": step.get("name", f"route[{k}]")}
        entry["move_to"] = list(pose.center)
        entry["scale"] = list(pose.scale)
        entry["yaw_deg"] = math.degrees(pose.yaw_rad)
        entries.append(entry)
    return entries


def _route_from(
    scenario: Scenario, m: MotionMap, first: int, rest: BoxPose
) -> list[dict[str, Any]]:
    """Route entries (scenario form, no durations: minimum time) through the end poses of
    phases first.. of m, starting at ``rest``.  A feature is written only where it changes, so
    the rest inherit it exactly; a yaw is written as the original route's yaw_deg when that
    gives the same radians."""
    names = (
        [step.name for step in scenario.route]
        if scenario.route is not None and len(scenario.route) == len(m.phases)
        else [f"phases[{k}]" for k in range(len(m.phases))]
    )
    given_yaws = _given_yaws_deg(scenario.document.get("route"), len(m.phases))
    reach = float(np.linalg.norm(scenario.start.size)) / 2.0  # farthest agent from the centre
    entries = []
    prev = rest
    for k in range(first, len(m.phases)):
        ph = m.phases[k]
        end = ph.end
        entry: dict[str, Any] = {"name": names[k], "profile": ph.profile}
        motion = _motion_m(prev, end, reach)
        if motion == 0.0:  # a hold keeps its duration (it has no minimum time)
            entry["duration_s"] = ph.duration_s
        elif motion < MIN_PHASE_MOTION_M:  # a sliver of the stopped phase: too slight to time
            entry["duration_s"] = SLIGHT_REMAINDER_S
        if end.center != prev.center:
            entry["move_to"] = list(end.center)
        if end.scale != prev.scale:
            entry["scale"] = list(end.scale)
        if end.yaw_rad != prev.yaw_rad:
            deg = given_yaws[k]
            exact = deg is not None and math.radians(deg) == end.yaw_rad
            entry["yaw_deg"] = deg if exact else math.degrees(end.yaw_rad)
        entries.append(entry)
        prev = end
    return entries


def _motion_m(a: BoxPose, b: BoxPose, reach_m: float) -> float:
    """How far a phase a -> b moves an agent at most, m, estimated as the scenario's check does
    (:data:`service.scenario.MIN_PHASE_MOTION_M`): |delta c| + r (|delta psi| + max |delta S|)."""
    dc = float(np.linalg.norm(np.subtract(b.center, a.center)))
    ds = float(np.max(np.abs(np.subtract(b.scale, a.scale))))
    return dc + reach_m * (abs(b.yaw_rad - a.yaw_rad) + ds)


def _given_yaws_deg(route: Any, phases: int) -> list[float | None]:
    """Per phase, the yaw_deg the scenario's own route last gave up to it (None: none)."""
    out: list[float | None] = [None] * phases
    if not isinstance(route, list) or len(route) != phases:
        return out
    yaw = None
    for k, entry in enumerate(route):
        if isinstance(entry, dict) and "yaw_deg" in entry:
            yaw = float(entry["yaw_deg"])
        out[k] = yaw
    return out
