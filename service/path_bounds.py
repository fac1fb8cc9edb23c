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
ones 0, and B the larger of the two ends' |S * y0| (a norm of an affine function is convex); the
expressions are the ones the certificates always used, operation for operation.  A curved phase
(:attr:`firmware_sim.motion_map.Phase.control`, a quartic Bezier curve with control poses
P_0..P_4) is cut into :data:`CURVE_PIECES` equal pieces (de Casteljau).  On a piece of length h
with control poses R_0..R_4 the derivatives are Bezier curves of the control differences, so
|f'| <= 4 max |first differences| / h, |f''| <= 12 max |second differences| / h^2 and
|f'''| <= 24 |third difference| / h^3 (the convex hull property), and |S * y0| <= the largest
over its control poses.  The bounds are the largest over the pieces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.motion_map import Phase, pose_features

CURVE_PIECES = 4
"""Pieces a curved phase is cut into for its derivative bounds (tighter with more)."""


@dataclass(frozen=True)
class PathBounds:
    """Bounds on |d^j x / ds^j| over one phase, per point, m (s: the phase's progress)."""

    p1: np.ndarray
    """|dx/ds| <= p1, m, shape (P,)."""
    p2: np.ndarray
    """|d2x/ds2| <= p2, m, shape (P,)."""
    p3: np.ndarray
    """|d3x/ds3| <= p3, m, shape (P,)."""


def _combine(
    C: tuple[float, float, float],
    P: tuple[float, float, float],
    B: np.ndarray | float,
    E: tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float],
) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """(p1, p2, p3) from the feature bounds (module doc)."""
    C1, C2, C3 = C
    P1, P2, P3 = P
    E1, E2, E3 = E
    return (
        C1 + P1 * B + E1,
        C2 + (P2 + P1 * P1) * B + 2.0 * P1 * E1 + E2,
        C3 + (P3 + 3.0 * P1 * P2 + P1**3) * B + 3.0 * (P2 + P1 * P1) * E1 + 3.0 * P1 * E2 + E3,
    )


def path_bounds(ph: Phase, Y0: np.ndarray) -> PathBounds:
    """:class:`PathBounds` of phase ph for points with body coordinates Y0, m, shape (P, dim).

    May hold inf or NaN for absurd phases; the proofs then refuse them."""
    Y0 = np.asarray(Y0, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        if ph.control is None:
            Sa, Sb = np.asarray(ph.start.scale), np.asarray(ph.end.scale)
            B = np.maximum(np.linalg.norm(Sa * Y0, axis=1), np.linalg.norm(Sb * Y0, axis=1))
            e = np.linalg.norm((Sb - Sa) * Y0, axis=1)
            dc = float(np.linalg.norm(np.subtract(ph.end.center, ph.start.center)))
            dp = abs(ph.end.yaw_rad - ph.start.yaw_rad)
            return PathBounds(
                p1=dc + dp * B + e,
                p2=dp * dp * B + 2.0 * dp * e,
                p3=dp**3 * B + 3.0 * dp * dp * e,
            )
        n = len(ph.start.center)
        h = 1.0 / CURVE_PIECES
        out = [np.zeros(len(Y0)), np.zeros(len(Y0)), np.zeros(len(Y0))]

        def reach(D: np.ndarray) -> np.ndarray:
            # the largest |D_j * y0| over the control rows D_j, per point
            return np.max([np.linalg.norm(row[n + 1 :] * Y0, axis=1) for row in D], axis=0)

        for R in _pieces(ph):
            d = [np.diff(R, j, axis=0) for j in (1, 2, 3)]
            f = (4.0 / h, 12.0 / h**2, 24.0 / h**3)
            C = tuple(f[j] * float(np.linalg.norm(d[j][:, :n], axis=1).max()) for j in range(3))
            P = tuple(f[j] * float(np.abs(d[j][:, n]).max()) for j in range(3))
            E = tuple(f[j] * reach(d[j]) for j in range(3))
            p = _combine(C, P, reach(R), E)  # type: ignore[arg-type]
            out = [np.maximum(o, q) for o, q in zip(out, p, strict=True)]
        return PathBounds(out[0], out[1], out[2])


def unit_path_bounds(ph: Phase) -> tuple[float, float, float]:
    """Bounds on |d^j (Q u) / ds^j| (j = 1, 2, 3) over phase ph for a unit body offset u, 1:
    how much faster a point one metre further from the centre may move (the centre's terms
    left out; B = the largest scale, E_j from the largest per-axis scale change)."""
    with np.errstate(over="ignore", invalid="ignore"):
        if ph.control is None:
            Bu = max(max(ph.start.scale), max(ph.end.scale))
            eu = max(abs(sb - sa) for sa, sb in zip(ph.start.scale, ph.end.scale, strict=True))
            dp = abs(ph.end.yaw_rad - ph.start.yaw_rad)
            return (
                dp * Bu + eu,
                dp * dp * Bu + 2.0 * dp * eu,
                dp**3 * Bu + 3.0 * dp * dp * eu,
            )
        n = len(ph.start.center)
        h = 1.0 / CURVE_PIECES
        f = (4.0 / h, 12.0 / h**2, 24.0 / h**3)
        out = (0.0, 0.0, 0.0)
        for R in _pieces(ph):
            d = [np.diff(R, j, axis=0) for j in (1, 2, 3)]
            P = tuple(f[j] * float(np.abs(d[j][:, n]).max()) for j in range(3))
            E = tuple(f[j] * float(np.abs(d[j][:, n + 1 :]).max()) for j in range(3))
            p = _combine((0.0, 0.0, 0.0), P, float(np.abs(R[:, n + 1 :]).max()), E)  # type: ignore[arg-type]
            out = (max(out[0], float(p[0])), max(out[1], float(p[1])), max(out[2], float(p[2])))
        return out


def _control_rows(ph: Phase) -> np.ndarray:
    """The five control poses of a curved phase, flattened, shape (5, 2 dim + 1)."""
    assert ph.control is not None
    poses = (ph.start, *ph.control, ph.end)
    return np.array([pose_features(p) for p in poses], dtype=float)


def _pieces(ph: Phase) -> list[np.ndarray]:
    """The control rows of the :data:`CURVE_PIECES` equal pieces of a curved phase (de
    Casteljau: each piece is the same curve on its sub-interval)."""
    out = []
    rest = _control_rows(ph)
    for i in range(CURVE_PIECES - 1):
        left, rest = split_bezier(rest, 1.0 / (CURVE_PIECES - i))
        out.append(left)
    out.append(rest)
    return out


def split_bezier(R: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
    """de Casteljau: the control rows of a Bezier curve's parts on [0, u] and [u, 1].

    R: control rows, shape (degree + 1, F); u: where to split, 1, in (0, 1)."""
    left, right = [R[0]], [R[-1]]
    cur = R
    while len(cur) > 1:
        cur = (1.0 - u) * cur[:-1] + u * cur[1:]
        left.append(cur[0])
        right.append(cur[-1])
    return np.array(left), np.array(right[::-1])
