"""Export a certified plan to the stacks swarms already fly (docs/export.md): Skybrush ``.skyc``
shows, Crazyswarm2 piecewise polynomials, QGroundControl ``.plan`` missions.

Each drone's motion x_i(t) is fitted by Hermite pieces between knots, matching the evaluator's
position and velocity (cubic: a Bezier curve) or position, velocity and acceleration (quintic)
at both ends of each piece.  The knots are the phase boundaries plus equal cuts inside each
phase.  **The fit error is proven**, not sampled: the interpolation error functional
E_t(f) = f(t) - H f(t) annihilates quadratics, so by Peano's kernel theorem

    |f(t) - H f(t)| <= ||f'''|| h^3 max_u int_0^1 |K_u(s)| ds,

with the constant 1/96 for cubic Hermite and 19/3072 for quintic Hermite (both at u = 1/2;
docs/export.md derives them, and a test integrates the kernels).  ||f'''|| is the certificate's
own jerk bound of the phase (:func:`service.certificate.phase_jerk_bound`: closed forms from the
path and timing bounds, convex in X so the swarm's extreme points give every agent's), and a
piece never crosses a phase boundary (inside a phase f is smooth).  So every exported position
is within the stated bound of the certified one at every instant, and the exported swarm keeps
the certificate's separation less twice the bound.

Pure: documents in, documents out; the CLI (``fleet export``) writes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_sim.evaluator import evaluate_swarm
from firmware_sim.motion_map import MotionMap
from service.certificate import phase_jerk_bound
from service.swarm import box_frame

CUBIC_PEANO = 1.0 / 96.0
"""max_u int_0^1 |K_u(s)| ds for cubic Hermite interpolation (the third-derivative kernel)."""
QUINTIC_PEANO = 19.0 / 3072.0
"""The same for quintic Hermite interpolation (position, velocity, acceleration matched)."""

CRAZYFLIE_PIECES = 31
"""The most pieces a Crazyflie holds: its 4,096-byte trajectory memory, 132 bytes a piece."""

EARTH_RADIUS_M = 6_371_008.8
"""Mean Earth radius, m (the local tangent plane of the QGC export)."""


class ExportError(ValueError):
    """A plan cannot be exported as asked; the message says which setting and what would fix
    it."""


@dataclass(frozen=True)
class SwarmFit:
    """Every drone's motion as Hermite pieces on shared knots (module doc)."""

    order: int
    """3 (cubic) or 5 (quintic)."""
    knots_s: np.ndarray
    """Knot times, s since the map's start, shape (K + 1,), the first 0, the last T."""
    positions: np.ndarray
    """m, ENU, shape (K + 1, N, 3) (a 2-D plan at its given altitude)."""
    velocities: np.ndarray
    """m/s, shape (K + 1, N, 3)."""
    accelerations: np.ndarray
    """m/s^2, shape (K + 1, N, 3)."""
    piece_bounds_m: np.ndarray
    """The proven fit error bound of each piece, m, shape (K,)."""
    jerk_bounds: tuple[float, ...]
    """The certificate's jerk bound of each phase, m/s^3."""

    @property
    def error_bound_m(self) -> float:
        """The proven bound on |exported - certified| over every drone and instant, m."""
        return float(np.max(self.piece_bounds_m, initial=0.0))

    @property
    def pieces(self) -> int:
        """K."""
        return len(self.knots_s) - 1


def _lift(a: np.ndarray, altitude_m: float | None) -> np.ndarray:
    """(..., dim) -> (..., 3): a 2-D plan at altitude_m (m; 0 velocity and acceleration when
    altitude_m is None: the z of derivatives)."""
    if a.shape[-1] == 3:
        return a
    z = np.full((*a.shape[:-1], 1), 0.0 if altitude_m is None else float(altitude_m))
    return np.concatenate([a, z], axis=-1)


def fit_swarm(
    m: MotionMap,
    X: np.ndarray,
    *,
    tolerance_m: float,
    order: int = 3,
    max_pieces: int | None = None,
    altitude_m: float | None = None,
) -> SwarmFit:
    """Fit every drone's motion (module doc) within tolerance_m.

    m: the certified map.  X: the drones' reference positions, m, shape (N, dim).
    tolerance_m: the largest fit error bound allowed, m, > 0.
    order: 3 (cubic Hermite: Bezier) or 5 (quintic Hermite).
    max_pieces: the most pieces in all (Crazyflie: 31); None: as many as the tolerance needs.
        With a cap, the pieces go where the bound is worst, one at a time.
    altitude_m: a 2-D plan's altitude, m (required for 2-D).
    Raises :class:`ExportError` when the tolerance cannot be met (a phase's jerk bound is not
    finite, or the cap is too small), naming what would fix it.
    """
    if not (math.isfinite(tolerance_m) and tolerance_m > 0):
        raise ExportError(f"--max-fit-error-m: a finite number > 0 (m), got {tolerance_m!r}")
    if order not in (3, 5):
        raise ExportError(f"order: 3 or 5, got {order!r}")
    if m.dim == 2 and altitude_m is None:
        raise ExportError("--altitude-m: a 2-D plan needs the altitude to fly it at (m)")
    peano = CUBIC_PEANO if order == 3 else QUINTIC_PEANO
    X = np.asarray(X, dtype=float)
    Y = box_frame(X, np.asarray(m.reference_center), m.reference_yaw_rad)
    jerks = tuple(phase_jerk_bound(m, ph, Y) for ph in m.phases)
    for k, j in enumerate(jerks):
        if not (math.isfinite(j) and j >= 0.0):
            raise ExportError(f"phase {k}: its jerk bound is {j!r}; no fit bound can be proven")
    T = [ph.duration_s for ph in m.phases]

    def bound(k: int, n: int) -> float:
        return peano * jerks[k] * (T[k] / n) ** 3

    if max_pieces is None:
        counts = [
            max(1, math.ceil(T[k] * (peano * jerks[k] / tolerance_m) ** (1.0 / 3.0) - 1e-12))
            for k in range(len(T))
        ]
        counts = [n + (1 if bound(k, n) > tolerance_m else 0) for k, n in enumerate(counts)]
    else:
        if max_pieces < len(T):
            raise ExportError(
                f"the plan has {len(T)} phases, more than the {max_pieces} pieces allowed; a "
                "piece never crosses a phase boundary"
            )
        counts = [1] * len(T)
        while sum(counts) < max_pieces:
            worst = max(range(len(T)), key=lambda k: bound(k, counts[k]))
            if bound(worst, counts[worst]) <= tolerance_m:
                break
            counts[worst] += 1
        worst_bound = max(bound(k, counts[k]) for k in range(len(T)))
        if worst_bound > tolerance_m:
            raise ExportError(
                f"{max_pieces} pieces bound the fit error by {worst_bound * 1e3:.3g} mm, above "
                f"the {tolerance_m * 1e3:.3g} mm allowed: raise --max-fit-error-m, or fly the "
                "plan slower (its jerk bounds the error)"
            )
    knots = [0.0]
    piece_bounds = []
    for k, ph in enumerate(m.phases):
        n = counts[k]
        knots += [ph.t0_s + ph.duration_s * (j + 1) / n for j in range(n)]
        piece_bounds += [bound(k, n)] * n
    knots[-1] = m.duration_s
    t = np.asarray(knots)
    P, V, A = [], [], []
    for tk in t:
        x, v, a = evaluate_swarm(m, float(tk), X)
        P.append(_lift(x, altitude_m))
        V.append(_lift(v, None))
        A.append(_lift(a, None))
    return SwarmFit(
        order=order,
        knots_s=t,
        positions=np.array(P),
        velocities=np.array(V),
        accelerations=np.array(A),
        piece_bounds_m=np.asarray(piece_bounds),
        jerk_bounds=jerks,
    )


# -- Skybrush -----------------------------------------------------------------------------------


def bezier_controls(fit: SwarmFit) -> np.ndarray:
    """The cubic Bezier control points of every piece: shape (K, N, 4, 3), m: P0, P0 + v0 h/3,
    P1 - v1 h/3, P1 (the cubic Hermite piece in Bernstein form)."""
    if fit.order != 3:
        raise ExportError("Bezier pieces need the cubic fit (order 3)")
    h = np.diff(fit.knots_s)[:, None, None]
    p0, p1 = fit.positions[:-1], fit.positions[1:]
    c1 = p0 + fit.velocities[:-1] * h / 3.0
    c2 = p1 - fit.velocities[1:] * h / 3.0
    return np.stack([p0, c1, c2, p1], axis=2)


def kinematic_peaks(fit: SwarmFit) -> dict[str, float]:
    """Proven peaks of the exported cubic motion (convex hull of the derivative's Bernstein
    coefficients): ``speed_xy`` and ``speed_z`` m/s, ``acceleration`` m/s^2."""
    C = bezier_controls(fit)
    h = np.diff(fit.knots_s)[:, None, None, None]
    dv = 3.0 * np.diff(C, axis=2) / h  # velocity's quadratic Bernstein coefficients
    da = 6.0 * np.diff(C, n=2, axis=2) / h**2  # acceleration's (linear: exact at its ends)
    return {
        "speed_xy": float(np.max(np.linalg.norm(dv[..., :2], axis=-1), initial=0.0)),
        "speed_z": float(np.max(np.abs(dv[..., 2]), initial=0.0)),
        "acceleration": float(np.max(np.linalg.norm(da, axis=-1), initial=0.0)),
    }


def actuator_excess(fit: SwarmFit, plan: Any) -> str | None:
    """Whether the exported cubic motion asks more of the actuators than the scenario allows;
    None when it does not, else what exceeds what.

    A cubic piece's acceleration is linear in time, and each limit is convex in it (2-D
    |m a| <= F; 3-D |m (a + g e_z)| <= T_max and m (a_z + g) >= T_min), so its two ends
    decide for the whole piece."""
    C = bezier_controls(fit)
    h = np.diff(fit.knots_s)[:, None, None, None]
    acc = 6.0 * np.diff(C, n=2, axis=2) / h**2  # (K, N, 2, 3): each piece's end accelerations
    sc = plan.scenario
    lim, mass = sc.limits, sc.agents.mass_kg
    if sc.dim == 2:
        if lim.max_force_N is None:
            return None
        peak = float(np.max(mass * np.linalg.norm(acc[..., :2], axis=-1), initial=0.0))
        return None if peak <= lim.max_force_N else f"force {peak:.4g} N > {lim.max_force_N:g} N"
    g = 9.80665
    lifted = acc + np.array([0.0, 0.0, g])
    if lim.max_thrust_N is not None:
        peak = float(np.max(mass * np.linalg.norm(lifted, axis=-1), initial=0.0))
        if not peak <= lim.max_thrust_N:
            return f"thrust {peak:.4g} N > {lim.max_thrust_N:g} N"
    if lim.min_thrust_N is not None:
        low = float(np.min(mass * lifted[..., 2], initial=np.inf))
        if not low >= lim.min_thrust_N:
            return f"vertical thrust {low:.4g} N < {lim.min_thrust_N:g} N"
    return None


def skyc_documents(
    plan: Any,
    fit: SwarmFit,
    ids: list[str],
    *,
    origin: tuple[float, ...] | None = None,
) -> dict[str, Any]:
    """The ``.skyc`` archive's files: ``show.json`` and ``drones/<id>/trajectory.json`` each,
    as JSON-ready objects (path -> object).

    plan: the plan document (:class:`service.schemas.plan.PlanDocument`).  ids: the drones'
    names, in plan order.  origin: (latitude deg, longitude deg[, altitude m AMSL]) of the plan
    frame's origin for an outdoor show; None: an indoor show.
    Axes: the plan's ENU frame as it is, X toward east, Y toward north, Z up; an outdoor show
    says so with ``location.orientation`` 90 (its X axis 90 degrees from north).
    """
    sc = plan.scenario
    lim = sc.limits
    C = bezier_controls(fit)
    t = fit.knots_s
    files: dict[str, Any] = {}
    drones = []
    for i, name in enumerate(ids):
        points: list[Any] = [[float(t[0]), _r(C[0, i, 0]), []]]
        for k in range(fit.pieces):
            points.append([float(t[k + 1]), _r(C[k, i, 3]), [_r(C[k, i, 1]), _r(C[k, i, 2])]])
        files[f"drones/{name}/trajectory.json"] = {"version": 1, "points": points}
        drones.append(
            {
                "type": "generic",
                "settings": {
                    "name": name,
                    "home": _r(fit.positions[0, i]),
                    "trajectory": {"$ref": f"zip:drones/{name}/trajectory.json"},
                },
            }
        )
    environment: dict[str, Any] = {"type": "indoor"}
    if origin is not None:
        environment = {
            "type": "outdoor",
            "location": {"origin": [float(v) for v in origin], "orientation": 90.0},
        }
    peaks = kinematic_peaks(fit)
    for what, peak, limit in (
        ("horizontal speed", peaks["speed_xy"], lim.max_speed_xy_mps),
        ("climb rate", peaks["speed_z"], lim.max_speed_up_mps),
        ("horizontal acceleration", peaks["acceleration"], lim.max_acc_xy_mps2),
    ):
        if limit is not None and not peak <= limit:
            # (the acceleration peak is of the whole vector: above the horizontal limit only
            # when it might be)
            raise ExportError(
                f"the exported {what} peaks at {peak:.4g}, above the scenario's limit "
                f"{limit:.4g}: lower --max-fit-error-m (more pieces follow the plan closer)"
            )
    excess = actuator_excess(fit, plan)
    if excess is not None:
        raise ExportError(
            f"the exported motion asks {excess}: lower --max-fit-error-m (more pieces follow "
            "the plan closer)"
        )
    validation: dict[str, Any] = {"minDistance": float(lim.min_separation_m or 0.0)}
    validation["maxVelocityXY"] = float(
        lim.max_speed_xy_mps if lim.max_speed_xy_mps is not None else _up(peaks["speed_xy"])
    )
    up = lim.max_speed_up_mps if lim.max_speed_up_mps is not None else _up(peaks["speed_z"])
    validation["maxVelocityZ"] = float(up)
    top = float(np.max(fit.positions[..., 2]))
    dom = sc.domain
    if dom is not None and dom.z_range is not None:
        top = float(dom.z_range[1])
    validation["maxAltitude"] = top
    polygons = []
    if dom is not None:
        polygons.append({"isInclusion": True, "points": [[*p, 0.0] for p in dom.polygon]})
    for ob in sc.obstacles:
        polygons.append({"isInclusion": False, "points": [[*p, 0.0] for p in ob.polygon]})
    segments: dict[str, list[float]] = {"show": [0.0, float(t[-1])]}
    if plan.phases and plan.phases[0].name == "takeoff":
        ph = plan.phases[0]
        segments["takeoff"] = [0.0, ph.t0_s + ph.duration_s]
        segments["show"][0] = ph.t0_s + ph.duration_s
    if plan.motion_map.end == "land" and plan.phases and plan.phases[-1].name == "land":
        segments["landing"] = [plan.phases[-1].t0_s, float(t[-1])]
        segments["show"][1] = plan.phases[-1].t0_s
    files["show.json"] = {
        "version": 1,
        "environment": environment,
        "meta": {"title": plan.name, "segments": segments},
        "settings": {
            "geofence": {"version": 1, "polygons": polygons},
            "validation": validation,
        },
        "swarm": {"drones": drones},
    }
    return files


def _r(p: np.ndarray) -> list[float]:
    """A point as a JSON list, rounded to 0.1 um (below any fit bound: counted in it)."""
    return [round(float(v), 7) for v in p]


ROUNDING_M = 0.5e-7 * math.sqrt(3.0)
"""The largest distance rounding a point to 0.1 um moves it, m (added to the stated bound; the
Bezier curve is a convex combination of its rounded control points)."""


def _up(v: float) -> float:
    """A limit just above a proven peak (the next 0.1 m/s)."""
    return math.ceil(v * 10.0 + 1e-9) / 10.0


# -- Crazyswarm2 --------------------------------------------------------------------------------


def quintic_coefficients(
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    p1: np.ndarray,
    v1: np.ndarray,
    a1: np.ndarray,
    h: float,
) -> np.ndarray:
    """The quintic in local time tau in [0, h] (s) matching position m, velocity m/s and
    acceleration m/s^2 at both ends: ascending coefficients, shape (6, ...)."""
    dp = p1 - p0 - v0 * h - 0.5 * a0 * h * h
    dv = v1 - v0 - a0 * h
    da = a1 - a0
    c3 = (10.0 * dp - 4.0 * dv * h + 0.5 * da * h * h) / h**3
    c4 = (-15.0 * dp + 7.0 * dv * h - da * h * h) / h**4
    c5 = (6.0 * dp - 3.0 * dv * h + 0.5 * da * h * h) / h**5
    return np.stack([p0, v0, 0.5 * a0, c3, c4, c5])


CRAZYSWARM_HEADER = "duration," + ",".join(
    f"{axis}^{k}" for axis in ("x", "y", "z", "yaw") for k in range(8)
)
"""The uav_trajectories CSV header: 33 columns."""


def crazyswarm_csv(fit: SwarmFit, drone: int) -> str:
    """One drone's uav_trajectories CSV: a row per piece, its duration (s) and for x, y, z and
    yaw (rad, held at 0: the plan does not yaw a drone's body) the 8 coefficients of a
    degree-7 polynomial in local time, ascending (the quintic fit, x^6 = x^7 = 0)."""
    if fit.order != 5:
        raise ExportError("Crazyswarm2 pieces need the quintic fit (order 5)")
    lines = [CRAZYSWARM_HEADER]
    for k in range(fit.pieces):
        h = float(fit.knots_s[k + 1] - fit.knots_s[k])
        c = quintic_coefficients(
            fit.positions[k, drone],
            fit.velocities[k, drone],
            fit.accelerations[k, drone],
            fit.positions[k + 1, drone],
            fit.velocities[k + 1, drone],
            fit.accelerations[k + 1, drone],
            h,
        )  # (6, 3)
        row = [h]
        for axis in range(3):
            row += [float(x) for x in c[:, axis]] + [0.0, 0.0]
        row += [0.0] * 8
        lines.append(",".join(repr(float(v)) for v in row))
    return "\n".join(lines) + "\n"


# -- QGroundControl -----------------------------------------------------------------------------

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2


def to_geodetic(p: np.ndarray, origin: tuple[float, ...]) -> tuple[float, float]:
    """(latitude, longitude) deg of ENU point p (m) on the local tangent plane at origin
    (latitude, longitude deg): an equirectangular map, below 1 mm of error within 1 km."""
    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    lat = lat0 + float(p[1]) / EARTH_RADIUS_M
    lon = lon0 + float(p[0]) / (EARTH_RADIUS_M * math.cos(lat0))
    return math.degrees(lat), math.degrees(lon)


QGC_TIMING_NOTE = (
    "A waypoint mission does not keep the certified timing: the autopilot's own planner flies "
    "straight lines between the corners at its own accelerations and speeds, so the certified "
    "separation, clearances and timing between corners are not kept (the plan's rotations and "
    "deformations within a phase are lost); only the corner positions are the plan's."
)


def qgc_plan(
    plan: Any, m: MotionMap, x: np.ndarray, origin: tuple[float, ...], altitude_m: float | None
) -> dict[str, Any]:
    """One drone's QGroundControl ``.plan``: a take-off, a speed change and a waypoint per
    phase corner (MAV_CMD_NAV_WAYPOINT, its hold the rest there), a landing when the plan
    lands, and a ``geoFence`` of the domain; positions on the tangent plane at origin
    (latitude, longitude deg, altitude m: the vehicle's home).

    x: the drone's reference position, m, shape (dim,).  altitude_m: a 2-D plan's altitude.
    """
    corners = [0.0] + [ph.t0_s + ph.duration_s for ph in m.phases]
    pts = []
    for tc in corners:
        p, _, _ = evaluate_swarm(m, tc, x[None, :])
        pts.append(_lift(p[0], altitude_m))
    items: list[dict[str, Any]] = []

    def item(command: int, params: list[Any], alt: float) -> None:
        items.append(
            {
                "type": "SimpleItem",
                "autoContinue": True,
                "command": command,
                "doJumpId": len(items) + 1,
                "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
                "params": params,
                "Altitude": alt,
                "AltitudeMode": 1,
                "AMSLAltAboveTerrain": None,
            }
        )

    lat, lon = to_geodetic(pts[0], origin)
    item(MAV_CMD_NAV_TAKEOFF, [0, 0, 0, None, lat, lon, float(pts[0][2])], float(pts[0][2]))
    for k, ph in enumerate(m.phases):
        a, b = pts[k], pts[k + 1]
        speed = float(np.linalg.norm(b - a)) / ph.duration_s
        item(MAV_CMD_DO_CHANGE_SPEED, [1, round(speed, 3), -1, 0, 0, 0, 0], 0.0)
        lat, lon = to_geodetic(b, origin)
        item(MAV_CMD_NAV_WAYPOINT, [0, 0.1, 0, None, lat, lon, float(b[2])], float(b[2]))
    if m.end == "land":
        lat, lon = to_geodetic(pts[-1], origin)
        item(MAV_CMD_NAV_LAND, [0, 0, 0, None, lat, lon, 0.0], 0.0)
    fence = []
    dom = plan.scenario.domain
    if dom is not None:
        ring = [list(to_geodetic(np.array([*q, 0.0]), origin)) for q in dom.polygon]
        fence.append({"inclusion": True, "polygon": ring, "version": 1})
    for ob in plan.scenario.obstacles:
        ring = [list(to_geodetic(np.array([*q, 0.0]), origin)) for q in ob.polygon]
        fence.append({"inclusion": False, "polygon": ring, "version": 1})
    home_lat, home_lon = to_geodetic(np.zeros(3), origin)
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT_PX4,
            "vehicleType": MAV_TYPE_QUADROTOR,
            "cruiseSpeed": 5,
            "hoverSpeed": 5,
            "plannedHomePosition": [home_lat, home_lon, float(origin[2]) if len(origin) > 2 else 0],
            "items": items,
        },
        "geoFence": {"version": 2, "polygons": fence, "circles": []},
        "rallyPoints": {"version": 2, "points": []},
        "continuumFleet": {"note": QGC_TIMING_NOTE, "plan": plan.name},
    }
