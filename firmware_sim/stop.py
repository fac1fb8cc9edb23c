"""A certified stop from any instant: the swarm slows to rest on its own certified path.

A stop is a deterministic function of (map, t_h) alone, computed by this module on the server
(which certifies it) and onboard (which flies it), with the evaluator's own code paths
(:func:`firmware_sim.evaluator.evaluate_on_path`, :func:`firmware_sim.evaluator.path_state`).
The stop message therefore only needs (mission, version, t_h).

Within phase k (duration T, profile s(tau), poses a -> b) every point of the path is pose(s),
s in [0, 1], and every agent's position depends on s only.  A stop re-times the rest of the
current phase: s keeps running from s_h = s(tau_h) at its rate r0 = s'(tau_h) / T (1/s), then
slows to rest at s_f <= 1 with the brake profile b(u) = 1 - (1 - u)^3, u in [0, 1]:

    s(t)   = s_h + (s_f - s_h) b(u),      u = (t - t_h) / T_b
    ds/dt  = r0 (1 - u)^2                 (r0 at t_h: velocity continuous; 0 at rest)
    d2s/dt2 = -2 r0 (1 - u) / T_b         (|d2s/dt2| <= 2 r0 / T_b)

with s_f - s_h = r0 T_b / 3 (position and velocity continuous at t_h; the acceleration steps
there, within the limits on both sides).  The agents never leave their certified path (s stays in
[s_h, s_f], a sub-segment of phase k's), so separation, obstacle and domain clearance are the
plan certificate's; only the actuator limits during the deceleration need a proof.  The phase's
``brake_s2`` (beta, 1/s^2) is the largest |d2s/dt2| the stop certificate
(:mod:`service.stop_certificate`) proved safe for every s in [0, 1] and every path rate up to the
phase's largest, so the rule is:

- **rest**: at t_h <= 0, after the map's end, or where s' = 0 (a phase boundary): hold pose(s_h).
- **brake**: if beta > 0 and the brake with T_b = 2 r0 / beta (so |d2s/dt2| <= beta) ends inside
  the phase (s_f = s_h + 2 r0^2 / (3 beta) <= 1): brake, then hold pose(s_f).
- **finish**: otherwise keep flying the map to the end of the first phase from k on that ends at
  rest (phase k itself unless the map flies through its corners, map version 5: the plan's
  certificate covers every instant of it) and hold that phase's end pose.

Times are the map's own (s since its t = 0); t_h is the common mission time every agent switches
at.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from firmware_sim.evaluator import (
    AffineState,
    affine_state,
    evaluate,
    evaluate_on_path,
    path_state,
    swarm_setpoints,
)
from firmware_sim.motion_map import BoxPose

if TYPE_CHECKING:
    from collections.abc import Sequence

    from firmware_sim.motion_map import MotionMap

Vector = tuple[float, ...]

REST = "rest"
"""Stop kind: already at rest at t_h; hold."""
BRAKE = "brake"
"""Stop kind: brake along the path within |d2s/dt2| <= beta, then hold."""
FINISH = "finish"
"""Stop kind: finish the current phase as planned (no brake fits), then hold."""

_FIELDS = ("Q", "dQ", "ddQ", "D", "dD", "ddD", "c", "dc", "ddc")


@dataclass(frozen=True)
class Stop:
    """The stop of a map from one instant: where on which phase the swarm comes to rest, when."""

    t_h_s: float
    """The stop's switching time t_h, s since the map's start."""
    phase: int
    """Index of the phase the swarm comes to rest on (for a finish through moving phase
    boundaries, the phase that ends at rest, not the one t_h is in)."""
    kind: str
    """:data:`REST`, :data:`BRAKE` or :data:`FINISH`."""
    s_h: float
    """Path parameter at t_h, 1, in [0, 1]."""
    rate_h: float
    """r0, the path rate ds/dt at t_h, 1/s, >= 0."""
    delta_s: float
    """s_f - s_h, the path parameter still travelled, 1, >= 0 (s_f <= 1; for a finish through
    moving phase boundaries, what is left of the phase t_h is in)."""
    duration_s: float
    """Time from t_h to rest, s, >= 0 (T_b for a brake, the phase's remaining time to finish)."""

    @property
    def s_f(self) -> float:
        """The path parameter the swarm rests at, 1 (computed as the setpoints do; a finished
        phase rests at exactly 1)."""
        return 1.0 if self.kind == FINISH else self.s_h + self.delta_s

    @property
    def t_rest_s(self) -> float:
        """When the swarm is at rest, s since the map's start."""
        return self.t_h_s + self.duration_s

    def path_rates(self, t: float) -> tuple[float, float, float]:
        """(s, ds/dt 1/s, d2s/dt2 1/s^2) of a brake at time t > t_h, s (a :data:`BRAKE` only)."""
        if t >= self.t_rest_s:  # not u >= 1: t_h + T_b - t_h may round to just below T_b
            return self.s_h + self.delta_s, 0.0, 0.0
        w = 1.0 - (t - self.t_h_s) / self.duration_s
        return (
            self.s_h + self.delta_s * (1.0 - w * w * w),
            self.rate_h * w * w,
            -2.0 * self.rate_h * w / self.duration_s,
        )

    def setpoint(self, m: MotionMap, t: float, X: Sequence[float]) -> tuple[Vector, Vector, Vector]:
        """One agent's setpoint under this stop (see :func:`stop_setpoint`); m: the same map."""
        if t <= self.t_h_s:
            return evaluate(m, t, X)
        ph = m._packed[self.phase]
        if self.kind == BRAKE:
            s, sd, sdd = self.path_rates(t)
            return evaluate_on_path(m, ph, s, sd, sdd, X)
        if self.kind == FINISH and t < self.t_rest_s:
            return evaluate(m, t, X)  # the map itself, until it rests
        return evaluate_on_path(m, ph, self.s_f, 0.0, 0.0, X)

    def state(self, m: MotionMap, t: np.ndarray | Sequence[float] | float) -> AffineState:
        """Q, D, c and their derivatives under this stop at times t, s, shape (K,) (vectorised
        :meth:`setpoint`: the same rule and the evaluator's vectorised path)."""
        t = np.atleast_1d(np.asarray(t, dtype=float)).ravel()
        after = t > self.t_h_s
        if self.kind == FINISH:  # the map itself until it rests
            after &= t >= self.t_rest_s
        if not after.any():
            return affine_state(m, t)
        ta = t[after]
        if self.kind == BRAKE:
            u = (ta - self.t_h_s) / self.duration_s
            w = np.where(ta >= self.t_rest_s, 0.0, 1.0 - np.minimum(u, 1.0))
            s = self.s_h + self.delta_s * (1.0 - w * w * w)
            sd = self.rate_h * w * w
            sdd = -2.0 * self.rate_h * w / self.duration_s
        else:
            s = np.full(ta.shape, self.s_f)
            sd = np.zeros(ta.shape)
            sdd = np.zeros(ta.shape)
        post = path_state(m, self.phase, ta, s, sd, sdd)
        if after.all():
            return post
        pre = affine_state(m, t[~after])
        cat = {}
        for f in _FIELDS:
            full = np.empty((len(t), *getattr(post, f).shape[1:]))
            full[after] = getattr(post, f)
            full[~after] = getattr(pre, f)
            cat[f] = full
        return AffineState(t=t, xbar=post.xbar, **cat)


def plan_stop(m: MotionMap, t_h: float) -> Stop:
    """The stop of map m from time t_h, s since the map's start (any real).

    Deterministic in (m, t_h) alone, in plain floats: the server and every agent compute the
    same stop.  See the module doc for the rule.
    """
    if t_h <= 0.0:
        return Stop(t_h, 0, REST, 0.0, 0.0, 0.0, 0.0)
    P = len(m.phases)
    if t_h >= m.duration_s:
        return Stop(t_h, P - 1, REST, 1.0, 0.0, 0.0, 0.0)
    k = bisect.bisect_right(m._starts, t_h) - 1
    ph = m._packed[k]
    T = ph[1]
    tau = (t_h - ph[0]) / T
    s_h, s1, _, _ = ph[2](tau)
    r0 = s1 / T
    if not r0 > 0.0:
        return Stop(t_h, k, REST, s_h, 0.0, 0.0, 0.0)
    beta = m.phases[k].brake_s2
    if beta > 0.0:
        T_b = 2.0 * r0 / beta
        delta = r0 * T_b / 3.0
        if s_h + delta <= 1.0:
            return Stop(t_h, k, BRAKE, s_h, r0, delta, T_b)
    j = m.rest_after(k)  # k itself unless phase k ends moving (map version 5)
    if j == k:
        return Stop(t_h, k, FINISH, s_h, r0, 1.0 - s_h, ph[0] + T - t_h)
    return Stop(t_h, j, FINISH, s_h, r0, 1.0 - s_h, m.phases[j].t1_s - t_h)


def stop_setpoint(
    m: MotionMap, t_h: float, t: float, X: Sequence[float]
) -> tuple[Vector, Vector, Vector]:
    """One agent's setpoint when the map is stopped at t_h: position, velocity, acceleration.

    m: the motion map; t_h: the stop's switching time, s since the map's start; t: the time,
    s since the map's start (before t_h: the map itself); X: the agent's reference position,
    m, length dim.  Returns (x m, v m/s, a m/s^2), each a tuple of length dim.  An agent that
    flies a stop for many ticks calls :func:`plan_stop` once and then :meth:`Stop.setpoint`.
    """
    return plan_stop(m, t_h).setpoint(m, t, X)


def stop_swarm(
    m: MotionMap, t_h: float, t: float, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Setpoints of N agents at one time when the map is stopped at t_h (vectorised).

    m: the motion map; t_h, t: s since the map's start; X: reference positions, m, shape (N, dim).
    Returns (x m, v m/s, a m/s^2), each shape (N, dim).
    """
    return swarm_setpoints(plan_stop(m, t_h).state(m, t), X)


def stop_time(m: MotionMap, t_h: float) -> float:
    """Time from t_h until the stopped swarm is at rest, s (0 when already at rest)."""
    return plan_stop(m, t_h).duration_s


def stop_pose(m: MotionMap, t_h: float) -> BoxPose:
    """The containment box's pose where the swarm comes to rest after a stop at t_h, s."""
    stop = plan_stop(m, t_h)
    return m.phases[stop.phase].pose(stop.s_f)
