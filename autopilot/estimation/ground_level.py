# ground_level.py - what both estimators start from: a still vehicle's mean specific force
"""Initialisation on the ground, shared by the estimators.

Once a 3D GPS fix, a barometer and a magnetometer sample are in, the accelerometer is
averaged for `init_time_s`; the level (roll, pitch) is what that mean says gravity's
reaction is. The heading and the rest are each estimator's own business.
"""
from __future__ import annotations

import math

from autopilot.messages import ImuSample

__all__ = ["GPS_TIMEOUT_S", "StillAverage", "level_from_specific_force"]

#: A fix older than this makes an estimate unhealthy [s].
GPS_TIMEOUT_S = 1.0


class StillAverage:
    """Mean specific force [m/s^2, body FLU] over `duration_s` of samples, from the
    first one `add` is given."""

    __slots__ = ("duration_s", "_sum", "_count", "_start_s")

    def __init__(self, duration_s: float):
        self.duration_s = duration_s
        self._sum = [0.0, 0.0, 0.0]
        self._count = 0
        self._start_s: float | None = None

    def add(self, imu: ImuSample) -> bool:
        """Take a sample; True once the samples cover `duration_s`."""
        if self._start_s is None:
            self._start_s = imu.time_s
        for i in range(3):
            self._sum[i] += imu.accel_m_s2[i]
        self._count += 1
        return imu.time_s - self._start_s >= self.duration_s

    def mean(self) -> tuple[float, float, float]:
        n = self._count
        return self._sum[0] / n, self._sum[1] / n, self._sum[2] / n


def level_from_specific_force(f) -> tuple[float, float]:
    """(roll, pitch) [rad] of a vehicle at rest whose accelerometer reads f [body FLU]."""
    fx, fy, fz = f
    # At rest f = R' (0, 0, g) = g (-sin pitch, cos pitch sin roll, cos pitch cos roll)
    return math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz))
