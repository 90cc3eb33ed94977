"""Complementary estimator on hand-made sensor samples."""
import math

import pytest

from autopilot.estimation.complementary import ComplementaryEstimator, load_complementary_config
from autopilot.messages import ImuSample
import still_samples
from still_samples import ALT0, G, LAT0, LON0

CFG = load_complementary_config()


def at_rest(est, seconds, *args, **kw):
    return still_samples.at_rest(est, seconds, *args, declination_deg=CFG.mag_declination_deg,
                                 **kw)


def test_initialises_level_and_heading_from_accelerometer_and_magnetometer():
    # GIVEN a vehicle resting with 5 deg roll, -3 deg pitch, facing 30 deg (CCW from East)
    est = ComplementaryEstimator(CFG, G)
    at_rest(est, 0.2, math.radians(5), math.radians(-3), math.radians(30))
    assert not est.initialised and not est.estimate().healthy
    at_rest(est, 1.0, math.radians(5), math.radians(-3), math.radians(30), t0=0.2)
    e = est.estimate()
    # THEN after init_time_s it knows its attitude, and its origin is the GPS fix
    assert e.healthy
    assert [math.degrees(a) for a in e.euler_rad] == pytest.approx([5, -3, 30], abs=0.05)
    assert est.origin == (LAT0, LON0, ALT0)
    assert e.position_m == pytest.approx((0, 0, 0), abs=1e-3)


def test_gps_moves_the_estimate_to_the_new_position():
    # GIVEN an initialised filter, WHEN the fixes say it is now 1 m north (still)
    est = ComplementaryEstimator(CFG, G)
    t = at_rest(est, 1.0)
    dlat = 1.0 / 111_200.0  # ~1 m of latitude
    at_rest(est, 5.0, t0=t, fix=(LAT0 + dlat, LON0, ALT0))
    # THEN the estimate follows (north = ENU y)
    assert est.estimate().position_m[1] == pytest.approx(1.0, abs=0.02)


def test_without_gps_the_estimate_turns_unhealthy():
    est = ComplementaryEstimator(CFG, G)
    t = at_rest(est, 1.0)
    for k in range(300):   # 1.2 s of IMU only
        est.predict(ImuSample(t + k / 250, (0.0, 0.0, G), (0.0, 0.0, 0.0)))
    assert not est.estimate().healthy


def test_gyro_rate_is_integrated_into_the_attitude():
    # GIVEN an initialised filter, WHEN the gyro reads 0.5 rad/s of yaw for 1 s
    cfg = type(CFG)(**{**CFG.__dict__, "heading_gain_1_s": 0.0})  # no mag pull-back
    est = ComplementaryEstimator(cfg, G)
    t = at_rest(est, 1.0)
    for k in range(250):
        est.predict(ImuSample(t + k / 250, (0.0, 0.0, G), (0.0, 0.0, 0.5)))
    # THEN yaw has advanced by 0.5 rad (the body rates come straight from the gyro)
    e = est.estimate()
    assert e.euler_rad[2] == pytest.approx(0.5, abs=1e-6)
    assert e.rates_rad_s == (0.0, 0.0, 0.5)
