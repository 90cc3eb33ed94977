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
counter-clockwise seen from above (about +z body, FLU); that is also what the yaw
torque cQ (w2^2 + w4^2 - w1^2 - w3^2), the mixer's yaw row (-cQ for rotors 1 and 3:
the reaction opposes the spin), implies, though the paper's text calls them clockwise.
``tests/test_rotor_directions.py`` holds the plant, the mixer and this text together.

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

__all__ = ["PlantConstants", "rotor_terms", "state_derivative", "f", "rk4_step", "rk4_steps",
           "specific_force_body", "hover_state", "STATE_SIZE"]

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


def rk4_steps(x: list[float], omega_rad_s: list[float], omega_cmd_rad_s: list[float],
              dt_s: float, c: PlantConstants, motors: MotorModel, steps: int):
    """`steps` (>= 1) fixed RK4 steps of `dt_s` with the rotor command held.

    Returns (x_next, omega_next, touchdown): touchdown is the ENU velocity [m/s] the
    ground took away in the last step that landed the vehicle (see ``rk4_step``), or
    None.

    Written out in plain local floats: per step the four stages of ``state_derivative``
    (and ``MotorModel.clamp`` / ``stage_speeds``, ``rotor_terms``) with the same
    operations in the same order, so the result is bit for bit that of the textbook
    step built from them (tests/test_sitl_stage_times.py holds the two together),
    without a 13-element list per stage and the calls that cost more than the
    arithmetic. The rotor terms at a step's end are the next step's start: computed
    once.
    """
    lo, hi = motors.omega_min_rad_s, motors.omega_max_rad_s
    c1, c2, c3, c4 = omega_cmd_rad_s
    c1 = lo if c1 < lo else (hi if c1 > hi else float(c1))
    c2 = lo if c2 < lo else (hi if c2 > hi else float(c2))
    c3 = lo if c3 < lo else (hi if c3 > hi else float(c3))
    c4 = lo if c4 < lo else (hi if c4 > hi else float(c4))
    df, dh = motors.decay_full, motors.decay_half
    # rotor speeds at the start: instantaneous motors are at their command at once
    a1, a2, a3, a4 = (c1, c2, c3, c4) if df == 0.0 else omega_rad_s
    cT, cQ, dcT, m = c.cT, c.cQ, c.dcT, c.m
    ixx, iyy, izz, jr_ixx, jr_iyy = c.ixx, c.iyy, c.izz, c.jr_ixx, c.jr_iyy
    a_p, a_q, a_r, g, drag = c.a_p, c.a_q, c.a_r, c.g, c.drag_per_m
    ground = GROUND_Z_M
    h2, h6 = 0.5 * dt_s, dt_s / 6.0
    x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12 = x
    # rotor terms at the start (rotor_terms)
    s1, s2, s3, s4 = a1 * abs(a1), a2 * abs(a2), a3 * abs(a3), a4 * abs(a4)
    w_gamma = a1 - a2 + a3 - a4
    Ta = cT * (s1 + s2 + s3 + s4) / m
    tpa, tqa = dcT * (s2 - s4) / ixx, dcT * (s3 - s1) / iyy
    tra = cQ * (s2 + s4 - s1 - s3) / izz
    gpa, gqa = jr_ixx * w_gamma, jr_iyy * w_gamma
    touchdown = None
    left = steps
    while True:
        # rotor speeds at the middle and the end of the step (MotorModel.stage_speeds)
        if df == 0.0:
            m1, m2, m3, m4 = f1, f2, f3, f4 = c1, c2, c3, c4
        else:
            m1, m2, m3, m4 = (c1 + (a1 - c1) * dh, c2 + (a2 - c2) * dh, c3 + (a3 - c3) * dh,
                              c4 + (a4 - c4) * dh)
            f1, f2, f3, f4 = (c1 + (a1 - c1) * df, c2 + (a2 - c2) * df, c3 + (a3 - c3) * df,
                              c4 + (a4 - c4) * df)
        # k1 = state_derivative(x, w_start)
        ax1 = 2.0 * (x7 * x9 + x6 * x8) * Ta - drag * x3
        ay1 = 2.0 * (x8 * x9 - x6 * x7) * Ta - drag * x4
        az1 = (1.0 - 2.0 * (x7 * x7 + x8 * x8)) * Ta - g - drag * x5
        if x2 <= ground and x5 <= 0.0 and az1 <= 0.0:
            ax1 = ay1 = az1 = dw1 = dx1 = dy1 = dz1 = dp1 = dq1 = dr1 = 0.0
        else:
            dw1 = 0.5 * (-x7 * x10 - x8 * x11 - x9 * x12)
            dx1 = 0.5 * (x6 * x10 + x8 * x12 - x9 * x11)
            dy1 = 0.5 * (x6 * x11 + x9 * x10 - x7 * x12)
            dz1 = 0.5 * (x6 * x12 + x7 * x11 - x8 * x10)
            dp1 = a_p * x11 * x12 - gpa * x11 + tpa
            dq1 = a_q * x10 * x12 + gqa * x10 + tqa
            dr1 = a_r * x10 * x11 + tra
        # k2, k3 at x + dt/2 k with the middle rotor speed
        s1, s2, s3, s4 = m1 * abs(m1), m2 * abs(m2), m3 * abs(m3), m4 * abs(m4)
        w_gamma = m1 - m2 + m3 - m4
        Tm = cT * (s1 + s2 + s3 + s4) / m
        tpm, tqm = dcT * (s2 - s4) / ixx, dcT * (s3 - s1) / iyy
        trm = cQ * (s2 + s4 - s1 - s3) / izz
        gpm, gqm = jr_ixx * w_gamma, jr_iyy * w_gamma
        z2 = x2 + h2 * x5
        vx2 = x3 + h2 * ax1
        vy2 = x4 + h2 * ay1
        vz2 = x5 + h2 * az1
        qw2 = x6 + h2 * dw1
        qx2 = x7 + h2 * dx1
        qy2 = x8 + h2 * dy1
        qz2 = x9 + h2 * dz1
        p2 = x10 + h2 * dp1
        q2 = x11 + h2 * dq1
        r2 = x12 + h2 * dr1
        ax2 = 2.0 * (qx2 * qz2 + qw2 * qy2) * Tm - drag * vx2
        ay2 = 2.0 * (qy2 * qz2 - qw2 * qx2) * Tm - drag * vy2
        az2 = (1.0 - 2.0 * (qx2 * qx2 + qy2 * qy2)) * Tm - g - drag * vz2
        if z2 <= ground and vz2 <= 0.0 and az2 <= 0.0:
            ax2 = ay2 = az2 = dw2 = dx2 = dy2 = dz2 = dp2 = dq2 = dr2 = 0.0
        else:
            dw2 = 0.5 * (-qx2 * p2 - qy2 * q2 - qz2 * r2)
            dx2 = 0.5 * (qw2 * p2 + qy2 * r2 - qz2 * q2)
            dy2 = 0.5 * (qw2 * q2 + qz2 * p2 - qx2 * r2)
            dz2 = 0.5 * (qw2 * r2 + qx2 * q2 - qy2 * p2)
            dp2 = a_p * q2 * r2 - gpm * q2 + tpm
            dq2 = a_q * p2 * r2 + gqm * p2 + tqm
            dr2 = a_r * p2 * q2 + trm
        z3 = x2 + h2 * vz2
        vx3 = x3 + h2 * ax2
        vy3 = x4 + h2 * ay2
        vz3 = x5 + h2 * az2
        qw3 = x6 + h2 * dw2
        qx3 = x7 + h2 * dx2
        qy3 = x8 + h2 * dy2
        qz3 = x9 + h2 * dz2
        p3 = x10 + h2 * dp2
        q3 = x11 + h2 * dq2
        r3 = x12 + h2 * dr2
        ax3 = 2.0 * (qx3 * qz3 + qw3 * qy3) * Tm - drag * vx3
        ay3 = 2.0 * (qy3 * qz3 - qw3 * qx3) * Tm - drag * vy3
        az3 = (1.0 - 2.0 * (qx3 * qx3 + qy3 * qy3)) * Tm - g - drag * vz3
        if z3 <= ground and vz3 <= 0.0 and az3 <= 0.0:
            ax3 = ay3 = az3 = dw3 = dx3 = dy3 = dz3 = dp3 = dq3 = dr3 = 0.0
        else:
            dw3 = 0.5 * (-qx3 * p3 - qy3 * q3 - qz3 * r3)
            dx3 = 0.5 * (qw3 * p3 + qy3 * r3 - qz3 * q3)
            dy3 = 0.5 * (qw3 * q3 + qz3 * p3 - qx3 * r3)
            dz3 = 0.5 * (qw3 * r3 + qx3 * q3 - qy3 * p3)
            dp3 = a_p * q3 * r3 - gpm * q3 + tpm
            dq3 = a_q * p3 * r3 + gqm * p3 + tqm
            dr3 = a_r * p3 * q3 + trm
        # k4 at x + dt k3 with the end rotor speed
        s1, s2, s3, s4 = f1 * abs(f1), f2 * abs(f2), f3 * abs(f3), f4 * abs(f4)
        w_gamma = f1 - f2 + f3 - f4
        Tf = cT * (s1 + s2 + s3 + s4) / m
        tpf, tqf = dcT * (s2 - s4) / ixx, dcT * (s3 - s1) / iyy
        trf = cQ * (s2 + s4 - s1 - s3) / izz
        gpf, gqf = jr_ixx * w_gamma, jr_iyy * w_gamma
        z4 = x2 + dt_s * vz3
        vx4 = x3 + dt_s * ax3
        vy4 = x4 + dt_s * ay3
        vz4 = x5 + dt_s * az3
        qw4 = x6 + dt_s * dw3
        qx4 = x7 + dt_s * dx3
        qy4 = x8 + dt_s * dy3
        qz4 = x9 + dt_s * dz3
        p4 = x10 + dt_s * dp3
        q4 = x11 + dt_s * dq3
        r4 = x12 + dt_s * dr3
        ax4 = 2.0 * (qx4 * qz4 + qw4 * qy4) * Tf - drag * vx4
        ay4 = 2.0 * (qy4 * qz4 - qw4 * qx4) * Tf - drag * vy4
        az4 = (1.0 - 2.0 * (qx4 * qx4 + qy4 * qy4)) * Tf - g - drag * vz4
        if z4 <= ground and vz4 <= 0.0 and az4 <= 0.0:
            ax4 = ay4 = az4 = dw4 = dx4 = dy4 = dz4 = dp4 = dq4 = dr4 = 0.0
        else:
            dw4 = 0.5 * (-qx4 * p4 - qy4 * q4 - qz4 * r4)
            dx4 = 0.5 * (qw4 * p4 + qy4 * r4 - qz4 * q4)
            dy4 = 0.5 * (qw4 * q4 + qz4 * p4 - qx4 * r4)
            dz4 = 0.5 * (qw4 * r4 + qx4 * q4 - qy4 * p4)
            dp4 = a_p * q4 * r4 - gpf * q4 + tpf
            dq4 = a_q * p4 * r4 + gqf * p4 + tqf
            dr4 = a_r * p4 * q4 + trf
        # x + dt/6 (k1 + 2 (k2 + k3) + k4)
        n0 = x0 + h6 * (x3 + 2.0 * (vx2 + vx3) + vx4)
        n1 = x1 + h6 * (x4 + 2.0 * (vy2 + vy3) + vy4)
        n2 = x2 + h6 * (x5 + 2.0 * (vz2 + vz3) + vz4)
        n3 = x3 + h6 * (ax1 + 2.0 * (ax2 + ax3) + ax4)
        n4 = x4 + h6 * (ay1 + 2.0 * (ay2 + ay3) + ay4)
        n5 = x5 + h6 * (az1 + 2.0 * (az2 + az3) + az4)
        n6 = x6 + h6 * (dw1 + 2.0 * (dw2 + dw3) + dw4)
        n7 = x7 + h6 * (dx1 + 2.0 * (dx2 + dx3) + dx4)
        n8 = x8 + h6 * (dy1 + 2.0 * (dy2 + dy3) + dy4)
        n9 = x9 + h6 * (dz1 + 2.0 * (dz2 + dz3) + dz4)
        n10 = x10 + h6 * (dp1 + 2.0 * (dp2 + dp3) + dp4)
        n11 = x11 + h6 * (dq1 + 2.0 * (dq2 + dq3) + dq4)
        n12 = x12 + h6 * (dr1 + 2.0 * (dr2 + dr3) + dr4)
        inv_norm = 1.0 / math.sqrt(n6 * n6 + n7 * n7 + n8 * n8 + n9 * n9)
        n6 *= inv_norm
        n7 *= inv_norm
        n8 *= inv_norm
        n9 *= inv_norm
        if n2 < ground:
            # Touchdown is inelastic and friction holds the vehicle where it lands.
            n2 = ground
            n3 = n4 = n5 = n10 = n11 = n12 = 0.0
        if (n2 == ground and n3 == 0.0 and n4 == 0.0 and n5 == 0.0
                and (x2 > ground or x5 != 0.0)):
            touchdown = (-x3, -x4, -x5)   # it landed: the ground took this velocity
        left -= 1
        if left <= 0:
            return ([n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, n11, n12],
                    [f1, f2, f3, f4], touchdown)
        # the end of this step is the start of the next
        x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11, x12 = (
            n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, n11, n12)
        a1, a2, a3, a4 = f1, f2, f3, f4
        Ta, tpa, tqa, tra, gpa, gqa = Tf, tpf, tqf, trf, gpf, gqf


def rk4_step(x: list[float], omega_rad_s: list[float], omega_cmd_rad_s: list[float],
             dt_s: float, c: PlantConstants, motors: MotorModel):
    """Advance state and rotor speeds by one fixed step with the command held.

    The rotor speed at each RK4 stage comes from the motors' exact lag solution, so the
    motor lag adds no integration error. A step that ends below the ground ends on it,
    at rest (inelastic touchdown). Returns (x_next, omega_next).
    """
    xn, wn, _ = rk4_steps(x, omega_rad_s, omega_cmd_rad_s, dt_s, c, motors, 1)
    return xn, wn


def specific_force_body(x, w, c: PlantConstants) -> tuple[float, float, float]:
    """What an ideal accelerometer reads: (a - gravity) in body FLU [m/s^2].

    At rest on the ground this is +g along body z (the ground's push), in free fall zero.
    The acceleration is ``state_derivative``'s (same operations, without the rates and
    torques it does not need).
    """
    w1, w2, w3, w4 = w
    thrust_per_m = c.cT * (w1 * abs(w1) + w2 * abs(w2) + w3 * abs(w3) + w4 * abs(w4)) / c.m
    _, _, z, vx, vy, vz, qw, qx, qy, qz, _, _, _ = x
    drag = c.drag_per_m
    az = (1.0 - 2.0 * (qx * qx + qy * qy)) * thrust_per_m - c.g - drag * vz
    if z <= GROUND_Z_M and vz <= 0.0 and az <= 0.0:   # the ground carries it
        fx = fy = 0.0
        fz = 0.0 + c.g
    else:
        fx = 2.0 * (qx * qz + qw * qy) * thrust_per_m - drag * vx
        fy = 2.0 * (qy * qz - qw * qx) * thrust_per_m - drag * vy
        fz = az + c.g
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
