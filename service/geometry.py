"""Obstacles, the domain, and clearances of the swarm's containment box (shapely).

The box's image at time t is a rotated rectangle in the horizontal plane (and, in 3-D, a
vertical interval): Q = R(psi) diag(S) R(psi0)^T maps the start box onto the box of centre c,
yaw psi and size S * L.  By the paper's Observation 1 every agent stays inside it, so a box that
keeps its clearance keeps every agent clear.  Obstacles are simple polygons, in 3-D vertical
prisms over a z range; distances between prisms are exact (horizontal and vertical gaps combined).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.validation import explain_validity


@dataclass(frozen=True, eq=False)
class Prism:
    """A polygon (m) extruded over z_range (m); in 2-D z_range is None."""

    name: str
    """The obstacle's name, as in the scenario."""
    polygon: Polygon
    """Horizontal footprint, m."""
    z_range: tuple[float, float] | None
    """(z_min, z_max), m, or None in 2-D."""


def make_polygon(points: list[list[float]], field: str) -> tuple[Polygon | None, str | None]:
    """A valid simple polygon from points (m, shape (K, 2)), or (None, reason) naming ``field``."""
    pts = np.asarray(points, dtype=float)
    if len(pts) >= 2 and np.array_equal(pts[0], pts[-1]):
        # accept an explicitly closed ring; exact equality, because a relative tolerance would
        # drop a real vertex of a small polygon far from the origin (issue 11's brute force)
        pts = pts[:-1]
    if len(pts) < 3:
        return None, f"{field}: a polygon needs at least 3 distinct vertices"
    poly = Polygon(pts)
    if not poly.exterior.is_simple:
        return None, f"{field}: the polygon self-intersects ({explain_validity(poly)})"
    if not poly.is_valid:
        return None, f"{field}: invalid polygon ({explain_validity(poly)})"
    if poly.area <= 0.0:
        return None, f"{field}: the polygon has zero area"
    return poly, None


def box_corners_xy(center: np.ndarray, yaw_rad: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Horizontal corners of boxes.

    center: box centres, m, shape (K, dim); yaw_rad: shape (K,); half: half sizes, m, (K, dim).
    Returns corners, m, shape (K, 4, 2), counter-clockwise.
    """
    signs = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    local = signs[None, :, :] * half[:, None, :2]  # (K, 4, 2)
    c, s = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
    x = c * local[..., 0] - s * local[..., 1] + center[:, None, 0]
    y = s * local[..., 0] + c * local[..., 1] + center[:, None, 1]
    return np.stack([x, y], axis=-1)


def _boxes(center: np.ndarray, yaw_rad: np.ndarray, half: np.ndarray) -> np.ndarray:
    return shapely.polygons(box_corners_xy(center, yaw_rad, half))


@dataclass(frozen=True, eq=False)
class World:
    """The static environment: obstacles and an optional domain."""

    dim: int
    """2 or 3."""
    obstacles: tuple[Prism, ...]
    """Solid obstacles."""
    domain: Prism | None
    """The region to stay inside, or None for unbounded."""

    def obstacle_clearance(
        self, center: np.ndarray, yaw_rad: np.ndarray, half: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Distance from each box to the nearest obstacle, and which obstacle.

        center: (K, dim) m; yaw_rad: (K,) rad; half: half sizes (K, dim) m.
        Returns (distance m shape (K,), obstacle index shape (K,)); inf and -1 with no obstacles.
        A box that meets an obstacle has distance 0.
        """
        K = len(center)
        if not self.obstacles:
            return np.full(K, np.inf), np.full(K, -1)
        boxes = _boxes(center, yaw_rad, half)
        d = np.empty((len(self.obstacles), K))
        for j, ob in enumerate(self.obstacles):
            dxy = shapely.distance(boxes, ob.polygon)
            if self.dim == 3 and ob.z_range is not None:
                lo = center[:, 2] - half[:, 2]
                hi = center[:, 2] + half[:, 2]
                dz = np.maximum(0.0, np.maximum(ob.z_range[0] - hi, lo - ob.z_range[1]))
                dxy = np.hypot(dxy, dz)
            d[j] = dxy
        idx = np.argmin(d, axis=0)
        return d[idx, np.arange(K)], idx

    def domain_clearance(
        self, center: np.ndarray, yaw_rad: np.ndarray, half: np.ndarray
    ) -> np.ndarray:
        """Signed distance from each box to the domain's boundary, m, shape (K,).

        Positive: the box is inside with that margin; negative: a corner lies outside by that
        much.  +inf without a domain.
        """
        K = len(center)
        if self.domain is None:
            return np.full(K, np.inf)
        corners = box_corners_xy(center, yaw_rad, half)
        boxes = shapely.polygons(corners)
        inside = shapely.contains(self.domain.polygon, boxes)
        d_in = shapely.distance(boxes, self.domain.polygon.exterior)
        pts = shapely.points(corners.reshape(-1, 2))
        d_out = shapely.distance(pts, self.domain.polygon).reshape(K, 4).max(axis=1)
        d = np.where(inside, d_in, -np.maximum(d_out, 0.0))
        if self.dim == 3 and self.domain.z_range is not None:
            lo = center[:, 2] - half[:, 2]
            hi = center[:, 2] + half[:, 2]
            dz = np.minimum(lo - self.domain.z_range[0], self.domain.z_range[1] - hi)
            d = np.minimum(d, dz)
        return d


def swept_box(
    center_a: np.ndarray, center_b: np.ndarray, yaw_rad: float, half: np.ndarray
) -> Polygon:
    """The horizontal region a box covers while it translates from centre a to centre b, m.

    A convex set translated along a segment covers exactly the convex hull of its two end copies
    (their Minkowski sum with the segment), so a clearance of this region is the exact minimum
    over the motion.  center_a, center_b: m, shape (dim,); yaw_rad: rad; half: half sizes, m.
    """
    corners = box_corners_xy(
        np.array([center_a, center_b], dtype=float),
        np.array([yaw_rad, yaw_rad]),
        np.array([half, half], dtype=float),
    )
    return shapely.MultiPoint(corners.reshape(-1, 2)).convex_hull


def translation_obstacle_clearance(
    world: World, center_a: np.ndarray, center_b: np.ndarray, yaw_rad: float, half: np.ndarray
) -> tuple[float, int] | None:
    """Exact smallest obstacle distance of a box translating from centre a to b, and which.

    Arguments as :func:`swept_box`.  Returns None where the minimum is not exact from the swept
    region alone: in 3-D when a prism's vertical gap and horizontal gap both change.
    """
    if not world.obstacles:
        return None
    swept = swept_box(center_a, center_b, yaw_rad, half)
    moves_xy = bool(np.any(center_a[:2] != center_b[:2]))
    d = np.empty(len(world.obstacles))
    for j, ob in enumerate(world.obstacles):
        dxy = float(shapely.distance(swept, ob.polygon))
        if world.dim == 3 and ob.z_range is not None:
            lo = min(center_a[2], center_b[2]) - half[2]
            hi = max(center_a[2], center_b[2]) + half[2]
            if moves_xy and center_a[2] != center_b[2]:
                return None
            # one of the two gaps is constant, so the closest instant is the other's: the
            # swept z interval gives the vertical gap's minimum, the swept footprint the xy one
            dz = max(0.0, ob.z_range[0] - hi, lo - ob.z_range[1])
            dxy = float(np.hypot(dxy, dz))
        d[j] = dxy
    j = int(np.argmin(d))
    return float(d[j]), j


def translation_domain_clearance(
    world: World, center_a: np.ndarray, center_b: np.ndarray, yaw_rad: float, half: np.ndarray
) -> float | None:
    """Exact smallest inside-margin to the domain of a box translating from centre a to b, m.

    Arguments as :func:`swept_box`.  Returns None when the swept region is not inside the domain
    (the caller then samples, to find when and by how much the box leaves it).
    """
    if world.domain is None:
        return None
    swept = swept_box(center_a, center_b, yaw_rad, half)
    if not shapely.contains(world.domain.polygon, swept):
        return None
    d = float(shapely.distance(swept, world.domain.polygon.exterior))
    if world.dim == 3 and world.domain.z_range is not None:
        lo = min(center_a[2], center_b[2]) - half[2]
        hi = max(center_a[2], center_b[2]) + half[2]
        d = min(d, lo - world.domain.z_range[0], world.domain.z_range[1] - hi)
    return d
