# test_sitl_sensors.py - the simulator's sensor models and their config, without sockets
"""sitl/sensors.py: IMU, magnetometer, barometer, GPS, the schedule, and sensors.toml."""
import math
import re

import numpy as np
import pytest

from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.vehicle.frames import euler_to_quat, flu_to_frd
from autopilot.vehicle.params import load_vehicle
from sitl.dynamics import PlantConstants, hover_state, specific_force_body
from sitl.geodesy import GeodeticTrack, Home
from sitl.sensors import (FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, FIELDS_MAG, Barometer, BaroConfig,
                          Gps, Imu, Magnetometer, MagConfig, MagneticField, SensorSuite,
                          earth_field_ned, isa_altitude_m, isa_pressure_pa, isa_temperature_c,
                          load_sensor_config)

SENSORS_TOML = (CONFIG_DIR / "sensors.toml").read_text()
PERFECT = load_sensor_config("perfect")
NOISY = load_sensor_config("gps")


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


def test_imu_at_rest_on_the_ground_reads_minus_g_down():
    # GIVEN the vehicle resting on the ground, rotors stopped
    vehicle = load_vehicle()
    f_flu = specific_force_body(hover_state(), [0.0] * 4, PlantConstants(vehicle))
    # WHEN the perfect IMU samples it
    ax, ay, az, *_ = Imu(PERFECT.profile.imu, _rng()).sample(f_flu, (0.0, 0.0, 0.0))
    # THEN zacc = -g in FRD (the ground pushes up), x and y zero
    assert (ax, ay) == (0.0, 0.0)
    assert az == pytest.approx(-vehicle.gravity_m_s2)


def test_noisy_imu_has_the_configured_spread_and_is_seeded():
    # GIVEN the gps profile's IMU (0.05 m/s^2, 0.005 rad/s)
    cfg = NOISY.profile.imu
    imu = Imu(cfg, _rng(7))
    # WHEN many samples are drawn
    samples = np.array([imu.sample((0.0, 0.0, 9.8), (0.0, 0.0, 0.0)) for _ in range(4000)])
    # THEN each axis has the configured standard deviation (4000 samples: +-3.4 % at 3 sigma)
    # and zero mean
    np.testing.assert_allclose(samples.std(axis=0), [0.05] * 3 + [0.005] * 3, rtol=0.05)
    np.testing.assert_allclose(samples.mean(axis=0), [0.0, 0.0, -9.8, 0.0, 0.0, 0.0],
                               atol=0.003)
    # AND the same seed gives the same first sample, another seed another one
    assert Imu(cfg, _rng(7)).sample((0.0, 0.0, 9.8), (0.0, 0.0, 0.0)) == tuple(samples[0])
    assert Imu(cfg, _rng(8)).sample((0.0, 0.0, 9.8), (0.0, 0.0, 0.0)) != tuple(samples[0])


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
    noisy = Barometer(BaroConfig(rate_hz=50.0, noise_m=0.1), _rng(3))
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


def test_noisy_gps_spreads_position_in_metres():
    # GIVEN the gps profile (0.5 m horizontal, 0.8 m vertical, 0.1 m/s)
    track = GeodeticTrack(NOISY.home)
    gps = Gps(NOISY.profile.gps, _rng(5))
    true = track.anchor(0.0, 0.0, 0.0)
    # WHEN many fixes are taken at home
    fixes = [gps.sample(true, (0.0, 0.0, 0.0), track) for _ in range(3000)]
    # THEN north/east/up errors in metres and the velocity have the configured spread
    north = np.array([(f.lat_deg - true[0]) * 111_180.0 for f in fixes])
    up = np.array([f.alt_m - true[2] for f in fixes])
    vn = np.array([f.vel_ned_m_s[0] for f in fixes])
    assert north.std() == pytest.approx(0.5, rel=0.07)
    assert up.std() == pytest.approx(0.8, rel=0.07)
    assert vn.std() == pytest.approx(0.1, rel=0.07)
    assert (fixes[0].eph_m, fixes[0].epv_m) == (0.5, 0.8)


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
    # THEN perfect has no noise, gps the issue's white noise, and home is PX4's
    assert PERFECT.profiles == ("gps", "perfect", "rtk")
    p = PERFECT.profile
    assert (p.imu.accel_noise_m_s2, p.imu.gyro_noise_rad_s, p.mag.noise_gauss, p.baro.noise_m,
            p.gps.horizontal_noise_m, p.gps.vertical_noise_m, p.gps.velocity_noise_m_s) == (0,) * 7
    g = NOISY.profile
    assert (g.imu.accel_noise_m_s2, g.imu.gyro_noise_rad_s, g.mag.noise_gauss, g.baro.noise_m,
            g.gps.horizontal_noise_m, g.gps.vertical_noise_m, g.gps.velocity_noise_m_s) == (
        0.05, 0.005, 0.005, 0.1, 0.5, 0.8, 0.1)
    assert PERFECT.home == Home(47.397742, 8.545594, 488.0)
    assert load_sensor_config("rtk").profile.gps.horizontal_noise_m == 0.02


@pytest.mark.parametrize("profile, old, new, message", [
    ("gps", "noise_m = 0.1", "noise_m = -0.1", r"'profiles.gps.baro.noise_m' = -0.1 is outside"),
    ("gps", "gyro_noise_rad_s = 0.005", 'gyro_noise_rad_s = "x"',
     r"'profiles.gps.imu.gyro_noise_rad_s' must be a number"),
    ("perfect", "lat_deg = 47.397742", "lat_deg = 95.0", r"'home.lat_deg' = 95.0 is outside"),
    ("perfect", "inclination_deg = 63.52", "inclination_deg = 120.0",
     r"'magnetic_field.inclination_deg' = 120.0 is outside"),
    ("perfect", "rate_hz = 10.0", "rate_hz = 7.0",
     r"'profiles.perfect.gps.rate_hz' = 7.0 Hz must divide"),
    ("perfect", "satellites = 10", "satellites = 9.5",
     r"'profiles.perfect.gps.satellites' must be an integer"),
    ("gps", "accel_noise_m_s2 = 0.05", "accel_noise = 0.05",
     r"missing key 'profiles.gps.imu.accel_noise_m_s2'"),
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
