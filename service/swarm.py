"""The swarm's reference configuration: generating agents and the figures the certificate needs.

Everything here is O(N log N) at most: the nearest pair comes from a k-d tree (scipy), the
actuator checks need only a superset of the convex hull's vertices (qhull, re-checked, every
point when the swarm is degenerate to qhull's precision), and the reference diameter is the
largest distance between those points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree


def box_frame(X: np.ndarray, center: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Coordinates of points in a box's own axes.

    X: points, m, shape (N, dim); center: m, shape (dim,); yaw_rad: box yaw, rad.
    Returns shape (N, dim), m.
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    d = np.asarray(X, dtype=float) - center
    out = d.copy()
    out[:, 0] = c * d[:, 0] + s * d[:, 1]
    out[:, 1] = -s * d[:, 0] + c * d[:, 1]
    return out


def from_box_frame(Y: np.ndarray, center: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Inverse of :func:`box_frame`: Y shape (N, dim), m -> world positions, m."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out = np.array(Y, dtype=float)
    out[:, 0] = c * Y[:, 0] - s * Y[:, 1]
    out[:, 1] = s * Y[:, 0] + c * Y[:, 1]
    return out + center


def grid_shape(size: np.ndarray, count: int) -> np.ndarray:
    """Points per axis of the most even grid with at least ``count`` points in a box of ``size``."""
    dim = len(size)
    if count <= 1:
        return np.ones(dim, dtype=int)
    spacing = (float(np.prod(size)) / count) ** (1.0 / dim)
    n = np.maximum(1, np.ceil(size / spacing).astype(int))
    while int(np.prod(n)) < count:  # rounding can leave a few short; grow the longest cells
        n[np.argmax(size / n)] += 1
    return n


def generate_agents(
    count: int,
    layout: str,
    min_spacing_m: float,
    seed: int,
    center: np.ndarray,
    size: np.ndarray,
    yaw_rad: float,
) -> np.ndarray:
    """Reference positions filling a box.

    count: number of agents; layout: ``grid`` (corners included) or ``random`` (a jittered grid:
    uniform jitter inside each cell, which keeps every pair at least min_spacing_m apart);
    min_spacing_m: m; seed: RNG seed; center, size: box, m, shape (dim,); yaw_rad: rad.
    Returns positions, m, shape (count, dim).  Raises ValueError when the box cannot hold them.
    """
    dim = len(size)
    if count == 0:
        return np.zeros((0, dim))
    n = grid_shape(size, count)
    if layout == "grid":
        step = np.where(n > 1, size / np.maximum(n - 1, 1), 0.0)
        if count > 1 and np.min(step[n > 1]) < min_spacing_m:
            raise ValueError(
                f"{count} agents on a grid in a {size.tolist()} m box are "
                f"{np.min(step[n > 1]):.4g} m apart, below min_spacing_m {min_spacing_m}"
            )
        axes = [
            np.linspace(-size[k] / 2, size[k] / 2, n[k]) if n[k] > 1 else np.zeros(1)
            for k in range(dim)
        ]
        mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)[:count]
        return from_box_frame(mesh, center, yaw_rad)
    cell = size / n
    if np.min(cell) < min_spacing_m:
        raise ValueError(
            f"{count} agents do not fit a {size.tolist()} m box at min_spacing_m "
            f"{min_spacing_m} (cells of {np.min(cell):.4g} m)"
        )
    rng = np.random.default_rng(seed)
    total = int(np.prod(n))
    chosen = (
        np.sort(rng.choice(total, size=count, replace=False)) if total > count else np.arange(total)
    )
    idx = np.stack(np.unravel_index(chosen, tuple(n)), axis=-1)
    jitter = (cell - min_spacing_m) / 2.0
    local = -size / 2 + (idx + 0.5) * cell + rng.uniform(-1.0, 1.0, (count, dim)) * jitter
    return from_box_frame(local, center, yaw_rad)


CHECK_DIRECTIONS = 1
"""Random linear functionals (besides the principal axes) a hull is re-checked with,
each both ways."""

DIAMETER_EXACT_MAX = 4096
"""Above this many hull points the reference diameter is bounded (2 x the largest distance from
the centroid) instead of computed pair by pair (O(H^2))."""


THIN_RATIO = 1e-9
"""A principal direction whose spread is at most this fraction of the widest one is thin: the
swarm is flat along it to (nearly) its coordinates' rounding, and qhull would refuse it."""


def hull_vertices(X: np.ndarray) -> np.ndarray:
    """Indices of a set of points of X (shape (N, dim)) that holds every extreme point.

    See :func:`extreme_points` (this drops its slack, which is 0 unless the swarm is thin to
    within :data:`THIN_RATIO` along some direction).
    """
    return extreme_points(X)[0]


def extreme_points(X: np.ndarray) -> tuple[np.ndarray, float]:
    """Indices of points of X (shape (N, dim)) at which every convex function peaks, and a slack.

    Returns (indices shape (H,), slack m): for any function f of X that is L-Lipschitz and
    convex, max over all points of f <= max over the returned points of f + L x slack.  The slack
    is 0 (the result is a superset of the convex hull's vertices, never a subset) unless the
    swarm is thin along some principal direction to within :data:`THIN_RATIO` of its widest
    spread; then the hull is taken in the other directions and the slack is twice the largest
    distance of a point from that flat subspace (a few rounding units for a tilted row of
    agents), which the certificate adds through the Lipschitz constant.

    Method: axes on which every point has exactly the same coordinate are dropped (exact); qhull
    runs on the rest with ``Qc`` and the points it calls coplanar (within its rounding of a facet)
    are kept with the vertices.  The candidate set is then re-checked: for the principal axes and
    :data:`CHECK_DIRECTIONS` random directions (both signs), the largest value over all points
    must be reached by a candidate.  When qhull refuses the set or the check fails, every point is
    returned: slower, never wrong.  O(N log N) plus O(N x directions).
    """
    X = np.asarray(X, dtype=float)
    count, dim = X.shape
    everything = np.arange(count), 0.0
    if count <= dim + 1:
        return everything
    # contiguous columns: reductions along a (N, 2) array's first axis are several times slower
    cols = [np.ascontiguousarray(X[:, j]) for j in range(dim)]
    free = [j for j in range(dim) if cols[j].max() > cols[j].min()]  # constant axes: exact
    if not free:
        return np.array([0]), 0.0
    if len(free) == 1:  # exact: a max over one coordinate
        c = cols[free[0]]
        return np.unique([int(np.argmin(c)), int(np.argmax(c))]), 0.0
    if count <= len(free) + 1:
        return everything
    centred = [cols[j] - cols[j].mean() for j in free]
    cov = np.array([[float(u @ v) for v in centred] for u in centred])
    _, evecs = np.linalg.eigh(cov)
    proj = []  # coordinates along the principal axes, column by column
    for k in range(len(free)):
        col = centred[0] * evecs[0, k]
        for j in range(1, len(free)):
            col += centred[j] * evecs[j, k]
        proj.append(col)
    lo = np.array([c.min() for c in proj])
    hi = np.array([c.max() for c in proj])
    spread = hi - lo
    thin = spread <= THIN_RATIO * spread.max()
    slack = 0.0
    if thin.any():
        # distance from the flat subspace through the thin axes' mid-range, plus its rounding
        eps = float(np.finfo(float).eps)
        reach = float(np.sqrt(np.sum((spread[thin] / 2.0) ** 2)))
        biggest = max(float(np.max(np.abs(c))) for c in centred)
        slack = 2.0 * (reach + 8.0 * eps * biggest)
        extra = [int(np.argmin(proj[k])) for k in np.flatnonzero(thin)]
        extra += [int(np.argmax(proj[k])) for k in np.flatnonzero(thin)]
        Y = np.stack([proj[k] for k in np.flatnonzero(~thin)], axis=1)
        if Y.shape[1] == 1:
            cand = np.unique([int(np.argmin(Y[:, 0])), int(np.argmax(Y[:, 0])), *extra])
            return cand, slack
        if count <= Y.shape[1] + 1:
            return everything
    else:
        Y = X[:, free] if len(free) < dim else X
    try:
        hull = ConvexHull(Y, qhull_options="Qc")
    except (QhullError, ValueError):  # flat to qhull's precision: keep every point
        return everything
    cand, inside_slack = _drop_points_on_facets(Y, hull)
    slack = max(slack, inside_slack)
    if not _supports_every_direction(Y, cand, slack):
        return everything
    if thin.any():
        cand = np.unique(np.concatenate([cand, np.asarray(extra, dtype=int)]))
    return cand, slack


def _drop_points_on_facets(Y: np.ndarray, hull: ConvexHull) -> tuple[np.ndarray, float]:
    """The hull's vertices, plus the coplanar points qhull found that are not inside every facet.

    A coplanar point (within qhull's rounding of a facet) that is on the inner side of every
    facet's plane, as computed, is a convex combination of the vertices up to that computation's
    rounding (a grid's edge points: 396 for a 100 x 100 grid, which would multiply the proofs'
    cost): it is dropped when no more than 16 eps x the largest coordinate outside, and the slack
    returned, 80 eps x the largest coordinate, covers that and the facets' own rounding.
    Y: points, m, shape (N, d).  Returns (indices, slack m).
    """
    cop = np.unique(hull.coplanar[:, 0]).astype(int)
    verts = np.asarray(hull.vertices, dtype=int)
    if cop.size == 0:
        return np.sort(verts), 0.0
    eq = hull.equations  # (F, d + 1): n . y + offset <= 0 inside, n of unit length
    if cop.size * len(eq) > 20_000_000:  # too many to test: keep them all (exact)
        return np.unique(np.concatenate([verts, cop])), 0.0
    height = (Y[cop] @ eq[:, :-1].T + eq[:, -1]).max(axis=1)  # > 0: outside some facet
    eps = float(np.finfo(float).eps)
    rounding = 16.0 * eps * float(np.max(np.abs(Y)))
    kept = cop[height > rounding]
    if kept.size == cop.size:
        return np.unique(np.concatenate([verts, kept])), 0.0
    # a dropped point is at most ``rounding`` outside a facet as computed, and the facets
    # themselves are off by a few rounding units of the coordinates
    return np.unique(np.concatenate([verts, kept])), rounding + 64.0 * eps * float(
        np.max(np.abs(Y))
    )


def _supports_every_direction(Y: np.ndarray, cand: np.ndarray, slack: float = 0.0) -> bool:
    """Whether, for a fixed set of directions u, max_i u . Y_i and min_i u . Y_i are reached by
    a candidate, to within slack x |u|.

    Y: points, m, shape (N, d); cand: candidate indices; slack: m.  Directions: the principal
    axes (where a thin swarm's extreme points hide) and seeded random ones.
    """
    d = Y.shape[1]
    mean = Y.mean(axis=0)
    cols = [np.ascontiguousarray(Y[:, j]) - mean[j] for j in range(d)]
    cov = np.array([[float(a @ b) for b in cols] for a in cols])
    _, evecs = np.linalg.eigh(cov)
    rng = np.random.default_rng(0)
    U = np.concatenate([evecs.T, rng.normal(size=(CHECK_DIRECTIONS, d))])
    proj = np.empty(len(Y))
    tmp = np.empty(len(Y))
    for u in U:
        # column by column (a matmul with an inner dimension of 2 or 3 is slow); candidates and
        # all points are compared on the same numbers
        np.multiply(cols[0], u[0], out=proj)
        for j in range(1, d):
            np.multiply(cols[j], u[j], out=tmp)
            proj += tmp
        pc = proj[cand]
        give = slack * float(np.linalg.norm(u))
        if pc.max() + give < proj.max() or pc.min() - give > proj.min():
            return False
    return True


@dataclass(frozen=True, eq=False)
class ReferenceStats:
    """Figures of the reference configuration the certificate needs."""

    count: int
    """N, the number of agents."""
    min_spacing_m: float
    """Smallest distance between two agents, m (inf for one agent)."""
    closest_pair: tuple[int, int] | None
    """Indices of that pair."""
    hull: np.ndarray
    """Indices of a superset of the convex hull's vertices, shape (H,) (:func:`hull_vertices`)."""
    diameter_m: float
    """Largest distance between two agents, m (an upper bound, 2 x the largest distance from the
    hull's centroid, when the hull has more than :data:`DIAMETER_EXACT_MAX` points)."""
    diameter_pair: tuple[int, int] | None
    """Indices of that pair."""
    hull_slack_m: float = 0.0
    """How far, m, the swarm's extremes may lie beyond :attr:`hull` (0 unless the swarm is
    thin along some direction; see :func:`extreme_points`): a convex L-Lipschitz function's
    maximum over the swarm is at most its maximum over :attr:`hull` + L x this."""


def reference_stats(X: np.ndarray) -> ReferenceStats:
    """Nearest pair (k-d tree), hull vertices and diameter of X, m, shape (N, dim)."""
    X = np.asarray(X, dtype=float)
    N = len(X)
    hull, slack = extreme_points(X)
    if N < 2:
        return ReferenceStats(N, math.inf, None, hull, 0.0, None, slack)
    # an unbalanced, non-compact tree builds 3x faster and queries as fast for these layouts
    tree = cKDTree(X, balanced_tree=False, compact_nodes=False)
    dist, nn = tree.query(X, k=2, workers=-1)
    i = int(np.argmin(dist[:, 1]))
    j = int(nn[i, 1])
    H = X[hull]
    if len(H) <= DIAMETER_EXACT_MAX:
        dd = np.linalg.norm(H[:, None, :] - H[None, :, :], axis=-1)
        a, b = (int(k) for k in np.unravel_index(int(np.argmax(dd)), dd.shape))
        diameter = float(dd[a, b])
        pair = (int(hull[min(a, b)]), int(hull[max(a, b)]))
    else:  # an upper bound (the constraint it feeds is a maximum): 2 x the largest radius
        r = np.linalg.norm(H - H.mean(axis=0), axis=1)
        a = int(np.argmax(r))
        b = int(np.argmax(np.linalg.norm(H - H[a], axis=1)))
        diameter = 2.0 * float(r[a])
        pair = (int(hull[min(a, b)]), int(hull[max(a, b)]))
    return ReferenceStats(
        count=N,
        min_spacing_m=float(dist[i, 1]),
        closest_pair=(min(i, j), max(i, j)),
        hull=hull,
        diameter_m=diameter + 2.0 * slack,  # each end may lie up to the slack beyond the hull
        diameter_pair=pair,
        hull_slack_m=slack,
    )
