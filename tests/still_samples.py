# still_samples.py - hand-made sensor samples of a vehicle at rest, for estimator tests
"""A still vehicle with an exact accelerometer, gyro, magnetometer, barometer and GPS.

World ENU, body FLU, as the estimators take them. The field is PX4 SITL's Zurich one in
shape (inclination 63 deg, 0.48 gauss) with the declination the test chooses.
"""
from __future__ import annotations

import math

from autopilot.messages import BaroSample, GpsFix, ImuSample, MagSample
from autopilot.vehicle.frames import euler_to_quat, quat_to_rotation

G = 9.8
LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0
INCLINATION = math.radians(63.0)


def field_body(roll, pitch, yaw, declination_deg):
    """Earth field in body FLU [gauss] for an attitude (ENU world)."""
    bearing = math.pi / 2 - math.radians(declination_deg)   # from East, CCW
    h = 0.48 * math.cos(INCLINATION)
    world = (h * math.cos(bearing), h * math.sin(bearing), -0.48 * math.sin(INCLINATION))
    r = quat_to_rotation(euler_to_quat(roll, pitch, yaw))
    return tuple(sum(r[i][j] * world[i] for i in range(3)) for j in range(3))


def gravity_body(roll, pitch, yaw):
    r = quat_to_rotation(euler_to_quat(roll, pitch, yaw))
    return tuple(r[2][j] * G for j in range(3))   # specific force at rest: +g up


def at_rest(est, seconds, roll=0.0, pitch=0.0, yaw=0.0, t0=0.0, fix=None,
            declination_deg=0.0, accuracy_m=0.01):
    """Feed `seconds` of a still vehicle at 250 Hz (GPS 10 Hz, baro and mag 50 Hz), in
    the autopilot's order (IMU, then the other sensors of the frame); returns the end time."""
    fix = fix or (LAT0, LON0, ALT0)
    n = round(seconds * 250)
    for k in range(n):
        t = t0 + k / 250
        est.predict(ImuSample(t, gravity_body(roll, pitch, yaw), (0.0, 0.0, 0.0)))
        if k % 25 == 0:
            est.update_gps(GpsFix(t, *fix, (0.0, 0.0, 0.0), accuracy_m, accuracy_m, 3, 10))
        if k % 5 == 0:
            est.update_baro(BaroSample(t, fix[2], 955.0))
            est.update_mag(MagSample(t, field_body(roll, pitch, yaw, declination_deg)))
    return t0 + n / 250
