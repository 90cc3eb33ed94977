# geodesy.py - the simulator's home position and local ENU <-> geodetic (WGS-84), via pymap3d
"""Home position and conversions between the local ENU frame and geodetic coordinates.

The simulator's world frame is ENU (x East, y North, z Up) with its origin at the home
position from ``config/sensors.toml [home]``. Conversions are pymap3d's
(``enu2geodetic`` / ``geodetic2enu``, WGS-84), wrapped to return plain floats.

pymap3d costs ~90 µs a call, too much for every 4 ms frame, so `GeodeticTrack` calls it
only when asked to re-anchor (the simulator does so at the GPS rate, 10 Hz) and in
between moves the anchor's exact result along the Jacobian taken at home. Between
anchors the vehicle moves a few metres (3.5 m at 40 m/s); the error of that step is
about step x (distance from home) / R_earth, the turn of the local frame: 0.7 mm at
1.2 km from home, well below the 1e-7 deg (~1 cm) of the MAVLink fields it feeds.
"""
from __future__ import annotations

from dataclasses import dataclass

import pymap3d

__all__ = ["Home", "INSTANCE_SPACING_M", "instance_home", "enu_to_geodetic", "geodetic_to_enu",
           "enu_jacobian", "GeodeticTrack"]

#: Instance N starts N x this East of home, so several vehicles stand side by side (as
#: PX4's multi-vehicle SITL spawns them apart) and each can fly the 10 m circle about its
#: own start without crossing another's.
INSTANCE_SPACING_M = 25.0

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Home:
    """The origin of the local ENU frame.

    Attributes
    ----------
    lat_deg, lon_deg : float
        Geodetic latitude and longitude (WGS-84) [deg].
    alt_m : float
        Altitude above mean sea level [m] (treated as ellipsoidal height: the simulator
        has no geoid, so AMSL and ellipsoid height coincide here).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float


def instance_home(home: Home, instance: int) -> Home:
    """Where instance `instance` starts: `INSTANCE_SPACING_M` x N East of `home`, on the
    same ground height. The instance's local frame is centred there."""
    if instance == 0:
        return home
    return Home(*enu_to_geodetic(INSTANCE_SPACING_M * instance, 0.0, 0.0, home))


def enu_to_geodetic(east_m: float, north_m: float, up_m: float, home: Home) -> Vec3:
    """Local ENU position [m] -> (lat [deg], lon [deg], alt [m]), exact (pymap3d)."""
    lat, lon, alt = pymap3d.enu2geodetic(east_m, north_m, up_m,
                                         home.lat_deg, home.lon_deg, home.alt_m)
    return float(lat), float(lon), float(alt)


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float, home: Home) -> Vec3:
    """(lat [deg], lon [deg], alt [m]) -> local ENU position [m], exact (pymap3d)."""
    e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m,
                                   home.lat_deg, home.lon_deg, home.alt_m)
    return float(e), float(n), float(u)


def enu_jacobian(home: Home, at_enu_m: Vec3 = (0.0, 0.0, 0.0),
                 step_m: float = 1.0) -> tuple[Vec3, Vec3, Vec3]:
    """d(lat_deg, lon_deg, alt_m) / d(east, north, up) at a point, by central differences.

    Parameters
    ----------
    home : Home
        Origin of the ENU frame.
    at_enu_m : (float, float, float)
        Where to differentiate [m]; default the home position.
    step_m : float
        Half-width of the central difference [m]. The truncation error is of order
        step^2 / R_earth^2 relative: negligible at 1 m.

    Returns
    -------
    tuple of three rows
        Row i is the gradient of output i (lat [deg/m], lon [deg/m], alt [m/m]) with
        respect to (east, north, up).
    """
    cols = []
    for axis in range(3):
        plus = list(at_enu_m)
        minus = list(at_enu_m)
        plus[axis] += step_m
        minus[axis] -= step_m
        gp = enu_to_geodetic(*plus, home)
        gm = enu_to_geodetic(*minus, home)
        cols.append([(a - b) / (2.0 * step_m) for a, b in zip(gp, gm)])
    rows = tuple(tuple(cols[j][i] for j in range(3)) for i in range(3))
    return rows  # type: ignore[return-value]


class GeodeticTrack:
    """Cheap geodetic position of a moving point: exact at anchors, first-order between.

    Parameters
    ----------
    home : Home
        Origin of the ENU frame.

    Notes
    -----
    `anchor` calls pymap3d (~90 µs); `at` is a handful of multiplications (~0.5 µs). The
    Jacobian is taken once, at home; away from home the local frame turns by
    (distance / R_earth), so a step of d metres from the anchor is off by about
    d x distance / R_earth (0.7 mm for 3.5 m at 1.2 km).
    """

    __slots__ = ("home", "_jac", "_anchor_enu", "_anchor_geo")

    def __init__(self, home: Home):
        self.home = home
        self._jac = enu_jacobian(home)
        self._anchor_enu: Vec3 = (0.0, 0.0, 0.0)
        self._anchor_geo: Vec3 = (home.lat_deg, home.lon_deg, home.alt_m)

    def anchor(self, east_m: float, north_m: float, up_m: float) -> Vec3:
        """Exact geodetic position of an ENU point [m], which becomes the new anchor.

        Returns
        -------
        (lat [deg], lon [deg], alt [m])
        """
        geo = enu_to_geodetic(east_m, north_m, up_m, self.home)
        self._anchor_enu = (east_m, north_m, up_m)
        self._anchor_geo = geo
        return geo

    def at(self, east_m: float, north_m: float, up_m: float) -> Vec3:
        """Geodetic position of an ENU point [m] near the anchor, to first order.

        Returns
        -------
        (lat [deg], lon [deg], alt [m])
        """
        ae, an, au = self._anchor_enu
        return self.offset(self._anchor_geo, east_m - ae, north_m - an, up_m - au)

    def offset(self, geo: Vec3, d_east_m: float, d_north_m: float, d_up_m: float) -> Vec3:
        """A geodetic position moved by a small ENU displacement [m], to first order.

        Used to put metre-sized sensor noise onto an exact position without another
        pymap3d call.
        """
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = self._jac
        return (geo[0] + a0 * d_east_m + a1 * d_north_m + a2 * d_up_m,
                geo[1] + b0 * d_east_m + b1 * d_north_m + b2 * d_up_m,
                geo[2] + c0 * d_east_m + c1 * d_north_m + c2 * d_up_m)
