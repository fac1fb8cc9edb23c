"""The onboard evaluator: the single source of truth for what a motion map means.

Two paths, which agree to 1e-12 (``tests/firmware_sim/test_evaluator.py``):

- :func:`evaluate`: one agent at one time, in plain Python floats.  This is what a vehicle runs
  every control tick; it allocates a few tuples and costs a few microseconds.
- :func:`affine_state` / :func:`evaluate_swarm`: numpy, many times or many agents at once.  The
  server's certificate and sampler use these, so the server proves safe exactly what flies.

Meaning of a phase with profile s(tau), tau = (t - t0) / T, and end poses a -> b:

    c(t)   = c_a + s (c_b - c_a)                  centre, m
    psi(t) = psi_a + s (psi_b - psi_a)            yaw, rad
    S(t)   = S_a + s (S_b - S_a)                  per-axis stretch, 1
    x_i(t) = c(t) + R(psi(t)) diag(S(t)) R(psi0)^T (X_i - Xbar)

A curved phase (one with ``control`` poses, map version 5) replaces the straight line by the
quartic Bezier curve through its five control poses, feature by feature
(:attr:`firmware_sim.motion_map.Phase.control`), and a ``"hermite5"`` phase's profile begins and
ends moving (:class:`firmware_sim.profiles.Hermite5`).

Before t = 0 every agent holds the map's first pose (its reference position, unless the map
starts elsewhere: :attr:`firmware_sim.motion_map.MotionMap.start`); after the map's end it holds
the final pose.  Velocities and accelerations are zero at both (the profiles start and stop at
rest).
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass
from math import cos, sin
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from firmware_sim.motion_map import MotionMap

Vector = tuple[float, ...]


def _phase_at(m: MotionMap, t: float) -> tuple[tuple, float, bool]:
    """(packed phase, tau, moving) for time t, s."""
    packed = m._packed
    if t <= 0.0:
        return packed[0], 0.0, False
    if t >= m.duration_s:
        return packed[-1], 1.0, False
    k = bisect.bisect_right(m._starts, t) - 1
    ph = packed[k]
    return ph, (t - ph[0]) / ph[1], True


def evaluate(m: MotionMap, t: float, X: Sequence[float]) -> tuple[Vector, Vector, Vector]:
    """Setpoint of one agent: position, velocity and acceleration at time t.

    m: the motion map.
    t: time since the map's start, s (any real; clamped to the map's hold poses outside it).
    X: the agent's reference position X_i, m, length dim.
    Returns (x, v, a): position m, velocity m/s, acceleration m/s^2, each a tuple of length dim.
    """
    ph, tau, moving = _phase_at(m, t)
    T = ph[1]
    s, s1, s2, _ = ph[2](tau)
    if moving:
        sd = s1 / T
        sdd = s2 / (T * T)
    else:
        sd = sdd = 0.0
    return evaluate_on_path(m, ph, s, sd, sdd, X)


def evaluate_on_path(
    m: MotionMap, ph: tuple, s: float, sd: float, sdd: float, X: Sequence[float]
) -> tuple[Vector, Vector, Vector]:
    """Setpoint of one agent at path parameter s of a phase, moving along it at given rates.

    m: the motion map; ph: the phase's packed constants (``m._packed[k]``).
    s: path parameter, 1, in [0, 1]; sd: ds/dt, 1/s; sdd: d2s/dt2, 1/s^2.
    X: the agent's reference position X_i, m, length dim.
    Returns (x, v, a): m, m/s, m/s^2, each a tuple of length dim.  :func:`evaluate` calls it with
    the phase's own profile, :mod:`firmware_sim.stop` with a brake's: one code path for both.
    """
    if len(ph) == 5:
        return _evaluate_blend(m, ph, s, sd, sdd, X)
    _t0, _T, _deriv, c0, dc, psi0, dpsi, S0, dS = ph
    xbar, cr, sr = m._ref
    dx = X[0] - xbar[0]
    dy = X[1] - xbar[1]
    # body coordinates in the start box's axes, then stretched: b = S(s) * y0
    y0x = cr * dx + sr * dy
    y0y = -sr * dx + cr * dy
    ex = dS[0] * y0x
    ey = dS[1] * y0y
    bx = S0[0] * y0x + s * ex
    by = S0[1] * y0y + s * ey
    psi = psi0 + s * dpsi
    cp = cos(psi)
    sp = sin(psi)
    # r = R(psi) b, its 90-degree turn perp(r) = R'(psi) b, and the same for b' and b''
    rx = cp * bx - sp * by
    ry = sp * bx + cp * by
    qx = cp * ex - sp * ey  # R(psi) (dS * y0)
    qy = sp * ex + cp * ey
    wd = sd * dpsi
    wdd = sdd * dpsi
    px = c0[0] + s * dc[0] + rx
    py = c0[1] + s * dc[1] + ry
    vx = sd * dc[0] - wd * ry + sd * qx
    vy = sd * dc[1] + wd * rx + sd * qy
    ax = sdd * dc[0] - wdd * ry - wd * wd * rx - 2.0 * wd * sd * qy + sdd * qx
    ay = sdd * dc[1] + wdd * rx - wd * wd * ry + 2.0 * wd * sd * qx + sdd * qy
    if m.dim == 2:
        return (px, py), (vx, vy), (ax, ay)
    dz = X[2] - xbar[2]
    ez = dS[2] * dz
    pz = c0[2] + s * dc[2] + S0[2] * dz + s * ez
    vz = sd * (dc[2] + ez)
    az = sdd * (dc[2] + ez)
    return (px, py, pz), (vx, vy, vz), (ax, ay, az)


def _evaluate_blend(
    m: MotionMap, ph: tuple, s: float, sd: float, sdd: float, X: Sequence[float]
) -> tuple[Vector, Vector, Vector]:
    """:func:`evaluate_on_path` on a curved phase: each feature is the quartic
    f(s) = c0 + c1 s + c2 s^2 + c3 s^3 + c4 s^4 (the packed power-basis coefficients)."""
    n = m.dim
    sd2 = sd * sd
    f = []
    ft = []
    ftt = []
    # per feature: the quartic's coefficients and its derivatives' (packed once per map)
    for a0, a1, a2, a3, a4, b2, b3, b4, e3, e4 in ph[4]:
        fs = a1 + s * (b2 + s * (b3 + s * b4))
        f.append(a0 + s * (a1 + s * (a2 + s * (a3 + s * a4))))
        ft.append(fs * sd)
        ftt.append((b2 + s * (e3 + s * e4)) * sd2 + fs * sdd)
    xbar, cr, sr = m._ref
    dx = X[0] - xbar[0]
    dy = X[1] - xbar[1]
    y0x = cr * dx + sr * dy
    y0y = -sr * dx + cr * dy
    psi, wd, wdd = f[n], ft[n], ftt[n]
    bx = f[n + 1] * y0x
    by = f[n + 2] * y0y
    ex = ft[n + 1] * y0x  # (dS/dt) y0
    ey = ft[n + 2] * y0y
    gx = ftt[n + 1] * y0x  # (d2S/dt2) y0
    gy = ftt[n + 2] * y0y
    cp = cos(psi)
    sp = sin(psi)
    rx = cp * bx - sp * by
    ry = sp * bx + cp * by
    qx = cp * ex - sp * ey
    qy = sp * ex + cp * ey
    hx = cp * gx - sp * gy
    hy = sp * gx + cp * gy
    px = f[0] + rx
    py = f[1] + ry
    vx = ft[0] - wd * ry + qx
    vy = ft[1] + wd * rx + qy
    ax = ftt[0] - wdd * ry - wd * wd * rx - 2.0 * wd * qy + hx
    ay = ftt[1] + wdd * rx - wd * wd * ry + 2.0 * wd * qx + hy
    if n == 2:
        return (px, py), (vx, vy), (ax, ay)
    dz = X[2] - xbar[2]
    return (
        (px, py, f[2] + f[n + 3] * dz),
        (vx, vy, ft[2] + ft[n + 3] * dz),
        (ax, ay, ftt[2] + ftt[n + 3] * dz),
    )


@dataclass(frozen=True)
class AffineState:
    """Q(t), D(t) and their first two time derivatives at K times, with the local frame.

    x_i(t) = Q X_i + D,  x_i' = Q' X_i + D',  x_i'' = Q'' X_i + D''.

    The same motion in the start box's local frame, which is how :meth:`apply` computes it:
    x_i(t) = c(t) + Q (X_i - Xbar), with c the box's centre.  The map is affine, so both are
    exact in real arithmetic; in floating point the local form avoids the cancellation of
    D = c - Q Xbar when the coordinates are large (at 1e12 m the global form loses 1e-4 m).
    """

    t: np.ndarray
    """Times, s, shape (K,)."""
    Q: np.ndarray
    """Q(t), 1, shape (K, dim, dim)."""
    dQ: np.ndarray
    """Q'(t), 1/s, shape (K, dim, dim)."""
    ddQ: np.ndarray
    """Q''(t), 1/s^2, shape (K, dim, dim)."""
    D: np.ndarray
    """D(t), m, shape (K, dim)."""
    dD: np.ndarray
    """D'(t), m/s, shape (K, dim)."""
    ddD: np.ndarray
    """D''(t), m/s^2, shape (K, dim)."""
    c: np.ndarray
    """c(t), the containment box's centre, m, shape (K, dim)."""
    dc: np.ndarray
    """c'(t), m/s, shape (K, dim)."""
    ddc: np.ndarray
    """c''(t), m/s^2, shape (K, dim)."""
    xbar: np.ndarray
    """Xbar, the reference centre, m, shape (dim,)."""

    def apply(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities, accelerations of agents X at every time (local frame).

        X: reference positions, m, shape (N, dim).
        Returns three arrays of shape (K, N, dim): m, m/s, m/s^2.
        """
        Y = np.asarray(X, dtype=float) - self.xbar
        x = _affine_apply(self.Q, self.c, Y)
        v = _affine_apply(self.dQ, self.dc, Y)
        a = _affine_apply(self.ddQ, self.ddc, Y)
        return x, v, a

    def accelerations(self, X: np.ndarray) -> np.ndarray:
        """Accelerations of agents X at every time, m/s^2, shape (K, N, dim) (local frame).

        X: reference positions, m, shape (N, dim).
        """
        Y = np.asarray(X, dtype=float) - self.xbar
        return _affine_apply(self.ddQ, self.ddc, Y)


def _affine_apply(M: np.ndarray, off: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """M Y_n + off at every time: M (K, dim, dim), off (K, dim), Y (N, dim) -> (K, N, dim).

    Column by column with in-place multiply-adds: for dim 2 or 3 this is several times faster
    than einsum or matmul (tiny inner dimension), and gives the same numbers as einsum.
    """
    K, n = off.shape
    out = np.empty((K, len(Y), n))
    tmp = np.empty((K, len(Y)))
    for i in range(n):
        o = out[..., i]
        np.multiply(M[:, i, 0, None], Y[None, :, 0], out=o)
        for j in range(1, n):
            np.multiply(M[:, i, j, None], Y[None, :, j], out=tmp)
            o += tmp
        o += off[:, i, None]
    return out


def affine_state(m: MotionMap, t: np.ndarray | Sequence[float] | float) -> AffineState:
    """Q, D and their derivatives at the times t (vectorised over time).

    m: the motion map.
    t: times since the map's start, s, scalar or shape (K,).
    Returns an :class:`AffineState` with K = t.size.  The cost is O(K log P + P_hit) for P
    phases of which P_hit hold a time: only the phases that hold a time are read.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float)).ravel()
    P = len(m.phases)
    k = np.clip(np.searchsorted(m._starts, t, side="right") - 1, 0, P - 1)
    if k.size == 0 or bool(np.all(k == k[0])):  # one phase: no grouping
        return phase_state(m, int(k[0]) if k.size else 0, t)
    order = np.argsort(k, kind="stable")
    ks = k[order]
    cuts = np.flatnonzero(np.diff(ks)) + 1
    bounds = np.concatenate([[0], cuts, [ks.size]])
    parts = [phase_state(m, int(ks[lo]), t[order[lo:hi]]) for lo, hi in itertools.pairwise(bounds)]
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    fields = ("Q", "dQ", "ddQ", "D", "dD", "ddD", "c", "dc", "ddc")
    cat = {f: np.concatenate([getattr(p, f) for p in parts])[inv] for f in fields}
    return AffineState(t=t, xbar=parts[0].xbar, **cat)


def phase_state(m: MotionMap, k: int, t: np.ndarray | Sequence[float] | float) -> AffineState:
    """Q, D, c and their derivatives at times t, evaluated with phase k's pose and profile.

    m: the motion map; k: the phase's index; t: times since the map's start, s, shape (K,).
    Times outside the map hold its reference or final pose, as in :func:`affine_state`; times
    outside phase k but inside the map are clamped to phase k's ends (callers pass times of
    phase k).  Costs O(K), independent of the number of phases.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float)).ravel()
    ph = m.phases[k]
    T = ph.duration_s
    tau = np.clip((t - ph.t0_s) / T, 0.0, 1.0)
    moving = (t > 0.0) & (t < m.duration_s)
    s, s1, s2, _ = ph.timing.derivatives_array(tau)
    s = np.where(t <= 0.0, 0.0, np.where(t >= m.duration_s, 1.0, s))
    sd = np.where(moving, s1 / T, 0.0)
    sdd = np.where(moving, s2 / (T * T), 0.0)
    return path_state(m, k, t, s, sd, sdd)


def path_state(
    m: MotionMap, k: int, t: np.ndarray, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray
) -> AffineState:
    """Q, D, c and their time derivatives on phase k's path at parameters s, moving at rates sd.

    m: the motion map; k: the phase's index; t: the times they stand for, s, shape (K,) (stored
    only); s: path parameters, 1, shape (K,), in [0, 1]; sd: ds/dt, 1/s, shape (K,);
    sdd: d2s/dt2, 1/s^2, shape (K,).  :func:`phase_state` calls it with the phase's own
    profile, :mod:`firmware_sim.stop` with a brake's, and the stop certificate with constant
    rates: one code path for all.
    """
    ph = m.phases[k]
    s = np.asarray(s, dtype=float)
    sd = np.asarray(sd, dtype=float)
    sdd = np.asarray(sdd, dtype=float)

    c0 = np.asarray(ph.start.center, dtype=float)
    dc = np.asarray(ph.end.center, dtype=float) - c0
    psi0 = ph.start.yaw_rad
    dpsi = ph.end.yaw_rad - psi0
    S0 = np.asarray(ph.start.scale, dtype=float)
    dS = np.asarray(ph.end.scale, dtype=float) - S0

    if ph.control is not None:
        return _blend_state(m, k, t, s, sd, sdd)
    psi = psi0 + s * dpsi
    wd = sd * dpsi
    wdd = sdd * dpsi
    S = S0 + s[:, None] * dS
    Sd = sd[:, None] * dS
    Sdd = sdd[:, None] * dS
    c = c0 + s[:, None] * dc
    vc = sd[:, None] * dc
    ac = sdd[:, None] * dc
    return _compose(m, t, psi, wd, wdd, S, Sd, Sdd, c, vc, ac)


def _blend_state(
    m: MotionMap, k: int, t: np.ndarray, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray
) -> AffineState:
    """:func:`path_state` on a curved phase (each feature a quartic in s)."""
    c0, c1, c2, c3, c4 = (np.asarray(c, dtype=float) for c in m._packed[k][3])
    S_ = s[:, None]
    f = c0 + S_ * (c1 + S_ * (c2 + S_ * (c3 + S_ * c4)))
    fs = c1 + S_ * (2.0 * c2 + S_ * (3.0 * c3 + S_ * 4.0 * c4))
    fss = 2.0 * c2 + S_ * (6.0 * c3 + S_ * 12.0 * c4)
    ft = fs * sd[:, None]
    ftt = fss * (sd * sd)[:, None] + fs * sdd[:, None]
    n = m.dim
    return _compose(
        m,
        t,
        f[:, n],
        ft[:, n],
        ftt[:, n],
        f[:, n + 1 :],
        ft[:, n + 1 :],
        ftt[:, n + 1 :],
        f[:, :n],
        ft[:, :n],
        ftt[:, :n],
    )


def _compose(
    m: MotionMap,
    t: np.ndarray,
    psi: np.ndarray,
    wd: np.ndarray,
    wdd: np.ndarray,
    S: np.ndarray,
    Sd: np.ndarray,
    Sdd: np.ndarray,
    c: np.ndarray,
    vc: np.ndarray,
    ac: np.ndarray,
) -> AffineState:
    """Q, D and their derivatives from the pose features and their time derivatives.

    psi, wd, wdd: yaw rad, rad/s, rad/s^2, shape (K,); S, Sd, Sdd: scale 1, 1/s, 1/s^2, shape
    (K, dim); c, vc, ac: centre m, m/s, m/s^2, shape (K, dim)."""
    n = m.dim
    R = _rot(psi, n)  # (K, n, n)
    J = np.zeros((n, n))
    J[0, 1], J[1, 0] = -1.0, 1.0
    RJ = R @ J  # R'(psi) = R(psi) J on the horizontal block, zero on z
    Rpp = -R.copy()  # R''(psi)
    if n == 3:
        Rpp[:, 2, 2] = 0.0

    R0T = _rot(np.array([m.reference_yaw_rad]), n)[0].T
    Q = (R * S[:, None, :]) @ R0T
    dQ = ((RJ * (wd[:, None, None] * S[:, None, :])) + R * Sd[:, None, :]) @ R0T
    ddQ = (
        Rpp * ((wd * wd)[:, None, None] * S[:, None, :])
        + RJ * (wdd[:, None, None] * S[:, None, :])
        + 2.0 * RJ * (wd[:, None, None] * Sd[:, None, :])
        + R * Sdd[:, None, :]
    ) @ R0T
    xbar = np.asarray(m.reference_center, dtype=float)
    D = c - Q @ xbar
    dD = vc - dQ @ xbar
    ddD = ac - ddQ @ xbar
    return AffineState(t=t, Q=Q, dQ=dQ, ddQ=ddQ, D=D, dD=dD, ddD=ddD, c=c, dc=vc, ddc=ac, xbar=xbar)


def evaluate_swarm(
    m: MotionMap, t: float, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Setpoints of N agents at one time.

    m: the motion map.
    t: time since the map's start, s.
    X: reference positions, m, shape (N, dim).
    Returns (x, v, a), each shape (N, dim): m, m/s, m/s^2.
    """
    return swarm_setpoints(affine_state(m, t), X)


def swarm_setpoints(st: AffineState, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Setpoints of N agents at the first time of an :class:`AffineState` (local frame).

    st: the state (its time 0 is used); X: reference positions, m, shape (N, dim).
    Returns (x, v, a), each shape (N, dim): m, m/s, m/s^2.  :func:`evaluate_swarm` calls it for
    the map, :func:`firmware_sim.stop.stop_swarm` for a stop.
    """
    X = np.asarray(X, dtype=float)
    N, n = X.shape
    # the local frame, x = c + Q (X - Xbar): exact for an affine map, and free of the
    # cancellation of D = c - Q Xbar at large coordinates
    cols = [X[:, j] - st.xbar[j] for j in range(n)]
    out = []
    # column by column with in-place multiply-adds: for dim 2 or 3 this is several times faster
    # than ``X @ Q.T + D`` (numpy's matmul is slow for a tiny inner dimension)
    for M, off in ((st.Q[0], st.c[0]), (st.dQ[0], st.dc[0]), (st.ddQ[0], st.ddc[0])):
        y = np.empty((N, n))
        tmp = np.empty(N)
        for i in range(n):
            yi = y[:, i]
            np.multiply(cols[0], M[i, 0], out=yi)
            for j in range(1, n):
                np.multiply(cols[j], M[i, j], out=tmp)
                yi += tmp
            yi += off[i]
        out.append(y)
    return out[0], out[1], out[2]


def _rot(psi: np.ndarray, n: int) -> np.ndarray:
    """Rotations about the up axis by psi, rad, shape (K,) -> (K, n, n)."""
    c = np.cos(psi)
    s = np.sin(psi)
    R = np.zeros((psi.size, n, n))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = c, -s, s, c
    if n == 3:
        R[:, 2, 2] = 1.0
    return R
