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
   heights) joined by vertical moves where the transition is free at every altitude in between.
3. **Shortest path.**  A visibility graph over the free space's reflex vertices (plus start and
   goal, on every level), searched with Dijkstra (scipy).
4. **Fewer, faster phases.**  The path's corners become box poses; the first leg also deforms from
   the start box to the candidate shape and the last leg to the goal box.  A greedy shortcut
   then joins poses as far ahead as the swept box stays clear (exact swept-box clearance, proven
   between samples with a Lipschitz bound in the phase's progress), which merges collinear legs
   and lets a phase translate and deform at once where that is safe.
5. **Pick the fastest.**  Each candidate's route is timed with the minimum-time rules; the fastest
   is returned.  Timing depends only on the hull's vertices, so the search does not depend on N.

When no candidate has a route, :class:`NoRouteError` says why: the narrowest passage between start
and goal (the widest disc that can travel from one to the other) against the width the swarm needs
contracted as far as its spacing allows.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from shapely.geometry import MultiPoint, Point, Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

from firmware_sim.motion_map import BoxPose
from service.certificate import prove_bound
from service.errors import Reason, ScenarioError
from service.geometry import Prism, World
from service.route_timing import phase_timings
from service.scenario import RouteStep, Scenario

MAX_CANDIDATES = 48
"""Shapes tried at most (each costs one configuration space per altitude level)."""
_EPS_M = 1e-7
_BIG = 1e6


class NoRouteError(ScenarioError):
    """No safe route exists among the shapes the method allows, or the budget ran out."""


@dataclass(frozen=True)
class Shape:
    """The box's shape while it travels: per-axis scale and yaw."""

    scale: tuple[float, ...]
    """Per-axis stretch relative to the start box, 1."""
    yaw_rad: float
    """Yaw, rad."""


@dataclass(frozen=True)
class RouteResult:
    """What the search found."""

    steps: tuple[RouteStep, ...]
    """The route, as ordinary route steps (durations left to the minimum-time rules)."""
    shape: Shape
    """The travelling shape chosen."""
    min_time_s: float
    """Total of the phases' minimum durations, s."""
    candidates_tried: int
    """Shapes whose configuration space was searched."""
    candidates_with_route: int
    """Of those, how many had a route."""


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


def _relevant(ob: Prism, z_lo: float | None, z_hi: float | None, grow: float) -> bool:
    if ob.z_range is None or z_lo is None or z_hi is None:
        return True
    return z_hi + grow > ob.z_range[0] and z_lo - grow < ob.z_range[1]


def free_space(
    world: World,
    half: np.ndarray,
    yaw: float,
    grow: float,
    z_span: tuple[float, float] | None,
    frame: Polygon,
) -> Polygon:
    """Centres where a box of half sizes ``half`` (m) and yaw (rad) keeps ``grow`` m clear.

    z_span: in 3-D, the lowest and highest altitude of the box's centre on this level (or across a
    vertical move), m; None in 2-D.  frame: a polygon bounding the search without a domain.
    Returns a (Multi)Polygon, possibly empty.
    """
    pts = _box_points(half, yaw)
    z_lo = z_hi = None
    if z_span is not None:
        z_lo, z_hi = z_span[0] - half[2], z_span[1] + half[2]
    blocked = [
        _minkowski(ob.polygon, pts)
        for ob in world.obstacles
        if _relevant(ob, z_lo, z_hi, grow)
    ]
    region = frame
    if world.domain is not None:
        dom = world.domain
        if dom.z_range is not None and z_lo is not None and z_hi is not None and (
            z_lo - grow < dom.z_range[0] or z_hi + grow > dom.z_range[1]
        ):
            return Polygon()
        region = dom.polygon
        minx, miny, maxx, maxy = dom.polygon.bounds
        span = max(maxx - minx, maxy - miny)
        band = box(minx - span, miny - span, maxx + span, maxy + span).difference(dom.polygon)
        blocked.append(_minkowski_multi(band, pts))
    if not blocked:
        return region
    grown = unary_union(blocked).buffer(grow, join_style="mitre", mitre_limit=10.0)
    return region.difference(grown)


def _minkowski_multi(geom, pts: np.ndarray):
    polys = geom.geoms if hasattr(geom, "geoms") else [geom]
    out = []
    for p in polys:
        for tri in shapely.constrained_delaunay_triangles(p).geoms:
            v = np.asarray(tri.exterior.coords)[:-1]
            out.append(MultiPoint((v[:, None, :] + pts[None, :, :]).reshape(-1, 2)).convex_hull)
    return unary_union(out)


def reflex_vertices(region) -> np.ndarray:
    """Vertices of a free region where a shortest path may bend: shape (K, 2), m."""
    polys = region.geoms if hasattr(region, "geoms") else [region]
    out = []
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
            out.append(v[cross < 0])
    return np.concatenate(out) if out else np.zeros((0, 2))


def _visible_pairs(region_test, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (i, j) of pts (K, 2) whose segment stays in region_test; with their lengths."""
    K = len(pts)
    if K < 2:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    i, j = np.triu_indices(K, 1)
    segs = np.stack([pts[i], pts[j]], axis=1)
    ok = shapely.covers(region_test, shapely.linestrings(segs))
    return i[ok], j[ok], np.linalg.norm(pts[i[ok]] - pts[j[ok]], axis=1)


def swept_clear(
    world: World, start_size: np.ndarray, a: BoxPose, b: BoxPose, need_m: float
) -> bool:
    """Whether the box keeps ``need_m`` m from obstacles and the domain while it moves a -> b.

    The box's features are interpolated linearly in the phase's progress s in [0, 1], as the
    evaluator does (the profile changes when, not where).  Proven between samples with the
    Lipschitz bound |d corner / ds| <= |dc| + |dpsi| r_max + |dS * L / 2|.
    """
    half0 = np.asarray(start_size) / 2.0
    ca, cb = np.asarray(a.center), np.asarray(b.center)
    Sa, Sb = np.asarray(a.scale), np.asarray(b.scale)
    dpsi = b.yaw_rad - a.yaw_rad

    def clearance(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = ca[None, :] + s[:, None] * (cb - ca)[None, :]
        yaw = a.yaw_rad + s * dpsi
        half = (Sa[None, :] + s[:, None] * (Sb - Sa)[None, :]) * half0[None, :]
        d, _ = world.obstacle_clearance(c, yaw, half)
        d = np.minimum(d, world.domain_clearance(c, yaw, half))
        return d - need_m, np.zeros(len(s), dtype=int)

    r_max = max(float(np.linalg.norm(Sa * half0)), float(np.linalg.norm(Sb * half0)))
    lip = float(np.linalg.norm(cb - ca)) + abs(dpsi) * r_max + float(np.linalg.norm((Sb - Sa)
                                                                                   * half0))
    return prove_bound(clearance, 0.0, 1.0, max(lip, 1e-12), 0.0, upper=False).status == "ok"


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


def _candidate_shapes(scenario: Scenario, s_lo: float, s_hi: float) -> list[Shape]:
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

    psi0 = scenario.start.yaw_rad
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
    uniq = uniq[:2] + sorted(uniq[2:], key=lambda y: abs(y - psi0))[:6]
    return [Shape(s, y) for y in uniq for s in scales]


def _levels(scenario: Scenario, half_z: float, grow: float) -> list[float | None]:
    if scenario.dim == 2:
        return [None]
    zs = {float(scenario.start.center[2]), float(scenario.goal.center[2])}
    bounds = sorted({z for ob in scenario.world.obstacles if ob.z_range for z in ob.z_range})
    dom = scenario.world.domain
    if dom is not None and dom.z_range is not None:
        bounds = sorted({*bounds, *dom.z_range})
    for lo, hi in itertools.pairwise(bounds):
        if hi - lo >= 2 * (half_z + grow):
            zs.add(0.5 * (lo + hi))
    return sorted(zs)


@dataclass
class _Level:
    z: float | None
    region: object
    test: object
    nodes: list


def _search_shape(
    scenario: Scenario, shape: Shape, grow: float, frame: Polygon
) -> list[np.ndarray] | None:
    """Shortest path of the box's centre for one travelling shape: a list of points, or None."""
    dim = scenario.dim
    half = np.asarray(shape.scale) * scenario.start.size / 2.0
    start_xy = scenario.start.center[:2]
    goal_xy = scenario.goal.center[:2]
    zs = _levels(scenario, float(half[2]) if dim == 3 else 0.0, grow)
    levels = []
    for z in zs:
        region = free_space(scenario.world, half, shape.yaw_rad, grow,
                            None if z is None else (z, z), frame)
        test = region.buffer(_EPS_M) if not region.is_empty else region
        shapely.prepare(test)
        levels.append(_Level(z, region, test, []))
    z_start = None if dim == 2 else float(scenario.start.center[2])
    z_goal = None if dim == 2 else float(scenario.goal.center[2])
    i_start = zs.index(z_start)
    i_goal = zs.index(z_goal)
    if levels[i_start].region.is_empty or levels[i_goal].region.is_empty:
        return None
    if not levels[i_start].test.covers(Point(start_xy)) or not levels[i_goal].test.covers(
        Point(goal_xy)
    ):
        return None
    base = [reflex_vertices(lv.region) for lv in levels]
    pts_per_level: list[list[np.ndarray]] = [list(b) for b in base]
    pts_per_level[i_start].append(np.asarray(start_xy))
    pts_per_level[i_goal].append(np.asarray(goal_xy))
    vertical: list[tuple[int, int, np.ndarray]] = []  # (level, level + 1, point)
    for k in range(len(levels) - 1):
        lo, hi = levels[k], levels[k + 1]
        if lo.region.is_empty or hi.region.is_empty:
            continue
        trans = free_space(scenario.world, half, shape.yaw_rad, grow, (lo.z, hi.z), frame)
        if trans.is_empty:
            continue
        ttest = trans.buffer(_EPS_M)
        shapely.prepare(ttest)
        cand = np.array(pts_per_level[k] + pts_per_level[k + 1] + list(reflex_vertices(trans)))
        ok = shapely.covers(ttest, shapely.points(cand))
        for p in cand[ok]:
            vertical.append((k, k + 1, p))
            pts_per_level[k].append(p)
            pts_per_level[k + 1].append(p)
    index: dict[tuple[int, float, float], int] = {}
    coords: list[tuple[float, float, float]] = []

    def node(k: int, p: np.ndarray) -> int:
        key = (k, round(float(p[0]), 9), round(float(p[1]), 9))
        if key not in index:
            index[key] = len(coords)
            coords.append((float(p[0]), float(p[1]), 0.0 if zs[k] is None else zs[k]))
        return index[key]

    rows, cols, wts = [], [], []
    for k, lv in enumerate(levels):
        if lv.region.is_empty or not pts_per_level[k]:
            continue
        pts = np.unique(np.round(np.array(pts_per_level[k]), 9), axis=0)
        ids = [node(k, p) for p in pts]
        i, j, w = _visible_pairs(lv.test, pts)
        rows += [ids[a] for a in i]
        cols += [ids[b] for b in j]
        wts += w.tolist()
    for k0, k1, p in vertical:
        a, b = node(k0, p), node(k1, p)
        rows.append(a)
        cols.append(b)
        wts.append(abs((zs[k1] or 0.0) - (zs[k0] or 0.0)))
    s_id = node(i_start, np.asarray(start_xy))
    g_id = node(i_goal, np.asarray(goal_xy))
    n = len(coords)
    if s_id == g_id:
        return [np.asarray(scenario.start.center), np.asarray(scenario.goal.center)]
    g = csr_matrix((np.maximum(np.array(wts), 1e-12), (rows, cols)), shape=(n, n))
    dist, pred = dijkstra(g, directed=False, indices=s_id, return_predecessors=True)
    if not math.isfinite(dist[g_id]):
        return None
    path = [g_id]
    while path[-1] != s_id:
        path.append(int(pred[path[-1]]))
    path.reverse()
    out = []
    for idx in path:
        x, y, z = coords[idx]
        out.append(np.array([x, y] if dim == 2 else [x, y, z]))
    out[0] = np.asarray(scenario.start.center, dtype=float)
    out[-1] = np.asarray(scenario.goal.center, dtype=float)
    return out


def _poses_for(scenario: Scenario, shape: Shape, path: list[np.ndarray]) -> list[BoxPose]:
    dim = scenario.dim
    start = BoxPose(tuple(scenario.start.center.tolist()), scenario.start.yaw_rad, (1.0,) * dim)
    goal_scale = (
        tuple((scenario.goal.size / scenario.start.size).tolist())
        if scenario.goal.size is not None
        else shape.scale
    )
    goal_yaw = scenario.goal.yaw_rad if scenario.goal.yaw_rad is not None else shape.yaw_rad
    goal = BoxPose(tuple(scenario.goal.center.tolist()), goal_yaw, goal_scale)
    mids = [BoxPose(tuple(p.tolist()), shape.yaw_rad, shape.scale) for p in path[1:-1]]
    return [start, *mids, goal]


def _shortcut(
    scenario: Scenario, poses: list[BoxPose], shape: Shape, need: float
) -> list[BoxPose] | None:
    """Join poses greedily as far ahead as the swept box stays clear; None if even the
    original legs (with the deformations at the ends) cannot be made safe."""
    w, size = scenario.world, scenario.start.size
    # the deforming first and last legs may need the deformation done in place
    seq = list(poses)
    if not swept_clear(w, size, seq[0], seq[1], need):
        inplace = BoxPose(seq[0].center, shape.yaw_rad, shape.scale)
        if not swept_clear(w, size, seq[0], inplace, need):
            return None
        seq.insert(1, inplace)
    if not swept_clear(w, size, seq[-2], seq[-1], need):
        inplace = BoxPose(seq[-1].center, shape.yaw_rad, shape.scale)
        if not swept_clear(w, size, inplace, seq[-1], need):
            return None
        seq.insert(len(seq) - 1, inplace)
    out = [seq[0]]
    i = 0
    while i < len(seq) - 1:
        j = len(seq) - 1
        while j > i + 1 and not swept_clear(w, size, seq[i], seq[j], need):
            j -= 1
        if j == i + 1 and not swept_clear(w, size, seq[i], seq[j], need):
            return None
        out.append(seq[j])
        i = j
    return out


def plan_route(
    scenario: Scenario,
    *,
    max_candidates: int = MAX_CANDIDATES,
    expired: Callable[[], bool] = lambda: False,
) -> RouteResult:
    """Search a route for a scenario without one (module doc).

    max_candidates: shapes tried at most; expired: called between candidates, True stops the
    search (the CLI and server pass a wall-clock budget here; the math reads no clock).
    Raises NoRouteError with an actionable reason when no route is found.
    """
    s_lo, s_hi = contraction_limits(scenario)
    grow = scenario.inflation_m + planning_margin(scenario)
    need = scenario.inflation_m + 0.5 * planning_margin(scenario)
    frame = _frame(scenario)
    hull_X = scenario.positions[scenario.stats.hull]
    best: tuple[float, list[BoxPose], Shape] | None = None
    tried = found = 0
    ran_out = False
    for shape in _candidate_shapes(scenario, s_lo, s_hi):
        if tried >= max_candidates or expired():
            ran_out = True
            break
        tried += 1
        path = _search_shape(scenario, shape, grow, frame)
        if path is None:
            continue
        poses = _shortcut(scenario, _poses_for(scenario, shape, path), shape, need)
        if poses is None:
            continue
        found += 1
        profiles = [scenario.profile] * (len(poses) - 1)
        total = sum(t.min_duration_s for t in phase_timings(scenario, poses, profiles, hull_X))
        if best is None or total < best[0] - 1e-9:
            best = (total, poses, shape)
    if best is None:
        raise NoRouteError(_why_no_route(scenario, s_lo, tried, ran_out))
    total, poses, shape = best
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
    return RouteResult(steps, shape, total, tried, found)


def planning_margin(scenario: Scenario) -> float:
    """Clearance the planner keeps beyond the certificate's inflation, m: 2 % of the start box's
    smallest edge, between 5 mm and 10 cm (so the certificate has room to prove)."""
    return float(np.clip(0.02 * np.min(scenario.start.size), 0.005, 0.1))


def _frame(scenario: Scenario) -> Polygon:
    pts = [scenario.start.center[:2], scenario.goal.center[:2]]
    for ob in scenario.world.obstacles:
        b = ob.polygon.bounds
        pts += [np.array(b[:2]), np.array(b[2:])]
    pts_a = np.array(pts)
    lo, hi = pts_a.min(axis=0), pts_a.max(axis=0)
    pad = float(np.max(hi - lo)) + 2 * float(np.max(scenario.start.size)) + 1.0
    return box(lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)


def narrowest_passage_m(scenario: Scenario) -> float:
    """Width, m, of the narrowest passage on the widest way from start to goal (at the start's
    altitude in 3-D): twice the largest disc radius that can travel from one to the other."""
    w = scenario.world
    z = None if scenario.dim == 2 else float(scenario.start.center[2])
    obs = [ob.polygon for ob in w.obstacles if z is None or ob.z_range is None
           or ob.z_range[0] <= z <= ob.z_range[1]]
    start, goal = Point(scenario.start.center[:2]), Point(scenario.goal.center[:2])
    region = w.domain.polygon if w.domain is not None else _frame(scenario)
    blocked = unary_union(obs) if obs else None

    def connected(r: float) -> bool:
        free = region.buffer(-r) if w.domain is not None else region
        if blocked is not None:
            free = free.difference(blocked.buffer(r))
        parts = free.geoms if hasattr(free, "geoms") else [free]
        return any(p.covers(start) and p.covers(goal) for p in parts)

    def clearance(p: Point) -> float:
        d = [region.exterior.distance(p)] if w.domain is not None else []
        d += [o.distance(p) for o in obs]
        return min(d) if d else _BIG

    hi = min(clearance(start), clearance(goal))
    if connected(hi):
        return 2 * hi
    lo = 0.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if connected(mid) else (lo, mid)
    return 2 * lo


def _why_no_route(scenario: Scenario, s_lo: float, tried: int, ran_out: bool) -> Reason:
    width = narrowest_passage_m(scenario)
    need = float(np.min(scenario.start.size[:2])) * s_lo + 2 * scenario.inflation_m
    fix = ("widen the passage, move the obstacles, space the agents further apart (so they may "
           "contract more), or lower limits.min_separation_m")
    if width < need:
        msg = (f"no safe route: the narrowest passage between start and goal is {width:.3g} m "
               f"wide and the swarm, contracted as far as its spacing allows (scale {s_lo:.3g}), "
               f"needs {need:.3g} m")
    elif ran_out:
        msg = (f"the route search stopped after {tried} candidate shapes (its budget) without a "
               f"safe route; the narrowest passage is {width:.3g} m and the contracted swarm "
               f"needs {need:.3g} m")
        fix = "raise the planning budget or give a route by hand"
    else:
        msg = (f"no safe route among {tried} candidate shapes (scales and yaws), although the "
               f"narrowest passage ({width:.3g} m) is wider than the contracted swarm "
               f"({need:.3g} m): the way may need a rotation or a deformation the planner does "
               f"not try")
        fix = "give a route by hand (see docs/scenario.md)"
    return Reason("route", msg, fix)
