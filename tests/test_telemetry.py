# test_telemetry.py - the ground-station messages: fields, units and signs through pymavlink
"""autopilot/telemetry.py: every builder is packed and decoded by pymavlink (so field
types and ranges are checked), then its fields are compared with hand-made values;
SYS_STATUS health from both estimators; StreamSchedule intervals; every stream packs
whatever a diverged estimate holds (NaN, inf, beyond float32), with the spec's values."""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pymap3d
import pytest

import still_samples
from autopilot import telemetry as T
from autopilot.config import CONFIG_DIR
from autopilot.control.trajectory import FlatOutput
from autopilot.cycle_stats import CycleHistogram, CycleLoad
from autopilot.estimation.complementary import ComplementaryEstimator, load_complementary_config
from autopilot.estimation.ekf import Ekf, load_ekf_config
from autopilot.links.mavlink import encoder, mavlink as M
from autopilot.messages import (BaroSample, BatterySample, EstimatorStatus, GpsFix, ImuSample,
                                MagSample, SensorHealth, Snapshot, StateEstimate)
from autopilot.mission.protocol import MissionServer
from autopilot.modes import FlightMode
from autopilot.telemetry_publisher import STREAMS, TelemetryPublisher
from autopilot.vehicle.frames import euler_to_quat, quat_to_euler

MAV, RX = encoder(1), encoder(255)
G = 9.8
ORIGIN = (47.397742, 8.545594, 488.0)
EKF_CFG = load_ekf_config()


def rt(msg):
    """`msg` packed by the autopilot's encoder and decoded by another: what a GCS sees."""
    out = RX.decode(bytearray(msg.pack(MAV)))
    assert out.get_type() == msg.get_type()
    return out


def estimate(roll=0.0, pitch=0.0, yaw=0.0, position=(0.0, 0.0, 0.0), velocity=(0.0, 0.0, 0.0),
             rates=(0.0, 0.0, 0.0), t=1.5, healthy=True) -> StateEstimate:
    """A StateEstimate in the paper's frames (ENU, FLU, yaw CCW from East)."""
    q = euler_to_quat(roll, pitch, yaw)
    return StateEstimate(t, position, velocity, q, quat_to_euler(q), rates, healthy)


# ---------------------------------------------------------------- ATTITUDE_QUATERNION

def _mavlink_euler(m):
    """(roll, pitch, yaw) [rad] of an ATTITUDE_QUATERNION, body FRD -> NED."""
    return quat_to_euler((m.q1, m.q2, m.q3, m.q4))


def test_attitude_quaternion_facing_north_is_mavlink_yaw_0():
    # GIVEN level, yaw 90 deg in ENU: facing North
    m = rt(T.attitude_quaternion(MAV, estimate(yaw=math.pi / 2)))
    # THEN MAVLink's quaternion is the identity: yaw 0 (north), level
    assert (m.q1, m.q2, m.q3, m.q4) == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-7)
    assert m.repr_offset_q == [0.0, 0.0, 0.0, 0.0] and m.time_boot_ms == 1500


def test_attitude_quaternion_facing_east_is_mavlink_yaw_90():
    m = rt(T.attitude_quaternion(MAV, estimate(yaw=0.0)))
    assert [math.degrees(a) for a in _mavlink_euler(m)] == pytest.approx([0, 0, 90], abs=1e-5)


def test_attitude_quaternion_nose_up_is_positive_pitch_and_right_down_positive_roll():
    # GIVEN facing North with the nose 0.2 rad up (FLU pitch -0.2: a positive FLU pitch
    # lowers the nose) and the right side 0.1 rad down (FLU roll +0.1)
    est = estimate(roll=0.1, pitch=-0.2, yaw=math.pi / 2, rates=(0.01, 0.02, 0.03))
    m = rt(T.attitude_quaternion(MAV, est))
    # THEN MAVLink says pitch +0.2, roll +0.1, yaw 0, as ATTITUDE does
    assert _mavlink_euler(m) == pytest.approx((0.1, 0.2, 0.0), abs=1e-6)
    a = rt(T.attitude(MAV, est))
    assert (a.roll, a.pitch, a.yaw) == pytest.approx(_mavlink_euler(m), abs=1e-6)
    # AND the body rates are FRD: p kept, q and r negated
    assert (m.rollspeed, m.pitchspeed, m.yawspeed) == pytest.approx((0.01, -0.02, -0.03))


# ---------------------------------------------------------------- GPS_RAW_INT

def test_gps_raw_int_carries_the_fix_in_the_specs_units():
    # GIVEN a fix moving 3 m/s north-east, climbing 0.5 m/s, 0.58 m / 0.94 m accuracy
    v = 3.0 / math.sqrt(2)
    fix = GpsFix(12.3, 47.3977421, 8.5455943, 490.123, (v, v, 0.5), 0.58, 0.94, 3, 10)
    m = rt(T.gps_raw_int(MAV, fix))
    # THEN lat/lon 1e7 deg, alt mm MSL, ground speed cm/s, course 45.00 deg in cdeg
    assert (m.lat, m.lon, m.alt) == (473977421, 85455943, 490123)
    assert (m.vel, m.cog, m.fix_type, m.satellites_visible) == (300, 4500, 3, 10)
    # AND the accuracy as h_acc / v_acc [mm]; eph / epv are DOPs, unknown: UINT16_MAX
    assert (m.h_acc, m.v_acc) == (580, 940)
    assert (m.eph, m.epv) == (65535, 65535)
    assert (m.alt_ellipsoid, m.vel_acc, m.hdg_acc, m.yaw) == (0, 0, 0, 0)
    assert m.time_usec == 12_300_000
    # AND back to SI the units round-trip
    assert (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3) == pytest.approx(
        (fix.lat_deg, fix.lon_deg, fix.alt_m), abs=1e-7)


def test_gps_raw_int_course_west_and_unknown_when_still():
    west = GpsFix(1.0, 47.0, 8.0, 400.0, (-2.0, 0.0, 0.0), 1.0, 1.0, 3, 7)
    assert rt(T.gps_raw_int(MAV, west)).cog == 27000
    still = GpsFix(1.0, 47.0, 8.0, 400.0, (0.001, 0.001, 0.0), 1.0, 1.0, 3, 7)
    m = rt(T.gps_raw_int(MAV, still))
    assert (m.cog, m.vel) == (65535, 0)


# ---------------------------------------------------------------- VFR_HUD

def test_vfr_hud_heading_climb_throttle_and_altitude():
    # GIVEN facing North-West (ENU yaw 135 deg), moving 3 m/s east and 4 m/s north,
    # climbing 1.5 m/s, 12 m above the origin, rotors at 0.555 of full
    est = estimate(yaw=math.radians(135.0), position=(5.0, -2.0, 12.0), velocity=(3.0, 4.0, 1.5))
    m = rt(T.vfr_hud(MAV, est, ORIGIN, 0.555))
    # THEN heading 315 deg (clockwise from north), ground speed 5 m/s (= airspeed, no
    # wind), throttle 56 %, climb +1.5 m/s, altitude MSL = origin's + 12 m
    assert (m.heading, m.throttle) == (315, 56)
    assert (m.groundspeed, m.airspeed, m.climb) == pytest.approx((5.0, 5.0, 1.5), rel=1e-6)
    alt = pymap3d.enu2geodetic(5.0, -2.0, 12.0, *ORIGIN)[2]
    assert m.alt == pytest.approx(float(alt), abs=1e-4) and m.alt == pytest.approx(500.0, abs=1e-3)


@pytest.mark.parametrize("yaw_enu_deg, heading", [(90.0, 0), (0.0, 90), (-90.0, 180),
                                                   (180.0, 270), (90.4, 0), (90.6, 359)])
def test_vfr_hud_heading_is_0_to_359_clockwise_from_north(yaw_enu_deg, heading):
    m = rt(T.vfr_hud(MAV, estimate(yaw=math.radians(yaw_enu_deg)), ORIGIN, 0.0))
    assert m.heading == heading


def test_vfr_hud_throttle_is_clamped_to_0_100():
    assert rt(T.vfr_hud(MAV, estimate(), ORIGIN, 1.3)).throttle == 100
    assert rt(T.vfr_hud(MAV, estimate(), ORIGIN, -0.1)).throttle == 0


# ---------------------------------------------------------------- BATTERY_STATUS

def test_battery_status_relays_the_measurement():
    # GIVEN the simulator's measurement of a 3S pack in hover
    sample = BatterySample(30.0, 11.923, 13.54, 112.4, 0.949, 4870.0)
    m = rt(T.battery_status(MAV, sample))
    # THEN id 0, all functions, LiPo, temperature unknown, pack voltage in cell 0 [mV]
    assert (m.id, m.battery_function, m.type, m.temperature) == (
        0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767)
    assert m.voltages == [11923] + [65535] * 9 and m.voltages_ext == [0, 0, 0, 0]
    # AND current [cA], consumed [mAh], energy [hJ], remaining [%], charge state OK
    assert (m.current_battery, m.current_consumed, m.energy_consumed, m.battery_remaining) == (
        1354, 112, 49, 95)
    assert (m.charge_state, m.time_remaining, m.mode, m.fault_bitmask) == (
        M.MAV_BATTERY_CHARGE_STATE_OK, 0, 0, 0)
    # AND it comes from the autopilot (its system id)
    assert m.get_srcSystem() == 1


def test_estimator_status_says_what_is_fit_to_fly_on_and_the_test_ratios():
    # GIVEN an estimate valid everywhere, its GPS velocity just refused (ratio 1.7)
    status = EstimatorStatus(12.5, True, True, True, True, 1.7, 0.36, 0.02, 0.11, 0.018, 0.027)
    m = rt(T.estimator_status(MAV, status))
    # THEN ESTIMATOR_STATUS carries the ratios as given, no range finder or airspeed, the
    # 1-sigma accuracies [m], the simulated time [us], and every flag of a full
    # solution with GPS_GLITCH (common.xml ESTIMATOR_STATUS_FLAGS)
    assert m.get_type() == "ESTIMATOR_STATUS" and m.time_usec == 12_500_000
    assert (m.vel_ratio, m.pos_horiz_ratio, m.pos_vert_ratio, m.mag_ratio) == pytest.approx(
        (1.7, 0.36, 0.02, 0.11))
    assert (m.hagl_ratio, m.tas_ratio) == (0.0, 0.0)
    assert (m.pos_horiz_accuracy, m.pos_vert_accuracy) == pytest.approx((0.018, 0.027))
    assert m.flags == (M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ
                       | M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_HORIZ_REL
                       | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS
                       | M.ESTIMATOR_PRED_POS_HORIZ_REL | M.ESTIMATOR_PRED_POS_HORIZ_ABS
                       | M.ESTIMATOR_GPS_GLITCH)
    # AND without a horizontal solution only the attitude and the height are claimed
    m = rt(T.estimator_status(MAV, EstimatorStatus(1.0, True, True, False, False, 0.0, 0.0,
                                                   0.1, 0.1, 5.0, 0.1)))
    assert m.flags == (M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_VERT
                       | M.ESTIMATOR_POS_VERT_ABS)


def test_battery_status_unknowns_and_charge_states():
    unknown = BatterySample(1.0, math.nan, math.nan, math.nan, math.nan)
    m = rt(T.battery_status(MAV, unknown))
    assert m.voltages == [65535] * 10
    assert (m.current_battery, m.current_consumed, m.energy_consumed, m.battery_remaining) == (
        -1, -1, -1, -1)
    assert m.charge_state == M.MAV_BATTERY_CHARGE_STATE_UNDEFINED
    states = [T.charge_state(BatterySample(0.0, 11.0, 10.0, 0.0, left))
              for left in (0.5, 0.15, 0.10, 0.07, 0.05, 0.0)]
    assert states == [M.MAV_BATTERY_CHARGE_STATE_OK, M.MAV_BATTERY_CHARGE_STATE_LOW,
                      M.MAV_BATTERY_CHARGE_STATE_LOW, M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                      M.MAV_BATTERY_CHARGE_STATE_EMERGENCY, M.MAV_BATTERY_CHARGE_STATE_EMERGENCY]
    # a 20S pack (84 V) does not fit one uint16 entry: the spec's split
    big = rt(T.battery_status(MAV, BatterySample(0.0, 84.0, 1.0, 0.0, 1.0)))
    assert big.voltages[:3] == [65534, 84000 - 65534, 65535]


# ---------------------------------------------------------------- AUTOPILOT_VERSION

def test_autopilot_version_claims_exactly_what_is_built():
    m = rt(T.autopilot_version(MAV, 1))
    expected = {M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT, M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                M.MAV_PROTOCOL_CAPABILITY_MAVLINK2}
    bits = {1 << k for k in range(64) if m.capabilities >> k & 1}
    assert bits == expected
    for absent in ("FTP", "TERRAIN", "MISSION_FENCE", "MISSION_RALLY", "PARAM_ENCODE_C_CAST",
                   "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_GLOBAL_INT", "FLIGHT_TERMINATION"):
        assert not m.capabilities & getattr(M, f"MAV_PROTOCOL_CAPABILITY_{absent}")
    # version 0.1.0, a development build: 0 << 24 | 1 << 16 | 0 << 8 | DEV (0)
    assert m.flight_sw_version == 0x00010000 == (1 << 16 | M.FIRMWARE_VERSION_TYPE_DEV)
    assert m.uid == T.vehicle_uid(1) and m.uid2 == [0] * 18
    # and instance 2 (system 3) is another vehicle
    assert rt(T.autopilot_version(MAV, 3)).uid == T.vehicle_uid(3) != m.uid


def test_the_version_is_the_projects_and_the_uid_is_stable_per_system():
    with open(CONFIG_DIR.parent / "pyproject.toml", "rb") as f:
        version = tomllib.load(f)["project"]["version"]
    assert ".".join(map(str, T.FLIGHT_SW_VERSION)) == version
    assert T.firmware_version(1, 14, 3, M.FIRMWARE_VERSION_TYPE_OFFICIAL) == 0x010E03FF
    with pytest.raises(ValueError):
        T.firmware_version(256, 0, 0)
    uids = [T.vehicle_uid(s) for s in (1, 2, 255)]
    assert uids == [T.vehicle_uid(s) for s in (1, 2, 255)]        # stable
    assert len(set(uids)) == 3 and all(0 < u < 2 ** 64 for u in uids)
    assert T.vehicle_uid(1) == 9042344268628916629                 # and across runs


# ---------------------------------------------------------------- MESSAGE_INTERVAL

def test_message_interval_and_stream_ids():
    # the interval as StreamSchedule.interval_s says it [s], sent in us; off is -1
    s = T.StreamSchedule(T.DEFAULT_RATES_HZ)
    m = rt(T.message_interval(MAV, M.MAVLINK_MSG_ID_ATTITUDE, s.interval_s("ATTITUDE")))
    assert (m.message_id, m.interval_us) == (30, 40_000)
    s.set_interval("ATTITUDE", -1.0)
    assert rt(T.message_interval(MAV, 30, s.interval_s("ATTITUDE"))).interval_us == -1
    assert rt(T.message_interval(MAV, 30, 0.0)).interval_us == 0
    assert T.STREAM_IDS[M.MAVLINK_MSG_ID_ATTITUDE] == "ATTITUDE"
    assert T.STREAM_IDS[M.MAVLINK_MSG_ID_BATTERY_STATUS] == "BATTERY_STATUS"
    assert set(T.STREAM_IDS.values()) == set(T.DEFAULT_RATES_HZ)
    assert all(getattr(M, f"MAVLINK_MSG_ID_{name}") == mid for mid, name in T.STREAM_IDS.items())


# ---------------------------------------------------------------- StreamSchedule

def _count(schedule, name, t0, seconds):
    """How often `name` is due over `seconds` of 4 ms frames from t0; the end time."""
    n, k = 0, 0
    steps = round(seconds / 0.004)
    for k in range(steps):
        n += name in schedule.due(t0 + k * 0.004)
    return n, t0 + steps * 0.004


def test_set_interval_changes_the_rate_and_disable_and_default_work():
    s = T.StreamSchedule(T.DEFAULT_RATES_HZ)
    # GIVEN the defaults: ATTITUDE at 25 Hz is due 250 times in 10 s
    n, t = _count(s, "ATTITUDE", 0.0, 10.0)
    assert n == 250 and s.interval_s("ATTITUDE") == pytest.approx(0.04)
    # WHEN set to 0.1 s THEN 100 in the next 10 s
    s.set_interval("ATTITUDE", 0.1)
    n, t = _count(s, "ATTITUDE", t, 10.0)
    assert n == 100 and s.interval_s("ATTITUDE") == 0.1
    # WHEN set faster than the frames (1 ms) THEN at most once a frame: 2500
    s.set_interval("ATTITUDE", 0.001)
    n, t = _count(s, "ATTITUDE", t, 10.0)
    assert n == 2500
    # WHEN disabled (0, or negative) THEN never, and the interval says so
    for off in (0.0, -1.0):
        s.set_interval("ATTITUDE", off)
        n, t = _count(s, "ATTITUDE", t, 10.0)
        assert n == 0 and s.interval_s("ATTITUDE") is None
    # WHEN back to the default (None) THEN 25 Hz again, and the others never changed
    s.set_interval("ATTITUDE", None)
    n, t = _count(s, "ATTITUDE", t, 10.0)
    assert n == 250
    assert _count(s, "SYS_STATUS", t, 10.0)[0] == 10


def test_set_interval_enables_a_stream_that_is_off_by_default_and_refuses_unknowns():
    s = T.StreamSchedule({"ATTITUDE": 25.0, "VFR_HUD": 0.0})
    assert s.interval_s("VFR_HUD") is None and _count(s, "VFR_HUD", 0.0, 1.0)[0] == 0
    s.set_interval("VFR_HUD", 0.5)
    assert _count(s, "VFR_HUD", 1.0, 10.0)[0] == 20
    s.set_interval("VFR_HUD", None)          # its default is off
    assert _count(s, "VFR_HUD", 11.0, 2.0)[0] == 0
    with pytest.raises(KeyError):
        s.set_interval("NO_SUCH", 1.0)
    with pytest.raises(KeyError):
        s.interval_s("NO_SUCH")
    with pytest.raises(ValueError):
        s.set_interval("ATTITUDE", math.nan)


def test_new_streams_have_modest_default_rates():
    r = T.DEFAULT_RATES_HZ
    assert (r["GPS_RAW_INT"], r["ATTITUDE_QUATERNION"], r["VFR_HUD"], r["BATTERY_STATUS"]) == (
        5.0, 10.0, 4.0, 1.0)


# ---------------------------------------------------------------- SYS_STATUS

GYRO, ACCEL, MAG = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO, M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                    M.MAV_SYS_STATUS_SENSOR_3D_MAG)
BARO, GPS = M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, M.MAV_SYS_STATUS_SENSOR_GPS
AHRS, BATTERY = M.MAV_SYS_STATUS_AHRS, M.MAV_SYS_STATUS_SENSOR_BATTERY
PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
SENSORS = GYRO | ACCEL | MAG | BARO | GPS
CONTROL = (M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


def _status(est, t, armed=False, battery=None):
    e = est.estimate()
    return rt(T.sys_status(MAV, est.sensor_health(t), e.healthy, armed, battery))


def _frames(est, t0, seconds, baro=True, mag=True, gps=True, north_m=0.0):
    """A still, level vehicle facing East (still_samples), 250 Hz; the GPS `north_m` off."""
    yaw = 0.0
    fix = tuple(float(v) for v in pymap3d.enu2geodetic(
        0.0, north_m, 0.0, still_samples.LAT0, still_samples.LON0, still_samples.ALT0))
    n = round(seconds * 250)
    for k in range(n):
        t = t0 + k / 250
        est.predict(ImuSample(t, still_samples.gravity_body(0.0, 0.0, yaw), (0.0, 0.0, 0.0)))
        if gps and k % 25 == 0:
            est.update_gps(GpsFix(t, *fix, (0.0, 0.0, 0.0), 0.01, 0.01, 3, 10))
        if k % 5 == 0:
            if baro:
                est.update_baro(BaroSample(t, still_samples.ALT0, 955.0))
            if mag:
                est.update_mag(MagSample(t, still_samples.field_body(
                    0.0, 0.0, yaw, EKF_CFG.mag_declination_deg)))
    return t0 + n / 250


def test_sys_status_sensor_health_follows_the_ekf():
    est = Ekf(EKF_CFG, G)
    # GIVEN 0.2 s of data: fresh, but the EKF is not initialised yet (uses none but the IMU)
    t = _frames(est, 0.0, 0.2)
    m = _status(est, t)
    # THEN every sensor and the AHRS are present and enabled, the IMU healthy, the rest
    # and the AHRS not; control present, not enabled while disarmed; no battery
    assert m.onboard_control_sensors_present == SENSORS | CONTROL | AHRS | PREARM
    assert m.onboard_control_sensors_enabled == SENSORS | AHRS | PREARM
    assert m.onboard_control_sensors_health == GYRO | ACCEL | CONTROL
    assert (m.voltage_battery, m.current_battery, m.battery_remaining) == (65535, -1, -1)
    # WHEN initialised THEN all healthy, AHRS too; armed: control enabled
    t = _frames(est, t, 1.0)
    m = _status(est, t, armed=True)
    assert m.onboard_control_sensors_health == SENSORS | CONTROL | AHRS
    assert m.onboard_control_sensors_enabled == SENSORS | AHRS | CONTROL | PREARM
    # WHEN the barometer stops for 0.6 s THEN only its bit drops (stale after 0.5 s)
    t = _frames(est, t, 0.6, baro=False)
    assert _status(est, t).onboard_control_sensors_health == (SENSORS & ~BARO) | CONTROL | AHRS
    t = _frames(est, t, 0.1)
    assert _status(est, t).onboard_control_sensors_health == SENSORS | CONTROL | AHRS
    # WHEN the GPS jumps 20 m north: fresh fixes, every one refused by the gate
    t = _frames(est, t, 0.8, north_m=20.0)
    assert _status(est, t).onboard_control_sensors_health & GPS     # under 1 s: still
    assert est.stats["gps_hpos"].rejected >= 7
    t = _frames(est, t, 0.4, north_m=20.0)
    m = _status(est, t)
    # THEN after 1 s of refusals the GPS bit drops; the estimate itself is still healthy
    # (it resets to the GPS only after 5 s)
    assert m.onboard_control_sensors_health == (SENSORS & ~GPS) | CONTROL | AHRS
    # WHEN the GPS comes back to where the vehicle is THEN it is healthy again
    t = _frames(est, t, 0.3)
    assert _status(est, t).onboard_control_sensors_health == SENSORS | CONTROL | AHRS
    # WHEN everything stops for 1.2 s (the time asked for is later than the data)
    m = _status(est, t + 1.2)
    # THEN every sensor is stale
    assert m.onboard_control_sensors_health & SENSORS == 0


def test_sensor_health_of_the_complementary_filter_is_fresh_once_in_use():
    est = ComplementaryEstimator(load_complementary_config(), G)
    t = _frames(est, 0.0, 0.2)
    assert est.sensor_health(t) == SensorHealth(t, True, True, False, False, False)
    t = _frames(est, t, 1.0)
    assert est.initialised
    assert est.sensor_health(t) == SensorHealth(t, True, True, True, True, True)
    t = _frames(est, t, 0.6, mag=False)
    assert est.sensor_health(t) == SensorHealth(t, True, True, False, True, True)
    last_imu = t - 1 / 250
    assert est.sensor_health() == est.sensor_health(last_imu)   # default: the IMU's time
    assert est.sensor_health().time_s == pytest.approx(last_imu)


def test_sys_status_battery_bits_and_values():
    def health(t):
        return SensorHealth(t, True, True, True, True, True)

    b = BatterySample(10.0, 11.923, 13.54, 112.0, 0.949)
    m = rt(T.sys_status(MAV, health(10.5), True, True, b))
    assert m.onboard_control_sensors_present & BATTERY and m.onboard_control_sensors_enabled & BATTERY
    assert m.onboard_control_sensors_health & BATTERY
    assert (m.voltage_battery, m.current_battery, m.battery_remaining) == (11923, 1354, 95)
    # a stale sample (1 s) or a critical charge: unhealthy, still present
    stale = rt(T.sys_status(MAV, health(11.0), True, True, b))
    assert stale.onboard_control_sensors_present & BATTERY
    assert not stale.onboard_control_sensors_health & BATTERY
    low = BatterySample(10.0, 10.2, 15.0, 2050.0, 0.068)
    m = rt(T.sys_status(MAV, health(10.0), True, True, low))
    assert not m.onboard_control_sensors_health & BATTERY and m.battery_remaining == 7
    # unknown current and remaining: -1 as the spec says
    m = rt(T.sys_status(MAV, None, True, True, BatterySample(1.0, 12.0, math.nan, math.nan,
                                                              math.nan)))
    assert (m.voltage_battery, m.current_battery, m.battery_remaining) == (12000, -1, -1)


def test_sys_status_without_sensor_health_follows_the_estimate():
    # sensors None: the five sensor bits follow the estimate's health
    healthy = rt(T.sys_status(MAV, None, True, False))
    assert healthy.onboard_control_sensors_health == SENSORS | CONTROL | AHRS
    sick = rt(T.sys_status(MAV, None, False, True, None, 3))
    assert sick.onboard_control_sensors_health == CONTROL
    assert sick.onboard_control_sensors_enabled == SENSORS | AHRS | CONTROL | PREARM
    assert sick.drop_rate_comm == 3


def test_sys_status_prearm_check_is_healthy_only_when_arming_would_pass():
    # GIVEN a healthy estimate: the pre-arm bit (MAVSDK's is_armable) is present and
    # enabled always, healthy exactly when the commander says arming would pass
    for armable in (False, True):
        m = rt(T.sys_status(MAV, None, True, False, armable=armable))
        assert m.onboard_control_sensors_present & PREARM
        assert m.onboard_control_sensors_enabled & PREARM
        assert bool(m.onboard_control_sensors_health & PREARM) is armable


# ---------------------------------------------------------------- absurd estimates

F32_MAX = 3.4028234663852886e38
EXTREMES = {"nan": math.nan, "+inf": math.inf, "-inf": -math.inf, "+1e39": 1e39,
            "-1e39": -1e39, "zero": 0.0}
_NAMES = tuple(EXTREMES)


def _absurd_snapshot(pick):
    """A Snapshot whose estimate, sensor health, GPS fix, battery sample, reference,
    home and estimator status take `pick(i)` for their i-th number (the rest as a flying vehicle has them:
    armed, home set, an origin: so every stream has something to say)."""
    numbers = (pick(i) for i in range(1000))

    def v():
        return next(numbers)

    def vec(k):
        return tuple(v() for _ in range(k))

    def arr():
        return np.array(vec(3))

    est = StateEstimate(v(), vec(3), vec(3), vec(4), vec(3), vec(3), False)
    ref = FlatOutput(arr(), arr(), arr(), arr(), v(), v())
    return Snapshot(2.0, est, ref, True, False, FlightMode.AUTO_MISSION,
                    M.MAV_LANDED_STATE_IN_AIR, True, arr(), ORIGIN,
                    SensorHealth(v(), True, True, True, True, True),
                    GpsFix(v(), v(), v(), v(), vec(3), v(), v(), v(), v()),
                    BatterySample(v(), v(), v(), v(), v(), v()),
                    0.5, 0, (), M.MISSION_STATE_ACTIVE, 1, False, 0.0, M.MAV_STATE_ACTIVE,
                    (True, True), EstimatorStatus(v(), True, True, True, True, *vec(6)))


def _publisher():
    return TelemetryPublisher(MAV, 1, MissionServer(MAV, system_id=1), CycleLoad(4000.0),
                              CycleHistogram())


CASES = {**{name: (lambda i, x=x: x) for name, x in EXTREMES.items()},
         # every number a different extreme, in turn (and shifted): NaN next to inf etc.
         "mixed": lambda i: EXTREMES[_NAMES[i % 6]],
         "mixed+1": lambda i: EXTREMES[_NAMES[(i + 1) % 6]]}


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("stream", sorted(STREAMS))
def test_every_stream_packs_whatever_the_estimate_fix_and_battery_hold(stream, case):
    # GIVEN a snapshot whose estimate (time too), fix, battery, reference and home are
    # all NaN, or +-inf, or beyond float32 (+-1e39), or 0, or a mix of them
    snap = _absurd_snapshot(CASES[case])
    # WHEN the stream is built
    msgs = _publisher().build(stream, snap)
    # THEN it says something (armed, origin and home set: no stream waits for data)
    assert msgs
    for msg in msgs:
        # AND each message packs (no struct.error, ValueError or OverflowError) and a
        # ground station decodes it as that message
        assert RX.decode(bytearray(msg.pack(MAV))).get_type() == msg.get_type()


def _fields(stream, value):
    msg, = _publisher().build(stream, _absurd_snapshot(lambda i: value))
    return RX.decode(bytearray(msg.pack(MAV)))


def test_nan_integers_become_the_specs_unknown_or_the_types_maximum():
    # GIVEN an estimate and a fix of NaN
    g = _fields("GLOBAL_POSITION_INT", math.nan)
    # THEN GLOBAL_POSITION_INT: heading UINT16_MAX (the spec's unknown); lat, lon and
    # altitudes INT32_MAX and speeds INT16_MAX (no unknown in the spec: the type's
    # maximum, outside any real figure); time_boot_ms 0
    assert g.hdg == 65535
    assert (g.lat, g.lon, g.alt, g.relative_alt) == (2**31 - 1,) * 4
    assert (g.vx, g.vy, g.vz) == (32767,) * 3 and g.time_boot_ms == 0
    # AND GPS_RAW_INT: speed, course UINT16_MAX and satellites UINT8_MAX (the spec's
    # unknowns), fix type NO_GPS, no timestamp, accuracy 0 (not given, as an extension
    # field left out reads)
    r = _fields("GPS_RAW_INT", math.nan)
    assert (r.vel, r.cog, r.satellites_visible) == (65535, 65535, 255)
    assert (r.fix_type, r.time_usec, r.h_acc, r.v_acc) == (M.GPS_FIX_TYPE_NO_GPS, 0, 0, 0)
    assert (r.lat, r.lon, r.alt) == (2**31 - 1,) * 3
    # AND VFR_HUD: heading INT16_MAX (outside 0..359), the floats NaN
    h = _fields("VFR_HUD", math.nan)
    assert h.heading == 32767 and all(math.isnan(x) for x in (h.groundspeed, h.alt, h.climb))
    # AND BATTERY_STATUS and SYS_STATUS: the spec's "not measured" values
    b = _fields("BATTERY_STATUS", math.nan)
    assert (b.current_battery, b.current_consumed, b.energy_consumed, b.battery_remaining) \
        == (-1, -1, -1, -1) and b.voltages == [65535] * 10
    s = _fields("SYS_STATUS", math.nan)
    assert (s.voltage_battery, s.current_battery, s.battery_remaining) == (65535, -1, -1)


def test_integers_beyond_their_type_are_clamped_with_their_sign():
    # GIVEN everything at -1e39 (ENU: down and south-west; NED velocity vn, ve = -1e39,
    # vd = +1e39)
    g = _fields("GLOBAL_POSITION_INT", -1e39)
    # THEN the speeds sit at int16's limits, each with its sign; the altitude at
    # int32's top (1.7e39 m from the Earth's centre is far above it, whichever way),
    # and the height above home 0 (home is at the same -1e39 m)
    assert (g.vx, g.vy, g.vz) == (-32768, -32768, 32767)
    assert (g.alt, g.relative_alt) == (2**31 - 1, 0)
    # AND latitude and longitude (from the geodetic inverse) are within their ranges
    assert abs(g.lat) <= 900_000_000 and abs(g.lon) <= 1_800_000_000
    # AND a fix at +1e39 clamps into int32 and uint16, its course known (finite
    # components: 45 deg), its time at uint64's end
    r = _fields("GPS_RAW_INT", 1e39)
    assert (r.lat, r.lon, r.alt) == (2**31 - 1,) * 3
    assert (r.vel, r.cog, r.satellites_visible, r.fix_type) == (65534, 4500, 254, 255)
    assert r.time_usec == 2**64 - 1
    low = _fields("GPS_RAW_INT", -1e39)
    assert (low.lat, low.lon, low.alt, low.time_usec, low.fix_type) == (-2**31,) * 3 + (0, 0)
    b = _fields("BATTERY_STATUS", 1e39)
    assert (b.current_battery, b.current_consumed, b.battery_remaining) == (32767, 2**31 - 1, 100)
    assert b.voltages[:3] == [65534, 65534, 65535]


def test_floats_beyond_float32_are_sent_as_the_infinity_they_round_to():
    # GIVEN a position and velocity of +1e39 (beyond float32's 3.4e38: struct 'f'
    # raises OverflowError for it)
    lp = _fields("LOCAL_POSITION_NED", 1e39)
    # THEN they go out as float32 rounds them, +-inf (NED: z = -up), not a made-up
    # finite figure
    assert (lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz) == (math.inf, math.inf, -math.inf,
                                                        math.inf, math.inf, -math.inf)
    # AND an infinite yaw has no heading: NaN (the angle wrap would raise on it)
    att = _fields("ATTITUDE", math.inf)
    assert math.isnan(att.yaw) and (att.roll, att.pitch) == (math.inf, -math.inf)
    # AND a value just inside float32's range is sent as it is (FLT_MAX itself)
    est = estimate(position=(F32_MAX, -F32_MAX, 3.0e38))
    m = rt(T.local_position(MAV, est))
    assert (m.x, m.y, m.z) == (-F32_MAX, F32_MAX, pytest.approx(-3.0e38, rel=1e-7))
