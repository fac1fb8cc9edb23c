"""An independent brute-force checker of plans, written from the motion map's documented meaning.

Nothing here calls the onboard evaluator, the certificate, the planner's geometry or the
scenario loader: the map is read from its wire dictionary, the limits from the scenario
dictionary, and every agent's position, velocity and acceleration is re-derived from the
formulas in the module docstrings of ``firmware_sim/motion_map.py`` and
``firmware_sim/evaluator.py``.  Within a phase with profile s(tau), tau = (t - t0) / T:

    c(t) = c_a + s (c_b - c_a),  psi(t) = psi_a + s (psi_b - psi_a),  S(t) = S_a + s (S_b - S_a)
    x_i(t) = c(t) + R(psi(t)) diag(S(t)) y_i,   y_i = R(psi0)^T (X_i - Xbar)

(R rotates the horizontal plane about the up axis; z is stretched only).  With b = S y,
r = R(psi) b, perp(u) = (-u_y, u_x) and ' = d/dt, the chain rule gives (horizontal part)

    x'  = s' dc + psi' perp(r) + R (s' dS y)
    x'' = s'' dc - psi'^2 r + psi'' perp(r) + 2 psi' perp(R (s' dS y)) + R (s'' dS y)

with s' = s_tau / T, s'' = s_tautau / T^2, psi' = s' dpsi, psi'' = s'' dpsi; vertically
x_z' = s' (dc_z + dS_z y_z) and x_z'' = s'' (dc_z + dS_z y_z).  The only code imported from the
project is the profile family s(tau) (:mod:`firmware_sim.profiles`).

:func:`check_plan` samples every agent at fine steps (at least 2000 per phase, 1 ms where that is
finer, up to a cap) and returns the brute-force extremes of every quantity the certificate
claims: pairwise separation (exact over all pairs for N <= 300, a k-d tree otherwise), force (2-D),
thrust and tilt (3-D), clearance of every agent's disc or sphere (radius + tracking budget) from
obstacles and from the domain boundary, the same clearances of the containment box itself, the
goal at the end, and whether every value is finite.  The extreme found around each phase's worst
grid sample is then polished by a golden-section search, so a narrow peak between samples is not
missed.  :func:`violations` lists what breaks a limit; :func:`certificate_discrepancies` lists
every reported margin that is not a bound of its brute-force value.

Every brute-force extreme is the value at an actual instant, so it is always on the safe side of
the true extreme (a sampled maximum is <= the true maximum): a certificate whose reported bound is
beyond it is wrong, never the sampling.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from firmware_sim.profiles import PROFILES, TimingProfile

GRAVITY_MPS2 = 9.80665
"""Standard gravity, m/s^2 (docs/scenario.md: 3-D thrust includes it)."""
DEFAULT_MAX_TILT_DEG = 45.0
"""The 3-D tilt limit when the scenario gives none, deg (docs/scenario.md)."""
MIN_STEPS_PER_PHASE = 2000
"""Fewest sample intervals per phase."""
MAX_STEP_S = 1e-3
"""Largest sample step, s, while the step cap allows it."""
MAX_STEPS_PER_PHASE = 20000
"""Most sample intervals per phase (bounds the cost of long phases)."""
EXACT_PAIRS_MAX_N = 300
"""Up to this many agents every pair is measured; above it a k-d tree finds the nearest pair."""
TOL = 1e-9
"""Absolute tolerance of every comparison, in the unit of the quantity (m, N, deg)."""
_PAIR_BUDGET = 4_000_000
"""Pair-times evaluated per chunk (memory: about 3 x 8 bytes each)."""
_GOLDEN_ITERATIONS = 40


class BruteForceInputError(ValueError):
    """The map or scenario dictionary lacks a field the checker needs; the message names it."""


# --------------------------------------------------------------------------------------------
# reading the map and the scenario


@dataclass(frozen=True)
class MapPhase:
    """One phase of the map, read from its wire dictionary."""

    t0_s: float
    """Start, s."""
    duration_s: float
    """Duration T, s."""
    profile: TimingProfile
    """The profile s(tau)."""
    center_a: np.ndarray
    """Box centre at the start, m, shape (dim,)."""
    center_b: np.ndarray
    """Box centre at the end, m, shape (dim,)."""
    yaw_a: float
    """Box yaw at the start, rad."""
    yaw_b: float
    """Box yaw at the end, rad."""
    scale_a: np.ndarray
    """Per-axis stretch at the start, 1, shape (dim,)."""
    scale_b: np.ndarray
    """Per-axis stretch at the end, 1, shape (dim,)."""


@dataclass(frozen=True)
class MapSpec:
    """The map's reference pose and phases."""

    dim: int
    """2 or 3."""
    reference_center: np.ndarray
    """Xbar, m, shape (dim,)."""
    reference_yaw_rad: float
    """psi0, rad."""
    phases: tuple[MapPhase, ...]
    """The phases in time order."""


@dataclass(frozen=True)
class Solid:
    """An obstacle or the domain: a polygon (m), in 3-D over a z range (m)."""

    name: str
    """Its name in the scenario."""
    polygon: Polygon
    """Horizontal footprint, m."""
    z_range: tuple[float, float] | None
    """(z_min, z_max), m, or None."""


@dataclass(frozen=True)
class ScenarioSpec:
    """What the checker needs from a scenario dictionary (defaults from docs/scenario.md)."""

    dim: int
    """2 or 3."""
    radius_m: float
    """Agent radius, m."""
    mass_kg: float
    """Agent mass, kg."""
    max_force_N: float | None
    """2-D force limit, N."""
    min_thrust_N: float | None
    """3-D lower thrust limit, N."""
    max_thrust_N: float | None
    """3-D upper thrust limit, N."""
    max_tilt_deg: float | None
    """3-D tilt limit, deg."""
    min_separation_m: float
    """Smallest distance between agent centres, m."""
    max_separation_m: float | None
    """Communication range, m, or None."""
    tracking_error_m: float
    """Tracking budget, m."""
    start_size: np.ndarray
    """Start box size, m, shape (dim,)."""
    goal_center: np.ndarray
    """Goal centre, m, shape (dim,)."""
    goal_size: np.ndarray | None
    """Goal size, m, shape (dim,), or None."""
    goal_yaw_rad: float | None
    """Goal yaw, rad, or None."""
    obstacles: tuple[Solid, ...]
    """Obstacles."""
    domain: Solid | None
    """Domain, or None."""

    @property
    def inflation_m(self) -> float:
        """Radius plus tracking budget, m: how far every agent's centre must stay clear."""
        return self.radius_m + self.tracking_error_m


def _need(d: Any, key: str, what: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise BruteForceInputError(f"{what}.{key} is missing")
    return d[key]


def read_map(d: dict[str, Any]) -> MapSpec:
    """A motion map's wire dictionary (``MotionMap.to_dict()``) as a :class:`MapSpec`."""
    dim = int(_need(d, "dim", "motion_map"))
    ref = _need(d, "reference", "motion_map")
    phases = []
    for k, p in enumerate(_need(d, "phases", "motion_map")):
        what = f"motion_map.phases[{k}]"
        a, b = _need(p, "from", what), _need(p, "to", what)
        phases.append(
            MapPhase(
                t0_s=float(_need(p, "t0_s", what)),
                duration_s=float(_need(p, "duration_s", what)),
                profile=PROFILES[_need(p, "profile", what)],
                center_a=np.asarray(a["center"], dtype=float),
                center_b=np.asarray(b["center"], dtype=float),
                yaw_a=float(a["yaw_rad"]),
                yaw_b=float(b["yaw_rad"]),
                scale_a=np.asarray(a["scale"], dtype=float),
                scale_b=np.asarray(b["scale"], dtype=float),
            )
        )
    return MapSpec(
        dim=dim,
        reference_center=np.asarray(_need(ref, "center", "motion_map.reference"), dtype=float),
        reference_yaw_rad=float(_need(ref, "yaw_rad", "motion_map.reference")),
        phases=tuple(phases),
    )


def _solid(d: dict[str, Any], name: str) -> Solid:
    z = d.get("z_range")
    return Solid(name, Polygon(d["polygon"]), (float(z[0]), float(z[1])) if z else None)


def read_scenario(d: dict[str, Any]) -> ScenarioSpec:
    """A scenario dictionary (docs/scenario.md) as a :class:`ScenarioSpec`, defaults applied."""
    dim = int(_need(d, "dim", "scenario"))
    agents = _need(d, "agents", "scenario")
    lim = _need(d, "limits", "scenario")
    radius = float(_need(agents, "radius_m", "agents"))
    goal = _need(d, "goal", "scenario")
    tilt = lim.get("max_tilt_deg", DEFAULT_MAX_TILT_DEG) if dim == 3 else None
    return ScenarioSpec(
        dim=dim,
        radius_m=radius,
        mass_kg=float(_need(agents, "mass_kg", "agents")),
        max_force_N=lim.get("max_force_N"),
        min_thrust_N=lim.get("min_thrust_N"),
        max_thrust_N=lim.get("max_thrust_N"),
        max_tilt_deg=tilt,
        min_separation_m=float(lim.get("min_separation_m", 2.0 * radius)),
        max_separation_m=lim.get("max_separation_m"),
        tracking_error_m=float(lim.get("tracking_error_m", 0.0)),
        start_size=np.asarray(_need(_need(d, "start", "scenario"), "size", "start"), dtype=float),
        goal_center=np.asarray(_need(goal, "center", "goal"), dtype=float),
        goal_size=np.asarray(goal["size"], dtype=float) if goal.get("size") else None,
        goal_yaw_rad=math.radians(goal["yaw_deg"]) if goal.get("yaw_deg") is not None else None,
        obstacles=tuple(_solid(o, o["name"]) for o in d.get("obstacles", [])),
        domain=_solid(d["domain"], "domain") if d.get("domain") else None,
    )


# --------------------------------------------------------------------------------------------
# trajectories


@dataclass(frozen=True)
class PhaseStates:
    """Every agent's state at K times of one phase."""

    t: np.ndarray
    """Times, s, shape (K,)."""
    center: np.ndarray
    """Box centre c(t), m, shape (K, dim)."""
    yaw: np.ndarray
    """Box yaw psi(t), rad, shape (K,)."""
    scale: np.ndarray
    """Stretch S(t), 1, shape (K, dim)."""
    offset: np.ndarray
    """x_i - c(t), m, shape (K, N, dim) (no large numbers: exact to the box's size)."""
    v: np.ndarray
    """Velocities, m/s, shape (K, N, dim)."""
    a: np.ndarray
    """Accelerations, m/s^2, shape (K, N, dim)."""

    @property
    def x(self) -> np.ndarray:
        """World positions c(t) + offset, m, shape (K, N, dim): what a vehicle flies to."""
        return self.center[:, None, :] + self.offset


def body_coordinates(m: MapSpec, X: np.ndarray) -> np.ndarray:
    """y_i = R(psi0)^T (X_i - Xbar), m, shape (N, dim), for reference positions X (N, dim)."""
    d = np.asarray(X, dtype=float) - m.reference_center
    c, s = math.cos(m.reference_yaw_rad), math.sin(m.reference_yaw_rad)
    y = d.copy()
    y[:, 0] = c * d[:, 0] + s * d[:, 1]
    y[:, 1] = -s * d[:, 0] + c * d[:, 1]
    return y


def _perp(u: np.ndarray) -> np.ndarray:
    """The horizontal quarter turn (-u_y, u_x) of the last axis (length 2)."""
    return np.stack([-u[..., 1], u[..., 0]], axis=-1)


def _rotate(yaw: np.ndarray, u: np.ndarray) -> np.ndarray:
    """R(yaw) u for yaw shape (K,) and u shape (K, N, 2)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([c * u[..., 0] - s * u[..., 1], s * u[..., 0] + c * u[..., 1]], axis=-1)


def phase_states(ph: MapPhase, Y: np.ndarray, t: np.ndarray) -> PhaseStates:
    """States of agents with body coordinates Y (N, dim), m, at times t (K,), s, inside ph."""
    T = ph.duration_s
    tau = np.clip((t - ph.t0_s) / T, 0.0, 1.0)
    s, s1, s2, _ = (np.asarray(v, dtype=float) for v in ph.profile.derivatives_array(tau))
    sd, sdd = s1 / T, s2 / (T * T)
    dc = ph.center_b - ph.center_a
    dpsi = ph.yaw_b - ph.yaw_a
    dS = ph.scale_b - ph.scale_a
    center = ph.center_a + s[:, None] * dc
    yaw = ph.yaw_a + s * dpsi
    scale = ph.scale_a + s[:, None] * dS
    w, wd = sd * dpsi, sdd * dpsi  # psi', psi''
    bh = scale[:, None, :2] * Y[None, :, :2]  # b = S y, horizontal
    r = _rotate(yaw, bh)
    q = _rotate(yaw, np.broadcast_to(dS[:2] * Y[:, :2], bh.shape))  # R (dS y)
    pr, pq = _perp(r), _perp(q)
    off = r
    vel = sd[:, None, None] * dc[:2] + w[:, None, None] * pr + sd[:, None, None] * q
    acc = (
        sdd[:, None, None] * dc[:2]
        - (w * w)[:, None, None] * r
        + wd[:, None, None] * pr
        + (2.0 * w * sd)[:, None, None] * pq
        + sdd[:, None, None] * q
    )
    if Y.shape[1] == 3:
        z_rate = dc[2] + dS[2] * Y[:, 2]  # d x_z / d s, m
        oz = scale[:, None, 2] * Y[None, :, 2]
        off = np.concatenate([off, oz[..., None]], axis=-1)
        vel = np.concatenate([vel, (sd[:, None] * z_rate)[..., None]], axis=-1)
        acc = np.concatenate([acc, (sdd[:, None] * z_rate)[..., None]], axis=-1)
    return PhaseStates(t, center, yaw, scale, off, vel, acc)


def phase_times(ph: MapPhase, min_steps: int = MIN_STEPS_PER_PHASE) -> np.ndarray:
    """The phase's sample times, s: at least min_steps intervals, MAX_STEP_S where finer."""
    n = max(min_steps, min(MAX_STEPS_PER_PHASE, math.ceil(ph.duration_s / MAX_STEP_S)))
    n += (-n) % 4  # tau = 1/4 and 3/4 (the cycloid's acceleration peaks) are grid points
    return ph.t0_s + ph.duration_s * np.linspace(0.0, 1.0, n + 1)


def finite_difference_error(m: MapSpec, X: np.ndarray, samples: int = 64) -> float:
    """Largest disagreement of the analytic velocities and accelerations with finite differences.

    Central differences of the positions (relative to each phase's start centre, so no large
    numbers cancel) at ``samples`` interior times per phase, step h = 1e-3 T.  Returns the
    largest |difference| / (that phase's largest |derivative| + floor), 1, where the floor,
    1e-6 x (largest displacement) / T^k for the k-th derivative, sits far above the differences'
    rounding error (about 4 eps x displacement / h^2) so a phase that does not move compares
    0 with 0.  A correct chain rule gives about (2 pi h / T)^2 / 12, some 3e-6.
    """
    Y = body_coordinates(m, X)
    worst = 0.0
    for ph in m.phases:
        T = ph.duration_s
        h = 1e-3 * T
        t = ph.t0_s + T * np.linspace(0.02, 0.98, samples)
        st = phase_states(ph, Y, t)

        def disp(tt: np.ndarray, ph: MapPhase = ph) -> np.ndarray:
            s_ = phase_states(ph, Y, tt)
            return (s_.center - ph.center_a)[:, None, :] + s_.offset

        lo, mid, hi = disp(t - h), disp(t), disp(t + h)
        size = float(np.max(np.abs(mid)))
        v_fd = (hi - lo) / (2.0 * h)
        a_fd = (hi - 2.0 * mid + lo) / (h * h)
        for fd, an, power in ((v_fd, st.v, 1), (a_fd, st.a, 2)):
            scale = float(np.max(np.abs(an))) + 1e-6 * size / T**power + 1e-300
            worst = max(worst, float(np.max(np.abs(fd - an))) / scale)
    return worst


# --------------------------------------------------------------------------------------------
# the quantities, per phase sample block


def _pairs(N: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(N, k=1)


def pair_extremes(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest and farthest pair distance at each time, and which pair is nearest.

    x: positions, m, shape (K, N, dim), N >= 2.  Returns (min distance (K,) m, max distance
    (K,) m, nearest pair's first index (K,), second index (K,)).  Exact over all pairs for
    N <= EXACT_PAIRS_MAX_N; above that the nearest pair comes from a k-d tree (exact too) and
    the farthest from the pairs among the extreme points in 64 directions (an actual pair, so a
    lower bound of the true farthest distance).
    """
    K, N, dim = x.shape
    if N <= EXACT_PAIRS_MAX_N:
        ii, jj = _pairs(N)
        dmin, dmax = np.empty(K), np.empty(K)
        imin, jmin = np.empty(K, dtype=int), np.empty(K, dtype=int)
        chunk = max(1, _PAIR_BUDGET // len(ii))
        for k0 in range(0, K, chunk):
            xs = x[k0 : k0 + chunk]
            d = np.linalg.norm(xs[:, ii, :] - xs[:, jj, :], axis=-1)
            p = np.argmin(d, axis=1)
            dmin[k0 : k0 + chunk] = d[np.arange(len(xs)), p]
            dmax[k0 : k0 + chunk] = d.max(axis=1)
            imin[k0 : k0 + chunk], jmin[k0 : k0 + chunk] = ii[p], jj[p]
        return dmin, dmax, imin, jmin
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(64, dim))
    dmin, dmax = np.empty(K), np.empty(K)
    imin, jmin = np.empty(K, dtype=int), np.empty(K, dtype=int)
    for k in range(K):
        tree = cKDTree(x[k])
        dist, nn = tree.query(x[k], k=2)
        i = int(np.argmin(dist[:, 1]))
        dmin[k], imin[k], jmin[k] = dist[i, 1], i, int(nn[i, 1])
        proj = x[k] @ dirs.T
        cand = np.unique(np.concatenate([proj.argmin(axis=0), proj.argmax(axis=0)]))
        c = x[k][cand]
        dmax[k] = float(np.max(np.linalg.norm(c[:, None] - c[None, :], axis=-1)))
    return dmin, dmax, imin, jmin


def agent_obstacle_clearance(spec: ScenarioSpec, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clearance of every agent's disc or sphere from the nearest obstacle, and which obstacle.

    x: positions, m, shape (K, N, dim).  Returns (min over agents of the signed distance minus
    the inflation, m, shape (K,), obstacle index shape (K,)).  The signed distance of a centre
    inside an obstacle is minus its depth (the distance to the nearest face, side, top or
    bottom), so a penetration reads as such.
    """
    K, N, dim = x.shape
    pts = x.reshape(-1, dim)
    best = np.full(K, np.inf)
    which = np.full(K, -1)
    for j, ob in enumerate(spec.obstacles):
        px, py = pts[:, 0], pts[:, 1]
        d_out = shapely.distance(shapely.points(px, py), ob.polygon)  # 0 inside
        inside = shapely.contains_xy(ob.polygon, px, py)
        depth = np.where(inside, shapely.distance(shapely.points(px, py), ob.polygon.exterior), 0.0)
        if dim == 3 and ob.z_range is not None:
            z = pts[:, 2]
            dz = np.maximum(0.0, np.maximum(ob.z_range[0] - z, z - ob.z_range[1]))
            depth_z = np.minimum(z - ob.z_range[0], ob.z_range[1] - z)  # > 0 within the range
            inside &= dz == 0.0
            d = np.where(inside, -np.minimum(depth, depth_z), np.hypot(d_out, dz))
        else:
            d = np.where(inside, -depth, d_out)
        dk = d.reshape(K, N).min(axis=1) - spec.inflation_m
        better = dk < best
        best[better], which[better] = dk[better], j
    return best, which


def agent_domain_clearance(spec: ScenarioSpec, x: np.ndarray) -> np.ndarray:
    """Signed clearance of every agent's disc or sphere inside the domain, min over agents, m.

    x: positions, m, shape (K, N, dim).  Returns shape (K,): distance of the nearest centre to
    the domain's boundary (negative outside) minus the inflation; in 3-D also the vertical
    margins to z_range.
    """
    assert spec.domain is not None
    K, N, dim = x.shape
    pts = x.reshape(-1, dim)
    poly = spec.domain.polygon
    d = shapely.distance(shapely.points(pts[:, 0], pts[:, 1]), poly.exterior)
    inside = shapely.contains_xy(poly, pts[:, 0], pts[:, 1])
    signed = np.where(inside, d, -d)
    if dim == 3 and spec.domain.z_range is not None:
        z = pts[:, 2]
        signed = np.minimum(
            signed, np.minimum(z - spec.domain.z_range[0], spec.domain.z_range[1] - z)
        )
    return signed.reshape(K, N).min(axis=1) - spec.inflation_m


def box_corners(center: np.ndarray, yaw: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Horizontal corners of boxes, m, shape (K, 4, 2), in order around the box.

    center: m, shape (K, dim); yaw: rad, shape (K,); half: half sizes, m, shape (K, dim).
    """
    sg = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    local = sg[None] * half[:, None, :2]
    return center[:, None, :2] + _rotate(yaw, local)


def box_obstacle_clearance(
    spec: ScenarioSpec, center: np.ndarray, yaw: np.ndarray, scale: np.ndarray
) -> np.ndarray:
    """Clearance of the containment box (start box through the map) from the obstacles, m.

    center (K, dim) m, yaw (K,) rad, scale (K, dim) 1: the box pose from the map.  Returns the
    distance to the nearest obstacle minus the inflation, shape (K,).
    """
    half = scale * spec.start_size / 2.0
    boxes = shapely.polygons(box_corners(center, yaw, half))
    best = np.full(len(center), np.inf)
    for ob in spec.obstacles:
        d = shapely.distance(boxes, ob.polygon)
        if spec.dim == 3 and ob.z_range is not None:
            lo, hi = center[:, 2] - half[:, 2], center[:, 2] + half[:, 2]
            d = np.hypot(d, np.maximum(0.0, np.maximum(ob.z_range[0] - hi, lo - ob.z_range[1])))
        best = np.minimum(best, d)
    return best - spec.inflation_m


def box_domain_clearance(
    spec: ScenarioSpec, center: np.ndarray, yaw: np.ndarray, scale: np.ndarray
) -> np.ndarray:
    """Signed clearance of the containment box inside the domain, m, shape (K,).

    Inside: distance from the box to the boundary; otherwise minus the farthest outside corner's
    distance (0 when only an edge crosses).  Minus the inflation.
    """
    assert spec.domain is not None
    half = scale * spec.start_size / 2.0
    corners = box_corners(center, yaw, half)
    boxes = shapely.polygons(corners)
    poly = spec.domain.polygon
    inside = shapely.contains(poly, boxes)
    d_in = shapely.distance(boxes, poly.exterior)
    cp = corners.reshape(-1, 2)
    d_out = shapely.distance(shapely.points(cp[:, 0], cp[:, 1]), poly).reshape(-1, 4).max(axis=1)
    d = np.where(inside, d_in, -d_out)
    if spec.dim == 3 and spec.domain.z_range is not None:
        lo, hi = center[:, 2] - half[:, 2], center[:, 2] + half[:, 2]
        d = np.minimum(d, np.minimum(lo - spec.domain.z_range[0], spec.domain.z_range[1] - hi))
    return d - spec.inflation_m


# --------------------------------------------------------------------------------------------
# the result


@dataclass(frozen=True)
class Extreme:
    """One brute-force extreme: its value, when, and what binds it."""

    value: float
    """The extreme value (unit of the quantity: m, N, deg)."""
    t_s: float
    """When, s."""
    phase: int
    """Phase index."""
    binding: str
    """What binds it (agent, pair, obstacle)."""


@dataclass(frozen=True)
class PhaseExtremes:
    """Brute-force actuator extremes of one phase."""

    index: int
    """Phase index."""
    max_force_N: float | None
    """2-D: largest m |a| over the phase and the swarm, N."""
    max_thrust_N: float | None
    """3-D: largest m |a + g e_z|, N."""
    min_thrust_N: float | None
    """3-D: smallest m |a + g e_z|, N."""
    max_tilt_deg: float | None
    """3-D: largest atan2(|a_xy|, a_z + g), deg."""


@dataclass(frozen=True)
class BruteForce:
    """Brute-force extremes of a plan (None where the quantity does not apply)."""

    spec: ScenarioSpec
    """The limits they are judged against."""
    samples: int
    """Times sampled in all (grid points, before polishing)."""
    min_pair_distance: Extreme | None
    """Smallest distance between two agents' centres, m."""
    max_pair_distance: Extreme | None
    """Largest distance between two agents' centres, m."""
    min_det_Q: float
    """Smallest det of R(psi) diag(S) R(psi0)^T at the samples, 1."""
    max_force: Extreme | None
    """2-D: largest force, N."""
    max_thrust: Extreme | None
    """3-D: largest thrust, N."""
    min_thrust: Extreme | None
    """3-D: smallest thrust, N."""
    max_tilt: Extreme | None
    """3-D: largest tilt of the thrust from the vertical, deg."""
    min_obstacle_clearance: Extreme | None
    """Agents: smallest centre-to-obstacle distance minus radius and tracking budget, m."""
    min_box_obstacle_clearance: Extreme | None
    """The containment box: the same for the box, m (<= the agents' value, the box holds them)."""
    min_domain_clearance: Extreme | None
    """Agents: smallest signed distance inside the domain minus the inflation, m."""
    min_box_domain_clearance: Extreme | None
    """The containment box: the same for the box, m."""
    goal_excess_m: float
    """Largest distance of a final agent outside the goal box, and of the final box centre from
    the goal centre, m (0 when all inside)."""
    finite: bool
    """Every position, velocity and acceleration sampled is finite."""
    magnitude_m: float
    """Largest absolute world coordinate involved, m (for rounding allowances in reports)."""
    phases: tuple[PhaseExtremes, ...] = field(default_factory=tuple)
    """Per-phase actuator extremes."""

    @property
    def min_separation_m(self) -> float | None:
        """Smallest pair distance minus twice the tracking budget, m (the certificate's figure)."""
        if self.min_pair_distance is None:
            return None
        return self.min_pair_distance.value - 2.0 * self.spec.tracking_error_m

    @property
    def max_separation_m(self) -> float | None:
        """Largest pair distance plus twice the tracking budget, m."""
        if self.max_pair_distance is None:
            return None
        return self.max_pair_distance.value + 2.0 * self.spec.tracking_error_m


def _golden(f: Callable[[float], float], lo: float, hi: float) -> tuple[float, float]:
    """(t, f(t)) maximising a scalar function on [lo, hi], s, by golden-section search."""
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(_GOLDEN_ITERATIONS):
        if not (b - a > 1e-15 * max(1.0, abs(b))):
            break
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return (c, fc) if fc >= fd else (d, fd)


class _Tracker:
    """The running extreme of one quantity across phases, polished around each phase's best."""

    def __init__(self, upper: bool) -> None:
        self.sign = 1.0 if upper else -1.0
        self.best: Extreme | None = None

    def offer(
        self,
        k: int,
        t: np.ndarray,
        vals: np.ndarray,
        binding: Callable[[int], str],
        per_time: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> float:
        """Take phase k's samples vals (K,) at t (K,); returns the phase's extreme (polished)."""
        g = self.sign * vals
        if not np.all(np.isfinite(g)):  # a non-finite value is the worst there is: keep it
            i = int(np.flatnonzero(~np.isfinite(g))[0])
            if self.best is None or math.isfinite(self.best.value):
                self.best = Extreme(float(vals[i]), float(t[i]), k, binding(i))
            return float(vals[i])
        i = int(np.argmax(g))
        val, ti = float(g[i]), float(t[i])
        if per_time is not None and len(t) > 2:
            lo, hi = float(t[max(i - 1, 0)]), float(t[min(i + 1, len(t) - 1)])
            tp, gp = _golden(lambda s: float(self.sign * per_time(np.array([s]))[0]), lo, hi)
            if gp > val:
                val, ti = gp, tp
        ext = Extreme(self.sign * val, ti, k, binding(i))
        if self.best is None or val > self.sign * self.best.value:
            self.best = ext
        return self.sign * val


def check_plan(
    motion_map: dict[str, Any],
    scenario: dict[str, Any],
    positions: np.ndarray | None = None,
    min_steps: int = MIN_STEPS_PER_PHASE,
) -> BruteForce:
    """Brute-force extremes of a plan.

    motion_map: the map's wire dictionary; scenario: the scenario dictionary; positions: the
    agents' reference positions X, m, shape (N, dim) (default: ``scenario["agents"]
    ["positions"]``); min_steps: fewest sample intervals per phase.
    """
    m = read_map(motion_map)
    spec = read_scenario(scenario)
    if positions is None:
        positions = np.asarray(_need(scenario["agents"], "positions", "agents"), dtype=float)
    X = np.asarray(positions, dtype=float).reshape(-1, spec.dim)
    Y = body_coordinates(m, X)
    N, dim = X.shape
    mass, g = spec.mass_kg, GRAVITY_MPS2
    c0, s0 = math.cos(m.reference_yaw_rad), math.sin(m.reference_yaw_rad)

    sep_lo, sep_hi = _Tracker(upper=False), _Tracker(upper=True)
    force, thrust_hi, thrust_lo, tilt = (
        _Tracker(True),
        _Tracker(True),
        _Tracker(False),
        _Tracker(True),
    )
    ob_agent, ob_box, dom_agent, dom_box = (_Tracker(False) for _ in range(4))
    finite = True
    min_det = math.inf
    samples = 0
    magnitude = float(np.max(np.abs(X))) if X.size else 0.0
    per_phase = []
    names = [o.name for o in spec.obstacles]

    for k, ph in enumerate(m.phases):
        t = phase_times(ph, min_steps)
        samples += len(t)
        st = phase_states(ph, Y, t)
        x = st.x
        finite &= bool(np.isfinite(x).all() and np.isfinite(st.v).all() and np.isfinite(st.a).all())
        magnitude = max(magnitude, float(np.max(np.abs(x))) if x.size else 0.0)

        def at(tt: np.ndarray, ph: MapPhase = ph) -> PhaseStates:
            return phase_states(ph, Y, tt)

        # det Q(t) = det(R(psi) diag(S) R(psi0)^T), built as a matrix and measured numerically
        cy, sy = np.cos(st.yaw), np.sin(st.yaw)
        R = np.zeros((len(t), dim, dim))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1] = cy, -sy, sy, cy
        if dim == 3:
            R[:, 2, 2] = 1.0
        R0T = np.eye(dim)
        R0T[0, 0], R0T[0, 1], R0T[1, 0], R0T[1, 1] = c0, s0, -s0, c0
        Q = (R * st.scale[:, None, :]) @ R0T
        min_det = min(min_det, float(np.min(np.linalg.det(Q))))

        if N >= 2:
            dmin, dmax, ii, jj = pair_extremes(x)
            sep_lo.offer(
                k,
                t,
                dmin,
                lambda i, ii=ii, jj=jj: f"agents {ii[i]} and {jj[i]}",
                lambda tt, f=at: pair_extremes(f(tt).x)[0],
            )
            sep_hi.offer(
                k, t, dmax, lambda i: "farthest pair", lambda tt, f=at: pair_extremes(f(tt).x)[1]
            )

        if dim == 2:
            f_all = mass * np.linalg.norm(st.a, axis=-1)
            who = np.argmax(f_all, axis=1)
            pf = force.offer(
                k,
                t,
                f_all.max(axis=1),
                lambda i, w=who: f"agent {w[i]}",
                lambda tt, f=at: mass * np.linalg.norm(f(tt).a, axis=-1).max(axis=1),
            )
            per_phase.append(PhaseExtremes(k, pf, None, None, None))
        else:

            def thrust(a: np.ndarray) -> np.ndarray:
                w = a.copy()
                w[..., 2] += g
                return w

            def tilt_deg(a: np.ndarray) -> np.ndarray:
                w = thrust(a)
                return np.degrees(np.arctan2(np.linalg.norm(w[..., :2], axis=-1), w[..., 2]))

            th = mass * np.linalg.norm(thrust(st.a), axis=-1)
            hi_who, lo_who = np.argmax(th, axis=1), np.argmin(th, axis=1)
            ang = tilt_deg(st.a)
            tilt_who = np.argmax(ang, axis=1)
            pu = thrust_hi.offer(
                k,
                t,
                th.max(axis=1),
                lambda i, w=hi_who: f"agent {w[i]}",
                lambda tt, f=at: mass * np.linalg.norm(thrust(f(tt).a), axis=-1).max(axis=1),
            )
            pl = thrust_lo.offer(
                k,
                t,
                th.min(axis=1),
                lambda i, w=lo_who: f"agent {w[i]}",
                lambda tt, f=at: mass * np.linalg.norm(thrust(f(tt).a), axis=-1).min(axis=1),
            )
            pt = tilt.offer(
                k,
                t,
                ang.max(axis=1),
                lambda i, w=tilt_who: f"agent {w[i]}",
                lambda tt, f=at: tilt_deg(f(tt).a).max(axis=1),
            )
            per_phase.append(PhaseExtremes(k, None, pu, pl, pt))

        if spec.obstacles:
            d, which = agent_obstacle_clearance(spec, x)
            ob_agent.offer(
                k,
                t,
                d,
                lambda i, w=which: f"obstacle {names[w[i]]}",
                lambda tt, f=at: agent_obstacle_clearance(spec, f(tt).x)[0],
            )
            db = box_obstacle_clearance(spec, st.center, st.yaw, st.scale)
            ob_box.offer(
                k,
                t,
                db,
                lambda i: "box",
                lambda tt, f=at: box_obstacle_clearance(spec, f(tt).center, f(tt).yaw, f(tt).scale),
            )
        if spec.domain is not None:
            dom_agent.offer(
                k,
                t,
                agent_domain_clearance(spec, x),
                lambda i: "agents",
                lambda tt, f=at: agent_domain_clearance(spec, f(tt).x),
            )
            dom_box.offer(
                k,
                t,
                box_domain_clearance(spec, st.center, st.yaw, st.scale),
                lambda i: "box",
                lambda tt, f=at: box_domain_clearance(spec, f(tt).center, f(tt).yaw, f(tt).scale),
            )

    # goal: the final box centre on the goal centre, every final agent inside the goal box
    last = m.phases[-1]
    fin = phase_states(last, Y, np.array([last.t0_s + last.duration_s]))
    goal_excess = float(np.linalg.norm(fin.center[0] - spec.goal_center))
    if spec.goal_size is not None:
        yaw = spec.goal_yaw_rad if spec.goal_yaw_rad is not None else float(fin.yaw[0])
        rel = fin.x[0] - spec.goal_center
        c, s = math.cos(yaw), math.sin(yaw)
        local = rel.copy()
        local[:, 0] = c * rel[:, 0] + s * rel[:, 1]
        local[:, 1] = -s * rel[:, 0] + c * rel[:, 1]
        out = np.maximum(np.abs(local) - spec.goal_size / 2.0, 0.0)
        goal_excess = max(goal_excess, float(np.max(np.linalg.norm(out, axis=1))))

    return BruteForce(
        spec=spec,
        samples=samples,
        min_pair_distance=sep_lo.best,
        max_pair_distance=sep_hi.best,
        min_det_Q=min_det,
        max_force=force.best,
        max_thrust=thrust_hi.best,
        min_thrust=thrust_lo.best,
        max_tilt=tilt.best,
        min_obstacle_clearance=ob_agent.best,
        min_box_obstacle_clearance=ob_box.best,
        min_domain_clearance=dom_agent.best,
        min_box_domain_clearance=dom_box.best,
        goal_excess_m=goal_excess,
        finite=finite,
        magnitude_m=magnitude,
        phases=tuple(per_phase),
    )


# --------------------------------------------------------------------------------------------
# judging


def _bad(x: float | None) -> bool:
    return x is not None and not math.isfinite(x)


def violations(bf: BruteForce) -> list[str]:
    """Every limit the brute-force samples break, one line each (empty: none found).

    Each line starts with the constraint's name as the certificate spells it (separation,
    max_separation, force, max_thrust, min_thrust, tilt, obstacle, domain, goal, finite).
    """
    sp = bf.spec
    out = []
    if not bf.finite:
        out.append("finite: a position, velocity or acceleration is not finite")
    if bf.min_det_Q <= 0.0 or math.isnan(bf.min_det_Q):
        out.append(f"fold: det Q reaches {bf.min_det_Q}")

    def low(name: str, e: Extreme | None, limit: float | None, shift: float = 0.0) -> None:
        if e is None or limit is None:
            return
        v = e.value - shift
        if math.isnan(v) or v < limit - TOL:
            out.append(
                f"{name}: {v!r} below {limit!r} at t = {e.t_s!r} s (phase {e.phase}, {e.binding})"
            )

    def high(name: str, e: Extreme | None, limit: float | None, shift: float = 0.0) -> None:
        if e is None or limit is None:
            return
        v = e.value + shift
        if math.isnan(v) or v > limit + TOL:
            out.append(
                f"{name}: {v!r} above {limit!r} at t = {e.t_s!r} s (phase {e.phase}, {e.binding})"
            )

    budget = 2.0 * sp.tracking_error_m
    low("separation", bf.min_pair_distance, sp.min_separation_m, budget)
    high("max_separation", bf.max_pair_distance, sp.max_separation_m, budget)
    high("force", bf.max_force, sp.max_force_N)
    high("max_thrust", bf.max_thrust, sp.max_thrust_N)
    low("min_thrust", bf.min_thrust, sp.min_thrust_N)
    high("tilt", bf.max_tilt, sp.max_tilt_deg)
    low("obstacle", bf.min_obstacle_clearance, 0.0)
    low("domain", bf.min_domain_clearance, 0.0)
    if not bf.goal_excess_m <= TOL:
        out.append(f"goal: an agent (or the box centre) ends {bf.goal_excess_m!r} m outside")
    return out


def certificate_discrepancies(cert: Any, bf: BruteForce) -> list[str]:
    """Every figure of a certificate that is not a bound of its brute-force value.

    cert: a :class:`service.certificate.Certificate` (read by attribute names only).  A reported
    minimum must be <= the brute-force value + TOL; a reported maximum >= the brute-force value
    - TOL; a figure must be present and finite whenever the brute-force value exists.  For the
    clearances the reported minimum must be below both the agents' and the box's brute-force
    value (the certificate proves the box's, which holds the agents).
    """
    out = []

    def check(name: str, reported: float | None, truth: float | None, is_min: bool) -> None:
        if truth is None:
            return
        if reported is None or not math.isfinite(reported):
            out.append(f"{name}: reported {reported!r}, brute force {truth!r}")
            return
        if math.isnan(truth):
            out.append(f"{name}: reported {reported!r} but brute force finds NaN")
        elif is_min and reported > truth + TOL:
            out.append(
                f"{name}: reported minimum {reported!r} > brute-force {truth!r} "
                f"(by {reported - truth:.3g})"
            )
        elif not is_min and reported < truth - TOL:
            out.append(
                f"{name}: reported maximum {reported!r} < brute-force {truth!r} "
                f"(by {truth - reported:.3g})"
            )

    def val(e: Extreme | None) -> float | None:
        return None if e is None else e.value

    check("min_separation_m", cert.min_separation_m, bf.min_separation_m, True)
    check("max_separation_m", cert.max_separation_m, bf.max_separation_m, False)
    check("min_det_Q", cert.min_det_Q, bf.min_det_Q, True)
    check("max_force_N", cert.max_force_N, val(bf.max_force), False)
    check("max_thrust_N", cert.max_thrust_N, val(bf.max_thrust), False)
    check("min_thrust_N", cert.min_thrust_N, val(bf.min_thrust), True)
    check("max_tilt_deg", cert.max_tilt_deg, val(bf.max_tilt), False)
    check(
        "min_obstacle_clearance_m (agents)",
        cert.min_obstacle_clearance_m,
        val(bf.min_obstacle_clearance),
        True,
    )
    check(
        "min_obstacle_clearance_m (box)",
        cert.min_obstacle_clearance_m,
        val(bf.min_box_obstacle_clearance),
        True,
    )
    check(
        "min_domain_clearance_m (agents)",
        cert.min_domain_clearance_m,
        val(bf.min_domain_clearance),
        True,
    )
    check(
        "min_domain_clearance_m (box)",
        cert.min_domain_clearance_m,
        val(bf.min_box_domain_clearance),
        True,
    )
    for fig, ph in zip(cert.phases, bf.phases, strict=False):
        k = ph.index
        check(f"phases[{k}].peak_force_N", fig.peak_force_N, ph.max_force_N, False)
        check(f"phases[{k}].peak_thrust_N", fig.peak_thrust_N, ph.max_thrust_N, False)
        check(f"phases[{k}].min_thrust_N", fig.min_thrust_N, ph.min_thrust_N, True)
        check(f"phases[{k}].max_tilt_deg", fig.max_tilt_deg, ph.max_tilt_deg, False)
    if len(cert.phases) != len(bf.phases):
        out.append(f"phases: {len(cert.phases)} figures for {len(bf.phases)} phases")
    if _bad(cert.goal_error_m):
        out.append(f"goal_error_m: {cert.goal_error_m!r}")
    return out
