# dynamics.py - the paper's nonlinear quadrotor plant, integrated with fixed-step RK4
"""Nonlinear rigid-body plant of the "+" quadrotor.

State x (13 floats): position [m] and velocity [m/s] in world ENU, attitude quaternion
(w, x, y, z) body FLU -> world, body rates p, q, r [rad/s]. A quaternion rather than
the paper's Euler angles, so a flipping vehicle (the paper's own start does flip) is
integrated without gimbal lock; Euler angles are derived from it when needed.

Equations (the paper's, with its first-derivative typo read as accelerations):
    a = R e_z T/m - g e_z - (drag/m) v
    p' = (Iyy-Izz)/Ixx q r - Jr/Ixx q wG + tau_phi/Ixx
    q' = (Izz-Ixx)/Iyy p r + Jr/Iyy p wG + tau_theta/Iyy
    r' = (Ixx-Iyy)/Izz p q + tau_psi/Izz
    quat' = 1/2 quat (x) (0, p, q, r)
with wG = w1 - w2 + w3 - w4 and the paper's mixer for T and tau. The gyroscopic term is
-omega x h for a rotor angular momentum h = Jr wG e_z, i.e. rotors 1 and 3 spin
counter-clockwise seen from above; that is also what the mixer's yaw row (-cQ for
rotors 1 and 3) implies, though the paper's text calls them clockwise.

Ground: a flat ground at z = 0 (the home altitude). While the vehicle touches it and
the rotors cannot lift it, the ground carries it: no acceleration, no rotation.

Everything is plain floats: numpy's per-call overhead on 3- and 4-element arrays costs
more than this arithmetic, and the step runs 1000 times per simulated second.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.vehicle.params import VehicleParams
from sitl.motors import MotorModel

__all__ = ["PlantConstants", "rotor_terms", "state_derivative", "f", "rk4_step", "specific_force_body",
           "hover_state", "STATE_SIZE"]

STATE_SIZE = 13
GROUND_Z_M = 0.0


class PlantConstants:
    """VehicleParams flattened into the products the derivative needs."""

    __slots__ = ("m", "g", "cT", "dcT", "cQ", "ixx", "iyy", "izz", "drag_per_m",
                 "a_p", "a_q", "a_r", "jr_ixx", "jr_iyy")

    def __init__(self, p: VehicleParams):
        self.m, self.g = p.mass_kg, p.gravity_m_s2
        self.cT, self.cQ = p.thrust_coeff, p.torque_coeff
        self.dcT = p.arm_length_m * p.thrust_coeff
        self.ixx, self.iyy, self.izz = p.ixx_kg_m2, p.iyy_kg_m2, p.izz_kg_m2
        self.drag_per_m = p.drag_n_per_m_s / p.mass_kg
        self.a_p = (p.iyy_kg_m2 - p.izz_kg_m2) / p.ixx_kg_m2
        self.a_q = (p.izz_kg_m2 - p.ixx_kg_m2) / p.iyy_kg_m2
        self.a_r = (p.ixx_kg_m2 - p.iyy_kg_m2) / p.izz_kg_m2
        self.jr_ixx = p.rotor_inertia_kg_m2 / p.ixx_kg_m2
        self.jr_iyy = p.rotor_inertia_kg_m2 / p.iyy_kg_m2


def rotor_terms(w, c: PlantConstants) -> tuple[float, float, float, float, float, float]:
    """What rotor speeds `w` [rad/s] contribute: (T/m, the three torques over their
    inertias, and the gyroscopic factors Jr wG / Ixx, Jr wG / Iyy).

    Separate from ``state_derivative`` because RK4's two middle stages share one rotor
    speed: computed once, used twice.
    """
    w1, w2, w3, w4 = w
    # Signed squares: a real motor never reverses (MotorModel clamps at 0), but the
    # paper's idealised actuators may ask for negative thrust, and then it reverses.
    s1, s2, s3, s4 = w1 * abs(w1), w2 * abs(w2), w3 * abs(w3), w4 * abs(w4)
    w_gamma = w1 - w2 + w3 - w4
    return (c.cT * (s1 + s2 + s3 + s4) / c.m, c.dcT * (s2 - s4) / c.ixx,
            c.dcT * (s3 - s1) / c.iyy, c.cQ * (s2 + s4 - s1 - s3) / c.izz,
            c.jr_ixx * w_gamma, c.jr_iyy * w_gamma)


def state_derivative(x, w, c: PlantConstants) -> list[float]:
    """dx/dt for state `x` (13 floats) and rotor speeds `w` (4 floats) [rad/s]."""
    return _derivative(x, rotor_terms(w, c), c)


def _derivative(x, rotors, c: PlantConstants) -> list[float]:
    _, _, z, vx, vy, vz, qw, qx, qy, qz, p, q, r = x
    return _rates(z, vx, vy, vz, qw, qx, qy, qz, p, q, r, rotors, c)


def _derivative_at(x, k, h: float, rotors, c: PlantConstants) -> list[float]:
    """dx/dt at the RK4 stage state x + h k, without building that state as a list."""
    return _rates(x[2] + h * k[2], x[3] + h * k[3], x[4] + h * k[4], x[5] + h * k[5],
                  x[6] + h * k[6], x[7] + h * k[7], x[8] + h * k[8], x[9] + h * k[9],
                  x[10] + h * k[10], x[11] + h * k[11], x[12] + h * k[12], rotors, c)


def _rates(z, vx, vy, vz, qw, qx, qy, qz, p, q, r, rotors, c: PlantConstants) -> list[float]:
    thrust_per_m, dp_tau, dq_tau, dr_tau, gyro_p, gyro_q = rotors
    drag = c.drag_per_m
    # Thrust direction: third column of the body-to-world rotation.
    ax = 2.0 * (qx * qz + qw * qy) * thrust_per_m - drag * vx
    ay = 2.0 * (qy * qz - qw * qx) * thrust_per_m - drag * vy
    az = (1.0 - 2.0 * (qx * qx + qy * qy)) * thrust_per_m - c.g - drag * vz
    if z <= GROUND_Z_M and vz <= 0.0 and az <= 0.0:
        # Resting on (or pressed into) the ground, which takes the load.
        return [vx, vy, vz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    return [vx, vy, vz, ax, ay, az,
            0.5 * (-qx * p - qy * q - qz * r),
            0.5 * (qw * p + qy * r - qz * q),
            0.5 * (qw * q + qz * p - qx * r),
            0.5 * (qw * r + qx * q - qy * p),
            c.a_p * q * r - gyro_p * q + dp_tau,
            c.a_q * p * r + gyro_q * p + dq_tau,
            c.a_r * p * q + dr_tau]


def f(t: float, x: np.ndarray, u: np.ndarray, params: VehicleParams) -> np.ndarray:
    """python-control style dynamics: dx/dt at time t [s] for rotor speeds u [rad/s].

    Convenience wrapper over ``state_derivative`` for linearisation and tests; the
    integrator calls the float version directly.
    """
    return np.array(state_derivative(list(map(float, x)), list(map(float, u)),
                                     PlantConstants(params)))


def rk4_step(x: list[float], omega_rad_s: list[float], omega_cmd_rad_s: list[float],
             dt_s: float, c: PlantConstants, motors: MotorModel):
    """Advance state and rotor speeds by one fixed step with the command held.

    The rotor speed at each RK4 stage comes from the motors' exact lag solution, so the
    motor lag adds no integration error. Returns (x_next, omega_next).
    """
    cmd = motors.clamp(omega_cmd_rad_s)
    w_start, w_half, w_full = motors.stage_speeds(omega_rad_s, cmd)
    h2 = 0.5 * dt_s
    mid = rotor_terms(w_half, c)
    k1 = _derivative(x, rotor_terms(w_start, c), c)
    k2 = _derivative_at(x, k1, h2, mid, c)
    k3 = _derivative_at(x, k2, h2, mid, c)
    k4 = _derivative_at(x, k3, dt_s, rotor_terms(w_full, c), c)
    h6 = dt_s / 6.0
    xn = [xi + h6 * (a + 2.0 * (b + d) + e) for xi, a, b, d, e in zip(x, k1, k2, k3, k4)]
    inv_norm = 1.0 / math.sqrt(xn[6] * xn[6] + xn[7] * xn[7] + xn[8] * xn[8] + xn[9] * xn[9])
    xn[6] *= inv_norm
    xn[7] *= inv_norm
    xn[8] *= inv_norm
    xn[9] *= inv_norm
    if xn[2] < GROUND_Z_M:
        # Touchdown is inelastic and friction holds the vehicle where it lands.
        xn[2] = GROUND_Z_M
        xn[3] = xn[4] = xn[5] = 0.0
        xn[10] = xn[11] = xn[12] = 0.0
    return xn, w_full


def specific_force_body(x, w, c: PlantConstants) -> tuple[float, float, float]:
    """What an ideal accelerometer reads: (a - gravity) in body FLU [m/s^2].

    At rest on the ground this is +g along body z (the ground's push), in free fall zero.
    """
    d = state_derivative(x, w, c)
    fx, fy, fz = d[3], d[4], d[5] + c.g
    qw, qx, qy, qz = x[6:10]
    # Rotate world -> body with the transpose of the body-to-world rotation.
    return ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy + qw * qz) * fy
            + 2 * (qx * qz - qw * qy) * fz,
            2 * (qx * qy - qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy
            + 2 * (qy * qz + qw * qx) * fz,
            2 * (qx * qz + qw * qy) * fx + 2 * (qy * qz - qw * qx) * fy
            + (1 - 2 * (qx * qx + qy * qy)) * fz)


def hover_state(position_m=(0.0, 0.0, 0.0), velocity_m_s=(0.0, 0.0, 0.0),
                yaw_rad: float = 0.0) -> list[float]:
    """A level state at a position and velocity, at rest in rotation."""
    return [*map(float, position_m), *map(float, velocity_m_s),
            math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2), 0.0, 0.0, 0.0]
