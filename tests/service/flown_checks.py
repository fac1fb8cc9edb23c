"""Brute-force checks of a flown swarm: every agent's setpoints at fine steps, judged directly.

Shared by the chained-mission and resume tests: a flight there is several pieces (a map, a stop,
the next map), concatenated on one clock, and judged as one, independently of the certificate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial.distance import pdist

from service.scenario import Scenario


@dataclass(frozen=True)
class Flight:
    """Setpoints of every agent at times t: t s (K,), x m, v m/s, a m/s^2, each (K, N, dim)."""

    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray

    def then(self, other: Flight) -> Flight:
        """This flight followed by ``other`` (its times shifted to start where this ends)."""
        shift = self.t[-1] - other.t[0]
        return Flight(
            np.concatenate([self.t, other.t[1:] + shift]),
            np.concatenate([self.x, other.x[1:]]),
            np.concatenate([self.v, other.v[1:]]),
            np.concatenate([self.a, other.a[1:]]),
        )


def sampled(state, t: np.ndarray, X: np.ndarray) -> Flight:
    """A flight from an AffineState at times t, s (K,), for reference positions X, m (N, dim)."""
    x, v, a = state.apply(X)
    return Flight(t, x, v, a)


def worst_figures(scenario: Scenario, f: Flight) -> dict[str, float]:
    """The flight's worst figures: closest pair m, obstacle and domain clearance of any agent's
    disc m (radius and tracking budget taken off), largest force N, largest position step per
    sample m (for continuity)."""
    K, N, _ = f.x.shape
    sep = min(float(pdist(f.x[k]).min()) for k in range(K)) if N > 1 else np.inf
    infl = scenario.inflation_m
    pts = shapely.points(f.x[:, :, :2].reshape(-1, 2))
    obstacle = np.inf
    for ob in scenario.world.obstacles:
        d = shapely.distance(ob.polygon, pts)
        inside = shapely.contains(ob.polygon, pts)
        obstacle = min(obstacle, float(np.where(inside, -d, d).min()) - infl)
    domain = np.inf
    if scenario.world.domain is not None:
        poly = scenario.world.domain.polygon
        d = shapely.distance(poly.exterior, pts)
        inside = shapely.contains(poly, pts)
        domain = float(np.where(inside, d, -d).min()) - infl
    force = float(np.linalg.norm(f.a, axis=2).max()) * scenario.mass_kg
    step = float(np.linalg.norm(np.diff(f.x, axis=0), axis=2).max())
    return {"separation": sep, "obstacle": obstacle, "domain": domain, "force": force, "step": step}


def assert_safe(scenario: Scenario, f: Flight) -> dict[str, float]:
    """Every sample meets the scenario's limits (2-D): separation, obstacles, domain, force; and
    no position jumps by more than the fastest agent covers in one step."""
    w = worst_figures(scenario, f)
    lim = scenario.limits
    assert w["separation"] >= lim.min_separation_m, w
    assert w["obstacle"] >= 0.0, w
    assert w["domain"] >= 0.0, w
    assert lim.max_force_N is not None
    assert w["force"] <= lim.max_force_N * (1.0 + 1e-9), w
    dt = float(np.diff(f.t).max())
    vmax = float(np.linalg.norm(f.v, axis=2).max())
    assert w["step"] <= vmax * dt * 1.01 + 1e-12, (w, vmax, dt)
    return w
