"""Closed-form bounds on a phase's path derivatives: the certificates' Lipschitz constants.

Within a phase every point with body coordinates y0 = R(psi0)^T (X - Xbar) moves along

    x(s) = c(s) + R(psi(s)) (S(s) * y0),        s in [0, 1] the phase's progress,

and the certificates need bounds on |dx/ds|, |d2x/ds2| and |d3x/ds3| over the phase (then the
chain rule with the profile's bounds on s', s'', s''' gives speed, acceleration and jerk).  With
C_k, P_k, E_k bounds on |c^(k)|, |psi^(k)|, |S^(k) * y0| and B on |S * y0|, Leibniz's rule on
R(psi) b (|R'| = |psi'|, |R''| <= |psi''| + psi'^2, |R'''| <= |psi'''| + 3 |psi' psi''| + |psi'|^3)
gives

    p1 = C1 + P1 B + E1
    p2 = C2 + (P2 + P1^2) B + 2 P1 E1 + E2
    p3 = C3 + (P3 + 3 P1 P2 + P1^3) B + 3 (P2 + P1^2) E1 + 3 P1 E2 + E3.

A straight phase (features linear in s) has C1 = |dc|, P1 = |dpsi|, E1 = |dS * y0|, the higher
ones 0, and B the larger of the two ends' |S * y0| (a norm of an affine function is convex).  A
blend (:attr:`firmware_sim.motion_map.Phase.via`) has f'(s) = 2 (V - A) (1 - g) + 2 (B - V) g with
g = 3 s^2 - 2 s^3 in [0, 1] (so |f'| <= 2 max(|V - A|, |B - V|)), f'' = 2 (A - 2 V + B) g' with
|g'| <= 3/2, f''' = 2 (A - 2 V + B) g'' with |g''| <= 6, and B the largest of the three poses'
(the curve is a convex combination of them).  For straight phases the expressions are the ones the
certificates always used, operation for operation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.motion_map import BoxPose, Phase


@dataclass(frozen=True)
class PathBounds:
    """Bounds on |d^j x / ds^j| over one phase, per point, m (s: the phase's progress)."""

    p1: np.ndarray
    """|dx/ds| <= p1, m, shape (P,)."""
    p2: np.ndarray
    """|d2x/ds2| <= p2, m, shape (P,)."""
    p3: np.ndarray
    """|d3x/ds3| <= p3, m, shape (P,)."""


def _scale(p: BoxPose) -> np.ndarray:
    return np.asarray(p.scale, dtype=float)


def path_bounds(ph: Phase, Y0: np.ndarray) -> PathBounds:
    """:class:`PathBounds` of phase ph for points with body coordinates Y0, m, shape (P, dim).

    May hold inf or NaN for absurd phases; the proofs then refuse them."""
    Y0 = np.asarray(Y0, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        Sa, Sb = _scale(ph.start), _scale(ph.end)
        if ph.via is None:
            B = np.maximum(np.linalg.norm(Sa * Y0, axis=1), np.linalg.norm(Sb * Y0, axis=1))
            e = np.linalg.norm((Sb - Sa) * Y0, axis=1)
            dc = float(np.linalg.norm(np.subtract(ph.end.center, ph.start.center)))
            dp = abs(ph.end.yaw_rad - ph.start.yaw_rad)
            return PathBounds(
                p1=dc + dp * B + e,
                p2=dp * dp * B + 2.0 * dp * e,
                p3=dp**3 * B + 3.0 * dp * dp * e,
            )
        Sv = _scale(ph.via)
        B = np.maximum.reduce([np.linalg.norm(S * Y0, axis=1) for S in (Sa, Sv, Sb)])
        ca, cv, cb = (np.asarray(p.center, dtype=float) for p in (ph.start, ph.via, ph.end))
        ya, yv, yb = ph.start.yaw_rad, ph.via.yaw_rad, ph.end.yaw_rad
        C1 = 2.0 * max(float(np.linalg.norm(cv - ca)), float(np.linalg.norm(cb - cv)))
        cc = float(np.linalg.norm(ca - 2.0 * cv + cb))
        P1 = 2.0 * max(abs(yv - ya), abs(yb - yv))
        pp = abs(ya - 2.0 * yv + yb)
        E1 = 2.0 * np.maximum(
            np.linalg.norm((Sv - Sa) * Y0, axis=1), np.linalg.norm((Sb - Sv) * Y0, axis=1)
        )
        ee = np.linalg.norm((Sa - 2.0 * Sv + Sb) * Y0, axis=1)
        C2, C3, P2, P3, E2, E3 = 3.0 * cc, 12.0 * cc, 3.0 * pp, 12.0 * pp, 3.0 * ee, 12.0 * ee
        return PathBounds(
            p1=C1 + P1 * B + E1,
            p2=C2 + (P2 + P1 * P1) * B + 2.0 * P1 * E1 + E2,
            p3=C3
            + (P3 + 3.0 * P1 * P2 + P1**3) * B
            + 3.0 * (P2 + P1 * P1) * E1
            + 3.0 * P1 * E2
            + E3,
        )


def unit_path_bounds(ph: Phase) -> tuple[float, float, float]:
    """Bounds on |d^j (Q u) / ds^j| (j = 1, 2, 3) over phase ph for a unit body offset u, 1:
    how much faster a point one metre further from the centre may move (the centre's terms
    left out; B = the largest scale, E_j from the largest per-axis scale change)."""
    with np.errstate(over="ignore", invalid="ignore"):
        if ph.via is None:
            Bu = max(max(ph.start.scale), max(ph.end.scale))
            eu = max(abs(sb - sa) for sa, sb in zip(ph.start.scale, ph.end.scale, strict=True))
            dp = abs(ph.end.yaw_rad - ph.start.yaw_rad)
            return (
                dp * Bu + eu,
                dp * dp * Bu + 2.0 * dp * eu,
                dp**3 * Bu + 3.0 * dp * dp * eu,
            )
        Sa, Sv, Sb = _scale(ph.start), _scale(ph.via), _scale(ph.end)
        Bu = float(max(Sa.max(), Sv.max(), Sb.max()))
        E1 = 2.0 * float(max(np.abs(Sv - Sa).max(), np.abs(Sb - Sv).max()))
        ee = float(np.abs(Sa - 2.0 * Sv + Sb).max())
        ya, yv, yb = ph.start.yaw_rad, ph.via.yaw_rad, ph.end.yaw_rad
        P1 = 2.0 * max(abs(yv - ya), abs(yb - yv))
        pp = abs(ya - 2.0 * yv + yb)
        P2, P3, E2, E3 = 3.0 * pp, 12.0 * pp, 3.0 * ee, 12.0 * ee
        return (
            P1 * Bu + E1,
            (P2 + P1 * P1) * Bu + 2.0 * P1 * E1 + E2,
            (P3 + 3.0 * P1 * P2 + P1**3) * Bu + 3.0 * (P2 + P1 * P1) * E1 + 3.0 * P1 * E2 + E3,
        )
