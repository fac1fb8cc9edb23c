"""The leader ("commander") form of a motion map (paper section 2, Observations 1 and 2).

n + 1 leaders (3 in 2-D, 4 in 3-D) at corners of the start box define the affine map uniquely:
their reference positions P_k and current positions p_k(t) give Q and D.  Each follower's
barycentric weights alpha_i with respect to the leaders' reference positions are fixed, and
x_i(t) = sum_k alpha_ik p_k(t).  The conversions both ways are exact (up to rounding).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from firmware_sim.evaluator import affine_state
from firmware_sim.motion_map import MotionMap


def leader_references(center: np.ndarray, size: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Leaders' reference positions: corners A, B, C (and D in 3-D) of a box.

    center: box centre, m, shape (dim,); size: edges, m, shape (dim,); yaw_rad: box yaw, rad.
    Returns shape (dim + 1, dim), m: A = (-,-[,-]), B = A + edge x, C = A + edge y, D = A + edge z.
    """
    center = np.asarray(center, dtype=float)
    size = np.asarray(size, dtype=float)
    dim = len(center)
    local = np.tile(-size / 2, (dim + 1, 1))
    for k in range(dim):
        local[k + 1, k] = size[k] / 2
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.eye(dim)
    R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
    return local @ R.T + center


def barycentric_weights(leader_refs: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Each follower's fixed weights alpha_i (summing to 1) with respect to the leaders.

    leader_refs: leaders' reference positions, m, shape (dim + 1, dim).
    X: followers' reference positions, m, shape (N, dim).
    Returns weights, 1, shape (N, dim + 1).
    """
    P = np.asarray(leader_refs, dtype=float)
    A = np.vstack([P.T, np.ones(len(P))])  # (dim + 1, dim + 1)
    B = np.vstack([np.asarray(X, dtype=float).T, np.ones(len(X))])
    return np.linalg.solve(A, B).T


def leader_positions(m: MotionMap, t: float, leader_refs: np.ndarray) -> np.ndarray:
    """Leaders' positions at time t, s: shape (dim + 1, dim), m."""
    st = affine_state(m, t)
    return np.asarray(leader_refs) @ st.Q[0].T + st.D[0]


def map_from_leaders(
    leader_refs: np.ndarray, leader_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Q and D from the leaders' reference and current positions.

    leader_refs, leader_pos: m, shape (dim + 1, dim).
    Returns Q, 1, shape (dim, dim) and D, m, shape (dim,), with leader_pos = leader_refs Q^T + D.
    """
    P = np.asarray(leader_refs, dtype=float)
    p = np.asarray(leader_pos, dtype=float)
    dP = (P[1:] - P[0]).T  # columns: reference edge vectors
    dp = (p[1:] - p[0]).T
    Q = dp @ np.linalg.inv(dP)
    return Q, p[0] - Q @ P[0]


def followers_from_leaders(weights: np.ndarray, leader_pos: np.ndarray) -> np.ndarray:
    """Followers' positions x_i = sum_k alpha_ik p_k: weights (N, dim+1), leader_pos (dim+1, dim)
    in m -> (N, dim), m."""
    return np.asarray(weights) @ np.asarray(leader_pos)


# -- leaders chosen among the agents, and their followers' weights --------------------------------

WEIGHT_TOL = 1e-9
"""How far (1) a follower's weights may miss their two defining equations, sum alpha_k = 1 and
sum alpha_k P_k = X, relative to the reference scale, before :func:`follower_weights` refuses
them (a degenerate or nearly degenerate leader set)."""


class LeaderSetError(ValueError):
    """The leaders cannot carry the followers: too few, degenerate, or non-finite."""


def _affine_rows(P: np.ndarray) -> np.ndarray:
    """[P^T; 1]: shape (dim + 1, L) for L leader references P (L, dim)."""
    return np.vstack([P.T, np.ones(len(P))])


def _min_l1_weights(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The affine weights of points X (N, dim) w.r.t. L = dim + 1 or dim + 2 leaders P (L, dim)
    with the least sum |alpha_k| (the amplification of the leaders' errors): shape (N, L).

    dim + 1 leaders: the unique barycentric weights.  dim + 2: each point's weights form a line
    alpha0 + t n (n spans the null space of [P^T; 1]); sum |alpha0_k + t n_k| is convex and
    piecewise linear in t, so its minimum is at one of the breakpoints t = -alpha0_k / n_k.
    """
    A = _affine_rows(P)
    B = np.vstack([X.T, np.ones(len(X))])
    a0 = (np.linalg.pinv(A) @ B).T  # (N, L): the least-norm weights
    rank = affine_rank(P) + 1
    if len(P) == rank:
        return a0
    n = np.linalg.svd(A)[2][rank]  # spans the null space (one-dimensional: L = rank + 1)
    nz = np.flatnonzero(np.abs(n) > 1e-12)
    cands = -a0[:, nz] / n[nz]  # (N, C)
    costs = np.abs(a0[:, None, :] + cands[:, :, None] * n[None, None, :]).sum(axis=2)
    best = cands[np.arange(len(X)), np.argmin(costs, axis=1)]
    return a0 + best[:, None] * n[None, :]


def affine_rank(X: np.ndarray, tol: float = 1e-9) -> int:
    """The dimension of the affine span of points X (N, dim), m: 2 for a flat swarm in 3-D.
    tol is relative to the points' extent."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    d = X - X.mean(axis=0)
    scale = max(float(np.max(np.abs(d), initial=0.0)), 1e-300)
    return int(np.linalg.matrix_rank(d / scale, tol=tol)) if len(X) > 1 else 0


def weight_sets(leader_refs: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Every follower's weights for every leader set it may follow.

    leader_refs: the leaders' reference positions, m, shape (L, dim), L = r + 1 or r + 2 where
        r is the affine dimension of leaders and followers together (dim, or dim - 1 for a flat
        swarm in 3-D: its followers then need only the leaders in its plane).
    X: the followers' reference positions, m, shape (N, dim).
    Returns weights, 1, shape (S, N, L): set 0 uses all L leaders; with L = r + 2, set j >= 1
    leaves leader j - 1 out (its weight is exactly 0), the set a follower falls back to when
    that leader falls silent.  Each row sums to 1 and reproduces X (within :data:`WEIGHT_TOL`
    of the reference scale), else :class:`LeaderSetError` says which set is degenerate.
    """
    P = np.asarray(leader_refs, dtype=float)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    L, _dim = P.shape
    if not (np.isfinite(P).all() and np.isfinite(X).all()):
        raise LeaderSetError("leaders: reference positions must be finite")
    r = affine_rank(np.vstack([P, X]))
    if L not in (r + 1, r + 2):
        raise LeaderSetError(
            f"leaders: {L} reference positions for a swarm spanning {r}-D; give {r + 1} (the "
            f"affine map's minimum) or {r + 2} (one may fall silent)"
        )
    subsets = [list(range(L))]
    if r + 2 == L:
        subsets += [[k for k in range(L) if k != j] for j in range(L)]
    scale = max(1.0, float(np.max(np.abs(np.vstack([P, X])))))
    out = np.zeros((len(subsets), len(X), L))
    for s, keep in enumerate(subsets):
        Ps = P[keep]
        if affine_rank(Ps) < r:
            raise LeaderSetError(
                f"leaders {keep}: their reference positions do not span the swarm's {r}-D "
                "(collinear or coplanar); choose leaders that do"
            )
        out[s][:, keep] = _min_l1_weights(Ps, X)
        resid = float(np.abs(out[s] @ P - X).max(initial=0.0))
        resid = max(resid, float(np.abs(out[s].sum(axis=1) - 1.0).max(initial=0.0)) * scale)
        if not resid <= WEIGHT_TOL * scale:
            raise LeaderSetError(
                f"leaders {keep}: the weights miss their references by {resid:.3g} m (nearly "
                "degenerate leaders); choose leaders further apart"
            )
    return out


def amplification(weights: np.ndarray) -> np.ndarray:
    """sum_k |alpha_ik| per follower, its worst over the leader sets: weights (S, N, L) -> (N,).
    A follower's setpoint error is at most this times a leader's (docs/leaders.md)."""
    return np.abs(np.asarray(weights)).sum(axis=2).max(axis=0)


def choose_leaders(X: np.ndarray, count: int, candidates: int = 12) -> tuple[int, ...]:
    """The leaders among the agents: count = r + 1 or r + 2 indices (r: the swarm's affine
    dimension, :func:`affine_rank`) into X whose weight
    sets (:func:`weight_sets`) have the smallest worst amplification over every follower.

    X: the agents' reference positions, m, shape (N, dim), N >= count.
    candidates: how many agents are searched (the extreme ones: farthest from the centroid
        first; the best leaders span the swarm, so they are among its outermost points).
    Deterministic: ties go to the lowest indices.  Returns sorted indices.
    """
    X = np.asarray(X, dtype=float)
    N = len(X)
    dim = affine_rank(X)
    if count not in (dim + 1, dim + 2):
        raise LeaderSetError(
            f"{count} leaders for a swarm spanning {dim}-D; give {dim + 1} or {dim + 2}"
        )
    if count > N:
        raise LeaderSetError(
            f"leaders.count: {count} leaders need at least {count} agents, got {N}"
        )
    far = np.linalg.norm(X - X.mean(axis=0), axis=1)
    pool = sorted(np.argsort(-far, kind="stable")[: max(candidates, count)].tolist())
    best: tuple[float, tuple[int, ...]] | None = None
    for combo in itertools.combinations(pool, count):
        try:
            amp = float(amplification(weight_sets(X[list(combo)], X)).max())
        except LeaderSetError:
            continue
        if best is None or amp < best[0] - 1e-12:
            best = (amp, combo)
    if best is None:
        raise LeaderSetError(
            f"leaders: no {count} of the agents span {dim}-D; the swarm is degenerate"
        )
    return best[1]


# -- following: the newest leader states, extrapolated --------------------------------------------


@dataclass(frozen=True)
class LeaderState:
    """One leader's setpoint state as it streams it (:mod:`firmware_sim.leader_wire`)."""

    t_s: float
    """Mission time of the state, s since the map's start."""
    position: np.ndarray
    """m, shape (dim,)."""
    velocity: np.ndarray
    """m/s, shape (dim,)."""
    acceleration: np.ndarray
    """m/s^2, shape (dim,)."""

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Extrapolated to mission time t_s (s) to second order: (p m, v m/s, a m/s^2), each
        shape (dim,).  Its error is at most min(A h^2, J h^3 / 6) for h = t_s - t_s of the state,
        A and J bounds on the leader's acceleration and jerk (docs/leaders.md)."""
        h = t_s - self.t_s
        p = self.position + self.velocity * h + 0.5 * self.acceleration * h * h
        return p, self.velocity + self.acceleration * h, self.acceleration


def leader_setpoint(
    past: LeaderState, nxt: LeaderState | None, t_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One leader's setpoint at mission time t_s (s) from its state at or before t_s and the
    next one (or None): the position extrapolated from past (error at most A h^2), the velocity
    and acceleration interpolated linearly to nxt when there is one.  Each shape (dim,)."""
    p, v, a = past.at(t_s)
    if nxt is not None and nxt.t_s > past.t_s:
        f = (t_s - past.t_s) / (nxt.t_s - past.t_s)
        v = (1.0 - f) * past.velocity + f * nxt.velocity
        a = (1.0 - f) * past.acceleration + f * nxt.acceleration
    return p, v, a


def follow(
    weights: np.ndarray,
    states: Sequence[tuple[LeaderState | None, LeaderState | None]],
    t_s: float,
    horizon_s: float,
) -> tuple[int, tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """A follower's setpoint at mission time t_s from the leaders' streamed states.

    weights: its weights, 1, shape (S, L) (:func:`weight_sets` for one follower).
    states: per leader, (the newest state at or before t_s, the first one after it), either
        None when not heard.  Leaders stream ahead (each state is for its send time plus the
        latency bound), so on time both exist.
    t_s: the follower's mission time, s.  horizon_s: H, s: a leader whose state at or before
        t_s is older than H (or missing) is silent.
    The position is the past state extrapolated to second order (its error is at most A h^2,
    h <= H, the certified bound); the velocity and acceleration, which only feed the vehicle's
    controller, are interpolated linearly to the next state when there is one (an extrapolated
    acceleration lags by h, and a vehicle fed that lags further: docs/leaders.md).
    Returns (the weight set used, (p m, v m/s, a m/s^2) each shape (dim,)), or None when the
    silent leaders leave no set: set 0 when every leader is heard, set j + 1 when only leader
    j is silent (with r + 2 leaders).
    """
    heard = [past is not None and 0.0 <= t_s - past.t_s <= horizon_s for past, _ in states]
    if all(heard):
        use = 0
    elif weights.shape[0] > 1 and heard.count(False) == 1:
        use = heard.index(False) + 1
    else:
        return None
    w = weights[use]
    p = v = a = None
    for k, (past, nxt) in enumerate(states):
        if w[k] == 0.0 or past is None:
            continue
        pk, vk, ak = leader_setpoint(past, nxt, t_s)
        p = w[k] * pk if p is None else p + w[k] * pk
        v = w[k] * vk if v is None else v + w[k] * vk
        a = w[k] * ak if a is None else a + w[k] * ak
    assert p is not None and v is not None and a is not None
    return use, (p, v, a)
