# ekf.py - error-state extended Kalman filter on IMU, GPS, barometer and magnetometer (no I/O)
"""Error-state EKF: the nominal state is integrated from the IMU, a 19-state error
covariance is propagated beside it, and measurements correct the error, which is then
folded back into the nominal state (Sola, "Quaternion kinematics for the error-state
Kalman filter", 2017, sections 5 and 6; PX4's EKF2 and ArduPilot's EKF3 are the same
family with a delayed fusion horizon instead of our state buffer).

Frames are the paper's: world ENU about the origin (the first GPS fix on the ground),
body FLU. Nominal state: position p [m], velocity v [m/s], attitude q (body -> world),
gyro bias b_g [rad/s], accelerometer bias b_a [m/s^2] (both body), GPS position bias
b_gps [m] (world) and barometer bias b_baro [m]. Error state (19):

    0:3 dp, 3:6 dv, 6:9 dtheta (body-frame rotation vector: q_true = q (x) exp(dtheta)),
    9:12 db_g, 12:15 db_a, 15:18 db_gps, 18 db_baro.

Why the two sensor-bias states: a receiver's error is mostly slow (multipath, the
atmosphere: PX4's simulator models it as a 30 s correlated walk), and a barometer
drifts. Treating either as white noise makes the filter trust its own position far
more than it should, and then it is neither consistent nor able to gate outliers
honestly. Neither bias is observable on its own; the states carry their uncertainty.

Latency: the GPS reports where the vehicle was `gps_delay_s` ago (PX4's EKF2_GPS_DELAY).
A short buffer holds the nominal position and velocity of recent IMU samples; the
innovation compares the fix with the buffered state of its time, and the update acts
on the current error through dp(t - d) = dp - d dv (the error moves little in 0.1 s).

Measurement updates are scalar and sequential (no matrix inverse); each group
(GPS horizontal position, vertical, velocity, baro, heading) is gated as a whole on
its per-axis innovation test ratio y^2 / (gate^2 S), as EKF2 does; rejected groups are
counted. A horizontal position rejected for `gps_reset_timeout_s` is reset to the GPS;
so are the height and climb rate (with the baro bias that makes the barometer agree)
when the GPS height and the barometer have both been rejected that long: two sensors
against the filter (EKF2 resets its height the same way, to its height reference).
Without it, an impact the accelerometer did not feel in full left a filter sure that
the vehicle still fell, gating out every fix that said otherwise (measured: 149 m below
the ground and sinking). The GPS height alone refused is no reason: a receiver's
vertical glitch would then put a vehicle the barometer holds right into the ground.
Each group also keeps the time of its last accepted fusion, which `sensor_health` reports.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.config import CONFIG_DIR, load_dataclass, read_toml, setting
from autopilot.estimation.ekf_native import fuse_group, propagate_covariance
from autopilot.estimation.ground_level import (GPS_TIMEOUT_S, StillAverage,
                                               level_from_specific_force)
from autopilot.estimation.lowpass import LowPass2p
from autopilot.messages import (BaroSample, EstimatorStatus, GpsFix, ImuSample, MagSample,
                                 SensorHealth, StateEstimate)
from autopilot.vehicle.frames import (euler_to_quat, quat_integrate, quat_to_euler,
                                      quat_to_rotation, wrap_pi)
from autopilot.vehicle.geodetic import local_frame

__all__ = ["EkfConfig", "Ekf", "NominalState", "FusionStats", "load_ekf_config", "N_STATES"]

N_STATES = 19
TH_, BA_, BBARO_ = slice(6, 9), slice(12, 15), 18   # attitude, accel bias, baro bias
QUEUE_LENGTH = 16     # measurement groups waiting for a cycle, at most
_Q_CACHE_SIZE = 8     # process-noise diagonals kept (`Ekf._process_noise`)


@dataclass(frozen=True)
class EkfConfig:
    """Noise model and gates of the EKF (config/estimator.toml, table [ekf])."""

    accel_noise_density: float = setting("ekf.accel_noise_density", "m/s^2/sqrt(Hz)",
                                          "accelerometer white noise")
    gyro_noise_density: float = setting("ekf.gyro_noise_density", "rad/s/sqrt(Hz)",
                                         "gyro white noise")
    accel_bias_walk: float = setting("ekf.accel_bias_walk", "m/s^3/sqrt(Hz)",
                                      "accelerometer bias random walk")
    gyro_bias_walk: float = setting("ekf.gyro_bias_walk", "rad/s^2/sqrt(Hz)",
                                     "gyro bias random walk")
    accel_bias_init_m_s2: float = setting("ekf.accel_bias_init_m_s2", "m/s^2",
                                           "accelerometer bias 1 sigma at start")
    gyro_bias_init_rad_s: float = setting("ekf.gyro_bias_init_rad_s", "rad/s",
                                           "gyro bias 1 sigma at start")
    gps_delay_s: float = setting("ekf.gps_delay_s", "s", "GPS latency", 0.0, 0.5, False)
    gps_position_floor_m: float = setting("ekf.gps_position_floor_m", "m",
                                           "floor under the receiver's stated accuracy")
    gps_velocity_noise_m_s: float = setting("ekf.gps_velocity_noise_m_s", "m/s",
                                             "GPS velocity noise")
    gps_bias_share: float = setting("ekf.gps_bias_share", "",
                                     "share of the stated GPS variance that wanders",
                                     0.0, 0.99, False)
    gps_bias_time_constant_s: float = setting("ekf.gps_bias_time_constant_s", "s",
                                               "GPS bias correlation time")
    baro_noise_m: float = setting("ekf.baro_noise_m", "m", "barometer white noise")
    baro_bias_walk: float = setting("ekf.baro_bias_walk", "m/sqrt(s)",
                                     "barometer drift random walk")
    mag_noise_gauss: float = setting("ekf.mag_noise_gauss", "gauss", "magnetometer noise")
    mag_declination_deg: float = setting("ekf.mag_declination_deg", "deg",
                                          "magnetic declination", -180.0, 180.0, False)
    mag_inclination_deg: float = setting("ekf.mag_inclination_deg", "deg",
                                          "magnetic inclination (dip)", -89.0, 89.0, False)
    gps_gate_sigma: float = setting("ekf.gps_gate_sigma", "", "GPS innovation gate")
    baro_gate_sigma: float = setting("ekf.baro_gate_sigma", "", "barometer innovation gate")
    mag_gate_sigma: float = setting("ekf.mag_gate_sigma", "", "heading innovation gate")
    gps_reset_timeout_s: float = setting("ekf.gps_reset_timeout_s", "s",
                                          "rejected GPS position time before a reset")
    init_time_s: float = setting("ekf.init_time_s", "s", "still time before initialising")
    gyro_cutoff_hz: float = setting("ekf.gyro_cutoff_hz", "Hz",
                                     "low-pass on the rates the controller gets (0 = off)",
                                     exclusive_minimum=False)
    imu_rate_hz: float = setting("ekf.imu_rate_hz", "Hz", "nominal IMU rate")


def load_ekf_config(path: Path | str | None = None) -> EkfConfig:
    """Read and validate the [ekf] table of config/estimator.toml (or `path`)."""
    path = Path(path) if path is not None else CONFIG_DIR / "estimator.toml"
    return load_dataclass(EkfConfig, read_toml(path), path)


@dataclass(frozen=True)
class NominalState:
    """The filter's nominal state (see the module docstring for frames and units)."""

    position_m: tuple
    velocity_m_s: tuple
    quaternion: tuple
    gyro_bias_rad_s: tuple
    accel_bias_m_s2: tuple
    gps_bias_m: tuple
    baro_bias_m: float


@dataclass
class FusionStats:
    """Per measurement group: fusions accepted and rejected, and the summed normalised
    innovation squared (NIS) and its degrees of freedom over the accepted ones;
    last_accepted_s: filter time of the newest accepted fusion [s] (None: none yet; the
    initialisation counts as one for every group)."""

    accepted: int = 0
    rejected: int = 0
    nis_sum: float = 0.0
    nis_dof: int = 0
    last_test_ratio: float = 0.0
    last_accepted_s: float | None = None


def _field_bearing(R, mag: MagSample) -> tuple[float, float]:
    """(bearing [rad, CCW from East], squared horizontal strength [gauss^2]) of the
    measured field rotated into the world by R."""
    (r00, r01, r02), (r10, r11, r12), _ = R
    bx, by, bz = mag.field_gauss
    mx = r00 * bx + r01 * by + r02 * bz
    my = r10 * bx + r11 * by + r12 * bz
    return math.atan2(my, mx), mx * mx + my * my


def _skew(x, y, z):
    return np.array(((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0)))


class Ekf:
    """Feed samples in time order: ``predict(imu)`` at the IMU rate, then ``update_gps``,
    ``update_baro``, ``update_mag`` as they arrive; read ``estimate()``."""

    name = "ekf"
    config_type = EkfConfig

    def __init__(self, config: EkfConfig, gravity_m_s2: float):
        c = self.config = config
        self.g = gravity_m_s2
        self.origin: tuple[float, float, float] | None = None  # lat, lon [deg], alt [m AMSL]
        # magnetic north's bearing from East, CCW [rad]
        self._north_angle = math.pi / 2 - math.radians(c.mag_declination_deg)
        tan_dip = math.tan(math.radians(c.mag_inclination_deg))
        self._mag_bearing_row = (math.cos(self._north_angle) * tan_dip,
                                 math.sin(self._north_angle) * tan_dip, 1.0)
        # nominal state
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._bg = [0.0, 0.0, 0.0]
        self._ba = [0.0, 0.0, 0.0]
        self._bgps = [0.0, 0.0, 0.0]
        self._bbaro = 0.0           # baro altitude - (origin altitude + p_z) [m]
        self.P = np.zeros((N_STATES, N_STATES))
        self._dx = np.zeros(N_STATES)
        self._q_cache: dict[tuple, np.ndarray] = {}   # Q's diagonal per (dt, eph, epv)
        self._decay_dt = self._decay_value = None
        self._queue: deque = deque(maxlen=QUEUE_LENGTH)   # (fuse, args) waiting for a cycle
        self._unsettled: tuple | None = None   # the last sample's (R, f, w, dt, decay), its
                                               # covariance not yet propagated (`settle`)
        self._last_force = (0.0, 0.0, gravity_m_s2)                    # body [m/s^2]
        self._last_rotation = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        self._last_rate = (0.0, 0.0, 0.0)     # bias-corrected mean body rate [rad/s]
        self.dropped_measurements = 0
        # (t, p - correction so far, v - correction so far), newest last; long enough
        # for a fix that waited in a full queue
        self._history: deque = deque(
            maxlen=int(round(c.gps_delay_s * c.imu_rate_hz)) + QUEUE_LENGTH + 2)
        self._correction = [0.0] * 6
        self._time_s: float | None = None
        self._last_imu: ImuSample | None = None
        self._rates = (0.0, 0.0, 0.0)
        self._gyro_filter = (LowPass2p(c.imu_rate_hz, c.gyro_cutoff_hz)
                             if c.gyro_cutoff_hz > 0.0 else None)
        self._last_gps: GpsFix | None = None
        self._last_baro: BaroSample | None = None
        self._last_mag: MagSample | None = None
        self._still = StillAverage(c.init_time_s)
        self._last_position_fusion_s = -math.inf
        self._rejecting_since_s: float | None = None
        self._height_rejected_since_s: float | None = None   # GPS and baro heights both
        self.gps_resets = 0
        self.height_resets = 0
        self._reset_shift = [0.0, 0.0, 0.0]   # position jumps by resets, not yet taken [m]
        self.stats = {k: FusionStats() for k in ("gps_hpos", "gps_vpos", "gps_vel", "baro", "mag")}

    # -- inspection ------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self.origin is not None

    def nominal(self) -> NominalState:
        return NominalState(tuple(self._p), tuple(self._v), self._q, tuple(self._bg),
                            tuple(self._ba), tuple(self._bgps), self._bbaro)

    # -- initialisation on the ground ------------------------------------------------
    def _try_initialise(self, imu: ImuSample) -> None:
        gps, mag, baro = self._last_gps, self._last_mag, self._last_baro
        if gps is None or gps.fix_type < 3 or mag is None or baro is None:
            return
        if not self._still.add(imu):
            return
        c = self.config
        fx, fy, fz = self._still.mean()
        roll, pitch = level_from_specific_force((fx, fy, fz))
        level = euler_to_quat(roll, pitch, 0.0)
        yaw, sigma_yaw = self._mag_yaw(level, mag)
        self._q = euler_to_quat(roll, pitch, yaw)
        self.origin = (gps.lat_deg, gps.lon_deg, gps.alt_m)
        self._v = list(gps.velocity_enu_m_s)
        # the fix is gps_delay_s older than its arrival: the vehicle has moved on since
        age = imu.time_s - gps.time_s + c.gps_delay_s
        self._p = [v * age for v in self._v]
        self._bbaro = baro.altitude_m - gps.alt_m
        self._time_s = imu.time_s
        sh2, sv2 = self._gps_variance(gps)
        share = c.gps_bias_share
        var = np.concatenate((
            (sh2, sh2, sv2), [c.gps_velocity_noise_m_s ** 2] * 3, [1e-6] * 3,
            [c.gyro_bias_init_rad_s ** 2] * 3, [c.accel_bias_init_m_s2 ** 2] * 3,
            (share * sh2, share * sh2, share * sv2), [c.baro_noise_m ** 2 + sv2]))
        self.P = np.diag(var)
        # The origin is this fix, so the position's error is minus the fix's error,
        # of which the bias state holds the wandering part: they are anti-correlated.
        for i, v in zip(range(3), (sh2, sh2, sv2)):
            self.P[i, 15 + i] = self.P[15 + i, i] = -share * v
        # The baro bias was taken against the same fix's altitude: its error is the fix's
        # error less the baro's noise, so it moves against the height's error and with
        # the GPS bias (independent priors let the first baro samples make the height
        # look known while only height + baro bias is).
        self.P[2, BBARO_] = self.P[BBARO_, 2] = -sv2
        self.P[17, BBARO_] = self.P[BBARO_, 17] = share * sv2
        self._correlate_attitude_with_accel_bias((fx, fy, fz), sigma_yaw)
        self._queue.clear()
        self._history.clear()
        self._record()
        self._last_position_fusion_s = imu.time_s
        for stats in self.stats.values():   # the initialisation used every sensor
            stats.last_accepted_s = imu.time_s

    def _correlate_attitude_with_accel_bias(self, f, sigma_yaw: float) -> None:
        """The attitude's initial uncertainty, as it really is: the level taken from the
        accelerometer absorbs its bias (theta x f = b_a, so theta = f x b_a / |f|^2),
        and the heading taken from the magnetometer through that level absorbs the
        tilt error (the bearing row h sees none of it). Independent priors would let
        the first GPS fixes make the tilt look known while only tilt + bias is."""
        fx, fy, fz = f
        A = _skew(fx, fy, fz) / (fx * fx + fy * fy + fz * fz)
        R = np.array(quat_to_rotation(self._q))
        h = np.asarray(self._mag_bearing_row) @ R          # bearing row, body frame
        yaw_axis = R[2]                                    # world up in body axes
        G = A - np.outer(yaw_axis, h @ A) / (h @ yaw_axis)  # h G = 0
        sigma_ba2 = self.config.accel_bias_init_m_s2 ** 2
        self.P[TH_, TH_] += sigma_ba2 * (G @ G.T) + sigma_yaw ** 2 * np.outer(yaw_axis, yaw_axis)
        self.P[TH_, BA_] = sigma_ba2 * G
        self.P[BA_, TH_] = sigma_ba2 * G.T

    def _gps_variance(self, fix: GpsFix) -> tuple[float, float]:
        """Total horizontal and vertical position variance of a fix [m^2]."""
        floor = self.config.gps_position_floor_m
        return max(fix.eph_m, floor) ** 2, max(fix.epv_m, floor) ** 2

    def _mag_yaw(self, q, mag: MagSample) -> tuple[float, float]:
        """(yaw [rad, CCW from East] the field implies for q's tilt, its 1 sigma [rad]):
        the heading at initialisation."""
        bearing, n = _field_bearing(quat_to_rotation(q), mag)
        yaw = wrap_pi(self._north_angle - bearing + quat_to_euler(q)[2])
        return yaw, self._heading_sigma(n)

    def _heading_sigma(self, horizontal2: float) -> float:
        """1 sigma of a heading from a field of squared horizontal strength [rad]."""
        return max(self.config.mag_noise_gauss, 1e-4) / math.sqrt(max(horizontal2, 1e-6))

    # -- prediction ------------------------------------------------------------------
    def predict(self, imu: ImuSample) -> None:
        """`propagate` with one IMU sample, then `settle`."""
        self.propagate(imu)
        self.settle()

    def propagate(self, imu: ImuSample) -> None:
        """Move the nominal state on with one IMU sample (from the previous sample's time
        to this one, with the mean of the two: second-order accurate): all the control
        needs. The covariance's propagation and a fusion wait for `settle` (the flight
        core's, once the frame's command has gone out), or for the next sample."""
        self.settle()
        prev, self._last_imu = self._last_imu, imu
        if not self.initialised:
            self._rates = self._filter_rates(imu.gyro_rad_s)
            self._try_initialise(imu)
            return
        dt = imu.time_s - self._time_s
        self._time_s = imu.time_s
        bg, ba = self._bg, self._ba
        g1, a1 = imu.gyro_rad_s, imu.accel_m_s2
        self._rates = self._filter_rates((g1[0] - bg[0], g1[1] - bg[1], g1[2] - bg[2]))
        if not 0.0 < dt < 0.1 or prev is None:
            return
        g0, a0 = prev.gyro_rad_s, prev.accel_m_s2
        w = (0.5 * (g0[0] + g1[0]) - bg[0], 0.5 * (g0[1] + g1[1]) - bg[1],
             0.5 * (g0[2] + g1[2]) - bg[2])
        f = (0.5 * (a0[0] + a1[0]) - ba[0], 0.5 * (a0[1] + a1[1]) - ba[1],
             0.5 * (a0[2] + a1[2]) - ba[2])
        R = quat_to_rotation(quat_integrate(self._q, w, 0.5 * dt))  # mid-interval attitude
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        fx, fy, fz = f
        ax = r00 * fx + r01 * fy + r02 * fz
        ay = r10 * fx + r11 * fy + r12 * fz
        az = r20 * fx + r21 * fy + r22 * fz - self.g
        p, v = self._p, self._v
        h = 0.5 * dt * dt
        self._p = [p[0] + v[0] * dt + ax * h, p[1] + v[1] * dt + ay * h, p[2] + v[2] * dt + az * h]
        self._v = [v[0] + ax * dt, v[1] + ay * dt, v[2] + az * dt]
        self._q = quat_integrate(self._q, w, dt)
        decay = self._decay(dt)
        b = self._bgps
        self._bgps = [b[0] * decay, b[1] * decay, b[2] * decay]  # Gauss-Markov mean
        self._unsettled = (R, f, w, dt, decay)
        self._last_force, self._last_rotation, self._last_rate = f, R, w
        self._record()

    def settle(self) -> None:
        """The covariance propagated over the last sample, then at most one queued
        measurement group fused, so that no single cycle pays for every sensor at once.
        Its correction is in the state the next sample moves on."""
        pending, self._unsettled = self._unsettled, None
        if pending is None:
            return
        R, f, w, dt, decay = pending
        propagate_covariance(self.P, R, f, w, dt, decay, self._process_noise(dt, decay))
        if self._queue:
            fuse, args = self._queue.popleft()
            fuse(*args)

    def _filter_rates(self, rates):
        return self._gyro_filter.apply(rates) if self._gyro_filter is not None else tuple(rates)

    def _decay(self, dt: float) -> float:
        if dt != self._decay_dt:
            self._decay_dt = dt
            self._decay_value = math.exp(-dt / self.config.gps_bias_time_constant_s)
        return self._decay_value

    def _process_noise(self, dt: float, decay: float) -> np.ndarray:
        """Diagonal of Q for a step dt, kept for the next steps of the same dt and
        receiver accuracy. A few, not one: the IMU's time stamps are microseconds scaled
        to seconds, so dt alternates between neighbouring floats (0.004 - 4e-14,
        0.004 + 2e-14) and a cache of one missed on most frames (5 us each)."""
        gps = self._last_gps
        key = (dt, gps.eph_m if gps else 0.0, gps.epv_m if gps else 0.0)
        Q = self._q_cache.get(key)
        if Q is None:
            c = self.config
            sh2, sv2 = self._gps_variance(gps) if gps is not None else (0.0, 0.0)
            grow = c.gps_bias_share * (1.0 - decay * decay)
            Q = np.zeros(N_STATES)
            Q[3:6] = c.accel_noise_density ** 2 * dt
            Q[6:9] = c.gyro_noise_density ** 2 * dt
            Q[9:12] = c.gyro_bias_walk ** 2 * dt
            Q[12:15] = c.accel_bias_walk ** 2 * dt
            Q[15:18] = (grow * sh2, grow * sh2, grow * sv2)
            Q[18] = c.baro_bias_walk ** 2 * dt
            if len(self._q_cache) >= _Q_CACHE_SIZE:
                self._q_cache.clear()      # (the receiver's accuracy changed: start over)
            self._q_cache[key] = Q
        return Q

    def _record(self) -> None:
        c, p, v = self._correction, self._p, self._v
        self._history.append((self._time_s, p[0] - c[0], p[1] - c[1], p[2] - c[2],
                              v[0] - c[3], v[1] - c[4], v[2] - c[5]))

    def _delayed(self, t_s: float):
        """Buffered (position, velocity) nearest time t_s, shifted by later corrections."""
        h = self._history
        k = len(h) - 1 - int(round((self._time_s - t_s) * self.config.imu_rate_hz))
        k = min(len(h) - 1, max(0, k))
        while k > 0 and abs(h[k - 1][0] - t_s) < abs(h[k][0] - t_s):
            k -= 1
        while k < len(h) - 1 and abs(h[k + 1][0] - t_s) < abs(h[k][0] - t_s):
            k += 1
        e, c = h[k], self._correction
        return ((e[1] + c[0], e[2] + c[1], e[3] + c[2]),
                (e[4] + c[3], e[5] + c[4], e[6] + c[5]))

    def _enqueue(self, fuse, *args) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.dropped_measurements += 1   # the oldest goes: a backlog is stale anyway
        self._queue.append((fuse, args))

    # -- fusion machinery ----------------------------------------------------------------
    def _fuse_group(self, name: str, rows, gate_sigma: float) -> bool:
        """Gate on the prior covariance, then fuse rows of (h, y, r): all or none.

        h = ((state index, coefficient), ...) is one sparse measurement row (every row
        of a group as long), y its innovation, r its noise variance (independent rows);
        the arithmetic is ``ekf_kernels.fuse_group``'s.
        """
        stats = self.stats[name]
        accepted, ratio, nis = fuse_group(
            self.P, self._dx, np.array([[i for i, _ in h] for h, _, _ in rows], dtype=np.int64),
            np.array([[c for _, c in h] for h, _, _ in rows], dtype=float),
            np.array([row[1] for row in rows], dtype=float),
            np.array([row[2] for row in rows], dtype=float), gate_sigma * gate_sigma)
        stats.last_test_ratio = ratio
        if not accepted:
            stats.rejected += 1
            return False
        stats.accepted += 1
        stats.last_accepted_s = self._time_s
        stats.nis_sum += nis
        stats.nis_dof += len(rows)
        self._inject()
        return True

    def _inject(self) -> None:
        """Fold the error estimate into the nominal state and zero it."""
        dx = self._dx.tolist()
        p, v, bg, ba, bgps, c = self._p, self._v, self._bg, self._ba, self._bgps, self._correction
        for i in range(3):
            p[i] += dx[i]
            v[i] += dx[3 + i]
            bg[i] += dx[9 + i]
            ba[i] += dx[12 + i]
            bgps[i] += dx[15 + i]
            c[i] += dx[i]
            c[3 + i] += dx[3 + i]
        self._bbaro += dx[18]
        self._q = quat_integrate(self._q, dx[6:9], 1.0)
        self._dx[:] = 0.0

    # -- measurements (queued; `predict` fuses them one group a cycle) ---------------------
    def update_gps(self, fix: GpsFix) -> None:
        """Queue a fix: position (with the bias states) and velocity, two groups."""
        self._last_gps = fix
        if not self.initialised or fix.fix_type < 3:
            return
        z = local_frame(self.origin).to_enu(fix.lat_deg, fix.lon_deg, fix.alt_m)
        t_meas = fix.time_s - self.config.gps_delay_s
        self._enqueue(self._fuse_gps_position, z, t_meas, fix)
        self._enqueue(self._fuse_gps_velocity, t_meas, fix)

    def _fuse_gps_position(self, z, t_meas: float, fix: GpsFix) -> None:
        c = self.config
        p_then, v_then = self._delayed(t_meas)
        d = max(0.0, self._time_s - t_meas)
        sh2, sv2 = self._gps_variance(fix)
        white = 1.0 - c.gps_bias_share
        rows = [(((i, 1.0), (3 + i, -d), (15 + i, 1.0)), z[i] - p_then[i] - self._bgps[i],
                 white * (sh2 if i < 2 else sv2)) for i in range(3)]
        t = self._time_s
        if self._fuse_group("gps_hpos", rows[:2], c.gps_gate_sigma):
            self._last_position_fusion_s, self._rejecting_since_s = t, None
        else:
            if self._rejecting_since_s is None:
                self._rejecting_since_s = t
            if t - self._rejecting_since_s >= c.gps_reset_timeout_s - 1e-9:
                self._reset_horizontal(z, p_then, v_then, d, fix, sh2)
        if self._fuse_group("gps_vpos", rows[2:], c.gps_gate_sigma):
            self._height_rejected_since_s = None
        else:
            if self._height_rejected_since_s is None:
                self._height_rejected_since_s = t
            if t - self._height_rejected_since_s >= c.gps_reset_timeout_s - 1e-9:
                self._reset_vertical(z, p_then, v_then, d, fix, sv2)

    def _fuse_gps_velocity(self, t_meas: float, fix: GpsFix) -> None:
        _, v_then = self._delayed(t_meas)
        d = max(0.0, self._time_s - t_meas)
        r = self.config.gps_velocity_noise_m_s ** 2
        # dv(t - d) = dv + d (R [f x] dtheta + R db_a): the tilt and accelerometer-bias
        # errors have been turning into velocity error since the fix was taken.
        (fx, fy, fz), R = self._last_force, self._last_rotation
        rows = []
        for i in range(3):
            ri0, ri1, ri2 = R[i]
            h = ((3 + i, 1.0), (6, d * (ri1 * fz - ri2 * fy)), (7, d * (ri2 * fx - ri0 * fz)),
                 (8, d * (ri0 * fy - ri1 * fx)), (12, d * ri0), (13, d * ri1), (14, d * ri2))
            rows.append((h, fix.velocity_enu_m_s[i] - v_then[i], r))
        self._fuse_group("gps_vel", rows, self.config.gps_gate_sigma)

    def _jump(self, i: int, z, p_then, v_then, d: float, fix: GpsFix) -> None:
        """Axis i of the state, now and buffered, moved so that it agrees with the fix
        (position less its bias state, and velocity) taken `d` s ago: by the jump then,
        and by the velocity's jump over the d s since. Not set to the fix itself: that is
        where the vehicle was, and the state then sat the delay's distance behind (v x
        0.1 s = 0.5 m at 5 m/s), and the next fixes were refused for another 5 s."""
        dv = fix.velocity_enu_m_s[i] - v_then[i]
        dp = z[i] - self._bgps[i] - p_then[i] + dv * d
        self._p[i] += dp
        self._v[i] += dv
        self._correction[i] += dp
        self._correction[3 + i] += dv
        self._reset_shift[i] += dp

    def _reset_horizontal(self, z, p_then, v_then, d: float, fix: GpsFix, sh2: float) -> None:
        """Jump to the GPS after it was refused too long (EKF2 does the same): the
        estimate, not the receiver, is then the more likely to be wrong."""
        for i in range(2):
            self._jump(i, z, p_then, v_then, d, fix)
        for i in (0, 1, 3, 4):
            self.P[i, :] = self.P[:, i] = 0.0
        self.P[0, 0] = self.P[1, 1] = sh2
        self.P[3, 3] = self.P[4, 4] = self.config.gps_velocity_noise_m_s ** 2
        self.gps_resets += 1
        self._rejecting_since_s = None
        self._last_position_fusion_s = self._time_s

    def _reset_vertical(self, z, p_then, v_then, d: float, fix: GpsFix, sv2: float) -> None:
        """Jump to the GPS height and climb rate after it and the barometer were both
        refused too long, and take the baro bias that makes the barometer agree."""
        self._jump(2, z, p_then, v_then, d, fix)
        baro = self._last_baro
        if baro is not None:
            self._bbaro = baro.altitude_m - self.origin[2] - self._p[2]
        for i in (2, 5, BBARO_):
            self.P[i, :] = self.P[:, i] = 0.0
        self.P[2, 2] = sv2
        self.P[5, 5] = self.config.gps_velocity_noise_m_s ** 2
        self.P[BBARO_, BBARO_] = self.config.baro_noise_m ** 2 + sv2
        self.height_resets += 1
        self._height_rejected_since_s = None

    def update_baro(self, sample: BaroSample) -> None:
        """Queue a barometric altitude: origin altitude + p_z + baro bias."""
        self._last_baro = sample
        if self.initialised:
            self._enqueue(self._fuse_baro, sample)

    def _fuse_baro(self, sample: BaroSample) -> None:
        p_then, _ = self._delayed(sample.time_s)
        y = sample.altitude_m - self.origin[2] - p_then[2] - self._bbaro
        if self._fuse_group("baro", [(((2, 1.0), (BBARO_, 1.0)), y,
                                      self.config.baro_noise_m ** 2)],
                            self.config.baro_gate_sigma):
            self._height_rejected_since_s = None

    def update_mag(self, sample: MagSample) -> None:
        """Queue a magnetometer sample (fused as heading, tilt from the estimate)."""
        self._last_mag = sample
        if self.initialised:
            self._enqueue(self._fuse_mag, sample)

    def _fuse_mag(self, sample: MagSample) -> None:
        """The field's bearing in the world, with the estimated attitude, should be the
        site's magnetic north: innovation N - bearing; H = d bearing / d theta."""
        R = quat_to_rotation(self._q)
        bearing, n = _field_bearing(R, sample)
        if n < 1e-8:     # no horizontal field (near a magnetic pole): no heading
            return
        # A world rotation phi turns the field by phi x m, its bearing by
        # phi_z - (phi_x mx + phi_y my) mz / n; phi = R theta for a body error theta.
        # With the site's field in place of the measured one (whose noise would
        # otherwise correlate gain and innovation, a slow drift of roll and pitch).
        hw = self._mag_bearing_row
        h = tuple((6 + j, hw[0] * R[0][j] + hw[1] * R[1][j] + hw[2] * R[2][j]) for j in range(3))
        y = wrap_pi(self._north_angle - bearing)
        sigma = self._heading_sigma(n)
        self._fuse_group("mag", [(h, y, sigma * sigma)], self.config.mag_gate_sigma)

    # -- output --------------------------------------------------------------------------
    def take_reset_shift(self) -> tuple[float, float, float] | None:
        """How far the resets since the last call moved the position estimate [m, ENU]
        (None: none). The flight core shifts its reference by it (PX4's reset deltas)."""
        if self._reset_shift == [0.0, 0.0, 0.0]:
            return None
        shift, self._reset_shift = tuple(self._reset_shift), [0.0, 0.0, 0.0]
        return shift

    @property
    def accel_bias_m_s2(self) -> tuple[float, float, float]:
        """The accelerometer bias estimated [m/s^2, body FLU]."""
        ba = self._ba
        return (ba[0], ba[1], ba[2])

    def sensor_health(self, t_s: float | None = None) -> SensorHealth:
        """Which sensors are fresh and in use at `t_s` [s] (default: the newest IMU
        sample's time): see `SensorHealth`. The GPS counts as used while all three of
        its groups (horizontal, vertical, velocity) pass their gates within the timeout."""
        imu = self._last_imu
        if t_s is None:
            t_s = imu.time_s if imu is not None else 0.0
        st = self.stats
        gps_used = [st[k].last_accepted_s for k in ("gps_hpos", "gps_vpos", "gps_vel")]
        gps_used_s = None if None in gps_used else min(gps_used)
        gps, baro, mag = self._last_gps, self._last_baro, self._last_mag
        return SensorHealth.assess(
            t_s, imu, mag and mag.time_s, baro and baro.time_s, gps and gps.time_s,
            st["mag"].last_accepted_s, st["baro"].last_accepted_s, gps_used_s)

    def estimate(self) -> StateEstimate:
        t = self._time_s if self._time_s is not None else 0.0
        euler = quat_to_euler(self._q)
        if not self.initialised:
            return StateEstimate(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), self._q, euler,
                                 self._rates, False)
        return StateEstimate(t, tuple(self._p), tuple(self._v), self._q, euler, self._rates,
                             self._healthy(t))

    def _healthy(self, t: float) -> bool:
        """The estimate is fit to fly on at `t` [s]: a fresh fix, a position fused within
        the reset timeout, and finite (the estimator is initialised)."""
        gps = self._last_gps
        return (gps is not None and t - gps.time_s < GPS_TIMEOUT_S
                and t - self._last_position_fusion_s < self.config.gps_reset_timeout_s
                and all(map(math.isfinite, (*self._p, *self._v))))

    def status(self) -> EstimatorStatus | None:
        """The innovation test ratios and what is fit to fly on, now (ESTIMATOR_STATUS:
        a ground station is to tell its user of a ratio above 1, a measurement refused);
        None before the filter is initialised (nothing fused yet)."""
        if not self.initialised:
            return None
        t, st = self._time_s, self.stats
        used = [st[k].last_accepted_s for k in ("baro", "gps_vpos")]
        height_used_s = max((u for u in used if u is not None), default=None)
        vertical = (height_used_s is not None
                    and t - height_used_s < self.config.gps_reset_timeout_s
                    and math.isfinite(self._p[2]) and math.isfinite(self._v[2]))
        P = self.P
        hpos, vel = st["gps_hpos"].last_test_ratio, st["gps_vel"].last_test_ratio
        return EstimatorStatus(
            t, all(map(math.isfinite, self._q)), vertical, self._healthy(t),
            not (hpos <= 1.0 and vel <= 1.0), vel, hpos,
            max(st["gps_vpos"].last_test_ratio, st["baro"].last_test_ratio),
            st["mag"].last_test_ratio, math.sqrt(max(P[0, 0], P[1, 1])), math.sqrt(P[2, 2]))
