"""The continuous-time safety certificate: every constraint proven for ALL t in [0, T].

Method, constraint by constraint (see also ``docs/certificate.md``):

- **Homeomorphism, separation, staying together: analytic extrema.**  Within a phase
  Q(t) = R(psi(t)) diag(S(t)) R(psi0)^T with S(t) = S_a + s(t) (S_b - S_a) and s monotone from
  0 to 1, so the singular values of Q are exactly the stretches S_k(t), each linear in s.  Hence
  sigma_min(Q) and sigma_max(Q) reach their extremes at phase boundaries, and so does
  det Q = prod S_k (the log of a product of positive linear functions is concave).  Q is taken
  from the onboard evaluator at every boundary (and checked on a grid as a cross-check).
  Separation: sigma_min(Q) x (minimum reference spacing) - 2 x tracking_error >= min_separation
  (the paper's lambda_max <= 1 condition is wrong; see the digest, section 4).
- **Actuators and obstacles: samples plus a derivative bound.**  Each quantity f(t) is sampled
  with the onboard evaluator, and between two samples a, b an L-Lipschitz f satisfies
  max f <= (f(a) + f(b)) / 2 + L (b - a) / 2.  L comes from closed-form bounds on the jerk
  (for force and thrust) and on the speed of the box's corners (for clearances), built from the
  profile's derivative bounds (``TimingProfile.derivative_bounds``).  Intervals whose bound
  crosses the limit are subdivided until the bound clears it; what is still within the slack
  after the refinement budget is reported as ``unproven``, never as safe.
- Force (2-D) and upper thrust (3-D) are convex in X, so their maximum over the swarm is at its
  extreme points (:func:`service.swarm.extreme_points`: exact whatever the swarm's shape, with a
  stated slack for swarms thin to rounding).  So is the tilt condition (3-D),
  |a_xy| - tan(theta_max) (a_z + g) <= 0: a norm of an affine function minus an affine one.
  The lower thrust bound uses the vertical component:
  |m (a + g e_z)| >= m (a_z + g), affine in X, so its minimum is also at a vertex; it is exact
  when the horizontal acceleration of the worst agent is zero, conservative otherwise.
- Obstacles and domain: by the paper's Observation 1, the image of the start box (a rotated
  rectangle, a prism in 3-D) contains every agent; it is inflated by radius + tracking budget.
  A translation's clearance is exact (its swept box); otherwise samples plus a Lipschitz bound in
  the phase's progress s.
- Soundness beyond the mathematics: every reported figure is a proven bound (not the best sample);
  any non-finite value fails the proof; the flown positions' floating-point error
  (:func:`rounding_error_m`) is kept as a margin; and the map is checked against the scenario it
  claims to plan (reference pose = start box, first pose = where the scenario starts, agents
  inside the start box, goal reached), so a plan file is never trusted for what it states.  A
  chained scenario's start box is its reference box (the first mission's) and its first pose is
  where the fleet is; the clearances are the map's own from that first pose on.

:func:`certify` is a short sequence of named steps: consistency, the analytic step, actuators and
clearances phase by phase, the goal, and the finiteness of every figure.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from firmware_sim.evaluator import AffineState, affine_state, phase_state
from firmware_sim.motion_map import BoxPose, MotionMap, Phase
from service.geometry import (
    Prism,
    World,
    translation_domain_clearance,
    translation_obstacle_clearance,
)
from service.path_bounds import path_bounds, unit_path_bounds
from service.scenario import GRAVITY_MPS2, Scenario
from service.swarm import ReferenceStats, box_frame

INITIAL_INTERVALS = 64
"""Samples per phase before refinement."""
REFINE_FACTOR = 8
"""Each refinement round splits a pending interval into this many."""
REFINE_ROUNDS = 24
"""Refinement rounds before a bound still within its slack is declared unproven."""
MAX_EVALUATIONS = 200_000
"""Sample budget per constraint per phase (bounded cost whatever the plan)."""
ROUND_EVALUATIONS = 50_000
"""Most samples one refinement round may add (bounds memory): the worst intervals go first."""
POINT_EVALUATIONS = 40_000_000
"""Budget of agent-samples (times x agents) per actuator proof: the time budget shrinks when the
swarm's extreme-point set is large, so that a degenerate swarm of 10^6 stays bounded."""
TIGHT_REL = 1e-5
"""A reported figure is refined until its proven bound is within this fraction of the best
sample (or :data:`TIGHT_ABS`), within :data:`TIGHT_EVALUATIONS`: figures printed to 4 decimals
then show the true extreme's digits."""
TIGHT_ABS = 1e-6
"""Absolute tightness of reported figures, in the figure's unit."""
TIGHT_LIMIT_REL = 2e-6
"""... or this fraction of the limit, whichever is largest: small figures far below their limit
(a short move's force) need no more digits than the limit's."""
TIGHT_EVALUATIONS = 4_000
"""Samples per figure spent on tightening it, at most (the proof of the limit has its own
budget)."""
TIGHT_TOTAL = 100_000
"""Tightening samples per figure over a whole plan, shared by its phases."""
TIGHT_MIN = 300
"""Tightening samples per figure and phase, at least."""
CHUNK_VALUES = 2_000_000
"""Largest times x agents x dim array one evaluation builds (bounds memory)."""
GOAL_TOL = 1e-9
"""Goal pose tolerance (m for centre and size, rad for yaw), also used for the map's reference
pose against the start box."""
ROUNDING_ULPS = 16
"""Units in the last place of the largest coordinate that the flown positions may be off by:
the evaluator's c + Q (X - Xbar) costs a handful of roundings per coordinate (docs)."""


@dataclass(frozen=True)
class Violation:
    """One constraint that is violated, or that could not be proven."""

    constraint: str
    """Which: separation, max_separation, fold, force, max_thrust, min_thrust, obstacle,
    domain or goal."""
    status: str
    """``violated`` (a sample breaks it) or ``unproven`` (within the proof's slack)."""
    value: float
    """The worst value found (unit of the constraint: m, N or 1)."""
    limit: float
    """The limit it is compared with."""
    t_s: float
    """When, s since the map's start."""
    phase: int | None
    """Index of the phase, or None."""
    binding: str
    """What binds it (agent, pair, obstacle)."""
    fix: str
    """A suggested fix."""

    def message(self) -> str:
        """One line for people (the fix is in :attr:`fix`)."""
        where = f"phase {self.phase}, " if self.phase is not None else ""
        return (
            f"{self.constraint} {self.status}: {self.value:.6g} against limit {self.limit:.6g} "
            f"({where}t = {self.t_s:.4f} s, {self.binding})"
        )


@dataclass(frozen=True)
class PhaseFigures:
    """Per-phase actuator figures."""

    index: int
    """Phase index."""
    peak_force_N: float | None
    """2-D: largest force over the phase and swarm, N."""
    peak_thrust_N: float | None
    """3-D: largest thrust, N."""
    min_thrust_N: float | None
    """3-D: proven lower bound of the thrust, N."""
    max_tilt_deg: float | None
    """3-D: largest thrust tilt from the vertical found, deg (the limit itself is proven)."""
    binding_agent: int
    """Index of the agent with the peak."""
    peak_t_s: float
    """When the peak occurs, s."""


@dataclass(frozen=True)
class Certificate:
    """What was proven about a plan, with worst values, times and what binds them."""

    ok: bool
    method: str
    min_det_Q: float
    min_det_Q_t_s: float
    min_sigma_Q: float
    min_separation_m: float | None
    min_separation_t_s: float | None
    closest_pair: list[int] | None
    max_separation_m: float | None
    max_separation_t_s: float | None
    max_force_N: float | None
    max_force_t_s: float | None
    max_force_agent: int | None
    max_thrust_N: float | None
    min_thrust_N: float | None
    max_thrust_t_s: float | None
    min_thrust_t_s: float | None
    max_tilt_deg: float | None
    max_tilt_t_s: float | None
    min_obstacle_clearance_m: float | None
    min_obstacle_clearance_t_s: float | None
    closest_obstacle: str | None
    min_domain_clearance_m: float | None
    min_domain_clearance_t_s: float | None
    goal_error_m: float
    evaluations: int
    phases: list[PhaseFigures] = field(default_factory=list)
    violations: list[Violation] = field(default_factory=list)
    max_speed_xy_mps: float | None = None
    """Proven largest horizontal speed of any agent, m/s (None: no speed limit was set)."""
    max_speed_up_mps: float | None = None
    """Proven largest climb rate, m/s (None: no climb limit)."""
    max_speed_down_mps: float | None = None
    """Proven largest descent rate, m/s (None: no descent limit)."""
    max_acc_xy_mps2: float | None = None
    """Proven largest horizontal acceleration, m/s^2 (None: no acceleration limit)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON form (infinities become None; a kinematic figure without its limit is None)."""
        return _clean(asdict(self))


_KINEMATIC_FIGURES = (
    "max_speed_xy_mps",
    "max_speed_up_mps",
    "max_speed_down_mps",
    "max_acc_xy_mps2",
)
"""The certificate's figures of the speed and acceleration limits (None where not set)."""


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.floating | np.integer):
        return _clean(x.item())
    return x


@dataclass
class _Proof:
    extreme: float
    t_extreme: float
    arg_extreme: int
    bound: float
    status: str
    evaluations: int


def prove_bound(
    fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    a: float,
    b: float,
    lipschitz: float,
    limit: float,
    upper: bool,
    *,
    tight: bool = False,
    tight_abs: float = TIGHT_ABS,
    tight_evaluations: int = TIGHT_EVALUATIONS,
    max_evaluations: int = MAX_EVALUATIONS,
    measure: Callable[[np.ndarray], np.ndarray] | None = None,
) -> _Proof:
    """Prove f(t) <= limit (upper) or f(t) >= limit (not upper) for all t in [a, b].

    fun: times, s, shape (K,) -> (values shape (K,), binding index shape (K,)).
    a, b: the interval, s; lipschitz: a bound on |f'|, unit of f per s; limit: unit of f.
    tight: also refine around the extreme until the proven bound is within
    :data:`TIGHT_REL` of the best sample (or :data:`TIGHT_ABS`), so that it can be
    reported as the figure (tight_abs: the absolute tolerance, unit of f; tight_evaluations:
    the samples tightening may add once the limit is proven);
    max_evaluations: sample budget of the proof of the limit;
    measure: a non-decreasing u(t) in which ``lipschitz`` is stated instead (|df/du| <= L, e.g.
    the phase's progress s, so that the bound is local where the motion is slow); default u = t.
    Returns the extreme sample, its time and binding index, the proven bound (an upper bound of
    f when upper, a lower bound otherwise) and a status: ``ok``, ``violated`` (a sample is across
    the limit, or not finite) or ``unproven`` (the budget ran out, or the Lipschitz constant is
    not finite).  Memory and time are bounded by the budgets whatever f is.
    """
    sign = 1.0 if upper else -1.0
    lim = sign * limit
    t = np.linspace(a, b, INITIAL_INTERVALS + 1)
    u_of = measure if measure is not None else (lambda x: x)
    u = u_of(t)
    f, arg = fun(t)
    g = sign * np.asarray(f, dtype=float)
    evals = len(t)
    if not np.all(np.isfinite(g)):  # what flies would be NaN or infinite: never a proof
        k = int(np.flatnonzero(~np.isfinite(g))[0])
        return _Proof(float(f[k]), float(t[k]), int(arg[k]), sign * math.inf, "violated", evals)
    k = int(np.argmax(g))
    best, t_best, arg_best = float(g[k]), float(t[k]), int(arg[k])
    if not (math.isfinite(lipschitz) and lipschitz >= 0.0):
        return _Proof(sign * best, t_best, arg_best, sign * math.inf, "unproven", evals)
    lo, hi, glo, ghi = t[:-1], t[1:], g[:-1], g[1:]
    ulo, uhi = u[:-1], u[1:]
    tight_budget = None  # set once the limit is proven: tightening gets its own budget
    for _ in range(REFINE_ROUNDS):
        ub = 0.5 * (glo + ghi) + 0.5 * lipschitz * (uhi - ulo)
        if best > lim:
            break
        # the proof of the limit first, with its whole budget; then, with a budget of its own,
        # tightening the bound around the extreme
        pend = ub > lim
        if pend.any():
            room = max_evaluations - evals
        elif tight:
            pend = ub > best + max(tight_abs, TIGHT_REL * abs(best), TIGHT_LIMIT_REL * abs(lim))
            tight_budget = tight_budget or evals + tight_evaluations
            room = tight_budget - evals
        if not pend.any():
            break
        n_split = min(
            int(pend.sum()), room // (REFINE_FACTOR - 1), ROUND_EVALUATIONS // (REFINE_FACTOR - 1)
        )
        if n_split <= 0:
            break
        idx = np.flatnonzero(pend)
        if n_split < idx.size:  # the worst intervals first
            idx = idx[np.argpartition(-ub[idx], n_split - 1)[:n_split]]
        keep = np.ones(len(lo), dtype=bool)
        keep[idx] = False  # intervals not split stay, so that tightening can come back to them
        old = (lo[keep], hi[keep], glo[keep], ghi[keep], ulo[keep], uhi[keep])
        lo, hi, glo, ghi = lo[idx], hi[idx], glo[idx], ghi[idx]
        ulo, uhi = ulo[idx], uhi[idx]
        frac = np.arange(1, REFINE_FACTOR) / REFINE_FACTOR
        tn = (lo[:, None] + (hi - lo)[:, None] * frac[None, :]).ravel()
        un = u_of(tn)
        fn, an = fun(tn)
        gn = sign * np.asarray(fn, dtype=float)
        evals += len(tn)
        if not np.all(np.isfinite(gn)):
            j = int(np.flatnonzero(~np.isfinite(gn))[0])
            return _Proof(
                float(fn[j]), float(tn[j]), int(an[j]), sign * math.inf, "violated", evals
            )
        j = int(np.argmax(gn))
        if gn[j] > best:
            best, t_best, arg_best = float(gn[j]), float(tn[j]), int(an[j])
        gm = gn.reshape(len(lo), REFINE_FACTOR - 1)
        tm = tn.reshape(len(lo), REFINE_FACTOR - 1)
        um = un.reshape(len(lo), REFINE_FACTOR - 1)
        pts_t = np.concatenate([lo[:, None], tm, hi[:, None]], axis=1)
        pts_g = np.concatenate([glo[:, None], gm, ghi[:, None]], axis=1)
        pts_u = np.concatenate([ulo[:, None], um, uhi[:, None]], axis=1)
        lo, hi = pts_t[:, :-1].ravel(), pts_t[:, 1:].ravel()
        glo, ghi = pts_g[:, :-1].ravel(), pts_g[:, 1:].ravel()
        ulo, uhi = pts_u[:, :-1].ravel(), pts_u[:, 1:].ravel()
        lo, hi, glo, ghi, ulo, uhi = (
            np.concatenate([o, n]) for o, n in zip(old, (lo, hi, glo, ghi, ulo, uhi), strict=True)
        )
    ub = 0.5 * (glo + ghi) + 0.5 * lipschitz * (uhi - ulo)
    bound = max(float(ub.max()), best)
    if best > lim:
        status = "violated"
    elif bound <= lim and math.isfinite(bound):
        status = "ok"
    else:
        status = "unproven"
    return _Proof(sign * best, t_best, arg_best, sign * bound, status, evals)


def _phase_bounds(m: MotionMap, ph: Phase, Y0: np.ndarray) -> tuple[float, float]:
    """Speed and jerk bounds over one phase for points with body coordinates Y0.

    Y0: R(psi0)^T (X - Xbar), m, shape (P, dim).  Returns (max speed m/s, max jerk m/s^3), each
    the largest over the points: x' = x_s s' and x^(3) = x_sss s'^3 + 3 x_ss s' s'' + x_s s^(3)
    with the path bounds of :mod:`service.path_bounds`.  Either may be inf or NaN for absurd
    phases; the proofs then refuse them.
    """
    b1, b2, b3 = ph.timing.derivative_bounds
    T = ph.duration_s
    pb = path_bounds(ph, Y0)
    with np.errstate(over="ignore", invalid="ignore"):
        s1, s2, s3 = b1 / T, b2 / T**2, b3 / T**3
        speed = s1 * pb.p1
        jerk = s3 * pb.p1 + 3.0 * s1 * s2 * pb.p2 + s1**3 * pb.p3
    # np.max propagates NaN, so a NaN constant reaches the proof (which refuses it)
    return float(np.max(speed, initial=0.0)), float(np.max(jerk, initial=0.0))


def phase_jerk_bound(m: MotionMap, ph: Phase, Y0: np.ndarray) -> float:
    """A bound on |x^(3)(t)| over one phase for points with body coordinates Y0 (m, shape
    (P, dim)), m/s^3 (the jerk of :func:`_phase_bounds`; inf or NaN for absurd phases)."""
    return _phase_bounds(m, ph, Y0)[1]


def box_pose_at(
    m: MotionMap, start_size: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The containment box's centre (K, dim) m, yaw (K,) rad and half sizes (K, dim) m at t.

    Derived from the evaluator: the centre is its c(t) (exactly Q Xbar + D, without the
    cancellation), and since Q R(psi0) = R(psi) diag(S), the yaw and stretch follow from Q's
    first columns.
    """
    return _box_pose(affine_state(m, t), m, start_size)


def _box_pose(
    st: AffineState, m: MotionMap, start_size: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c0, s0 = math.cos(m.reference_yaw_rad), math.sin(m.reference_yaw_rad)
    R0 = np.eye(m.dim)
    R0[0, 0], R0[0, 1], R0[1, 0], R0[1, 1] = c0, -s0, s0, c0
    M = st.Q @ R0  # = R(psi) diag(S): column k is S_k times the box's k-th axis
    S = np.linalg.norm(M, axis=1)
    yaw = np.arctan2(M[:, 1, 0], M[:, 0, 0])
    return st.c, yaw, S * start_size[None, :] / 2.0


@dataclass
class _Worst:
    """The worst figure of one family over the phases so far (a proven bound), when, and what.

    A NaN, once seen, stays: it must reach the certificate (which then is not ok).
    """

    value: float
    t_s: float = 0.0
    arg: int = -1

    def update(self, value: float, t_s: float, arg: int, lower: bool) -> None:
        if math.isnan(self.value):
            return
        if math.isnan(value) or (value < self.value if lower else value > self.value):
            self.value, self.t_s, self.arg = value, t_s, arg


@dataclass
class _Run:
    """What :func:`certify` accumulates: violations, evaluations and worst figures."""

    tight_evaluations: int = TIGHT_EVALUATIONS
    violations: list[Violation] = field(default_factory=list)
    evaluations: int = 0
    phases: list[PhaseFigures] = field(default_factory=list)
    force: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    thrust_up: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    thrust_lo: _Worst = field(default_factory=lambda: _Worst(math.inf))
    tilt: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    speed_xy: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    speed_up: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    speed_down: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    acc_xy: _Worst = field(default_factory=lambda: _Worst(-math.inf))
    obstacle: _Worst = field(default_factory=lambda: _Worst(math.inf))
    domain: _Worst = field(default_factory=lambda: _Worst(math.inf))


@dataclass(frozen=True)
class _Analytic:
    """Figures of the analytic step (exact extremes at phase boundaries, rounding included)."""

    min_det: float
    min_det_t: float
    min_sigma: float
    min_sep: float | None
    min_sep_t: float | None
    max_sep: float | None
    max_sep_t: float | None


def certify(
    scenario: Scenario,
    m: MotionMap,
    stats: ReferenceStats,
    min_durations: list[float | None] | None = None,
) -> Certificate:
    """Prove a plan safe for all t in [0, T], or list what fails.

    scenario: the validated scenario; m: its motion map; stats: reference figures of its agents;
    min_durations: per phase, the shortest feasible duration, s (for the suggested fixes).
    Everything is derived from the scenario and the map themselves (nothing is trusted because a
    plan file states it); every reported figure is a proven bound.
    """
    run = _Run(tight_evaluations=_tight_share(len(m.phases)))
    rounding = rounding_error_m(scenario, m, stats)
    outside = _check_consistency(run, scenario, m, stats, rounding)
    analytic = _prove_analytic(run, scenario, m, stats, rounding)
    for k in range(len(m.phases)):
        tmin = min_durations[k] if min_durations else None
        _prove_actuators(run, scenario, m, stats, k, tmin)
        if scenario.limits.kinematic:
            _prove_kinematics(run, scenario, m, stats, k, tmin)
        # an agent a hair outside the start box (within the tolerance) costs that much clearance
        _prove_clearances(run, _ground_phase_scenario(scenario, k), m, k, rounding + outside)
    goal_err = _check_goal(run, scenario, m)
    cert = _assemble(scenario, m, stats, run, analytic, goal_err)
    bad = _non_finite_figures(cert)
    if bad:
        run.violations.append(
            Violation(
                "numerics",
                "unproven",
                math.nan,
                0.0,
                0.0,
                None,
                ", ".join(bad),
                "a figure of the proof is not finite: check the route's durations and poses "
                "for absurd values",
            )
        )
        cert = replace(cert, ok=False, violations=list(run.violations))
    return cert


def _ground_phase_scenario(scenario: Scenario, k: int) -> Scenario:
    """The scenario phase k's clearances are proven against: a take-off's climb (phase 0 of a
    scenario with ``takeoff``) starts on the ground, so the domain's floor is no constraint there
    (its walls, its ceiling and every obstacle are); every other phase, the scenario itself."""
    if k != 0 or scenario.takeoff is None:
        return scenario
    dom = scenario.world.domain
    if dom is None or dom.z_range is None:
        return scenario
    floorless = Prism(dom.name, dom.polygon, (-math.inf, dom.z_range[1]))
    return replace(scenario, world=replace(scenario.world, domain=floorless))


def _vertical(a: BoxPose, b: BoxPose) -> bool:
    """Whether a -> b moves the box straight up or down only (x, y, yaw and scale exactly kept)."""
    return (
        a.center[:2] == b.center[:2]
        and a.yaw_rad == b.yaw_rad
        and a.scale == b.scale
        and a.center[2] != b.center[2]
    )


def _ground_legs_problems(scenario: Scenario, m: MotionMap, tol: float) -> list[str]:
    """Why the map's take-off and landing legs are not what the scenario asks (none: they are).

    The take-off (``takeoff``): phase 0 climbs straight up from the ground pose (checked with the
    first pose) to the reference pose (the route's start).  The landing (``"end": "land"``): the
    map says so (its descent from the goal is checked by the goal step).  A map that lands
    without the scenario asking, or the reverse, is refused."""
    problems = []
    end = getattr(m, "end", "hold")
    if end != scenario.end:
        problems.append(f"the map's end is {end!r}, the scenario's {scenario.end!r}")
    if scenario.takeoff is not None:
        ph = m.phases[0]
        want = scenario.initial_pose
        off = max(
            float(np.max(np.abs(np.subtract(ph.end.center, want.center)))),
            abs(ph.end.yaw_rad - want.yaw_rad),
            float(np.max(np.abs(np.subtract(ph.end.scale, want.scale)))),
        )
        if not (_vertical(ph.start, ph.end) and ph.end.center[2] > ph.start.center[2]):
            problems.append("the map's phase 0 is not a vertical climb (the take-off)")
        elif not off <= tol:
            problems.append(
                f"the take-off does not climb to the start box's pose {want.to_dict()} "
                f"(off by {off:.6g})"
            )
    return problems


@dataclass(frozen=True)
class ClearanceProof:
    """The clearance proof of a part of a map against a world (:func:`clearance_violations`)."""

    violations: list[Violation]
    """What is violated or unproven (empty: clear, proven)."""
    min_obstacle_clearance_m: float | None
    """Proven lower bound of the box's clearance to the world's obstacles beyond the
    inflation, m (None: no obstacle, or nothing to prove)."""
    closest_obstacle: str | None
    """The obstacle it binds on."""

    @property
    def clear(self) -> bool:
        """Whether the part is proven clear."""
        return not self.violations


def clearance_violations(
    scenario: Scenario, m: MotionMap, world: World, t_from_s: float, t_to_s: float | None = None
) -> ClearanceProof:
    """Obstacle and domain clearance of map m's box over [t_from_s, t_to_s] (s since the map's
    start; None: to its end) against ``world`` in place of the scenario's, proven as
    :func:`certify` proves it (inflation: radius + tracking budget; the rounding margin).

    Used for an obstacle that appears while a mission flies (:mod:`service.popup`): the rest
    of the path, or the part a stop flies, is clear when this returns no violation.
    """
    sc = replace(scenario, world=world)
    run = _Run(tight_evaluations=_tight_share(len(m.phases)))
    rounding = rounding_error_m(sc, m, sc.stats)
    t_to = m.duration_s if t_to_s is None else min(t_to_s, m.duration_s)
    for k, ph in enumerate(m.phases):
        a, b = max(ph.t0_s, t_from_s), min(ph.t1_s, t_to)
        if b <= a:  # outside [t_from_s, t_to]
            continue
        whole = a == ph.t0_s and b == ph.t1_s
        _prove_clearances(run, sc, m, k, rounding, None if whole else (a, b))
    worst = run.obstacle
    found = math.isfinite(worst.value) and 0 <= worst.arg < len(world.obstacles)
    return ClearanceProof(
        list(run.violations),
        float(worst.value) if found else None,
        world.obstacles[worst.arg].name if found else None,
    )


def _tight_share(phases: int) -> int:
    """Samples each figure of each phase may spend on tightening: :data:`TIGHT_EVALUATIONS`,
    less for long routes (a plan-wide :data:`TIGHT_TOTAL`, at least :data:`TIGHT_MIN`), so that
    the cost stays linear with a small constant; looser figures are still proven bounds."""
    return int(min(TIGHT_EVALUATIONS, max(TIGHT_MIN, TIGHT_TOTAL // max(1, phases))))


def rounding_error_m(scenario: Scenario, m: MotionMap, stats: ReferenceStats) -> float:
    """A bound on the floating-point error of a flown position, m.

    The evaluator computes x = c + Q (X - Xbar) with a handful of roundings per coordinate, each
    at most eps x the magnitude of what it rounds; every magnitude is at most M, the largest of
    |X|, |Xbar| and |c| + max S x |X - Xbar| over the plan's poses.  Returns
    :data:`ROUNDING_ULPS` x eps x M (docs/certificate.md).
    """
    X = scenario.positions[stats.hull]
    if len(X) == 0:
        return 0.0
    xbar = np.asarray(m.reference_center, dtype=float)
    poses = [m.phases[0].start] + [ph.end for ph in m.phases]
    reach = float(np.max(np.linalg.norm(X - xbar, axis=1)))
    stretch = max(max(p.scale) for p in poses)
    centre = max(float(np.max(np.abs(p.center))) for p in poses)
    mag = max(float(np.max(np.abs(X))), float(np.max(np.abs(xbar))), centre + stretch * reach)
    return ROUNDING_ULPS * float(np.finfo(float).eps) * mag


def _check_consistency(
    run: _Run, scenario: Scenario, m: MotionMap, stats: ReferenceStats, rounding: float
) -> float:
    """The map's reference pose is the start box's, its first pose is the scenario's start pose
    (the reference box, or a chained start's pose), and every agent is inside the start box.

    The clearance proofs rest on both (the box's image contains every agent): a plan file whose
    map or agents were edited apart is refused here, not trusted.  Returns how far, m, an agent
    may lie outside the start box within the tolerance (the clearances keep it as a margin: the
    box's image is scaled by at most max S, which is folded in).
    """
    start = scenario.start
    tol = GOAL_TOL + rounding + stats.hull_slack_m
    problems = []
    dc = float(np.max(np.abs(np.asarray(m.reference_center) - start.center)))
    if not dc <= tol:
        problems.append(
            f"the map's reference centre {list(m.reference_center)} is not the start box's "
            f"centre {start.center.tolist()} (off by {dc:.6g} m)"
        )
    dyaw = abs(math.remainder(m.reference_yaw_rad - start.yaw_rad, 2 * math.pi))
    if not dyaw <= GOAL_TOL:
        problems.append(
            f"the map's reference yaw differs from the start box's by {math.degrees(dyaw):.6g} deg"
        )
    first, want = m.initial_pose, scenario.map_start_pose
    d_first = max(
        float(np.max(np.abs(np.subtract(first.center, want.center)))),
        abs(math.remainder(first.yaw_rad - want.yaw_rad, 2 * math.pi)),
        float(np.max(np.abs(np.subtract(first.scale, want.scale)))),
    )
    if not d_first <= tol:
        problems.append(
            f"the map's first pose {first.to_dict()} is not the scenario's start pose "
            f"{want.to_dict()} (off by {d_first:.6g})"
        )
    # containment in a box is convex: the extreme points decide it, to within their slack
    HX = scenario.positions[stats.hull]
    Y = box_frame(HX, start.center, start.yaw_rad)
    out = np.max(np.abs(Y) - start.size / 2.0, axis=1) + stats.hull_slack_m
    worst = float(out.max()) if out.size else 0.0
    if not worst <= tol:
        i = int(stats.hull[int(np.argmax(out))])
        problems.append(f"agent {i} is {worst:.6g} m outside the start box")
    problems += _ground_legs_problems(scenario, m, tol)
    stretch = max(max(ph.end.scale) for ph in m.phases)
    if problems:
        run.violations.append(
            Violation(
                "consistency",
                "violated",
                max(dc, dyaw, worst, d_first),
                tol,
                0.0,
                0,
                "plan",
                "; ".join(problems) + ": plan the scenario again (fleet plan) rather than "
                "editing a plan file",
            )
        )
    return max(0.0, worst) * max(1.0, stretch)


def _closest_flown_pair_m(Q: np.ndarray, X: np.ndarray) -> float:
    """Distance of the closest pair of agents under the linear part Q (shape (dim, dim)) of the
    map, m (D cancels in a difference); X: reference positions, m, shape (N, dim)."""
    from scipy.spatial import cKDTree

    if len(X) < 2:
        return math.inf
    Y = (np.asarray(X, dtype=float) - X.mean(axis=0)) @ np.asarray(Q, dtype=float).T
    dist, _ = cKDTree(Y).query(Y, k=2)
    return float(dist[:, 1].min())


def _prove_analytic(
    run: _Run, scenario: Scenario, m: MotionMap, stats: ReferenceStats, rounding: float
) -> _Analytic:
    """Homeomorphism, separation and staying together: exact extremes at phase boundaries."""
    lim = scenario.limits
    boundaries = np.array([0.0] + [ph.t1_s for ph in m.phases])
    grid = np.unique(np.concatenate([boundaries, np.linspace(0.0, m.duration_s, 257)]))
    with np.errstate(over="ignore", invalid="ignore"):
        Qs = affine_state(m, grid).Q
    if not np.all(np.isfinite(Qs)):
        k = int(np.flatnonzero(~np.isfinite(Qs).all(axis=(1, 2)))[0])
        run.violations.append(
            Violation(
                "fold",
                "violated",
                math.nan,
                0.0,
                float(grid[k]),
                _phase_of(m, grid[k]),
                "det Q",
                "Q is not finite: check the route's poses",
            )
        )
        nan = math.nan
        sep = nan if stats.closest_pair is not None else None
        return _Analytic(nan, float(grid[k]), nan, sep, None, sep, None)
    sv = np.linalg.svd(Qs, compute_uv=False)  # (K, dim), descending
    dets = np.prod(sv, axis=1) * np.sign(np.linalg.det(Qs))
    # a curved phase's scales are convex combinations of its control poses' (Phase.control),
    # and Q's singular values are its scales: per axis, the smallest and largest of them bound
    # every flown one.  Each such phase adds a virtual row (at its middle) with those bounds.
    blends = [(ph, ph.control) for ph in m.phases if ph.control is not None]
    if blends:
        scales = [[ph.start.scale, *(q.scale for q in c), ph.end.scale] for ph, c in blends]
        lows = [np.min(sc, axis=0) for sc in scales]
        highs = [np.max(sc, axis=0) for sc in scales]
        mids = np.array([ph.t0_s + 0.5 * ph.duration_s for ph, _ in blends])
        lo_sv = -np.sort(-np.array(lows), axis=1)
        hi_sv = -np.sort(-np.array(highs), axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            Q_mid = affine_state(m, mids).Q
        grid = np.concatenate([grid, mids, mids])
        Qs = np.concatenate([Qs, Q_mid, Q_mid])
        # the low rows bound the minima and the determinant, the high rows the maxima
        sv_min_side = np.concatenate([sv, lo_sv, np.full_like(hi_sv, np.inf)])
        sv_max_side = np.concatenate([sv, np.full_like(lo_sv, -np.inf), hi_sv])
        dets = np.concatenate([dets, np.prod(lo_sv, axis=1), np.full(len(blends), np.inf)])
        sv = sv_min_side
        k_max = int(np.argmax(sv_max_side[:, 0]))
        sv_top = sv_max_side[:, 0]
    else:
        k_max = int(np.argmax(sv[:, 0]))
        sv_top = sv[:, 0]
    k_det = int(np.argmin(dets))
    k_min = int(np.argmin(sv[:, -1]))
    if dets[k_det] <= 0:
        run.violations.append(
            Violation(
                "fold",
                "violated",
                float(dets[k_det]),
                0.0,
                float(grid[k_det]),
                _phase_of(m, grid[k_det]),
                "det Q",
                "keep every scale > 0",
            )
        )
    min_sep = max_sep = min_sep_t = max_sep_t = None
    if stats.closest_pair is not None:
        # two flown positions may each be off by the rounding bound
        exact = float(sv[k_min, -1]) * stats.min_spacing_m - 2 * lim.tracking_error_m
        min_sep = exact - 2.0 * rounding
        min_sep_t = float(grid[k_min])
        if min_sep < lim.min_separation_m:
            i, j = stats.closest_pair
            gap = lim.min_separation_m + 2 * lim.tracking_error_m
            need = gap / stats.min_spacing_m
            # sigma_min(Q) x (closest reference pair) is only a sufficient bound: call it
            # violated only with a witness, a real pair closer than the limit at that instant
            witness = exact < lim.min_separation_m and (
                _closest_flown_pair_m(Qs[k_min], scenario.positions) - 2 * lim.tracking_error_m
                < lim.min_separation_m
            )
            status = "violated" if witness else "unproven"
            fix = (
                f"contract less (every scale >= {need:.4g}) or space the agents further apart "
                f"(at least {gap / sv[k_min, -1]:.4g} m)"
            )
            if exact >= lim.min_separation_m:
                fix += (
                    f"; the flown positions' rounding error at these coordinates is "
                    f"{rounding:.3g} m: place the scenario nearer the origin"
                )
            run.violations.append(
                Violation(
                    "separation",
                    status,
                    min_sep,
                    lim.min_separation_m,
                    min_sep_t,
                    _phase_of(m, min_sep_t),
                    f"agents {i} and {j}",
                    fix,
                )
            )
        max_sep = float(sv_top[k_max]) * stats.diameter_m + 2 * lim.tracking_error_m
        max_sep += 2.0 * rounding
        max_sep_t = float(grid[k_max])
        if lim.max_separation_m is not None and max_sep > lim.max_separation_m:
            a, b = stats.diameter_pair or (0, 0)
            run.violations.append(
                Violation(
                    "max_separation",
                    "violated",
                    max_sep,
                    lim.max_separation_m,
                    max_sep_t,
                    _phase_of(m, max_sep_t),
                    f"agents {a} and {b}",
                    "stretch the swarm less or raise limits.max_separation_m",
                )
            )
    return _Analytic(
        float(dets[k_det]),
        float(grid[k_det]),
        float(sv[k_min, -1]),
        min_sep,
        min_sep_t,
        max_sep,
        max_sep_t,
    )


def _offset_jerk_bound(ph: Phase) -> float:
    """A bound on |Q^(3)(t)| over a phase, 1/s^3: the jerk of a unit body offset.

    The chain rule of :func:`_phase_bounds` on :func:`service.path_bounds.unit_path_bounds`
    (both are subadditive in the offset, so a point's jerk grows by at most this times its
    distance).
    """
    b1, b2, b3 = ph.timing.derivative_bounds
    T = ph.duration_s
    s1, s2, s3 = b1 / T, b2 / T**2, b3 / T**3
    u1, u2, u3 = unit_path_bounds(ph)
    return s3 * u1 + 3.0 * s1 * s2 * u2 + s1**3 * u3


def _ddq_bound(ph: Phase) -> float:
    """A bound on |Q''(t)| (spectral norm) over a phase, 1/s^2.

    Q'' u is the acceleration of a body offset u (|u| = 1) relative to the centre:
    s_2 u_1 + s_1^2 u_2 with the unit path bounds u_j of
    :func:`service.path_bounds.unit_path_bounds`.
    """
    b1, b2, _ = ph.timing.derivative_bounds
    T = ph.duration_s
    s1, s2 = b1 / T, b2 / T**2
    u1, u2, _ = unit_path_bounds(ph)
    return s2 * u1 + s1 * s1 * u2


def _accelerations(m: MotionMap, k: int, HX: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """times (K,) in phase k -> accelerations of the points HX, m/s^2, shape (K, H, dim).

    Evaluated in the local frame and in chunks of times, so that memory stays bounded.
    """
    chunk = max(1, CHUNK_VALUES // max(1, HX.size))

    def accel(t: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            if len(t) <= chunk:
                return phase_state(m, k, t).accelerations(HX)
            return np.concatenate(
                [
                    phase_state(m, k, t[i : i + chunk]).accelerations(HX)
                    for i in range(0, len(t), chunk)
                ]
            )

    return accel


def _reduce(
    values: Callable[[np.ndarray], np.ndarray], largest: bool
) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Turn per-point values (K, H) into (extreme over the points (K,), which point (K,)).

    A NaN at any point makes the time's value NaN (so that the proof sees it).
    """

    def fun(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(over="ignore", invalid="ignore"):
            f = values(t)
        i = np.argmax(f, axis=1) if largest else np.argmin(f, axis=1)
        out = f[np.arange(len(t)), i]
        out[np.isnan(f).any(axis=1)] = np.nan
        return out, i

    return fun


def _prove_actuators(
    run: _Run,
    scenario: Scenario,
    m: MotionMap,
    stats: ReferenceStats,
    k: int,
    tmin: float | None,
) -> None:
    """Force (2-D) or thrust and tilt (3-D) over phase k, at the swarm's extreme points."""
    lim = scenario.limits
    hull = stats.hull
    HX = scenario.positions[hull]
    ph = m.phases[k]
    a, b = ph.t0_s, ph.t1_s
    mass = scenario.mass_kg
    g = GRAVITY_MPS2
    slack = stats.hull_slack_m
    # the jerk bound is convex in the point, so the extreme points give it; a point up to
    # ``slack`` beyond them adds at most the jerk of a body offset of that length
    Y_hull = box_frame(HX, np.asarray(m.reference_center), m.reference_yaw_rad)
    _, jerk = _phase_bounds(m, ph, Y_hull)
    if slack > 0:
        jerk += slack * _offset_jerk_bound(ph)
    accel = _accelerations(m, k, HX)
    # a point up to ``slack`` beyond the kept ones accelerates at most |Q''| slack differently
    pad = slack * _ddq_bound(ph) if slack > 0 else 0.0
    budget = int(
        min(MAX_EVALUATIONS, max(2 * INITIAL_INTERVALS, POINT_EVALUATIONS // max(1, len(HX))))
    )
    dur_fix = (
        f"lengthen phase {k} to at least {tmin:.4f} s (its shortest feasible duration), "
        f"or omit duration_s to get it"
        if tmin
        else f"lengthen phase {k}"
    )

    def prove(
        fun: Callable,
        lip: float,
        limit: float,
        upper: bool,
        tight_abs: float = TIGHT_ABS,
        tight: bool = True,
    ) -> _Proof:
        p = prove_bound(
            fun,
            a,
            b,
            lip,
            limit,
            upper,
            tight=tight,
            tight_abs=tight_abs,
            tight_evaluations=run.tight_evaluations,
            max_evaluations=budget,
        )
        run.evaluations += p.evaluations
        return p

    def report(name: str, p: _Proof, limit: float, fix: str) -> None:
        if p.status != "ok":
            value = p.extreme if p.status == "violated" else p.bound
            agent = f"agent {int(hull[p.arg_extreme])}"
            run.violations.append(
                Violation(name, p.status, value, limit, p.t_extreme, k, agent, fix)
            )

    if scenario.dim == 2:
        assert lim.max_force_N is not None
        force = _reduce(lambda t: mass * (np.linalg.norm(accel(t), axis=-1) + pad), largest=True)
        p = prove(force, mass * jerk, lim.max_force_N, upper=True)
        agent = int(hull[p.arg_extreme])
        run.phases.append(PhaseFigures(k, p.bound, None, None, None, agent, p.t_extreme))
        run.force.update(p.bound, p.t_extreme, agent, lower=False)
        report("force", p, lim.max_force_N, dur_fix)
        return

    assert lim.max_thrust_N is not None and lim.min_thrust_N is not None
    assert lim.max_tilt_rad is not None
    tan_t = math.tan(lim.max_tilt_rad)

    def lifted(t: np.ndarray) -> np.ndarray:
        w = accel(t)
        w[..., 2] += g
        return w

    def tilt_excess(t: np.ndarray) -> np.ndarray:
        w = lifted(t)
        return np.linalg.norm(w[..., :2], axis=-1) - tan_t * w[..., 2] + (1.0 + tan_t) * pad

    def tilt_deg(t: np.ndarray) -> np.ndarray:
        w = lifted(t)
        return np.degrees(np.arctan2(np.linalg.norm(w[..., :2], axis=-1), w[..., 2]))

    thrust_up = _reduce(lambda t: mass * (np.linalg.norm(lifted(t), axis=-1) + pad), largest=True)
    thrust_lo = _reduce(lambda t: mass * (lifted(t)[..., 2] - pad), largest=False)
    pu = prove(thrust_up, mass * jerk, lim.max_thrust_N, upper=True)
    pl = prove(thrust_lo, mass * jerk, lim.min_thrust_N, upper=False)
    # |d/dt (|a_xy| - tan (a_z + g))| <= (1 + tan) |jerk|
    pt = prove(_reduce(tilt_excess, largest=True), (1.0 + tan_t) * jerk, 0.0, True, tight=False)
    # the reported tilt: |d/dt angle(w)| <= |w'| / |w| <= jerk / min (a_z + g)
    w_min = pl.bound / mass
    lip_deg = math.degrees(jerk / w_min) if w_min > 0 else math.inf
    # the angle between w and w + d is at most asin(|d| / |w|) <= (pi / 2) |d| / |w|
    pad_deg = math.degrees(0.5 * math.pi * pad / w_min) if w_min > 0 else math.inf
    tilt_limit = math.degrees(lim.max_tilt_rad)
    pa = prove(
        _reduce(lambda t: tilt_deg(t) + pad_deg, largest=True),
        lip_deg,
        tilt_limit,
        upper=True,
        tight_abs=1e-3,
    )
    au, al = int(hull[pu.arg_extreme]), int(hull[pl.arg_extreme])
    run.phases.append(PhaseFigures(k, None, pu.bound, pl.bound, pa.bound, au, pu.t_extreme))
    run.thrust_up.update(pu.bound, pu.t_extreme, au, lower=False)
    run.thrust_lo.update(pl.bound, pl.t_extreme, al, lower=True)
    run.tilt.update(pa.bound, pa.t_extreme, int(hull[pa.arg_extreme]), lower=False)
    if pt.status != "ok":
        run.violations.append(
            Violation(
                "tilt",
                pt.status,
                max(pa.extreme, tilt_limit),
                tilt_limit,
                pt.t_extreme,
                k,
                f"agent {int(hull[pt.arg_extreme])}",
                dur_fix + " (or raise limits.max_tilt_deg)",
            )
        )
    report("max_thrust", pu, lim.max_thrust_N, dur_fix)
    report("min_thrust", pl, lim.min_thrust_N, dur_fix)


def _phase_accel_bound(ph: Phase, Y0: np.ndarray) -> float:
    """A bound on |x''(t)| over a phase for points with body coordinates Y0 (m, shape (P, dim)),
    m/s^2: x'' = x_ss s'^2 + x_s s'' with the path bounds of :mod:`service.path_bounds`."""
    b1, b2, _ = ph.timing.derivative_bounds
    T = ph.duration_s
    pb = path_bounds(ph, Y0)
    with np.errstate(over="ignore", invalid="ignore"):
        s1, s2 = b1 / T, b2 / T**2
        acc = s2 * pb.p1 + s1 * s1 * pb.p2
    return float(np.max(acc, initial=0.0))


def _dq_bound(ph: Phase) -> float:
    """A bound on |Q'(t)| (spectral norm) over a phase, 1/s: the speed of a unit body offset
    relative to the centre, s_1 u_1 (:func:`service.path_bounds.unit_path_bounds`)."""
    b1 = ph.timing.derivative_bounds[0]
    return b1 / ph.duration_s * unit_path_bounds(ph)[0]


def _prove_kinematics(
    run: _Run,
    scenario: Scenario,
    m: MotionMap,
    stats: ReferenceStats,
    k: int,
    tmin: float | None,
) -> None:
    """Horizontal speed, climb and descent rates and horizontal acceleration over phase k.

    Each is convex (|v_xy|, |a_xy|: a norm of an affine function of X) or affine (v_z) in the
    reference position, so the swarm's extreme points give its maximum over every agent, the
    box centre included (it is a convex combination of them).  Between samples:
    |d/dt |v_xy||, |d/dt v_z| <= |a| (bounded by :func:`_phase_accel_bound`) and
    |d/dt |a_xy|| <= |jerk| (:func:`_phase_bounds`); a point up to the hull's slack beyond the
    kept ones moves at most |Q'| slack faster and accelerates at most |Q''| slack more.
    """
    lim = scenario.limits
    hull = stats.hull
    HX = scenario.positions[hull]
    ph = m.phases[k]
    a, b = ph.t0_s, ph.t1_s
    slack = stats.hull_slack_m
    Y_hull = box_frame(HX, np.asarray(m.reference_center), m.reference_yaw_rad)
    _, jerk = _phase_bounds(m, ph, Y_hull)
    acc = _phase_accel_bound(ph, Y_hull)
    # the vertical part is linear in s (the yaw is about z): x_z = c_z(s) + S_z(s) y_z, so
    # |a_z| <= max|s''| (|dc_z| + |dS_z y_z|), far tighter for level flight
    acc_z = acc
    if m.dim == 3 and ph.control is None:
        b2 = ph.timing.derivative_bounds[1]
        dS_z = ph.end.scale[2] - ph.start.scale[2]
        dc_z = ph.end.center[2] - ph.start.center[2]
        with np.errstate(over="ignore", invalid="ignore"):
            reach = float(np.max(np.abs(dS_z * Y_hull[:, 2]), initial=0.0))
            acc_z = b2 / ph.duration_s**2 * (abs(dc_z) + reach)
    if slack > 0:
        jerk += slack * _offset_jerk_bound(ph)
        acc += slack * _ddq_bound(ph)
        acc_z += slack * _ddq_bound(ph)
    v_pad = slack * _dq_bound(ph) if slack > 0 else 0.0
    a_pad = slack * _ddq_bound(ph) if slack > 0 else 0.0
    budget = int(
        min(MAX_EVALUATIONS, max(2 * INITIAL_INTERVALS, POINT_EVALUATIONS // max(1, len(HX))))
    )
    chunk = max(1, CHUNK_VALUES // max(1, HX.size))

    def states(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(over="ignore", invalid="ignore"):
            parts = [
                phase_state(m, k, t[i : i + chunk]).apply(HX)[1:] for i in range(0, len(t), chunk)
            ]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    dur = (
        f"lengthen phase {k} to at least {tmin:.4f} s (its shortest feasible duration), "
        "or omit duration_s to get it"
        if tmin
        else f"lengthen phase {k}"
    )
    checks: list[tuple[str, str, float | None, Callable[[np.ndarray], np.ndarray], float]] = [
        (
            "speed_xy",
            "max_speed_xy_mps",
            lim.max_speed_xy_mps,
            lambda t: np.linalg.norm(states(t)[0][..., :2], axis=-1) + v_pad,
            acc,
        ),
        (
            "acc_xy",
            "max_acc_xy_mps2",
            lim.max_acc_xy_mps2,
            lambda t: np.linalg.norm(states(t)[1][..., :2], axis=-1) + a_pad,
            jerk,
        ),
    ]
    if m.dim == 3:
        checks += [
            (
                "speed_up",
                "max_speed_up_mps",
                lim.max_speed_up_mps,
                lambda t: states(t)[0][..., 2] + v_pad,
                acc_z,
            ),
            (
                "speed_down",
                "max_speed_down_mps",
                lim.max_speed_down_mps,
                lambda t: -states(t)[0][..., 2] + v_pad,
                acc_z,
            ),
        ]
    for name, key, limit, values, lip in checks:
        if limit is None:
            continue
        p = prove_bound(
            _reduce(values, largest=True),
            a,
            b,
            lip,
            limit,
            upper=True,
            tight=True,
            tight_evaluations=run.tight_evaluations,
            max_evaluations=budget,
        )
        run.evaluations += p.evaluations
        agent = int(hull[p.arg_extreme])
        getattr(run, name).update(p.bound, p.t_extreme, agent, lower=False)
        if p.status != "ok":
            value = p.extreme if p.status == "violated" else p.bound
            run.violations.append(
                Violation(
                    name,
                    p.status,
                    value,
                    limit,
                    p.t_extreme,
                    k,
                    f"agent {agent}",
                    f"{dur} (the limit is limits.{key}, {limit:g})",
                )
            )


def _path_rate(ph: Phase, Y0: np.ndarray) -> float:
    """max |dx/ds| over a phase for points with body coordinates Y0 (m, shape (P, dim)), m
    (:func:`service.path_bounds.path_bounds`)."""
    return float(np.max(path_bounds(ph, Y0).p1, initial=0.0))


def _prove_clearances(
    run: _Run,
    scenario: Scenario,
    m: MotionMap,
    k: int,
    rounding: float,
    interval: tuple[float, float] | None = None,
) -> None:
    """Obstacle and domain clearance of the swarm's containment box over phase k (or over the
    part ``interval`` = (a, b), s of mission time, of it).

    The box is inflated by radius + tracking budget, and the proof asks for a further
    ``rounding`` m (the flown positions' floating-point error): a clearance short of it only
    because of rounding is ``unproven``, not ``violated``.  Reported figures have the rounding
    subtracted.  A pure translation is exact (the swept region); otherwise samples plus the
    Lipschitz bound in the phase's progress s (every corner moves at most ``rate`` m per unit s).
    """
    world = scenario.world
    if not world.obstacles and world.domain is None:
        return
    ph = m.phases[k]
    a, b = (ph.t0_s, ph.t1_s) if interval is None else interval
    dim = m.dim
    size = scenario.start.size
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * dim, indexing="ij")).reshape(dim, -1).T
    rate = _path_rate(ph, signs * size / 2.0)
    infl = scenario.inflation_m
    translation = (
        ph.control is None and ph.start.yaw_rad == ph.end.yaw_rad and ph.start.scale == ph.end.scale
    )
    ca, cb = np.asarray(ph.start.center, dtype=float), np.asarray(ph.end.center, dtype=float)
    if interval is not None and translation:  # the part of the segment flown in [a, b]
        ca, cb = _box_pose(phase_state(m, k, np.array([a, b])), m, size)[0]
    half = np.asarray(ph.start.scale) * size / 2.0

    def progress(t: np.ndarray) -> np.ndarray:
        return ph.timing.derivatives_array(np.clip((t - a) / ph.duration_s, 0.0, 1.0))[0]

    def boxes(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        with np.errstate(over="ignore", invalid="ignore"):
            c, y, h = _box_pose(phase_state(m, k, t), m, size)
        ok = np.isfinite(c).all(axis=1) & np.isfinite(y) & np.isfinite(h).all(axis=1)
        return c, y, h, ok

    def prove(
        name: str,
        fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
        exact: float | None,
        binding: Callable[[int], str],
        fix: str,
    ) -> tuple[float, float, int]:
        if exact is not None and exact - infl >= rounding:  # exact minimum, proven clear
            t = np.linspace(a, b, INITIAL_INTERVALS + 1)
            f, arg = fun(t)
            run.evaluations += len(t)
            i = int(np.nanargmin(f)) if np.isfinite(f).any() else 0
            return exact - infl - rounding, float(t[i]), int(arg[i])
        p = prove_bound(
            fun,
            a,
            b,
            rate,
            rounding,
            upper=False,
            tight=True,
            measure=progress,
            tight_evaluations=run.tight_evaluations,
        )
        run.evaluations += p.evaluations
        status = p.status
        if status == "violated" and math.isfinite(p.extreme) and p.extreme >= 0.0:
            status = "unproven"  # short of the rounding bound only
        if status != "ok":
            value = p.extreme if status == "violated" else p.bound - rounding
            run.violations.append(
                Violation(name, status, value, 0.0, p.t_extreme, k, binding(p.arg_extreme), fix)
            )
        return p.bound - rounding, p.t_extreme, p.arg_extreme

    if world.obstacles:

        def clearance(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            c, y, h, ok = boxes(t)
            d = np.full(len(t), np.nan)
            idx = np.zeros(len(t), dtype=int)
            if ok.any():
                d[ok], idx[ok] = world.obstacle_clearance(c[ok], y[ok], h[ok])
            return d - infl, idx

        exact = None
        if translation:
            res = translation_obstacle_clearance(world, ca, cb, ph.start.yaw_rad, half)
            exact = None if res is None else res[0]
        value, t_s, arg = prove(
            "obstacle",
            clearance,
            exact,
            lambda i: f"obstacle {world.obstacles[i].name!r}",
            f"route phase {k} around the obstacle, or contract the swarm more before it",
        )
        if exact is not None and res is not None and exact - infl >= rounding:
            arg = res[1]
        run.obstacle.update(value, t_s, arg, lower=True)
    if world.domain is not None:

        def dom(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            c, y, h, ok = boxes(t)
            d = np.full(len(t), np.nan)
            if ok.any():
                d[ok] = world.domain_clearance(c[ok], y[ok], h[ok])
            return d - infl, np.zeros(len(t), dtype=int)

        exact = None
        if translation:
            exact = translation_domain_clearance(world, ca, cb, ph.start.yaw_rad, half)
        value, t_s, _ = prove(
            "domain",
            dom,
            exact,
            lambda i: "domain boundary",
            f"keep phase {k}'s box inside the domain",
        )
        run.domain.update(value, t_s, 0, lower=True)


def _goal_error(scenario: Scenario, pose: BoxPose, below: bool = False) -> tuple[float, list[str]]:
    """How far ``pose``'s box is from the goal box (m; and what differs).  below: the box may
    lie straight below the goal (its centre's z lower), as a fleet that has begun its landing."""
    goal = scenario.goal
    d = np.asarray(pose.center) - goal.center
    if below and d[-1] < 0.0:
        d[-1] = 0.0
    err = float(np.linalg.norm(d))
    problems = []
    if not err <= GOAL_TOL:
        problems.append(f"the final centre {list(pose.center)} is {err:.6g} m from the goal centre")
    if goal.size is not None:
        final_size = np.asarray(pose.scale) * scenario.start.size
        size_err = float(np.max(np.abs(final_size - goal.size)))
        err = max(err, size_err)
        if not size_err <= GOAL_TOL:
            problems.append(f"the final size {final_size.tolist()} differs from goal.size")
    if goal.yaw_rad is not None:
        yaw_err = abs(math.remainder(pose.yaw_rad - goal.yaw_rad, 2 * math.pi))
        if not yaw_err <= GOAL_TOL:
            problems.append(
                f"the final yaw differs from goal.yaw_deg by {math.degrees(yaw_err):.4g} deg"
            )
    return err, problems


def _check_goal(run: _Run, scenario: Scenario, m: MotionMap) -> float:
    """The final box (final pose x start size) is the goal box; returns the error, m.

    With ``"end": "land"`` the map may end with vertical descents (the landing): the goal must be
    the pose they start from, the fleet reaching the goal box and landing straight below it; a
    map whose first pose already lies straight below the goal (a resume during the landing) may
    descend from there."""
    poses = [m.initial_pose] + [ph.end for ph in m.phases]
    j = len(poses) - 1
    if scenario.end == "land":
        while (
            j > 0
            and _vertical(m.phases[j - 1].start, m.phases[j - 1].end)
            and (m.phases[j - 1].end.center[2] < m.phases[j - 1].start.center[2])
        ):
            j -= 1
    best: tuple[float, list[str], int] | None = None
    for i in range(j, len(poses)):
        err, problems = _goal_error(scenario, poses[i], below=i == 0 and scenario.end == "land")
        if best is None or err < best[0]:
            best = (err, problems, i)
    assert best is not None
    err, problems, i = best
    if problems:
        run.violations.append(
            Violation(
                "goal",
                "violated",
                err,
                GOAL_TOL,
                m.phases[i - 1].t1_s if i > 0 else 0.0,
                max(i - 1, 0),
                "final box",
                "; ".join(problems) + ": end the route at the goal box",
            )
        )
    return err


def _assemble(
    scenario: Scenario,
    m: MotionMap,
    stats: ReferenceStats,
    run: _Run,
    an: _Analytic,
    goal_err: float,
) -> Certificate:
    """The certificate from the steps' figures."""
    two, three = m.dim == 2, m.dim == 3
    lim = scenario.limits
    obstacles, domain = scenario.world.obstacles, scenario.world.domain is not None
    return Certificate(
        ok=not run.violations,
        method=(
            "analytic extrema for det Q and singular values (phase boundaries); samples plus "
            "Lipschitz bounds from closed-form jerk and speed bounds, refined adaptively, for "
            "actuators and clearances; every figure a proven bound, with a floating-point "
            "rounding bound on the flown positions"
        ),
        min_det_Q=an.min_det,
        min_det_Q_t_s=an.min_det_t,
        min_sigma_Q=an.min_sigma,
        min_separation_m=an.min_sep,
        min_separation_t_s=an.min_sep_t,
        closest_pair=list(stats.closest_pair) if stats.closest_pair else None,
        max_separation_m=an.max_sep,
        max_separation_t_s=an.max_sep_t,
        max_force_N=run.force.value if two else None,
        max_force_t_s=run.force.t_s if two else None,
        max_force_agent=run.force.arg if two else None,
        max_thrust_N=run.thrust_up.value if three else None,
        min_thrust_N=run.thrust_lo.value if three else None,
        max_thrust_t_s=run.thrust_up.t_s if three else None,
        min_thrust_t_s=run.thrust_lo.t_s if three else None,
        max_tilt_deg=run.tilt.value if three else None,
        max_tilt_t_s=run.tilt.t_s if three else None,
        min_obstacle_clearance_m=run.obstacle.value if obstacles else None,
        min_obstacle_clearance_t_s=run.obstacle.t_s if obstacles else None,
        closest_obstacle=obstacles[max(run.obstacle.arg, 0)].name if obstacles else None,
        min_domain_clearance_m=run.domain.value if domain else None,
        min_domain_clearance_t_s=run.domain.t_s if domain else None,
        goal_error_m=goal_err,
        evaluations=run.evaluations,
        phases=run.phases,
        violations=run.violations,
        max_speed_xy_mps=_figure(run.speed_xy, lim.max_speed_xy_mps),
        max_speed_up_mps=_figure(run.speed_up, lim.max_speed_up_mps),
        max_speed_down_mps=_figure(run.speed_down, lim.max_speed_down_mps),
        max_acc_xy_mps2=_figure(run.acc_xy, lim.max_acc_xy_mps2),
    )


def _figure(worst: _Worst, limit: float | None) -> float | None:
    """A kinematic figure: the proven worst (0 when nothing moved), or None without a limit."""
    if limit is None:
        return None
    return max(worst.value, 0.0) if not math.isnan(worst.value) else worst.value


_FIGURES = (
    "min_det_Q",
    "min_sigma_Q",
    "min_separation_m",
    "max_separation_m",
    "max_force_N",
    "max_thrust_N",
    "min_thrust_N",
    "max_tilt_deg",
    "min_obstacle_clearance_m",
    "min_domain_clearance_m",
    "goal_error_m",
    *_KINEMATIC_FIGURES,
)


def _non_finite_figures(cert: Certificate) -> list[str]:
    """Names of the reported figures that are NaN or infinite (None means not applicable)."""
    bad = [f for f in _FIGURES if (v := getattr(cert, f)) is not None and not math.isfinite(v)]
    for ph in cert.phases:
        for name in ("peak_force_N", "peak_thrust_N", "min_thrust_N", "max_tilt_deg"):
            v = getattr(ph, name)
            if v is not None and not math.isfinite(v):
                bad.append(f"phases[{ph.index}].{name}")
    return bad


def _phase_of(m: MotionMap, t: float) -> int:
    for k, ph in enumerate(m.phases):
        if t <= ph.t1_s:
            return k
    return len(m.phases) - 1
