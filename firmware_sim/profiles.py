"""Timing profiles s(tau): how a phase's progress runs from 0 to 1.

A phase interpolates the containment box's pose through a scalar profile s(tau), tau in [0, 1]
the normalised phase time.  Every profile satisfies s(0) = 0, s(1) = 1, is non-decreasing, and
has zero first and second derivatives at both ends, so velocity and acceleration are zero at
every phase boundary (the swarm stops at each corner, as in the paper).

A family member implements one method, :meth:`TimingProfile.derivatives`, and states the
maxima of its first three derivatives in ``derivative_bounds`` (used by the certificate's
rigorous between-sample bounds).  ``tests/firmware_sim/test_profiles.py`` holds the contract test
that every member of :data:`PROFILES` passes, and :class:`Hermite5` with its rates.

The named profiles (:data:`PROFILES`) start and end at rest.  :class:`Hermite5` is the one
profile with parameters: the quintic with given rates at both ends, so that a phase may begin
and end moving (a blended route, :mod:`service.blending`, flies through its corners); a map
names it ``"hermite5"`` and gives the phase's four ``rates``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

_TWO_PI = 2.0 * math.pi


class TimingProfile:
    """Base of the timing-profile family.

    Subclasses implement :meth:`derivatives` and set ``name`` and ``derivative_bounds``.
    """

    name: ClassVar[str] = ""
    """The profile's name in scenario and map files."""

    derivative_bounds: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """max |s'|, max |s''|, max |s'''| over tau in [0, 1], in units of 1, 1 and 1 (per tau^k)."""

    def derivatives(self, tau: float) -> tuple[float, float, float, float]:
        """Profile value and derivatives at one normalised time.

        tau: normalised phase time, 1, in [0, 1] (callers clamp).
        Returns (s, ds/dtau, d2s/dtau2, d3s/dtau3), dimensionless.
        """
        raise NotImplementedError

    def derivatives_array(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        """Vectorised :meth:`derivatives`: tau shape (K,) -> four arrays of shape (K,).

        The default loops over :meth:`derivatives`; members override it with numpy for speed.
        """
        out = np.array([self.derivatives(float(x)) for x in np.ravel(tau)], dtype=float)
        out = out.reshape((*np.shape(tau), 4)) if out.size else np.zeros((*np.shape(tau), 4))
        return out[..., 0], out[..., 1], out[..., 2], out[..., 3]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Cycloid(TimingProfile):
    """The paper's cycloid: s = tau - sin(2 pi tau) / (2 pi) (eqs. 10, 17)."""

    name = "cycloid"
    derivative_bounds = (2.0, _TWO_PI, _TWO_PI**2)

    def derivatives(self, tau: float) -> tuple[float, float, float, float]:
        w = _TWO_PI * tau
        sw = math.sin(w)
        cw = math.cos(w)
        return tau - sw / _TWO_PI, 1.0 - cw, _TWO_PI * sw, _TWO_PI * _TWO_PI * cw

    def derivatives_array(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        w = _TWO_PI * np.asarray(tau, dtype=float)
        sw = np.sin(w)
        cw = np.cos(w)
        return tau - sw / _TWO_PI, 1.0 - cw, _TWO_PI * sw, (_TWO_PI * _TWO_PI) * cw


class MinJerk(TimingProfile):
    """Minimum-jerk quintic: s = 10 tau^3 - 15 tau^4 + 6 tau^5."""

    name = "min_jerk"
    derivative_bounds = (1.875, 10.0 / math.sqrt(3.0), 60.0)

    def derivatives(self, tau: float) -> tuple[float, float, float, float]:
        t2 = tau * tau
        return (
            t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2),
            30.0 * t2 * (1.0 - tau) * (1.0 - tau),
            tau * (60.0 - 180.0 * tau + 120.0 * t2),
            60.0 - 360.0 * tau + 360.0 * t2,
        )

    def derivatives_array(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        tau = np.asarray(tau, dtype=float)
        t2 = tau * tau
        return (
            t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2),
            30.0 * t2 * (1.0 - tau) ** 2,
            tau * (60.0 - 180.0 * tau + 120.0 * t2),
            60.0 - 360.0 * tau + 360.0 * t2,
        )


HERMITE5 = "hermite5"
"""The name of :class:`Hermite5` in map files (its phases also carry ``rates``)."""

MONOTONE_TOL = 1e-12
"""How far below 0 (relative to max s') the Bernstein bound of s' may reach for a
:class:`Hermite5` to count as monotone: rounding of an s' that touches 0 at an end."""

_BOUND_PIECES = 16
"""Sub-intervals of [0, 1] over which :class:`Hermite5` bounds its derivatives (Bernstein)."""


def _bernstein_matrix(n: int, pieces: int) -> np.ndarray:
    """The linear map from a degree-n polynomial's power coefficients to the Bernstein
    coefficients of its restrictions to ``pieces`` equal sub-intervals of [0, 1], stacked:
    shape (pieces (n + 1), n + 1).  On [a, a + h] the local power coefficients are
    q_k = sum_j C(j, k) a^(j - k) h^k c_j, and b_i = sum_(k <= i) C(i, k) / C(n, k) q_k."""
    key = (n, pieces)
    if key not in _BERNSTEIN:
        h = 1.0 / pieces
        to_bern = np.array(
            [
                [math.comb(i, k) / math.comb(n, k) if k <= i else 0.0 for k in range(n + 1)]
                for i in range(n + 1)
            ]
        )
        blocks = []
        for p in range(pieces):
            a = p * h
            taylor = np.array(
                [
                    [math.comb(j, k) * a ** (j - k) * h**k if j >= k else 0.0 for j in range(n + 1)]
                    for k in range(n + 1)
                ]
            )
            blocks.append(to_bern @ taylor)
        _BERNSTEIN[key] = np.vstack(blocks)
    return _BERNSTEIN[key]


_BERNSTEIN: dict[tuple[int, int], np.ndarray] = {}


def _bernstein_extremes(coef: np.ndarray, pieces: int) -> tuple[float, float]:
    """Rigorous (min, max) of a polynomial over [0, 1], up to rounding.

    coef: power-basis coefficients, lowest first, shape (n + 1,).  Each of ``pieces`` equal
    sub-intervals is re-expanded in the Bernstein basis (:func:`_bernstein_matrix`); a
    polynomial lies within the hull of its Bernstein coefficients, so the smallest and largest
    of them bound it (the subdivision makes the bounds tight to O(1 / pieces^2)).
    """
    b = _bernstein_matrix(len(coef) - 1, pieces) @ np.asarray(coef, dtype=float)
    return float(b.min()), float(b.max())


class Hermite5(TimingProfile):
    """The quintic s(tau) with s(0) = 0, s(1) = 1 and given first and second derivatives at
    both ends: a phase entered and left moving.

    rates: (s'(0), s''(0), s'(1), s''(1)), dimensionless (derivatives in tau).  All zero is the
    minimum-jerk profile.  Its ``derivative_bounds`` are its own, rigorous (Bernstein bounds on
    16 sub-intervals), and ``monotone`` says whether s' >= 0 is proven on [0, 1] (a map refuses
    a phase whose progress could run backwards).
    """

    name = HERMITE5

    def __init__(self, rates: tuple[float, float, float, float]) -> None:
        v0, a0, v1, a1 = (float(r) for r in rates)
        self.rates = (v0, a0, v1, a1)
        r0 = 1.0 - v0 - 0.5 * a0
        r1 = v1 - v0 - a0
        r2 = a1 - a0
        c = (
            0.0,
            v0,
            0.5 * a0,
            10.0 * r0 - 4.0 * r1 + 0.5 * r2,
            -15.0 * r0 + 7.0 * r1 - r2,
            6.0 * r0 - 3.0 * r1 + 0.5 * r2,
        )
        self.coefficients = c
        """Power-basis coefficients of s(tau), lowest first."""
        d1 = np.array([k * c[k] for k in range(1, 6)])
        d2 = np.array([k * (k - 1) * c[k] for k in range(2, 6)])
        d3 = np.array([k * (k - 1) * (k - 2) * c[k] for k in range(3, 6)])
        with np.errstate(over="ignore", invalid="ignore"):
            e1 = _bernstein_extremes(d1, _BOUND_PIECES)
            e2 = _bernstein_extremes(d2, _BOUND_PIECES)
            e3 = _bernstein_extremes(d3, _BOUND_PIECES)
        b1, b2, b3 = (max(abs(lo), abs(hi)) for lo, hi in (e1, e2, e3))
        self.derivative_bounds = (b1, b2, b3)
        # s' may touch 0 (a phase ending at rest); rounding leaves it a few ulps below
        self.monotone = e1[0] >= -MONOTONE_TOL * max(1.0, e1[1])

    def derivatives(self, tau: float) -> tuple[float, float, float, float]:
        return self._horner(tau)

    def derivatives_array(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        return self._horner(np.asarray(tau, dtype=float))

    def _horner(self, tau: Any) -> Any:
        """(s, s', s'', s''') at tau: a float, or an array (the same arithmetic for both)."""
        _, c1, c2, c3, c4, c5 = self.coefficients
        return (
            tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5)))),
            c1 + tau * (2.0 * c2 + tau * (3.0 * c3 + tau * (4.0 * c4 + tau * 5.0 * c5))),
            2.0 * c2 + tau * (6.0 * c3 + tau * (12.0 * c4 + tau * 20.0 * c5)),
            6.0 * c3 + tau * (24.0 * c4 + tau * 60.0 * c5),
        )

    def __repr__(self) -> str:
        return f"Hermite5({self.rates})"


PROFILES: dict[str, TimingProfile] = {p.name: p for p in (Cycloid(), MinJerk())}
"""Every profile a map may name, by name."""


def get_profile(name: str) -> TimingProfile:
    """The profile called ``name``; raises KeyError naming the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        known = ", ".join(sorted(PROFILES))
        raise KeyError(f"unknown timing profile {name!r}; known profiles: {known}") from None
