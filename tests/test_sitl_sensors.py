# test_sitl_sensors.py - the simulator's sensor models and their config, without sockets
"""sitl/sensors.py: IMU, magnetometer, barometer, GPS, the schedule, and sensors.toml."""
import dataclasses
import math
import re

import numpy as np
import pytest

import hilwire

from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.vehicle.frames import euler_to_quat, flu_to_frd
from autopilot.vehicle.params import load_vehicle
from sitl.dynamics import PlantConstants, hover_state, specific_force_body
from sitl.geodesy import GeodeticTrack, Home, enu_jacobian
from sitl.sensors import (FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, FIELDS_MAG, Barometer, BaroConfig,
                          GaussMarkov, Gps, Imu, Magnetometer, MagConfig, MagneticField,
                          SensorSuite, earth_field_ned, isa_altitude_m, isa_pressure_pa,
                          isa_temperature_c, load_sensor_config)
from sitl.server import Simulation

SENSORS_TOML = (CONFIG_DIR / "sensors.toml").read_text()
PERFECT = load_sensor_config("perfect")
NOISY = load_sensor_config("gps")
RTK = load_sensor_config("rtk")
ZERO_IMU = PERFECT.profile.imu
ZERO_GPS = PERFECT.profile.gps
ROOT_RATE = math.sqrt(250.0)   # per-sample sigma / noise density at the 250 Hz frame rate


def _rng(seed=0):
    return np.random.default_rng(seed)


# ---------------------------------------------------------------- IMU

def test_perfect_accel_is_the_specific_force_in_frd():
    # GIVEN a tilted, rotating vehicle in flight with uneven rotor speeds
    vehicle = load_vehicle()
    c = PlantConstants(vehicle)
    x = hover_state((1.0, 2.0, 5.0), (0.5, -0.2, 0.1))
    x[6:10] = euler_to_quat(0.2, -0.1, 0.7)
    x[10:13] = [0.3, -0.2, 0.1]
    w = [600.0, 650.0, 610.0, 640.0]
    f_flu = specific_force_body(x, w, c)
    # WHEN the perfect IMU samples it
    imu = Imu(PERFECT.profile.imu, _rng())
    reading = imu.sample(f_flu, tuple(x[10:13]))
    # THEN accel is the specific force and gyro the body rates, both in FRD, exactly
    assert reading[:3] == flu_to_frd(f_flu)
    assert reading[3:] == (0.3, 0.2, -0.1)
    assert all(type(v) is float for v in reading)


@pytest.mark.parametrize("profile", [PERFECT, RTK])
def test_imu_saturates_at_its_full_scale_range(profile):
    # GIVEN a vehicle spinning at 50 rad/s about x (a stopped rotor's tumble) and an
    # accelerometer pushed to 30 g (beyond the +-2000 deg/s and +-16 g of a MEMS part)
    imu = Imu(profile.profile.imu, _rng())
    reading = imu.sample((0.0, 30 * 9.80665, 0.0), (50.0, -50.0, 1.0))
    # THEN those axes read the range, sign kept (FLU -> FRD flips y and z), the rest is
    # the measurement
    g, a = math.radians(2000.0), 16 * 9.80665
    assert reading[1] == -a and reading[3] == g and reading[4] == g
    assert abs(reading[5] + 1.0) < 0.1 and abs(reading[0]) < 1.0


def test_imu_at_rest_on_the_ground_reads_minus_g_down():
    # GIVEN the vehicle resting on the ground, rotors stopped
    vehicle = load_vehicle()
    f_flu = specific_force_body(hover_state(), [0.0] * 4, PlantConstants(vehicle))
    # WHEN the perfect IMU samples it
    ax, ay, az, *_ = Imu(PERFECT.profile.imu, _rng()).sample(f_flu, (0.0, 0.0, 0.0))
    # THEN zacc = -g in FRD (the ground pushes up), x and y zero
    assert (ax, ay) == (0.0, 0.0)
    assert az == pytest.approx(-vehicle.gravity_m_s2)


def _imu(**kw):
    """An IMU config: the perfect one with the given fields set."""
    return dataclasses.replace(ZERO_IMU, **kw)


def test_imu_white_noise_sigma_is_the_density_times_root_rate_and_is_seeded():
    # GIVEN the gps profile's densities (4e-3 m/s^2/sqrt(Hz), 3.394e-4 rad/s/sqrt(Hz)), no
    # bias, no walk: per sample at 250 Hz 0.0632 m/s^2 and 5.37e-3 rad/s
    g = NOISY.profile.imu
    cfg = _imu(accel_noise_density=g.accel_noise_density, gyro_noise_density=g.gyro_noise_density)
    imu = Imu(cfg, _rng(7))
    # WHEN many samples are drawn
    samples = np.array([imu.sample((0.0, 0.0, 9.8), (0.0, 0.0, 0.0)) for _ in range(4000)])
    # THEN each axis has sigma = density x sqrt(250 Hz) (4000 samples: +-3.4 % at 3 sigma)
    # and zero mean
    expect = [0.004 * ROOT_RATE] * 3 + [0.0003394 * ROOT_RATE] * 3
    np.testing.assert_allclose(samples.std(axis=0), expect, rtol=0.05)
    np.testing.assert_allclose(samples.mean(axis=0), [0.0, 0.0, -9.8, 0.0, 0.0, 0.0],
                               atol=0.004)
    # AND the same seed gives the same first sample, another seed another one
    assert Imu(cfg, _rng(7)).sample((0.0, 0.0, 9.8), (0.0, 0.0, 0.0)) == tuple(samples[0])
    assert Imu(cfg, _rng(8)).sample((0.0, 0.0, 9.8), (0.0, 0.0, 0.0)) != tuple(samples[0])


def test_imu_turn_on_bias_is_drawn_once_per_seed_with_the_configured_sigma():
    # GIVEN an IMU with only a turn-on bias (the gps profile's 0.196 m/s^2, 0.0087 rad/s)
    cfg = _imu(accel_turn_on_bias_m_s2=0.196, gyro_turn_on_bias_rad_s=0.0087)
    # WHEN one IMU samples several times
    imu = Imu(cfg, _rng(3))
    readings = {imu.sample((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for _ in range(20)}
    # THEN its error is the same every time (drawn once) and equals its bias
    assert len(readings) == 1 and readings.pop() == imu.bias != (0.0,) * 6
    # AND over 3000 seeds the bias has the configured spread (+-4 % at 3 sigma)
    biases = np.array([Imu(cfg, _rng(s)).bias for s in range(3000)])
    np.testing.assert_allclose(biases.std(axis=0), [0.196] * 3 + [0.0087] * 3, rtol=0.06)
    np.testing.assert_allclose(biases.mean(axis=0) / np.array([0.196] * 3 + [0.0087] * 3),
                               0.0, atol=0.06)


def test_imu_bias_random_walk_variance_grows_linearly_with_time():
    # GIVEN IMUs with only the bias random walk (0.006 m/s^3/sqrt(Hz), 3.8785e-5 rad/s^2/sqrt(Hz))
    walks = np.array([0.006] * 3 + [3.8785e-5] * 3)
    cfg = _imu(accel_random_walk=0.006, gyro_random_walk=3.8785e-5)
    # WHEN 400 of them (seeds) sample for 2 s
    frames = 500
    runs = []
    for seed in range(400):
        imu = Imu(cfg, _rng(seed))
        runs.append([imu.sample((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for _ in range(frames)])
    err = np.array(runs) / walks          # [seed, frame, axis], in units of the walk
    # THEN at frame k (k + 1 steps of dt = 4 ms taken) the variance across seeds is
    # walk^2 x t: linear in t (6 axes x 400 seeds: +-9 % at 3 sigma)
    for k in (24, 124, 249, 499):
        t = (k + 1) / 250.0
        assert err[:, k, :].var() == pytest.approx(t, rel=0.1), k
    # AND the increments are independent of the past (a walk, not a settled process)
    d1 = err[:, 249, :] - err[:, 124, :]
    assert abs(np.corrcoef(d1.ravel(), err[:, 124, :].ravel())[0, 1]) < 0.06


def test_imu_vibration_grows_with_the_square_of_the_rotor_speed():
    # GIVEN an IMU with only vibration noise (0.5 m/s^2, 0.05 rad/s at full rotor speed)
    cfg = _imu(vibration_accel_m_s2=0.5, vibration_gyro_rad_s=0.05)

    def spread(ratio):
        imu = Imu(cfg, _rng(4))
        return np.array([imu.sample((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), ratio)
                         for _ in range(3000)]).std(axis=0)
    # THEN stopped rotors add nothing, half speed a quarter of the sigma, full speed all of it
    assert not spread(0.0).any()
    np.testing.assert_allclose(spread(0.5), [0.125] * 3 + [0.0125] * 3, rtol=0.07)
    np.testing.assert_allclose(spread(1.0), [0.5] * 3 + [0.05] * 3, rtol=0.07)


# ---------------------------------------------------------------- magnetometer

def test_earth_field_at_home_points_north_and_down():
    # GIVEN the shipped field: declination +3.55 deg, inclination +63.52 deg, 0.4836 gauss
    n, e, d = earth_field_ned(PERFECT.field)
    # THEN north and down are positive, east small and positive (east declination),
    # dip = atan(down / horizontal) = inclination, and the magnitude is the intensity
    assert n > 0 and d > 0 and 0 < e < 0.1 * n
    assert math.degrees(math.atan2(d, math.hypot(n, e))) == pytest.approx(63.52)
    assert math.degrees(math.atan2(e, n)) == pytest.approx(3.55)
    assert math.sqrt(n * n + e * e + d * d) == pytest.approx(0.4836)


@pytest.mark.parametrize("yaw_enu_deg, expect_frd", [
    # Facing North (paper yaw 90): body x = North, y = East, z = Down.
    (90.0, lambda n, e, d: (n, e, d)),
    # Facing East (paper yaw 0, the start): body x = East, y = South, z = Down.
    (0.0, lambda n, e, d: (e, -n, d)),
    # Facing West: body x = West, y = North.
    (180.0, lambda n, e, d: (-e, n, d)),
])
def test_level_magnetometer_reads_the_field_in_body_axes(yaw_enu_deg, expect_frd):
    # GIVEN a level vehicle at a heading, perfect magnetometer
    mag = Magnetometer(PERFECT.profile.mag, earth_field_ned(PERFECT.field), _rng())
    # WHEN it samples
    reading = mag.sample(euler_to_quat(0.0, 0.0, math.radians(yaw_enu_deg)))
    # THEN the NED field appears along the body FRD axes as the heading implies
    np.testing.assert_allclose(reading, expect_frd(*earth_field_ned(PERFECT.field)), atol=1e-12)


def test_magnetometer_upside_down_reads_the_down_component_negative():
    # GIVEN the vehicle rolled 180 deg (body z points up)
    mag = Magnetometer(PERFECT.profile.mag, earth_field_ned(PERFECT.field), _rng())
    # THEN the body z (FRD) component is minus the down component
    assert mag.sample(euler_to_quat(math.pi, 0.0, 0.0))[2] == pytest.approx(
        -earth_field_ned(PERFECT.field)[2])


# ---------------------------------------------------------------- barometer

def test_isa_pressure_at_home_altitude_matches_a_hand_calculation():
    # GIVEN 488 m AMSL
    # Hand calculation (ISA troposphere): T/T0 = 1 - 0.0065 * 488 / 288.15 = 0.9889918;
    # exponent g0 M / (R L) = 9.80665 * 0.0289644 / (8.3144598 * 0.0065) = 5.25588;
    # ln(0.9889918) * 5.25588 = -0.0110692 * 5.25588 = -0.0581778; exp(.) = 0.943482;
    # p = 1013.25 hPa * 0.943482 = 955.98 hPa. (955.5 hPa, quoted in the issue, would be
    # the ISA pressure at ~492 m.)
    # WHEN the ISA is evaluated
    # THEN it gives 955.98 hPa, and the inverse gives 488 m back
    assert isa_pressure_pa(488.0) / 100.0 == pytest.approx(955.98, abs=0.02)
    assert isa_altitude_m(isa_pressure_pa(488.0)) == pytest.approx(488.0, abs=1e-9)
    assert isa_pressure_pa(0.0) == 101325.0
    assert isa_temperature_c(488.0) == pytest.approx(15.0 - 0.0065 * 488.0)


def test_barometer_reports_pressure_and_matching_altitude():
    # GIVEN a perfect and a noisy barometer at 500 m
    perfect = Barometer(PERFECT.profile.baro, _rng())
    noisy = Barometer(BaroConfig(rate_hz=50.0, noise_m=0.1, drift_m=0.0,
                                  drift_time_constant_s=300.0), _rng(3))
    # WHEN they sample
    p_hpa, alt, temp = perfect.sample(500.0)
    readings = np.array([noisy.sample(500.0) for _ in range(3000)])
    # THEN the perfect one is exact, and the noisy one's pressure altitude has the 0.1 m
    # spread while its pressure stays consistent with it
    assert (p_hpa, alt) == (isa_pressure_pa(500.0) / 100.0, 500.0)
    assert temp == pytest.approx(isa_temperature_c(500.0))
    assert readings[:, 1].std() == pytest.approx(0.1, rel=0.07)
    np.testing.assert_allclose([isa_altitude_m(p * 100.0) for p in readings[:5, 0]],
                               readings[:5, 1], atol=1e-6)


# ---------------------------------------------------------------- GPS

def test_perfect_gps_at_rest_is_home_without_course():
    # GIVEN the perfect GPS at home, at rest
    track = GeodeticTrack(PERFECT.home)
    gps = Gps(PERFECT.profile.gps, _rng())
    # WHEN it samples
    fix = gps.sample(track.anchor(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), track)
    # THEN it reports home, zero velocity, no course, a 3D fix with 10 satellites, 1 cm
    home = PERFECT.home
    assert fix.lat_deg == pytest.approx(home.lat_deg, abs=1e-11)
    assert fix.lon_deg == pytest.approx(home.lon_deg, abs=1e-11)
    assert fix.alt_m == pytest.approx(home.alt_m, abs=1e-6)
    assert fix.vel_ned_m_s == (0.0, 0.0, -0.0) and fix.cog_deg is None
    assert (fix.fix_type, fix.satellites, fix.eph_m, fix.epv_m) == (3, 10, 0.01, 0.01)


@pytest.mark.parametrize("vel_enu, vel_ned, cog", [
    ((0.0, 2.0, 0.0), (2.0, 0.0, -0.0), 0.0),       # north
    ((3.0, 0.0, 1.0), (0.0, 3.0, -1.0), 90.0),      # east, climbing: vd negative
    ((-1.0, -1.0, 0.0), (-1.0, -1.0, -0.0), 225.0),  # south-west
])
def test_gps_velocity_is_ned_with_course_over_ground(vel_enu, vel_ned, cog):
    # GIVEN the perfect GPS and a true ENU velocity
    track = GeodeticTrack(PERFECT.home)
    fix = Gps(PERFECT.profile.gps, _rng()).sample(track.anchor(0.0, 0.0, 10.0), vel_enu, track)
    # THEN the velocity is in NED and the course is clockwise from north
    assert fix.vel_ned_m_s == pytest.approx(vel_ned)
    assert fix.cog_deg == pytest.approx(cog)
    assert fix.ground_speed_m_s == pytest.approx(math.hypot(vel_enu[0], vel_enu[1]))


def _north_east_up_m(fix, true):
    """Error of a fix in metres (north, east, up), by the home Jacobian."""
    (_, lat_n, _), (lon_e, _, _), _ = JAC
    return ((fix.lat_deg - true[0]) / lat_n, (fix.lon_deg - true[1]) / lon_e,
            fix.alt_m - true[2])


JAC = enu_jacobian(PERFECT.home)


def test_noisy_gps_white_noise_spreads_position_in_metres():
    # GIVEN the gps profile's white noise (0.3 m horizontal, 0.5 m vertical, 0.1 m/s), no bias
    cfg = dataclasses.replace(NOISY.profile.gps, horizontal_bias_m=0.0, vertical_bias_m=0.0)
    track = GeodeticTrack(NOISY.home)
    gps = Gps(cfg, _rng(5))
    true = track.anchor(0.0, 0.0, 0.0)
    # WHEN many fixes are taken at home
    fixes = [gps.sample(true, (0.0, 0.0, 0.0), track) for _ in range(3000)]
    # THEN north/east/up errors in metres and the velocity have the configured spread
    err = np.array([_north_east_up_m(f, true) for f in fixes])
    vn = np.array([f.vel_ned_m_s[0] for f in fixes])
    np.testing.assert_allclose(err.std(axis=0), [0.3, 0.3, 0.5], rtol=0.07)
    assert vn.std() == pytest.approx(0.1, rel=0.07)
    # AND eph/epv are the configured sigma
    assert (fixes[0].eph_m, fixes[0].epv_m) == (0.3, 0.5)


def _ensemble_gauss_markov(make, sample, lags, seeds=2000):
    """[seed, lag] values of a process: `make(rng)` builds it, `sample(it)` gives one value."""
    out = []
    for seed in range(seeds):
        it = make(_rng(seed))
        values = [sample(it) for _ in range(max(lags) + 1)]
        out.append([values[k] for k in lags])
    return np.array(out)


def test_gps_bias_is_gauss_markov_stationary_with_its_sigma_and_time_constant():
    # GIVEN GPS receivers with only the bias: 0.5 m horizontal, 0.8 m vertical (the gps
    # profile's), time constant shortened to 2 s (20 fixes at 10 Hz) to keep the test fast
    cfg = dataclasses.replace(ZERO_GPS, horizontal_bias_m=0.5, vertical_bias_m=0.8,
                              bias_time_constant_s=2.0)
    track = GeodeticTrack(PERFECT.home)
    true = track.anchor(0.0, 0.0, 0.0)
    lags = (0, 20, 40, 80)
    # WHEN 2000 of them (seeds) take 81 fixes each
    errors = _ensemble_gauss_markov(
        lambda rng: Gps(cfg, rng), lambda gps: _north_east_up_m(
            gps.sample(true, (0.0, 0.0, 0.0), track), true), lags)   # [seed, lag, axis]
    # THEN the spread is the configured sigma from the first fix on and stays there
    # (stationary; 2000 seeds: +-4.7 % at 3 sigma)
    for i in range(len(lags)):
        np.testing.assert_allclose(errors[:, i, :].std(axis=0), [0.5, 0.5, 0.8], rtol=0.07)
    # AND the correlation after a lag of tau is exp(-1), after 2 tau exp(-2), 4 tau ~0
    for i, expect in ((1, math.exp(-1.0)), (2, math.exp(-2.0)), (3, math.exp(-4.0))):
        r = np.corrcoef(errors[:, 0, :].ravel(), errors[:, i, :].ravel())[0, 1]
        assert r == pytest.approx(expect, abs=0.05), lags[i]


def test_gps_bias_enu_m_is_the_bias_in_the_last_fix():
    # GIVEN a receiver with only the gps profile's bias (no white noise)
    cfg = dataclasses.replace(ZERO_GPS, horizontal_bias_m=0.5, vertical_bias_m=0.8)
    track = GeodeticTrack(PERFECT.home)
    true = track.anchor(0.0, 0.0, 0.0)
    gps = Gps(cfg, _rng(7))
    # THEN before any fix it reports no bias
    assert gps.bias_enu_m == (0.0, 0.0, 0.0)
    for _ in range(3):
        # WHEN it takes a fix, THEN the fix's North / East / Up offset from the truth is
        # the bias it reports, East / North / Up (to the linearised geodesy's 1 mm)
        north, east, up = _north_east_up_m(gps.sample(true, (0.0, 0.0, 0.0), track), true)
        be, bn, bu = gps.bias_enu_m
        assert abs(be) + abs(bn) > 0.01
        np.testing.assert_allclose((north, east, up), (bn, be, bu), atol=1e-3)


def test_baro_drift_is_gauss_markov_with_its_sigma_and_time_constant():
    # GIVEN barometers with only the drift: 0.3 m, time constant 1 s (50 readings at 50 Hz)
    cfg = BaroConfig(rate_hz=50.0, noise_m=0.0, drift_m=0.3, drift_time_constant_s=1.0)
    # WHEN 2000 of them (seeds) read 101 times at 500 m
    alt = _ensemble_gauss_markov(lambda rng: Barometer(cfg, rng),
                                 lambda baro: baro.sample(500.0)[1] - 500.0, (0, 50, 100))
    # THEN the drift has the stationary sigma and correlation exp(-lag / tau)
    np.testing.assert_allclose(alt.std(axis=0), [0.3] * 3, rtol=0.07)
    assert np.corrcoef(alt[:, 0], alt[:, 1])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.06)
    assert np.corrcoef(alt[:, 0], alt[:, 2])[0, 1] == pytest.approx(math.exp(-2.0), abs=0.06)


def test_gauss_markov_with_zero_sigma_is_zero_and_draws_nothing():
    # GIVEN a zero-sigma process on a generator
    rng = _rng(0)
    state = rng.bit_generator.state
    gm = GaussMarkov(rng, (0.0, 0.0), 10.0, 0.1)
    # THEN it gives zeros and never draws
    assert [gm() for _ in range(5)] == [[0.0, 0.0]] * 5
    assert rng.bit_generator.state == state


# ---------------------------------------------------------------- schedule

def test_suite_updates_mag_and_baro_at_50_hz_and_keeps_the_last_values():
    # GIVEN the noisy suite (so that each update is a new value)
    suite = SensorSuite(NOISY, _rng(1))
    q = euler_to_quat(0.0, 0.0, 0.0)
    # WHEN frames 0..5 are sampled
    frames = [suite.hil_sensor(k, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0), q, 488.0) for k in range(6)]
    # THEN frame 0 and 5 carry every bit, frames 1..4 only accel and gyro
    imu_bits = FIELDS_ACCEL | FIELDS_GYRO
    assert [f[-1] for f in frames] == [imu_bits | FIELDS_MAG | FIELDS_BARO] + [imu_bits] * 4 + [
        imu_bits | FIELDS_MAG | FIELDS_BARO]
    assert imu_bits == 0x3F and FIELDS_MAG == 0x1C0 and FIELDS_BARO == 0x1A00
    # AND between updates the mag and baro fields hold the last reading, the IMU changes
    for f in frames[1:5]:
        assert f[6:13] == frames[0][6:13]
        assert f[0:3] != frames[0][0:3]
    assert frames[5][6:9] != frames[0][6:9]
    assert frames[0][10] == 0.0  # diff_pressure, never updated
    # AND GPS is due every 25th frame (10 Hz)
    assert [k for k in range(60) if suite.gps_due(k)] == [0, 25, 50]


def test_perfect_suite_draws_no_random_numbers():
    # GIVEN a generator and the perfect suite built on it
    rng = _rng(0)
    suite = SensorSuite(PERFECT, rng)
    state_before = rng.bit_generator.state
    # WHEN frames are sampled
    for k in range(30):
        suite.hil_sensor(k, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 488.0)
    # THEN the generator was not advanced (children are spawned, never drawn from here)
    assert rng.bit_generator.state == state_before


# ---------------------------------------------------------------- config

def _write(tmp_path, text):
    path = tmp_path / "sensors.toml"
    path.write_text(text)
    return path


def test_shipped_profiles_load_with_the_issues_figures():
    # GIVEN the shipped sensors.toml
    # THEN perfect has no noise, gps and rtk PX4 SITL's IMU and the issue's GPS, home is PX4's
    assert PERFECT.profiles == ("gps", "perfect", "rtk")
    p = PERFECT.profile
    assert set(dataclasses.astuple(p.imu)) == {0.0}
    assert (p.mag.noise_gauss, p.baro.noise_m, p.baro.drift_m) == (0.0,) * 3
    assert (p.gps.horizontal_noise_m, p.gps.vertical_noise_m, p.gps.horizontal_bias_m,
            p.gps.vertical_bias_m, p.gps.velocity_noise_m_s) == (0.0,) * 5
    assert p.gps.latency_s == 0.1     # exact values, but a receiver's latency
    for cfg in (NOISY, RTK):
        i = cfg.profile.imu
        assert (i.accel_noise_density, i.accel_turn_on_bias_m_s2, i.accel_random_walk,
                i.gyro_noise_density, i.gyro_turn_on_bias_rad_s, i.gyro_random_walk) == (
            0.004, 0.196, 0.006, 0.0003394, 0.0087, 3.8785e-5)
        assert (cfg.profile.mag.noise_gauss, cfg.profile.baro.noise_m) == (0.005, 0.1)
    g = NOISY.profile.gps
    assert (g.horizontal_noise_m, g.vertical_noise_m, g.horizontal_bias_m, g.vertical_bias_m,
            g.bias_time_constant_s, g.velocity_noise_m_s, g.latency_s) == (
        0.3, 0.5, 0.5, 0.8, 100.0, 0.1, 0.1)
    r = RTK.profile.gps
    assert (r.horizontal_noise_m, r.vertical_noise_m, r.horizontal_bias_m, r.vertical_bias_m,
            r.velocity_noise_m_s, r.latency_s) == (0.012, 0.018, 0.018, 0.027, 0.05, 0.1)
    assert r.eph_m == pytest.approx(0.0216, abs=1e-4)     # the issue's ~2 cm
    assert PERFECT.home == Home(47.397742, 8.545594, 488.0)


@pytest.mark.parametrize("profile, old, new, message", [
    ("gps", "noise_m = 0.1", "noise_m = -0.1", r"'profiles.gps.baro.noise_m' = -0.1 is outside"),
    ("gps", "gyro_noise_density = 0.0003394", 'gyro_noise_density = "x"',
     r"'profiles.gps.imu.gyro_noise_density' must be a number"),
    ("gps", "accel_turn_on_bias_m_s2 = 0.196", "accel_turn_on_bias_m_s2 = -0.196",
     r"'profiles.gps.imu.accel_turn_on_bias_m_s2' = -0.196 is outside"),
    ("perfect", "gyro_random_walk = 0.0", "gyro_random_walk = -1e-5",
     r"'profiles.perfect.imu.gyro_random_walk' = -1e-05 is outside"),
    ("perfect", "vibration_gyro_rad_s = 0.0", "vibration_gyro_rad_s = -0.1",
     r"'profiles.perfect.imu.vibration_gyro_rad_s' = -0.1 is outside"),
    ("perfect", "drift_time_constant_s = 300.0", "drift_time_constant_s = 0.0",
     r"'profiles.perfect.baro.drift_time_constant_s' = 0.0 is outside \(0.0"),
    ("gps", "drift_m = 0.3", "drift_m = true",
     r"'profiles.gps.baro.drift_m' must be a number"),
    ("gps", "horizontal_bias_m = 0.5", "horizontal_bias_m = -0.5",
     r"'profiles.gps.gps.horizontal_bias_m' = -0.5 is outside"),
    ("perfect", "bias_time_constant_s = 100.0", "bias_time_constant_s = 0",
     r"'profiles.perfect.gps.bias_time_constant_s' = 0.0 is outside \(0.0"),
    ("gps", "latency_s = 0.1                  # [s] PX4", "latency_s = 0.6 # PX4",
     r"'profiles.gps.gps.latency_s' = 0.6 is outside \[0.0, 0.5\]"),
    ("rtk", "vertical_bias_m = 0.027", 'vertical_bias_m = "1 cm"',
     r"'profiles.rtk.gps.vertical_bias_m' must be a number"),
    ("gps", "latency_s = 0.1                  # [s] PX4", "latency = 0.1 # PX4",
     r"missing key 'profiles.gps.gps.latency_s'"),
    ("perfect", "lat_deg = 47.397742", "lat_deg = 95.0", r"'home.lat_deg' = 95.0 is outside"),
    ("perfect", "inclination_deg = 63.52", "inclination_deg = 120.0",
     r"'magnetic_field.inclination_deg' = 120.0 is outside"),
    ("perfect", "rate_hz = 10.0", "rate_hz = 7.0",
     r"'profiles.perfect.gps.rate_hz' = 7.0 Hz must divide"),
    ("perfect", "satellites = 10", "satellites = 9.5",
     r"'profiles.perfect.gps.satellites' must be an integer"),
    ("gps", "accel_noise_density = 0.004", "accel_noise_m_s2 = 0.05",
     r"missing key 'profiles.gps.imu.accel_noise_density'"),
    ("gps", "[profiles.gps.imu]", "[profiles.gps.imu]\nbias_m_s2 = 0.1",
     r"unknown key 'profiles.gps.imu.bias_m_s2'"),
    ("gps", "[profiles.gps.imu]", "[profiles.gps.lidar]\nx = 1\n[profiles.gps.imu]",
     r"unknown sensor table 'profiles.gps.lidar'"),
])
def test_bad_sensor_value_names_its_key(tmp_path, profile, old, new, message):
    # GIVEN sensors.toml with one bad value (the first occurrence of `old` replaced)
    assert old in SENSORS_TOML
    path = _write(tmp_path, SENSORS_TOML.replace(old, new, 1))
    # WHEN the profile is loaded
    # THEN a ConfigError names the file and the dotted key
    with pytest.raises(ConfigError, match=message) as err:
        load_sensor_config(profile, path)
    assert str(path) in str(err.value)


def test_unknown_profile_lists_the_defined_ones():
    # GIVEN the shipped file
    # WHEN an undefined profile is asked for
    # THEN the error lists the defined profiles
    expected = "no sensor profile 'lidar' (defined: gps, perfect, rtk)"
    with pytest.raises(ConfigError, match=re.escape(expected)):
        load_sensor_config("lidar")


def test_config_dataclasses_are_the_models_inputs():
    # GIVEN a magnetometer built from an explicit config and field
    field = MagneticField(declination_deg=0.0, inclination_deg=0.0, intensity_gauss=0.5)
    mag = Magnetometer(MagConfig(rate_hz=50.0, noise_gauss=0.0), earth_field_ned(field), _rng())
    # WHEN level, facing north
    # THEN the whole field is along body x
    np.testing.assert_allclose(mag.sample(euler_to_quat(0.0, 0.0, math.pi / 2)), (0.5, 0.0, 0.0),
                               atol=1e-12)


# ---------------------------------------------------------------- GPS latency, eph/epv, seeds

def _with_gps(config, **kw):
    """`config` with its GPS settings changed."""
    profile = dataclasses.replace(config.profile,
                                  gps=dataclasses.replace(config.profile.gps, **kw))
    return dataclasses.replace(config, profile=profile)


def _moving_truth(k):
    """A made-up true state of frame k: geodetic position and ENU velocity, all distinct."""
    return ((47.4 + 1e-6 * k, 8.5 + 2e-6 * k, 500.0 + 0.01 * k * k),
            (0.1 * k, 2.0 - 0.05 * k, 0.5 + 0.001 * k * k))


@pytest.mark.parametrize("latency_s, frames", [(0.1, 25), (0.2, 50), (0.0, 0)])
def test_gps_reports_the_true_state_latency_s_ago(latency_s, frames):
    # GIVEN a noiseless suite whose GPS has a latency of a whole number of frames
    suite = SensorSuite(_with_gps(PERFECT, latency_s=latency_s), _rng())
    track = GeodeticTrack(PERFECT.home)
    for k in range(120):
        # WHEN the truth of every frame is recorded and a fix taken at frame k
        suite.record_truth(*_moving_truth(k))
        fix = suite.gps_sample(track)
        # THEN the fix is, exactly, the truth of frame k - latency / 4 ms (of frame 0 while
        # the history is shorter than the latency), velocity in NED
        (lat, lon, alt), (ve, vn, vu) = _moving_truth(max(0, k - frames))
        assert (fix.lat_deg, fix.lon_deg, fix.alt_m) == (lat, lon, alt), k
        assert fix.vel_ned_m_s == (vn, ve, -vu), k


def test_gps_latency_between_frames_interpolates_linearly():
    # GIVEN a latency of 50 ms = 12.5 frames, and no noise
    suite = SensorSuite(_with_gps(PERFECT, latency_s=0.05), _rng())
    track = GeodeticTrack(PERFECT.home)
    for k in range(40):
        suite.record_truth(*_moving_truth(k))
    # WHEN the fix of frame 39 is taken
    fix = suite.gps_sample(track)
    # THEN it is halfway between frames 26 and 27 (t - 50 ms = frame 26.5)
    (g0, v0), (g1, v1) = _moving_truth(26), _moving_truth(27)
    assert (fix.lat_deg, fix.lon_deg, fix.alt_m) == pytest.approx(
        [(a + b) / 2 for a, b in zip(g0, g1)], abs=1e-9)
    assert fix.vel_ned_m_s == pytest.approx(((v0[1] + v1[1]) / 2, (v0[0] + v1[0]) / 2,
                                             -(v0[2] + v1[2]) / 2))


def test_simulation_sends_the_delayed_gps_fix():
    # GIVEN the simulator with a noiseless 0.1 s GPS latency, moved between frames by hand
    sim = Simulation(load_vehicle(), _with_gps(PERFECT, latency_s=0.1), seed=0)
    truths = []
    for k in range(51):
        sim.x = list(sim.x)
        sim.x[1] = 0.2 * k         # north [m], 5 cm per frame
        sim.x[4] = 12.5            # v_north [m/s]
        datagrams = sim.datagrams()
        truths.append(sim.geodetic)
        sim.frame += 1
    # WHEN the HIL_GPS of frame 50 (GPS frames are every 25th) is decoded
    from pymavlink.dialects.v20 import common as mavlink
    msg = mavlink.MAVLink(None).parse_buffer(datagrams[0])[0]
    # THEN it carries the position of frame 25, not 50
    assert msg.get_type() == "HIL_GPS"
    assert msg.lat == round(truths[25][0] * 1e7) != round(truths[50][0] * 1e7)
    assert msg.vn == 1250


@pytest.mark.parametrize("config, eph_cm, epv_cm", [(PERFECT, 1, 1), (NOISY, 58, 94),
                                                    (RTK, 2, 3)])
def test_eph_epv_are_the_configured_sigma_in_cm(config, eph_cm, epv_cm):
    # GIVEN a shipped profile's GPS
    g = config.profile.gps
    track = GeodeticTrack(config.home)
    fix = Gps(g, _rng()).sample(track.anchor(0.0, 0.0, 0.0), (0.0, 0.0, 0.0), track)
    # THEN eph/epv are the position's total 1 sigma [m], at least 1 cm
    assert fix.eph_m == max(0.01, math.hypot(g.horizontal_noise_m, g.horizontal_bias_m))
    assert fix.epv_m == max(0.01, math.hypot(g.vertical_noise_m, g.vertical_bias_m))
    # AND HIL_GPS carries them in cm, as PX4 reads them, with a 3D fix
    (_, msg), = hilwire.Decoder().parse(
        hilwire.Encoder(1, 1).hil_gps(*Simulation._hil_gps(0, fix)))
    assert (msg.eph, msg.epv, msg.fix_type) == (eph_cm, epv_cm, 3)
    assert msg.satellites_visible == int(g.satellites)


def _run_suite(config, seed, frames=300):
    """Every HIL_SENSOR tuple and GPS fix of `frames` frames of a moving vehicle."""
    suite = SensorSuite(config, _rng(seed))
    track = GeodeticTrack(config.home)
    out = []
    for k in range(frames):
        geo, vel = _moving_truth(k)
        suite.record_truth(geo, vel)
        if suite.gps_due(k):
            fix = suite.gps_sample(track)
            out.append((fix.lat_deg, fix.lon_deg, fix.alt_m, *fix.vel_ned_m_s,
                        fix.ground_speed_m_s, fix.eph_m, fix.epv_m))
        q = euler_to_quat(0.01 * k, 0.0, 0.02 * k)
        out.append(suite.hil_sensor(k, (0.1, 0.0, 9.8), (0.0, 0.01, 0.0), q, geo[2], 0.6))
    return out


@pytest.mark.parametrize("config", [NOISY, RTK])
def test_same_seed_gives_byte_identical_sensor_output(config):
    # GIVEN two suites of a noisy profile on the same seed, one on another
    a, b, other = _run_suite(config, 11), _run_suite(config, 11), _run_suite(config, 12)
    # THEN every value is the same, to the last bit, and another seed differs
    assert repr(a) == repr(b)
    assert repr(a) != repr(other)
    # AND every value is a plain Python number (no numpy scalar reaches pymavlink)
    assert {type(v) for row in a for v in row} <= {float, int}


def test_perfect_suite_reports_the_truth_exactly():
    # GIVEN the perfect suite without its latency, and a moving vehicle
    out = _run_suite(_with_gps(PERFECT, latency_s=0.0), 0, frames=60)
    # THEN each GPS fix is the frame's truth, and the IMU exactly the specific force/rates
    fixes = [row for row in out if len(row) == 9]
    for k, row in zip((0, 25, 50), fixes):
        (lat, lon, alt), (ve, vn, vu) = _moving_truth(k)
        assert row[:6] == (lat, lon, alt, vn, ve, -vu)
    sensors = [row for row in out if len(row) == 14]
    assert all(row[:6] == (0.1, 0.0, -9.8, 0.0, -0.01, -0.0) for row in sensors)
