"""The planning pipeline as the CLI and the server use it: bytes or dicts in, documents out.

A *plan document* is the JSON object ``fleet plan`` writes and the server stores:

- ``format`` (``continuum-fleet/plan``), ``version``, ``name``, ``dim``, ``duration_s``;
- ``phases``: per phase ``index``, ``name``, ``t0_s``, ``duration_s``, ``profile``, ``timing``
  (``given`` or ``minimum``), ``min_duration_s``, ``peak_force_N`` (2-D) or ``peak_thrust_N`` and
  ``min_thrust_N`` (3-D), ``binding_agent``;
- ``motion_map``: what agents receive (:meth:`firmware_sim.motion_map.MotionMap.to_dict`);
- ``scenario``: the validated scenario (agents' reference positions are regenerated from it);
- ``agents``: ``count``, ``radius_m``, ``mass_kg``, ``min_spacing_m``, ``hull_vertices``;
- ``certificate``: see :class:`service.certificate.Certificate`;
- ``route_planner`` (only when the route was searched): the search's summary.

Its schema is :class:`service.schemas.plan.PlanDocument`.  This module converts in one place:
:func:`plan_document_of` builds it from a :class:`~service.planner.Plan`, and
:func:`load_plan_document` parses a plan file through it (``parse_plan_document``) into value
objects.  :func:`plan_to_document` and :func:`plan_document` give its JSON form, what
``fleet plan -o`` writes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import MapFormatError, MotionMap
from service.certificate import Certificate, certify
from service.errors import PlanFileError, Reason, RequestError, ScenarioError, UnsafePlanError
from service.leader_mode import certify_with_leaders
from service.planner import Plan, plan
from service.scenario import (
    DEFAULT_CAPS,
    MAX_SCENARIO_BYTES,
    MissionResolver,
    Scenario,
    ScenarioCaps,
    load_scenario,
    parse_scenario_bytes,
)
from service.schemas.plan import (
    PLAN_FORMAT,
    PLAN_VERSION,
    CertificateDoc,
    LeadersDoc,
    MotionMapDoc,
    PlanAgents,
    PlanDocument,
    PlanPhase,
    RouteShape,
    RouteSummary,
    parse_plan_document,
)
from service.schemas.scenario import COORDINATE_MAX_M, RANGES, ScenarioModel
from service.stop_certificate import stop_figures, with_stop_proof

__all__ = [
    "MAX_SAMPLE_VALUES",
    "MAX_SCENARIO_BYTES",
    "PLAN_FORMAT",
    "PLAN_VERSION",
    "LoadedPlan",
    "PlanDocument",
    "ScenarioCaps",
    "certificate_document",
    "certify_document",
    "deadline",
    "load_plan_document",
    "parse_scenario_bytes",
    "plan_document",
    "plan_document_of",
    "plan_scenario",
    "plan_to_document",
    "safe_plan_document",
    "sample_plan",
]
MAX_SAMPLE_VALUES = 50_000_000
"""Largest samples x agents x dim a sampling request may produce (about 1.2 GB of float64)."""

PLAN_DURATION_RANGE_S = (1e-15, 1e15)
"""Phase durations a plan file may hold, s: wider than a scenario's given durations (the planner's
minimum times can be shorter or longer), narrow enough that 1/T^3 and T^3 stay finite."""

PLAN_SCALE_RANGE = (1e-12, 1e12)
"""Box scales a plan file may hold, 1: wider than a route phase's (the route planner's candidate
shapes may contract further), narrow enough that det Q and 1/det Q stay finite."""

PLAN_YAW_MAX_DEG = 7200.0
"""Largest |yaw| a plan file may hold, deg: twice a scenario's (the route planner turns the box
by up to a quarter turn from the start's yaw)."""

MAX_PLAN_PHASES = 10_000
"""Most phases a plan file may hold (a hand route has at most the scenario caps' phases; a
searched one a few per obstacle vertex it passes)."""


def deadline(budget_s: float, clock: Callable[[], float] = time.monotonic) -> Callable[[], bool]:
    """A route-search budget: a callable that turns True ``budget_s`` seconds from now."""
    end = clock() + budget_s
    return lambda: clock() > end


def plan_scenario(
    raw: dict[str, Any],
    *,
    expired: Callable[[], bool] | None = None,
    auto_route: bool = False,
    caps: ScenarioCaps = DEFAULT_CAPS,
    resolve_mission: MissionResolver | None = None,
    blend: bool = False,
) -> Plan:
    """Validate, plan and certify; returns the :class:`~service.planner.Plan` (safe or not).

    expired: the route search's budget (see :func:`deadline`); auto_route: ignore a hand-made
    route and search one; caps: the largest scenario accepted; resolve_mission: where a chained
    scenario's ``start.from_mission`` left the fleet (:func:`service.resume.mission_end` of the
    stored plan).  Raises ScenarioError for a malformed scenario, NoRouteError when no route can
    be found.  blend: fly the route through its corners (:func:`service.planner.plan`).
    """
    sc = load_scenario(raw, caps=caps, ignore_route=auto_route, resolve_mission=resolve_mission)
    return plan(sc, expired=expired or (lambda: False), brakes=True, blend=blend)


def certificate_document(cert: Certificate) -> CertificateDoc:
    """The certificate's wire model (infinities become null, as :meth:`Certificate.to_dict`)."""
    return CertificateDoc.model_validate(cert.to_dict())


def plan_document_of(p: Plan) -> PlanDocument:
    """The plan document (module doc) of a plan: the one conversion from a Plan.

    Validated by the model like a file read back (a planner figure that JSON cannot carry is
    refused here, not written).
    """
    cert = certificate_document(p.certificate)
    phases = []
    for k, (ph, info, fig) in enumerate(
        zip(p.motion_map.phases, p.phases, cert.phases, strict=True)
    ):
        entry: dict[str, Any] = {
            "index": k,
            "name": info.name,
            "t0_s": ph.t0_s,
            "duration_s": ph.duration_s,
            "profile": ph.profile,
            "timing": info.timing,
            "min_duration_s": info.min_duration_s,
        }
        # a 2-D phase carries its force, a 3-D one its thrust and tilt (the others are absent)
        if p.scenario.dim == 2:
            entry["peak_force_N"] = fig.peak_force_N
        else:
            entry["peak_thrust_N"] = fig.peak_thrust_N
            entry["min_thrust_N"] = fig.min_thrust_N
            entry["max_tilt_deg"] = fig.max_tilt_deg
        entry["binding_agent"] = fig.binding_agent
        entry["peak_t_s"] = fig.peak_t_s
        phases.append(PlanPhase.model_validate(entry))
    doc: dict[str, Any] = {
        "format": PLAN_FORMAT,
        "version": PLAN_VERSION,
        "name": p.scenario.name,
        "dim": p.scenario.dim,
        "duration_s": p.motion_map.duration_s,
        "phases": phases,
        "motion_map": MotionMapDoc.model_validate(p.motion_map.to_dict()),
        # validated from its document, so the keys the document omits stay omitted
        "scenario": ScenarioModel.model_validate(p.scenario.document),
        "agents": PlanAgents(
            count=p.stats.count,
            radius_m=p.scenario.radius_m,
            mass_kg=p.scenario.mass_kg,
            min_spacing_m=p.stats.min_spacing_m if math.isfinite(p.stats.min_spacing_m) else None,
            hull_vertices=[int(i) for i in p.stats.hull],
        ),
        "certificate": cert,
    }
    if p.route_search is not None:
        doc["route_planner"] = _route_summary(p)
    if p.stop is not None:
        doc["stop"] = p.stop.to_dict()
    if p.leaders is not None:
        doc["leaders"] = p.leaders.to_dict()
    return PlanDocument.model_validate(doc)


def plan_to_document(p: Plan) -> dict[str, Any]:
    """The JSON form of :func:`plan_document_of` (what ``fleet plan -o`` writes)."""
    return plan_document_of(p).to_json_dict()


def _route_summary(p: Plan) -> RouteSummary:
    rs = p.route_search
    assert rs is not None
    return RouteSummary(
        automatic=True,
        shape=RouteShape(scale=list(rs.shape.scale), yaw_deg=math.degrees(rs.shape.yaw_rad)),
        shapes=[
            RouteShape(scale=list(s.scale), yaw_deg=math.degrees(s.yaw_rad)) for s in rs.shapes
        ],
        min_time_s=rs.min_time_s,
        candidates_tried=rs.candidates_tried,
        candidates_with_route=rs.candidates_with_route,
    )


def unsafe_reasons(cert: Certificate) -> list[Reason]:
    """One reason per violation of a certificate."""
    return [Reason(f"certificate.{v.constraint}", v.message(), v.fix) for v in cert.violations]


def safe_plan_document(
    raw: dict[str, Any],
    *,
    expired: Callable[[], bool] | None = None,
    caps: ScenarioCaps = DEFAULT_CAPS,
    resolve_mission: MissionResolver | None = None,
) -> PlanDocument:
    """Validate, plan and certify; the plan document of a safe plan.

    expired: the route search's budget (see :func:`deadline`); caps: the largest scenario
    accepted; resolve_mission: as for :func:`plan_scenario`.  Raises ScenarioError (malformed,
    or no route) or UnsafePlanError (the certificate lists violations).
    """
    p = plan_scenario(raw, expired=expired, caps=caps, resolve_mission=resolve_mission)
    if not p.certificate.ok:
        raise UnsafePlanError(unsafe_reasons(p.certificate))
    return plan_document_of(p)


def plan_document(
    raw: dict[str, Any],
    *,
    expired: Callable[[], bool] | None = None,
    caps: ScenarioCaps = DEFAULT_CAPS,
) -> dict[str, Any]:
    """The JSON form of :func:`safe_plan_document` (same arguments and errors)."""
    return safe_plan_document(raw, expired=expired, caps=caps).to_json_dict()


@dataclass(frozen=True, eq=False)
class LoadedPlan:
    """A plan document parsed back into value objects."""

    document: PlanDocument
    """The document as read."""
    motion_map: MotionMap
    """The map it carries."""
    scenario: Scenario
    """Its scenario, validated again."""

    @property
    def reference_positions(self) -> np.ndarray:
        """X_i, m, shape (N, dim)."""
        return self.scenario.positions


def load_plan_document(doc: Any) -> LoadedPlan:
    """Parse a plan document (a decoded JSON object, or the model) into value objects.

    Raises PlanFileError naming what is wrong: the schema's field path, the map's rules, the
    scenario's (``scenario.<field>``), or a number outside what a plan may hold.
    """
    model = parse_plan_document(doc)
    try:
        m = MotionMap.from_dict(model.motion_map.to_wire())
    except MapFormatError as e:
        raise PlanFileError(Reason("motion_map", str(e))) from None
    try:
        sc = load_scenario(model.scenario.model_dump(mode="json", exclude_unset=True))
    except ScenarioError as e:
        raise PlanFileError(
            [Reason(f"scenario.{r.field}", r.message, r.fix) for r in e.reasons]
        ) from None
    if m.dim != sc.dim:
        raise PlanFileError(Reason("motion_map.dim", "differs from scenario.dim"))
    reasons = _map_range_reasons(m)
    if reasons:
        raise PlanFileError(reasons)
    return LoadedPlan(model, m, sc)


def _map_range_reasons(m: MotionMap) -> list[Reason]:
    """A hand-edited map's numbers outside the ranges its scenario's are held to (so that
    re-certifying or sampling it cannot overflow); the first offending phase is named."""
    if len(m.phases) > MAX_PLAN_PHASES:
        return [
            Reason(
                "motion_map.phases",
                f"{len(m.phases)} phases, more than the {MAX_PLAN_PHASES} a plan may hold",
                "plan it again with `fleet plan`",
            )
        ]
    lo_t, hi_t = PLAN_DURATION_RANGE_S
    yaw_max = math.radians(PLAN_YAW_MAX_DEG)
    scale_lo, scale_hi = PLAN_SCALE_RANGE
    for k, ph in enumerate(m.phases):
        field = f"motion_map.phases[{k}]"
        if not lo_t <= ph.duration_s <= hi_t:
            return [
                Reason(
                    f"{field}.duration_s",
                    f"{ph.duration_s!r} s is outside [{lo_t:g}, {hi_t:g}] s",
                    "plan it again with `fleet plan`",
                )
            ]
        pose = ph.end
        if max(abs(c) for c in pose.center) > COORDINATE_MAX_M:
            return [
                Reason(
                    f"{field}.to.center",
                    f"{list(pose.center)} m lies beyond +-{COORDINATE_MAX_M:g} m",
                    RANGES["coordinate"].fix,
                )
            ]
        if abs(pose.yaw_rad) > yaw_max:
            return [
                Reason(
                    f"{field}.to.yaw_rad",
                    f"{pose.yaw_rad!r} rad is beyond +-{yaw_max:.6g} rad",
                    "plan it again with `fleet plan`",
                )
            ]
        if not all(scale_lo <= s <= scale_hi for s in pose.scale):
            return [
                Reason(
                    f"{field}.to.scale",
                    f"{list(pose.scale)} is outside [{scale_lo:g}, {scale_hi:g}]",
                    "plan it again with `fleet plan`",
                )
            ]
    return []


def certify_document(doc: Any) -> Certificate:
    """Re-certify a plan document's map against its scenario (catches hand edits), its stop's
    brake rates included (each re-proven, never trusted)."""
    lp = load_plan_document(doc)
    stats = lp.scenario.stats
    if lp.scenario.leaders is not None:  # leaders mode: with the followers' budget, re-derived
        leaders, cert, _ = certify_with_leaders(lp.scenario, lp.motion_map, stats)
        stated = lp.document.leaders
        if (
            stated is None
            or stated.model_dump() != LeadersDoc.model_validate(leaders.to_dict()).model_dump()
        ):
            from dataclasses import replace as _replace

            from service.certificate import Violation

            bad = Violation(
                "leaders",
                "violated",
                1.0,
                0.0,
                0.0,
                None,
                "the plan's leaders section is missing or differs from the one its scenario "
                "and map give",
                "plan the scenario again (fleet plan) rather than editing its leaders",
            )
            cert = _replace(cert, ok=False, violations=[*cert.violations, bad])
        return cert
    cert = certify(lp.scenario, lp.motion_map, stats)
    return with_stop_proof(cert, stop_figures(lp.scenario, lp.motion_map, stats))


def sample_plan(doc: Any, dt_s: float) -> dict[str, np.ndarray]:
    """Sample every agent of a plan with the onboard evaluator.

    dt_s: time step, s, > 0.
    Returns ``t`` shape (K,) s, and ``x``, ``v``, ``a`` shape (K, N, dim) in m, m/s, m/s^2;
    K = floor(T / dt) + 1 (the end time is always included).
    Raises RequestError (field ``dt``) for a bad dt or an oversized request, before anything is
    allocated; PlanFileError for a bad plan.
    """
    if not (isinstance(dt_s, int | float) and math.isfinite(dt_s) and dt_s > 0):
        raise RequestError(
            Reason(
                "dt",
                f"must be a finite number > 0 s, got {dt_s!r}",
                "give a positive step such as 0.01",
            )
        )
    lp = load_plan_document(doc)
    T = lp.motion_map.duration_s
    X = lp.reference_positions
    # The count in floating point first: T / dt may be far beyond any integer array size.
    n_times = math.floor(T / dt_s) + 2.0 if T / dt_s < 1e300 else math.inf
    values = n_times * X.size  # per array; x, v and a each hold this many
    if values > MAX_SAMPLE_VALUES:
        shortest = T * X.size / max(MAX_SAMPLE_VALUES - 2 * X.size, 1)
        raise RequestError(
            Reason(
                "dt",
                f"sampling {len(X)} agents every {dt_s:g} s over {T:.4g} s gives {n_times:.4g} "
                f"times and {values:.4g} values, above the limit of {MAX_SAMPLE_VALUES}",
                f"use dt >= {shortest:.6g} s",
            )
        )
    t = np.arange(0.0, T, dt_s)
    t = np.append(t, T) if t.size == 0 or t[-1] < T else t
    st = affine_state(lp.motion_map, t)
    x, v, a = st.apply(X)
    return {"t": t, "x": x, "v": v, "a": a}
