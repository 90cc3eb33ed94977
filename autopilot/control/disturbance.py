# disturbance.py - the acceleration no model accounts for, from the accelerometer
"""A disturbance observer: what pushes the vehicle beyond the thrust it was sent and the
drag its model knows (a wind's drag, a wrong mass or thrust), as an acceleration that
the reference's feedforward then cancels.

The accelerometer measures the specific force f (all but gravity, body FLU). A model
vehicle sent thrust T would feel (T/m) z_b - (drag/m) v. What is left over is

    d = R (f - b_a) - (T_lag / m) e_z(body) + (drag / m) v     [m/s^2, world ENU]

with R the estimated attitude, b_a the estimator's accelerometer bias, and T_lag the
thrust sent through the motor's first-order lag (what the rotors deliver now, not what
was just asked). d is low-passed (time constant ``time_constant_s``) and limited.

Why it rejects what an LQR cannot: the flown thrust is in both f and T_lag, so d does
not depend on the law's own command (with the model right): it is not a loop the law
can destabilise, and a disturbance slower than the filter is cancelled to the filter's
lag, d - d_hat ~ tau_f dd/dt. On the paper's circle (a 20 s lap) a 5 m/s wind's drag
changes once a lap, which an LQR without integral action can only resist as a position
error. With the model wrong (a heavier vehicle), d does depend on T, by the ratio of the
masses: the law's vertical gain changes by that ratio inside the filter's band only.

It is the outer loop of incremental nonlinear dynamic inversion (Smeur, de Croon &
Chu, "Cascaded incremental nonlinear dynamic inversion for MAV disturbance rejection",
Control Engineering Practice 2018), which measured the same rejection of wind on a
quadrotor; PX4 and ArduPilot do not have it (their velocity integrators do the job
slowly). Pure: plain floats in, plain floats out.
"""
from __future__ import annotations

import math
from collections import deque

__all__ = ["DisturbanceObserver", "TIME_CONSTANT_S", "MAX_TILT_RAD", "MAX_VERTICAL_G"]

#: The filter's time constant [s]: 4x the 20 ms motor lag plus the 4 ms frame, slow
#: enough that the accelerometer's noise (0.063 m/s^2 a sample on rtk) averages to
#: 0.006 m/s^2, fast enough that a once-a-lap disturbance is cancelled to 3 %.
TIME_CONSTANT_S = 0.1
#: The largest acceleration it may cancel: horizontally a 35 deg tilt's, g tan(35 deg)
#: (the law's own limit on the tilt an error asks for, law.MAX_TILT_ERROR_RAD),
#: vertically half of g either way; a bad accelerometer cannot ask for more than that.
MAX_TILT_RAD = math.radians(35.0)
MAX_VERTICAL_G = 0.5


class DisturbanceObserver:
    """d_hat [m/s^2, world ENU], updated once a frame while the vehicle flies.

    Parameters
    ----------
    mass_kg, drag_n_per_m_s, motor_tau_s, gravity_m_s2 : the vehicle the autopilot
    believes in.
    time_constant_s : the low-pass filter's [s].
    """

    def __init__(self, mass_kg: float, drag_n_per_m_s: float, motor_tau_s: float,
                 gravity_m_s2: float, time_constant_s: float = TIME_CONSTANT_S):
        self._m, self._drag = mass_kg, drag_n_per_m_s
        self._tau_motor, self._tau = motor_tau_s, time_constant_s
        #: the limits of what it cancels [m/s^2]
        self.max_horizontal_m_s2 = gravity_m_s2 * math.tan(MAX_TILT_RAD)
        self.max_vertical_m_s2 = MAX_VERTICAL_G * gravity_m_s2
        self.value = (0.0, 0.0, 0.0)
        self._thrust_n: float | None = None    # the rotors' thrust now, modelled [N]
        #: frames from a command to the rotors (the loop delay measured): a thrust the
        #: model took as delivered while it was still on its way would be a disturbance
        #: that follows the law's own command, a loop of its own
        self.delay_frames = 0
        self._in_flight: deque[float] = deque()    # sent, not yet applied [N]
        self._alpha = (math.nan, 0.0, 0.0)   # (dt, motor's, filter's) gains for that dt

    def reset(self) -> None:
        """Nothing flown: no disturbance held, no thrust modelled."""
        self.value, self._thrust_n = (0.0, 0.0, 0.0), None
        self._in_flight.clear()

    def thrust_sent(self, thrust_n: float, dt_s: float) -> None:
        """The thrust the mixer sent [N], held for `dt_s` [s] once it arrives
        (``delay_frames`` later): the motor lag's model moves toward what arrives (exact
        for a first-order lag under a zero-order hold)."""
        if self._thrust_n is None:
            self._thrust_n = thrust_n
        queue = self._in_flight
        queue.append(thrust_n)
        a = self._gains(dt_s)[0]
        while len(queue) > self.delay_frames:
            self._thrust_n += a * (queue.popleft() - self._thrust_n)

    def _gains(self, dt_s: float) -> tuple[float, float]:
        """(motor lag's, filter's) discrete gains over `dt_s` [s] (kept for the next
        frame of the same length: every frame but one after a gap)."""
        cached = self._alpha
        if cached[0] != dt_s:
            motor = 1.0 - math.exp(-dt_s / self._tau_motor) if self._tau_motor > 0.0 else 1.0
            filt = 1.0 - math.exp(-dt_s / self._tau) if dt_s > 0.0 else 0.0
            cached = self._alpha = (dt_s, motor, filt)
        return cached[1], cached[2]

    def update(self, dt_s: float, specific_force_flu, accel_bias_flu, quaternion,
               velocity_enu_m_s, flying: bool, hold: bool = False) -> tuple[float, float, float]:
        """d_hat after one frame of `dt_s` [s].

        specific_force_flu, accel_bias_flu: the accelerometer's sample and the
        estimator's bias of it [m/s^2, body FLU]; quaternion: the attitude, body FLU ->
        world ENU (w, x, y, z); velocity_enu_m_s: the estimate [m/s]. flying: off the ground (the
        ground's push is no disturbance to cancel); False resets d_hat to zero, from
        which it rises with the filter when the vehicle lifts off. hold: the mixer gave
        up part of the last command; d_hat is held, as the LQI's integrators are
        (conditional integration). Why: the airframe's drag grows with the tilt into a
        wind, so while the rotors cannot deliver more, following d_hat closes a loop
        tilt -> drag -> d_hat -> tilt at their limits (30 % heavy in an 8 m/s wind it
        swung the attitude 15-47 deg every 1.6 s into the ground, in 3 of 12 flights;
        held, 12 of 12 flew).
        """
        if not flying or self._thrust_n is None:
            self.value = (0.0, 0.0, 0.0)
            return self.value
        if hold:
            return self.value
        (ax, ay, az), (bx, by, bz) = specific_force_flu, accel_bias_flu
        vx, vy, vz = velocity_enu_m_s
        fx, fy = ax - bx, ay - by
        fz = az - bz - self._thrust_n / self._m          # thrust is along body z
        if not math.isfinite(fx + fy + fz + vx + vy + vz):
            return self.value          # a sample to skip: hold what is known
        k = self._drag / self._m
        # R f with R the quaternion's rotation (autopilot.vehicle.frames.quat_to_rotation)
        w, qx, qy, qz = quaternion
        dx = ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy - w * qz) * fy
              + 2 * (qx * qz + w * qy) * fz + k * vx)
        dy = (2 * (qx * qy + w * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy
              + 2 * (qy * qz - w * qx) * fz + k * vy)
        dz = (2 * (qx * qz - w * qy) * fx + 2 * (qy * qz + w * qx) * fy
              + (1 - 2 * (qx * qx + qy * qy)) * fz + k * vz)
        a = self._gains(dt_s)[1]
        hx, hy, hz = self.value
        x, y, z = hx + a * (dx - hx), hy + a * (dy - hy), hz + a * (dz - hz)
        n, h_max, v_max = math.hypot(x, y), self.max_horizontal_m_s2, self.max_vertical_m_s2
        if n > h_max:
            x, y = x * h_max / n, y * h_max / n
        z = min(v_max, max(-v_max, z))
        self.value = (x, y, z)
        return self.value
