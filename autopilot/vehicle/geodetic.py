# geodetic.py - WGS-84 geodetic <-> local ENU about an origin, in closed form
"""The autopilot's local frame: East-North-Up about a geodetic origin on WGS-84.

Exact forward (geodetic -> ECEF -> rotated into the origin's tangent frame) and an
inverse from ECEF (Bowring's formula and one fixed-point step), in plain floats: 1-3 us,
against 23 us (forward) and 290 us (inverse) for pymap3d's general routines, which the
estimator called at the GPS rate and telemetry at 15 Hz. Agreement with pymap3d is
checked in tests/test_geodetic.py (to 1e-6 m within 100 km of the origin).
"""
from __future__ import annotations

import functools
import math

__all__ = ["LocalFrame", "local_frame"]

_A = 6378137.0                    # WGS-84 semi-major axis [m]
_F = 1.0 / 298.257223563          # flattening
_B = _A * (1.0 - _F)              # semi-minor axis [m]
_E2 = _F * (2.0 - _F)             # first eccentricity squared
_EP2 = _E2 / (1.0 - _E2)          # second eccentricity squared


def _ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = _A / math.sqrt(1.0 - _E2 * s * s)
    return ((n + alt_m) * c * math.cos(lon), (n + alt_m) * c * math.sin(lon),
            (n * (1.0 - _E2) + alt_m) * s)


class LocalFrame:
    """ENU [m] about `origin` = (lat [deg], lon [deg], alt [m above the ellipsoid's
    reference, as the GPS reports it])."""

    def __init__(self, origin: tuple[float, float, float]):
        self.origin = tuple(float(v) for v in origin)
        lat, lon = math.radians(self.origin[0]), math.radians(self.origin[1])
        self._sl, self._cl = math.sin(lat), math.cos(lat)
        self._so, self._co = math.sin(lon), math.cos(lon)
        self._x0, self._y0, self._z0 = _ecef(*self.origin)

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """Geodetic -> (east, north, up) [m]."""
        x, y, z = _ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        t = co * dx + so * dy
        return (-so * dx + co * dy, -sl * t + cl * dz, cl * t + sl * dz)

    def to_geodetic(self, east_m: float, north_m: float, up_m: float
                    ) -> tuple[float, float, float]:
        """(east, north, up) [m] -> (lat [deg], lon [deg], alt [m])."""
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        t = -sl * north_m + cl * up_m
        x = self._x0 - so * east_m + co * t
        y = self._y0 + co * east_m + so * t
        z = self._z0 + cl * north_m + sl * up_m
        p = math.hypot(x, y)
        theta = math.atan2(z * _A, p * _B)          # Bowring's start: ~1e-9 rad near ground
        st, ct = math.sin(theta), math.cos(theta)
        lat = math.atan2(z + _EP2 * _B * st * st * st, p - _E2 * _A * ct * ct * ct)
        s = math.sin(lat)
        n = _A / math.sqrt(1.0 - _E2 * s * s)
        lat = math.atan2(z + _E2 * n * s, p)        # one fixed-point step: to rounding
        s, c = math.sin(lat), math.cos(lat)
        n = _A / math.sqrt(1.0 - _E2 * s * s)
        alt = p / c - n if abs(c) > 1e-12 else abs(z) - _B
        return math.degrees(lat), math.degrees(math.atan2(y, x)), alt


@functools.lru_cache(maxsize=8)
def local_frame(origin: tuple[float, float, float]) -> LocalFrame:
    """The LocalFrame about `origin` (a tuple), built once: callers pass the origin they
    hold and pay a dictionary lookup, not the set-up."""
    return LocalFrame(origin)
