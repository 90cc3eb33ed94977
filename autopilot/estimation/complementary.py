# complementary.py - a GPS-aided attitude and position filter (no I/O)
"""Complementary attitude filter plus per-axis Kalman filters for position and velocity.

Attitude: the gyro is integrated exactly for a rate held over the sample; the tilt is
pulled toward what the accelerometer says gravity is, after removing the acceleration
the GPS velocity shows (so a steady turn does not tilt the estimate); the heading is
pulled toward the magnetometer's, corrected by the site's declination (Mahony-style
gains). Position and velocity: for each ENU axis a two-state Kalman filter driven by the
accelerometer rotated into the world, updated by GPS position (with the receiver's
stated accuracy) and velocity, and by barometric height.

Simple on purpose: no gyro or accelerometer bias states and no GPS latency
compensation. On the ground it initialises from a level, still vehicle: roll and pitch
from the accelerometer, heading from the magnetometer, the local origin at the GPS fix.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path


from autopilot.config import CONFIG_DIR, load_dataclass, read_toml, setting
from autopilot.estimation.ground_level import (GPS_TIMEOUT_S, StillAverage,
                                               level_from_specific_force)
from autopilot.messages import (BaroSample, GpsFix, ImuSample, MagSample, SensorHealth,
                                 StateEstimate)
from autopilot.vehicle.frames import euler_to_quat, quat_integrate, quat_to_euler, wrap_pi
from autopilot.vehicle.geodetic import local_frame

__all__ = ["ComplementaryConfig", "ComplementaryEstimator", "load_complementary_config"]


@dataclass(frozen=True)
class ComplementaryConfig:
    """Tuning of the complementary estimator (config/estimator.toml)."""

    accel_noise_m_s2: float = setting("complementary.accel_noise_m_s2", "m/s^2", "accelerometer noise")
    gps_position_floor_m: float = setting("complementary.gps_position_floor_m", "m",
                                           "floor under the GPS accuracy")
    gps_velocity_noise_m_s: float = setting("complementary.gps_velocity_noise_m_s", "m/s",
                                             "GPS velocity noise")
    baro_noise_m: float = setting("complementary.baro_noise_m", "m", "barometer noise")
    tilt_gain_1_s: float = setting("complementary.tilt_gain_1_s", "1/s", "tilt correction gain",
                                    exclusive_minimum=False)
    heading_gain_1_s: float = setting("complementary.heading_gain_1_s", "1/s", "heading correction gain",
                                       exclusive_minimum=False)
    mag_declination_deg: float = setting("complementary.mag_declination_deg", "deg",
                                          "magnetic declination", -180.0, 180.0, False)
    init_time_s: float = setting("complementary.init_time_s", "s", "initialisation time")


def load_complementary_config(path: Path | str | None = None) -> ComplementaryConfig:
    """Read and validate the [complementary] table of config/estimator.toml (or `path`)."""
    path = Path(path) if path is not None else CONFIG_DIR / "estimator.toml"
    return load_dataclass(ComplementaryConfig, read_toml(path), path)


class _AxisFilter:
    """Kalman filter of one axis: state (position [m], velocity [m/s])."""

    __slots__ = ("p", "v", "ppp", "ppv", "pvv")

    def __init__(self, p: float, v: float, sigma_p: float, sigma_v: float):
        self.p, self.v = p, v
        self.ppp, self.ppv, self.pvv = sigma_p * sigma_p, 0.0, sigma_v * sigma_v

    def predict(self, a: float, dt: float, q_a: float) -> None:
        self.p += self.v * dt + 0.5 * a * dt * dt
        self.v += a * dt
        # P = F P F' + G q G', F = [[1, dt], [0, 1]], G = [dt^2/2, dt]
        ppp = self.ppp + 2.0 * dt * self.ppv + dt * dt * self.pvv
        ppv = self.ppv + dt * self.pvv
        self.ppp = ppp + 0.25 * dt ** 4 * q_a
        self.ppv = ppv + 0.5 * dt ** 3 * q_a
        self.pvv += dt * dt * q_a

    def update_position(self, z: float, r: float) -> None:
        s = self.ppp + r
        kp, kv = self.ppp / s, self.ppv / s
        y = z - self.p
        self.p += kp * y
        self.v += kv * y
        self.ppp, self.ppv, self.pvv = ((1 - kp) * self.ppp, (1 - kp) * self.ppv,
                                        self.pvv - kv * self.ppv)

    def update_velocity(self, z: float, r: float) -> None:
        s = self.pvv + r
        kp, kv = self.ppv / s, self.pvv / s
        y = z - self.v
        self.p += kp * y
        self.v += kv * y
        self.ppp, self.ppv, self.pvv = (self.ppp - kp * self.ppv, (1 - kv) * self.ppv,
                                        (1 - kv) * self.pvv)


def _rotate(q, v):
    """Body vector v rotated into the world by quaternion q (w, x, y, z)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec x v ; v' = v + w t + q_vec x t
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz,
            vz + w * tz + x * ty - y * tx)


def _rotate_inverse(q, v):
    w, x, y, z = q
    return _rotate((w, -x, -y, -z), v)


class ComplementaryEstimator:
    """Estimate position, velocity, attitude and rates from IMU, GPS, baro and mag.

    Feed samples in time order: ``predict(imu)`` at the IMU rate, ``update_gps``,
    ``update_baro``, ``update_mag`` as they arrive; read ``estimate()``.
    """

    name = "complementary"
    config_type = ComplementaryConfig

    def __init__(self, config: ComplementaryConfig, gravity_m_s2: float):
        self.config = config
        self.g = gravity_m_s2
        self.origin: tuple[float, float, float] | None = None  # lat, lon [deg], alt [m AMSL]
        self._declination = math.radians(config.mag_declination_deg)
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._rates = (0.0, 0.0, 0.0)
        self._axes: list[_AxisFilter] = []
        self._time_s: float | None = None
        self._last_gps: GpsFix | None = None
        self._gps_accel = (0.0, 0.0, 0.0)
        self._baro_offset_m: float | None = None
        self._last_baro: BaroSample | None = None
        self._last_mag: MagSample | None = None
        self._last_imu: ImuSample | None = None
        self._still = StillAverage(config.init_time_s)

    @property
    def initialised(self) -> bool:
        return self.origin is not None

    # -- initialisation on the ground ---------------------------------------------------
    def _try_initialise(self, imu: ImuSample) -> None:
        gps, mag = self._last_gps, self._last_mag
        if gps is None or gps.fix_type < 3 or mag is None or self._last_baro is None:
            return
        if not self._still.add(imu):
            return
        roll, pitch = level_from_specific_force(self._still.mean())
        level = euler_to_quat(roll, pitch, 0.0)
        self._q = euler_to_quat(roll, pitch, self._mag_heading(level, mag))
        self.origin = (gps.lat_deg, gps.lon_deg, gps.alt_m)
        sp = max(gps.eph_m, self.config.gps_position_floor_m)
        sv = self.config.gps_velocity_noise_m_s
        self._axes = [_AxisFilter(0.0, v, sp, sv) for v in gps.velocity_enu_m_s]
        self._baro_offset_m = self._last_baro.altitude_m - gps.alt_m
        self._time_s = imu.time_s

    def _mag_heading(self, q, mag: MagSample) -> float:
        """Yaw [rad, CCW from East] that the field implies for attitude q's tilt."""
        mx, my, _ = _rotate(q, mag.field_gauss)
        field_angle = math.atan2(my, mx)              # where the field points, from East
        north_angle = math.pi / 2 - self._declination  # where it should point at yaw 0
        return wrap_pi(north_angle - field_angle + quat_to_euler(q)[2])

    # -- prediction ------------------------------------------------------------------
    def settle(self) -> None:
        """Nothing waits here: every measurement is taken as it comes."""

    def propagate(self, imu: ImuSample) -> None:
        """`predict` (the flight core's name for the part before the command)."""
        self.predict(imu)

    def predict(self, imu: ImuSample) -> None:
        """Propagate with one IMU sample (held since the previous one)."""
        self._last_imu = imu
        self._rates = imu.gyro_rad_s
        if not self.initialised:
            self._try_initialise(imu)
            return
        dt = imu.time_s - self._time_s
        self._time_s = imu.time_s
        if not 0.0 < dt < 0.1:
            return
        wx, wy, wz = imu.gyro_rad_s
        # Tilt correction: measured specific force against the one GPS implies.
        if self.config.tilt_gain_1_s > 0.0:
            ax, ay, az = self._gps_accel
            ex, ey, ez = _rotate_inverse(self._q, (ax, ay, az + self.g))
            fx, fy, fz = imu.accel_m_s2
            ne, nf = math.sqrt(ex * ex + ey * ey + ez * ez), math.sqrt(fx * fx + fy * fy + fz * fz)
            if ne > 0.0 and nf > 0.0:
                k = self.config.tilt_gain_1_s / (ne * nf)
                wx += k * (fy * ez - fz * ey)
                wy += k * (fz * ex - fx * ez)
                wz += k * (fx * ey - fy * ex)
        self._q = quat_integrate(self._q, (wx, wy, wz), dt)
        a = _rotate(self._q, imu.accel_m_s2)
        q_a = self.config.accel_noise_m_s2 ** 2 / dt  # white noise density -> per step
        self._axes[0].predict(a[0], dt, q_a)
        self._axes[1].predict(a[1], dt, q_a)
        self._axes[2].predict(a[2] - self.g, dt, q_a)

    # -- updates ---------------------------------------------------------------------
    def update_gps(self, fix: GpsFix) -> None:
        prev, self._last_gps = self._last_gps, fix
        if prev is not None and fix.time_s > prev.time_s:
            dt = fix.time_s - prev.time_s
            self._gps_accel = tuple((v - u) / dt for v, u in
                                    zip(fix.velocity_enu_m_s, prev.velocity_enu_m_s))
        if not self.initialised or fix.fix_type < 3:
            return
        e, n, u = local_frame(self.origin).to_enu(fix.lat_deg, fix.lon_deg, fix.alt_m)
        floor = self.config.gps_position_floor_m
        rh, rv = max(fix.eph_m, floor) ** 2, max(fix.epv_m, floor) ** 2
        rvel = self.config.gps_velocity_noise_m_s ** 2
        for axis, z, r, vz in zip(self._axes, (e, n, u), (rh, rh, rv), fix.velocity_enu_m_s):
            axis.update_position(float(z), r)
            axis.update_velocity(vz, rvel)

    def update_baro(self, sample: BaroSample) -> None:
        self._last_baro = sample
        if self.initialised:
            height = sample.altitude_m - self._baro_offset_m - self.origin[2]
            self._axes[2].update_position(height, self.config.baro_noise_m ** 2)

    def update_mag(self, sample: MagSample) -> None:
        prev, self._last_mag = self._last_mag, sample
        if not self.initialised or self.config.heading_gain_1_s <= 0.0 or prev is None:
            return
        dt = sample.time_s - prev.time_s
        if not 0.0 < dt < 1.0:
            return
        roll, pitch, yaw = quat_to_euler(self._q)
        error = wrap_pi(self._mag_heading(self._q, sample) - yaw)
        # Heading-only correction: a small rotation about the world vertical.
        step = min(1.0, self.config.heading_gain_1_s * dt) * error
        self._q = euler_to_quat(roll, pitch, yaw + step)

    # -- output ----------------------------------------------------------------------
    def take_reset_shift(self) -> None:
        """Position resets since the last call: this filter makes none (the EKF's API)."""
        return None

    @property
    def accel_bias_m_s2(self) -> tuple[float, float, float]:
        """No bias states here: zero (the EKF's API)."""
        return (0.0, 0.0, 0.0)

    def status(self) -> None:
        """No innovation test ratios: no gates (telemetry sends no ESTIMATOR_STATUS; the
        EKF's API)."""
        return None

    def sensor_health(self, t_s: float | None = None) -> SensorHealth:
        """Which sensors are fresh and in use at `t_s` [s] (default: the newest IMU
        sample's time): see `SensorHealth`. No gates here: once initialised, every
        sample is used, so fresh is healthy."""
        imu = self._last_imu
        if t_s is None:
            t_s = imu.time_s if imu is not None else 0.0
        gps, baro, mag = self._last_gps, self._last_baro, self._last_mag
        times = (mag and mag.time_s, baro and baro.time_s, gps and gps.time_s)
        used = times if self.initialised else (None, None, None)
        return SensorHealth.assess(t_s, imu, *times, *used)

    def estimate(self) -> StateEstimate:
        t = self._time_s if self._time_s is not None else 0.0
        if not self.initialised:
            return StateEstimate(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), self._q,
                                 quat_to_euler(self._q), self._rates, False)
        px, py, pz = (a.p for a in self._axes)
        healthy = (self._last_gps is not None and t - self._last_gps.time_s < GPS_TIMEOUT_S
                   and all(math.isfinite(v) for v in (px, py, pz)))
        return StateEstimate(t, (px, py, pz), tuple(a.v for a in self._axes), self._q,
                             quat_to_euler(self._q), self._rates, healthy)

