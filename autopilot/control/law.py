# law.py - the LQR tracking law u = u_ff - K (X - X_ref)
"""The state-feedback law and its start-up design.

Errors are formed the way the linear model assumes them: angle errors wrapped to
(-pi, pi] (a reference yaw of +179 deg and a measured -179 deg differ by 2 deg, not
358), and horizontal position and velocity errors rotated into the yaw-aligned frame,
in which the hover linearisation holds for any heading. At yaw 0 that rotation is the
identity, so the paper's controller is reproduced exactly.

A large horizontal error is limited before it reaches K (PX4 limits the velocity and
tilt setpoints its position loop may ask for: MPC_XY_VEL_MAX, MPC_TILTMAX_AIR): per axis,
the position and velocity errors are scaled down together so that the tilt they would
hold the vehicle at, (K_p e_p + K_v e_v) / K_angle, is at most ``MAX_TILT_ERROR_RAD``. A
linear law asked to fly back 1.9 m at 2.4 m/s (a takeoff in a 5 m/s wind) commanded
tilts past 90° and flipped the vehicle; on the paper's circle the errors are millimetres
and nothing is limited.

A large position error is limited first, to what makes the vehicle close it at no more
than ``SPEED_LIMITS_M_S`` (PX4's MPC_XY_CRUISE, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN
defaults): the law settles where K_p e_p = -K_v e_v, so a position error held at
v K_v / K_p closes at v. The horizontal error keeps its direction. Without it the tilt
limit alone let the vehicle run at its tilt's acceleration until the velocity term
balanced the whole error: a 20 m estimator reset (a GPS glitch outlasting the EKF's
5 s gate) sent it off at 14.6 m/s, tilted 52°, into the ground.

The error and the product are compiled (``autopilot.control.control_kernels``): numpy's
per-call overhead on 12 numbers was most of the law's 12 us.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.control.config import ControllerConfig
from autopilot.control.control_native import law_command, tracking_error
from autopilot.control.linear_model import hover_linearization
from autopilot.control.lqr import (LqrDesign, UnstableLoopError, design_lqr,
                                   discrete_spectral_radius, minimum_stable_rate_hz)
from autopilot.messages import Setpoint
from autopilot.vehicle.params import VehicleParams

__all__ = ["LqrController", "design_controller"]

MAX_TILT_ERROR_RAD = math.radians(35.0)   # the tilt a horizontal error may ask for
#: The speeds [m/s] at which a position error is closed at most: horizontal, up, down
SPEED_LIMITS_M_S = (5.0, 3.0, 1.0)


class LqrController:
    """u = u_ff - K e with e = X - X_ref, wrapped and yaw-aligned.

    Parameters
    ----------
    K : (4, 12) gain on [Px..r] giving [T, tau_phi, tau_theta, tau_psi] [N, N m].
    """

    def __init__(self, K: np.ndarray, max_tilt_error_rad: float | None = MAX_TILT_ERROR_RAD,
                 speed_limits_m_s: tuple[float, float, float] | None = SPEED_LIMITS_M_S):
        """max_tilt_error_rad: the tilt a horizontal error may ask for [rad];
        speed_limits_m_s: (horizontal, up, down) speeds a position error is closed at,
        at most [m/s]. None: no limit (the paper's law as written, for its
        reproduction)."""
        self.K = np.array(K, dtype=np.float64, order="C")
        if self.K.shape != (4, 12):
            raise ValueError(f"K must be 4x12, got {self.K.shape}")
        self._e = np.empty(12)
        #: the tilt an error may ask for now [rad] (None: no limit); the flight core
        #: lowers it while the vehicle takes off
        self.max_tilt_error_rad = max_tilt_error_rad
        k = self.K
        # (position gain, velocity gain, angle gain) of the x axis (pitch torque row) and
        # the y axis (roll torque row): the tilt an error asks for is their ratio
        self._tilt_x = (float(k[2, 0]), float(k[2, 3]), float(k[2, 7]))
        self._tilt_y = (float(k[1, 1]), float(k[1, 4]), float(k[1, 6]))
        # The position errors held at those speeds [m]: horizontal, below, above the
        # reference (None: no limit, or a K without position and velocity feedback)
        self._max_e = None
        if speed_limits_m_s is not None:
            xy = min(_kv_over_kp(*self._tilt_x[:2]), _kv_over_kp(*self._tilt_y[:2]))
            z = _kv_over_kp(k[0, 2], k[0, 5])
            if xy > 0.0 and z > 0.0:
                v_xy, v_up, v_down = speed_limits_m_s
                self._max_e = (float(v_xy * xy), float(v_up * z), float(v_down * z))

    def _limits(self) -> tuple[float, float, float, float]:
        """(horizontal, below, above [m], tilt [rad]) limits of the error; -1: none."""
        tilt = self.max_tilt_error_rad
        h, below, above = self._max_e or (-1.0, -1.0, -1.0)
        return h, below, above, -1.0 if tilt is None else tilt

    def error(self, x: np.ndarray, x_ref: np.ndarray) -> np.ndarray:
        """Tracking error X - X_ref in the controller's frame (reuses one buffer)."""
        tracking_error(_floats(x, 12), _floats(x_ref, 12), self._e, self._limits(),
                       self._tilt_x, self._tilt_y)
        return self._e

    def update(self, x: np.ndarray, setpoint: Setpoint) -> np.ndarray:
        """Thrust and torques [N, N m, N m, N m] for state `x` tracking `setpoint`."""
        return np.array(law_command(self.K, _floats(x, 12), _floats(setpoint.x_ref, 12),
                                    _floats(setpoint.u_ff, 4), self._e, self._limits(),
                                    self._tilt_x, self._tilt_y))


def _floats(a, n: int) -> np.ndarray:
    """`a` as the kernels take it: n contiguous float64 (the array itself when it is).
    Checked here because the built kernels check nothing: they read the memory they are
    given as that (another dtype or a shorter array read garbage, or crashed the process)."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"expected {n} numbers, got shape {a.shape}")
    return a


def _kv_over_kp(kp: float, kv: float) -> float:
    """K_v / K_p [s] of one axis (gains of one sign); 0 when it has no such feedback."""
    return kv / kp if kp * kv > 0.0 else 0.0


def design_controller(vehicle: VehicleParams, config: ControllerConfig,
                      max_tilt_error_rad: float | None = MAX_TILT_ERROR_RAD,
                      speed_limits_m_s: tuple[float, float, float] | None = SPEED_LIMITS_M_S,
                      ) -> tuple[LqrController, LqrDesign]:
    """Design K at hover and refuse a loop rate at which the sampled loop is unstable.

    Stability is checked for the loop as flown: zero-order hold at ``config.rate_hz``
    with the vehicle's motor lag.
    """
    a, b = hover_linearization(vehicle)
    design = design_lqr(a, b, config.Q, config.R)
    tau = vehicle.motor_time_constant_s
    radius = discrete_spectral_radius(a, b, design.K, config.rate_hz, tau)
    if radius >= 1.0:
        need = minimum_stable_rate_hz(a, b, design.K, tau)
        raise UnstableLoopError(
            f"control loop at {config.rate_hz:g} Hz is unstable with these Q, R and a "
            f"{tau * 1e3:g} ms motor lag (spectral radius {radius:.3f}); "
            f"it needs more than {need:.0f} Hz")
    return LqrController(design.K, max_tilt_error_rad, speed_limits_m_s), design
