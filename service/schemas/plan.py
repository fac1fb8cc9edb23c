"""The plan document's schema: strict pydantic models of what ``fleet plan`` writes and the server
stores, serves and publishes.

A plan document is built from a :class:`service.planner.Plan` in one place,
:func:`service.pipeline.plan_document_of`, and parsed back in one place,
:func:`parse_plan_document` (which :func:`service.pipeline.load_plan_document` and the mission
store call).  Readers use the model's attributes, never string keys.

The JSON form (:meth:`PlanDocument.to_json_dict`) holds exactly the keys that were given (read
from a file, or set by the conversion), so a plan file read and written again is unchanged: a
2-D phase has ``peak_force_N`` and no thrust keys, a 3-D phase the reverse, the scenario omits
what its file omitted, and ``route_planner`` is there only when the route was searched.  A
certificate figure that is not finite (or does not apply) is ``null``, never dropped.

Strict mode refuses ``false`` for a number and ``"1"`` for a float; ``extra="forbid"`` refuses
unknown keys; NaN and infinities are refused (JSON cannot carry them).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from firmware_sim.motion_map import MAP_FORMAT, MAP_FORMAT_VERSION
from service.errors import PlanFileError, Reason
from service.schemas.scenario import ScenarioModel

__all__ = [
    "PLAN_FORMAT",
    "PLAN_VERSION",
    "BoxPoseDoc",
    "CertificateDoc",
    "MapPhaseDoc",
    "MapReferenceDoc",
    "MotionMapDoc",
    "PhaseFiguresDoc",
    "PlanAgents",
    "PlanDocument",
    "PlanPhase",
    "RouteShape",
    "RouteSummary",
    "ViolationDoc",
    "parse_plan_document",
]

PLAN_FORMAT = "continuum-fleet/plan"
"""The ``format`` tag of plan documents."""
PLAN_VERSION = 1
"""Plan document layout version."""

MAX_LISTED_REASONS = 50
"""Most schema reasons listed one by one when a plan file is refused; the rest are counted."""

_FIX = "pass a file written by `fleet plan` (or plan the scenario again)"

Figure = float | None
"""A certificate figure: a number, or null where it is not finite or does not apply."""


class _Wire(BaseModel):
    model_config = ConfigDict(
        strict=True,
        extra="forbid",
        allow_inf_nan=False,
        frozen=True,
        validate_by_alias=True,
        validate_by_name=False,
        serialize_by_alias=True,
    )


# -- the motion map's wire dictionary (firmware_sim.motion_map.MotionMap.to_dict) -------------


class BoxPoseDoc(_Wire):
    """A pose of the containment box."""

    center: list[float] = Field(description="Box centre, m, length dim.")
    yaw_rad: float = Field(description="Yaw about the up axis, rad.")
    scale: list[float] = Field(description="Per-axis scale of the start box, 1, length dim.")


class MapReferenceDoc(_Wire):
    """The reference box pose: the start box's centre Xbar and yaw psi0."""

    center: list[float] = Field(description="Xbar, the start box's centre, m, length dim.")
    yaw_rad: float = Field(description="psi0, the start box's yaw, rad.")


MapProfileName = Literal["cycloid", "min_jerk", "hermite5"]
"""A map phase's profile: a scenario's (``ProfileName``), or ``hermite5`` with its rates."""


class MapPhaseDoc(_Wire):
    """One phase of the map: the box moves from ``from`` to ``to`` through a timing profile."""

    t0_s: float = Field(description="Phase start, s since the map's t = 0.")
    duration_s: float = Field(description="Phase duration T, s, > 0.")
    profile: MapProfileName = Field(description="Timing profile name.")
    from_: BoxPoseDoc = Field(alias="from", description="Box pose at t0_s.")
    to: BoxPoseDoc = Field(description="Box pose at t0_s + duration_s.")
    brake_s2: float = Field(
        0.0,
        ge=0.0,
        description="Map version 2 only: the largest certified path deceleration of a stop in "
        "this phase, 1/s^2 (0: no brake certified, a stop finishes the phase).",
    )
    control: list[BoxPoseDoc] | None = Field(
        None,
        min_length=3,
        max_length=3,
        description="Map version 5 only: the inner control poses P1, P2, P3 of a curved phase "
        "(the pose follows the quartic Bezier curve from ``from`` through them to ``to``; a "
        "blended route's corners).",
    )
    rates: list[float] | None = Field(
        None,
        min_length=4,
        max_length=4,
        description="Map version 5, profile ``hermite5`` only: s'(0), s''(0), s'(1), s''(1), "
        "the progress's derivatives in tau at both ends (a phase entered or left moving).",
    )


class MotionMapDoc(_Wire):
    """What agents receive: x_i(t) = Q(t) X_i + D(t) as box poses per phase (independent of N).

    Its contiguity and pose rules are checked where it becomes a
    :class:`firmware_sim.motion_map.MotionMap` (:meth:`MotionMap.from_dict`).
    """

    format: Literal["continuum-fleet/motion-map"] = Field(description="Always " + MAP_FORMAT)
    version: Literal[1, 2, 3, 4, 5] = Field(
        description="Map layout version: 1, or 2 when a phase carries a brake (``brake_s2``), or "
        "3 when the map starts away from its reference pose (``start``; every phase then carries "
        "``brake_s2``), or 4 when the map ends with a landing (``end``; ``start`` optional, every "
        "phase carries ``brake_s2``), or 5 when the map flies through its corners (phases with "
        "``control`` or ``rates``; otherwise as 4)."
    )
    dim: Literal[2, 3] = Field(description="Spatial dimension.")
    reference: MapReferenceDoc = Field(description="The reference box pose.")
    start: BoxPoseDoc | None = Field(
        None,
        description="Map versions 3 and 4 only: the first pose (phases[0].from), where the fleet "
        "is when the map starts (a chained mission, a resume after a stop, or a take-off from the "
        "ground).",
    )
    end: Literal["hold", "land"] | None = Field(
        None,
        description="Map version 4 only: what happens after the last phase, ``land`` (each "
        "vehicle's autopilot lands from the map's final pose, a certified descent to just above "
        "the ground); absent: ``hold`` the final pose.",
    )
    phases: list[MapPhaseDoc] = Field(description="The phases in time order, contiguous.")

    def to_wire(self) -> dict[str, Any]:
        """The wire dictionary (:meth:`firmware_sim.motion_map.MotionMap.from_dict` reads it)."""
        return self.model_dump(mode="json", exclude_unset=True)


assert MAP_FORMAT == "continuum-fleet/motion-map" and MAP_FORMAT_VERSION == 1, (
    "MotionMapDoc's format and version literals must follow firmware_sim.motion_map"
)


# -- the certificate (service.certificate.Certificate.to_dict) --------------------------------


class ViolationDoc(_Wire):
    """One constraint violated (a sample breaks it) or not proven (within the proof's slack)."""

    constraint: str = Field(
        description="Which: separation, max_separation, fold, force, max_thrust, min_thrust, "
        "tilt, speed_xy, speed_up, speed_down, acc_xy, obstacle, domain, goal, consistency, "
        "finite, ..."
    )
    status: Literal["violated", "unproven"] = Field(description="``violated`` or ``unproven``.")
    value: Figure = Field(description="The worst value found, unit of the constraint (m, N, 1).")
    limit: Figure = Field(description="The limit it is compared with, same unit.")
    t_s: Figure = Field(description="When, s since the map's start.")
    phase: int | None = Field(description="Index of the phase, or null.")
    binding: str = Field(description="What binds it (agent, pair, obstacle).")
    fix: str = Field(description="A suggested fix.")


class PhaseFiguresDoc(_Wire):
    """Per-phase actuator figures, each a proven bound."""

    index: int = Field(description="Phase index.")
    peak_force_N: Figure = Field(description="2-D: largest force over the phase and swarm, N.")
    peak_thrust_N: Figure = Field(description="3-D: largest thrust, N.")
    min_thrust_N: Figure = Field(description="3-D: proven lower bound of the thrust, N.")
    max_tilt_deg: Figure = Field(description="3-D: largest thrust tilt from vertical, deg.")
    binding_agent: int = Field(description="Index of the agent with the peak.")
    peak_t_s: Figure = Field(description="When the peak occurs, s.")


class CertificateDoc(_Wire):
    """What was proven about the plan for all t in [0, T] (docs/certificate.md): worst values,
    when they occur and what binds them.  Figures are null where they do not apply (force in
    3-D, thrust in 2-D, clearances without obstacles or domain) or are not finite."""

    ok: bool = Field(description="Every constraint proven.")
    method: str = Field(description="How it was proven, in words.")
    min_det_Q: Figure = Field(description="Smallest det Q(t), 1 (> 0: no fold).")
    min_det_Q_t_s: Figure = Field(description="When, s.")
    min_sigma_Q: Figure = Field(description="Smallest singular value of Q(t), 1.")
    min_separation_m: Figure = Field(description="Proven smallest distance between agents, m.")
    min_separation_t_s: Figure = Field(description="When, s.")
    closest_pair: list[int] | None = Field(description="The two agents' indices.")
    max_separation_m: Figure = Field(description="Largest distance between agents, m.")
    max_separation_t_s: Figure = Field(description="When, s.")
    max_force_N: Figure = Field(description="2-D: largest force, N.")
    max_force_t_s: Figure = Field(description="When, s.")
    max_force_agent: int | None = Field(description="The agent with the largest force or thrust.")
    max_thrust_N: Figure = Field(description="3-D: largest thrust, N.")
    min_thrust_N: Figure = Field(description="3-D: proven lower bound of the thrust, N.")
    max_thrust_t_s: Figure = Field(description="When the largest thrust occurs, s.")
    min_thrust_t_s: Figure = Field(description="When the smallest thrust occurs, s.")
    max_tilt_deg: Figure = Field(description="3-D: largest thrust tilt from vertical, deg.")
    max_tilt_t_s: Figure = Field(description="When, s.")
    min_obstacle_clearance_m: Figure = Field(description="Smallest obstacle clearance, m.")
    min_obstacle_clearance_t_s: Figure = Field(description="When, s.")
    closest_obstacle: str | None = Field(description="The obstacle's name.")
    min_domain_clearance_m: Figure = Field(description="Smallest clearance to the domain, m.")
    min_domain_clearance_t_s: Figure = Field(description="When, s.")
    goal_error_m: Figure = Field(description="How far the final pose is outside the goal, m.")
    evaluations: int = Field(description="Samples the proofs used, count.")
    phases: list[PhaseFiguresDoc] = Field(description="Per-phase actuator figures.")
    violations: list[ViolationDoc] = Field(description="Empty when ok.")
    max_speed_xy_mps: Figure = Field(
        None,
        description="Proven largest horizontal speed, m/s (only with limits.max_speed_xy_mps).",
    )
    max_speed_up_mps: Figure = Field(
        None, description="Proven largest climb rate, m/s (only with limits.max_speed_up_mps)."
    )
    max_speed_down_mps: Figure = Field(
        None, description="Proven largest descent rate, m/s (only with limits.max_speed_down_mps)."
    )
    max_acc_xy_mps2: Figure = Field(
        None,
        description="Proven largest horizontal acceleration, m/s^2 (only with "
        "limits.max_acc_xy_mps2).",
    )


# -- the plan document ------------------------------------------------------------------------


class PlanPhase(_Wire):
    """One phase's timing and actuator peak, as ``fleet plan`` tabulates it."""

    index: int = Field(description="Phase index, from 0.")
    name: str = Field(description="The route phase's label.")
    t0_s: float = Field(description="Phase start, s since the map's t = 0.")
    duration_s: float = Field(description="Phase duration T, s.")
    profile: MapProfileName = Field(description="Timing profile name.")
    timing: Literal["given", "minimum", "blended"] = Field(
        description="``given`` (the scenario's duration), ``minimum`` (the shortest allowed) or "
        "``blended`` (a piece of the route flown through its corners at minimum time)."
    )
    min_duration_s: float = Field(description="Shortest duration the actuators allow, s.")
    peak_force_N: Figure = Field(None, description="2-D only: largest force, N.")
    peak_thrust_N: Figure = Field(None, description="3-D only: largest thrust, N.")
    min_thrust_N: Figure = Field(None, description="3-D only: proven lower bound of thrust, N.")
    max_tilt_deg: Figure = Field(None, description="3-D only: largest thrust tilt, deg.")
    binding_agent: int = Field(description="Index of the agent with the peak.")
    peak_t_s: Figure = Field(description="When the peak occurs, s.")


class PlanAgents(_Wire):
    """The swarm's figures."""

    count: int = Field(description="Number of agents N.")
    radius_m: float = Field(description="Agent body radius, m.")
    mass_kg: float = Field(description="Agent mass, kg.")
    min_spacing_m: Figure = Field(
        description="Smallest distance between reference positions, m; null with one agent."
    )
    hull_vertices: list[int] = Field(
        description="Indices of the agents at the reference configuration's extreme points."
    )


class RouteShape(_Wire):
    """A travelling shape of the box relative to the start box."""

    scale: list[float] = Field(description="Per-axis scale, 1, length dim.")
    yaw_deg: float = Field(description="Yaw, deg.")


class RouteSummary(_Wire):
    """How the route planner found the route (present only when it searched one)."""

    automatic: Literal[True] = Field(description="Always true: the route was searched.")
    shape: RouteShape = Field(description="The travelling shape (the most deformed one).")
    shapes: list[RouteShape] = Field(description="The shapes in the order the route takes them.")
    min_time_s: float = Field(description="Total of the phases' minimum durations, s.")
    candidates_tried: int = Field(description="Shapes searched, count.")
    candidates_with_route: int = Field(description="Of those, how many had a route, count.")
    hand_made_total_s: float | None = Field(
        None,
        description="``fleet plan --auto`` on a scenario with a route: the hand-made route's "
        "total time, s (absent otherwise).",
    )


class PhaseStopDoc(_Wire):
    """Stop figures of one phase (every stop whose t_h lies in it): see docs/certificate.md,
    "Certified stop"."""

    index: int = Field(description="Phase index k.")
    brake_s2: float = Field(
        description="beta, the map's brake rate for the phase, 1/s^2 (0: its stops finish it)."
    )
    proven: bool = Field(description="Every brake with |s''| <= beta is within the limits.")
    max_path_rate_per_s: float = Field(description="R_k, the phase's largest path rate, 1/s.")
    finish_from_tau: float = Field(
        description="A lower bound of the earliest tau_h from which a stop finishes the phase, 1."
    )
    worst_stop_time_s: float = Field(description="A proven bound of the time to rest, s.")
    worst_stop_distance_m: float = Field(
        description="A proven bound of the path length any agent travels to rest, m."
    )


class StopDoc(_Wire):
    """What is proven about a stop (pause, abort, expiry) from any instant of the plan."""

    ok: bool = Field(description="Every phase's brake is proven.")
    worst_stop_time_s: float = Field(description="Longest time from t_h to rest, s (bound).")
    worst_stop_time_phase: int = Field(description="The phase where it occurs.")
    worst_stop_distance_m: float = Field(
        description="Longest path travelled by any agent from t_h to rest, m (bound)."
    )
    worst_stop_distance_phase: int = Field(description="The phase where it occurs.")
    evaluations: int = Field(description="Samples the proofs evaluated.")
    phases: list[PhaseStopDoc] = Field(description="Per-phase figures.")


class LeadersDoc(_Wire):
    """A ``"mode": "leaders"`` plan's leaders and the proven bound on a follower's setpoint
    error (docs/leaders.md)."""

    agents: list[int] = Field(description="The leaders' indices into the scenario's agents.")
    references: list[list[float]] = Field(description="The leaders' reference positions, m.")
    stream_period_s: float = Field(description="How often each leader streams its state, s.")
    latency_s: float = Field(description="The stream's latency bound, s.")
    horizon_s: float = Field(description="H: the oldest state a follower extrapolates, s.")
    amplification: float = Field(
        description="max_i sum_k |alpha_ik| over every follower and leader set it may use."
    )
    accel_bound_mps2: float = Field(description="A: every leader's acceleration bound, m/s^2.")
    accel_bound_source: str = Field(description="Which proven bound A is.")
    extrapolation_m: float = Field(description="A H^2: one extrapolated state's error bound, m.")
    tracking_error_m: float = Field(description="The agents' own tracking budget, m.")
    follower_budget_m: float = Field(
        description="The budget the certificate was proven with: tracking_error_m + "
        "amplification x extrapolation_m, m."
    )


class PlanDocument(_Wire):
    """A certified plan: the motion map agents fly, the scenario it was planned for, and what
    the certificate proves about it.  ``fleet plan -o`` writes it; ``GET
    /missions/{id}/plan`` serves it."""

    format: Literal["continuum-fleet/plan"] = Field(description="Always " + PLAN_FORMAT)
    version: Literal[1] = Field(description="Plan document layout version.")
    name: str = Field(description="The scenario's name.")
    dim: Literal[2, 3] = Field(description="Spatial dimension.")
    duration_s: float = Field(description="Total duration T of the map, s.")
    phases: list[PlanPhase] = Field(description="Per phase: timing and actuator peak.")
    motion_map: MotionMapDoc = Field(description="What agents receive.")
    scenario: ScenarioModel = Field(
        description="The validated scenario (agents' reference positions are regenerated from "
        "it; see docs/scenario.md)."
    )
    agents: PlanAgents = Field(description="The swarm's figures.")
    certificate: CertificateDoc = Field(description="The safety certificate.")
    route_planner: RouteSummary | None = Field(
        None, description="Present when the route planner searched the route."
    )
    stop: StopDoc | None = Field(
        None, description="The certified stop from any instant (plans made with brakes)."
    )
    leaders: LeadersDoc | None = Field(
        None, description='Leaders mode (scenario "mode": "leaders"): who leads, the bound.'
    )

    def to_json_dict(self) -> dict[str, Any]:
        """The JSON form: exactly the keys given (module doc), numbers as floats and ints."""
        return self.model_dump(mode="json", exclude_unset=True)

    def to_json(self, *, indent: int | None = None) -> str:
        """The JSON text of :meth:`to_json_dict` (indent: spaces per level, None for compact)."""
        return self.model_dump_json(exclude_unset=True, indent=indent)


assert PLAN_FORMAT == "continuum-fleet/plan" and PLAN_VERSION == 1, (
    "PlanDocument's format and version literals must follow PLAN_FORMAT and PLAN_VERSION"
)


def _field(loc: tuple[Any, ...]) -> str:
    """A pydantic error location as a dotted path with indices: ``phases[3].to.scale``."""
    out = ""
    for part in loc:
        if isinstance(part, str) and part.startswith("function-"):
            continue  # a validator's frame, not a key
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "plan"


def parse_plan_document(data: Any) -> PlanDocument:
    """Validate a decoded plan document (JSON object) into the model.

    Raises :class:`service.errors.PlanFileError` with one reason per problem, each naming the
    field's path (``certificate.min_det_Q``, ``motion_map.phases[2].to.scale``).
    """
    if isinstance(data, PlanDocument):
        return data
    if not isinstance(data, dict):
        raise PlanFileError(Reason("plan", "a plan must be a JSON object", _FIX))
    if data.get("format") != PLAN_FORMAT:
        raise PlanFileError(
            Reason("format", f"expected {PLAN_FORMAT!r}, got {data.get('format')!r}", _FIX)
        )
    try:
        return PlanDocument.model_validate(data)
    except ValidationError as e:
        errors = e.errors(include_url=False)
        reasons = []
        if len(errors) > MAX_LISTED_REASONS:
            reasons.append(
                Reason(
                    "plan",
                    f"{len(errors) - MAX_LISTED_REASONS} more problems like those below are "
                    "not listed",
                    _FIX,
                )
            )
        for err in errors[:MAX_LISTED_REASONS]:
            msg = "unknown key (a typo?)" if err["type"] == "extra_forbidden" else err["msg"]
            reasons.append(Reason(_field(tuple(err["loc"])), msg, _FIX))
        raise PlanFileError(reasons) from None
