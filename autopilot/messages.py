# messages.py - the timestamped values passed between the autopilot's modules
"""Small frozen messages with a time stamp and units, the contract between modules.

Sensor samples arrive already converted to the paper's frames (body FLU, world ENU) by
the simulator link, the one place that knows MAVLink's FRD/NED.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ImuSample", "MagSample", "BaroSample", "GpsFix", "StateEstimate", "Setpoint"]

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ImuSample:
    """Accelerometer specific force [m/s^2] and gyro rate [rad/s], body FLU, at `time_s`."""

    time_s: float
    accel_m_s2: Vec3
    gyro_rad_s: Vec3


@dataclass(frozen=True)
class MagSample:
    """Magnetic field in body FLU [gauss] at `time_s` [s]."""

    time_s: float
    field_gauss: Vec3


@dataclass(frozen=True)
class BaroSample:
    """Barometric altitude [m AMSL] (and the pressure it came from [hPa]) at `time_s`."""

    time_s: float
    altitude_m: float
    pressure_hpa: float


@dataclass(frozen=True)
class GpsFix:
    """A GNSS fix: geodetic position, ENU velocity and the receiver's stated accuracy.

    lat_deg, lon_deg [deg], alt_m [m AMSL]; velocity_enu_m_s [m/s]; eph_m, epv_m:
    horizontal and vertical accuracy [m]; fix_type as MAVLink's GPS_FIX_TYPE (3 = 3D).
    """

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    velocity_enu_m_s: Vec3
    eph_m: float
    epv_m: float
    fix_type: int
    satellites: int


@dataclass(frozen=True)
class StateEstimate:
    """The estimator's output at `time_s` [s], in the paper's frames.

    position_m, velocity_m_s: local ENU about the estimator's origin [m, m/s];
    quaternion: body FLU -> world ENU (w, x, y, z); euler_rad: ZYX (roll, pitch, yaw);
    rates_rad_s: bias-corrected body rates FLU; healthy: fit to fly on.
    """

    time_s: float
    position_m: Vec3
    velocity_m_s: Vec3
    quaternion: tuple[float, float, float, float]
    euler_rad: Vec3
    rates_rad_s: Vec3
    healthy: bool

    def state_vector(self) -> np.ndarray:
        """The controller's X = [P, v, phi, theta, psi, p, q, r]."""
        return np.array((*self.position_m, *self.velocity_m_s, *self.euler_rad,
                         *self.rates_rad_s))


@dataclass(frozen=True)
class Setpoint:
    """What the controller tracks at `time_s` [s].

    x_ref: reference state [Px, Py, Pz (m), vx, vy, vz (m/s), phi, theta, psi (rad),
    p, q, r (rad/s)], world ENU / body FLU.
    u_ff: feedforward input [T (N), tau_phi, tau_theta, tau_psi (N m)].
    """

    time_s: float
    x_ref: np.ndarray
    u_ff: np.ndarray
