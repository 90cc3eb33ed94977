# telemetry.py - the messages a ground station sees, built from estimate and reference
"""Telemetry messages in MAVLink's frames (NED/FRD), scheduled on the simulated clock.

Pure functions ``f(mav, ...) -> message`` (``mav`` the link's pymavlink encoder; the
caller sends), each message's fields and units as MAVLink's common.xml defines them.
Conversions go through ``autopilot.vehicle.frames``; geodetic positions through
``autopilot.vehicle.geodetic``
about the estimator's origin. `StreamSchedule` says which streams are due; its rates can
be changed per stream (SET_MESSAGE_INTERVAL), `STREAM_IDS` maps message ids to streams.

Every builder packs whatever the estimate, fix or battery sample holds (NaN, +-inf,
values far beyond any field's range: a diverged estimate must not stop the telemetry
and the frame path with it). Integer fields are rounded and clamped into their type's
range; NaN (and a timestamp that is not finite) becomes the spec's "unknown" value
where the spec has one, else the type's maximum (MAVLink's own convention where it
names one for such a field: INT32_MAX for an unknown lat/lon/alt, INT16_MAX, UINT16_MAX
for others), which is outside every such field's valid range. Float fields carry NaN and
inf as they are, and a finite value beyond float32's range as the float32 it rounds to
(`_f32`: +-inf, what a C autopilot's cast gives; Python's struct raises OverflowError).
"""
from __future__ import annotations

import hashlib
import math

from autopilot.control.trajectory import FlatOutput
from autopilot.links.mavlink import mavlink
from autopilot.messages import (BatterySample, EstimatorStatus, GpsFix, SensorHealth,
                                StateEstimate)
from autopilot.vehicle.frames import (enu_to_ned, euler_enu_flu_to_ned_frd, flu_to_frd,
                                      quat_enu_flu_to_ned_frd)
from autopilot.vehicle.geodetic import local_frame

__all__ = ["StreamSchedule", "DEFAULT_RATES_HZ", "STREAM_IDS", "attitude", "local_position",
           "position_target", "global_position", "gps_global_origin", "home_position",
           "sys_status", "extended_sys_state", "heartbeat", "gps_raw_int",
           "attitude_quaternion", "vfr_hud", "battery_status", "charge_state",
           "autopilot_version", "message_interval", "firmware_version", "vehicle_uid",
           "estimator_status", "CAPABILITIES", "FLIGHT_SW_VERSION", "BATTERY_TIMEOUT_S",
           "BATTERY_THRESHOLDS"]

#: Stream rates on the simulated clock [Hz]. 25 Hz is enough to measure a flight to
#: well below a millimetre (positions come with velocities: Hermite interpolation),
#: and in lockstep at 8-20x every message costs both ends CPU, so the rest is modest:
#: ATTITUDE_QUATERNION says what ATTITUDE does (10 Hz), GPS_RAW_INT at half the
#: receiver's 10 Hz, VFR_HUD at QGroundControl's usual 4 Hz, BATTERY_STATUS 1 Hz,
#: ESTIMATOR_STATUS at PX4's 0.5 Hz.
DEFAULT_RATES_HZ = {
    "ATTITUDE": 25.0, "LOCAL_POSITION_NED": 25.0, "POSITION_TARGET_LOCAL_NED": 25.0,
    "GLOBAL_POSITION_INT": 10.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 1.0, "GPS_GLOBAL_ORIGIN": 1.0, "MISSION_CURRENT": 1.0,
    "NAMED_VALUE_FLOAT": 1.0, "GPS_RAW_INT": 5.0, "ATTITUDE_QUATERNION": 10.0,
    "VFR_HUD": 4.0, "BATTERY_STATUS": 1.0, "ESTIMATOR_STATUS": 0.5,
}

#: MAVLink message id -> stream name, for SET_MESSAGE_INTERVAL / MESSAGE_INTERVAL: every
#: stream is named after its message.
STREAM_IDS: dict[int, str] = {getattr(mavlink, f"MAVLINK_MSG_ID_{name}"): name
                              for name in DEFAULT_RATES_HZ}

#: The project's version (pyproject.toml), for AUTOPILOT_VERSION.
FLIGHT_SW_VERSION = (0, 1, 0)

#: What AUTOPILOT_VERSION claims, and nothing more: missions as MISSION_ITEM (legacy,
#: accepted) and MISSION_ITEM_INT, COMMAND_INT, parameters byte-wise (all REAL32, for
#: which byte-wise and C-cast are the same bytes), SET_POSITION_TARGET_LOCAL_NED, and
#: MAVLink 2. No FTP, terrain, fence or rally.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

#: A battery sample older than this makes the battery unhealthy in SYS_STATUS [s]
#: (the simulator sends one every 0.1 s).
BATTERY_TIMEOUT_S = 1.0
#: Remaining-charge thresholds of MAV_BATTERY_CHARGE_STATE LOW, CRITICAL, EMERGENCY:
#: PX4's defaults (BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05).
BATTERY_THRESHOLDS = (0.15, 0.07, 0.05)

_UINT16_MAX, _INT16_MAX, _INT32_MAX = 65535, 32767, 2**31 - 1
_INT16_MIN, _INT32_MIN, _UINT64_MAX = -2**15, -2**31, 2**64 - 1
#: The smallest magnitude that float32 rounds to infinity (FLT_MAX plus half an ulp,
#: round-to-nearest-even: FLT_MAX's mantissa is odd, so the tie goes up).
_F32_ROUNDS_TO_INF = 2.0**128 - 2.0**103

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
_PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
_CONTROL = (mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


class StreamSchedule:
    """Which streams are due at simulated time t: each at its own rate, no drift.

    Each stream runs on its own grid, multiples of its period from t = 0. `set_interval`
    changes a stream's period (or turns it off, or back to its default); a changed
    stream is due at the next `due` call and then on its new grid. Times are kept in
    whole microseconds (the frames' clock), so a grid point is hit exactly: in floats
    100000 x 1e-6 is just below 0.1 and the stream would slip a frame.
    """

    def __init__(self, rates_hz: dict[str, float]):
        self.default_period_us = {name: (_us(1.0 / hz) if hz > 0 else None)
                                  for name, hz in rates_hz.items()}
        self.period_us = {name: p for name, p in self.default_period_us.items()
                          if p is not None}
        self.next_us = {name: 0 for name in self.period_us}

    def set_interval(self, name: str, interval_s: float | None) -> None:
        """Send stream `name` every `interval_s` seconds (simulated); None: at its
        default rate; 0 or negative: not at all.

        Raises KeyError for a stream the schedule does not know, ValueError for NaN.
        """
        if name not in self.default_period_us:
            raise KeyError(f"no stream {name!r}")
        if interval_s is not None and math.isnan(interval_s):
            raise ValueError(f"interval of {name} is NaN")
        if interval_s is None:
            period = self.default_period_us[name]
        else:
            period = _us(interval_s) if 0 < interval_s < math.inf else None
        if not period:        # off (a period below half a microsecond is no period)
            self.period_us.pop(name, None)
            self.next_us.pop(name, None)
            return
        self.period_us[name] = period
        self.next_us[name] = 0   # due at the next call, then on the new grid

    def interval_s(self, name: str) -> float | None:
        """The stream's current period [s], None when it is off (KeyError: unknown)."""
        if name not in self.default_period_us:
            raise KeyError(f"no stream {name!r}")
        period = self.period_us.get(name)
        return None if period is None else period / 1e6

    def due(self, t_s: float) -> list[str]:
        t_us = _us(t_s)
        names = []
        for name, nxt in self.next_us.items():
            if t_us >= nxt:
                names.append(name)
                period = self.period_us[name]
                # Next slot after t, on the stream's own grid (a pause does not burst).
                self.next_us[name] = nxt + period * ((t_us - nxt) // period + 1)
        return names


def _us(t_s: float) -> int:
    return int(round(t_s * 1e6))


def _ms(t_s: float) -> int:
    """time_boot_ms [ms, uint32]: wraps as MAVLink's does (after 49.7 days); 0 when the
    time is not finite (no spec value for unknown)."""
    return int(round(t_s * 1000.0)) & 0xFFFFFFFF if math.isfinite(t_s) else 0


def _time_usec(t_s: float) -> int:
    """A time_usec field [us, uint64]: clamped, 0 when not finite (no spec value)."""
    return _int_or(t_s * 1e6, 0, _UINT64_MAX, 0) if math.isfinite(t_s) else 0


def _f32(v: float) -> float:
    """`v` as a float32 field holds it: NaN and inf as they are, a finite magnitude
    beyond float32's range the +-inf it rounds to (struct 'f' raises OverflowError
    instead; clamping to +-FLT_MAX would send a finite figure the vehicle never had,
    one a receiver's isfinite check would let through)."""
    v = float(v)
    return math.copysign(math.inf, v) if abs(v) >= _F32_ROUNDS_TO_INF else v


def _packable(msg):
    """`msg` with every float field (arrays too) as float32 holds it (`_f32`)."""
    for name, kind in zip(msg.fieldnames, msg.fieldtypes):
        if kind == "float":
            value = getattr(msg, name)
            setattr(msg, name, [_f32(v) for v in value] if isinstance(value, list)
                    else _f32(value))
    return msg


def _euler_ned(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """`euler_enu_flu_to_ned_frd`, with the yaw of a non-finite angle NaN (an infinite
    angle has no direction; the wrap would raise)."""
    if math.isfinite(yaw):
        return euler_enu_flu_to_ned_frd(roll, pitch, yaw)
    return roll, -pitch, math.nan


def _cdeg(yaw_ned_rad: float) -> int:
    """A heading [cdeg, 0..35999] of a NED yaw; UINT16_MAX (the spec's unknown) for a
    yaw that is not finite."""
    if not math.isfinite(yaw_ned_rad):
        return _UINT16_MAX
    return round(math.degrees(yaw_ned_rad) % 360.0 * 100.0) % 36000


def _deg_e7(deg: float) -> int:
    """lat/lon [degE7, int32]; INT32_MAX for NaN (no spec value here; MAVLink's unknown
    lat/lon where it names one, and beyond any latitude or longitude)."""
    return _int_or(deg * 1e7, _INT32_MIN, _INT32_MAX, _INT32_MAX)


def _mm(m: float) -> int:
    """An altitude [mm, int32]; INT32_MAX for NaN (as `_deg_e7`)."""
    return _int_or(m * 1000.0, _INT32_MIN, _INT32_MAX, _INT32_MAX)


def _cm_s(v: float) -> int:
    """A speed [cm/s, int16]; INT16_MAX for NaN (no spec value; the type's maximum)."""
    return _int_or(v * 100.0, _INT16_MIN, _INT16_MAX, _INT16_MAX)


def attitude(mav, est: StateEstimate):
    roll, pitch, yaw = _euler_ned(*est.euler_rad)
    p, q, r = flu_to_frd(est.rates_rad_s)
    return _packable(mav.attitude_encode(_ms(est.time_s), roll, pitch, yaw, p, q, r))


def local_position(mav, est: StateEstimate):
    x, y, z = enu_to_ned(est.position_m)
    vx, vy, vz = enu_to_ned(est.velocity_m_s)
    return _packable(mav.local_position_ned_encode(_ms(est.time_s), x, y, z, vx, vy, vz))


def position_target(mav, t_s: float, ref: FlatOutput):
    """The controller's reference: position, velocity and acceleration, yaw."""
    x, y, z = enu_to_ned(ref.position_m.tolist())
    vx, vy, vz = enu_to_ned(ref.velocity_m_s.tolist())
    ax, ay, az = enu_to_ned(ref.acceleration_m_s2.tolist())
    yaw = _euler_ned(0.0, 0.0, ref.yaw_rad)[2]
    return _packable(mav.position_target_local_ned_encode(
        _ms(t_s), mavlink.MAV_FRAME_LOCAL_NED, 0, x, y, z, vx, vy, vz, ax, ay, az,
        yaw, -ref.yaw_rate_rad_s))


def _geodetic(origin, enu):
    return local_frame(tuple(origin)).to_geodetic(float(enu[0]), float(enu[1]),
                                                  float(enu[2]))


def global_position(mav, est: StateEstimate, origin, home_up_m: float):
    lat, lon, alt = _geodetic(origin, est.position_m)
    vn, ve, vd = enu_to_ned(est.velocity_m_s)
    return mav.global_position_int_encode(
        _ms(est.time_s), _deg_e7(lat), _deg_e7(lon), _mm(alt),
        _mm(est.position_m[2] - home_up_m), _cm_s(vn), _cm_s(ve), _cm_s(vd),
        _cdeg(_euler_ned(*est.euler_rad)[2]))


def gps_global_origin(mav, origin, t_s: float):
    lat, lon, alt = origin
    return mav.gps_global_origin_encode(_deg_e7(lat), _deg_e7(lon), _mm(alt), _time_usec(t_s))


def home_position(mav, origin, home_enu_m, t_s: float):
    lat, lon, alt = _geodetic(origin, home_enu_m)
    x, y, z = enu_to_ned(tuple(float(v) for v in home_enu_m))
    return _packable(mav.home_position_encode(
        _deg_e7(lat), _deg_e7(lon), _mm(alt), x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
        _time_usec(t_s)))


_SENSOR_BITS = (("gyro", mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO),
                ("accel", mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL),
                ("mag", mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG),
                ("baro", mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE),
                ("gps", mavlink.MAV_SYS_STATUS_SENSOR_GPS))
_AHRS = mavlink.MAV_SYS_STATUS_AHRS
_BATTERY = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
_GEOFENCE = mavlink.MAV_SYS_STATUS_GEOFENCE


def _sensor_bits(sensors: SensorHealth) -> int:
    return sum(bit for name, bit in _SENSOR_BITS if getattr(sensors, name))


def sys_status(mav, sensors: SensorHealth | None, healthy: bool, armed: bool,
               battery: BatterySample | None = None, drop_rate_comm: int = 0,
               armable: bool = False, load_permille: int = 0,
               fence: tuple[bool, bool] = (False, True)):
    """SYS_STATUS: which sensors and controllers are present, enabled and healthy.

    Parameters
    ----------
    sensors : SensorHealth or None
        Gyro, accelerometer, magnetometer, absolute pressure and GPS, each present and
        enabled always, healthy as `sensors` says (fresh and in use by the estimator:
        ``estimator.sensor_health(t)``). None: all five healthy iff `healthy`.
    healthy : bool
        The estimate is fit to fly on: MAV_SYS_STATUS_AHRS healthy (present and
        enabled always).
    armed : bool
        The control bits (rate, attitude, altitude, position control, motor outputs)
        are present and healthy always, enabled while armed.
    battery : BatterySample, optional
        The newest battery measurement: voltage_battery [mV], current_battery [cA],
        battery_remaining [%] (else UINT16_MAX, -1, -1, "not sent"), and
        MAV_SYS_STATUS_SENSOR_BATTERY present and enabled, healthy while the sample is
        fresh (less than `BATTERY_TIMEOUT_S` older than ``sensors.time_s``; without
        `sensors`, always) and the charge above PX4's critical threshold.
    drop_rate_comm : int
        Dropped packets [c%].
    armable : bool
        Arming would pass its checks now: MAV_SYS_STATUS_PREARM_CHECK healthy (present
        and enabled always, as PX4 reports it; MAVSDK's ``is_armable`` reads it).
    load_permille : int
        The control cycle's share of its frame budget [permille, 0..1000].
    fence : (bool, bool)
        The geofence has a limit (MAV_SYS_STATUS_GEOFENCE present and enabled), and is
        not breached (healthy).
    """
    control = _CONTROL if armed else 0
    sensor_health = (_SENSORS if healthy else 0) if sensors is None else _sensor_bits(sensors)
    present = _SENSORS | _CONTROL | _AHRS | _PREARM
    enabled = _SENSORS | _AHRS | _PREARM | control
    health = sensor_health | _CONTROL | (_AHRS if healthy else 0) | (_PREARM if armable else 0)
    if fence[0]:
        present |= _GEOFENCE
        enabled |= _GEOFENCE
        health |= _GEOFENCE if fence[1] else 0
    voltage_mv, current_ca, remaining = _UINT16_MAX, -1, -1
    if battery is not None:
        present |= _BATTERY
        enabled |= _BATTERY
        fresh = sensors is None or sensors.time_s - battery.time_s < BATTERY_TIMEOUT_S
        if fresh and charge_state(battery) in (mavlink.MAV_BATTERY_CHARGE_STATE_OK,
                                               mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                                               mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED):
            health |= _BATTERY
        voltage_mv = _int_or(battery.voltage_v * 1000.0, 0, _UINT16_MAX - 1, _UINT16_MAX)
        current_ca = _int_or(battery.current_a * 100.0, -1, _INT16_MAX, -1)
        remaining = _int_or(battery.remaining_frac * 100.0, 0, 100, -1)
    return mav.sys_status_encode(present, enabled, health, load_permille, voltage_mv, current_ca,
                                 remaining, drop_rate_comm, 0, 0, 0, 0, 0)


def _int_or(v: float, lo: int, hi: int, unknown: int) -> int:
    """round(v) clamped into [lo, hi]; `unknown` for NaN."""
    if v != v:
        return unknown
    if math.isinf(v):
        return hi if v > 0 else lo
    i = round(v)
    return lo if i < lo else (hi if i > hi else i)


def gps_raw_int(mav, fix: GpsFix):
    """GPS_RAW_INT: the last fix the autopilot received, as the receiver gave it.

    lat/lon [degE7], alt [mm MSL], vel ground speed [cm/s], cog [cdeg 0..35999;
    UINT16_MAX below 5 mm/s, no course], fix_type, satellites_visible. eph/epv are
    dilutions of precision (HDOP/VDOP x 100): not known here, so UINT16_MAX; the
    receiver's stated accuracy goes where the spec puts it, h_acc/v_acc [mm].
    alt_ellipsoid, vel_acc, hdg_acc, yaw: 0 (not known; yaw 0 = no GPS yaw).
    time_usec: when it arrived, on the simulated clock [us].
    """
    ve, vn, _ = fix.velocity_enu_m_s
    speed = math.hypot(ve, vn)
    # no course below 5 mm/s, nor with a component that is not finite (NaN or inf speed)
    cog = _cdeg(math.atan2(ve, vn)) if 0.005 <= speed < math.inf else _UINT16_MAX
    return mav.gps_raw_int_encode(
        _time_usec(fix.time_s), _int_or(fix.fix_type, 0, 255, mavlink.GPS_FIX_TYPE_NO_GPS),
        _deg_e7(fix.lat_deg), _deg_e7(fix.lon_deg), _mm(fix.alt_m), _UINT16_MAX, _UINT16_MAX,
        _int_or(speed * 100.0, 0, _UINT16_MAX - 1, _UINT16_MAX), cog,
        _int_or(fix.satellites, 0, 254, 255), 0,
        _int_or(fix.eph_m * 1000.0, 0, 2**32 - 1, 0), _int_or(fix.epv_m * 1000.0, 0, 2**32 - 1, 0),
        0, 0, 0)


def attitude_quaternion(mav, est: StateEstimate):
    """ATTITUDE_QUATERNION: body FRD -> NED (w, x, y, z), body rates FRD [rad/s];
    repr_offset_q zeros (not supported)."""
    w, x, y, z = quat_enu_flu_to_ned_frd(est.quaternion)
    p, q, r = flu_to_frd(est.rates_rad_s)
    return _packable(mav.attitude_quaternion_encode(_ms(est.time_s), w, x, y, z, p, q, r,
                                                    [0.0] * 4))


def vfr_hud(mav, est: StateEstimate, origin, throttle_frac: float):
    """VFR_HUD: airspeed = groundspeed (no wind, horizontal [m/s]), heading [deg,
    0..359, 0 = north], throttle [%, 0..100] = `throttle_frac` (the mean rotor command,
    0..1) x 100, alt [m MSL] of the estimate about `origin` (lat, lon [deg], alt
    [m AMSL]: send once the origin is set), climb [m/s, up positive]."""
    ve, vn, vu = est.velocity_m_s
    speed = math.hypot(ve, vn)
    yaw = _euler_ned(*est.euler_rad)[2]
    # int16 with no unknown in the spec: INT16_MAX, outside 0..359, for no heading
    heading = round(math.degrees(yaw)) % 360 if math.isfinite(yaw) else _INT16_MAX
    throttle = _int_or(throttle_frac * 100.0, 0, 100, 0)
    alt = _geodetic(origin, est.position_m)[2]
    return _packable(mav.vfr_hud_encode(speed, speed, heading, throttle, alt, vu))


def charge_state(sample: BatterySample) -> int:
    """MAV_BATTERY_CHARGE_STATE of the remaining charge, PX4's default thresholds
    (`BATTERY_THRESHOLDS`); UNDEFINED when the remaining charge is unknown."""
    left = sample.remaining_frac
    if left != left:
        return mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED
    low, critical, emergency = BATTERY_THRESHOLDS
    if left <= emergency:
        return mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY
    if left <= critical:
        return mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL
    if left <= low:
        return mavlink.MAV_BATTERY_CHARGE_STATE_LOW
    return mavlink.MAV_BATTERY_CHARGE_STATE_OK


#: ESTIMATOR_STATUS_FLAGS for what an EstimatorStatus says is fit to fly on
_EST_VERTICAL = mavlink.ESTIMATOR_VELOCITY_VERT | mavlink.ESTIMATOR_POS_VERT_ABS
_EST_HORIZONTAL = (mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_POS_HORIZ_REL
                   | mavlink.ESTIMATOR_POS_HORIZ_ABS | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL
                   | mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS)


def estimator_status(mav, status: EstimatorStatus):
    """ESTIMATOR_STATUS: time_usec (simulated), the flags of what is fit to fly on
    (ATTITUDE; VELOCITY_VERT and POS_VERT_ABS; VELOCITY_HORIZ, POS_HORIZ_REL/ABS and
    PRED_POS_HORIZ_REL/ABS; GPS_GLITCH while the newest GPS measurement is refused),
    the innovation test ratios as PX4's EKF2 sends them (innovation^2 / (gate^2 x its
    variance): above 1 refused), hagl and tas ratios 0 (no range finder, no airspeed),
    and the position's 1-sigma accuracy [m]."""
    flags = ((mavlink.ESTIMATOR_ATTITUDE if status.attitude else 0)
             | (_EST_VERTICAL if status.vertical else 0)
             | (_EST_HORIZONTAL if status.horizontal else 0)
             | (mavlink.ESTIMATOR_GPS_GLITCH if status.gps_refused else 0))
    return _packable(mav.estimator_status_encode(
        _time_usec(status.time_s), flags, status.vel_ratio, status.pos_horiz_ratio,
        status.pos_vert_ratio, status.mag_ratio, 0.0, 0.0, status.pos_horiz_accuracy_m,
        status.pos_vert_accuracy_m))


def battery_status(mav, sample: BatterySample, battery_id: int = 0):
    """BATTERY_STATUS of the vehicle's own battery (the simulator's measurement relayed):
    id `battery_id`, all functions, LiPo, temperature unknown (INT16_MAX), the pack
    voltage in voltages[0] [mV] (cells not measured; above 65.534 V the rest in the next
    entry, as the spec says), the others UINT16_MAX; current [cA], consumed [mAh],
    energy [hJ], remaining [%] (-1 for each unknown); time_remaining 0 (no estimate),
    charge_state from the remaining charge (`charge_state`)."""
    mv = _int_or(sample.voltage_v * 1000.0, 0, 2 * (_UINT16_MAX - 1), -1)
    voltages = [_UINT16_MAX] * 10
    if mv >= 0:
        voltages[0] = min(mv, _UINT16_MAX - 1)
        if mv > voltages[0]:
            voltages[1] = mv - voltages[0]
    return mav.battery_status_encode(
        battery_id, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
        _INT16_MAX, voltages, _int_or(sample.current_a * 100.0, -1, _INT16_MAX, -1),
        _int_or(sample.consumed_mah, 0, _INT32_MAX, -1),
        _int_or(sample.energy_j * 0.01, 0, _INT32_MAX, -1),
        _int_or(sample.remaining_frac * 100.0, 0, 100, -1), 0, charge_state(sample),
        [0, 0, 0, 0], mavlink.MAV_BATTERY_MODE_UNKNOWN, 0)


def firmware_version(major: int, minor: int, patch: int,
                     kind: int = mavlink.FIRMWARE_VERSION_TYPE_DEV) -> int:
    """A version as AUTOPILOT_VERSION.flight_sw_version encodes it (PX4's way):
    major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE."""
    for part in (major, minor, patch, kind):
        if not 0 <= part <= 255:
            raise ValueError(f"version part {part} does not fit a byte")
    return major << 24 | minor << 16 | patch << 8 | kind


def vehicle_uid(system_id: int) -> int:
    """A stable, nonzero 64-bit id for the vehicle with MAVLink system id `system_id`
    (the same every run: BLAKE2b of the project name and the id)."""
    digest = hashlib.blake2b(f"quadpilot:{system_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") or 1


def autopilot_version(mav, system_id: int, capabilities: int = CAPABILITIES,
                      uid: int | None = None,
                      version: tuple[int, int, int] = FLIGHT_SW_VERSION):
    """AUTOPILOT_VERSION of the vehicle with MAVLink system id `system_id`:
    `capabilities` (MAV_PROTOCOL_CAPABILITY bits, `CAPABILITIES`), flight_sw_version
    `version` as a development build (`firmware_version`), uid ``vehicle_uid(system_id)``
    unless given; the other versions, board, vendor and product 0, the custom versions
    and uid2 zeros (so the uid is the one to use)."""
    return mav.autopilot_version_encode(
        capabilities, firmware_version(*version), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
        vehicle_uid(system_id) if uid is None else uid, [0] * 18)


def message_interval(mav, msg_id: int, interval_s: float | None):
    """MESSAGE_INTERVAL of message `msg_id`: `interval_s` [s] (what
    ``StreamSchedule.interval_s`` says) sent in microseconds; None (the stream is off)
    as -1. (0, "not available", is for a message that is no stream: pass 0.0.)"""
    if interval_s is None:
        us = -1
    else:
        us = 0 if interval_s <= 0 else _int_or(interval_s * 1e6, 1, _INT32_MAX, -1)
    return mav.message_interval_encode(msg_id, us)


def extended_sys_state(mav, landed_state: int):
    return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state)


def heartbeat(mav, custom_mode: int, armed: bool, system_status: int | None = None):
    """HEARTBEAT; system_status: MAV_STATE (None: active when armed, else standby)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    state = system_status if system_status is not None else (
        mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY)
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                base, custom_mode, state)
