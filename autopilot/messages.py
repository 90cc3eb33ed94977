# messages.py - the timestamped values passed between the autopilot's modules
"""Small frozen messages with a time stamp and units, the contract between modules.

Sensor samples arrive already converted to the paper's frames (body FLU, world ENU) by
the simulator link, the one place that knows MAVLink's FRD/NED.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ImuSample", "MagSample", "BaroSample", "GpsFix", "BatterySample", "StateEstimate",
           "Setpoint", "SensorHealth", "EstimatorStatus", "SENSOR_TIMEOUT_S", "SensorFrame",
           "MissionProgress", "Snapshot"]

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
class BatterySample:
    """The flight battery as its power monitor measured it at `time_s` [s].

    voltage_v: pack terminal voltage [V]; current_a: current drawn [A]; consumed_mah:
    charge drawn since start [mAh]; remaining_frac: charge left [0..1]; energy_j: energy
    drawn since start [J]. NaN where the monitor does not say.
    """

    time_s: float
    voltage_v: float
    current_a: float
    consumed_mah: float
    remaining_frac: float
    energy_j: float = math.nan


#: A sensor whose newest sample (and, for the aiding sensors, newest sample the
#: estimator accepted) is older than this is unhealthy [s, simulated clock]. IMU 250 Hz,
#: magnetometer and barometer 50 Hz, GPS 10 Hz (the estimators' own GPS timeout).
SENSOR_TIMEOUT_S = {"imu": 0.1, "mag": 0.5, "baro": 0.5, "gps": 1.0}


def _within(t_s: float, then_s: float | None, timeout_s: float) -> bool:
    return then_s is not None and t_s - then_s < timeout_s


@dataclass(frozen=True)
class SensorHealth:
    """Which sensors the estimator is being fed and is using, at `time_s` [s].

    gyro, accel: the IMU's newest sample is fresh and finite. mag, baro, gps: the newest
    sample is fresh AND the estimator has accepted one of them within the same timeout
    (`SENSOR_TIMEOUT_S`): a sensor it does not use yet (before initialisation) or whose
    every measurement its innovation gate has refused for that long is unhealthy.
    """

    time_s: float
    gyro: bool
    accel: bool
    mag: bool
    baro: bool
    gps: bool

    @classmethod
    def assess(cls, t_s: float, imu: "ImuSample | None", mag_s: float | None,
               baro_s: float | None, gps_s: float | None, mag_used_s: float | None,
               baro_used_s: float | None, gps_used_s: float | None) -> "SensorHealth":
        """From the times [s] of the newest samples (None: never) and of the newest
        accepted ones (`*_used_s`), at time `t_s` [s]."""
        to = SENSOR_TIMEOUT_S
        imu_fresh = imu is not None and _within(t_s, imu.time_s, to["imu"])
        gyro = imu_fresh and all(math.isfinite(v) for v in imu.gyro_rad_s)
        accel = imu_fresh and all(math.isfinite(v) for v in imu.accel_m_s2)
        return cls(t_s, gyro, accel,
                   _within(t_s, mag_s, to["mag"]) and _within(t_s, mag_used_s, to["mag"]),
                   _within(t_s, baro_s, to["baro"]) and _within(t_s, baro_used_s, to["baro"]),
                   _within(t_s, gps_s, to["gps"]) and _within(t_s, gps_used_s, to["gps"]))


@dataclass(frozen=True)
class EstimatorStatus:
    """How the estimator's aiding went, at `time_s` [s] (MAVLink's ESTIMATOR_STATUS).

    attitude, vertical, horizontal: the attitude, the height and vertical speed, and the
    horizontal position and velocity are estimated and fit to fly on. gps_refused: the
    newest GPS position or velocity failed its innovation gate (PX4's GPS_GLITCH).
    The ratios are the newest innovation test ratios of each measurement, innovation^2 /
    (gate^2 x innovation variance), as PX4's EKF2 computes them: below 1 the measurement
    was fused, above 1 refused (pos_vert_ratio: the worse of GPS height and barometer).
    pos_horiz_accuracy_m, pos_vert_accuracy_m: 1-sigma of the position estimate [m]
    (horizontal: the worse axis).
    """

    time_s: float
    attitude: bool
    vertical: bool
    horizontal: bool
    gps_refused: bool
    vel_ratio: float
    pos_horiz_ratio: float
    pos_vert_ratio: float
    mag_ratio: float
    pos_horiz_accuracy_m: float
    pos_vert_accuracy_m: float


@dataclass(frozen=True)
class SensorFrame:
    """One sensor frame: everything the simulator sent for `time_usec` [us], decoded.

    received_ns: perf_counter_ns() when its datagram was read, before decoding.
    imu None: HIL_SENSOR carried a NaN or an infinity in a field it says is updated; the
    frame keeps its time (so that it can be answered) and carries no sample at all.
    battery: the frame's BATTERY_STATUS, if it carried one (the simulator sends it at
    its own rate, 10 Hz by default), stamped with the frame's time.
    """

    time_usec: int
    received_ns: int
    imu: ImuSample | None     # None: the frame's sensor values were not finite (refused)
    mag: MagSample | None
    baro: BaroSample | None
    gps: GpsFix | None
    battery: BatterySample | None = None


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


@dataclass(frozen=True)
class MissionProgress:
    """A frame's mission events, which telemetry tells on change: the items reached this
    frame (each once), the current item (None: no mission flying), MISSION_CURRENT's
    mission_state and mission_mode."""

    reached: tuple
    seq: int | None
    state: int
    mode: int


@dataclass(frozen=True)
class Snapshot:
    """What the flight core did with one sensor frame: plain data for telemetry and logs.

    time_s [s, simulated]; estimate: StateEstimate (None before the first frame);
    reference: the navigator's FlatOutput this frame (None when disarmed);
    mode: the FlightMode; landed_state: MAV_LANDED_STATE; home_m [m, local ENU];
    origin: the estimator's geodetic origin (lat, lon [deg], alt [m AMSL]) or None;
    gps, battery: the newest fix and battery sample (None: none yet); throttle: mean
    rotor command [0..1]; mission_seq: the current item (None: no mission flying);
    mission_reached: items reached this frame (events, each reported once);
    mission_state, mission_mode: MISSION_CURRENT's fields; saturated: the mixer had to
    desaturate this frame's command; saturated_fraction: of the armed control cycles,
    those it had to; system_status: HEARTBEAT's MAV_STATE (a failsafe makes it
    CRITICAL); fence: (enabled, not breached) for SYS_STATUS's geofence bit;
    estimator_status: the EKF's innovation ratios and validity (ESTIMATOR_STATUS).
    """

    time_s: float
    estimate: "StateEstimate | None"
    reference: object
    armed: bool
    armable: bool
    mode: object
    landed_state: int
    home_set: bool
    home_m: np.ndarray
    origin: tuple | None
    sensors: "SensorHealth | None"
    gps: "GpsFix | None"
    battery: "BatterySample | None"
    throttle: float
    mission_seq: int | None
    mission_reached: tuple
    mission_state: int
    mission_mode: int
    saturated: bool
    saturated_fraction: float
    system_status: int
    fence: tuple[bool, bool]
    estimator_status: "EstimatorStatus | None" = None   # None: none (not asked for, the
    # estimator not initialised, or one without innovation gates)
