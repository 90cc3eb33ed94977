# pid_cascade.py - the PID cascade baseline, structured as PX4 builds its multicopter control
"""Position P -> velocity PID -> thrust vector -> quaternion attitude P -> body-rate PID.

The classical opponent of the paper's LQR, built the way PX4's multicopter controllers
are (mc_pos_control PositionControl, mc_att_control AttitudeControl, mc_rate_control
RateControl), in SI units, on the same state, setpoint and mixer as the LQR. No I/O.
docs/pid_cascade.md states the tuning procedure and the gains it gives for this vehicle.

Frames as everywhere here: world ENU, body FLU, ZYX Euler angles in the state
x = [P (3), v (3), phi, theta, psi, p, q, r].

1. Position P: v_sp = v_ref + Kp_pos (P_ref - P); the horizontal part limited to
   MPC_XY_VEL_MAX keeping the position correction first (PX4's constrainXY), the
   vertical to MPC_Z_VEL_MAX_UP / _DN.
2. Velocity PID with acceleration feedforward: a = a_ff + Kp_vel e_v + I_vel - Kd_vel a_meas
   (D on the measured acceleration, the velocity differenced and low-passed at 5 Hz as
   PX4's MPC_VELD_LP; with the default D = 0 that path is idle).
3. Thrust vector (PX4's _accelerationControl with MPC_ACC_DECOUPLE): the body z axis
   along (a_x, a_y, g), tilted at most MPC_TILTMAX_AIR; the vertical thrust m (a_z + g)
   clipped into the thrust range, the collective thrust the vertical one over the cosine
   of the tilt, the horizontal thrust at most sqrt(T_max^2 - T_z^2). T = |thrust vector|,
   made by the mixer along the current body z. Anti-windup: the vertical integrator stops
   while the vertical thrust is at a limit in the direction of the error (PX4), or the
   mixer reported that it could not deliver the thrust asked in that direction; the
   horizontal one tracks (back-calculation) the acceleration the limits took away.
4. Attitude P on quaternions (AttitudeControl): the reduced attitude (tilt) first, the
   yaw error scaled by MC_YAW_WEIGHT and the yaw gain divided by it; the error
   2 sign(q_e,w) q_e,xyz of q_e = q^-1 q_sp times the gains, plus the reference body
   rates of the flatness setpoint as feedforward (PX4 feeds the yaw rate forward; the
   setpoint here has all three), clipped to MC_*RATE_MAX.
5. Body-rate PID (RateControl): tau = Kp e + I - Kd dw/dt, the D term on the measured
   rate (differenced, low-passed by a 2nd-order Butterworth at IMU_DGYRO_CUTOFF), the
   integrator limited (MC_RR_INT_LIM as a share of the axis' torque range), scaled down
   for large errors (PX4's 1 - (e / 400 deg/s)^2), and stopped in the direction in which
   the mixer saturated (``sent``).

Each integrator is updated after the output that uses it (as PX4 does), so an update
uses the mixer's saturation from the previous frame's ``sent``.
"""
from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import control
import numpy as np

from autopilot.estimation.lowpass import LowPass2p, butterworth2
from autopilot.messages import Setpoint
from autopilot.vehicle.frames import euler_to_quat
from autopilot.vehicle.params import VehicleParams

__all__ = ["PidGains", "PidDesign", "PidCascadeController", "design_pid", "derive_gains",
           "rate_open_loop", "PHASE_MARGIN_DEG", "GAIN_MARGIN_DB", "LOOP_RATIO",
           "INTEGRATOR_DECADE", "YAW_BANDWIDTH_RATIO"]

# The tuning procedure's targets (docs/pid_cascade.md).
PHASE_MARGIN_DEG = 45.0      # the rate loop's least phase margin
GAIN_MARGIN_DB = 6.0         # and gain margin
LOOP_RATIO = 4.0             # each loop this many times slower than the one inside it
INTEGRATOR_DECADE = 10.0     # an integrator's zero this far below its loop's crossover
YAW_BANDWIDTH_RATIO = 0.7    # yaw rate crossover / roll's: PX4 autotune's 0.14 s / 0.2 s

# PX4 defaults kept as they are (parameter names in the comments).
_TILT_MAX_RAD = math.radians(45.0)                  # MPC_TILTMAX_AIR
_VEL_MAX_XY = 12.0                                  # MPC_XY_VEL_MAX [m/s]
_VEL_MAX_UP = 3.0                                   # MPC_Z_VEL_MAX_UP [m/s]
_VEL_MAX_DOWN = 1.5                                 # MPC_Z_VEL_MAX_DN [m/s]
_RATE_MAX = (math.radians(220.0), math.radians(220.0), math.radians(200.0))  # MC_*RATE_MAX
_YAW_WEIGHT = 0.4                                   # MC_YAW_WEIGHT
_RATE_INT_SHARE = 0.3                               # MC_RR_INT_LIM (share of full torque)
_D_CUTOFF_HZ = 30.0                                 # IMU_DGYRO_CUTOFF [Hz]
_VEL_D_CUTOFF_HZ = 5.0                              # MPC_VELD_LP [Hz]
_I_FACTOR_RATE = math.radians(400.0)                # RateControl's integrator fade [rad/s]
_GUARD = 0.01      # [deg, dB] the search's margin over its targets (its grid's error ~1e-4)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class PidGains:
    """Gains and limits of the cascade, SI units; per-axis tuples are (roll, pitch, yaw).

    pos_p_*: position P [1/s] (m/s per m). vel_p_* [1/s], vel_i_* [1/s^2], vel_d_* [-]:
    velocity PID (m/s^2 per m/s, per m, per m/s^2). att_p_rp, att_p_yaw: attitude P [1/s];
    yaw_weight: MC_YAW_WEIGHT [-]. rate_p [N m s/rad], rate_i [N m/rad], rate_d
    [N m s^2/rad]: body-rate PID; rate_int_limit [N m]; d_cutoff_hz: the D term's
    low-pass [Hz]. rate_max [rad/s], tilt_max [rad], vel_max_* [m/s]; thrust_min_n,
    thrust_max_n [N]: the mixer's range; rate_hz: the loop rate [Hz].
    """

    pos_p_xy: float
    pos_p_z: float
    vel_p_xy: float
    vel_i_xy: float
    vel_d_xy: float
    vel_p_z: float
    vel_i_z: float
    vel_d_z: float
    att_p_rp: float
    att_p_yaw: float
    yaw_weight: float
    rate_p: Vec3
    rate_i: Vec3
    rate_d: Vec3
    rate_int_limit: Vec3
    d_cutoff_hz: float
    rate_max: Vec3
    tilt_max: float
    vel_max_xy: float
    vel_max_up: float
    vel_max_down: float
    thrust_min_n: float
    thrust_max_n: float
    rate_hz: float


@dataclass(frozen=True)
class PidDesign:
    """The gains and the rate loops' figures the procedure met (``control.stability_margins``).

    crossover_rad_s, phase_margin_deg, gain_margin_db: (roll/pitch, yaw) rate loops.
    """

    gains: PidGains
    crossover_rad_s: tuple[float, float]
    phase_margin_deg: tuple[float, float]
    gain_margin_db: tuple[float, float]


def _loop_polys(inertia_kg_m2, kp, ki, kd, motor_time_constant_s, rate_hz, d_cutoff_hz,
                delay_frames=0):
    """Numerator and denominator (numpy, descending powers of z) of ``rate_open_loop``."""
    dt = 1.0 / rate_hz
    g_num, g_den = _unit_plant(float(motor_time_constant_s), float(rate_hz))
    b, a = (np.array(c) for c in butterworth2(d_cutoff_hz, rate_hz))
    # C(z) over the common denominator (z - 1) z a(z).
    zm1 = np.array([1.0, -1.0])
    z1 = np.array([1.0, 0.0])
    c_num = np.polyadd(np.polyadd(kp * np.polymul(np.polymul(zm1, z1), a),
                                  ki * dt * np.polymul(z1, a)),
                       kd / dt * np.polymul(np.polymul(zm1, zm1), b))
    c_den = np.polymul(np.polymul(zm1, z1), a)
    late = np.zeros(int(delay_frames) + 1)
    late[0] = 1.0                                   # z^d: d frames in flight
    return (np.polymul(c_num, g_num) / inertia_kg_m2,
            np.polymul(np.polymul(c_den, g_den), late))


@functools.lru_cache(maxsize=8)
def _unit_plant(tau: float, rate_hz: float):
    """1 / (s (tau s + 1)) behind a zero-order hold at `rate_hz` (``control.c2d``)."""
    g = control.c2d(control.tf([1.0], [tau, 1.0, 0.0]), 1.0 / rate_hz, "zoh")
    return np.asarray(g.num[0][0], dtype=float), np.asarray(g.den[0][0], dtype=float)


def rate_open_loop(inertia_kg_m2: float, kp: float, ki: float, kd: float,
                   motor_time_constant_s: float, rate_hz: float, d_cutoff_hz: float,
                   delay_frames: int = 0) -> control.TransferFunction:
    """The rate loop's open loop L(z) = C(z) G(z) z^-d at `rate_hz` (broken at the torque).

    G: inertia with the motor lag, 1 / (I s (tau s + 1)), behind a zero-order hold;
    C: Kp + Ki T/(z - 1) (the integrator used one frame after it is fed) +
    Kd (z - 1)/(T z) F(z), F the 2nd-order Butterworth low-pass on the D term;
    d: frames between a sample and its command's effect (0 in lockstep).
    """
    num, den = _loop_polys(inertia_kg_m2, kp, ki, kd, motor_time_constant_s, rate_hz,
                           d_cutoff_hz, delay_frames)
    return control.tf(num, den, 1.0 / rate_hz)


def _margins(loop) -> tuple[float, float, float]:
    """(crossover [rad/s], phase margin [deg], gain margin [dB]), ``control.stability_margins``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, _, _, wgc, _ = control.stability_margins(loop, method="poly")
    gm_db = 20.0 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    return float(wgc), float(pm), gm_db


def _fast_margins(num, den, rate_hz: float) -> tuple[float, float, float]:
    """The same three figures from the frequency response on a dense grid, for the
    searches (``control.stability_margins`` reports the final ones): the lowest phase
    margin over the gain crossovers, the lowest gain margin over the phase crossovers."""
    h = np.polyval(num, _Z_GRID) / np.polyval(den, _Z_GRID)
    mag = np.abs(h)
    above = mag >= 1.0
    idx = np.nonzero(above[:-1] != above[1:])[0]
    pm, wc = math.inf, math.nan
    for i in idx:
        f = (0.0 - math.log(mag[i])) / (math.log(mag[i + 1]) - math.log(mag[i]))
        hi = h[i] + f * (h[i + 1] - h[i])
        margin = math.degrees(math.atan2(hi.imag, hi.real)) + 180.0
        margin = (margin + 180.0) % 360.0 - 180.0
        if margin < pm:
            pm, wc = margin, (_GRID[i] + f * (_GRID[i + 1] - _GRID[i])) * rate_hz
    im = h.imag
    jdx = np.nonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (h.real[:-1] < 0.0))[0]
    gm_db = math.inf
    for j in jdx:
        f = im[j] / (im[j] - im[j + 1])
        re = h.real[j] + f * (h.real[j + 1] - h.real[j])
        if re < 0.0:
            gm_db = min(gm_db, -20.0 * math.log10(-re))
    return wc, pm, gm_db


# w T from 1e-4 to just below pi (the Nyquist frequency), log-spaced.
_GRID = np.logspace(-4.0, math.log10(math.pi * (1.0 - 1e-6)), 6000)
_Z_GRID = np.exp(1j * _GRID)


def _rate_pid(inertia: float, kp: float, tau: float) -> tuple[float, float, float]:
    """The procedure's PID for a proportional gain: D zero on the motor pole
    (Kd = tau Kp), I zero a decade below the nominal crossover Kp / I."""
    return kp, kp * (kp / inertia) / INTEGRATOR_DECADE, kp * tau


def _fast(inertia, kp, tau, rate_hz, d_cutoff_hz, delay_frames):
    p, i, d = _rate_pid(inertia, kp, tau)
    return _fast_margins(*_loop_polys(inertia, p, i, d, tau, rate_hz, d_cutoff_hz,
                                      delay_frames), rate_hz)


def _loop(inertia, kp, tau, rate_hz, d_cutoff_hz, delay_frames):
    p, i, d = _rate_pid(inertia, kp, tau)
    return rate_open_loop(inertia, p, i, d, tau, rate_hz, d_cutoff_hz, delay_frames)


def _bisect(f, lo: float, hi: float, iterations: int = 50) -> float:
    """The largest x in [lo, hi] (log scale) with f(x) true, f true at lo, false at hi."""
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        if f(mid):
            lo = mid
        else:
            hi = mid
    return lo


@functools.lru_cache(maxsize=16)
def design_pid(vehicle: VehicleParams, rate_hz: float = 250.0,
               d_cutoff_hz: float = _D_CUTOFF_HZ, delay_frames: int = 0) -> PidDesign:
    """The cascade's gains for `vehicle` by the stated procedure (docs/pid_cascade.md).

    1. Roll/pitch rate PID on ``rate_open_loop``: Kd = tau Kp, Ki = Kp (Kp/I) / 10, and
       the largest Kp with phase margin >= 45 deg and gain margin >= 6 dB.
    2. Yaw rate PID, same structure, Kp placing its crossover at 0.7 x roll's.
    3. Attitude P = rate crossover / 4 (roll/pitch; yaw from the yaw crossover).
    4. Horizontal velocity P = attitude P / 4; vertical velocity P = (1 / (tau + T_d)) / 4
       (its inner loop is the motor, lagged by the loop's delay T_d); each velocity I
       with its zero a decade below (P^2 / 10), D = 0. Position P = velocity P / 4.
    A motor time constant below one frame counts as one frame. `delay_frames`: the
    frames a command is late (0 in lockstep; a real-time link's measured delay, as the
    LQR is redesigned for it) enter the rate loop's model, which slows step 1's tune, and
    step 4's vertical loop as T_d = delay_frames / rate_hz.
    """
    tau = max(vehicle.motor_time_constant_s, 1.0 / rate_hz)
    ixx = vehicle.ixx_kg_m2

    def meets(kp: float) -> bool:
        _, pm, gm_db = _fast(ixx, kp, tau, rate_hz, d_cutoff_hz, delay_frames)
        return pm >= PHASE_MARGIN_DEG + _GUARD and gm_db >= GAIN_MARGIN_DB + _GUARD

    nyquist = math.pi * rate_hz
    if not meets(ixx * 0.1):
        raise ValueError(f"no rate loop keeps {PHASE_MARGIN_DEG:g} deg and "
                         f"{GAIN_MARGIN_DB:g} dB at {rate_hz:g} Hz, {delay_frames} frames late")
    kp_roll = _bisect(meets, ixx * 0.1, ixx * nyquist)
    wc_roll, pm_roll, gm_roll = _margins(_loop(ixx, kp_roll, tau, rate_hz, d_cutoff_hz,
                                               delay_frames))

    izz = vehicle.izz_kg_m2
    wc_target = YAW_BANDWIDTH_RATIO * wc_roll
    kp_yaw = _bisect(lambda kp: _fast(izz, kp, tau, rate_hz, d_cutoff_hz, delay_frames)[0]
                     <= wc_target, izz * 0.1, izz * nyquist)
    wc_yaw, pm_yaw, gm_yaw = _margins(_loop(izz, kp_yaw, tau, rate_hz, d_cutoff_hz,
                                            delay_frames))

    roll = _rate_pid(ixx, kp_roll, tau)
    pitch = _rate_pid(vehicle.iyy_kg_m2, kp_roll * vehicle.iyy_kg_m2 / ixx, tau)
    yaw = _rate_pid(izz, kp_yaw, tau)

    # Torque ranges of the mixer (one rotor of the pair at top speed, the other at idle).
    s_span = vehicle.rotor_speed_max_rad_s ** 2 - vehicle.rotor_speed_min_rad_s ** 2
    tau_rp = vehicle.arm_length_m * vehicle.thrust_coeff * s_span
    tau_yaw = 2.0 * vehicle.torque_coeff * s_span

    att_rp = wc_roll / LOOP_RATIO
    att_yaw = wc_yaw / LOOP_RATIO
    vel_xy = att_rp / LOOP_RATIO
    # The vertical loop's inner loop is the motor, and the frames in flight lag it as
    # much again (e^-sT ~ 1 / (1 + sT)): 200 ms late, (1 / tau) / 4 oscillated at its
    # phase crossover (0.65 Hz, +-0.7 m) with the rotors saturated 80 % of the time
    vel_z = (1.0 / (tau + delay_frames / rate_hz)) / LOOP_RATIO
    four_ct = 4.0 * vehicle.thrust_coeff
    gains = PidGains(
        pos_p_xy=vel_xy / LOOP_RATIO, pos_p_z=vel_z / LOOP_RATIO,
        vel_p_xy=vel_xy, vel_i_xy=vel_xy * vel_xy / INTEGRATOR_DECADE, vel_d_xy=0.0,
        vel_p_z=vel_z, vel_i_z=vel_z * vel_z / INTEGRATOR_DECADE, vel_d_z=0.0,
        att_p_rp=att_rp, att_p_yaw=att_yaw, yaw_weight=_YAW_WEIGHT,
        rate_p=(roll[0], pitch[0], yaw[0]), rate_i=(roll[1], pitch[1], yaw[1]),
        rate_d=(roll[2], pitch[2], yaw[2]),
        rate_int_limit=(_RATE_INT_SHARE * tau_rp, _RATE_INT_SHARE * tau_rp,
                        _RATE_INT_SHARE * tau_yaw),
        d_cutoff_hz=d_cutoff_hz, rate_max=_RATE_MAX, tilt_max=_TILT_MAX_RAD,
        vel_max_xy=_VEL_MAX_XY, vel_max_up=_VEL_MAX_UP, vel_max_down=_VEL_MAX_DOWN,
        thrust_min_n=four_ct * vehicle.rotor_speed_min_rad_s ** 2,
        thrust_max_n=four_ct * vehicle.rotor_speed_max_rad_s ** 2,
        rate_hz=float(rate_hz))
    return PidDesign(gains, (wc_roll, wc_yaw), (pm_roll, pm_yaw), (gm_roll, gm_yaw))


def derive_gains(vehicle: VehicleParams, rate_hz: float = 250.0,
                 delay_frames: int = 0) -> PidGains:
    """The gains of ``design_pid`` (the procedure of docs/pid_cascade.md)."""
    return design_pid(vehicle, float(rate_hz), delay_frames=int(delay_frames)).gains


def gains_for_delay(vehicle: VehicleParams, config, lo_frames: int, hi_frames: int
                    ) -> PidGains:
    """The gains for a loop `lo_frames`..`hi_frames` late (TIMESYNC): tuned for the longest,
    whose margins bound the shorter ones' (less delay, more phase); the delay
    adaptation's design for ``--controller pid``. `config`: the ControllerConfig (its
    rate)."""
    return derive_gains(vehicle, config.rate_hz, delay_frames=int(hi_frames))


def _constrain_xy(px: float, py: float, fx: float, fy: float, vmax: float):
    """p + f limited to |.| <= vmax, giving up the feedforward f before the correction p."""
    sx, sy = px + fx, py + fy
    if sx * sx + sy * sy <= vmax * vmax:
        return sx, sy
    pn = math.hypot(px, py)
    if pn >= vmax:
        return px / pn * vmax, py / pn * vmax
    # |p + s f| = vmax for the s in [0, 1): s^2 |f|^2 + 2 s p.f + |p|^2 - vmax^2 = 0
    ff = fx * fx + fy * fy
    pf = px * fx + py * fy
    s = (-pf + math.sqrt(pf * pf - ff * (pn * pn - vmax * vmax))) / ff
    return px + s * fx, py + s * fy


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qconj(q):
    return q[0], -q[1], -q[2], -q[3]


def _quat_from_axes(xb, yb, zb):
    """Quaternion of the rotation whose columns are the body axes (Shepperd's method)."""
    m00, m10, m20 = xb
    m01, m11, m21 = yb
    m02, m12, m22 = zb
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    if m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        return (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    if m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        return (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
    return (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s


class PidCascadeController:
    """The cascade: ``update`` gives the wrench, ``sent`` reports what the mixer made of it.

    Parameters
    ----------
    vehicle : VehicleParams
        The vehicle the controller believes in (mass, gravity, drag feedforward).
    gains : PidGains
        From ``derive_gains`` unless a study changes them.
    """

    def __init__(self, vehicle: VehicleParams, gains: PidGains):
        self.vehicle = vehicle
        self.gains = gains
        self._m = vehicle.mass_kg
        self._g = vehicle.gravity_m_s2
        self._drag_per_m = vehicle.drag_n_per_m_s / vehicle.mass_kg
        self._dt = 1.0 / gains.rate_hz
        # The velocity D path's first-order low-pass (MPC_VELD_LP), exact for a held input.
        self._veld_alpha = 1.0 - math.exp(-2.0 * math.pi * _VEL_D_CUTOFF_HZ * self._dt)
        self._request = np.zeros(4)
        self.reset()

    def reset(self) -> None:
        """Disarmed, or on the ground: integrators, filters and saturation cleared."""
        self.vel_int = [0.0, 0.0, 0.0]    # [m/s^2], world ENU
        self.rate_int = [0.0, 0.0, 0.0]   # [N m], body roll, pitch, yaw
        self._rates_prev = None
        self._d_filter = LowPass2p(self.gains.rate_hz, self.gains.d_cutoff_hz)
        self._vel_prev = None
        self._acc_meas = [0.0, 0.0, 0.0]
        # Mixer saturation last reported: (positive, negative) per [T, roll, pitch, yaw].
        self._sat_pos = [False, False, False, False]
        self._sat_neg = [False, False, False, False]
        self._request[:] = 0.0

    def sent(self, wrench_achieved: np.ndarray, saturated: bool) -> None:
        """What the mixer made of the last ``update``: the next integrator steps stop
        in each direction in which an axis got less than it asked for."""
        if not saturated:
            self._sat_pos = [False, False, False, False]
            self._sat_neg = [False, False, False, False]
            return
        req = self._request.tolist()
        got = [float(v) for v in wrench_achieved]
        for i in range(4):
            tol = 1e-9 * max(1.0, abs(req[i]))
            self._sat_pos[i] = got[i] < req[i] - tol
            self._sat_neg[i] = got[i] > req[i] + tol

    def update(self, x: np.ndarray, setpoint: Setpoint,
               accel_ff_m_s2: tuple[float, float, float]) -> np.ndarray:
        """Thrust and torques [N, N m, N m, N m] for state `x` tracking `setpoint`,
        with the reference acceleration `accel_ff_m_s2` [m/s^2, world ENU] fed forward."""
        k = self.gains
        dt = self._dt
        m, g = self._m, self._g
        px, py, pz, vx, vy, vz, phi, theta, psi, p, q, r = x.tolist()
        ref = setpoint.x_ref.tolist()
        rpx, rpy, rpz, rvx, rvy, rvz = ref[0:6]
        yaw_sp = ref[8]
        ffp, ffq, ffr = ref[9:12]
        afx, afy, afz = accel_ff_m_s2

        # 1. Position P -> velocity setpoint, limited (correction before feedforward).
        cx, cy = k.pos_p_xy * (rpx - px), k.pos_p_xy * (rpy - py)
        vsx, vsy = _constrain_xy(cx, cy, rvx, rvy, k.vel_max_xy)
        vsz = min(max(rvz + k.pos_p_z * (rpz - pz), -k.vel_max_down), k.vel_max_up)

        # 2. Velocity PID + acceleration feedforward (+ the believed drag).
        if self._vel_prev is not None and (k.vel_d_xy or k.vel_d_z):
            am, a = self._acc_meas, self._veld_alpha
            for i, (v, v0) in enumerate(zip((vx, vy, vz), self._vel_prev)):
                am[i] += a * ((v - v0) / dt - am[i])
        self._vel_prev = (vx, vy, vz)
        ex, ey, ez = vsx - vx, vsy - vy, vsz - vz
        vi = self.vel_int
        am = self._acc_meas
        drag = self._drag_per_m
        ax = afx + drag * rvx + k.vel_p_xy * ex + vi[0] - k.vel_d_xy * am[0]
        ay = afy + drag * rvy + k.vel_p_xy * ey + vi[1] - k.vel_d_xy * am[1]
        az = afz + drag * rvz + k.vel_p_z * ez + vi[2] - k.vel_d_z * am[2]

        # 3. Thrust vector: tilt from (ax, ay, g), limited; vertical thrust, then the
        # horizontal within what the top thrust leaves.
        h = math.hypot(ax, ay)
        tan_tilt = min(h / g, math.tan(k.tilt_max))
        tz_req = m * (az + g)
        tz = min(max(tz_req, k.thrust_min_n), k.thrust_max_n)
        txy = tz * tan_tilt
        txy_max = math.sqrt(max(k.thrust_max_n ** 2 - tz * tz, 0.0))
        txy = min(txy, txy_max)
        if h > 0.0:
            tx, ty = txy * ax / h, txy * ay / h
        else:
            tx = ty = 0.0
        thrust = math.sqrt(tx * tx + ty * ty + tz * tz)

        # Velocity integrators (anti-windup as in the module docstring).
        if (ez > 0.0 and (tz_req >= k.thrust_max_n or self._sat_pos[0])) or (
                ez < 0.0 and (tz_req <= k.thrust_min_n or self._sat_neg[0])):
            ez = 0.0
        if k.vel_p_xy > 0.0:
            back = 1.0 / (k.vel_p_xy * m)   # (a asked - a made) / Kp
            ex -= back * (m * ax - tx)
            ey -= back * (m * ay - ty)
        vi[0] += k.vel_i_xy * ex * dt
        vi[1] += k.vel_i_xy * ey * dt
        vi[2] += k.vel_i_z * ez * dt

        # 4. Attitude setpoint: body z along the thrust, heading yaw_sp (ZYX, as the
        # flatness feedforward builds it), then PX4's reduced-attitude quaternion P.
        zx, zy, zzz = tx / thrust, ty / thrust, tz / thrust
        cpsi, spsi = math.cos(yaw_sp), math.sin(yaw_sp)
        bxx, bxy, bxz = cpsi * zzz, spsi * zzz, -spsi * zy - cpsi * zx   # y_c x z_b
        n = math.sqrt(bxx * bxx + bxy * bxy + bxz * bxz)
        bxx, bxy, bxz = bxx / n, bxy / n, bxz / n
        byx, byy, byz = zy * bxz - zzz * bxy, zzz * bxx - zx * bxz, zx * bxy - zy * bxx
        qd = _quat_from_axes((bxx, bxy, bxz), (byx, byy, byz), (zx, zy, zzz))
        qc = euler_to_quat(phi, theta, psi)
        rates_sp = self._attitude(qc, qd)
        rsp = [rates_sp[0] + ffp, rates_sp[1] + ffq, rates_sp[2] + ffr]
        for i in range(3):
            lim = k.rate_max[i]
            rsp[i] = min(max(rsp[i], -lim), lim)

        # 5. Body-rate PID, D on the measured rate.
        rates = (p, q, r)
        prev = self._rates_prev if self._rates_prev is not None else rates
        dw = self._d_filter.apply(((p - prev[0]) / dt, (q - prev[1]) / dt, (r - prev[2]) / dt))
        self._rates_prev = rates
        ri = self.rate_int
        torque = [0.0, 0.0, 0.0]
        for i in range(3):
            e = rsp[i] - rates[i]
            torque[i] = k.rate_p[i] * e + ri[i] - k.rate_d[i] * dw[i]
            if (e > 0.0 and self._sat_pos[i + 1]) or (e < 0.0 and self._sat_neg[i + 1]):
                e = 0.0
            fade = max(0.0, 1.0 - (e / _I_FACTOR_RATE) ** 2)
            lim = k.rate_int_limit[i]
            ri[i] = min(max(ri[i] + fade * k.rate_i[i] * e * dt, -lim), lim)

        req = self._request
        req[0], req[1], req[2], req[3] = thrust, torque[0], torque[1], torque[2]
        return req.copy()

    def _attitude(self, qc, qd) -> Vec3:
        """Rate setpoint [rad/s, body] from PX4's quaternion attitude P: tilt first, the
        yaw part of the error scaled by the yaw weight."""
        k = self.gains
        # Current and desired body z in the world (third columns).
        w, x, y, z = qc
        ezx, ezy, ezz = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
        w, x, y, z = qd
        edx, edy, edz = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
        # Shortest rotation taking ez onto ed (world frame), applied to qc: the reduced
        # desired attitude, which has the current heading.
        dot = ezx * edx + ezy * edy + ezz * edz
        cx, cy, cz = ezy * edz - ezz * edy, ezz * edx - ezx * edz, ezx * edy - ezy * edx
        qw = 1.0 + dot
        if qw < 1e-6:   # opposite thrust directions: full attitude control instead
            qred = qd
        else:
            n = math.sqrt(qw * qw + cx * cx + cy * cy + cz * cz)
            qred = _qmul((qw / n, cx / n, cy / n, cz / n), qc)
        # The remaining yaw rotation about the desired body z, scaled by the weight.
        dy = _qmul(_qconj(qred), qd)
        if dy[0] < 0.0:
            dy = (-dy[0], -dy[1], -dy[2], -dy[3])
        wgt = k.yaw_weight
        half = math.atan2(dy[3], dy[0])
        qd_w = _qmul(qred, (math.cos(wgt * half), 0.0, 0.0, math.sin(wgt * half)))
        qe = _qmul(_qconj(qc), qd_w)
        sgn = 2.0 if qe[0] >= 0.0 else -2.0
        yaw_gain = k.att_p_yaw / wgt if wgt > 1e-4 else k.att_p_yaw
        return (k.att_p_rp * sgn * qe[1], k.att_p_rp * sgn * qe[2], yaw_gain * sgn * qe[3])
