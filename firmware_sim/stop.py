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
from dataclasses import dataclass, replace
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
    """The stop of a map from one instant: where on which phase the swarm comes to rest, when.

    A brake runs in its segment's path parameter sigma (:meth:`MotionMap.segment`): within one
    phase (every map that rests between its phases) sigma is the phase's own s; across moving
    phase boundaries (a blended map, version 5) it runs from the segment's first phase on, and
    ``segment_first`` names that phase.
    """

    t_h_s: float
    """The stop's switching time t_h, s since the map's start."""
    phase: int
    """Index of the phase the swarm comes to rest on (for a finish through moving phase
    boundaries, the phase that ends at rest, not the one t_h is in)."""
    kind: str
    """:data:`REST`, :data:`BRAKE` or :data:`FINISH`."""
    s_h: float
    """Path parameter at t_h, 1: the phase's s in [0, 1], or the segment's sigma for a brake
    across phases."""
    rate_h: float
    """r0, the path rate ds/dt (or dsigma/dt) at t_h, 1/s, >= 0."""
    delta_s: float
    """The path parameter still travelled, 1, >= 0 (a brake: s_f - s_h; a finish: what is left
    of the phase t_h is in)."""
    duration_s: float
    """Time from t_h to rest, s, >= 0 (T_b for a brake, the remaining time to finish)."""
    segment_first: int | None = None
    """For a brake across phase boundaries: the first phase of the segment sigma runs in;
    None: the brake stays in ``phase`` (sigma is its s)."""
    s_rest: float | None = None
    """For a brake across phase boundaries: the phase's own s where the swarm rests, 1."""
    brake_from_s: float | None = None
    """When the brake begins, s since the map's start, if later than t_h: a stop in a curve, or
    one whose brake would not fit in its segment, flies the plan on to the start of the next
    straight segment whose brake fits, and brakes there (None: at t_h)."""

    @property
    def s_f(self) -> float:
        """The path parameter the swarm rests at on :attr:`phase`, 1 (computed as the setpoints
        do; a finished phase rests at exactly 1)."""
        if self.kind == FINISH:
            return 1.0
        if self.segment_first is None or self.s_rest is None:
            return self.s_h + self.delta_s
        return self.s_rest

    @property
    def t_rest_s(self) -> float:
        """When the swarm is at rest, s since the map's start."""
        return self.t_h_s + self.duration_s

    def path_rates(self, t: float) -> tuple[float, float, float]:
        """(s, ds/dt 1/s, d2s/dt2 1/s^2) of a brake at time t > t_h, s (a :data:`BRAKE` only)."""
        if t >= self.t_rest_s:  # not u >= 1: t_h + T_b - t_h may round to just below T_b
            return self.s_h + self.delta_s, 0.0, 0.0
        t_b, T_b = self._brake_window()
        w = 1.0 - (t - t_b) / T_b
        return (
            self.s_h + self.delta_s * (1.0 - w * w * w),
            self.rate_h * w * w,
            -2.0 * self.rate_h * w / T_b,
        )

    def _brake_window(self) -> tuple[float, float]:
        """(when the brake begins s, how long it lasts s)."""
        if self.brake_from_s is None:
            return self.t_h_s, self.duration_s
        return self.brake_from_s, self.duration_s - (self.brake_from_s - self.t_h_s)

    def setpoint(self, m: MotionMap, t: float, X: Sequence[float]) -> tuple[Vector, Vector, Vector]:
        """One agent's setpoint under this stop (see :func:`stop_setpoint`); m: the same map."""
        if t <= self.t_h_s or (self.brake_from_s is not None and t <= self.brake_from_s):
            return evaluate(m, t, X)
        if self.kind == BRAKE:
            s, sd, sdd = self.path_rates(t)
            if self.segment_first is not None:
                j, s, sd, sdd = _on_phase(m, self.segment_first, self.phase, s, sd, sdd)
                return evaluate_on_path(m, m._packed[j], s, sd, sdd, X)
            return evaluate_on_path(m, m._packed[self.phase], s, sd, sdd, X)
        if self.kind == FINISH and t < self.t_rest_s:
            return evaluate(m, t, X)  # the map itself, until it rests
        return evaluate_on_path(m, m._packed[self.phase], self.s_f, 0.0, 0.0, X)

    def state(self, m: MotionMap, t: np.ndarray | Sequence[float] | float) -> AffineState:
        """Q, D, c and their derivatives under this stop at times t, s, shape (K,) (vectorised
        :meth:`setpoint`: the same rule and the evaluator's vectorised path)."""
        t = np.atleast_1d(np.asarray(t, dtype=float)).ravel()
        after = t > self.t_h_s
        if self.kind == FINISH:  # the map itself until it rests
            after &= t >= self.t_rest_s
        if self.brake_from_s is not None:  # the map itself until the brake begins
            after &= t > self.brake_from_s
        if not after.any():
            return affine_state(m, t)
        ta = t[after]
        if self.kind == BRAKE:
            t_b, T_b = self._brake_window()
            u = (ta - t_b) / T_b
            w = np.where(ta >= self.t_rest_s, 0.0, 1.0 - np.minimum(u, 1.0))
            s = self.s_h + self.delta_s * (1.0 - w * w * w)
            sd = self.rate_h * w * w
            sdd = -2.0 * self.rate_h * w / T_b
        else:
            s = np.full(ta.shape, self.s_f)
            sd = np.zeros(ta.shape)
            sdd = np.zeros(ta.shape)
        if self.kind == BRAKE and self.segment_first is not None:
            post = _segment_state(m, self.segment_first, self.phase, ta, s, sd, sdd)
        else:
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
    stop = _brake_or_finish(m, k, t_h, s_h, r0)
    j = m.rest_after(k)
    if j > k and stop.kind == BRAKE and stop.t_rest_s > m.phases[j].t1_s:
        # slower than flying the map on to its next rest (a gentle brake proven in a curve,
        # or one begun far ahead): fly the map instead
        return Stop(t_h, j, FINISH, s_h, r0, 1.0 - s_h, m.phases[j].t1_s - t_h)
    return stop


def _brake_or_finish(m: MotionMap, k: int, t_h: float, s_h: float, r0: float) -> Stop:
    """The stop from t_h in phase k (progress s_h, rate r0 1/s) before the rule that a brake
    slower than finishing is not taken."""
    ph = m._packed[k]
    T = ph[1]
    first, sigma0, L = m.segment(k)
    last = m.segment_end(k)
    if first == last:  # a segment of its own: the brake stays in the phase
        beta = m.phases[k].brake_s2
        if beta > 0.0:
            T_b = 2.0 * r0 / beta
            delta = r0 * T_b / 3.0
            if s_h + delta <= 1.0:
                return Stop(t_h, k, BRAKE, s_h, r0, delta, T_b)
    else:  # a brake in the segment's sigma, through its moving boundaries
        beta = m.segment_brake_s2(k)
        if beta > 0.0:
            rate = L * r0
            T_b = 2.0 * rate / beta
            delta = rate * T_b / 3.0
            sigma_h = sigma0 + L * s_h
            _, end0, end_L = m.segment(last)
            if sigma_h + delta <= end0 + end_L:
                j, local, _, _ = _on_phase(m, first, last, sigma_h + delta, 0.0, 0.0)
                return Stop(t_h, j, BRAKE, sigma_h, rate, delta, T_b, first, local)
    j = m.rest_after(k)  # k itself unless phase k ends moving (map version 5)
    if j == k:
        return Stop(t_h, k, FINISH, s_h, r0, 1.0 - s_h, ph[0] + T - t_h)
    later = next_brake(m, k)
    if later is not None:
        return replace(later, t_h_s=t_h, duration_s=later.duration_s + later.t_h_s - t_h)
    return Stop(t_h, j, FINISH, s_h, r0, 1.0 - s_h, m.phases[j].t1_s - t_h)


def next_brake(m: MotionMap, k: int) -> Stop | None:
    """The first brake that fits after phase k and before the map's next rest, begun at the
    start of a straight segment: the stop (t_h = that start) a stop from inside phase k flies
    the plan to and then brakes with; None when none fits (the stop then finishes).
    Deterministic in (m, k)."""
    rest = m.rest_after(k)
    for j in range(k + 1, rest + 1):
        first, _, _ = m.segment(j)
        if first != j or m.phases[j].control is not None:
            continue  # not the start of a straight segment
        ph = m._packed[j]
        _, s1, _, _ = ph[2](0.0)
        rate = s1 / ph[1]
        last = m.segment_end(j)
        beta = m.phases[j].brake_s2 if last == j else m.segment_brake_s2(j)
        if not (rate > 0.0 and beta > 0.0):
            continue
        T_b = 2.0 * rate / beta
        delta = rate * T_b / 3.0
        t0 = ph[0]
        if last == j:
            if delta <= 1.0:
                return Stop(t0, j, BRAKE, 0.0, rate, delta, T_b, None, None, t0)
            continue
        _, end0, end_L = m.segment(last)
        if delta <= end0 + end_L:
            r, local, _, _ = _on_phase(m, j, last, delta, 0.0, 0.0)
            return Stop(t0, r, BRAKE, 0.0, rate, delta, T_b, j, local, t0)
    return None


def _on_phase(
    m: MotionMap, first: int, last: int, sigma: float, rate: float, acc: float
) -> tuple[int, float, float, float]:
    """Phase j of the segment first..last holding sigma, and (s, ds/dt, d2s/dt2) there."""
    j = first
    while j < last and m.segment(j + 1)[1] <= sigma:
        j += 1
    _, s0, L = m.segment(j)
    return j, min(max((sigma - s0) / L, 0.0), 1.0), rate / L, acc / L


def _segment_state(
    m: MotionMap,
    first: int,
    last: int,
    t: np.ndarray,
    sigma: np.ndarray,
    rate: np.ndarray,
    acc: np.ndarray,
) -> AffineState:
    """:func:`path_state` along a segment's sigma (vectorised :func:`_on_phase`)."""
    starts = np.array([m.segment(j)[1] for j in range(first, last + 1)])
    lengths = np.array([m.segment(j)[2] for j in range(first, last + 1)])
    idx = np.clip(np.searchsorted(starts, sigma, side="right") - 1, 0, len(starts) - 1)
    parts = {}
    for i in np.unique(idx):
        sel = idx == i
        L = lengths[i]
        s = np.clip((sigma[sel] - starts[i]) / L, 0.0, 1.0)
        parts[int(i)] = (sel, path_state(m, first + int(i), t[sel], s, rate[sel] / L, acc[sel] / L))
    any_state = next(iter(parts.values()))[1]
    cat = {}
    for f in _FIELDS:
        full = np.empty((len(t), *getattr(any_state, f).shape[1:]))
        for sel, st in parts.values():
            full[sel] = getattr(st, f)
        cat[f] = full
    return AffineState(t=t, xbar=any_state.xbar, **cat)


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
