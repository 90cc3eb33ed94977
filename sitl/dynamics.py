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
A damaged propeller (``sitl.faults``' motor fault) scales rotor i's signed square
w_i |w_i| by its efficiency e_i in thrust and torque alike (`PlantConstants.
set_rotor_efficiency`; e_i = 1, the default, leaves every result bit for bit the same).

Drag (``python -m sitl --wind/--turbulence/--aero`` only; `AeroConstants`, the
coefficients of ``vehicle.toml [aero]``): a second pair of kernels,
``_derivative_aero_into`` and ``_rk4_steps_aero_into``, adds to the acceleration above
the aerodynamic force on the AIR-RELATIVE velocity v_a = v - wind, v_a^B = R^T v_a in
the body frame:
    rotor drag (the H force, Martin & Salaun 2010, as RotorS applies it per rotor):
        F_r^B = -lambda (|w1| + |w2| + |w3| + |w4|) (v_a^B_x, v_a^B_y, 0),
        linear in the in-plane air velocity and proportional to rotor speed;
    airframe drag (quadratic, body frame, as RotorPy's parasitic drag):
        F_f^B = -1/2 rho |v_a| (CdA_xy v_a^B_x, CdA_xy v_a^B_y, CdA_z v_a^B_z);
    a = ... + R (F_r^B + F_f^B) / m,
and the [airframe] linear drag acts on v_a too (in still air the same as above). Both
act at the centre of mass: no aerodynamic moments (blade flapping), no change of thrust
with inflow (no induced-velocity or translational-lift model), the rotor's own
rotation (w x r at the hub) left out of its air speed. The wind is held over each call
(one frame). The accelerometer feels this force (`specific_force_body_aero`): that it
does is the point of Martin & Salaun's paper. Without those flags the plant is the
paper's: the kernels above, unchanged, compiled and called as before.

Ground: a flat ground at z = 0 (the home altitude). While the vehicle touches it and
the rotors cannot lift it, the ground carries it: no acceleration, no rotation.

The derivative and the RK4 are compiled (numba, cached beside this file, as the EKF's
kernels are): the step runs 1000 times per simulated second, and in Python the calls
cost more than the arithmetic.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from autopilot.vehicle.params import VehicleParams
from sitl.motors import MotorModel

__all__ = ["PlantConstants", "AeroConstants", "state_derivative", "state_derivative_aero",
           "f", "rk4_step", "rk4_steps", "rk4_steps_aero", "specific_force_body",
           "specific_force_body_aero", "hover_state", "STATE_SIZE"]

STATE_SIZE = 13
GROUND_Z_M = 0.0
_VEC = types.float64[::1]


class PlantConstants:
    """VehicleParams flattened into the products the derivative needs."""

    __slots__ = ("m", "g", "cT", "dcT", "cQ", "ixx", "iyy", "izz", "drag_per_m",
                 "a_p", "a_q", "a_r", "jr_ixx", "jr_iyy", "rotor_efficiency", "packed")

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
        # Each rotor's share of its thrust and reaction torque (a damaged propeller:
        # sitl.faults' motor fault); 1.0 leaves every product bit for bit as it was.
        self.rotor_efficiency = (1.0, 1.0, 1.0, 1.0)
        self.packed = _packed(self)   # the same, as the compiled kernels take them

    def set_rotor_efficiency(self, efficiency) -> None:
        """Rotor i (1..4 at index 0..3) gives efficiency[i] (0..1) of its thrust and
        reaction torque from now on (the plant's derivative and `specific_force_body`)."""
        e = tuple(float(v) for v in efficiency)
        if len(e) != 4 or not all(0.0 <= v <= 1.0 for v in e):
            raise ValueError(f"four rotor efficiencies in [0, 1], got {efficiency!r}")
        self.rotor_efficiency = e
        self.packed[_EFFICIENCY:] = e


_EFFICIENCY = 14   # where the rotor efficiencies start in `packed`


def _packed(c: PlantConstants) -> np.ndarray:
    return np.array([c.m, c.g, c.cT, c.dcT, c.cQ, c.ixx, c.iyy, c.izz, c.drag_per_m,
                     c.a_p, c.a_q, c.a_r, c.jr_ixx, c.jr_iyy, *c.rotor_efficiency])


class AeroConstants:
    """The drag model's coefficients per unit mass, and the wind the plant flies in.

    `packed` is what the aero kernels take: [lambda / m, 1/2 rho CdA_xy / m,
    1/2 rho CdA_z / m, wind east, north, up (ENU, m/s)]. `set_wind_ned` changes the
    wind (once a frame: `sitl.server.Simulation`).

    Parameters
    ----------
    rotor_drag_kg_per_rad : lambda, in-plane force per rotor per (rad/s) per (m/s)
    frame_cd_area_xy_m2, frame_cd_area_z_m2 : the airframe's Cd*A along body x, y and z
    air_density_kg_m3 : rho
    mass_kg : the flown vehicle's mass
    """

    __slots__ = ("packed",)

    def __init__(self, rotor_drag_kg_per_rad: float, frame_cd_area_xy_m2: float,
                 frame_cd_area_z_m2: float, air_density_kg_m3: float, mass_kg: float):
        half_rho = 0.5 * air_density_kg_m3
        self.packed = np.array([rotor_drag_kg_per_rad / mass_kg,
                                half_rho * frame_cd_area_xy_m2 / mass_kg,
                                half_rho * frame_cd_area_z_m2 / mass_kg, 0.0, 0.0, 0.0])

    @classmethod
    def from_config(cls, aero, mass_kg: float) -> "AeroConstants":
        """From a `sitl.wind.AeroConfig` (``vehicle.toml [aero]``)."""
        return cls(aero.rotor_drag_kg_per_rad, aero.frame_cd_area_xy_m2,
                   aero.frame_cd_area_z_m2, aero.air_density_kg_m3, mass_kg)

    def set_wind_ned(self, north: float, east: float, down: float) -> None:
        """The air's velocity over ground from now on [m/s, NED]."""
        p = self.packed
        p[3], p[4], p[5] = east, north, -down

    @property
    def wind_ned(self) -> tuple[float, float, float]:
        p = self.packed
        return float(p[4]), float(p[3]), float(-p[5])


# Compiled for one signature each at import (or loaded from numba's cache beside this
# file): never a compile pause mid-flight, and a call with other types is a TypeError.
@njit(types.void(_VEC, _VEC, _VEC, _VEC), cache=True)
def _derivative_into(out, x, w, c):
    """out <- dx/dt for state x (13) and rotor speeds w (4) [rad/s]; c: `_packed`."""
    m, g, cT, dcT, cQ, ixx, iyy, izz, drag, a_p, a_q, a_r, jr_ixx, jr_iyy = (
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11], c[12],
        c[13])
    e1, e2, e3, e4 = c[14], c[15], c[16], c[17]   # rotor efficiencies (1: intact)
    w1, w2, w3, w4 = w[0], w[1], w[2], w[3]
    # Signed squares: a real motor never reverses (the command is clamped at 0), but the
    # paper's idealised actuators may ask for negative thrust, and then it reverses.
    # Each is scaled by its rotor's efficiency: thrust and reaction torque both.
    s1, s2, s3, s4 = (w1 * abs(w1) * e1, w2 * abs(w2) * e2, w3 * abs(w3) * e3,
                      w4 * abs(w4) * e4)
    w_gamma = w1 - w2 + w3 - w4
    thrust_per_m = cT * (s1 + s2 + s3 + s4) / m
    z, vx, vy, vz = x[2], x[3], x[4], x[5]
    qw, qx, qy, qz, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
    out[0], out[1], out[2] = vx, vy, vz
    # Thrust direction: third column of the body-to-world rotation.
    ax = 2.0 * (qx * qz + qw * qy) * thrust_per_m - drag * vx
    ay = 2.0 * (qy * qz - qw * qx) * thrust_per_m - drag * vy
    az = (1.0 - 2.0 * (qx * qx + qy * qy)) * thrust_per_m - g - drag * vz
    if z <= GROUND_Z_M and vz <= 0.0 and az <= 0.0:
        # Resting on (or pressed into) the ground, which takes the load.
        out[3:] = 0.0
        return
    out[3], out[4], out[5] = ax, ay, az
    out[6] = 0.5 * (-qx * p - qy * q - qz * r)
    out[7] = 0.5 * (qw * p + qy * r - qz * q)
    out[8] = 0.5 * (qw * q + qz * p - qx * r)
    out[9] = 0.5 * (qw * r + qx * q - qy * p)
    out[10] = a_p * q * r - jr_ixx * w_gamma * q + dcT * (s2 - s4) / ixx
    out[11] = a_q * p * r + jr_iyy * w_gamma * p + dcT * (s3 - s1) / iyy
    out[12] = a_r * p * q + cQ * (s2 + s4 - s1 - s3) / izz


@njit(types.Tuple((types.boolean, types.float64, types.float64, types.float64))(
    _VEC, _VEC, _VEC, types.float64, _VEC, types.float64, types.float64, types.float64,
    types.float64, types.int64), cache=True)
def _rk4_steps_into(x, w, cmd, dt, c, lo, hi, decay_full, decay_half, steps):
    """x, w <- `steps` RK4 steps of dt with the rotor command `cmd` held (in place).

    Returns (landed, the velocity the ground took in the steps that landed, summed)."""
    n = x.shape[0]
    for i in range(4):   # what the motors can reach
        cmd[i] = lo if cmd[i] < lo else (hi if cmd[i] > hi else cmd[i])
    if decay_full == 0.0:
        w[:] = cmd       # instantaneous motors are at their command at once
    k1, k2, k3, k4 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    xs = np.empty(n)
    w_mid, w_end = np.empty(4), np.empty(4)
    h2, h6 = 0.5 * dt, dt / 6.0
    landed, tx, ty, tz = False, 0.0, 0.0, 0.0
    for _ in range(steps):
        # the exact lag solution at the middle and the end of the step
        for i in range(4):
            w_mid[i] = cmd[i] + (w[i] - cmd[i]) * decay_half
            w_end[i] = cmd[i] + (w[i] - cmd[i]) * decay_full
        _derivative_into(k1, x, w, c)
        for i in range(n):
            xs[i] = x[i] + h2 * k1[i]
        _derivative_into(k2, xs, w_mid, c)
        for i in range(n):
            xs[i] = x[i] + h2 * k2[i]
        _derivative_into(k3, xs, w_mid, c)
        for i in range(n):
            xs[i] = x[i] + dt * k3[i]
        _derivative_into(k4, xs, w_end, c)
        z0, vx0, vy0, vz0 = x[2], x[3], x[4], x[5]
        for i in range(n):
            x[i] = x[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
        inv_norm = 1.0 / math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
        for i in range(6, 10):
            x[i] *= inv_norm
        if x[2] < GROUND_Z_M:
            # Touchdown is inelastic and friction holds the vehicle where it lands.
            x[2] = GROUND_Z_M
            x[3] = x[4] = x[5] = x[10] = x[11] = x[12] = 0.0
        if (x[2] == GROUND_Z_M and x[3] == 0.0 and x[4] == 0.0 and x[5] == 0.0
                and (z0 > GROUND_Z_M or vz0 != 0.0)):
            # the ground took this velocity: summed, so that a hop within the frame
            # does not hide the touchdown before it
            landed, tx, ty, tz = True, tx - vx0, ty - vy0, tz - vz0
        w[:] = w_end
    return landed, tx, ty, tz


# The drag model's kernels: the two above with the aerodynamic force added. Copies, not
# a shared core, so that the paper's kernels stay compiled exactly as they were (the
# nominal plant's speed and its results bit for bit).
@njit(types.void(_VEC, _VEC, _VEC, _VEC, _VEC), cache=True)
def _derivative_aero_into(out, x, w, c, a):
    """out <- dx/dt with the drag model; c: `_packed`, a: `AeroConstants.packed`."""
    m, g, cT, dcT, cQ, ixx, iyy, izz, drag, a_p, a_q, a_r, jr_ixx, jr_iyy = (
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11], c[12],
        c[13])
    e1, e2, e3, e4 = c[14], c[15], c[16], c[17]
    k_rotor, k_xy, k_z = a[0], a[1], a[2]
    w1, w2, w3, w4 = w[0], w[1], w[2], w[3]
    s1, s2, s3, s4 = (w1 * abs(w1) * e1, w2 * abs(w2) * e2, w3 * abs(w3) * e3,
                      w4 * abs(w4) * e4)
    w_gamma = w1 - w2 + w3 - w4
    thrust_per_m = cT * (s1 + s2 + s3 + s4) / m
    z, vx, vy, vz = x[2], x[3], x[4], x[5]
    qw, qx, qy, qz, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
    out[0], out[1], out[2] = vx, vy, vz
    # body -> world rotation R (its columns: body x, y, z in ENU)
    r00, r01, r02 = (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz),
                     2.0 * (qx * qz + qw * qy))
    r10, r11, r12 = (2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz),
                     2.0 * (qy * qz - qw * qx))
    r20, r21, r22 = (2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx),
                     1.0 - 2.0 * (qx * qx + qy * qy))
    ux, uy, uz = vx - a[3], vy - a[4], vz - a[5]          # air-relative velocity, ENU
    bx = r00 * ux + r10 * uy + r20 * uz                   # ... in the body frame (R^T)
    by = r01 * ux + r11 * uy + r21 * uz
    bz = r02 * ux + r12 * uy + r22 * uz
    speed = math.sqrt(ux * ux + uy * uy + uz * uz)
    k_in_plane = k_rotor * (abs(w1) + abs(w2) + abs(w3) + abs(w4)) + k_xy * speed
    fx, fy, fz = -k_in_plane * bx, -k_in_plane * by, -k_z * speed * bz   # per kg, body
    ax = r02 * thrust_per_m + r00 * fx + r01 * fy + r02 * fz - drag * ux
    ay = r12 * thrust_per_m + r10 * fx + r11 * fy + r12 * fz - drag * uy
    az = r22 * thrust_per_m + r20 * fx + r21 * fy + r22 * fz - g - drag * uz
    if z <= GROUND_Z_M and vz <= 0.0 and az <= 0.0:
        out[3:] = 0.0
        return
    out[3], out[4], out[5] = ax, ay, az
    out[6] = 0.5 * (-qx * p - qy * q - qz * r)
    out[7] = 0.5 * (qw * p + qy * r - qz * q)
    out[8] = 0.5 * (qw * q + qz * p - qx * r)
    out[9] = 0.5 * (qw * r + qx * q - qy * p)
    out[10] = a_p * q * r - jr_ixx * w_gamma * q + dcT * (s2 - s4) / ixx
    out[11] = a_q * p * r + jr_iyy * w_gamma * p + dcT * (s3 - s1) / iyy
    out[12] = a_r * p * q + cQ * (s2 + s4 - s1 - s3) / izz


@njit(types.Tuple((types.boolean, types.float64, types.float64, types.float64))(
    _VEC, _VEC, _VEC, types.float64, _VEC, _VEC, types.float64, types.float64,
    types.float64, types.float64, types.int64), cache=True)
def _rk4_steps_aero_into(x, w, cmd, dt, c, a, lo, hi, decay_full, decay_half, steps):
    """`_rk4_steps_into` with the drag model (`_derivative_aero_into`, wind in `a`)."""
    n = x.shape[0]
    for i in range(4):
        cmd[i] = lo if cmd[i] < lo else (hi if cmd[i] > hi else cmd[i])
    if decay_full == 0.0:
        w[:] = cmd
    k1, k2, k3, k4 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    xs = np.empty(n)
    w_mid, w_end = np.empty(4), np.empty(4)
    h2, h6 = 0.5 * dt, dt / 6.0
    landed, tx, ty, tz = False, 0.0, 0.0, 0.0
    for _ in range(steps):
        for i in range(4):
            w_mid[i] = cmd[i] + (w[i] - cmd[i]) * decay_half
            w_end[i] = cmd[i] + (w[i] - cmd[i]) * decay_full
        _derivative_aero_into(k1, x, w, c, a)
        for i in range(n):
            xs[i] = x[i] + h2 * k1[i]
        _derivative_aero_into(k2, xs, w_mid, c, a)
        for i in range(n):
            xs[i] = x[i] + h2 * k2[i]
        _derivative_aero_into(k3, xs, w_mid, c, a)
        for i in range(n):
            xs[i] = x[i] + dt * k3[i]
        _derivative_aero_into(k4, xs, w_end, c, a)
        z0, vx0, vy0, vz0 = x[2], x[3], x[4], x[5]
        for i in range(n):
            x[i] = x[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
        inv_norm = 1.0 / math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
        for i in range(6, 10):
            x[i] *= inv_norm
        if x[2] < GROUND_Z_M:
            x[2] = GROUND_Z_M
            x[3] = x[4] = x[5] = x[10] = x[11] = x[12] = 0.0
        if (x[2] == GROUND_Z_M and x[3] == 0.0 and x[4] == 0.0 and x[5] == 0.0
                and (z0 > GROUND_Z_M or vz0 != 0.0)):
            landed, tx, ty, tz = True, tx - vx0, ty - vy0, tz - vz0
        w[:] = w_end
    return landed, tx, ty, tz


def state_derivative(x, w, c: PlantConstants) -> list[float]:
    """dx/dt for state `x` (13 floats) and rotor speeds `w` (4 floats) [rad/s]."""
    out = np.empty(STATE_SIZE)
    _derivative_into(out, np.asarray(x, dtype=float), np.asarray(w, dtype=float), c.packed)
    return out.tolist()


def f(t: float, x: np.ndarray, u: np.ndarray, params: VehicleParams) -> np.ndarray:
    """python-control style dynamics: dx/dt at time t [s] for rotor speeds u [rad/s]."""
    return np.array(state_derivative(x, u, PlantConstants(params)))


def rk4_steps(x: list[float], omega_rad_s: list[float], omega_cmd_rad_s: list[float],
              dt_s: float, c: PlantConstants, motors: MotorModel, steps: int):
    """`steps` (>= 1) fixed RK4 steps of `dt_s` with the rotor command held.

    The command is clamped to what the motors reach, and the rotor speed at each RK4
    stage comes from the motors' exact lag solution, so the motor lag adds no
    integration error. A step that ends below the ground ends on it, at rest
    (inelastic touchdown).

    Returns (x_next, omega_next, touchdown) as plain floats: touchdown is the ENU
    velocity [m/s] the ground took away in the steps that landed the vehicle (summed),
    or None. Compiled (numba): the four steps of a frame cost about what one Python call
    does; tests/test_sitl_stage_times.py holds it to the textbook step built from
    ``state_derivative`` and ``MotorModel``.
    """
    xa = np.array(x, dtype=float)
    wa = np.array(omega_rad_s, dtype=float)
    landed, tx, ty, tz = _rk4_steps_into(
        xa, wa, np.array(omega_cmd_rad_s, dtype=float), dt_s, c.packed,
        motors.omega_min_rad_s, motors.omega_max_rad_s, motors.decay_full,
        motors.decay_half, steps)
    return xa.tolist(), wa.tolist(), (tx, ty, tz) if landed else None


def state_derivative_aero(x, w, c: PlantConstants, aero: AeroConstants) -> list[float]:
    """`state_derivative` with the drag model in `aero`'s wind."""
    out = np.empty(STATE_SIZE)
    _derivative_aero_into(out, np.asarray(x, dtype=float), np.asarray(w, dtype=float),
                          c.packed, aero.packed)
    return out.tolist()


def rk4_steps_aero(x: list[float], omega_rad_s: list[float], omega_cmd_rad_s: list[float],
                   dt_s: float, c: PlantConstants, aero: AeroConstants, motors: MotorModel,
                   steps: int):
    """`rk4_steps` with the drag model, the wind of `aero` held over the steps."""
    xa = np.array(x, dtype=float)
    wa = np.array(omega_rad_s, dtype=float)
    landed, tx, ty, tz = _rk4_steps_aero_into(
        xa, wa, np.array(omega_cmd_rad_s, dtype=float), dt_s, c.packed, aero.packed,
        motors.omega_min_rad_s, motors.omega_max_rad_s, motors.decay_full,
        motors.decay_half, steps)
    return xa.tolist(), wa.tolist(), (tx, ty, tz) if landed else None


def rk4_step(x: list[float], omega_rad_s: list[float], omega_cmd_rad_s: list[float],
             dt_s: float, c: PlantConstants, motors: MotorModel):
    """One step of ``rk4_steps``: returns (x_next, omega_next)."""
    xn, wn, _ = rk4_steps(x, omega_rad_s, omega_cmd_rad_s, dt_s, c, motors, 1)
    return xn, wn


def specific_force_body(x, w, c: PlantConstants) -> tuple[float, float, float]:
    """What an ideal accelerometer reads: (a - gravity) in body FLU [m/s^2].

    At rest on the ground this is +g along body z (the ground's push), in free fall zero.
    The acceleration is ``state_derivative``'s (same operations, without the rates and
    torques it does not need).
    """
    w1, w2, w3, w4 = w
    e1, e2, e3, e4 = c.rotor_efficiency
    thrust_per_m = c.cT * (w1 * abs(w1) * e1 + w2 * abs(w2) * e2 + w3 * abs(w3) * e3
                           + w4 * abs(w4) * e4) / c.m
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


def specific_force_body_aero(x, w, c: PlantConstants, aero: AeroConstants
                             ) -> tuple[float, float, float]:
    """`specific_force_body` with the drag model: (a - gravity) in body FLU [m/s^2],
    the acceleration `state_derivative_aero`'s (0 on the ground, which carries it)."""
    d = state_derivative_aero(x, w, c, aero)
    fx, fy, fz = d[3], d[4], d[5] + c.g
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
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
