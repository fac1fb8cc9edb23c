"""Leaders mode: n + 1 (or n + 2) leaders fly the map, every other agent follows their stream.

The paper's Observation 2: a follower with fixed weights alpha_i of its reference position with
respect to the leaders' reference positions moves as x_i(t) = sum_k alpha_ik p_k(t), and needs
neither Q nor D.  The follower hears each leader's *setpoint* state (p, v, a at mission time t_k)
every ``stream_period_s``, at most ``latency_s`` late, and extrapolates the newest one to its own
instant to second order.  It never uses a state older than the horizon H = stream_period_s +
latency_s (:func:`firmware_sim.leaders.follow`), so its setpoint error is bounded
(docs/leaders.md, "The bound"):

    |x_i_follow(t) - x_i(t)| <= sum_k |alpha_ik| eps,      eps = A H^2,

where A bounds every leader's acceleration over the plan and over every certified stop (the
Taylor remainder of a second-order extrapolation is int_0^h (h - s)(a(t0 + s) - a(t0)) ds, at
most 2 A h^2 / 2).  A is the smallest of three proven bounds: the plan's (per phase, the path
bounds at the leaders' body offsets), the stops' (per phase, |P1| beta + |P2| R^2 at the same
offsets; a blended map uses its actuator bound instead), and the actuator limit's (2-D
|a| <= F / m, 3-D |a| <= T_max / m + g: every instant of the plan and of its stops is proven
within it).  The leaders stream setpoints, so their tracking errors do not enter the
followers' setpoints; a follower's flown error is then its own tracking budget e plus that
bound, and the plan is certified with limits.tracking_error_m = e + max_i sum_k |alpha_ik| eps
(the worst follower, over every leader set it may fall back to): separation, obstacles, domain
and the stop figures all with that budget.  A mission whose bound does not fit is refused like
any other unsafe plan, naming the bound.

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_sim.leaders import (
    LeaderSetError,
    affine_rank,
    amplification,
    choose_leaders,
    weight_sets,
)
from firmware_sim.motion_map import MotionMap
from service.path_bounds import path_bounds
from service.swarm import box_frame

if TYPE_CHECKING:
    from service.certificate import Certificate
    from service.scenario import Scenario
    from service.stop_certificate import StopFigures
    from service.swarm import ReferenceStats

G = 9.80665
"""Standard gravity, m/s^2."""

ROUNDING_M = 1e-9
"""Added to the bound for the follower's own arithmetic (weights of order 1, positions of order
10^3 m at most: rounding is below 10^-12 m)."""


@dataclass(frozen=True)
class LeaderSettings:
    """A leaders-mode scenario's stream (scenario ``"leaders"``)."""

    count: int | None = None
    """How many leaders: r + 1 or r + 2 (r: the swarm's affine dimension); None: r + 2 (a
    follower then keeps following when one leader falls silent) when its followers' budget
    certifies, else r + 1 (:func:`certify_with_leaders`)."""
    stream_period_s: float = 0.02
    """How often each leader sends its state, s."""
    latency_s: float = 0.03
    """The stream's latency bound, s: a state arrives at most this long after it was sent."""

    @property
    def horizon_s(self) -> float:
        """The oldest leader state a follower extrapolates, s: the period plus the latency."""
        return self.stream_period_s + self.latency_s


@dataclass(frozen=True)
class LeaderPlan:
    """Who leads a leaders-mode plan, and the proven bound on a follower's setpoint error."""

    agents: tuple[int, ...]
    """The leaders' indices into the scenario's agents, sorted."""
    references: tuple[tuple[float, ...], ...]
    """The leaders' reference positions, m, shape (L, dim)."""
    stream_period_s: float
    """s."""
    latency_s: float
    """s."""
    horizon_s: float
    """H, s: the oldest state a follower extrapolates."""
    amplification: float
    """max_i sum_k |alpha_ik| over every follower and every leader set it may fall back to, 1."""
    accel_bound_mps2: float
    """A: a bound on every leader's acceleration over the plan and its stops, m/s^2."""
    accel_bound_source: str
    """Which proven bound A is: ``plan``, ``stops`` or ``actuators``."""
    extrapolation_m: float
    """eps = A H^2: a bound on the error of one extrapolated leader state, m."""
    tracking_error_m: float
    """e: the agents' own tracking budget (the scenario's limits.tracking_error_m), m."""
    follower_budget_m: float
    """e + amplification x eps (+ rounding): the budget the plan is certified with, m."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (lists for tuples)."""
        d = asdict(self)
        d["agents"] = list(self.agents)
        d["references"] = [list(r) for r in self.references]
        return d


def _plan_accel(m: MotionMap, Y: np.ndarray) -> float:
    """A bound on |x''| of points with body offsets Y (m, (L, dim)) over every phase, m/s^2."""
    worst = 0.0
    for ph in m.phases:
        b1, b2, _ = ph.timing.derivative_bounds
        T = ph.duration_s
        pb = path_bounds(ph, Y)
        with np.errstate(over="ignore", invalid="ignore"):
            acc = (b2 / T**2) * pb.p1 + (b1 / T) ** 2 * pb.p2
        peak = float(np.max(acc, initial=0.0))
        if not math.isfinite(peak):
            return math.inf  # NaN must never be dropped by max(): no bound from the plan
        worst = max(worst, peak)
    return worst


def _stop_accel(m: MotionMap, Y: np.ndarray) -> float:
    """A bound on |x''| of those points during any stop, m/s^2; inf for a blended map (its
    brakes run across phases; the actuator bound covers them).  A brake on phase k keeps
    s' <= R_k and |s''| <= beta_k, so |x''| <= |P1| beta_k + |P2| R_k^2 (a finish flies the
    plan)."""
    if m.blended:
        return math.inf
    worst = 0.0
    for ph in m.phases:
        R = ph.timing.derivative_bounds[0] / ph.duration_s
        pb = path_bounds(ph, Y)
        with np.errstate(over="ignore", invalid="ignore"):
            acc = pb.p1 * ph.brake_s2 + pb.p2 * R * R
        peak = float(np.max(acc, initial=0.0))
        if not math.isfinite(peak):
            return math.inf  # as in _plan_accel
        worst = max(worst, peak)
    return worst


def _actuator_accel(scenario: Scenario) -> float:
    """The acceleration every certified instant stays within by the actuator limits, m/s^2
    (2-D |m a| <= F; 3-D |m (a + g e_z)| <= T_max, so |a| <= T_max / m + g); inf without one."""
    lim = scenario.limits
    if scenario.dim == 2:
        bound = math.inf if lim.max_force_N is None else lim.max_force_N / scenario.mass_kg
    else:
        bound = math.inf if lim.max_thrust_N is None else lim.max_thrust_N / scenario.mass_kg + G
    return bound if bound >= 0.0 else math.inf  # NaN: no bound


def leader_plan(
    scenario: Scenario, m: MotionMap, stats: ReferenceStats, settings: LeaderSettings
) -> LeaderPlan:
    """The leaders (chosen among the agents, :func:`firmware_sim.leaders.choose_leaders`) and the
    bound on every follower's setpoint error for map m (module doc).

    Raises :class:`firmware_sim.leaders.LeaderSetError` (a ValueError) when no leaders can
    carry the swarm (a degenerate swarm, or too few agents)."""
    X = scenario.positions
    count = settings.count if settings.count is not None else affine_rank(X) + 2
    idx = choose_leaders(X, count)
    refs = X[list(idx)]
    amp = float(amplification(weight_sets(refs, X)).max())
    Y = box_frame(refs, np.asarray(m.reference_center), m.reference_yaw_rad)
    # a leader's acceleration: the plan's and its stops' (a window may straddle a stop's t_h,
    # so one bound must hold on both sides), unless the actuator limit is smaller
    plan_a, stop_a, act_a = _plan_accel(m, Y), _stop_accel(m, Y), _actuator_accel(scenario)
    flown = max(plan_a, stop_a)
    source = "plan" if plan_a >= stop_a else "stops"
    A = flown
    if not act_a >= flown:  # NaN-safe: a NaN bound is never preferred
        A, source = act_a, "actuators"
    H = settings.horizon_s
    eps = A * H * H
    e = float(scenario.limits.tracking_error_m)
    budget = e + amp * eps + ROUNDING_M
    return LeaderPlan(
        agents=tuple(int(i) for i in idx),
        references=tuple(tuple(float(v) for v in r) for r in refs),
        stream_period_s=settings.stream_period_s,
        latency_s=settings.latency_s,
        horizon_s=H,
        amplification=amp,
        accel_bound_mps2=A,
        accel_bound_source=source,
        extrapolation_m=eps,
        tracking_error_m=e,
        follower_budget_m=budget,
    )


def with_follower_budget(scenario: Scenario, budget_m: float) -> Scenario:
    """The scenario with limits.tracking_error_m raised to the followers' budget, m."""
    return replace(scenario, limits=replace(scenario.limits, tracking_error_m=float(budget_m)))


def certify_with_leaders(
    scenario: Scenario,
    m: MotionMap,
    stats: ReferenceStats,
    min_durations: list[float | None] | None = None,
) -> tuple[LeaderPlan, Certificate, StopFigures]:
    """The leaders of a leaders-mode scenario, and map m's certificate and stop figures with
    the followers' budget as the tracking budget (module doc).  Without ``leaders.count``: r + 2
    leaders when that certifies, else r + 1.

    Raises ScenarioError (field ``leaders.count``) when no leaders can carry the swarm."""
    from service.certificate import certify
    from service.errors import Reason, ScenarioError
    from service.stop_certificate import stop_figures, with_stop_proof

    settings = scenario.leaders
    assert settings is not None
    if settings.count is None:
        # r + 2 leaders when their budget fits (a follower then survives a silent leader),
        # else r + 1 (the smallest amplification); the refusal of r + 1 when neither does
        r = affine_rank(scenario.positions)
        first = certify_with_leaders(
            replace(scenario, leaders=replace(settings, count=r + 2)), m, stats, min_durations
        )
        if first[1].ok:
            return first
        return certify_with_leaders(
            replace(scenario, leaders=replace(settings, count=r + 1)), m, stats, min_durations
        )
    try:
        lp = leader_plan(scenario, m, stats, settings)
    except LeaderSetError as exc:
        raise ScenarioError([Reason("leaders.count", str(exc), "use map mode")]) from None
    followed = with_follower_budget(scenario, lp.follower_budget_m)
    stop = stop_figures(followed, m, stats)
    cert = with_stop_proof(certify(followed, m, stats, min_durations), stop)
    if cert.violations:  # say what the followers' budget is, and what would shrink it
        hint = (
            f"; leaders mode certifies with the followers' budget {lp.follower_budget_m:.4g} m "
            f"(e {lp.tracking_error_m:.3g} m + {lp.amplification:.3g} x A {lp.accel_bound_mps2:.3g}"
            f" m/s^2 x H^2, H {lp.horizon_s:.3g} s): shorten leaders.latency_s or "
            "leaders.stream_period_s, or fly fewer leaders (leaders.count, the smallest "
            "amplification), or fly map mode"
        )
        cert = replace(cert, violations=[replace(v, fix=v.fix + hint) for v in cert.violations])
    return lp, cert, stop
