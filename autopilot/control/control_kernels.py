# control_kernels.py - the control law's and the mixer's arithmetic, compiled (numba)
"""The arithmetic of one control frame that numpy and the interpreter made slow: the LQR's
tracking error and u = u_ff - K e (``law.LqrController``), the inverse mixer with its
desaturation (``vehicle.mixer.InverseMixer``) and the flatness feedforward
(``flatness.thrust_attitude_rates``). Those modules keep the documentation of what is
computed and why; these functions are its arithmetic, as plain loops over floats.

Measured (bench_core's stages, base and head run alternately, twice): the law 11.3 ->
2.6 us, the mixer 9.0 -> 4.7 us, the setpoint 14.9 -> 12.4 us (the trajectory's part is
still Python), the control cycle 45 -> 20 us; what is left is the call, the arrays and the
result objects around the kernels.

As ``estimation.ekf_kernels``: explicit signatures, compiled at import (or loaded from
numba's cache) when imported here, and built ahead of time by ``autopilot.build_kernels``
into an extension module that ``control_native`` loads, so the autopilot runs them
without numba or LLVM. With NUMBA_DISABLE_JIT=1 they run as ordinary Python.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types

__all__ = ["tracking_error", "law_command", "mix", "thrust_attitude_rates"]

_F8 = types.float64
_VEC = types.float64[::1]
_VEC3 = types.UniTuple(_F8, 3)
_VEC4 = types.UniTuple(_F8, 4)
_VEC6 = types.UniTuple(_F8, 6)
_PI = math.pi
_TWO_PI = 2.0 * math.pi
_MIN_THRUST_N = 1e-9   # below this (free fall) the attitude is undefined: keep level


@njit(types.void(_VEC, _VEC, _VEC, _VEC4, _VEC3, _VEC3), cache=True)
def tracking_error(x, x_ref, e, limits, tilt_x, tilt_y):
    """e <- X - X_ref, angles wrapped to (-pi, pi], horizontal errors yaw-aligned, then
    limited (``law.LqrController.error``).

    limits: (horizontal position error, below, above [m], tilt an error may ask for
    [rad]); a negative value is no limit. tilt_x, tilt_y: (K_p, K_v, K_angle) of the x
    and the y axis.
    """
    for i in range(12):
        e[i] = x[i] - x_ref[i]
    for i in range(6, 9):
        e[i] = _PI - (_PI - e[i]) % _TWO_PI   # Python's float % (numpy's np.mod)
    yaw = x[8]
    if yaw != 0.0:
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey, evx, evy = e[0], e[1], e[3], e[4]
        e[0], e[1] = c * ex + s * ey, -s * ex + c * ey
        e[3], e[4] = c * evx + s * evy, -s * evx + c * evy
    horizontal, below, above, tilt_limit = limits
    if horizontal >= 0.0:
        n = math.hypot(e[0], e[1])
        if n > horizontal:
            e[0] *= horizontal / n
            e[1] *= horizontal / n
        if e[2] > above:          # above the reference: the descent's limit
            e[2] = above
        elif e[2] < -below:
            e[2] = -below
    if tilt_limit >= 0.0:
        for i in range(2):
            kp, kv, ka = tilt_x if i == 0 else tilt_y
            if ka != 0.0:
                tilt = abs((kp * e[i] + kv * e[i + 3]) / ka)
                if tilt > tilt_limit:
                    scale = tilt_limit / tilt
                    e[i] *= scale
                    e[i + 3] *= scale


@njit(_VEC4(types.float64[:, ::1], _VEC, _VEC, _VEC, _VEC, _VEC4, _VEC3, _VEC3), cache=True)
def law_command(K, x, x_ref, u_ff, e, limits, tilt_x, tilt_y):
    """u = u_ff - K e, e the `tracking_error` (left in `e`) [N, N m, N m, N m]."""
    tracking_error(x, x_ref, e, limits, tilt_x, tilt_y)
    u0 = u1 = u2 = u3 = 0.0
    for i in range(12):
        ei = e[i]
        u0 += K[0, i] * ei
        u1 += K[1, i] * ei
        u2 += K[2, i] * ei
        u3 += K[3, i] * ei
    return u_ff[0] - u0, u_ff[1] - u1, u_ff[2] - u2, u_ff[3] - u3


@njit(types.Tuple((_VEC4, types.boolean, _VEC4))(_VEC4, types.boolean, _VEC6,
                                                  types.float64[:, ::1]), cache=True)
def mix(wrench, attitude_first, coeffs, M):
    """(rotor speeds 1..4 [rad/s], whether part of `wrench` was given up, the wrench
    those speeds make) in ``vehicle.mixer``'s order of desaturation.

    wrench: [T (N), tau_phi, tau_theta, tau_psi (N m)], finite; coeffs: the inverse's
    thrust, roll/pitch and yaw coefficients, the lowest and highest speed squared
    [(rad/s)^2] and the tolerance on them; M: the effectiveness matrix.
    """
    t, tau_phi, tau_theta, tau_psi = wrench
    a_t, a_rp, a_y, s_min, s_max, tol = coeffs
    c = a_t * t
    rr = a_rp * tau_phi      # roll part: +rr on rotor 2, -rr on rotor 4
    pp = a_rp * tau_theta    # pitch part: +pp on rotor 3, -pp on rotor 1
    y = a_y * tau_psi        # yaw part: +y on rotors 2, 4, -y on 1, 3
    s0, s1, s2, s3 = c - pp - y, c + rr + y, c + pp - y, c - rr + y
    lo_ok, hi_ok = s_min - tol, s_max + tol
    saturated = not (lo_ok <= s0 <= hi_ok and lo_ok <= s1 <= hi_ok
                     and lo_ok <= s2 <= hi_ok and lo_ok <= s3 <= hi_ok)
    if saturated:
        c = min(max(c, s_min), s_max)
        p, r = abs(pp), abs(rr)
        q = p if p > r else r
        if attitude_first and c + q > s_max:
            c = min(c, max(s_max - q, 0.5 * (s_min + s_max)))
        a = c - s_min          # room below the common thrust level
        b = s_max - c          # room above it
        if y >= 0.0:
            u_lo, u_hi = 0.0, y
        else:
            u_lo, u_hi = y, 0.0
        k = 1.0
        if q > 0.0:
            k = min(k, 0.5 * (a + b) / q)
            k = min(k, 2.0 * min(a, b) / (p + r))
        if p > 0.0:
            k = min(k, min(b + u_hi, a - u_lo) / p)
        if r > 0.0:
            k = min(k, min(a + u_hi, b - u_lo) / r)
        if y > 0.0:
            u = max(min(a - p * k, b - r * k, u_hi), 0.0)
        elif y < 0.0:
            u = min(max(p * k - b, r * k - a, u_lo), 0.0)
        else:
            u = 0.0
        pp *= k
        rr *= k
        s0, s1, s2, s3 = c - pp - u, c + rr + u, c + pp - u, c - rr + u
    # The clamp only absorbs round-off (the scales above made every s_i feasible)
    w0 = math.sqrt(min(max(s0, s_min), s_max))
    w1 = math.sqrt(min(max(s1, s_min), s_max))
    w2 = math.sqrt(min(max(s2, s_min), s_max))
    w3 = math.sqrt(min(max(s3, s_min), s_max))
    s0, s1, s2, s3 = w0 * w0, w1 * w1, w2 * w2, w3 * w3
    return ((w0, w1, w2, w3), saturated,
            (M[0, 0] * s0 + M[0, 1] * s1 + M[0, 2] * s2 + M[0, 3] * s3,
             M[1, 0] * s0 + M[1, 1] * s1 + M[1, 2] * s2 + M[1, 3] * s3,
             M[2, 0] * s0 + M[2, 1] * s1 + M[2, 2] * s2 + M[2, 3] * s3,
             M[3, 0] * s0 + M[3, 1] * s1 + M[3, 2] * s2 + M[3, 3] * s3))


@njit(types.Tuple((_F8, _VEC3, _VEC3))(_VEC3, _VEC3, _VEC3, _VEC3, _F8, _F8, _VEC3),
      cache=True)
def thrust_attitude_rates(velocity, acceleration, jerk, disturbance, psi, psi_dot, vehicle):
    """(T [N], (phi, theta, psi) [rad], (p, q, r) [rad/s, body FLU]) of the flat outputs
    (``flatness.thrust_attitude_rates``, where the construction is derived).

    velocity, acceleration, jerk: the reference's [m/s, m/s^2, m/s^3, ENU];
    disturbance: what the world adds [m/s^2, ENU]; psi, psi_dot: the reference yaw
    [rad] and its rate [rad/s]; vehicle: (mass [kg], gravity [m/s^2], drag [N s/m]).
    """
    m, g, drag = vehicle
    vx, vy, vz = velocity
    ax, ay, az = acceleration
    dx, dy, dz = disturbance
    ax, ay, az = ax - dx, ay - dy, az - dz
    jx, jy, jz = jerk
    # Thrust vector and its time derivative [N, N/s].
    tx, ty, tz = m * ax + drag * vx, m * ay + drag * vy, m * (az + g) + drag * vz
    dtx, dty, dtz = m * jx + drag * ax, m * jy + drag * ay, m * jz + drag * az
    thrust = math.sqrt(tx * tx + ty * ty + tz * tz)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    if thrust < _MIN_THRUST_N:
        yaw = np.fmod(psi + _PI, _TWO_PI)   # vehicle.frames.wrap_pi (exact, as math.fmod)
        if yaw <= 0.0:
            yaw += _TWO_PI
        return thrust, (0.0, 0.0, yaw - _PI), (0.0, 0.0, psi_dot)
    zx, zy, zz = tx / thrust, ty / thrust, tz / thrust
    # x_b = normalize(y_c x z_b), y_c = (-sin psi, cos psi, 0)
    xx, xy, xz = cpsi * zz, spsi * zz, -spsi * zy - cpsi * zx
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / n, xy / n, xz / n
    # y_b = z_b x x_b
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    # R = [x_b y_b z_b] -> ZYX Euler
    phi = math.atan2(yz, zz)
    theta = -math.asin(max(-1.0, min(1.0, xz)))
    yaw = math.atan2(xy, xx)
    # h = dz_b/dt = (dt/dt)_perp / T
    along = zx * dtx + zy * dty + zz * dtz
    hx, hy, hz = ((dtx - along * zx) / thrust, (dty - along * zy) / thrust,
                  (dtz - along * zz) / thrust)
    p = -(hx * yx + hy * yy + hz * yz)
    q = hx * xx + hy * xy + hz * xz
    # r from d/dt (x_b . y_c) = 0 with dx_b/dt = r y_b - q z_b, dy_c/dt = -psi_dot x_c
    r = (psi_dot * (xx * cpsi + xy * spsi) + q * (-zx * spsi + zy * cpsi)) / (
        -yx * spsi + yy * cpsi)
    return thrust, (phi, theta, yaw), (p, q, r)
