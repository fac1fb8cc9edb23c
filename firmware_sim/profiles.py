"""Timing profiles s(tau): how a phase's progress runs from 0 to 1.

A phase interpolates the containment box's pose through a scalar profile s(tau), tau in [0, 1]
the normalised phase time.  Every profile satisfies s(0) = 0, s(1) = 1, is non-decreasing, and
has zero first and second derivatives at both ends, so velocity and acceleration are zero at
every phase boundary (the swarm stops at each corner, as in the paper).

A family member implements one method, :meth:`TimingProfile.derivatives`, and states the
maxima of its first three derivatives in ``derivative_bounds`` (used by the certificate's
rigorous between-sample bounds).  ``tests/firmware_sim/test_profiles.py`` holds the contract test
that every member of :data:`PROFILES` passes.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

_TWO_PI = 2.0 * math.pi


class TimingProfile:
    """Base of the timing-profile family.

    Subclasses implement :meth:`derivatives` and set ``name`` and ``derivative_bounds``.
    """

    name: ClassVar[str] = ""
    """The profile's name in scenario and map files."""

    derivative_bounds: ClassVar[tuple[float, float, float]] = (0.0, 0.0, 0.0)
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


PROFILES: dict[str, TimingProfile] = {p.name: p for p in (Cycloid(), MinJerk())}
"""Every profile a map may name, by name."""


def get_profile(name: str) -> TimingProfile:
    """The profile called ``name``; raises KeyError naming the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        known = ", ".join(sorted(PROFILES))
        raise KeyError(f"unknown timing profile {name!r}; known profiles: {known}") from None
