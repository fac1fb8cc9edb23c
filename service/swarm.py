"""The swarm's reference configuration: generating agents and the figures the certificate needs.

Everything here is O(N log N) at most: the nearest pair comes from a k-d tree (scipy), the
actuator checks need only the convex hull's vertices (qhull), and the reference diameter is the
largest distance between hull vertices.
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
        axes = [np.linspace(-size[k] / 2, size[k] / 2, n[k]) if n[k] > 1 else np.zeros(1)
                for k in range(dim)]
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
    chosen = np.sort(rng.choice(total, size=count, replace=False)) if total > count else \
        np.arange(total)
    idx = np.stack(np.unravel_index(chosen, tuple(n)), axis=-1)
    jitter = (cell - min_spacing_m) / 2.0
    local = -size / 2 + (idx + 0.5) * cell + rng.uniform(-1.0, 1.0, (count, dim)) * jitter
    return from_box_frame(local, center, yaw_rad)


def hull_vertices(X: np.ndarray) -> np.ndarray:
    """Indices of the vertices of the convex hull of X (shape (N, dim)), degenerate sets included.

    The maximum of a convex function of X over the swarm is attained at one of these.  Collinear
    and coplanar swarms are handled by working in their affine span.
    """
    X = np.asarray(X, dtype=float)
    N = len(X)
    if N <= 2:
        return np.arange(N)
    mean = X.mean(axis=0)
    centred = X - mean
    # the affine rank from the covariance's eigenvalues (cheap: a dim x dim matrix); eigh is
    # accurate to about eps x the largest eigenvalue, hence the 1e-12 relative threshold
    evals, evecs = np.linalg.eigh(centred.T @ centred)
    top = max(float(evals[-1]), 1e-300)
    rank = int(np.sum(evals > 1e-12 * top))
    if rank == X.shape[1] and rank < N:
        try:
            return np.sort(ConvexHull(X).vertices)
        except QhullError:  # flat to qhull's precision: work in the span of the others
            rank -= 1
    if rank == 0:
        return np.array([0])
    Y = centred @ evecs[:, -rank:]
    if rank == 1:
        return np.unique([int(np.argmin(Y[:, 0])), int(np.argmax(Y[:, 0]))])
    if rank >= N:
        return np.arange(N)
    try:
        return np.sort(ConvexHull(Y).vertices)
    except QhullError:  # pragma: no cover - degenerate beyond the rank test: keep every point
        return np.arange(N)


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
    """Indices of the convex hull's vertices, shape (H,)."""
    diameter_m: float
    """Largest distance between two agents, m."""
    diameter_pair: tuple[int, int] | None
    """Indices of that pair."""


def reference_stats(X: np.ndarray) -> ReferenceStats:
    """Nearest pair (k-d tree), hull vertices and diameter of X, m, shape (N, dim)."""
    X = np.asarray(X, dtype=float)
    N = len(X)
    hull = hull_vertices(X)
    if N < 2:
        return ReferenceStats(N, math.inf, None, hull, 0.0, None)
    # an unbalanced, non-compact tree builds 3x faster and queries as fast for these layouts
    tree = cKDTree(X, balanced_tree=False, compact_nodes=False)
    dist, nn = tree.query(X, k=2, workers=-1)
    i = int(np.argmin(dist[:, 1]))
    j = int(nn[i, 1])
    H = X[hull]
    dd = np.linalg.norm(H[:, None, :] - H[None, :, :], axis=-1)
    a, b = np.unravel_index(int(np.argmax(dd)), dd.shape)
    return ReferenceStats(
        count=N,
        min_spacing_m=float(dist[i, 1]),
        closest_pair=(min(i, j), max(i, j)),
        hull=hull,
        diameter_m=float(dd[a, b]),
        diameter_pair=(int(hull[min(a, b)]), int(hull[max(a, b)])),
    )
