"""A route flown through its corners: one smooth path in pose space, timed at minimum time.

Pure: no I/O, no clocks.  Given the route's poses W_0 .. W_K (the straight legs W_k -> W_k+1 of
a stop-and-go plan), the path is parametrised by sigma in [0, K], one unit per leg, and:

1. **Path.**  Each interior corner W_k is replaced by a blend of half-width w_k (in legs): from
   A = W_k - w_k (W_k - W_k-1) to B = W_k + w_k (W_k+1 - W_k), the quartic Bezier curve with
   control poses A, (A + V) / 2, V, (V + B) / 2, B, V = W_k (:attr:`Phase.control`), that is
   pose(u) = A + 2 (V - A) u + 2 (A - 2 V + B) (u^3 - u^4 / 2).  The path's derivative in sigma
   is continuous (it turns from one leg's direction to the next), and so is its second (zero at
   every blend's ends).  Widths start at :data:`INITIAL_WIDTH` and are narrowed by
   :data:`NARROWING` where the blend's box is not proven clear of the obstacles and the domain
   (the certificate's own clearance proof, on the geometry alone: :func:`clear_widths`), down to
   :data:`MIN_WIDTH`; below it the corner is sharp and the swarm stops there.
2. **Timing.**  The time-optimal parametrisation sigma(t) under the actuator limits, by the
   classic numerical integration on a grid: every agent's acceleration is
   x_sigma sigma'' + x_sigmasigma sigma'^2, affine in the agent, so the limit holds for the swarm
   when it holds at the swarm's extreme points; at each grid point the admissible sigma'' for a
   given sigma'^2 is an interval (the intersection of one quadratic inequality per point), and
   the fastest profile is the minimum of the forward pass (accelerating as hard as allowed) and
   the backward pass (braking as hard as allowed into the end and every sharp corner).  In 3-D
   the thrust and tilt limits are replaced by the largest acceleration ball inside them.
3. **Smoothing.**  That profile's acceleration steps where it switches arcs, which a vehicle
   cannot follow; each rest-to-rest segment of it is averaged over :data:`SMOOTHING_S` (exactly,
   from its piecewise-quadratic closed form: :class:`_Profile`), so the acceleration is
   continuous and the jerk bounded.
4. **Map.**  The smoothed timing is written phase by phase (:class:`firmware_sim.profiles.
   Hermite5`, matching sigma' and sigma'' at every phase boundary): straight legs are cut into
   :data:`LEG_PIECES` phases and at the profile's switches, each blend into
   :data:`BLEND_PIECES` (de Casteljau).  The map is sampled; where a phase overshoots the limit
   the limit is lowered over its range and the profile computed again (:data:`FIT_ROUNDS`),
   what is left is removed by stretching every duration (accelerations scale with
   1/lambda^2), and the certificate has the last word, as for every plan.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from firmware_sim.evaluator import path_state
from firmware_sim.motion_map import BoxPose, MapFormatError, MotionMap, Phase, pose_features
from firmware_sim.profiles import HERMITE5
from service.path_bounds import split_bezier
from service.scenario import GRAVITY_MPS2, Scenario

MIN_WIDTH = 0.02
"""Narrower blends are not tried: the corner is flown sharp (the swarm stops there)."""
GRID_PER_LEG = 200
"""Grid points per unit of sigma for the time-optimal parametrisation."""
BLEND_PIECES = 2
"""Phases one blend is written as (so that its timing has knots inside it)."""
LEG_PIECES = 3
"""Most phases one straight leg is written as (its timing's knots)."""
ACCEL_MARGIN = 0.985
"""The parametrisation aims at this fraction of the acceleration limit (the fit's slack)."""
RAMP_CUT = 0.05
"""The length of the first piece after (and the last before) a rest, legs."""
MIN_CUT = 0.04
SWITCH_CUT = 0.03
"""Half the length of the two pieces around a switch of the profile, legs."""
"""The shortest piece a straight part is cut into, legs."""
SMOOTHING_S = 0.1
"""The smoothing pass's window, s: the profile's sigma'' is averaged over it, so the
acceleration is continuous and its rate of change (the jerk) at most 2 max|a| / SMOOTHING_S;
each rest-to-rest segment takes this much longer."""
FIT_SAMPLES = 48
FIT_ROUNDS = 4
"""Rounds of lowering the limit where the written phases overshoot it."""
FIT_TARGET = 0.995
"""The sampled peak (a fraction of the limit) the written map is brought to: the rest of the
limit is the certificate's between-sample slack."""
"""Samples per phase when checking the written map against the limit."""


class BlendError(ValueError):
    """A route cannot be blended (no corner to blend, or the timing failed); says why."""


@dataclass(frozen=True)
class Piece:
    """One piece of the path: sigma in [sigma0, sigma1], straight or a blend."""

    sigma0: float
    sigma1: float
    start: BoxPose
    end: BoxPose
    control: tuple[BoxPose, BoxPose, BoxPose] | None
    """The inner Bezier control poses of a curved piece, or None for a straight one."""


def _lerp(a: BoxPose, b: BoxPose, u: float) -> BoxPose:
    return BoxPose(
        tuple(x + u * (y - x) for x, y in zip(a.center, b.center, strict=True)),
        a.yaw_rad + u * (b.yaw_rad - a.yaw_rad),
        tuple(x + u * (y - x) for x, y in zip(a.scale, b.scale, strict=True)),
    )


def path_pieces(
    poses: list[BoxPose], widths: list[float], splits: np.ndarray | None = None
) -> list[Piece]:
    """The pieces of the blended path through poses W_0..W_K with blend half-widths per
    interior corner (widths[k - 1] for W_k, in legs, 0 <= w <= 0.5; 0: a sharp corner); a
    straight part is cut at every sigma of ``splits`` inside it (the timing's knots)."""
    K = len(poses) - 1
    w = [0.0, *widths, 0.0]
    pieces: list[Piece] = []
    for k in range(K):
        a, b = poses[k], poses[k + 1]
        if w[k] > 0.0:
            A, B = _lerp(poses[k - 1], a, 1.0 - w[k]), _lerp(a, b, w[k])
            rest = np.array([pose_features(p) for p in (A, _mid(A, a), a, _mid(a, B), B)])
            lo_b, span = k - w[k], 2.0 * w[k]
            us = {j / BLEND_PIECES for j in range(1, BLEND_PIECES)}
            if splits is not None:
                us |= {(x - lo_b) / span for x in splits if lo_b + 1e-6 < x < lo_b + span - 1e-6}
            bounds = [0.0]
            for u in sorted(us):
                if u - bounds[-1] > 1e-6 and 1.0 - u > 1e-6:  # no sliver of a piece
                    bounds.append(u)
            bounds.append(1.0)
            for u0, u1 in itertools.pairwise(bounds):
                if u1 < 1.0:  # the part on [u0, u1] of what is left, [u0, 1]
                    left, rest = split_bezier(rest, (u1 - u0) / (1.0 - u0))
                else:
                    left = rest
                sub = [_pose(r, len(a.center)) for r in left]
                pieces.append(
                    Piece(
                        lo_b + span * u0, lo_b + span * u1, sub[0], sub[4], (sub[1], sub[2], sub[3])
                    )
                )
        lo, hi = k + w[k], k + 1 - w[k + 1]
        if hi - lo > 1e-12:
            inner = [] if splits is None else [x for x in splits if lo + 1e-6 < x < hi - 1e-6]
            cuts = [0.0, *((x - lo) / (hi - lo) for x in inner), 1.0]
            for u0, u1 in itertools.pairwise(cuts):
                pieces.append(
                    Piece(
                        lo + u0 * (hi - lo),
                        lo + u1 * (hi - lo),
                        _lerp(a, b, w[k] + u0 * (1.0 - w[k] - w[k + 1])),
                        _lerp(a, b, w[k] + u1 * (1.0 - w[k] - w[k + 1])),
                        None,
                    )
                )
    # contiguity: every piece starts exactly where the previous ended
    for i in range(1, len(pieces)):
        prev = pieces[i - 1]
        cur = pieces[i]
        pieces[i] = Piece(prev.sigma1, cur.sigma1, prev.end, cur.end, cur.control)
    pieces[-1] = replace(pieces[-1], sigma1=float(K), end=poses[-1])
    return pieces


def _pose(row: np.ndarray, n: int) -> BoxPose:
    f = [float(x) for x in row]
    return BoxPose(tuple(f[:n]), f[n], tuple(f[n + 1 :]))


def _mid(a: BoxPose, b: BoxPose) -> BoxPose:
    return _lerp(a, b, 0.5)


def geometry_map(scenario: Scenario, pieces: list[Piece]) -> MotionMap:
    """A rest-to-rest map through the pieces (1 s each, minimum-jerk): the path's geometry for
    the clearance proof and for the parametrisation's derivatives (its timing is not flown)."""
    ref = scenario.reference_pose
    phases = []
    for i, pc in enumerate(pieces):
        phases.append(Phase(float(i), 1.0, "min_jerk", pc.start, pc.end, control=pc.control))
    start = None if pieces[0].start == ref else pieces[0].start
    return MotionMap(
        scenario.dim,
        tuple(ref.center),
        ref.yaw_rad,
        tuple(phases),
        start=start,
        end=scenario.end,
    )


def acceleration_limit(scenario: Scenario) -> float:
    """The acceleration every agent may use in any direction, m/s^2: F / m in 2-D; in 3-D the
    largest ball around 0 inside the thrust shell and the tilt cone (the thrust's gap to gravity
    on either side, and g sin(theta_max)); capped by limits.max_acc_xy_mps2 when set."""
    lim = scenario.limits
    m = scenario.mass_kg
    g = GRAVITY_MPS2
    if scenario.dim == 2:
        assert lim.max_force_N is not None
        a = lim.max_force_N / m
    else:
        assert lim.max_thrust_N is not None and lim.min_thrust_N is not None
        a = min(lim.max_thrust_N / m - g, g - lim.min_thrust_N / m)
        if lim.max_tilt_rad is not None:
            a = min(a, g * math.sin(lim.max_tilt_rad))
    if lim.max_acc_xy_mps2 is not None:
        a = min(a, lim.max_acc_xy_mps2)
    return a


def _derivatives(
    scenario: Scenario, gm: MotionMap, pieces: list[Piece], sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """dx/dsigma (m) and d2x/dsigma2 (m) of the swarm's extreme points at each sigma, each
    shape (G, H, dim), through the evaluator's own path (so the timing sees what flies)."""
    HX = scenario.positions[scenario.stats.hull]
    edges = np.array([pc.sigma0 for pc in pieces] + [pieces[-1].sigma1])
    idx = np.clip(np.searchsorted(edges, sigma, side="right") - 1, 0, len(pieces) - 1)
    J = np.empty((len(sigma), len(HX), scenario.dim))
    H = np.empty_like(J)
    for i in np.unique(idx):
        sel = idx == i
        pc = pieces[i]
        L = pc.sigma1 - pc.sigma0
        s = np.clip((sigma[sel] - pc.sigma0) / L, 0.0, 1.0)
        one = np.ones(s.shape)
        zero = np.zeros(s.shape)
        # velocity at ds/dt = 1/L is dx/dsigma; acceleration at (1/L, 0) is d2x/dsigma2
        st = path_state(gm, int(i), s, s, one / L, zero)
        _, J[sel], H[sel] = st.apply(HX)
    return J, H


def _max_x(J: np.ndarray, H: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The largest sigma'^2 at which sigma'' = 0 is admissible at each grid point, 1/s^2 (a
    conservative velocity limit curve: |H| x <= a at every point)."""
    hn = np.linalg.norm(H, axis=-1).max(axis=1)
    with np.errstate(divide="ignore"):
        return np.where(hn > 0, a / hn, np.inf)


def parametrise(
    J: np.ndarray,
    H: np.ndarray,
    sigma: np.ndarray,
    a: np.ndarray,
    rests: np.ndarray,
    v_cap: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """sigma'^2 at each grid point (1/s^2), and the sigmas where the profile switches arc: the
    time-optimal profile by forward and backward integration (module doc, step 2).

    J, H: path derivatives at the extreme points, m, shape (G, H, dim); sigma: the grid,
    shape (G,); a: the acceleration limit at each grid point, m/s^2, (G,); rests: boolean (G,),
    where the swarm must be at rest (the ends and every sharp corner); v_cap: an optional
    further cap on sigma'^2, (G,).
    """
    G = len(sigma)
    cap = _max_x(J, H, a)
    if v_cap is not None:
        cap = np.minimum(cap, v_cap)
    cap = np.where(rests, 0.0, cap)
    ds = np.diff(sigma)
    jj = np.einsum("gpd,gpd->gp", J, J)
    jh = np.einsum("gpd,gpd->gp", J, H)
    hh = np.einsum("gpd,gpd->gp", H, H)
    a2 = np.broadcast_to(np.asarray(a, dtype=float), (G,)) ** 2

    def bounds(j: int, x: float) -> tuple[float, float]:
        # the admissible sigma'' at grid point j for sigma'^2 = x: per point,
        # |J u + H x| <= a is |J|^2 u^2 + 2 (J.H) x u + |H|^2 x^2 - a^2 <= 0
        b = jh[j] * x
        disc = b * b - jj[j] * (hh[j] * x * x - a2[j])
        if (disc < 0.0).any():
            return math.inf, -math.inf
        root = np.sqrt(disc)
        moving = jj[j] > 0.0
        if not moving.any():
            return -math.inf, math.inf
        lo = ((-b - root)[moving] / jj[j][moving]).max()
        hi = ((-b + root)[moving] / jj[j][moving]).min()
        return float(lo), float(hi)

    fwd = np.zeros(G)
    for j in range(G - 1):
        _, hi = bounds(j, fwd[j])
        u = max(hi, 0.0) if math.isfinite(hi) else 0.0
        fwd[j + 1] = min(cap[j + 1], fwd[j] + 2.0 * ds[j] * u)
    bwd = np.zeros(G)
    for j in range(G - 1, 0, -1):
        lo, _ = bounds(j, bwd[j])
        u = min(lo, 0.0) if math.isfinite(lo) else 0.0
        bwd[j - 1] = min(cap[j - 1], bwd[j] - 2.0 * ds[j - 1] * u)
    x = np.maximum(np.minimum(fwd, bwd), 0.0)
    # where the profile changes arc: accelerating (forward) to braking (backward), or onto and
    # off the velocity limit
    branch = np.where(bwd < fwd, 1, 0) + np.where(np.isclose(x, cap), 2, 0)
    switches = sigma[1:][np.diff(branch) != 0]
    return x, switches


def blended_map(
    scenario: Scenario, poses: list[BoxPose], widths: list[float], *, end: str = "hold"
) -> MotionMap:
    """The blended map of :func:`_fitted` (its pieces left out)."""
    return _fitted(scenario, poses, widths, end)[0]


def _fitted(
    scenario: Scenario, poses: list[BoxPose], widths: list[float], end: str
) -> tuple[MotionMap, tuple[Piece, ...]]:
    """The blended, time-parametrised map through poses with the given corner half-widths,
    within the acceleration limit at its samples (:func:`peak_ratio`).

    The parametrisation aims at the limit; where the written phases overshoot it (a quintic
    cannot follow a profile's arc exactly), the limit is lowered locally by the overshoot and
    the profile computed again (:data:`FIT_ROUNDS` times); what overshoot is left is removed by
    stretching every duration.  Returns the map and the path piece each phase flies.  Raises
    :class:`BlendError` when the timing cannot be written (a degenerate route)."""
    K = len(poses) - 1
    n = max(2, int(GRID_PER_LEG * K))
    grid = np.linspace(0.0, float(K), n + 1)
    local = np.ones(n + 1)
    m, pieces = _parametrised_map(scenario, poses, widths, end, grid, local)
    for _ in range(FIT_ROUNDS):
        ratios = phase_ratios(scenario, m)
        if max(ratios) <= FIT_TARGET:
            break
        # the sigma range of each phase is where its overshoot is corrected
        for pc, r in zip(pieces, ratios, strict=True):
            if r > FIT_TARGET:
                local[(grid >= pc.sigma0 - 1e-9) & (grid <= pc.sigma1 + 1e-9)] /= r / FIT_TARGET
        m, pieces = _parametrised_map(scenario, poses, widths, end, grid, local)
    r = max(phase_ratios(scenario, m))
    if r > FIT_TARGET:
        m = stretched(m, math.sqrt(r / FIT_TARGET))
    return m, pieces


def _parametrised_map(
    scenario: Scenario,
    poses: list[BoxPose],
    widths: list[float],
    end: str,
    grid: np.ndarray,
    local: np.ndarray,
) -> tuple[MotionMap, tuple[Piece, ...]]:
    """One round of :func:`blended_map`: the profile with the limit times ``local`` (per point
    of ``grid``, 1), written as phases; and the path piece each phase flies (its sigma
    range)."""
    geometry = path_pieces(poses, widths)
    gm = geometry_map(scenario, geometry)
    K = len(poses) - 1
    knots = np.array([pc.sigma0 for pc in geometry] + [geometry[-1].sigma1])
    sigma = np.unique(np.concatenate([grid, knots]))
    J, H = _derivatives(scenario, gm, geometry, sigma)
    a = acceleration_limit(scenario) * ACCEL_MARGIN * np.interp(sigma, grid, local)
    w = [0.0, *widths, 0.0]
    sharp = [float(k) for k in range(1, K) if w[k] <= 0.0]
    rests = np.isin(sigma, [0.0, float(K), *sharp])
    v_cap = _speed_cap(scenario, J)
    x, switches = parametrise(J, H, sigma, a, rests, v_cap)
    # the straight parts are cut where the profile switches (accelerating, braking, at the
    # velocity limit) and into pieces of at most 1 / LEG_PIECES of a leg: each piece is then
    # nearly one arc of the profile, which a quintic follows closely; cuts nearer than
    # MIN_CUT legs to a kept one are dropped (a sliver of a phase would need a large jerk)
    regular = np.linspace(0.0, float(K), LEG_PIECES * K + 1)
    # short pieces next to every rest: the acceleration starts (and ends) at 0 there, and a
    # short ramp costs less time than a long one
    ramps = [x for r in (0.0, float(K), *sharp) for x in (r - RAMP_CUT, r + RAMP_CUT)]
    # likewise around every switch of the profile: the acceleration turns from one arc's to
    # the next's within the two short pieces there, and only they are slowed for it
    ramps += [x for c in switches for x in (c - SWITCH_CUT, c + SWITCH_CUT)]
    regular = np.concatenate([[x for x in ramps if 0.0 < x < K], regular])
    kept: list[float] = list(knots)
    for c in sorted(np.concatenate([switches, regular])):
        if min(abs(c - k) for k in kept) >= MIN_CUT:
            kept.append(float(c))
    pieces = path_pieces(poses, widths, np.array(sorted(kept)))
    cut = np.array([pc.sigma0 for pc in pieces] + [pieces[-1].sigma1])
    rate_all = np.sqrt(x)
    sig_all = sigma
    sigma = np.unique(np.concatenate([sigma, cut]))
    x = np.interp(sigma, sig_all, rate_all) ** 2
    rests = np.isin(sigma, [0.0, float(K), *sharp])
    x[rests] = 0.0
    rate = np.sqrt(x)
    # time at each grid point (trapezoid on dt = dsigma / rate; exact for constant sigma'')
    dt = 2.0 * np.diff(sigma) / np.maximum(rate[:-1] + rate[1:], 1e-300)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    if not np.all(np.isfinite(t)):
        raise BlendError("the time-optimal parametrisation did not converge (a degenerate route)")
    # the profile smoothed in time (module doc): each rest-to-rest segment separately, so that
    # the swarm still stops at every sharp corner
    rest_idx = np.flatnonzero(rests)
    knots_t: dict[float, tuple[float, float, float]] = {}
    t_offset = 0.0
    for i0, i1 in itertools.pairwise(rest_idx):
        seg = slice(i0, i1 + 1)
        profile = _Profile(sigma[seg], rate[seg], t[seg] - t[i0])
        inside = [pc.sigma0 for pc in pieces if sigma[i0] <= pc.sigma0 <= sigma[i1]]
        for sb, (tb, vb, ab) in zip(inside, profile.knots(inside, SMOOTHING_S), strict=True):
            knots_t[float(sb)] = (t_offset + tb, vb, ab)
        t_offset += profile.duration_s + SMOOTHING_S
        knots_t[float(sigma[i1])] = (t_offset, 0.0, 0.0)
    phases = []
    for pc in pieces:
        t0, v0, a0 = knots_t[float(pc.sigma0)]
        t1, v1, a1 = knots_t[float(pc.sigma1)]
        L = pc.sigma1 - pc.sigma0
        T = t1 - t0
        rates = (v0 * T / L, a0 * T * T / L, v1 * T / L, a1 * T * T / L)
        phases.append((pc, T, tuple(float(r) for r in rates)))
    return _write(scenario, phases, end), tuple(pieces)


class _Profile:
    """The time-optimal profile of one rest-to-rest segment as a function of time, and its
    average over a sliding window (the smoothing pass).

    sigma, rate: the grid and sigma' there, shape (G,), rate 0 at both ends; t: the time at each
    grid point, s, from 0.  Between grid points sigma'' is constant (the integration's own
    steps), so sigma(t) is exact and piecewise quadratic.
    """

    def __init__(self, sigma: np.ndarray, rate: np.ndarray, t: np.ndarray) -> None:
        self.sigma, self.rate, self.t = sigma, rate, t
        dt = np.diff(t)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.acc = np.where(dt > 0, np.diff(rate) / dt, 0.0)
        self.duration_s = float(t[-1])

    def _at(self, tq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(sigma, sigma') at times tq, s (held at the ends outside [0, duration])."""
        tc = np.clip(tq, 0.0, self.duration_s)
        j = np.clip(np.searchsorted(self.t, tc, side="right") - 1, 0, len(self.t) - 2)
        tau = tc - self.t[j]
        s = self.sigma[j] + self.rate[j] * tau + 0.5 * self.acc[j] * tau * tau
        v = self.rate[j] + self.acc[j] * tau
        return s, np.where((tq < 0.0) | (tq > self.duration_s), 0.0, v)

    def _integral(self, tq: np.ndarray) -> np.ndarray:
        """The integral of sigma from 0 to tq, s (sigma held at its ends outside)."""
        tc = np.clip(tq, 0.0, self.duration_s)
        dt = np.diff(self.t)
        seg = self.sigma[:-1] * dt + self.rate[:-1] * dt**2 / 2.0 + self.acc * dt**3 / 6.0
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        j = np.clip(np.searchsorted(self.t, tc, side="right") - 1, 0, len(self.t) - 2)
        tau = tc - self.t[j]
        inner = (
            cum[j] + self.sigma[j] * tau + self.rate[j] * tau**2 / 2.0 + self.acc[j] * tau**3 / 6.0
        )
        return inner + np.maximum(tq - self.duration_s, 0.0) * self.sigma[-1]

    def smoothed(self, tq: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sigma, sigma', sigma'') of the profile averaged over a window of h s, at times tq
        in [0, duration + h] (the smoothed profile starts h / 2 earlier: shifted to 0)."""
        c = tq - 0.5 * h
        lo, hi = c - 0.5 * h, c + 0.5 * h
        s = (self._integral(hi) - self._integral(lo)) / h
        s_hi, v_hi = self._at(hi)
        s_lo, v_lo = self._at(lo)
        return s, (s_hi - s_lo) / h, (v_hi - v_lo) / h

    def knots(self, sigmas: list[float], h: float) -> list[tuple[float, float, float]]:
        """(time s, sigma' 1/s, sigma'' 1/s^2) of the smoothed profile where it passes each of
        sigmas (its first point: time 0, at rest)."""
        T = self.duration_s + h
        grid = np.linspace(0.0, T, max(200, int(T / 0.001)))
        s, _, _ = self.smoothed(grid, h)
        s = np.maximum.accumulate(s)  # monotone up to rounding
        out = []
        for sb in sigmas:
            if sb <= self.sigma[0]:
                out.append((0.0, 0.0, 0.0))
                continue
            tb = float(np.interp(sb, s, grid))
            for _ in range(3):  # Newton on sigma_h(t) = sb
                sv, vv, _a = self.smoothed(np.array([tb]), h)
                if vv[0] <= 0.0:
                    break
                tb -= float(sv[0] - sb) / float(vv[0])
            _, vv, aa = self.smoothed(np.array([tb]), h)
            out.append((tb, float(vv[0]), float(aa[0])))
        return out


def _speed_cap(scenario: Scenario, J: np.ndarray) -> np.ndarray | None:
    """sigma'^2 caps from limits.max_speed_xy_mps and the vertical speed limits, or None."""
    lim = scenario.limits
    caps = []
    if lim.max_speed_xy_mps is not None:
        vxy = np.linalg.norm(J[..., :2], axis=-1).max(axis=1)
        with np.errstate(divide="ignore"):
            caps.append(np.where(vxy > 0, (lim.max_speed_xy_mps / vxy) ** 2, np.inf))
    if scenario.dim == 3:
        for key, sign in (("max_speed_up_mps", 1.0), ("max_speed_down_mps", -1.0)):
            v = getattr(lim, key)
            if v is not None:
                vz = np.maximum(sign * J[..., 2], 0.0).max(axis=1)
                with np.errstate(divide="ignore"):
                    caps.append(np.where(vz > 0, (v / vz) ** 2, np.inf))
    return np.minimum.reduce(caps) if caps else None


def _write(
    scenario: Scenario, phases: list[tuple[Piece, float, tuple[float, ...]]], end: str
) -> MotionMap:
    """The map of timed pieces, each phase's rates made exactly continuous across boundaries
    (the pose's rate at a boundary, computed on both sides, differs only by rounding)."""
    ref = scenario.reference_pose
    out = []
    t0 = 0.0
    for i, (pc, T, rates) in enumerate(phases):
        v0, a0, v1, a1 = rates
        if i == 0:  # a map starts and ends at rest (the rate there is 0 up to rounding)
            v0 = 0.0
        if i == len(phases) - 1:
            v1 = 0.0
        if not T > 0.0:
            raise BlendError(f"piece {i} of the blended path has no duration")
        out.append(
            Phase(t0, T, HERMITE5, pc.start, pc.end, control=pc.control, rates=(v0, a0, v1, a1))
        )
        t0 += T
    start = None if out[0].start == ref else out[0].start
    try:
        return MotionMap(
            scenario.dim, tuple(ref.center), ref.yaw_rad, tuple(out), start=start, end=end
        )
    except MapFormatError as e:
        raise BlendError(f"the blended timing cannot be written: {e}") from None


def peak_ratio(scenario: Scenario, m: MotionMap) -> float:
    """The largest sampled |acceleration| of the swarm's extreme points over the acceleration
    limit (:func:`acceleration_limit`), 1 (sampled: the certificate proves it)."""
    return max(phase_ratios(scenario, m))


def phase_ratios(scenario: Scenario, m: MotionMap) -> list[float]:
    """:func:`peak_ratio` of each phase, 1."""
    HX = scenario.positions[scenario.stats.hull]
    a = acceleration_limit(scenario)
    out = []
    for k, ph in enumerate(m.phases):
        worst = 0.0
        tau = np.linspace(0.0, 1.0, FIT_SAMPLES + 1)
        s, s1, s2, _ = ph.timing.derivatives_array(tau)
        T = ph.duration_s
        st = path_state(m, k, ph.t0_s + tau * T, s, s1 / T, s2 / (T * T))
        acc = st.accelerations(HX)
        worst = max(worst, float(np.linalg.norm(acc, axis=-1).max()))
        out.append(worst / a)
    return out


def stretched(m: MotionMap, factor: float) -> MotionMap:
    """The same map with every duration times factor (>= 1): velocities scale by 1/factor,
    accelerations by 1/factor^2; the rates in tau, and so the continuity, are unchanged."""
    phases = []
    t0 = 0.0
    for ph in m.phases:
        phases.append(replace(ph, t0_s=t0, duration_s=ph.duration_s * factor))
        t0 += ph.duration_s * factor
    return replace(m, phases=tuple(phases))


INITIAL_WIDTH = 0.5
"""The blend half-width every corner starts from, in legs (the widest: half of each leg)."""
NARROWING = 0.6
"""What a corner's width is multiplied by while its blend is not proven clear."""
WIDTH_ROUNDS = 8
"""Rounds of narrowing the corners whose blend is not proven clear (0.5 to 0.008 legs)."""


@dataclass(frozen=True)
class BlendResult:
    """A blended map with its certificate and how it was found."""

    motion_map: MotionMap
    certificate: Any
    widths: tuple[float, ...]
    """The corner half-widths flown, in legs (0: a sharp corner, the swarm stops there)."""
    corner_of_phase: tuple[int | None, ...]
    """Per phase, the corner (index of the route pose) it blends, or None for a straight one."""
    leg_of_phase: tuple[int, ...]
    """Per phase, the route leg it belongs to (a blend: the leg it leaves)."""


def clear_widths(
    scenario: Scenario,
    poses: list[BoxPose],
    clearance: Callable[[MotionMap, float, float], bool],
) -> list[float]:
    """The widest corner half-widths (legs) whose blends are proven clear, corner by corner.

    clearance: (geometry map, t_from s, t_to s) -> whether the map's box is proven clear of the
    obstacles and the domain over that part (the certificate's own proof).  The path's
    geometry does not depend on its timing, so this is decided before any timing is computed:
    each corner starts at :data:`INITIAL_WIDTH` and is narrowed by :data:`NARROWING` until its
    blend is clear, or made sharp (0) below :data:`MIN_WIDTH`."""
    K = len(poses) - 1
    widths = [INITIAL_WIDTH] * (K - 1)
    pending = set(range(1, K))
    for _ in range(WIDTH_ROUNDS + 1):
        if not pending:
            break
        pieces = path_pieces(poses, widths)
        gm = geometry_map(scenario, pieces)
        for c in sorted(pending):
            idx = [
                i
                for i, pc in enumerate(pieces)
                if pc.control is not None and round(0.5 * (pc.sigma0 + pc.sigma1)) == c
            ]
            if not idx or clearance(gm, float(min(idx)), float(max(idx) + 1)):
                pending.discard(c)
                continue
            w = widths[c - 1] * NARROWING
            widths[c - 1] = w if w >= MIN_WIDTH else 0.0
            if widths[c - 1] == 0.0:
                pending.discard(c)
    for c in pending:  # still not clear after every round: fly the corner sharp
        widths[c - 1] = 0.0
    return widths


def blend_route(
    scenario: Scenario,
    poses: list[BoxPose],
    certify: Callable[[MotionMap], Any],
    clearance: Callable[[MotionMap, float, float], bool],
    *,
    end: str = "hold",
) -> BlendResult:
    """Blend the route through poses: the widest corners proven clear (:func:`clear_widths`),
    the time-optimal timing, certified.

    certify: map -> certificate (``ok``, ``violations`` with ``constraint`` and ``phase``);
    clearance: as for :func:`clear_widths`.  Returns the certified map, or the one tried (its
    certificate says why not).  Raises :class:`BlendError` for a route of one leg (nothing to
    blend)."""
    K = len(poses) - 1
    if K < 2:
        raise BlendError("a route of one leg has no corner to blend")
    widths = clear_widths(scenario, poses, clearance)
    m, pieces = _fitted(scenario, poses, widths, end)
    corners = tuple(
        round(0.5 * (pc.sigma0 + pc.sigma1)) if pc.control is not None else None for pc in pieces
    )
    legs = tuple(min(K - 1, math.floor(pc.sigma0 + 1e-9)) for pc in pieces)
    return BlendResult(m, certify(m), tuple(widths), corners, legs)


def optimal_time_s(
    scenario: Scenario,
    poses: list[BoxPose],
    clearance: Callable[[MotionMap, float, float], bool],
) -> float:
    """The time of the route through poses flown blended, s: the widest clear corners
    (:func:`clear_widths`) and one round of the parametrisation (no fit correction, no
    certificate), a fast score for comparing candidate routes.  inf for a route of one leg."""
    K = len(poses) - 1
    if K < 2:
        return math.inf
    widths = clear_widths(scenario, poses, clearance)
    n = max(2, int(GRID_PER_LEG * K))
    grid = np.linspace(0.0, float(K), n + 1)
    try:
        m, _ = _parametrised_map(scenario, poses, widths, scenario.end, grid, np.ones(n + 1))
    except BlendError:
        return math.inf
    return m.duration_s
