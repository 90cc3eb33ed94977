"""Taking off: the tilt a horizontal error may ask for until the vehicle flies
(`autopilot.core.FlightCore._tilt_limit`, PX4's MPC_TILTMAX_LND and MPC_TILTMAX_AIR), and
the flight that needed it."""
from __future__ import annotations

import math

import numpy as np
import pytest

import experiments.sensor_flight as sensor_flight
from autopilot import parameters
from autopilot.config import CONFIG_DIR
from autopilot.control.config import load_controller
from autopilot.control.law import MAX_TILT_ERROR_RAD
from autopilot.core import TAKEOFF_TILT_RAD, TILT_LIMIT_SLEW_RAD_S, FlightCore
from autopilot.estimation.select import load_estimator_config
from autopilot.messages import Setpoint
from autopilot.vehicle.params import load_vehicle
from experiments.robustness import Case
from sitl.wind import Mismatch, World

VEHICLE = load_vehicle()


def test_taking_off_the_tilt_an_error_asks_for_is_px4s_landing_tilt():
    core = FlightCore(VEHICLE, load_controller(), load_estimator_config(),
                      parameters.defaults(CONFIG_DIR))
    level = Setpoint(0.0, np.zeros(12), np.zeros(4))
    # GIVEN lifted off but not yet in the air: 12 deg (PX4's MPC_TILTMAX_LND)
    assert core._tilt_limit(True, level) == TAKEOFF_TILT_RAD == math.radians(12.0)
    # THEN in the air it rises at 0.2 rad/s to the law's 35 deg
    frames = 50                                   # 0.2 s at 250 Hz
    for _ in range(frames):
        limit = core._tilt_limit(False, level)
    assert limit == pytest.approx(TAKEOFF_TILT_RAD + TILT_LIMIT_SLEW_RAD_S * 0.2)
    for _ in range(5000):
        limit = core._tilt_limit(False, level)
    assert limit == MAX_TILT_ERROR_RAD
    # AND a reference leaning 30 deg into a wind (roll 30 deg) leaves it 15 deg of
    # PX4's 45 deg; one leaning 44 deg leaves it its floor of 5 deg
    leaning = np.zeros(12)
    leaning[6] = math.radians(30.0)
    assert core._tilt_limit(False, Setpoint(0.0, leaning, np.zeros(4))) == \
        pytest.approx(math.radians(15.0))
    leaning[6], leaning[7] = math.radians(30.0), math.radians(35.0)   # 44.1 deg tilted
    assert core._tilt_limit(False, Setpoint(0.0, leaning, np.zeros(4))) == \
        pytest.approx(math.radians(5.0))
    # AND back on the ground (landing) it is the landing tilt again
    assert core._tilt_limit(True, level) == TAKEOFF_TILT_RAD


def test_a_heavy_vehicle_takes_off_into_a_strong_wind_without_tipping():
    # GIVEN the default (the paper's LQR, without the observer), 30 % heavier than it
    # believes, an 8 m/s wind with light turbulence, rtk, from instance 1's field (the
    # process flight that tipped over at 0.2 m and was disarmed by the crash check)
    case = Case(world=World(wind_ned_m_s=(8.0, 0.0, 0.0), turbulence="light",
                            mismatch=Mismatch(mass_scale=1.3)))
    log, _, _ = sensor_flight.fly_with_sensors("rtk", 0, 2, instance=1, ground_s=3.0,
                                               make_simulation=case.simulation)
    q = log.true_quaternion
    tilt_deg = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1, 1)))
    height = log.true_position_m[:, 2] - log.true_position_m[0, 2]
    armed = log.armed > 0
    low = armed & (height < 0.5) & (log.time_s < log.time_s[armed][0] + 10.0)
    steady = sensor_flight.summary(log)["tracking_rms_m"]["xyz"]
    print(f"lift-off: largest tilt below 0.5 m {tilt_deg[low].max():.1f} deg; "
          f"steady RMS {1e3 * steady:.1f} mm; armed {armed.sum() * 0.004:.1f} s")
    # THEN below 0.5 m it leans at most the landing tilt and what the climb adds
    # (measured 14.9 deg; before the limit 37.1 deg, on its side, disarmed by the crash
    # check 4.1 s after arming)
    assert tilt_deg[low].max() < 20.0
    # AND it flies the mission and lands (armed 86.9 s), blown off the circle
    # by the wind it has no integrator for (572 mm), not lost
    assert armed.sum() * 0.004 > 80.0
    assert steady < 1.0
