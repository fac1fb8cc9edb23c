"""A route flown through its corners: one smooth path in pose space, timed at minimum time.

Pure: no I/O, no clocks.  Given the route's poses W_0 .. W_K (the straight legs W_k -> W_k+1 of
a stop-and-go plan), the path is parametrised by sigma in [0, K], one unit per leg, and:

1. **Path.**  Each interior corner W_k is replaced by a blend of half-width w_k (in legs): the
   C2 corner curve of :attr:`firmware_sim.motion_map.Phase.via` from W_k - w_k (W_k - W_k-1) to
   W_k + w_k (W_k+1 - W_k) with V = W_k.  The path's derivative in sigma is continuous (it turns
   from one leg's direction to the next), and so is its second (zero at every blend's ends).
   Widths start at :data:`MAX_WIDTH` and are halved where the blend's swept box is not proven
   clear of the obstacles and the domain (the certificate's own clearance proof), down to
   :data:`MIN_WIDTH`; below it the corner is sharp and the swarm stops there.
2. **Timing.**  The time-optimal parametrisation sigma(t) under the actuator limits, by the
   classic numerical integration on a grid: every agent's acceleration is
   x_sigma sigma'' + x_sigmasigma sigma'^2, affine in the agent, so the limit holds for the swarm
   when it holds at the swarm's extreme points; at each grid point the admissible sigma'' for a
   given sigma'^2 is an interval (the intersection of one quadratic inequality per point), and
   the fastest profile is the minimum of the forward pass (accelerating as hard as allowed) and
   the backward pass (braking as hard as allowed into the end and every sharp corner).  In 3-D
   the thrust and tilt limits are replaced by the largest acceleration ball inside them.
3. **Map.**  The timing is written phase by phase (:class:`firmware_sim.profiles.Hermite5`,
   matching sigma' and sigma'' at every phase boundary, so the velocity and the acceleration are
   continuous): straight legs are split into up to :data:`LEG_PIECES` phases, each blend is one.
   The map is then sampled; if the fit overshoots the limit, all durations are stretched by the
   square root of the overshoot (accelerations scale with 1/lambda^2), and the certificate has
   the last word, as for every plan.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.evaluator import path_state
from firmware_sim.motion_map import BoxPose, MapFormatError, MotionMap, Phase
from firmware_sim.profiles import HERMITE5
from service.scenario import GRAVITY_MPS2, Scenario

MAX_WIDTH = 0.5
"""The widest blend, in legs: half of each adjacent leg (two blends may then meet)."""
MIN_WIDTH = 0.02
"""Narrower blends are not tried: the corner is flown sharp (the swarm stops there)."""
GRID_PER_LEG = 200
"""Grid points per unit of sigma for the time-optimal parametrisation."""
LEG_PIECES = 6
"""Most phases one straight leg is written as (its timing's knots)."""
ACCEL_MARGIN = 0.985
"""The parametrisation aims at this fraction of the acceleration limit (the fit's slack)."""
MIN_CUT = 0.05
"""The shortest piece a straight part is cut into, legs."""
ACCEL_WINDOW = 0.03
"""Half-width of the window over which a knot's sigma'' is taken from the profile, legs."""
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
    via: BoxPose | None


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
            pieces.append(
                Piece(
                    k - w[k],
                    k + w[k],
                    _lerp(poses[k - 1], a, 1.0 - w[k]),
                    _lerp(a, b, w[k]),
                    a,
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
        pieces[i] = Piece(prev.sigma1, pieces[i].sigma1, prev.end, pieces[i].end, pieces[i].via)
    return pieces


def geometry_map(scenario: Scenario, pieces: list[Piece]) -> MotionMap:
    """A rest-to-rest map through the pieces (1 s each, minimum-jerk): the path's geometry for
    the clearance proof and for the parametrisation's derivatives (its timing is not flown)."""
    ref = scenario.reference_pose
    phases = []
    for i, pc in enumerate(pieces):
        phases.append(Phase(float(i), 1.0, "min_jerk", pc.start, pc.end, via=pc.via))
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


def _accel_interval(
    J: np.ndarray, H: np.ndarray, x: np.ndarray, a: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The admissible sigma'' interval [lo, hi] at each grid point for sigma'^2 = x.

    J, H: (G, H, dim); x: (G,), 1/s^2 in sigma units; a: the acceleration limit, m/s^2.
    Per point |J u + H x| <= a is |J|^2 u^2 + 2 (J.H) x u + |H|^2 x^2 - a^2 <= 0.  Where no u
    is admissible, lo > hi."""
    jj = np.einsum("gpd,gpd->gp", J, J)
    jh = np.einsum("gpd,gpd->gp", J, H)
    hh = np.einsum("gpd,gpd->gp", H, H)
    xx = x[:, None]
    aa = np.broadcast_to(np.asarray(a, dtype=float), x.shape)[:, None]
    disc = (jh * xx) ** 2 - jj * (hh * xx * xx - aa * aa)
    ok = disc >= 0.0
    root = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(jj > 0, (-jh * xx - root) / jj, -np.inf)
        hi = np.where(jj > 0, (-jh * xx + root) / jj, np.inf)
    lo = np.where(ok, lo, np.inf)
    hi = np.where(ok, hi, -np.inf)
    return lo.max(axis=1), hi.min(axis=1)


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
    fwd = np.zeros(G)
    for j in range(G - 1):
        _, hi = _accel_interval(J[j : j + 1], H[j : j + 1], fwd[j : j + 1], a[j : j + 1])
        u = max(float(hi[0]), 0.0) if np.isfinite(hi[0]) else 0.0
        fwd[j + 1] = min(cap[j + 1], fwd[j] + 2.0 * ds[j] * u)
    bwd = np.zeros(G)
    for j in range(G - 1, 0, -1):
        lo, _ = _accel_interval(J[j : j + 1], H[j : j + 1], bwd[j : j + 1], a[j : j + 1])
        u = min(float(lo[0]), 0.0) if np.isfinite(lo[0]) else 0.0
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
    """The blended, time-parametrised map through poses with the given corner half-widths,
    within the acceleration limit at its samples (:func:`peak_ratio`).

    The parametrisation aims at the limit; where the written phases overshoot it (a quintic
    cannot follow a profile's arc exactly), the limit is lowered locally by the overshoot and
    the profile computed again (:data:`FIT_ROUNDS` times); what overshoot is left is removed by
    stretching every duration.  Raises :class:`BlendError` when the timing cannot be written
    (a degenerate route)."""
    K = len(poses) - 1
    n = max(2, int(GRID_PER_LEG * K))
    grid = np.linspace(0.0, float(K), n + 1)
    local = np.ones(n + 1)
    m = _parametrised_map(scenario, poses, widths, end, grid, local)
    for _ in range(FIT_ROUNDS):
        ratios = phase_ratios(scenario, m)
        if max(ratios) <= FIT_TARGET:
            break
        # the sigma range of each phase is where its overshoot is corrected
        sig = _phase_sigmas(m, poses, widths)
        for (lo, hi), r in zip(sig, ratios, strict=True):
            if r > FIT_TARGET:
                local[(grid >= lo - 1e-9) & (grid <= hi + 1e-9)] /= r / FIT_TARGET
        m = _parametrised_map(scenario, poses, widths, end, grid, local)
    r = max(phase_ratios(scenario, m))
    if r > FIT_TARGET:
        m = stretched(m, math.sqrt(r / FIT_TARGET))
    return m


def _phase_sigmas(
    m: MotionMap, poses: list[BoxPose], widths: list[float]
) -> list[tuple[float, float]]:
    """The sigma range of each phase of a map written by :func:`_parametrised_map`."""
    return [(pc.sigma0, pc.sigma1) for pc in m._pieces]  # type: ignore[attr-defined]


def _parametrised_map(
    scenario: Scenario,
    poses: list[BoxPose],
    widths: list[float],
    end: str,
    grid: np.ndarray,
    local: np.ndarray,
) -> MotionMap:
    """One round of :func:`blended_map`: the profile with the limit times ``local`` (per point
    of ``grid``, 1), written as phases."""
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
    # sigma'' at a knot: the profile's slope of sigma'^2 / 2 over a window of ACCEL_WINDOW legs
    # on either side, the same for both phases that meet there, so the acceleration is
    # continuous (the vehicles follow it); 0 at every rest (the hold before and after)
    lo = np.interp(sigma - ACCEL_WINDOW, sigma, x)
    hi = np.interp(sigma + ACCEL_WINDOW, sigma, x)
    span = np.minimum(sigma + ACCEL_WINDOW, float(K)) - np.maximum(sigma - ACCEL_WINDOW, 0.0)
    u_knot = np.where(rests, 0.0, (hi - lo) / (2.0 * span))
    at = {float(s): i for i, s in enumerate(sigma)}
    phases = []
    for pc in pieces:
        i0, i1 = at[float(pc.sigma0)], at[float(pc.sigma1)]
        L = pc.sigma1 - pc.sigma0
        T = float(t[i1] - t[i0])
        rates = (
            rate[i0] * T / L,
            u_knot[i0] * T * T / L,
            rate[i1] * T / L,
            u_knot[i1] * T * T / L,
        )
        phases.append((pc, T, tuple(float(r) for r in rates)))
    m = _write(scenario, phases, end)
    object.__setattr__(m, "_pieces", tuple(pieces))  # the sigma range of each phase
    return m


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
        out.append(Phase(t0, T, HERMITE5, pc.start, pc.end, via=pc.via, rates=(v0, a0, v1, a1)))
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
        T = ph.duration_s * factor
        phases.append(
            Phase(t0, T, ph.profile, ph.start, ph.end, ph.brake_s2, via=ph.via, rates=ph.rates)
        )
        t0 += T
    out = MotionMap(
        m.dim, m.reference_center, m.reference_yaw_rad, tuple(phases), start=m.start, end=m.end
    )
    if hasattr(m, "_pieces"):  # the sigma range of each phase stays the same
        object.__setattr__(out, "_pieces", m._pieces)
    return out


INITIAL_WIDTH = 0.3
"""The blend half-width every corner starts from, in legs."""
WIDTH_ROUNDS = 5
"""Rounds of halving the widths of corners whose blend is not proven clear."""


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
    """Per phase, the route leg it belongs to (a blend: the leg it enters)."""


def blend_route(
    scenario: Scenario,
    poses: list[BoxPose],
    certify: Callable[[MotionMap], Any],
    *,
    end: str = "hold",
) -> BlendResult:
    """Blend the route through poses, narrowing each corner whose blend the certificate does not
    prove clear (obstacle, domain) until it is, or until it is sharp.

    certify: map -> certificate (``ok``, ``violations`` with ``constraint`` and ``phase``).
    Returns the first certified map, or the last one tried (its certificate says why not).
    Raises :class:`BlendError` for a route of one leg (nothing to blend)."""
    K = len(poses) - 1
    if K < 2:
        raise BlendError("a route of one leg has no corner to blend")
    widths = [INITIAL_WIDTH] * (K - 1)
    for _ in range(WIDTH_ROUNDS + 1):
        m = blended_map(scenario, poses, widths, end=end)
        pieces = m._pieces  # type: ignore[attr-defined]
        corners = tuple(
            round(pc.sigma0 + (pc.sigma1 - pc.sigma0) / 2) if pc.via is not None else None
            for pc in pieces
        )
        legs = tuple(min(K - 1, math.floor(pc.sigma0 + 1e-9)) for pc in pieces)
        cert = certify(m)
        if cert.ok:
            break
        narrow = {
            corners[v.phase]
            for v in cert.violations
            if v.constraint in ("obstacle", "domain") and v.phase is not None
        } - {None}
        if not narrow or any(v.constraint not in ("obstacle", "domain") for v in cert.violations):
            break
        for c in narrow:
            assert c is not None
            w = widths[c - 1] / 2.0
            widths[c - 1] = w if w >= MIN_WIDTH else 0.0
    return BlendResult(m, cert, tuple(widths), corners, legs)
