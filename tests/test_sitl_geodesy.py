# test_sitl_geodesy.py - home position and ENU <-> geodetic conversions of the simulator
"""sitl/geodesy.py: pymap3d round trips and the cheap first-order track between anchors."""
import math

import pytest

from sitl.geodesy import (GeodeticTrack, Home, enu_jacobian, enu_to_geodetic, geodetic_to_enu,
                          instance_home)

HOME = Home(47.397742, 8.545594, 488.0)


def test_home_is_the_origin():
    # GIVEN the PX4 SITL home
    # WHEN the ENU origin is converted
    # THEN it is the home position (to well below a millimetre)
    lat, lon, alt = enu_to_geodetic(0.0, 0.0, 0.0, HOME)
    assert lat == pytest.approx(HOME.lat_deg, abs=1e-11)
    assert lon == pytest.approx(HOME.lon_deg, abs=1e-11)
    assert alt == pytest.approx(HOME.alt_m, abs=1e-6)
    assert all(type(v) is float for v in (lat, lon, alt))


@pytest.mark.parametrize("enu", [(10.0, 0.0, 0.0), (0.0, -25.0, 3.0), (1500.0, 2300.0, 120.0),
                                 (-9000.0, 7000.0, -50.0)])
def test_enu_geodetic_round_trip(enu):
    # GIVEN a local position up to ~10 km from home
    # WHEN converted to geodetic and back
    # THEN the same position comes back to 1e-6 m
    back = geodetic_to_enu(*enu_to_geodetic(*enu, HOME), HOME)
    assert back == pytest.approx(enu, abs=1e-6)


def test_directions_and_scale():
    # GIVEN 100 m north and 100 m east of home
    # WHEN converted
    # THEN latitude grows by 100 m / 111.2 km per deg, longitude by 100 m / (111.3 km cos(lat))
    lat_n, lon_n, _ = enu_to_geodetic(0.0, 100.0, 0.0, HOME)
    lat_e, lon_e, _ = enu_to_geodetic(100.0, 0.0, 0.0, HOME)
    assert lat_n - HOME.lat_deg == pytest.approx(100.0 / 111_180.0, rel=2e-3)
    assert lon_n == pytest.approx(HOME.lon_deg, abs=1e-12)
    assert lon_e - HOME.lon_deg == pytest.approx(
        100.0 / (111_320.0 * math.cos(math.radians(HOME.lat_deg))), rel=3e-3)
    # East along the tangent plane drifts off the parallel by d^2 tan(lat) / (2 R): 8e-9 deg.
    assert lat_e == pytest.approx(HOME.lat_deg, abs=1e-8)


def test_jacobian_rows_are_per_metre_gradients():
    # GIVEN the Jacobian at home
    # THEN up changes only the altitude, north only the latitude, east only the longitude
    jac = enu_jacobian(HOME)
    (dlat_e, dlat_n, dlat_u), (dlon_e, dlon_n, dlon_u), (dalt_e, dalt_n, dalt_u) = jac
    assert dalt_u == pytest.approx(1.0, abs=1e-9)
    assert dlat_n > 0 and dlon_e > 0
    assert abs(dlat_e) < 1e-12 and abs(dlon_n) < 1e-12 and abs(dalt_e) < 1e-6


@pytest.mark.parametrize("anchor", [(0.0, 0.0, 0.0), (1000.0, -700.0, 50.0)])
def test_track_is_exact_at_the_anchor_and_close_between(anchor):
    # GIVEN a track anchored at a point up to 1.2 km from home
    # WHEN the point moves 3.5 m (40 m/s for one GPS period)
    # THEN the first-order position is exact at the anchor and within 1.5 mm of pymap3d's
    # (the home Jacobian is off by the frame's turn, 1.2 km / R_earth = 2e-4 rad: 0.7 mm)
    track = GeodeticTrack(HOME)
    assert track.anchor(*anchor) == enu_to_geodetic(*anchor, HOME)
    moved = (anchor[0] + 2.0, anchor[1] - 2.5, anchor[2] + 1.2)
    approx = geodetic_to_enu(*track.at(*moved), HOME)
    assert math.dist(approx, moved) < (1.5e-3 if anchor[0] else 1e-5)


def test_instance_n_starts_25_m_east_per_instance_on_the_same_ground():
    # GIVEN the home and instances 0, 1 and 3
    # THEN instance 0 starts at home and instance N, N x 25 m East of it, as high (the
    # longitude step at 47.4 deg N is 25 / (R cos lat): ~3.3e-4 deg)
    assert instance_home(HOME, 0) == HOME
    for n in (1, 3):
        e, north, up = geodetic_to_enu(*_fields(instance_home(HOME, n)), HOME)
        assert (e, north, up) == pytest.approx((25.0 * n, 0.0, 0.0), abs=1e-6)
    assert instance_home(HOME, 1).lon_deg - HOME.lon_deg == pytest.approx(
        math.degrees(25.0 / (6378137.0 * math.cos(math.radians(HOME.lat_deg)))), rel=1e-2)


def _fields(home):
    return home.lat_deg, home.lon_deg, home.alt_m
