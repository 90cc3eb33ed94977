# frames.py - rotations and the ENU/FLU <-> NED/FRD boundary conversions
"""Attitude math and the one place where frames change.

Inside the plant and the controller everything is in the paper's frames: world ENU
(x East, y North, z Up), body FLU (x forward, y left, z up), ZYX Euler angles
(roll phi, pitch theta, yaw psi; psi = 0 faces East). MAVLink uses world NED and
body FRD; the functions ``*_to_ned`` / ``*_to_frd`` and back are the boundary.

Quaternions are (w, x, y, z) tuples of floats, rotating body vectors into the world
frame. Plain floats, not numpy: these run once per message or per RK4 stage, where
numpy's call overhead on 3-vectors costs more than the arithmetic.
"""
from __future__ import annotations

import math

__all__ = [
    "quat_to_euler", "euler_to_quat", "quat_to_rotation", "quat_integrate", "wrap_pi",
    "enu_to_ned", "ned_to_enu", "flu_to_frd", "frd_to_flu",
    "euler_enu_flu_to_ned_frd", "euler_ned_frd_to_enu_flu",
    "quat_enu_flu_to_ned_frd", "quat_ned_frd_to_enu_flu",
]

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi] [rad]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def quat_to_rotation(q: Quat) -> tuple[Vec3, Vec3, Vec3]:
    """Rotation matrix (rows) taking body vectors to world vectors."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def quat_to_euler(q: Quat) -> Vec3:
    """ZYX Euler angles (roll, pitch, yaw) [rad] of a body-to-world quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """Body-to-world quaternion of ZYX Euler angles, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def quat_integrate(q: Quat, w: Vec3, dt: float) -> Quat:
    """q advanced by body rate w [rad/s] held for dt [s]: q (x) exp(w dt / 2), renormalised.

    Exact for a constant rate; with dt = 1 it applies a body-frame rotation vector w [rad].
    """
    wx, wy, wz = w
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    if n * dt < 1e-12:
        return q
    half = 0.5 * n * dt
    s = math.sin(half) / n
    dw, dx, dy, dz = math.cos(half), wx * s, wy * s, wz * s
    a, b, c, d = q
    qw = a * dw - b * dx - c * dy - d * dz
    qx = a * dx + b * dw + c * dz - d * dy
    qy = a * dy - b * dz + c * dw + d * dx
    qz = a * dz + b * dy - c * dx + d * dw
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    return qw * inv, qx * inv, qy * inv, qz * inv


def enu_to_ned(v: Vec3) -> Vec3:
    """World vector ENU -> NED (x North, y East, z Down)."""
    return v[1], v[0], -v[2]


ned_to_enu = enu_to_ned  # the swap is its own inverse


def flu_to_frd(v: Vec3) -> Vec3:
    """Body vector FLU -> FRD (x forward, y right, z down)."""
    return v[0], -v[1], -v[2]


frd_to_flu = flu_to_frd  # its own inverse too


_SQRT_HALF = math.sqrt(0.5)


def quat_enu_flu_to_ned_frd(q: Quat) -> Quat:
    """Attitude quaternion body FLU -> world ENU  ->  body FRD -> world NED (w, x, y, z).

    ``q_ned_frd = q_ned_enu (x) q_enu_flu (x) q_flu_frd`` with the two fixed half turns
    ``q_ned_enu = (0, 1/sqrt2, 1/sqrt2, 0)`` (about the East+North diagonal) and
    ``q_flu_frd = (0, 1, 0, 0)`` (about body x), multiplied out. The paper's level
    attitude facing East, (1, 0, 0, 0), becomes (1/sqrt2, 0, 0, 1/sqrt2): yaw +90 deg in
    NED, i.e. facing East too. Both half turns are their own inverse, so the map is its
    own inverse, exactly (see `quat_ned_frd_to_enu_flu`). A unit quaternion stays unit.

    Parameters
    ----------
    q : (float, float, float, float)
        Body FLU -> world ENU rotation (w, x, y, z).

    Returns
    -------
    (float, float, float, float)
        Body FRD -> world NED rotation (w, x, y, z), the MAVLink convention.
    """
    w, x, y, z = q
    s = _SQRT_HALF
    return s * (w + z), s * (x + y), s * (x - y), s * (w - z)


quat_ned_frd_to_enu_flu = quat_enu_flu_to_ned_frd  # its own inverse (see above)


def euler_enu_flu_to_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Vec3:
    """Paper Euler angles -> MAVLink (roll, pitch, yaw) [rad].

    Roll keeps its sign (right side down is positive in both); pitch flips (in FLU a
    positive pitch lowers the nose, in FRD it raises it); yaw goes from
    counter-clockwise-from-East to clockwise-from-North, wrapped to (-pi, pi].
    """
    return roll_rad, -pitch_rad, wrap_pi(math.pi / 2 - yaw_rad)


def euler_ned_frd_to_enu_flu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Vec3:
    """MAVLink (roll, pitch, yaw) -> paper Euler angles [rad]."""
    return roll_rad, -pitch_rad, wrap_pi(math.pi / 2 - yaw_rad)
