"""Frame conversions between the plan's ENU frame and the autopilot's NED frames.

Pure functions, no I/O.  Conventions:

- ENU (the plan, the vehicle models): x east, y north, z up, m.
- LOCAL_NED (MAVLink ``MAV_FRAME_LOCAL_NED``, PX4's local frame): x north, y east, z down, m.
- Body FRD (PX4): x forward, y right, z down; a multirotor's thrust points along body -z.

The ENU <-> NED map swaps the first two axes and negates the third.  It is its own inverse and
the same for positions, velocities and accelerations (it is linear and constant in time).

Global positions use a local tangent plane around a home point (flat Earth, spherical radius
:data:`EARTH_RADIUS_M`): good to centimetres over the few hundred metres a swarm flies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Vector3 = tuple[float, float, float]

EARTH_RADIUS_M = 6_371_008.8
"""Mean Earth radius, m (IUGG), for the tangent-plane approximation."""


def _three(v: Sequence[float], what: str) -> Vector3:
    if len(v) != 3:
        raise ValueError(f"{what}: expected 3 components, got {len(v)}")
    return float(v[0]), float(v[1]), float(v[2])


def enu_to_ned(v: Sequence[float]) -> Vector3:
    """ENU vector -> NED vector: (e, n, u) -> (n, e, -u).

    v: a position (m), velocity (m/s) or acceleration (m/s^2) in ENU, length 3.
    Returns the same quantity in NED, same unit, length 3.
    """
    e, n, u = _three(v, "enu")
    return n, e, -u


def ned_to_enu(v: Sequence[float]) -> Vector3:
    """NED vector -> ENU vector: (n, e, d) -> (e, n, -d).

    v: a position (m), velocity (m/s) or acceleration (m/s^2) in NED, length 3.
    Returns the same quantity in ENU, same unit, length 3.
    """
    n, e, d = _three(v, "ned")
    return e, n, -d


def enu_yaw_to_ned(yaw_enu_rad: float) -> float:
    """Heading from ENU (counter-clockwise from east) to NED (clockwise from north), rad.

    yaw_enu_rad: rad.  Returns rad wrapped to (-pi, pi].
    """
    return wrap_pi(math.pi / 2 - yaw_enu_rad)


def ned_yaw_to_enu(yaw_ned_rad: float) -> float:
    """Heading from NED (clockwise from north) to ENU (counter-clockwise from east), rad.

    yaw_ned_rad: rad.  Returns rad wrapped to (-pi, pi].
    """
    return wrap_pi(math.pi / 2 - yaw_ned_rad)


def wrap_pi(angle_rad: float) -> float:
    """An angle wrapped to (-pi, pi], rad."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


@dataclass(frozen=True)
class GeoPoint:
    """A WGS-84 position."""

    lat_deg: float
    """Latitude, deg, in [-90, 90]."""
    lon_deg: float
    """Longitude, deg, in [-180, 180]."""
    alt_m: float
    """Altitude above mean sea level, m."""

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: must be finite, got {getattr(self, name)}")
        if not -90.0 < self.lat_deg < 90.0:
            raise ValueError(f"lat_deg: must be strictly between -90 and 90, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"lon_deg: must be in [-180, 180], got {self.lon_deg}")


def ned_to_geo(home: GeoPoint, ned: Sequence[float]) -> GeoPoint:
    """Local NED position around home -> global position (tangent plane).

    home: the local frame's origin.  ned: position, m, NED, length 3.
    Returns latitude and longitude in deg and altitude (AMSL) in m.
    """
    n, e, d = _three(ned, "ned")
    lat = home.lat_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = home.lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return GeoPoint(lat, lon, home.alt_m - d)


def geo_to_ned(home: GeoPoint, point: GeoPoint) -> Vector3:
    """Global position -> local NED position around home, m (inverse of :func:`ned_to_geo`)."""
    n = math.radians(point.lat_deg - home.lat_deg) * EARTH_RADIUS_M
    e = (
        math.radians(point.lon_deg - home.lon_deg)
        * EARTH_RADIUS_M
        * math.cos(math.radians(home.lat_deg))
    )
    return n, e, home.alt_m - point.alt_m


def thrust_to_attitude(thrust_enu: Sequence[float], yaw_ned_rad: float = 0.0) -> Vector3:
    """Attitude of a multirotor producing a thrust vector, as PX4 builds it from body z.

    thrust_enu: thrust vector, N (any unit; only its direction matters), ENU, length 3.
    yaw_ned_rad: heading, rad, NED (clockwise from north).
    Returns (roll, pitch, yaw), rad, Euler ZYX in NED/FRD.  A zero thrust gives level attitude.
    """
    R = thrust_to_rotation(thrust_enu, yaw_ned_rad)
    roll = math.atan2(R[2][1], R[2][2])
    pitch = -math.asin(max(-1.0, min(1.0, R[2][0])))
    yaw = math.atan2(R[1][0], R[0][0])
    return roll, pitch, yaw


def thrust_to_rotation(
    thrust_enu: Sequence[float], yaw_ned_rad: float = 0.0
) -> tuple[Vector3, Vector3, Vector3]:
    """Body-to-NED rotation matrix (rows) whose body -z axis points along the thrust.

    thrust_enu: thrust vector, N, ENU, length 3.  yaw_ned_rad: heading, rad, NED.
    Returns a 3x3 rotation, 1, as three row tuples.
    """
    tn, te, td = enu_to_ned(thrust_enu)
    norm = math.sqrt(tn * tn + te * te + td * td)
    zb = (0.0, 0.0, 1.0) if norm == 0.0 else (-tn / norm, -te / norm, -td / norm)
    yc = (-math.sin(yaw_ned_rad), math.cos(yaw_ned_rad), 0.0)
    xb = _cross(yc, zb)
    nx = math.sqrt(sum(c * c for c in xb))
    if nx < 1e-9:  # thrust horizontal along yc: pick any x perpendicular to z
        xb = (math.cos(yaw_ned_rad), math.sin(yaw_ned_rad), 0.0)
    else:
        xb = (xb[0] / nx, xb[1] / nx, xb[2] / nx)
    yb = _cross(zb, xb)
    return (
        (xb[0], yb[0], zb[0]),
        (xb[1], yb[1], zb[1]),
        (xb[2], yb[2], zb[2]),
    )


def rotation_to_quaternion(
    R: Sequence[Sequence[float]],
) -> tuple[float, float, float, float]:
    """Rotation matrix (rows) -> unit quaternion (w, x, y, z), 1, w >= 0."""
    r00, r01, r02 = R[0]
    r10, r11, r12 = R[1]
    r20, r21, r22 = R[2]
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    n = math.sqrt(sum(c * c for c in q))
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def _cross(a: Sequence[float], b: Sequence[float]) -> Vector3:
    return (
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )
