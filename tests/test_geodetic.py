"""The autopilot's local frame (autopilot/vehicle/geodetic.py) against pymap3d's general
WGS-84 routines, and against hand figures on the ellipsoid."""
import math

import numpy as np
import pymap3d
import pytest

from autopilot.vehicle.geodetic import LocalFrame, local_frame

ZURICH = (47.397742, 8.545594, 488.0)


@pytest.mark.parametrize("origin", [ZURICH, (-33.9, 151.2, 20.0), (0.0, 0.0, 0.0),
                                    (78.2, 15.6, 10.0)])
def test_both_ways_agree_with_pymap3d_within_100_km(origin):
    # GIVEN 500 points up to 100 km from the origin and 0.5 km below to 5 km above it
    rng = np.random.default_rng(1)
    frame = LocalFrame(origin)
    for e, n, u in zip(rng.uniform(-1e5, 1e5, 500), rng.uniform(-1e5, 1e5, 500),
                       rng.uniform(-500.0, 5000.0, 500)):
        lat, lon, alt = pymap3d.enu2geodetic(e, n, u, *origin)
        # THEN geodetic -> ENU is pymap3d's to 1e-6 m (both are exact: rounding only)
        assert frame.to_enu(lat, lon, alt) == pytest.approx((e, n, u), abs=1e-6)
        # AND ENU -> geodetic (Bowring's closed form) to 1e-9 deg (0.1 mm) and 1e-5 m
        got = frame.to_geodetic(e, n, u)
        assert got[:2] == pytest.approx((lat, lon), abs=1e-9)
        assert got[2] == pytest.approx(alt, abs=1e-5)


def test_one_degree_of_latitude_is_the_meridian_arc():
    # GIVEN the origin at 45 deg N; WHEN 0.001 deg north of it, on the ellipsoid
    frame = LocalFrame((45.0, 0.0, 0.0))
    east, north, up = frame.to_enu(45.001, 0.0, 0.0)
    # THEN north is the meridian radius of curvature M = a (1 - e^2) / (1 - e^2 sin^2)^1.5
    # times the angle (6 367 381.8 m at 45 deg: 111.132 m per 0.001 deg), east is 0,
    # and the ellipsoid has dropped below the tangent plane by ~ d^2 / 2R (0.97 mm)
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    m = a * (1 - e2) / (1 - e2 * 0.5) ** 1.5
    assert north == pytest.approx(m * math.radians(0.001), abs=1e-4)
    assert east == pytest.approx(0.0, abs=1e-9)
    assert up == pytest.approx(-north ** 2 / (2 * m), rel=0.01)


def test_the_frame_about_an_origin_is_built_once():
    assert local_frame(ZURICH) is local_frame(tuple(ZURICH))
    assert local_frame(ZURICH).to_enu(*ZURICH) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
