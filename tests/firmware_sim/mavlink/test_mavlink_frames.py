"""Frame conversions: ENU <-> NED, headings, the tangent plane, thrust to attitude."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.mavlink import frames as fr


def test_enu_ned_axes() -> None:
    # east 1, north 2, up 3  ->  north 2, east 1, down -3
    assert fr.enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert fr.ned_to_enu((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)


def test_enu_ned_round_trip_and_involution() -> None:
    rng = np.random.default_rng(3)
    for v in rng.normal(size=(100, 3)):
        assert fr.ned_to_enu(fr.enu_to_ned(v)) == pytest.approx(tuple(v), abs=0)
        assert fr.enu_to_ned(v) == fr.ned_to_enu(v)  # the map is its own inverse


def test_conversion_is_linear_so_derivatives_convert_alike() -> None:
    # d/dt of a converted trajectory equals the converted derivative
    p = lambda t: (math.sin(t), 2.0 * t, t * t)  # noqa: E731
    v = lambda t: (math.cos(t), 2.0, 2.0 * t)  # noqa: E731
    h, t = 1e-6, 0.7
    fd = [
        (a - b) / (2 * h)
        for a, b in zip(fr.enu_to_ned(p(t + h)), fr.enu_to_ned(p(t - h)), strict=True)
    ]
    assert fd == pytest.approx(fr.enu_to_ned(v(t)), rel=1e-6)


def test_wrong_length_refused() -> None:
    with pytest.raises(ValueError, match="enu: expected 3"):
        fr.enu_to_ned((1.0, 2.0))


@pytest.mark.parametrize(
    ("enu", "ned"),
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, math.pi)],
)
def test_yaw_conventions(enu: float, ned: float) -> None:
    # facing east: ENU yaw 0, NED yaw 90 deg; facing north: ENU 90 deg, NED 0
    assert fr.enu_yaw_to_ned(enu) == pytest.approx(ned)
    assert fr.wrap_pi(fr.ned_yaw_to_enu(ned) - enu) == pytest.approx(0.0, abs=1e-12)


def test_wrap_pi_range() -> None:
    for a in np.linspace(-20, 20, 401):
        w = fr.wrap_pi(a)
        assert -math.pi < w <= math.pi
        assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-12)


def test_geo_round_trip_and_scale() -> None:
    home = fr.GeoPoint(47.397742, 8.545594, 488.0)
    g = fr.ned_to_geo(home, (100.0, -50.0, -20.0))
    assert g.alt_m == pytest.approx(508.0)
    assert g.lat_deg > home.lat_deg and g.lon_deg < home.lon_deg
    # one degree of latitude is about 111.2 km
    assert (g.lat_deg - home.lat_deg) * 111_195 == pytest.approx(100.0, rel=1e-3)
    assert fr.geo_to_ned(home, g) == pytest.approx((100.0, -50.0, -20.0), abs=1e-6)


def test_geo_point_checked() -> None:
    with pytest.raises(ValueError, match="lat_deg"):
        fr.GeoPoint(91.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="alt_m"):
        fr.GeoPoint(0.0, 0.0, math.nan)


def test_hover_thrust_is_level() -> None:
    assert fr.thrust_to_attitude((0.0, 0.0, 15.0), 0.3) == pytest.approx((0.0, 0.0, 0.3))
    assert fr.thrust_to_attitude((0.0, 0.0, 0.0)) == pytest.approx((0.0, 0.0, 0.0))


def test_accelerating_north_pitches_nose_down() -> None:
    # thrust tilted towards north (ENU +y) with heading north: negative pitch, no roll
    roll, pitch, _ = fr.thrust_to_attitude((0.0, 1.0, 1.0), 0.0)
    assert roll == pytest.approx(0.0, abs=1e-12)
    assert pitch == pytest.approx(-math.pi / 4)
    # thrust towards east with heading north: roll right (positive)
    roll, pitch, _ = fr.thrust_to_attitude((1.0, 0.0, 1.0), 0.0)
    assert roll == pytest.approx(math.pi / 4) and pitch == pytest.approx(0.0, abs=1e-12)


def test_rotation_is_orthonormal_and_quaternion_matches() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        t = rng.normal(size=3)
        t[2] = abs(t[2]) + 0.1
        yaw = rng.uniform(-3, 3)
        R = np.array(fr.thrust_to_rotation(t, yaw))
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # body -z is the thrust direction (in NED)
        assert -R[:, 2] == pytest.approx(np.array(fr.enu_to_ned(t)) / np.linalg.norm(t))
        w, x, y, z = fr.rotation_to_quaternion(R)
        Rq = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        assert Rq == pytest.approx(R, abs=1e-12)
