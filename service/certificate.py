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
- Force (2-D) and upper thrust (3-D) are convex in X, so their maximum over the swarm is at the
  hull's vertices (exact, independent of N).  So is the tilt condition (3-D),
  |a_xy| - tan(theta_max) (a_z + g) <= 0: a norm of an affine function minus an affine one.
  The lower thrust bound uses the vertical component:
  |m (a + g e_z)| >= m (a_z + g), affine in X, so its minimum is also at a vertex; it is exact
  when the horizontal acceleration of the worst agent is zero, conservative otherwise.
- Obstacles and domain: by the paper's Observation 1, the image of the start box (a rotated
  rectangle, a prism in 3-D) contains every agent; it is inflated by radius + tracking budget.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import MotionMap, Phase
from service.scenario import GRAVITY_MPS2, Scenario
from service.swarm import ReferenceStats, box_frame

INITIAL_INTERVALS = 64
"""Samples per phase before refinement."""
REFINE_FACTOR = 8
"""Each refinement round splits a pending interval into this many."""
REFINE_ROUNDS = 7
"""Refinement rounds before a bound still within its slack is declared unproven."""
MAX_EVALUATIONS = 400_000
"""Evaluation budget per constraint per phase (bounded cost whatever the plan)."""
GOAL_TOL = 1e-9
"""Goal pose tolerance (m for centre and size, rad for yaw)."""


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

    def to_dict(self) -> dict[str, Any]:
        """JSON form (infinities become None)."""
        out = asdict(self)
        return _clean(out)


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
) -> _Proof:
    """Prove f(t) <= limit (upper) or f(t) >= limit (not upper) for all t in [a, b].

    fun: times, s, shape (K,) -> (values shape (K,), binding index shape (K,)).
    a, b: the interval, s; lipschitz: a bound on |f'|, unit of f per s; limit: unit of f.
    Returns the extreme sample, its time and binding index, the proven bound and a status
    (``ok``, ``violated`` or ``unproven``).
    """
    sign = 1.0 if upper else -1.0
    t = np.linspace(a, b, INITIAL_INTERVALS + 1)
    f, arg = fun(t)
    g = sign * f
    lim = sign * limit
    evals = len(t)
    k = int(np.argmax(g))
    best, t_best, arg_best = float(g[k]), float(t[k]), int(arg[k])
    lo, hi, glo, ghi = t[:-1], t[1:], g[:-1], g[1:]
    done_bound = -math.inf
    for _ in range(REFINE_ROUNDS):
        ub = 0.5 * (glo + ghi) + 0.5 * lipschitz * (hi - lo)
        pend = ub > lim
        if not pend.any() or best > lim or evals > MAX_EVALUATIONS:
            break
        if (~pend).any():
            done_bound = max(done_bound, float(ub[~pend].max()))
        lo, hi, glo, ghi = lo[pend], hi[pend], glo[pend], ghi[pend]
        frac = np.arange(1, REFINE_FACTOR) / REFINE_FACTOR
        tn = (lo[:, None] + (hi - lo)[:, None] * frac[None, :]).ravel()
        fn, an = fun(tn)
        gn = sign * fn
        evals += len(tn)
        j = int(np.argmax(gn))
        if gn[j] > best:
            best, t_best, arg_best = float(gn[j]), float(tn[j]), int(an[j])
        gm = gn.reshape(len(lo), REFINE_FACTOR - 1)
        tm = tn.reshape(len(lo), REFINE_FACTOR - 1)
        pts_t = np.concatenate([lo[:, None], tm, hi[:, None]], axis=1)
        pts_g = np.concatenate([glo[:, None], gm, ghi[:, None]], axis=1)
        lo, hi = pts_t[:, :-1].ravel(), pts_t[:, 1:].ravel()
        glo, ghi = pts_g[:, :-1].ravel(), pts_g[:, 1:].ravel()
    ub = 0.5 * (glo + ghi) + 0.5 * lipschitz * (hi - lo)
    bound = max(done_bound, float(ub.max()) if ub.size else -math.inf, best)
    if best > lim:
        status = "violated"
    elif bound <= lim:
        status = "ok"
    else:
        status = "unproven"
    return _Proof(sign * best, t_best, arg_best, sign * bound, status, evals)


def _phase_bounds(
    m: MotionMap, ph: Phase, Y0: np.ndarray
) -> tuple[float, float]:
    """Speed and jerk bounds over one phase for points with body coordinates Y0.

    Y0: R(psi0)^T (X - Xbar), m, shape (P, dim).  Returns (max speed m/s, max jerk m/s^3), each
    the largest over the points, from the closed-form expansions of x' and x''' (module doc).
    """
    b1, b2, b3 = ph.timing.derivative_bounds
    T = ph.duration_s
    s1, s2, s3 = b1 / T, b2 / T**2, b3 / T**3
    Sa, Sb = np.asarray(ph.start.scale), np.asarray(ph.end.scale)
    B = np.maximum(np.linalg.norm(Sa * Y0, axis=1), np.linalg.norm(Sb * Y0, axis=1))
    e = np.linalg.norm((Sb - Sa) * Y0, axis=1)
    dc = float(np.linalg.norm(np.subtract(ph.end.center, ph.start.center)))
    dp = abs(ph.end.yaw_rad - ph.start.yaw_rad)
    speed = s1 * (dc + dp * B + e)
    jerk = (
        s3 * (dc + dp * B + e)
        + 3.0 * s1 * s2 * (dp * dp * B + 2.0 * dp * e)
        + s1**3 * (dp**3 * B + 3.0 * dp * dp * e)
    )
    return float(speed.max()), float(jerk.max())


def box_pose_at(
    m: MotionMap, start_size: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The containment box's centre (K, dim) m, yaw (K,) rad and half sizes (K, dim) m at t.

    Derived from the evaluator's Q and D: the centre is Q Xbar + D, and since
    Q R(psi0) = R(psi) diag(S), the yaw and stretch follow from Q's first columns.
    """
    st = affine_state(m, t)
    xbar = np.asarray(m.reference_center)
    center = st.Q @ xbar + st.D
    c0, s0 = math.cos(m.reference_yaw_rad), math.sin(m.reference_yaw_rad)
    R0 = np.eye(m.dim)
    R0[0, 0], R0[0, 1], R0[1, 0], R0[1, 1] = c0, -s0, s0, c0
    M = st.Q @ R0  # = R(psi) diag(S): column k is S_k times the box's k-th axis
    S = np.linalg.norm(M, axis=1)
    yaw = np.arctan2(M[:, 1, 0], M[:, 0, 0])
    return center, yaw, S * start_size[None, :] / 2.0


def certify(
    scenario: Scenario,
    m: MotionMap,
    stats: ReferenceStats,
    min_durations: list[float | None] | None = None,
) -> Certificate:
    """Prove a plan safe for all t in [0, T], or list what fails.

    scenario: the validated scenario; m: its motion map; stats: reference figures of its agents;
    min_durations: per phase, the shortest feasible duration, s (for the suggested fixes).
    """
    lim = scenario.limits
    dim = m.dim
    X = scenario.positions
    hull = stats.hull
    HX = X[hull]
    violations: list[Violation] = []
    evaluations = 0
    mass = scenario.mass_kg
    g = GRAVITY_MPS2
    boundaries = np.array([0.0] + [ph.t1_s for ph in m.phases])

    # --- homeomorphism, separation, staying together (analytic: extremes at boundaries) ---
    grid = np.unique(np.concatenate([boundaries, np.linspace(0.0, m.duration_s, 257)]))
    Qs = affine_state(m, grid).Q
    sv = np.linalg.svd(Qs, compute_uv=False)  # (K, dim), descending
    dets = np.prod(sv, axis=1) * np.sign(np.linalg.det(Qs))
    k_det = int(np.argmin(dets))
    k_min = int(np.argmin(sv[:, -1]))
    k_max = int(np.argmax(sv[:, 0]))
    if dets[k_det] <= 0:
        violations.append(
            Violation("fold", "violated", float(dets[k_det]), 0.0, float(grid[k_det]),
                      _phase_of(m, grid[k_det]), "det Q", "keep every scale > 0")
        )
    min_sep = max_sep = None
    min_sep_t = max_sep_t = None
    if stats.closest_pair is not None:
        min_sep = float(sv[k_min, -1]) * stats.min_spacing_m - 2 * lim.tracking_error_m
        min_sep_t = float(grid[k_min])
        if min_sep < lim.min_separation_m:
            i, j = stats.closest_pair
            gap = lim.min_separation_m + 2 * lim.tracking_error_m
            need = gap / stats.min_spacing_m
            violations.append(
                Violation(
                    "separation", "violated", min_sep, lim.min_separation_m, min_sep_t,
                    _phase_of(m, min_sep_t), f"agents {i} and {j}",
                    f"contract less (every scale >= {need:.4g}) or space the agents further "
                    f"apart (at least {gap / sv[k_min, -1]:.4g} m)",
                )
            )
        max_sep = float(sv[k_max, 0]) * stats.diameter_m + 2 * lim.tracking_error_m
        max_sep_t = float(grid[k_max])
        if lim.max_separation_m is not None and max_sep > lim.max_separation_m:
            a, b = stats.diameter_pair or (0, 0)
            violations.append(
                Violation(
                    "max_separation", "violated", max_sep, lim.max_separation_m, max_sep_t,
                    _phase_of(m, max_sep_t), f"agents {a} and {b}",
                    "stretch the swarm less or raise limits.max_separation_m",
                )
            )

    # --- actuators and clearances, phase by phase ---
    xbar = np.asarray(m.reference_center)
    Y_hull = box_frame(HX, xbar, m.reference_yaw_rad)
    half0 = scenario.start.size / 2.0
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * dim, indexing="ij")).reshape(dim, -1).T
    Y_corners = signs * half0
    infl = scenario.inflation_m

    def accel(t: np.ndarray) -> np.ndarray:
        st = affine_state(m, t)
        return np.einsum("kij,hj->khi", st.ddQ, HX) + st.ddD[:, None, :]

    world = scenario.world
    phases: list[PhaseFigures] = []
    worst_force = (-math.inf, 0.0, -1)
    worst_up = (-math.inf, 0.0, -1)
    worst_lo = (math.inf, 0.0, -1)
    worst_ob = (math.inf, 0.0, -1)
    worst_dom = (math.inf, 0.0)
    worst_tilt = (-math.inf, 0.0)
    for k, ph in enumerate(m.phases):
        a, b = ph.t0_s, ph.t1_s
        _, jerk = _phase_bounds(m, ph, Y_hull)
        speed, _ = _phase_bounds(m, ph, Y_corners)
        tmin = min_durations[k] if min_durations else None
        dur_fix = (
            f"lengthen phase {k} to at least {tmin:.4f} s (its shortest feasible duration), "
            f"or omit duration_s to get it"
            if tmin
            else f"lengthen phase {k}"
        )
        if dim == 2:
            assert lim.max_force_N is not None

            def force(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                f = mass * np.linalg.norm(accel(t), axis=-1)
                i = np.argmax(f, axis=1)
                return f[np.arange(len(t)), i], i

            p = prove_bound(force, a, b, mass * jerk, lim.max_force_N, upper=True)
            evaluations += p.evaluations
            agent = int(hull[p.arg_extreme])
            phases.append(PhaseFigures(k, p.extreme, None, None, None, agent, p.t_extreme))
            if p.extreme > worst_force[0]:
                worst_force = (p.extreme, p.t_extreme, agent)
            if p.status != "ok":
                violations.append(
                    Violation("force", p.status, p.extreme if p.status == "violated" else p.bound,
                              lim.max_force_N, p.t_extreme, k, f"agent {agent}", dur_fix)
                )
        else:
            assert lim.max_thrust_N is not None and lim.min_thrust_N is not None

            def thrust_up(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                w = accel(t)
                w[..., 2] += g
                f = mass * np.linalg.norm(w, axis=-1)
                i = np.argmax(f, axis=1)
                return f[np.arange(len(t)), i], i

            def thrust_lo(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                f = mass * (accel(t)[..., 2] + g)
                i = np.argmin(f, axis=1)
                return f[np.arange(len(t)), i], i

            assert lim.max_tilt_rad is not None
            tan_t = math.tan(lim.max_tilt_rad)

            def tilt_excess(t: np.ndarray, tan_t: float = tan_t) -> tuple[np.ndarray, np.ndarray]:
                w = accel(t)
                f = np.linalg.norm(w[..., :2], axis=-1) - tan_t * (w[..., 2] + g)
                i = np.argmax(f, axis=1)
                return f[np.arange(len(t)), i], i

            pu = prove_bound(thrust_up, a, b, mass * jerk, lim.max_thrust_N, upper=True)
            pl = prove_bound(thrust_lo, a, b, mass * jerk, lim.min_thrust_N, upper=False)
            # |d/dt (|a_xy| - tan (a_z + g))| <= (1 + tan) |jerk|
            pt = prove_bound(tilt_excess, a, b, (1.0 + tan_t) * jerk, 0.0, upper=True)
            evaluations += pu.evaluations + pl.evaluations + pt.evaluations
            au, al = int(hull[pu.arg_extreme]), int(hull[pl.arg_extreme])
            tilt_deg, tilt_t = _max_tilt_deg(accel, a, b, g)
            phases.append(
                PhaseFigures(k, None, pu.extreme, pl.bound, tilt_deg, au, pu.t_extreme)
            )
            if tilt_deg > worst_tilt[0]:
                worst_tilt = (tilt_deg, tilt_t)
            if pt.status != "ok":
                at = int(hull[pt.arg_extreme])
                violations.append(
                    Violation("tilt", pt.status, max(tilt_deg, math.degrees(lim.max_tilt_rad)),
                              math.degrees(lim.max_tilt_rad), pt.t_extreme, k, f"agent {at}",
                              dur_fix + " (or raise limits.max_tilt_deg)")
                )
            if pu.extreme > worst_up[0]:
                worst_up = (pu.extreme, pu.t_extreme, au)
            if pl.bound < worst_lo[0]:
                worst_lo = (pl.bound, pl.t_extreme, al)
            for name, pr, agent, limit in (
                ("max_thrust", pu, au, lim.max_thrust_N),
                ("min_thrust", pl, al, lim.min_thrust_N),
            ):
                if pr.status != "ok":
                    violations.append(
                        Violation(name, pr.status,
                                  pr.extreme if pr.status == "violated" else pr.bound,
                                  limit, pr.t_extreme, k, f"agent {agent}", dur_fix)
                    )

        if world.obstacles:

            def clearance(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                c, y, h = box_pose_at(m, scenario.start.size, t)
                d, idx = world.obstacle_clearance(c, y, h)
                return d - infl, idx

            po = prove_bound(clearance, a, b, speed, 0.0, upper=False)
            evaluations += po.evaluations
            name = world.obstacles[po.arg_extreme].name
            if po.extreme < worst_ob[0]:
                worst_ob = (po.extreme, po.t_extreme, po.arg_extreme)
            if po.status != "ok":
                violations.append(
                    Violation(
                        "obstacle", po.status, po.extreme if po.status == "violated" else po.bound,
                        0.0, po.t_extreme, k, f"obstacle {name!r}",
                        f"route phase {k} around {name!r}, or contract the swarm more before it",
                    )
                )
        if world.domain is not None:

            def dom(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                c, y, h = box_pose_at(m, scenario.start.size, t)
                return world.domain_clearance(c, y, h) - infl, np.zeros(len(t), dtype=int)

            pd = prove_bound(dom, a, b, speed, 0.0, upper=False)
            evaluations += pd.evaluations
            if pd.extreme < worst_dom[0]:
                worst_dom = (pd.extreme, pd.t_extreme)
            if pd.status != "ok":
                violations.append(
                    Violation(
                        "domain", pd.status, pd.extreme if pd.status == "violated" else pd.bound,
                        0.0, pd.t_extreme, k, "domain boundary",
                        f"keep phase {k}'s box inside the domain",
                    )
                )

    # --- goal ---
    fin = m.final_pose
    goal = scenario.goal
    err = float(np.linalg.norm(np.asarray(fin.center) - goal.center))
    problems = []
    if err > GOAL_TOL:
        problems.append(f"the final centre {list(fin.center)} is {err:.6g} m from the goal centre")
    if goal.size is not None:
        final_size = np.asarray(fin.scale) * scenario.start.size
        size_err = float(np.max(np.abs(final_size - goal.size)))
        err = max(err, size_err)
        if size_err > GOAL_TOL:
            problems.append(f"the final size {final_size.tolist()} differs from goal.size")
    if goal.yaw_rad is not None:
        yaw_err = abs(math.remainder(fin.yaw_rad - goal.yaw_rad, 2 * math.pi))
        if yaw_err > GOAL_TOL:
            problems.append(
                f"the final yaw differs from goal.yaw_deg by {math.degrees(yaw_err):.4g} deg"
            )
    if problems:
        violations.append(
            Violation("goal", "violated", err, GOAL_TOL, m.duration_s, len(m.phases) - 1,
                      "final box", "; ".join(problems) + ": end the route at the goal box")
        )

    return Certificate(
        ok=not violations,
        method=(
            "analytic extrema for det Q and singular values (phase boundaries); samples plus "
            "Lipschitz bounds from closed-form jerk and speed bounds, refined adaptively, for "
            "actuators and clearances"
        ),
        min_det_Q=float(dets[k_det]),
        min_det_Q_t_s=float(grid[k_det]),
        min_sigma_Q=float(sv[k_min, -1]),
        min_separation_m=min_sep,
        min_separation_t_s=min_sep_t,
        closest_pair=list(stats.closest_pair) if stats.closest_pair else None,
        max_separation_m=max_sep,
        max_separation_t_s=max_sep_t,
        max_force_N=worst_force[0] if dim == 2 else None,
        max_force_t_s=worst_force[1] if dim == 2 else None,
        max_force_agent=worst_force[2] if dim == 2 else None,
        max_thrust_N=worst_up[0] if dim == 3 else None,
        min_thrust_N=worst_lo[0] if dim == 3 else None,
        max_thrust_t_s=worst_up[1] if dim == 3 else None,
        min_thrust_t_s=worst_lo[1] if dim == 3 else None,
        max_tilt_deg=worst_tilt[0] if dim == 3 else None,
        max_tilt_t_s=worst_tilt[1] if dim == 3 else None,
        min_obstacle_clearance_m=worst_ob[0] if scenario.world.obstacles else None,
        min_obstacle_clearance_t_s=worst_ob[1] if scenario.world.obstacles else None,
        closest_obstacle=(
            scenario.world.obstacles[worst_ob[2]].name if scenario.world.obstacles else None
        ),
        min_domain_clearance_m=worst_dom[0] if scenario.world.domain is not None else None,
        min_domain_clearance_t_s=worst_dom[1] if scenario.world.domain is not None else None,
        goal_error_m=err,
        evaluations=evaluations,
        phases=phases,
        violations=violations,
    )


def _max_tilt_deg(
    accel: Callable[[np.ndarray], np.ndarray], a: float, b: float, g: float
) -> tuple[float, float]:
    """Largest thrust tilt from the vertical on a grid of the phase [a, b] (s), deg, and when.

    accel: times (K,) -> hull vertices' accelerations (K, H, 3), m/s^2.  A reported figure; the
    tilt limit itself is proven by the Lipschitz bound in :func:`certify`.
    """
    t = np.linspace(a, b, 4 * INITIAL_INTERVALS + 1)
    w = accel(t)
    ang = np.degrees(np.arctan2(np.linalg.norm(w[..., :2], axis=-1), w[..., 2] + g))
    k, _ = np.unravel_index(int(np.argmax(ang)), ang.shape)
    return float(ang.max()), float(t[k])


def _phase_of(m: MotionMap, t: float) -> int:
    for k, ph in enumerate(m.phases):
        if t <= ph.t1_s:
            return k
    return len(m.phases) - 1
