"""Minimum-time phase durations under the actuator limits.

Within a phase every acceleration scales as 1/T^2: with tau = t / T,
x_i''(t) = A_i(tau) / T^2, where A_i is the acceleration the same phase would have with T = 1 s.
So the limits give closed forms once the peak of A over the phase and the swarm is known:

- 2-D, |F| = m |A| / T^2 <= f_max:  T* = sqrt(m max|A| / f_max)  (a cycloid translation of
  length l has max|A| = 2 pi l, so T* = sqrt(2 pi m l / f_max), the paper's eq. 18).
- 3-D, thrust m |A u + g e_z| with u = 1/T^2: |A u + g e_z|^2 is a convex quadratic in u equal
  to g^2 at u = 0, so the upper limit holds exactly for u up to its positive root; the lower
  limit is kept through the vertical component, m (A_z u + g) >= f_min (the certificate proves
  the lower bound through the same supporting direction), which holds for u <= (g - f_min/m)/(-A_z).
  The thrust's tilt from the vertical stays within theta_max when
  |A_xy| u <= tan(theta_max) (A_z u + g), i.e. for
  u <= tan(theta_max) g / (|A_xy| - tan(theta_max) A_z) where that denominator is positive.

Speed and acceleration limits (a vehicle's controller's, :class:`service.scenario.Limits`)
follow the same scaling: velocities scale as 1/T, so with V(tau) the unit-duration velocity,
horizontal speed |V_xy| / T <= v_xy gives T >= max |V_xy| / v_xy, the climb rate V_z / T <= v_up
gives T >= max V_z / v_up, the descent rate T >= max (-V_z) / v_down, and the horizontal
acceleration |A_xy| / T^2 <= a_xy gives T >= sqrt(max |A_xy| / a_xy).  Each of these quantities
is convex (a norm of an affine function of X) or affine in X, so the hull vertices give its
maximum over the swarm; the phase's T* is the largest of all.

The peak over the swarm is taken at a superset of the convex hull's vertices
(:func:`service.swarm.hull_vertices`; |A_i| is convex in X_i, so this is exact whatever the
swarm's shape, flat or not, and independent of N) and over tau on a fine grid; the certificate
then proves the result between samples, and the planner adds a small margin
(:data:`TIMING_MARGIN`) so that the proof's slack fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_sim.evaluator import phase_state
from firmware_sim.motion_map import MotionMap

TAU_SAMPLES = 2048
"""Intervals of the tau grid per phase used to find peaks (includes tau = 1/4, 3/4 exactly)."""

TIMING_MARGIN = 1e-4
"""Relative lengthening of minimum durations, 1: force peaks land at 1 - 2e-4 of the limit."""


@dataclass(frozen=True)
class PhaseTiming:
    """The minimum duration of one phase and what binds it."""

    min_duration_s: float
    """T*, s (0 when the phase does not move the box)."""
    binding_vertex: int
    """Index into the hull vertices of the agent that sets T*, or -1."""
    binding_tau: float
    """Normalised time of the binding peak, 1."""
    binding: str = ""
    """Which limit sets T*: ``force``, ``thrust`` (upper, lower or tilt), ``speed_xy``,
    ``speed_up``, ``speed_down`` or ``acc_xy``; empty when the phase does not move."""


def unit_accelerations(unit_map: MotionMap, hull_X: np.ndarray) -> np.ndarray:
    """A_k(tau) of every phase at unit duration, at the hull vertices.

    unit_map: the map with every phase's duration set to 1 s.
    hull_X: hull vertices' reference positions, m, shape (H, dim).
    Returns accelerations, m/s^2 (at T = 1 s), shape (P, TAU_SAMPLES + 1, H, dim).  Memory grows
    with P; :func:`unit_phase_accelerations` gives one phase at a time.
    """
    P = len(unit_map.phases)
    out = np.empty((P, TAU_SAMPLES + 1, len(hull_X), unit_map.dim))
    for k in range(P):  # phase by phase: O(P) in all
        out[k] = unit_phase_accelerations(unit_map, k, hull_X)
    return out


def unit_phase_accelerations(unit_map: MotionMap, k: int, hull_X: np.ndarray) -> np.ndarray:
    """A_k(tau) of phase k at unit duration, at the hull vertices (local frame).

    unit_map: the map with every phase's duration set to 1 s; k: the phase's index.
    hull_X: hull vertices' reference positions, m, shape (H, dim).
    Returns accelerations, m/s^2 (at T = 1 s), shape (TAU_SAMPLES + 1, H, dim).
    """
    tau = np.linspace(0.0, 1.0, TAU_SAMPLES + 1)
    # sample each phase strictly inside its own interval so phase boundaries are not ambiguous
    inner = np.clip(tau, 1e-12, 1.0 - 1e-12)
    t0 = unit_map.phases[k].t0_s
    return phase_state(unit_map, k, t0 + inner).accelerations(hull_X)


def minimum_duration_2d(A: np.ndarray, mass_kg: float, max_force_N: float) -> PhaseTiming:
    """T* for a 2-D phase.

    A: unit-duration accelerations, m/s^2, shape (K, H, 2); mass_kg: kg; max_force_N: N.
    """
    mag = np.linalg.norm(A, axis=-1)
    k, h = np.unravel_index(int(np.argmax(mag)), mag.shape)
    peak = float(mag[k, h])
    if peak <= 0.0:
        return PhaseTiming(0.0, -1, 0.0)
    T = math.sqrt(mass_kg * peak / max_force_N)
    return PhaseTiming(T, int(h), k / (mag.shape[0] - 1), "force")


def minimum_duration_3d(
    A: np.ndarray,
    mass_kg: float,
    min_thrust_N: float,
    max_thrust_N: float,
    g: float,
    max_tilt_rad: float | None = None,
) -> PhaseTiming:
    """T* for a 3-D phase (ENU, thrust includes gravity g m/s^2).

    A: unit-duration accelerations, m/s^2, shape (K, H, 3); mass_kg: kg; thrust limits: N;
    max_tilt_rad: largest thrust tilt from the vertical, rad, or None for no tilt limit.
    """
    fmax = max_thrust_N / mass_kg
    fmin = min_thrust_N / mass_kg
    a2 = np.einsum("khi,khi->kh", A, A)
    az = A[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        # |A|^2 u^2 + 2 g A_z u + g^2 - fmax^2 = 0, positive root
        c = g * g - fmax * fmax  # < 0 when hover is feasible
        disc = np.sqrt(np.maximum((g * az) ** 2 - a2 * c, 0.0))
        u_up = np.where(a2 > 0, (-g * az + disc) / a2, np.inf)
        # vertical component g + A_z u >= fmin
        u_lo = np.where(az < 0, (g - fmin) / (-az), np.inf)
    u = np.minimum(u_up, u_lo)
    if max_tilt_rad is not None:
        tan_t = math.tan(max_tilt_rad)
        den = np.linalg.norm(A[..., :2], axis=-1) - tan_t * az
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.minimum(u, np.where(den > 0, tan_t * g / den, np.inf))
    k, h = np.unravel_index(int(np.argmin(u)), u.shape)
    umin = float(u[k, h])
    if not math.isfinite(umin):
        return PhaseTiming(0.0, -1, 0.0)
    return PhaseTiming(1.0 / math.sqrt(umin), int(h), k / (u.shape[0] - 1), "thrust")


def unit_phase_velocities(unit_map: MotionMap, k: int, hull_X: np.ndarray) -> np.ndarray:
    """V_k(tau) of phase k at unit duration, at the hull vertices, on the timing's tau grid.

    unit_map: the map with every phase's duration set to 1 s; k: the phase's index.
    hull_X: hull vertices' reference positions, m, shape (H, dim).
    Returns velocities, m/s (at T = 1 s), shape (TAU_SAMPLES + 1, H, dim).
    """
    tau = np.linspace(0.0, 1.0, TAU_SAMPLES + 1)
    inner = np.clip(tau, 1e-12, 1.0 - 1e-12)
    t0 = unit_map.phases[k].t0_s
    return phase_state(unit_map, k, t0 + inner).apply(hull_X)[1]


def minimum_duration_kinematic(
    V: np.ndarray,
    A: np.ndarray,
    *,
    max_speed_xy_mps: float | None,
    max_speed_up_mps: float | None,
    max_speed_down_mps: float | None,
    max_acc_xy_mps2: float | None,
) -> PhaseTiming:
    """T* of a phase under the speed and acceleration limits (module doc).

    V: unit-duration velocities, m/s, shape (K, H, dim); A: unit-duration accelerations, m/s^2,
    shape (K, H, dim); the limits in m/s and m/s^2, None for none (vertical ones: 3-D only).
    Returns the largest of the limits' minimum durations, with what binds it.
    """
    best = PhaseTiming(0.0, -1, 0.0)
    K = V.shape[0]
    candidates: list[tuple[str, np.ndarray, float | None, bool]] = [
        ("speed_xy", np.linalg.norm(V[..., :2], axis=-1), max_speed_xy_mps, False),
        ("acc_xy", np.linalg.norm(A[..., :2], axis=-1), max_acc_xy_mps2, True),
    ]
    if V.shape[-1] == 3:
        candidates += [
            ("speed_up", V[..., 2], max_speed_up_mps, False),
            ("speed_down", -V[..., 2], max_speed_down_mps, False),
        ]
    for name, values, limit, squared in candidates:
        if limit is None or values.size == 0:
            continue
        k, h = np.unravel_index(int(np.argmax(values)), values.shape)
        peak = float(values[k, h])
        if peak <= 0.0:
            continue
        duration = math.sqrt(peak / limit) if squared else peak / limit
        if duration > best.min_duration_s:
            best = PhaseTiming(duration, int(h), k / (K - 1), name)
    return best


def slowest(a: PhaseTiming, b: PhaseTiming) -> PhaseTiming:
    """The timing with the longer minimum duration (a on ties)."""
    return b if b.min_duration_s > a.min_duration_s else a
