# telemetry.py - the messages a ground station sees, built from estimate and reference
"""Telemetry messages in MAVLink's frames (NED/FRD), scheduled on the simulated clock.

Conversions go through ``autopilot.vehicle.frames``; geodetic positions through pymap3d
about the estimator's origin.
"""
from __future__ import annotations

import math

import pymap3d

from autopilot.control.trajectory import FlatOutput
from autopilot.links.mavlink import mavlink
from autopilot.messages import StateEstimate
from autopilot.vehicle.frames import enu_to_ned, euler_enu_flu_to_ned_frd, flu_to_frd

__all__ = ["StreamSchedule", "DEFAULT_RATES_HZ", "attitude", "local_position",
           "position_target", "global_position", "gps_global_origin", "home_position",
           "sys_status", "extended_sys_state", "heartbeat"]

#: Stream rates on the simulated clock [Hz]. 25 Hz is enough to measure a flight to
#: well below a millimetre (positions come with velocities: Hermite interpolation),
#: and in lockstep at 20x every message costs both ends CPU.
DEFAULT_RATES_HZ = {
    "ATTITUDE": 25.0, "LOCAL_POSITION_NED": 25.0, "POSITION_TARGET_LOCAL_NED": 25.0,
    "GLOBAL_POSITION_INT": 10.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 1.0, "GPS_GLOBAL_ORIGIN": 1.0, "MISSION_CURRENT": 1.0,
    "NAMED_VALUE_FLOAT": 1.0,
}

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
_CONTROL = (mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


class StreamSchedule:
    """Which streams are due at simulated time t: each at its own rate, no drift."""

    def __init__(self, rates_hz: dict[str, float]):
        self.period_s = {name: 1.0 / hz for name, hz in rates_hz.items() if hz > 0}
        self.next_s = {name: 0.0 for name in self.period_s}

    def due(self, t_s: float) -> list[str]:
        names = []
        for name, nxt in self.next_s.items():
            if t_s >= nxt:
                names.append(name)
                period = self.period_s[name]
                # Next slot after t, on the stream's own grid (a pause does not burst).
                self.next_s[name] = nxt + period * max(1, math.floor((t_s - nxt) / period) + 1)
        return names


def _ms(t_s: float) -> int:
    return int(round(t_s * 1000.0)) & 0xFFFFFFFF


def attitude(mav, est: StateEstimate):
    roll, pitch, yaw = euler_enu_flu_to_ned_frd(*est.euler_rad)
    p, q, r = flu_to_frd(est.rates_rad_s)
    return mav.attitude_encode(_ms(est.time_s), roll, pitch, yaw, p, q, r)


def local_position(mav, est: StateEstimate):
    x, y, z = enu_to_ned(est.position_m)
    vx, vy, vz = enu_to_ned(est.velocity_m_s)
    return mav.local_position_ned_encode(_ms(est.time_s), x, y, z, vx, vy, vz)


def position_target(mav, t_s: float, ref: FlatOutput):
    """The controller's reference: position, velocity and acceleration, yaw."""
    x, y, z = enu_to_ned(ref.position_m.tolist())
    vx, vy, vz = enu_to_ned(ref.velocity_m_s.tolist())
    ax, ay, az = enu_to_ned(ref.acceleration_m_s2.tolist())
    yaw = euler_enu_flu_to_ned_frd(0.0, 0.0, ref.yaw_rad)[2]
    return mav.position_target_local_ned_encode(
        _ms(t_s), mavlink.MAV_FRAME_LOCAL_NED, 0, x, y, z, vx, vy, vz, ax, ay, az,
        yaw, -ref.yaw_rate_rad_s)


def _geodetic(origin, enu):
    lat0, lon0, alt0 = origin
    lat, lon, alt = pymap3d.enu2geodetic(enu[0], enu[1], enu[2], lat0, lon0, alt0)
    return float(lat), float(lon), float(alt)


def global_position(mav, est: StateEstimate, origin, home_up_m: float):
    lat, lon, alt = _geodetic(origin, est.position_m)
    vn, ve, vd = enu_to_ned(est.velocity_m_s)
    heading = math.degrees(euler_enu_flu_to_ned_frd(*est.euler_rad)[2]) % 360.0
    return mav.global_position_int_encode(
        _ms(est.time_s), round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
        round((est.position_m[2] - home_up_m) * 1000), round(vn * 100), round(ve * 100),
        round(vd * 100), round(heading * 100) % 36000)


def gps_global_origin(mav, origin, t_s: float):
    lat, lon, alt = origin
    return mav.gps_global_origin_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                        int(t_s * 1e6))


def home_position(mav, origin, home_enu_m, t_s: float):
    lat, lon, alt = _geodetic(origin, home_enu_m)
    x, y, z = enu_to_ned(tuple(float(v) for v in home_enu_m))
    return mav.home_position_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                    x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                    int(t_s * 1e6))


def sys_status(mav, healthy: bool, armed: bool, drop_rate_comm: int = 0):
    control = _CONTROL if armed else 0
    present = _SENSORS | _CONTROL
    health = (_SENSORS if healthy else 0) | _CONTROL
    return mav.sys_status_encode(present, _SENSORS | control, health, 0, 0, -1, -1,
                                 drop_rate_comm, 0, 0, 0, 0, 0)


def extended_sys_state(mav, landed_state: int):
    return mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state)


def heartbeat(mav, custom_mode: int, armed: bool):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    state = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                base, custom_mode, state)
