"""The certified stop: each phase's brake rate, and the worst stopping time and distance.

A stop (:mod:`firmware_sim.stop`) re-times the rest of the current phase: the swarm keeps to
its certified path pose(s), s in [0, 1], so separation and clearances carry over from the plan's
certificate and only the actuator limits during the deceleration need a proof.  Derivation
(``docs/certificate.md``, "Certified stop"):

- On phase k an agent's position is x(s) (affine in its reference X), so with s = s(t)

      x'' = P1(s) s'' + P2(s) s'^2,      P1 = dx/ds (m),  P2 = d2x/ds2 (m).

  A brake has 0 <= s' <= r0 <= R_k (R_k = max_tau s'(tau) / T, the phase's largest path rate,
  1/s) and -beta <= s'' <= 0.  At a fixed s and X, x'' is linear in (s'', s'^2), and every
  actuator constraint (2-D |a| <= F/m; 3-D |a + g e_z| <= T_max/m, a_z + g >= T_min/m,
  |a_xy| <= tan(theta) (a_z + g)) is a convex set of a, so of (s'', s'^2).  Hence if the four
  corners of the box [-beta, 0] x [0, R_k^2] satisfy it at every s in [0, 1] and every agent,
  every brake with |s''| <= beta does.  Each constraint is convex in X too, so the swarm's
  extreme points (:func:`service.swarm.extreme_points`, with their slack) suffice.
- Each corner is a constant (s'', s'^2) =: (p, q); its acceleration p P1(s) + q P2(s) is
  evaluated by the onboard evaluator's own path (:func:`firmware_sim.evaluator.path_state`) and
  proven for all s by samples plus a Lipschitz bound in s (:func:`service.certificate.prove_bound`):
  |d/ds (p P1 + q P2)| <= |p| |P2| + q |P3| with, for body offset y0 (B = max(|S_a y0|, |S_b y0|),
  e = |dS y0|, dpsi the phase's yaw change), |P1| <= |dc| + dpsi B + e,
  |P2| <= dpsi^2 B + 2 dpsi e, |P3| <= dpsi^3 B + 3 dpsi^2 e.
- beta_k is the largest value so proven: the largest meeting every limit on a grid of s (closed
  forms per sample: a root of a quadratic in beta, or of a linear one; bounded by
  :data:`BRAKE_MAX_S2`), then proven for all s at that value less a small back-off; 0 if none of
  at least :data:`BRAKE_MIN_S2` is proven.

Stopping time and distance from an instant of phase k (proven bounds, per phase and worst):

- a brake lasts T_b = 2 r0 / beta <= 2 R_k / beta and runs s by 2 r0^2 / (3 beta) <= 2 R_k^2 /
  (3 beta) (and <= 1);
- where the brake would overrun the phase (g(tau) = s + 2 r0^2 / (3 beta) - 1 > 0), the stop
  finishes the phase: T (1 - tau_h) and 1 - s(tau_h).  The earliest such tau is bounded below on
  a grid with g's Lipschitz constant; with beta = 0 every instant finishes (time up to T);
- the distance an agent travels is at most max|P1| times the s travelled.

Pure: no I/O, no clocks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np

from firmware_sim.evaluator import path_state
from firmware_sim.motion_map import MotionMap, Phase
from firmware_sim.stop import next_brake
from service.certificate import (
    MAX_EVALUATIONS,
    POINT_EVALUATIONS,
    Certificate,
    Violation,
    prove_bound,
)
from service.path_bounds import path_bounds, unit_path_bounds
from service.scenario import GRAVITY_MPS2, Limits, Scenario
from service.swarm import ReferenceStats, box_frame

BRAKE_MAX_S2 = 1e6
"""Largest brake rate searched, 1/s^2 (a phase that does not move gets this one)."""
BRAKE_MIN_S2 = 1e-6
"""Smallest brake rate searched, 1/s^2: below it the phase's stops finish the phase instead."""
SEARCH_SAMPLES = 512
"""Intervals of the s grid on which the search looks for the largest brake rate."""
BRAKE_HEADROOM = 0.8
"""The fraction of the largest proven brake rate a map carries, 1: the deceleration steps in at
t_h, and a vehicle's feedback needs actuator room on top of the feed-forward to follow the step
(at the full rate the case study's agents saturated at 2 N and fell 5 to 13 mm behind)."""
BACKOFFS = (1e-3, 1e-2, 1e-1, 0.5)
"""Relative reductions of the searched brake rate tried, in turn, until one is proven."""
FINISH_GRID = 8192
"""Intervals of the tau grid bounding the earliest instant whose brake would overrun the phase."""


@dataclass(frozen=True)
class Actuators:
    """The actuator limits a brake must keep (the scenario's, SI units)."""

    dim: int
    """2 or 3."""
    mass_kg: float
    """Agent mass, kg."""
    limits: Limits
    """Force (2-D) or thrust and tilt (3-D) limits."""
    gravity_mps2: float = GRAVITY_MPS2
    """g, m/s^2 (3-D, ENU)."""

    @classmethod
    def of(cls, scenario: Scenario) -> Actuators:
        """The scenario's actuators."""
        return cls(scenario.dim, scenario.mass_kg, scenario.limits)


@dataclass(frozen=True)
class PhaseStop:
    """Stop figures of one phase (every stop whose t_h lies in it)."""

    index: int
    """Phase index k."""
    brake_s2: float
    """beta, the map's brake rate for the phase, 1/s^2 (0: its stops finish the phase)."""
    proven: bool
    """The actuator limits were proven for every brake with |s''| <= beta (True when beta = 0)."""
    max_path_rate_per_s: float
    """R_k, the phase's largest path rate ds/dt, 1/s."""
    finish_from_tau: float
    """A lower bound of the earliest tau_h from which a stop finishes the phase (the brake would
    overrun it), 1 (0 when beta = 0)."""
    worst_stop_time_s: float
    """A proven bound of the time from t_h to rest, s, over every t_h in the phase."""
    worst_stop_distance_m: float
    """A proven bound of the path length any agent travels from t_h to rest, m."""


@dataclass(frozen=True)
class StopFigures:
    """What is proven about a stop from any instant of a plan."""

    ok: bool
    """Every phase's brake is proven (a map's stops then never exceed the actuator limits)."""
    worst_stop_time_s: float
    """Over every instant of the plan, the longest time from t_h to rest, s (a proven bound)."""
    worst_stop_time_phase: int
    """The phase where it occurs."""
    worst_stop_distance_m: float
    """Over every instant and agent, the longest path travelled from t_h to rest, m (bound)."""
    worst_stop_distance_phase: int
    """The phase where it occurs."""
    evaluations: int
    """Samples the proofs evaluated (times x corners x constraints)."""
    phases: tuple[PhaseStop, ...]
    """Per-phase figures."""

    def to_dict(self) -> dict:
        """JSON form."""
        out = asdict(self)
        out["phases"] = [asdict(p) for p in self.phases]
        return out


def max_path_rate(ph: Phase) -> float:
    """R_k = max_tau s'(tau) / T, the phase's largest path rate, 1/s."""
    return ph.timing.derivative_bounds[0] / ph.duration_s


def brake_path_rate(m: MotionMap, k: int) -> float:
    """The largest path rate ds/dt a brake can have on phase k, 1/s: the phase's own
    :func:`max_path_rate` when it rests at both ends; in a moving segment (a blended map), where
    a brake runs in the segment's sigma through its boundaries, the segment's largest sigma
    rate, max_j L_j R_j, over L_k (:meth:`firmware_sim.motion_map.MotionMap.segment`)."""
    first, last = m.segment(k)[0], m.segment_end(k)
    if first == last:
        return max_path_rate(m.phases[k])
    R = max(m.segment(j)[2] * max_path_rate(m.phases[j]) for j in range(first, last + 1))
    return R / m.segment(k)[2]


@dataclass(frozen=True)
class _PathBounds:
    """Bounds of |d^j x / ds^j| over a phase, at the kept points and per unit of slack, m."""

    p1: float
    p2: float
    p3: float
    p1_unit: float
    p2_unit: float
    p3_unit: float


def _path_bounds(m: MotionMap, ph: Phase, HX: np.ndarray) -> _PathBounds:
    Y0 = box_frame(HX, np.asarray(m.reference_center), m.reference_yaw_rad)
    pb = path_bounds(ph, Y0)
    p1u, p2u, p3u = unit_path_bounds(ph)
    with np.errstate(over="ignore", invalid="ignore"):
        return _PathBounds(
            p1=float(np.max(pb.p1, initial=0.0)),
            p2=float(np.max(pb.p2, initial=0.0)),
            p3=float(np.max(pb.p3, initial=0.0)),
            p1_unit=p1u,
            p2_unit=p2u,
            p3_unit=p3u,
        )


def _corner_accelerations(
    m: MotionMap, k: int, HX: np.ndarray, sdd: float, sd2: float
) -> Callable[[np.ndarray], np.ndarray]:
    """s (K,) -> accelerations of HX at path rates (s'' = sdd 1/s^2, s'^2 = sd2 1/s^2),
    m/s^2, shape (K, H, dim), by the evaluator's path."""
    sd = math.sqrt(sd2)

    def accel(s: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            st = path_state(m, k, s, s, np.full(s.shape, sd), np.full(s.shape, sdd))
            return st.accelerations(HX)

    return accel


def _constraints(
    act: Actuators, pad: float
) -> list[tuple[str, Callable[[np.ndarray], np.ndarray], float, bool, float]]:
    """(name, accelerations (K, H, dim) -> values (K, H), limit, upper, Lipschitz factor).

    pad: m/s^2 by which a point up to the slack beyond the kept ones may differ.  The factor
    turns a bound on |da/ds| into one on the value's.
    """
    lim, mass, g = act.limits, act.mass_kg, act.gravity_mps2
    if act.dim == 2:
        assert lim.max_force_N is not None
        return [
            (
                "force",
                lambda a: mass * (np.linalg.norm(a, axis=-1) + pad),
                lim.max_force_N,
                True,
                mass,
            )
        ]
    assert lim.max_thrust_N is not None and lim.min_thrust_N is not None
    out = [
        (
            "max_thrust",
            lambda a: mass * (np.linalg.norm(a + np.array([0.0, 0.0, g]), axis=-1) + pad),
            lim.max_thrust_N,
            True,
            mass,
        ),
        ("min_thrust", lambda a: mass * (a[..., 2] + g - pad), lim.min_thrust_N, False, mass),
    ]
    if lim.max_tilt_rad is not None:
        tan_t = math.tan(lim.max_tilt_rad)
        out.append(
            (
                "tilt",
                lambda a: (
                    np.linalg.norm(a[..., :2], axis=-1)
                    - tan_t * (a[..., 2] + g)
                    + (1.0 + tan_t) * pad
                ),
                0.0,
                True,
                1.0 + tan_t,
            )
        )
    return out


def _norm_root(p: np.ndarray, h: np.ndarray, r: float) -> np.ndarray:
    """Largest beta >= 0 with |h - beta p| <= r, per sample (inf when p = 0; NaN when even
    beta = 0 fails).  p, h: (..., d); r: the bound."""
    pp = np.einsum("...i,...i->...", p, p)
    hp = np.einsum("...i,...i->...", h, p)
    c = np.einsum("...i,...i->...", h, h) - r * r
    sq = np.sqrt(np.maximum(hp * hp - pp * c, 0.0))
    # the larger root of pp b^2 - 2 hp b + c, in the form that does not cancel
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.where(hp >= 0.0, (hp + sq) / pp, c / (hp - sq))
    root = np.where(pp > 0.0, root, np.inf)
    return np.where(c <= 0.0, np.maximum(root, 0.0), np.nan)


def _tilt_root(p: np.ndarray, W: np.ndarray, tan_t: float) -> np.ndarray:
    """Largest beta >= 0 with |W_xy - beta p_xy| <= tan_t (W_z - beta p_z), per sample.

    The set of such beta is an interval containing 0 (a convex cone's section), whose end is
    where f(beta) = |W_xy - beta p_xy|^2 - tan_t^2 (W_z - beta p_z)^2 = A b^2 - 2 B b + C first
    turns positive: the larger root when A > 0; when A < 0 the direction -p is inside the cone
    (p_z < 0: no end) or inside the opposite one (p_z > 0: the smaller positive root, at most the
    apex W_z / p_z); when A = 0 the linear root.
    """
    t2 = tan_t * tan_t
    pxy, Wxy, pz, Wz = p[..., :2], W[..., :2], p[..., 2], W[..., 2]
    A = np.einsum("...i,...i->...", pxy, pxy) - t2 * pz * pz
    B = np.einsum("...i,...i->...", Wxy, pxy) - t2 * Wz * pz
    C = np.einsum("...i,...i->...", Wxy, Wxy) - t2 * Wz * Wz
    sq = np.sqrt(np.maximum(B * B - A * C, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        big = np.where(B >= 0.0, (B + sq) / A, C / (B - sq))  # A > 0: the larger root
        r1, r2 = (B + sq) / A, (B - sq) / A  # A < 0: both roots
        small = np.where((r1 > 0) & (r2 > 0), np.minimum(r1, r2), np.maximum(r1, r2))
        apex = np.where(pz > 0.0, Wz / pz, np.inf)
        lin = np.where(B < 0.0, C / (2.0 * B), np.inf)
    out = np.where(A > 0.0, big, np.where(A < 0.0, np.where(pz > 0.0, small, np.inf), lin))
    out = np.minimum(np.where(np.isnan(out), apex, out), apex)
    return np.where((C <= 0.0) & (Wz >= 0.0), np.maximum(out, 0.0), np.nan)


def _largest_on_samples(act: Actuators, A1: np.ndarray, A2: np.ndarray, R2: float) -> float:
    """The largest beta whose four corners of [-beta, 0] x [0, R2] meet every limit at the
    samples, 1/s^2 (closed forms per sample: a corner's acceleration is q A2 - beta A1); 0 when
    a corner with beta = 0 already fails.  A1, A2: P1 and P2 at the samples, m, (K, H, dim)."""
    lim, mass, g = act.limits, act.mass_kg, act.gravity_mps2
    best = math.inf
    for q in (0.0, R2):
        h = q * A2
        with np.errstate(over="ignore", invalid="ignore"):
            if act.dim == 2:
                assert lim.max_force_N is not None
                roots = [_norm_root(A1, h, lim.max_force_N / mass)]
            else:
                assert lim.max_thrust_N is not None and lim.min_thrust_N is not None
                W = h + np.array([0.0, 0.0, g])
                pz = A1[..., 2]
                spare = W[..., 2] - lim.min_thrust_N / mass
                lo = np.where(pz > 0.0, spare / np.where(pz > 0.0, pz, 1.0), np.inf)
                roots = [
                    _norm_root(A1, W, lim.max_thrust_N / mass),
                    np.where(spare >= 0, lo, np.nan),
                ]
                if lim.max_tilt_rad is not None:
                    roots.append(_tilt_root(A1, W, math.tan(lim.max_tilt_rad)))
        for r in roots:
            if not np.all(np.isfinite(r) | (r == np.inf)):
                return 0.0  # a corner fails even without braking (or a value is not finite)
            best = min(best, float(r.min()))
    return best


def prove_brake(
    m: MotionMap, k: int, HX: np.ndarray, act: Actuators, beta: float, slack_m: float = 0.0
) -> tuple[bool, int]:
    """Prove every brake of phase k with |s''| <= beta (1/s^2) and s' up to
    :func:`brake_path_rate` within the actuator limits.

    HX: the swarm's extreme points, m, shape (H, dim); slack_m: how far, m, the swarm may lie
    beyond them.  Returns (proven, samples evaluated).
    """
    ph = m.phases[k]
    R2 = brake_path_rate(m, k) ** 2
    pb = _path_bounds(m, ph, HX)
    budget = int(min(MAX_EVALUATIONS, max(128, POINT_EVALUATIONS // max(1, len(HX)))))
    evals = 0
    for sdd, sd2 in ((0.0, 0.0), (0.0, R2), (-beta, 0.0), (-beta, R2)):
        p = abs(sdd)
        pad = slack_m * (p * pb.p1_unit + sd2 * pb.p2_unit)
        dads = p * pb.p2 + sd2 * pb.p3 + slack_m * (p * pb.p2_unit + sd2 * pb.p3_unit)
        accel = _corner_accelerations(m, k, HX, sdd, sd2)
        for _, value, limit, upper, factor in _constraints(act, pad):

            def fun(
                s: np.ndarray, value=value, upper=upper, accel=accel
            ) -> tuple[np.ndarray, np.ndarray]:
                with np.errstate(over="ignore", invalid="ignore"):
                    f = value(accel(s))
                i = np.argmax(f, axis=1) if upper else np.argmin(f, axis=1)
                out = f[np.arange(len(s)), i]
                out[np.isnan(f).any(axis=1)] = np.nan
                return out, i

            proof = prove_bound(fun, 0.0, 1.0, factor * dads, limit, upper, max_evaluations=budget)
            evals += proof.evaluations
            if proof.status != "ok":
                return False, evals
    return True, evals


def brake_rate(
    m: MotionMap, k: int, HX: np.ndarray, act: Actuators, slack_m: float = 0.0
) -> tuple[float, int]:
    """beta_k: :data:`BRAKE_HEADROOM` times the largest brake rate of phase k proven within the
    actuator limits, 1/s^2 (itself proven).

    HX: the swarm's extreme points, m, shape (H, dim); slack_m: m, their slack.  Returns
    (beta, samples evaluated); beta is 0 when no brake rate of at least :data:`BRAKE_MIN_S2`
    is proven (the phase's stops then finish the phase).
    """
    R2 = brake_path_rate(m, k) ** 2
    s = np.linspace(0.0, 1.0, SEARCH_SAMPLES + 1)
    A1 = _corner_accelerations(m, k, HX, 1.0, 0.0)(s)  # P1 at the points, m
    A2 = _corner_accelerations(m, k, HX, 0.0, 1.0)(s)  # P2 at the points, m
    evals = 2 * len(s)
    found = min(BRAKE_HEADROOM * _largest_on_samples(act, A1, A2, R2), BRAKE_MAX_S2)
    for back in BACKOFFS:
        beta = found * (1.0 - back)
        if beta < BRAKE_MIN_S2:
            break
        ok, n = prove_brake(m, k, HX, act, beta, slack_m)
        evals += n
        if ok:
            return beta, evals
    return 0.0, evals


def brake_rates(scenario: Scenario, m: MotionMap, stats: ReferenceStats) -> tuple[float, ...]:
    """beta_k of every phase of the scenario's map, 1/s^2 (see :func:`brake_rate`)."""
    HX = scenario.positions[stats.hull]
    act = Actuators.of(scenario)
    return tuple(brake_rate(m, k, HX, act, stats.hull_slack_m)[0] for k in range(len(m.phases)))


def _finish_from_tau(
    ph: Phase, beta: float, sigma0: float = 0.0, L: float = 1.0, sigma_end: float = 1.0
) -> float:
    """A lower bound of the earliest tau at which a brake of rate beta overruns phase ph (or,
    in a moving segment, the segment: sigma = sigma0 + L s, beta in sigma units, the segment
    ending at sigma_end), 1.

    g(tau) = sigma0 + L s + 2 (L s'/T)^2 / (3 beta) - sigma_end > 0 there;
    |g'| <= L b1 + 4 L^2 b1 b2 / (3 beta T^2), so an interval of the grid whose Lipschitz bound
    stays <= 0 holds no such tau.
    """
    if beta <= 0.0:
        return 0.0
    T = ph.duration_s
    b1, b2, _ = ph.timing.derivative_bounds
    tau = np.linspace(0.0, 1.0, FINISH_GRID + 1)
    s, s1, _, _ = ph.timing.derivatives_array(tau)
    with np.errstate(over="ignore", invalid="ignore"):
        g = sigma0 + L * s + 2.0 * (L * s1 / T) ** 2 / (3.0 * beta) - sigma_end
        lip = L * b1 + 4.0 * L * L * b1 * b2 / (3.0 * beta * T * T)
        # + 1e-12: the rule's own test s_h + delta <= 1 rounds; near g = 0 it may go either way
        ub = 0.5 * (g[:-1] + g[1:]) + 0.5 * lip / FINISH_GRID + 1e-12
    bad = np.flatnonzero(~(ub <= 0.0))
    return float(tau[bad[0]]) if bad.size else 1.0


def phase_stop(
    m: MotionMap,
    k: int,
    HX: np.ndarray,
    act: Actuators,
    slack_m: float = 0.0,
    reach: list[float] | None = None,
) -> tuple[PhaseStop, int]:
    """Stop figures of phase k with the map's own brake rate (proven again, not trusted).

    reach: per phase, max |dx/ds| + slack (m), when the caller has them (computed otherwise).
    In a brake segment of several phases (a blended map's legs) a brake runs through its
    boundaries at the segment's rate (:meth:`MotionMap.segment_brake_s2`); a stop that cannot
    brake within its segment flies the map on to its next rest."""
    ph = m.phases[k]
    if reach is None:
        reach = []
        for q in m.phases:
            pq = _path_bounds(m, q, HX)
            reach.append(pq.p1 + slack_m * pq.p1_unit)
    beta = ph.brake_s2
    R = brake_path_rate(m, k)
    p1 = reach[k]
    proven, evals = prove_brake(m, k, HX, act, beta, slack_m) if beta > 0.0 else (True, 0)
    first, sigma0, L = m.segment(k)
    last = m.segment_end(k)
    if first == last:
        tau_f = _finish_from_tau(ph, beta)
        brake_time = 2.0 * R / beta if beta > 0.0 else 0.0
        brake_m = p1 * min(2.0 * R * R / (3.0 * beta), 1.0) if beta > 0.0 else 0.0
    else:  # in sigma: rate R L, brake beta_seg; the path's length per sigma is p1_j / L_j
        beta_seg = m.segment_brake_s2(k)
        _, end0, end_L = m.segment(last)
        tau_f = _finish_from_tau(ph, beta_seg, sigma0, L, end0 + end_L)
        per_sigma = max(reach[j] / m.segment(j)[2] for j in range(first, last + 1))
        r_seg = R * L
        brake_time = 2.0 * r_seg / beta_seg if beta_seg > 0.0 else 0.0
        brake_m = (
            per_sigma * min(2.0 * r_seg * r_seg / (3.0 * beta_seg), end0 + end_L)
            if beta_seg > 0.0
            else 0.0
        )
    s_f = float(ph.timing.derivatives(tau_f)[0])
    finish_time = ph.duration_s * (1.0 - tau_f) if tau_f < 1.0 else 0.0
    finish_m = p1 * (1.0 - s_f) if tau_f < 1.0 else 0.0
    # a stop that cannot brake in its segment flies the map on to the next straight segment
    # whose brake fits (firmware_sim.stop.next_brake) and brakes there, or else to the map's
    # next rest: every phase flown on adds its whole time and path
    rest = m.rest_after(k)
    if tau_f < 1.0 and rest > k:
        later = next_brake(m, k)
        if later is None:
            finish_time += m.phases[rest].t1_s - ph.t1_s
            finish_m += sum(reach[j] for j in range(k + 1, rest + 1))
        else:
            j = later.t_h_s  # the brake's start
            start = next(i for i in range(k + 1, rest + 1) if m.phases[i].t0_s == j)
            finish_time += (j - ph.t1_s) + later.duration_s
            finish_m += sum(reach[i] for i in range(k + 1, start))
            last = m.segment_end(start)
            per_sigma = max(reach[i] / m.segment(i)[2] for i in range(start, last + 1))
            finish_m += per_sigma * later.delta_s
    worst_time, worst_m = max(brake_time, finish_time), max(brake_m, finish_m)
    if rest > k:  # a stop never takes longer than flying the map on to its next rest
        worst_time = min(worst_time, m.phases[rest].t1_s - ph.t0_s)
        worst_m = min(worst_m, sum(reach[j] for j in range(k, rest + 1)))
    return (
        PhaseStop(
            index=k,
            brake_s2=beta,
            proven=proven,
            max_path_rate_per_s=R,
            finish_from_tau=tau_f,
            worst_stop_time_s=worst_time,
            worst_stop_distance_m=worst_m,
        ),
        evals,
    )


def stop_figures(scenario: Scenario, m: MotionMap, stats: ReferenceStats) -> StopFigures:
    """The stop figures of a scenario's map, from its own ``brake_s2`` values (re-proven)."""
    HX = scenario.positions[stats.hull]
    act = Actuators.of(scenario)
    phases = []
    evals = 0
    reach = []
    for q in m.phases:
        pq = _path_bounds(m, q, HX)
        reach.append(pq.p1 + stats.hull_slack_m * pq.p1_unit)
    for k in range(len(m.phases)):
        ps, n = phase_stop(m, k, HX, act, stats.hull_slack_m, reach)
        phases.append(ps)
        evals += n
    kt = max(range(len(phases)), key=lambda i: phases[i].worst_stop_time_s)
    kd = max(range(len(phases)), key=lambda i: phases[i].worst_stop_distance_m)
    return StopFigures(
        ok=all(p.proven for p in phases),
        worst_stop_time_s=phases[kt].worst_stop_time_s,
        worst_stop_time_phase=kt,
        worst_stop_distance_m=phases[kd].worst_stop_distance_m,
        worst_stop_distance_phase=kd,
        evaluations=evals,
        phases=tuple(phases),
    )


def stop_violations(stop: StopFigures) -> list[Violation]:
    """One ``stop`` violation per phase whose stored brake rate is not proven (an agent told to
    stop there would brake harder than the actuator limits allow)."""
    return [
        Violation(
            "stop",
            "unproven",
            ps.brake_s2,
            0.0,
            0.0,
            ps.index,
            f"phase {ps.index}'s brake_s2",
            "replan (fleet plan computes certified brake rates), or set brake_s2 to 0 so that a "
            "stop finishes the phase",
        )
        for ps in stop.phases
        if not ps.proven
    ]


def with_stop_proof(cert: Certificate, stop: StopFigures) -> Certificate:
    """The certificate with the stop's unproven brakes added as violations (not ok then)."""
    extra = stop_violations(stop)
    if not extra:
        return cert
    return replace(cert, ok=False, violations=[*cert.violations, *extra])
