"""The certified landing after an abort in 3-D: from the stop's rest pose straight down.

An abort flies the certified stop (:func:`firmware_sim.stop.plan_stop`) and the swarm rests at
``stop_pose(m, t_h)`` (a plan already finished: at its final pose).  In 3-D the fleet then lands:
:func:`landing_plan` is an ordinary chained scenario (as :func:`service.resume.resume_plan`'s)
whose first pose is exactly the rest pose and whose one phase, ``land``, moves the box's centre
straight down (centre x, y, yaw and scale kept exactly), at minimum time, planned and certified
as every plan is, with brakes.  Its t = 0 is whenever the server publishes it (once the swarm is
at rest).

The landing altitude.  The swarm is an affine image of the agents' reference positions X_i
(x_i = Q X_i + D, with Q's vertical row S_z e_z: the yaw is about z), so the lowest agent's
height under a pose with centre c and scale S is c_z + S_z min_i (X_iz - Xbar_z), Xbar the
reference box's centre.  The landing puts the lowest agent ``clearance_m`` above the floor (the
domain's lower z bound when the domain has a z range, else 0 m, which then no certificate check
backs; by default the clearance is the agent radius plus the tracking budget,
:attr:`service.scenario.Scenario.inflation_m`, which is what the certificate asks of the domain).

The certificate proves obstacle and domain clearance for the containment box (the image of the
reference box), not for the agents, so a box whose agents do not fill it vertically (the case
study's agents all fly at its centre height in a box 1 m tall) could not be certified that low.
The landing scenario therefore gives the chained start a reference box tightened vertically to
the agents: the same centre and yaw (so the same map x = Q X + D for every pose, and the same
X_i), the same horizontal edges, the vertical edge 2 max_i |X_iz - Xbar_z| (at least
:data:`MIN_BOX_EDGE_M`, so that the landed box's edge stays a valid length).  The lowest agent then
ends at floor + clearance + e, with e = S_z (h_z + min_i (X_iz - Xbar_z)) + the rounding margin,
h_z the tightened half edge: e = 0 to rounding for a swarm symmetric about the centre height,
at most 1e-6 m x max(1, S_z) for a flat layer (the thinnest box a scenario may have), and more
only when the agents are not symmetric about the reference centre height (the box's lower face is
then what decides).  :func:`landing_geometry` gives the exact figure (``lowest_landed_z_m``).

When the descent is not certifiable (an obstacle below the rest pose, the domain), the returned
plan's certificate is not ok: the caller checks ``certificate.ok`` and, if not, holds at the rest
pose, reporting the certificate's reasons.  A landed box that itself meets an obstacle or leaves
the domain is refused before planning (ScenarioError, field ``t_h``; so is a ``clearance_m``
below the inflation over a domain floor, which the landed box could not keep).  A 2-D fleet
holds after an abort (ScenarioError, field ``dim``), and so does one already down (``t_h``).

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.motion_map import BoxPose
from service.certificate import rounding_error_m
from service.errors import Reason, ScenarioError
from service.planner import Plan, plan
from service.resume import PlanLike, _parts, mission_end
from service.route_timing import build_map
from service.scenario import (
    DEFAULT_CAPS,
    MIN_PHASE_MOTION_M,
    Scenario,
    ScenarioCaps,
    load_scenario,
)
from service.schemas.scenario import RANGES

MIN_BOX_EDGE_M = 2.0 * RANGES["length"].low
"""Smallest vertical edge the tightened reference box is given, m: twice the smallest length a
scenario accepts (divided by S_z when S_z < 1, so that the landed box's edge S_z x edge, the
goal's size, is a valid length too)."""

ROUNDING_FACTOR = 4.0
"""The landed box's lower face is this many times the certificate's rounding bound
(:func:`service.certificate.rounding_error_m`) above floor + clearance, so that a clearance of
exactly the inflation is proven rather than left ``unproven`` by a rounding (about 1e-13 m for
the case study)."""

LANDING_PHASE = "land"
"""The name of the landing's one phase."""


@dataclass(frozen=True)
class LandingGeometry:
    """Where a landing goes: the figures :func:`landing_plan` plans with."""

    rest: BoxPose
    """The pose the swarm rests at after the stop (centre m, yaw rad, scale 1): the first pose."""
    landed: BoxPose
    """The landed pose: the rest pose with its centre's z lowered, m."""
    reference: dict[str, Any]
    """The reference box in scenario form (``center`` m, ``size`` m, ``yaw_deg``), tightened
    vertically to the agents (or the scenario's own when that is as tight)."""
    floor_m: float
    """The floor: the domain's lower z bound, or 0, m."""
    clearance_m: float
    """How far above the floor the lowest agent is meant to end, m."""
    lowest_rest_z_m: float
    """The lowest agent's height at the rest pose, m."""
    lowest_landed_z_m: float
    """The lowest agent's height at the landed pose, m (floor + clearance + the excess in the
    module doc)."""


def _floor_m(scenario: Scenario) -> float:
    """The ground the fleet lands on, m: the take-off's ground when the scenario took off
    from one (it lands where it stood), else the domain's lower z bound when it has a z range,
    else 0 m."""
    if scenario.takeoff is not None:
        return float(scenario.takeoff.ground_z_m)
    dom = scenario.world.domain
    if dom is not None and dom.z_range is not None:
        return float(dom.z_range[0])
    return 0.0


def _tight_reference(
    scenario: Scenario, reference: dict[str, Any], scale_z: float
) -> dict[str, Any]:
    """The reference box (scenario form) with its vertical edge tightened to the agents.

    reference: the scenario's reference box (:func:`service.resume.reference_box_document`);
    scale_z: the pose's vertical scale S_z, 1 (the landed box's edge S_z x edge must stay a
    valid length).  Returns a copy; the scenario's own box when it is as tight already.
    """
    ref = copy.deepcopy(reference)
    local_z = scenario.positions[:, 2] - float(scenario.start.center[2])
    half = float(np.max(np.abs(local_z)))
    edge = max(2.0 * half, MIN_BOX_EDGE_M * max(1.0, 1.0 / scale_z))
    if edge < float(scenario.start.size[2]):
        ref["size"] = [float(ref["size"][0]), float(ref["size"][1]), edge]
    return ref


def _pose_at_z(pose: BoxPose, z_m: float) -> BoxPose:
    """``pose`` with its centre's z replaced by z_m, m (x, y, yaw and scale kept exactly)."""
    return BoxPose((pose.center[0], pose.center[1], z_m), pose.yaw_rad, pose.scale)


def landing_geometry(
    plan_or_doc: PlanLike, t_h_s: float, *, clearance_m: float | None = None
) -> LandingGeometry:
    """Where a landing after a stop at t_h_s goes (see the module doc for the rule).

    plan_or_doc: the aborted plan (or its document); t_h_s: the stop's switching time, s since
    the map's start (at or after the map's end: the plan's final pose); clearance_m: how far
    above the floor the lowest agent ends, m (None: radius + tracking budget).  Raises
    ScenarioError naming ``dim`` for a 2-D plan, ``clearance_m`` for a negative or non-finite
    clearance, ``t_h`` when the swarm already rests at or below the landing altitude (within
    :data:`service.scenario.MIN_PHASE_MOTION_M`).
    """
    scenario, m = _parts(plan_or_doc)
    if scenario.dim != 3:
        raise ScenarioError(
            Reason(
                "dim",
                f"is {scenario.dim}: only a 3-D fleet lands after an abort",
                "a 2-D fleet holds at the stop's rest pose",
            )
        )
    clearance = scenario.inflation_m if clearance_m is None else float(clearance_m)
    if not (math.isfinite(clearance) and clearance >= 0.0):
        raise ScenarioError(
            Reason("clearance_m", f"must be a finite length >= 0 m, got {clearance_m!r}")
        )
    end = mission_end(plan_or_doc, None if t_h_s >= m.duration_s else t_h_s)
    rest = end.pose
    s_z = float(rest.scale[2])
    ref = _tight_reference(scenario, end.reference, s_z)
    floor = _floor_m(scenario)
    local_z = scenario.positions[:, 2] - float(scenario.start.center[2])
    min_local = float(np.min(local_z))
    centre_z = floor + clearance + s_z * float(ref["size"][2]) / 2.0  # lower face at the clearance
    provisional = build_map(
        3,
        [rest, _pose_at_z(rest, centre_z)],
        [1.0],
        [scenario.profile],
        reference=scenario.reference_pose,
    )
    margin = ROUNDING_FACTOR * rounding_error_m(scenario, provisional, scenario.stats)
    landed = _pose_at_z(rest, centre_z + margin)
    lowest_rest = float(rest.center[2]) + s_z * min_local
    if float(rest.center[2]) - float(landed.center[2]) < MIN_PHASE_MOTION_M:
        raise ScenarioError(
            Reason(
                "t_h",
                f"after the stop at t_h = {t_h_s!r} s the swarm rests with its lowest agent at "
                f"z = {lowest_rest:.6g} m, at or below the landing altitude "
                f"({floor:.6g} m floor + {clearance:.6g} m clearance): it is already down",
                "hold at the rest pose (there is nothing to land)",
            )
        )
    return LandingGeometry(
        rest=rest,
        landed=landed,
        reference=ref,
        floor_m=floor,
        clearance_m=clearance,
        lowest_rest_z_m=lowest_rest,
        lowest_landed_z_m=float(landed.center[2]) + s_z * min_local,
    )


def landing_plan(
    plan_or_doc: PlanLike,
    t_h_s: float,
    *,
    clearance_m: float | None = None,
    caps: ScenarioCaps = DEFAULT_CAPS,
) -> Plan:
    """The certified vertical landing after an abort's stop at t_h_s (3-D), at minimum time.

    plan_or_doc: the aborted plan (or its document); t_h_s: the stop's switching time, s since
    the map's start (a plan already finished: any t_h_s at or after its end); clearance_m: how
    far above the floor (the domain's lower z bound, or 0 m) the lowest agent ends, m (None: the
    agent radius + the tracking budget); caps: the largest scenario accepted.

    Returns the plan of an ordinary chained scenario: its start is the rest pose
    (``{"pose": rest, "reference": <the reference box tightened vertically>}``, keeping
    ``from_mission``), its route one phase :data:`LANDING_PHASE` ``move_to [cx, cy, z_land]``
    with no duration (minimum time), its goal box the landed box (centre m, size m, yaw deg), so
    the goal check holds exactly; planned with brakes.  Its first pose is exactly the rest pose;
    its final pose differs only in the centre's z.  **Check ``certificate.ok``**: a descent that
    is not certifiable (an obstacle below, the domain, the thrust limits) is returned with the
    certificate's reasons, and the caller holds at the rest pose.

    Raises ScenarioError naming ``dim`` (a 2-D fleet holds), ``clearance_m``, or ``t_h`` (the
    swarm is already down, or the landed box meets an obstacle or leaves the domain: the
    scenario's own check of the goal box, its reasons quoted).
    """
    g = landing_geometry(plan_or_doc, t_h_s, clearance_m=clearance_m)
    scenario, _ = _parts(plan_or_doc)
    doc = copy.deepcopy(scenario.document)
    start: dict[str, Any] = {"pose": g.rest.to_dict(), "reference": g.reference}
    if "from_mission" in doc["start"]:
        start["from_mission"] = doc["start"]["from_mission"]
    doc["start"] = start
    doc["route"] = [{"name": LANDING_PHASE, "move_to": list(g.landed.center)}]
    size = [s * float(e) for s, e in zip(g.landed.scale, g.reference["size"], strict=True)]
    doc["goal"] = {
        "center": list(g.landed.center),
        "size": size,
        "yaw_deg": math.degrees(g.landed.yaw_rad),
    }
    try:
        landing = load_scenario(doc, caps=caps)
    except ScenarioError as e:
        goal = [r for r in e.reasons if r.field == "goal"]
        if not goal:
            raise
        raise ScenarioError(
            [
                Reason(
                    "t_h",
                    f"the landed box after the stop at t_h = {t_h_s!r} s (centre "
                    f"{list(g.landed.center)} m): {r.message}",
                    "hold at the rest pose: there is no certified landing straight below it",
                )
                for r in goal
            ]
        ) from None
    return plan(landing, brakes=True)
