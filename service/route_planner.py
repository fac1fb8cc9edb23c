"""The route planner: find the box's route and deformation through the obstacles automatically.

When a scenario has no ``route``, :func:`plan_route` searches for one and returns ordinary route
steps, which the planner then times (minimum time) and certifies like a hand-made route.

Method (deterministic: no random sampling, so a scenario always gives the same plan):

1. **Candidate shapes.**  The swarm may contract down to the scale its spacing allows,
   s_lo = (min_separation + 2 tracking) / (minimum reference spacing), and stretch up to what
   ``max_separation_m`` allows.  Candidates combine a per-axis scale (none, the goal's, isotropic
   steps down to s_lo, and one-axis squashes) with a yaw (the start's, the goal's, and the
   directions of the obstacles' edges, for slots that need a rotation).  Least deformation first.
2. **Configuration space, exactly.**  For a box of fixed shape and yaw, the set of centres that
   collide with an obstacle is the Minkowski sum of the obstacle with the box (shapely: a
   constrained triangulation of the obstacle, the convex hull of vertex sums per triangle, their
   union), grown by the inflation (radius + tracking budget) plus a planning margin.  The domain
   is handled the same way through its complement.  In 3-D a vertical prism only matters at
   altitudes where the box's vertical extent meets its z range, so the search runs on a few
   altitude levels (the start's, the goal's and the middles of the gaps between obstacle
   heights) joined by vertical moves wherever the move is free at every altitude in between: at
   the levels' vertices, at the start and goal, and at one point of every free region of the
   move (so a plain gap between two walls is a place to change height).
3. **Shortest path.**  A visibility graph over the free space's reflex vertices (plus start and
   goal, on every level), searched with Dijkstra (scipy).
4. **Fewer, faster phases.**  The path's corners become box poses; the first leg also deforms from
   the start box to the travelling shape and the last leg to the goal box.  A greedy shortcut
   then joins poses as far ahead as the swept box stays clear (exact for translations, whose
   swept region is the convex hull of the two boxes; otherwise proven between samples with a
   Lipschitz bound in the phase's progress), which merges collinear legs, lets a phase translate
   and deform at once where that is safe, and in 3-D turns a climb at one spot into a slope.
5. **Pick the fastest.**  Each candidate's route is timed with the minimum-time rules; the fastest
   is returned.  Timing depends only on the hull's vertices, so the search does not depend on N.
6. **Shapes that change along the route.**  When no single travelling shape has a route (a turn
   for one slot and back for the next corridor), one graph holds a layer per shape (the start's,
   the goal's, and the most contracted shape at every candidate yaw) and joins two layers where
   the box can change between their shapes in place: where a disc enclosing both boxes is clear
   (or, for two shapes of the same yaw, the box of their larger extents).  Dijkstra then picks
   where to change shape; the deformation becomes its own phase unless the shortcut merges it.

The search starts where the fleet is, :attr:`Scenario.initial_pose`: the reference box for a first
mission, the rest pose for a chained one (shapes stay relative to the reference box; the fleet's
own shape is then the first candidate, and a start inside the configuration space's margin but
clear by the swept-box margin joins the graph by exact clear translations).

When no candidate has a route, :class:`NoRouteError` says why: the narrowest passage between start
and goal (the widest disc that can travel from one to the other) against the width the swarm needs
contracted as far as its spacing allows.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import ConvexHull, QhullError
from shapely.geometry import MultiPoint, Point, Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

from firmware_sim.motion_map import BoxPose
from service.certificate import prove_bound
from service.errors import Reason, ScenarioError
from service.geometry import Prism, World, box_corners_xy
from service.route_timing import minimum_time_lower_bound_s, phase_timings
from service.scenario import RouteStep, Scenario

MAX_CANDIDATES = 48
"""Shapes tried at most one at a time (each costs one configuration space per altitude level)."""
_EPS_M = 1e-7
_BIG = 1e6
_ARC_SEGMENTS = 8
"""Segments per quarter circle when a disc's configuration space is a buffer; the buffer distance
is divided by cos(pi / (4 * _ARC_SEGMENTS)) so that the polygon encloses the true circle."""


class NoRouteError(ScenarioError):
    """No safe route exists among the shapes the method allows, or the budget ran out."""


class _BudgetSpentError(Exception):
    """The search's budget ran out in the middle of a candidate."""


_MORPH_SPOTS = 20_000
"""Layers x vertices up to which every vertex of two layers inside a clear region is a spot to
change shape (beyond it, one spot per clear region, plus the start and goal)."""
_PAIRS_PER_BLOCK = 1 << 20
"""Visibility pairs tested per block (bounds the search's memory for many vertices)."""


@dataclass(frozen=True)
class Shape:
    """The box's shape while it travels: per-axis scale and yaw."""

    scale: tuple[float, ...]
    """Per-axis stretch relative to the reference box (``scenario.start.size``), 1."""
    yaw_rad: float
    """Yaw, rad."""


@dataclass(frozen=True)
class RouteResult:
    """What the search found."""

    steps: tuple[RouteStep, ...]
    """The route, as ordinary route steps (durations left to the minimum-time rules)."""
    shape: Shape
    """The travelling shape chosen; with several, the most deformed one."""
    min_time_s: float
    """Total of the phases' minimum durations, s."""
    candidates_tried: int
    """Shapes whose configuration space was searched one at a time."""
    candidates_with_route: int
    """Of those, how many had a route."""
    shapes: tuple[Shape, ...] = field(default=())
    """The travelling shapes in the order the route takes them (one unless the shape changes)."""


def _start_shape(scenario: Scenario) -> Shape:
    """The shape the fleet starts in: the initial pose's scale (relative to the reference box)
    and yaw; scale 1 at the reference yaw for a first mission."""
    origin = scenario.initial_pose
    return Shape(tuple(origin.scale), origin.yaw_rad)


def _box_points(half: np.ndarray, yaw: float) -> np.ndarray:
    """Corners of a box centred at the origin: half sizes (2,) m, yaw rad -> (4, 2) m."""
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=float) * half[:2]
    return local @ np.array([[c, s], [-s, c]])


def _minkowski(poly: Polygon, pts: np.ndarray) -> Polygon:
    """poly (any simple polygon) plus the convex polygon with vertices pts (K, 2)."""
    if poly.convex_hull.area - poly.area <= 1e-12 * max(poly.area, 1.0):
        parts = [poly]
    else:
        parts = list(shapely.constrained_delaunay_triangles(poly).geoms)
    sums = []
    for part in parts:
        v = np.asarray(part.exterior.coords)[:-1]
        sums.append(MultiPoint((v[:, None, :] + pts[None, :, :]).reshape(-1, 2)).convex_hull)
    return unary_union(sums)


def _minkowski_multi(geom, pts: np.ndarray):
    polys = geom.geoms if hasattr(geom, "geoms") else [geom]
    out = []
    for p in polys:
        for tri in shapely.constrained_delaunay_triangles(p).geoms:
            v = np.asarray(tri.exterior.coords)[:-1]
            out.append(MultiPoint((v[:, None, :] + pts[None, :, :]).reshape(-1, 2)).convex_hull)
    return unary_union(out)


_FEW_VERTICES = 24
"""Obstacles with more vertices are searched with a slightly grown, simpler polygon."""


def _fewer_vertices(poly: Polygon, grow_m: float) -> Polygon:
    """poly itself when it has at most _FEW_VERTICES vertices; otherwise a polygon with fewer
    that contains it and lies within 1.5 grow_m (m) of it: poly grown by grow_m, then simplified
    by half that (Douglas-Peucker moves the boundary by at most its tolerance)."""
    if len(poly.exterior.coords) - 1 <= _FEW_VERTICES or grow_m <= 0.0:
        return poly
    simple = poly.buffer(grow_m, join_style="mitre", mitre_limit=2.0).simplify(0.5 * grow_m)
    if not isinstance(simple, Polygon) or simple.is_empty or not simple.covers(poly):
        return poly
    return Polygon(simple.exterior)  # no holes: a hole in a solid obstacle is not reachable


def _relevant(ob: Prism, z_lo: float | None, z_hi: float | None, grow: float) -> bool:
    if ob.z_range is None or z_lo is None or z_hi is None:
        return True
    return z_hi + grow > ob.z_range[0] and z_lo - grow < ob.z_range[1]


def _reflex(region) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reflex vertices of a free region with their neighbours on the boundary: three arrays of
    shape (K, 2), m (vertex, previous vertex, next vertex)."""
    polys = region.geoms if hasattr(region, "geoms") else [region]
    out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for p in polys:
        if p.is_empty:
            continue
        p = orient(p, 1.0)  # exterior counter-clockwise, holes clockwise: free space on the left
        for ring in [p.exterior, *p.interiors]:
            v = np.asarray(ring.coords)[:-1]
            if len(v) < 3:
                continue
            prev = np.roll(v, 1, axis=0)
            nxt = np.roll(v, -1, axis=0)
            a, b = v - prev, nxt - v
            cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
            keep = cross < 0
            out.append((v[keep], prev[keep], nxt[keep]))
    if not out:
        empty = np.zeros((0, 2))
        return empty, empty, empty
    return tuple(np.concatenate(x) for x in zip(*out, strict=True))  # type: ignore[return-value]


def reflex_vertices(region) -> np.ndarray:
    """Vertices of a free region where a shortest path may bend: shape (K, 2), m."""
    return _reflex(region)[0]


def _inner_points(region) -> np.ndarray:
    """One point inside every part of a (Multi)Polygon: shape (K, 2), m."""
    polys = region.geoms if hasattr(region, "geoms") else [region]
    pts = [np.asarray(p.point_on_surface().coords[0]) for p in polys if not p.is_empty]
    return np.array(pts) if pts else np.zeros((0, 2))


def _unique(points: Sequence[np.ndarray]) -> np.ndarray:
    """Distinct points (to 1 nm): shape (K, 2), m."""
    if not len(points):
        return np.zeros((0, 2))
    return np.unique(np.round(np.asarray(points, dtype=float).reshape(-1, 2), 9), axis=0)


def _key(p: np.ndarray) -> tuple[float, float]:
    return (round(float(p[0]), 9), round(float(p[1]), 9))


def _visible_pairs(
    region_test,
    pts: np.ndarray,
    prev: np.ndarray,
    nxt: np.ndarray,
    expired: Callable[[], bool] = lambda: False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (i, j) of pts (K, 2), m, whose segment stays in region_test; with their lengths, m.

    prev, nxt: each point's neighbours on the free region's boundary when it is a reflex vertex
    there, NaN otherwise, shape (K, 2).  A shortest path only leaves a reflex vertex along a
    tangent (both neighbours on one side of the segment), so other segments are not tested;
    nor are segments between different parts of the region.  expired: the search's budget,
    asked between blocks of pairs (raises _BudgetSpentError).
    """
    K = len(pts)
    if K < 2:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    parts = list(region_test.geoms) if hasattr(region_test, "geoms") else [region_test]
    part = np.full(K, -1)
    if len(parts) > 1:
        tree = shapely.STRtree(parts)
        ip, jp = tree.query(shapely.points(pts), predicate="within")
        part[ip] = jp
    else:
        part[:] = 0

    def tangent(at: np.ndarray, d: np.ndarray) -> np.ndarray:
        a, b = prev[at] - pts[at], nxt[at] - pts[at]
        ca = d[:, 0] * a[:, 1] - d[:, 1] * a[:, 0]
        cb = d[:, 0] * b[:, 1] - d[:, 1] * b[:, 0]
        tol = (
            1e-9
            * np.linalg.norm(d, axis=1)
            * np.maximum(np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1))
        )
        crossing = ((ca > tol) & (cb < -tol)) | ((ca < -tol) & (cb > tol))
        return ~crossing | np.isnan(a[:, 0])  # NaN: not a reflex vertex, no constraint

    out_i, out_j = [], []
    rows = max(1, _PAIRS_PER_BLOCK // K)  # pairs in blocks of rows: memory O(K), not O(K^2)
    for r0 in range(0, K - 1, rows):
        if expired():
            raise _BudgetSpentError
        i, j = np.nonzero(np.arange(K)[None, :] > np.arange(r0, min(K, r0 + rows))[:, None])
        i = i + r0
        keep = (part[i] == part[j]) & (part[i] >= 0)
        i, j = i[keep], j[keep]
        d = pts[j] - pts[i]
        keep = tangent(i, d) & tangent(j, d)
        i, j = i[keep], j[keep]
        segs = np.stack([pts[i], pts[j]], axis=1)
        ok = shapely.covers(region_test, shapely.linestrings(segs))
        out_i.append(i[ok])
        out_j.append(j[ok])
    i, j = np.concatenate(out_i), np.concatenate(out_j)
    return i, j, np.linalg.norm(pts[i] - pts[j], axis=1)


@dataclass(frozen=True, eq=False)
class _Free:
    """A free region of box centres (shapely (Multi)Polygon, m) and its prepared, slightly grown
    copy for covers tests."""

    region: Any
    test: Any

    @property
    def empty(self) -> bool:
        return bool(self.region.is_empty)


def _free(region) -> _Free:
    test = region.buffer(_EPS_M) if not region.is_empty else region
    shapely.prepare(test)
    return _Free(region, test)


class _Space:
    """Configuration-space queries for one scenario, cached for one search.

    Pure: it only memoises geometry computed from the scenario.
    """

    def __init__(self, scenario: Scenario, extra_margin_m: float = 0.0) -> None:
        self.sc = scenario
        self.world = scenario.world
        self.dim = scenario.dim
        self.half0 = np.asarray(scenario.start.size, dtype=float) / 2.0
        # extra_margin_m keeps the route that much further from the obstacles (and the domain's
        # walls), so that a blend may cut its corners (service.blending)
        self.grow = scenario.inflation_m + planning_margin(scenario) + extra_margin_m
        self.need = scenario.inflation_m + 0.5 * planning_margin(scenario) + extra_margin_m
        self.frame = _frame(scenario)
        obs = self.world.obstacles
        self.polys = [ob.polygon for ob in obs]
        # configuration spaces use each obstacle with few vertices, grown (never shrunk) by at
        # most 0.3 of the margin the swept-box tests keep, which use the true polygons
        self.search_polys = [
            _fewer_vertices(p, 0.2 * planning_margin(scenario)) for p in self.polys
        ]
        self.bounds = np.array([p.bounds for p in self.polys]) if obs else np.zeros((0, 4))
        self.zr = np.array(
            [ob.z_range if ob.z_range is not None else (-_BIG, _BIG) for ob in obs]
        ).reshape(-1, 2)
        for p in self.polys:
            shapely.prepare(p)
        dom = self.world.domain
        self.band = None
        if dom is not None:
            minx, miny, maxx, maxy = dom.polygon.bounds
            span = max(maxx - minx, maxy - miny)
            self.band = box(minx - span, miny - span, maxx + span, maxy + span).difference(
                dom.polygon
            )
        self._sums: dict[tuple, list] = {}
        self._band_sums: dict[tuple, object] = {}
        self._regions: dict[tuple, _Free] = {}

    # -- configuration spaces ---------------------------------------------------------------

    def _z_limits(self, half_z: float, z_span: tuple[float, float] | None):
        if z_span is None:
            return None, None
        return z_span[0] - half_z, z_span[1] + half_z

    def _relevant_idx(self, z_lo: float | None, z_hi: float | None, grow: float) -> tuple:
        return tuple(
            i for i, ob in enumerate(self.world.obstacles) if _relevant(ob, z_lo, z_hi, grow)
        )

    def _domain_z_ok(self, z_lo: float | None, z_hi: float | None, grow: float) -> bool:
        dom = self.world.domain
        if dom is None or dom.z_range is None or z_lo is None or z_hi is None:
            return True
        return z_lo - grow >= dom.z_range[0] and z_hi + grow <= dom.z_range[1]

    def free(self, shape: Shape, z_span: tuple[float, float] | None) -> _Free:
        """Centres where the box of ``shape`` keeps ``grow`` m clear at every altitude of its
        centre in z_span (m, 3-D; None in 2-D)."""
        half = np.asarray(shape.scale) * self.half0
        z_lo, z_hi = self._z_limits(float(half[2]) if self.dim == 3 else 0.0, z_span)
        if not self._domain_z_ok(z_lo, z_hi, self.grow):
            return _free(Polygon())
        key_shape = (round(shape.yaw_rad, 12), round(float(half[0]), 12), round(float(half[1]), 12))
        rel = self._relevant_idx(z_lo, z_hi, self.grow)
        key = ("box", key_shape, rel)
        if key in self._regions:
            return self._regions[key]
        pts = _box_points(half, shape.yaw_rad)
        if key_shape not in self._sums:
            self._sums[key_shape] = [None] * len(self.polys)
        sums = self._sums[key_shape]
        blocked = []
        for i in rel:
            if sums[i] is None:
                sums[i] = _minkowski(self.search_polys[i], pts)
            blocked.append(sums[i])
        region = self.frame
        dom = self.world.domain
        if self.band is not None and dom is not None:
            if key_shape not in self._band_sums:
                self._band_sums[key_shape] = _minkowski_multi(self.band, pts)
            blocked.append(self._band_sums[key_shape])
            region = dom.polygon
        if blocked:
            grown = unary_union(blocked).buffer(self.grow, join_style="mitre", mitre_limit=10.0)
            region = region.difference(grown)
        out = _free(region)
        self._regions[key] = out
        return out

    def free_disc(self, radius: float, half_z: float, z: float | None) -> _Free:
        """Centres where a disc of ``radius`` m (in 3-D a cylinder of half height half_z m at
        altitude z m) keeps ``grow`` m clear: where a box inside it may turn freely."""
        z_lo, z_hi = self._z_limits(half_z, None if z is None else (z, z))
        if not self._domain_z_ok(z_lo, z_hi, self.grow):
            return _free(Polygon())
        rel = self._relevant_idx(z_lo, z_hi, self.grow)
        key = ("disc", round(radius, 12), rel)
        if key in self._regions:
            return self._regions[key]
        d = (radius + self.grow) / math.cos(math.pi / (4 * _ARC_SEGMENTS))
        region = self.frame
        if self.world.domain is not None:
            region = self.world.domain.polygon.buffer(-d, quad_segs=_ARC_SEGMENTS)
        if rel:
            blocked = unary_union([self.search_polys[i] for i in rel]).buffer(
                d, quad_segs=_ARC_SEGMENTS
            )
            region = region.difference(blocked)
        out = _free(region)
        self._regions[key] = out
        return out

    def morph_region(self, a: Shape, b: Shape, z: float | None) -> _Free:
        """Centres (at altitude z m in 3-D) where the box may change from shape a to shape b in
        place while keeping ``grow`` m clear."""
        ha, hb = np.asarray(a.scale) * self.half0, np.asarray(b.scale) * self.half0
        zspan = None if z is None else (z, z)
        if abs(math.remainder(a.yaw_rad - b.yaw_rad, 2 * math.pi)) < 1e-12:
            # same yaw: each half size moves monotonically, so the box of the larger extents
            # contains every intermediate box
            env = Shape(tuple(np.maximum(a.scale, b.scale).tolist()), a.yaw_rad)
            return self.free(env, zspan)
        r = max(float(np.linalg.norm(ha[:2])), float(np.linalg.norm(hb[:2])))
        hz = max(float(ha[2]), float(hb[2])) if self.dim == 3 else 0.0
        return self.free_disc(r, hz, z)

    def morph_cost(self, a: Shape, b: Shape) -> float:
        """How far a corner moves when the box changes from shape a to b in place, m (the graph's
        price of a shape change)."""
        ha, hb = np.asarray(a.scale) * self.half0, np.asarray(b.scale) * self.half0
        r = max(float(np.linalg.norm(ha[:2])), float(np.linalg.norm(hb[:2])))
        return abs(b.yaw_rad - a.yaw_rad) * r + float(np.linalg.norm(hb - ha))

    # -- boxes ------------------------------------------------------------------------------

    def box_clearance(self, pose: BoxPose) -> tuple[float, str]:
        """How far the box at ``pose`` is from the obstacles and the domain's boundary, m
        (negative: a corner is outside the domain), and what is nearest (an obstacle's name, or
        ``the domain's boundary``); exact."""
        c = np.asarray(pose.center, dtype=float)[None, :]
        y = np.array([pose.yaw_rad])
        h = (np.asarray(pose.scale, dtype=float) * self.half0)[None, :]
        d, idx = self.world.obstacle_clearance(c, y, h)
        dd = self.world.domain_clearance(c, y, h)
        if dd[0] < d[0]:
            return float(dd[0]), "the domain's boundary"
        if not self.world.obstacles:
            return math.inf, "nothing"
        return float(d[0]), f"obstacle {self.world.obstacles[int(idx[0])].name!r}"

    def box_clear(self, pose: BoxPose) -> bool:
        """Whether the box at ``pose`` keeps ``need`` m from obstacles and the domain."""
        return self.box_clearance(pose)[0] >= self.need

    # -- swept boxes ------------------------------------------------------------------------

    def swept_clear(self, a: BoxPose, b: BoxPose) -> bool:
        """Whether the box keeps ``need`` m from obstacles and the domain while it moves a -> b.

        The box's features are interpolated linearly in the phase's progress s in [0, 1], as the
        evaluator does (the profile changes when, not where).  A translation's swept region is
        the convex hull of its two boxes, tested exactly (in 3-D over the whole altitude span:
        exact at constant altitude, conservative on a slope); anything else is proven between
        samples with the Lipschitz bound |d corner / ds| <= |dc| + |dpsi| r_max + |dS * L / 2|.
        Only the obstacles near the swept region are looked at.
        """
        need = self.need
        ca, cb = np.asarray(a.center, dtype=float), np.asarray(b.center, dtype=float)
        Sa, Sb = np.asarray(a.scale, dtype=float), np.asarray(b.scale, dtype=float)
        dpsi = b.yaw_rad - a.yaw_rad
        ha, hb = Sa * self.half0, Sb * self.half0
        r = max(float(np.linalg.norm(ha[:2])), float(np.linalg.norm(hb[:2])))
        lo = np.minimum(ca[:2], cb[:2]) - r - need
        hi = np.maximum(ca[:2], cb[:2]) + r + need
        near = (
            (self.bounds[:, 0] <= hi[0])
            & (self.bounds[:, 2] >= lo[0])
            & (self.bounds[:, 1] <= hi[1])
            & (self.bounds[:, 3] >= lo[1])
        )
        z_lo = z_hi = None
        if self.dim == 3:
            z_lo = min(ca[2] - ha[2], cb[2] - hb[2])
            z_hi = max(ca[2] + ha[2], cb[2] + hb[2])
            near &= (self.zr[:, 0] < z_hi + need) & (self.zr[:, 1] > z_lo - need)
        idx = np.flatnonzero(near)
        dom = self.world.domain
        if dpsi == 0.0:
            return self._swept_clear_no_turn(a, b, idx)
        world = World(self.dim, tuple(self.world.obstacles[i] for i in idx), dom)

        def clearance(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            c = ca[None, :] + s[:, None] * (cb - ca)[None, :]
            yaw = a.yaw_rad + s * dpsi
            half = (Sa[None, :] + s[:, None] * (Sb - Sa)[None, :]) * self.half0[None, :]
            d, _ = world.obstacle_clearance(c, yaw, half)
            d = np.minimum(d, world.domain_clearance(c, yaw, half))
            return d - need, np.zeros(len(s), dtype=int)

        r_max = max(float(np.linalg.norm(ha)), float(np.linalg.norm(hb)))
        lip = float(np.linalg.norm(cb - ca)) + abs(dpsi) * r_max + float(np.linalg.norm(hb - ha))
        return prove_bound(clearance, 0.0, 1.0, max(lip, 1e-12), 0.0, upper=False).status == "ok"

    def _swept_clear_no_turn(self, a: BoxPose, b: BoxPose, idx: np.ndarray) -> bool:
        """swept_clear for a phase without a turn, among the obstacles idx.

        Every bound of the box (x, y in its own axes, and z) is linear in the progress s, so
        the region swept over any s-interval is the projection of a convex set: the convex hull
        of the boxes at the interval's ends.  Each obstacle is tested against the hull over the
        s-interval where the box's altitude span comes within ``need`` of its z range (all of
        [0, 1] in 2-D), with the smallest vertical gap in that interval combined: exact in 2-D
        and at constant altitude, conservative only on a slope.
        """
        need = self.need
        ca, cb = np.asarray(a.center, dtype=float), np.asarray(b.center, dtype=float)
        ha = np.asarray(a.scale, dtype=float) * self.half0
        hb = np.asarray(b.scale, dtype=float) * self.half0
        yaw = a.yaw_rad
        n = len(idx)
        s0, s1 = np.zeros(n), np.ones(n)
        gap = np.zeros(n)
        if self.dim == 3 and n:
            bot = np.array([ca[2] - ha[2], cb[2] - hb[2]])  # at s = 0 and s = 1
            top = np.array([ca[2] + ha[2], cb[2] + hb[2]])
            o0, o1 = self.zr[idx, 0], self.zr[idx, 1]
            # threatened where top(s) > o0 - need and bot(s) < o1 + need: two half-lines in s
            s0, s1 = _interval_where_below(bot, o1 + need, s0, s1)
            s0, s1 = _interval_where_below(-top, -(o0 - need), s0, s1)
            live = s0 <= s1

            def g(s: np.ndarray) -> np.ndarray:
                b_s = bot[0] + s * (bot[1] - bot[0])
                t_s = top[0] + s * (top[1] - top[0])
                return np.maximum(o0 - t_s, b_s - o1)

            # g is convex in s: its least value on [s0, s1] is at an end or where its two
            # pieces cross
            dz = (bot[1] - bot[0]) + (top[1] - top[0])
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = np.where(dz != 0.0, (o0 + o1 - bot[0] - top[0]) / dz, s0)
            sx = np.clip(sx, s0, np.maximum(s0, s1))
            gap = np.maximum(0.0, np.minimum(np.minimum(g(s0), g(np.maximum(s0, s1))), g(sx)))
            idx, s0, s1, gap = idx[live], s0[live], s1[live], gap[live]
        if len(idx):
            c0 = ca[None, :2] + s0[:, None] * (cb - ca)[None, :2]
            c1 = ca[None, :2] + s1[:, None] * (cb - ca)[None, :2]
            h0 = ha[None, :] + s0[:, None] * (hb - ha)[None, :]
            h1 = ha[None, :] + s1[:, None] * (hb - ha)[None, :]
            yaws = np.full(len(idx), yaw)
            corners = np.concatenate(
                [box_corners_xy(c0, yaws, h0), box_corners_xy(c1, yaws, h1)], axis=1
            )
            hulls = shapely.convex_hull(shapely.multipoints(corners))
            d = shapely.distance(hulls, np.array(self.polys, dtype=object)[idx])
            if not bool(np.all(np.hypot(d, gap) >= need)):
                return False
        dom = self.world.domain
        if dom is None:
            return True
        hull = MultiPoint(
            np.concatenate([_box_points(ha, yaw) + ca[:2], _box_points(hb, yaw) + cb[:2]])
        ).convex_hull
        if not (dom.polygon.contains(hull) and dom.polygon.exterior.distance(hull) >= need):
            return False
        if self.dim == 3 and dom.z_range is not None:
            lo = min(ca[2] - ha[2], cb[2] - hb[2])
            hi = max(ca[2] + ha[2], cb[2] + hb[2])
            return lo - dom.z_range[0] >= need and dom.z_range[1] - hi >= need
        return True


def _interval_where_below(
    f: np.ndarray, limit: np.ndarray, s0: np.ndarray, s1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Narrow [s0, s1] (shape (n,)) to where the linear f(s) = f[0] + s (f[1] - f[0]) is below
    limit (shape (n,)); an empty result has s0 > s1."""
    df = f[1] - f[0]
    if df == 0.0:
        empty = f[0] >= limit
        return np.where(empty, 1.0, s0), np.where(empty, 0.0, s1)
    s_eq = (limit - f[0]) / df
    if df > 0:
        return s0, np.minimum(s1, np.nextafter(s_eq, -np.inf))
    return np.maximum(s0, np.nextafter(s_eq, np.inf)), s1


def contraction_limits(scenario: Scenario) -> tuple[float, float]:
    """(s_lo, s_hi): the per-axis scale range the separation limits allow, 1."""
    lim = scenario.limits
    st = scenario.stats
    s_lo = 1e-3
    if st.closest_pair is not None:
        s_lo = (lim.min_separation_m + 2 * lim.tracking_error_m) / st.min_spacing_m * 1.001
    s_hi = math.inf
    if lim.max_separation_m is not None and st.diameter_m > 0:
        s_hi = (lim.max_separation_m - 2 * lim.tracking_error_m) / st.diameter_m / 1.001
    return s_lo, s_hi


def _candidate_scales(scenario: Scenario, s_lo: float, s_hi: float) -> list[tuple[float, ...]]:
    dim = scenario.dim
    top = min(1.0, s_hi)
    scales: list[tuple[float, ...]] = []
    if scenario.goal.size is not None:
        scales.append(tuple((scenario.goal.size / scenario.start.size).tolist()))
    f = top
    while f > s_lo:
        scales.append((f,) * dim)
        f *= 0.7
    scales.append((max(s_lo, 1e-3),) * dim)
    lo = max(s_lo, 1e-3)
    for k in range(dim):
        sq = [top] * dim
        sq[k] = lo
        scales.append(tuple(sq))
    if dim == 3:
        scales.append((lo, lo, top))
    scales = [s for s in dict.fromkeys(scales) if min(s) >= s_lo * 0.999 and max(s) <= s_hi]
    scales.sort(key=lambda s: sum(abs(math.log(x)) for x in s))
    return scales


def _candidate_yaws(scenario: Scenario) -> list[float]:
    psi0 = scenario.initial_pose.yaw_rad
    yaws = [psi0]
    if scenario.goal.yaw_rad is not None:
        yaws.append(scenario.goal.yaw_rad)
    angles = []
    for ob in scenario.world.obstacles:
        v = np.asarray(ob.polygon.exterior.coords)
        d = np.diff(v, axis=0)
        angles.extend(np.arctan2(d[:, 1], d[:, 0]).tolist())
    for a in angles:
        for base in (a, a + math.pi / 2):
            # the box looks the same after half a turn: take the representative nearest psi0
            yaws.append(psi0 + math.remainder(base - psi0, math.pi))
    uniq: list[float] = []
    for y in yaws:
        if all(abs(math.remainder(y - u, math.pi)) > math.radians(2.0) for u in uniq):
            uniq.append(y)
    return uniq[:2] + sorted(uniq[2:], key=lambda y: abs(y - psi0))[:6]


def _candidate_shapes(scenario: Scenario, s_lo: float, s_hi: float) -> list[Shape]:
    """Travelling shapes to try one at a time; a chained start tries the shape the fleet is in
    first (a fleet already contracted may keep that shape)."""
    scales = _candidate_scales(scenario, s_lo, s_hi)
    shapes = [Shape(s, y) for y in _candidate_yaws(scenario) for s in scales]
    if scenario.initial_pose != scenario.reference_pose:
        start = _start_shape(scenario)
        shapes = [start, *(s for s in shapes if s != start)]
    return shapes


def _footprint(scenario: Scenario, shape: Shape) -> tuple:
    """A key equal for shapes whose boxes cover the same space (a square box and the same box
    turned by a quarter turn): they have the same configuration space and the same paths."""
    half = np.asarray(shape.scale) * np.asarray(scenario.start.size, dtype=float) / 2.0
    corners = np.round(_box_points(half, shape.yaw_rad), 9) + 0.0  # + 0.0: no negative zero
    return (frozenset(map(tuple, corners.tolist())), round(float(half[-1]), 9))


def _distinct_boxes(scenario: Scenario, shapes: list[Shape]) -> list[Shape]:
    """shapes without those whose box covers the same space as an earlier one."""
    seen: set = set()
    out = []
    for s in shapes:
        key = _footprint(scenario, s)
        if key not in seen:
            seen.add(key)
            out.append(s)
    return out


def _mixed_shapes(scenario: Scenario, s_lo: float, s_hi: float) -> list[Shape]:
    """The layers of the search with shape changes: the start's shape, the goal's, and at every
    candidate yaw the most contracted isotropic shape and the one-axis squashes."""
    scales = _candidate_scales(scenario, s_lo, s_hi)
    start = _start_shape(scenario)
    out = [start]
    if scenario.goal.size is not None or scenario.goal.yaw_rad is not None:
        out.append(_goal_shape(scenario, start))
    lo = max(s_lo, 1e-3)
    tight = [s for s in scales if min(s) <= lo * 1.0001]
    for y in _candidate_yaws(scenario):
        out += [Shape(s, y) for s in tight]
    return _distinct_boxes(scenario, out)


def _goal_shape(scenario: Scenario, last: Shape) -> Shape:
    scale = (
        tuple((scenario.goal.size / scenario.start.size).tolist())
        if scenario.goal.size is not None
        else last.scale
    )
    yaw = scenario.goal.yaw_rad if scenario.goal.yaw_rad is not None else last.yaw_rad
    return Shape(scale, yaw)


def _levels(scenario: Scenario, half_z: float, grow: float) -> list[float | None]:
    if scenario.dim == 2:
        return [None]
    zs = {float(scenario.initial_pose.center[2]), float(scenario.goal.center[2])}
    bounds = sorted({z for ob in scenario.world.obstacles if ob.z_range for z in ob.z_range})
    dom = scenario.world.domain
    if dom is not None and dom.z_range is not None:
        bounds = sorted({*bounds, *dom.z_range})
    for lo, hi in itertools.pairwise(bounds):
        if hi - lo >= 2 * (half_z + grow):
            zs.add(0.5 * (lo + hi))
    out: list[float | None] = [*sorted(zs)]
    return out


def _span(z0: float | None, z1: float | None) -> tuple[float, float] | None:
    """The altitude span (z0, z1), m, of a vertical move; None in 2-D."""
    return None if z0 is None or z1 is None else (z0, z1)


@dataclass(frozen=True)
class _Waypoint:
    """A node of a found path: which layer (shape) and where the box's centre is."""

    layer: int
    center: np.ndarray = field(compare=False)
    """m, shape (dim,)."""


def _search(
    space: _Space, shapes: Sequence[Shape], expired: Callable[[], bool] = lambda: False
) -> list[_Waypoint] | None:
    """Shortest path of the box's centre through the layers of ``shapes`` (one layer: one
    travelling shape; several: the box may change shape where :meth:`_Space.morph_region`
    allows).  Returns the waypoints from start to goal, or None.  Raises _BudgetSpentError when
    expired() says so."""
    sc = space.sc
    dim = sc.dim
    L = len(shapes)
    half_z = min(float(s.scale[2]) * space.half0[2] for s in shapes) if dim == 3 else 0.0
    zs = _levels(sc, half_z, space.grow)
    start_pose = sc.initial_pose  # where the fleet is: the reference box for a first mission
    start_box = _start_shape(sc)
    start_xy = np.asarray(start_pose.center[:2], dtype=float)
    goal_xy = np.asarray(sc.goal.center[:2], dtype=float)
    i_start = zs.index(None if dim == 2 else float(start_pose.center[2]))
    i_goal = zs.index(None if dim == 2 else float(sc.goal.center[2]))
    free = [[space.free(s, None if z is None else (z, z)) for z in zs] for s in shapes]

    def covers(f: _Free, p: np.ndarray) -> bool:
        return not f.empty and bool(f.test.covers(Point(p)))

    starts = [ly for ly in range(L) if covers(free[ly][i_start], start_xy)]
    # a chained start may rest closer to an obstacle than the configuration space's margin
    # (a stop on a shortcut leg keeps only the swept-box margin): its box, checked exactly, is
    # joined to the vertices it can translate to in a clear straight line
    loose = [
        ly
        for ly in range(L)
        if ly not in starts
        and not free[ly][i_start].empty
        and space.box_clear(BoxPose(start_pose.center, shapes[ly].yaw_rad, shapes[ly].scale))
    ]
    goals = [ly for ly in range(L) if covers(free[ly][i_goal], goal_xy)]
    if L > 1:
        # with several layers, enter only those the start box can deform into in place (or
        # the start's own shape); one layer keeps the deformation to the first leg's shortcut
        def enter(ly: int) -> bool:
            return shapes[ly] == start_box or space.swept_clear(
                start_pose, BoxPose(start_pose.center, shapes[ly].yaw_rad, shapes[ly].scale)
            )

        starts = [ly for ly in starts if enter(ly)]
        loose = [ly for ly in loose if enter(ly)]
    if not (starts or loose) or not goals:
        return None
    reflex = [[_reflex(f.region) for f in row] for row in free]
    pts: list[list[list[np.ndarray]]] = [[list(r[0]) for r in row] for row in reflex]
    for ly in starts:
        pts[ly][i_start].append(start_xy)
    for ly in goals:
        pts[ly][i_goal].append(goal_xy)
    # vertical moves: wherever the move is free at every altitude in between
    vertical: list[tuple[int, int, np.ndarray]] = []  # (layer, level, point): level -> level+1
    for ly, s in enumerate(shapes):
        for k in range(len(zs) - 1):
            if free[ly][k].empty or free[ly][k + 1].empty:
                continue
            trans = space.free(s, _span(zs[k], zs[k + 1]))
            if trans.empty:
                continue
            cand = _unique(
                pts[ly][k]
                + pts[ly][k + 1]
                + list(reflex_vertices(trans.region))
                + list(_inner_points(trans.region))
            )
            ok = shapely.covers(trans.test, shapely.points(cand))
            for p in cand[ok]:
                vertical.append((ly, k, p))
            pts[ly][k] += list(cand[ok])
            pts[ly][k + 1] += list(cand[ok])
    # shape changes in place: where the change is free
    morphs: list[tuple[int, int, int, np.ndarray]] = []  # (layer a, layer b, level, point)
    ends = [
        [q for q, i in ((start_xy, i_start), (goal_xy, i_goal)) if i == k] for k in range(len(zs))
    ]
    base = [[_unique(row) for row in layer] for layer in pts]  # before any shape change
    rich = L * sum(len(row) for layer in base for row in layer) <= _MORPH_SPOTS
    for a, b in itertools.combinations(range(L), 2):
        for k, z in enumerate(zs):
            if free[a][k].empty or free[b][k].empty:
                continue
            reg = space.morph_region(shapes[a], shapes[b], z)
            if reg.empty:
                continue
            # one spot per clear region (and the start and goal) connects the layers; the
            # layers' own vertices add better spots, unless they would make the layers' point
            # sets (each layer gets its partners' spots) too large to search
            spots = [*base[a][k], *base[b][k]] if rich else ends[k]
            cand = _unique([*spots, *_inner_points(reg.region)])
            ok = shapely.covers(reg.test, shapely.points(cand))
            for p in cand[ok]:
                morphs.append((a, b, k, p))
            pts[a][k] += list(cand[ok])
            pts[b][k] += list(cand[ok])
    index: dict[tuple[int, int, float, float], int] = {}
    nodes: list[tuple[int, int, np.ndarray]] = []

    def node(ly: int, k: int, p: np.ndarray) -> int:
        key = (ly, k, *_key(p))
        if key not in index:
            index[key] = len(nodes)
            nodes.append((ly, k, np.asarray(p, dtype=float)))
        return index[key]

    rows: list[int] = []
    cols: list[int] = []
    wts: list[float] = []
    for ly in range(L):
        for k in range(len(zs)):
            if free[ly][k].empty or not pts[ly][k]:
                continue
            p = _unique(pts[ly][k])
            ids = [node(ly, k, q) for q in p]
            v, pv, nv = reflex[ly][k]
            around = {_key(q): m for m, q in enumerate(v)}
            at = np.array([around.get(_key(q), -1) for q in p])
            nan = np.full((len(p), 2), np.nan)
            prev = np.where((at >= 0)[:, None], pv[np.maximum(at, 0)] if len(v) else nan, nan)
            nxt = np.where((at >= 0)[:, None], nv[np.maximum(at, 0)] if len(v) else nan, nan)
            i, j, w = _visible_pairs(free[ly][k].test, p, prev, nxt, expired)
            rows += [ids[x] for x in i]
            cols += [ids[y] for y in j]
            wts += w.tolist()
    for ly, k, p in vertical:
        rows.append(node(ly, k, p))
        cols.append(node(ly, k + 1, p))
        wts.append(abs(float(zs[k + 1] or 0.0) - float(zs[k] or 0.0)))  # 3-D only
    for a, b, k, p in morphs:
        rows.append(node(a, k, p))
        cols.append(node(b, k, p))
        wts.append(space.morph_cost(shapes[a], shapes[b]))
    for ly in loose:  # the start joined to what it reaches in a clear translation
        s = shapes[ly]
        here = BoxPose(start_pose.center, s.yaw_rad, s.scale)
        targets = [i for i, (ly2, k, _) in enumerate(nodes) if ly2 == ly and k == i_start]
        entry = node(ly, i_start, start_xy)
        for idx in targets:
            q = nodes[idx][2]
            there = BoxPose((*q.tolist(), *start_pose.center[2:]), s.yaw_rad, s.scale)
            if space.swept_clear(here, there):
                rows.append(entry)
                cols.append(idx)
                wts.append(float(np.linalg.norm(q - start_xy)))
    source, sink = len(nodes), len(nodes) + 1
    for ly in [*starts, *loose]:
        rows.append(source)
        cols.append(node(ly, i_start, start_xy))
        wts.append(space.morph_cost(start_box, shapes[ly]))
    for ly in goals:
        rows.append(node(ly, i_goal, goal_xy))
        cols.append(sink)
        wts.append(space.morph_cost(shapes[ly], _goal_shape(sc, shapes[ly])))
    n = len(nodes) + 2
    g = csr_matrix((np.maximum(np.array(wts), 1e-12), (rows, cols)), shape=(n, n))
    dist, pred = dijkstra(g, directed=False, indices=source, return_predecessors=True)
    if not math.isfinite(dist[sink]):
        return None
    path = [int(pred[sink])]
    while int(pred[path[-1]]) != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    out = []
    for idx in path:
        ly, k, p = nodes[idx]
        out.append(_Waypoint(ly, np.array([*p] if dim == 2 else [*p, zs[k]], dtype=float)))
    return out


def _poses_for(scenario: Scenario, shapes: Sequence[Shape], path: list[_Waypoint]) -> list[BoxPose]:
    start = scenario.initial_pose
    g = _goal_shape(scenario, shapes[path[-1].layer])
    goal = BoxPose(tuple(scenario.goal.center.tolist()), g.yaw_rad, g.scale)
    mids = [
        BoxPose(tuple(w.center.tolist()), shapes[w.layer].yaw_rad, shapes[w.layer].scale)
        for w in path[1:-1]
    ]
    if len(path) >= 2 and path[0].layer != path[1].layer:
        # the path changes shape at the start: go through the first layer's shape in place
        s = shapes[path[0].layer]
        mids.insert(0, BoxPose(start.center, s.yaw_rad, s.scale))
    if len(path) >= 2 and path[-1].layer != path[-2].layer:
        s = shapes[path[-1].layer]
        mids.append(BoxPose(goal.center, s.yaw_rad, s.scale))
    return [start, *mids, goal]


def _shortcuts(
    space: _Space, poses: list[BoxPose], first: Shape, last: Shape
) -> list[list[BoxPose]]:
    """Fewer phases through the same poses, where the swept box stays clear: the greedy join
    (as far ahead as clear, from the start) and the join of least estimated time (a shortest
    path over all clear joins, a phase costing the square root of its largest corner move, as a
    minimum-time phase does); one or two distinct routes, none if even the original legs (with
    the deformations at the ends) cannot be made safe."""
    # the deforming first and last legs may need the deformation done in place
    seq = list(poses)
    if not space.swept_clear(seq[0], seq[1]):
        inplace = BoxPose(seq[0].center, first.yaw_rad, first.scale)
        if not space.swept_clear(seq[0], inplace):
            return []
        seq.insert(1, inplace)
    if not space.swept_clear(seq[-2], seq[-1]):
        inplace = BoxPose(seq[-1].center, last.yaw_rad, last.scale)
        if not space.swept_clear(inplace, seq[-1]):
            return []
        seq.insert(len(seq) - 1, inplace)
    seq = [p for k, p in enumerate(seq) if k == 0 or p != seq[k - 1]]  # no empty phases
    return _joins(space, seq)


def _joins(space: _Space, seq: list[BoxPose]) -> list[list[BoxPose]]:
    """The greedy join of seq's poses and the join of least estimated time (see
    :func:`_shortcuts`); none when some leg of seq itself is not clear."""
    clear_cache: dict[tuple[int, int], bool] = {}
    n = len(seq)

    def clear(i: int, j: int) -> bool:
        if (i, j) not in clear_cache:
            clear_cache[(i, j)] = space.swept_clear(seq[i], seq[j])
        return clear_cache[(i, j)]

    greedy = [0]
    i = 0
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not clear(i, j):
            j -= 1
        if j == i + 1 and not clear(i, j):
            return []
        greedy.append(j)
        i = j
    corners = [_pose_corners(space, p) for p in seq]
    cost = [math.inf] * n
    prev = [-1] * n
    cost[0] = 0.0
    for j in range(1, n):
        for i in range(j):
            if cost[i] == math.inf or not clear(i, j):
                continue
            c = cost[i] + math.sqrt(float(np.max(np.linalg.norm(corners[j] - corners[i], axis=1))))
            if c < cost[j] - 1e-12:
                cost[j], prev[j] = c, i
    quick = [n - 1]
    while quick[-1] != 0:
        quick.append(prev[quick[-1]])
    quick.reverse()
    routes = [[seq[k] for k in greedy]]
    if quick != greedy:
        routes.append([seq[k] for k in quick])
    return routes


def _pose_corners(space: _Space, pose: BoxPose) -> np.ndarray:
    """The box's corners at a pose, m, shape (4, 2) in 2-D, (8, 3) in 3-D."""
    half = np.asarray(pose.scale) * space.half0
    xy = _box_points(half, pose.yaw_rad) + np.asarray(pose.center[:2])
    if space.dim == 2:
        return xy
    z = pose.center[2]
    return np.concatenate(
        [
            np.column_stack([xy, np.full(4, z - half[2])]),
            np.column_stack([xy, np.full(4, z + half[2])]),
        ]
    )


def _route_shapes(shapes: Sequence[Shape], path: list[_Waypoint]) -> tuple[Shape, ...]:
    out: list[Shape] = []
    for w in path:
        if not out or out[-1] != shapes[w.layer]:
            out.append(shapes[w.layer])
    return tuple(out)


def plan_route(
    scenario: Scenario,
    *,
    max_candidates: int = MAX_CANDIDATES,
    expired: Callable[[], bool] = lambda: False,
    extra_margin_m: float = 0.0,
) -> RouteResult:
    """Search a route for a scenario without one (module doc).

    max_candidates: shapes tried one at a time at most; expired: called between candidates,
    True stops the search (the CLI and server pass a wall-clock budget here; the math reads no
    clock); extra_margin_m: clearance kept beyond the usual, m (room for a blend to cut the
    route's corners).  Raises NoRouteError with an actionable reason when no route is found.
    """
    s_lo, s_hi = contraction_limits(scenario)
    space = _Space(scenario, extra_margin_m)
    origin = scenario.initial_pose
    g = _goal_shape(scenario, _start_shape(scenario))
    if BoxPose(tuple(scenario.goal.center.tolist()), g.yaw_rad, g.scale) == origin:
        raise ScenarioError(
            Reason(
                "goal",
                f"the fleet is already at the goal (its pose {origin.to_dict()} is the goal "
                "box's): there is no route to plan",
                "give a goal elsewhere, or fly nothing",
            )
        )
    unclear = _start_not_clear(scenario, space)
    if unclear is not None:
        raise NoRouteError(unclear)
    hull_X = _extreme_points(scenario.positions[scenario.stats.hull])
    best: tuple[float, list[BoxPose], tuple[Shape, ...]] | None = None
    tried = found = 0
    ran_out = False

    def consider(shapes: Sequence[Shape], path: list[_Waypoint] | None) -> bool:
        nonlocal best
        if path is None:
            return False
        route_shapes = _route_shapes(shapes, path)
        first, last = shapes[path[0].layer], shapes[path[-1].layer]
        routes = _shortcuts(space, _poses_for(scenario, shapes, path), first, last)
        for poses in routes:
            profiles = [scenario.profile] * (len(poses) - 1)
            if (
                best is not None
                and minimum_time_lower_bound_s(scenario, poses, profiles, hull_X) >= best[0] - 1e-9
            ):
                continue  # a route, but it cannot be faster than the best one
            total = sum(t.min_duration_s for t in phase_timings(scenario, poses, profiles, hull_X))
            if best is None or total < best[0] - 1e-9:
                best = (total, poses, route_shapes)
        return bool(routes)

    paths: dict[tuple, list[_Waypoint] | None] = {}
    for shape in _candidate_shapes(scenario, s_lo, s_hi):
        if tried >= max_candidates or expired():
            ran_out = True
            break
        tried += 1
        key = _footprint(scenario, shape)
        if key not in paths:  # a quarter-turned square box follows the same path
            try:
                paths[key] = _search(space, [shape], expired)
            except _BudgetSpentError:
                ran_out = True
                break
        found += consider([shape], paths[key])
    if best is None and not ran_out and not expired():
        # no single travelling shape works: let the shape change along the route
        layers = _mixed_shapes(scenario, s_lo, s_hi)
        try:
            consider(layers, _search(space, layers, expired))
        except _BudgetSpentError:
            ran_out = True
    if best is None:
        raise NoRouteError(_why_no_route(scenario, s_lo, tried, ran_out))
    total, poses, route_shapes = best
    steps = tuple(
        RouteStep(
            name=f"auto {k}",
            center=np.asarray(p.center),
            scale=np.asarray(p.scale),
            yaw_rad=p.yaw_rad,
            duration_s=None,
            profile=scenario.profile,
        )
        for k, p in enumerate(poses[1:])
    )
    tightest = max(
        route_shapes,
        key=lambda s: (
            sum(abs(math.log(x)) for x in s.scale) + abs(s.yaw_rad - scenario.start.yaw_rad)
        ),
    )
    return RouteResult(steps, tightest, total, tried, found, route_shapes)


def _extreme_points(H: np.ndarray) -> np.ndarray:
    """The extreme points of hull points H (m, shape (H, dim)), for ranking candidates: a grid's
    hull keeps the points along its edges (the certificate wants a superset), but a convex
    function's maximum over them is reached at the corners, so the ranking is the same."""
    try:
        return H[ConvexHull(H).vertices]
    except (QhullError, ValueError):  # flat: keep them all
        return H


def planning_margin(scenario: Scenario) -> float:
    """Clearance the planner keeps beyond the certificate's inflation, m: 2 % of the start box's
    smallest edge, between 5 mm and 10 cm (so the certificate has room to prove)."""
    return float(np.clip(0.02 * np.min(scenario.start.size), 0.005, 0.1))


def _frame(scenario: Scenario) -> Polygon:
    origin = scenario.initial_pose
    pts = [np.asarray(origin.center[:2], dtype=float), scenario.goal.center[:2]]
    for ob in scenario.world.obstacles:
        b = ob.polygon.bounds
        pts += [np.array(b[:2]), np.array(b[2:])]
    pts_a = np.array(pts)
    lo, hi = pts_a.min(axis=0), pts_a.max(axis=0)
    reach = float(np.max(scenario.start.size)) * max(1.0, *origin.scale)  # the start box's size
    pad = float(np.max(hi - lo)) + 2 * reach + 1.0
    return box(lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)


def _passage_levels(scenario: Scenario) -> list[float | None]:
    """Altitudes, m, at which a flat disc may travel: the start's, the goal's and the middle of
    every gap between obstacle heights inside the domain's z range (None in 2-D)."""
    if scenario.dim == 2:
        return [None]
    w = scenario.world
    bounds = {z for ob in w.obstacles if ob.z_range for z in ob.z_range}
    z_lo, z_hi = -_BIG, _BIG
    if w.domain is not None and w.domain.z_range is not None:
        z_lo, z_hi = w.domain.z_range
        bounds |= {z_lo, z_hi}
    zs = {float(scenario.initial_pose.center[2]), float(scenario.goal.center[2])}
    zs |= {0.5 * (a + b) for a, b in itertools.pairwise(sorted(bounds)) if z_lo <= a < b <= z_hi}
    out: list[float | None] = [*sorted(zs)]
    return out


def narrowest_passage_m(scenario: Scenario) -> float:
    """Width, m, of the narrowest passage on the widest way from start to goal: twice the
    largest radius of a disc that can travel from one to the other (in 3-D a flat disc that may
    also change altitude wherever that is clear, so a window above or below counts)."""
    w = scenario.world
    origin = scenario.initial_pose.center
    start, goal = Point(origin[:2]), Point(scenario.goal.center[:2])
    region = w.domain.polygon if w.domain is not None else _frame(scenario)
    zs = _passage_levels(scenario)

    def within(ob: Prism, z0: float | None, z1: float | None) -> bool:
        return (
            ob.z_range is None
            or z0 is None
            or z1 is None
            or (ob.z_range[0] <= z1 and z0 <= ob.z_range[1])
        )

    unions: dict[tuple[int, ...], object] = {}

    def blocking(z0: float | None, z1: float | None):
        """The union of the obstacles met between altitudes z0 and z1 (one per set, cached)."""
        key = tuple(i for i, ob in enumerate(w.obstacles) if within(ob, z0, z1))
        if key not in unions:
            unions[key] = unary_union([w.obstacles[i].polygon for i in key]) if key else None
        return unions[key]

    level_obs = [blocking(z, z) for z in zs]
    trans_obs = [blocking(z0, z1) for z0, z1 in itertools.pairwise(zs)]
    i_start = zs.index(None if scenario.dim == 2 else float(origin[2]))
    i_goal = zs.index(None if scenario.dim == 2 else float(scenario.goal.center[2]))

    def free_parts(obs, r: float) -> list[Polygon]:
        free = region.buffer(-r) if w.domain is not None else region
        if obs is not None:
            free = free.difference(obs.buffer(r))
        return [p for p in (free.geoms if hasattr(free, "geoms") else [free]) if not p.is_empty]

    def connected(r: float) -> bool:
        memo: dict[int, list[Polygon]] = {}

        def parts_of(obs) -> list[Polygon]:  # levels and climbs often meet the same obstacles
            if id(obs) not in memo:
                memo[id(obs)] = free_parts(obs, r)
            return memo[id(obs)]

        parts = [parts_of(obs) for obs in level_obs]
        keys = [(k, j) for k in range(len(zs)) for j in range(len(parts[k]))]
        ids = {key: n for n, key in enumerate(keys)}
        root = list(range(len(ids)))

        def find(x: int) -> int:
            while root[x] != x:
                root[x] = root[root[x]]
                x = root[x]
            return x

        for k, obs in enumerate(trans_obs):  # a climb from level k to k + 1 where it is clear
            for tp in parts_of(obs):
                q = tp.point_on_surface()
                here = [j for j, p in enumerate(parts[k]) if p.covers(q)]
                there = [j for j, p in enumerate(parts[k + 1]) if p.covers(q)]
                if here and there:
                    root[find(ids[(k, here[0])])] = find(ids[(k + 1, there[0])])
        s = [j for j, p in enumerate(parts[i_start]) if p.covers(start)]
        g = [j for j, p in enumerate(parts[i_goal]) if p.covers(goal)]
        return bool(s and g) and find(ids[(i_start, s[0])]) == find(ids[(i_goal, g[0])])

    def clearance(p: Point, obs) -> float:
        d = [region.exterior.distance(p)] if w.domain is not None else []
        if obs is not None:
            d.append(obs.distance(p))
        return min(d) if d else _BIG

    hi = min(clearance(start, level_obs[i_start]), clearance(goal, level_obs[i_goal]))
    if connected(hi):
        return 2 * hi
    if not connected(_EPS_M):
        return 0.0  # shut: no bisection needed
    lo = 0.0
    for _ in range(32):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if connected(mid) else (lo, mid)
    return 2 * lo


def _start_not_clear(scenario: Scenario, space: _Space) -> Reason | None:
    """Why the route cannot start where the fleet is, or None: its box (at the initial pose)
    must keep the swept-box margin (radius + tracking budget + half the planning margin) from
    every obstacle and inside the domain, as every leg the planner returns does."""
    d, what = space.box_clearance(scenario.initial_pose)
    if d >= space.need:
        return None
    chained = scenario.initial_pose != scenario.reference_pose
    pose = scenario.initial_pose.to_dict() if chained else None
    who = f"the fleet's current pose {pose}" if chained else "the start box"
    return Reason(
        "start.pose" if scenario.chained else "start",
        f"{who} is not clear: its box is {d:.4g} m from {what}, and the route planner keeps "
        f"{space.need:.4g} m (radius + tracking budget + half its planning margin): short by "
        f"{space.need - d:.3g} m",
        f"move {what} away from the fleet, plan from a pose clear of it, or give a route by hand",
    )


def _why_no_route(scenario: Scenario, s_lo: float, tried: int, ran_out: bool) -> Reason:
    width = narrowest_passage_m(scenario)
    need = float(np.min(scenario.start.size[:2])) * s_lo + 2 * scenario.inflation_m
    fix = (
        "widen the passage, move the obstacles, space the agents further apart (so they may "
        "contract more), or lower limits.min_separation_m"
    )
    if width < need:
        msg = (
            f"no safe route: the narrowest passage between start and goal is {width:.3g} m "
            f"wide and the swarm, contracted as far as its spacing allows (scale {s_lo:.3g}), "
            f"needs {need:.3g} m"
        )
    elif ran_out:
        msg = (
            f"the route search stopped after {tried} candidate shapes (its budget) without a "
            f"safe route; the narrowest passage is {width:.3g} m and the contracted swarm "
            f"needs {need:.3g} m"
        )
        fix = "raise the planning budget or give a route by hand"
    else:
        msg = (
            f"no safe route among {tried} candidate shapes (scales and yaws), although the "
            f"narrowest passage ({width:.3g} m) is wider than the contracted swarm "
            f"({need:.3g} m): the way may need a rotation or a deformation the planner does "
            f"not try"
        )
        fix = "give a route by hand (see docs/scenario.md)"
    return Reason("route", msg, fix)
