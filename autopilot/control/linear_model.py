# linear_model.py - the paper's hover linearisation, derived by hand
"""Linear model of the quadrotor at hover: dX/dt = A X + B u.

X = [Px, Py, Pz, vx, vy, vz, phi, theta, psi, p, q, r] (world ENU, body FLU) and
u = [dT, tau_phi, tau_theta, tau_psi], the input's deviation from hover thrust m g.
At hover (level, yaw 0, rotors balanced so wG = 0) the Jacobians of the paper's
equations are:
    d(vx)/dt = g theta          d(vy)/dt = -g phi        d(vz)/dt = dT / m
    (each minus drag/m times its own velocity)
    d(phi, theta, psi)/dt = (p, q, r)
    d(p, q, r)/dt = (tau_phi / Ixx, tau_theta / Iyy, tau_psi / Izz)
The gyroscopic and Coriolis terms are products of two small quantities and vanish.
The model holds for any yaw once x/y errors are expressed in the yaw-aligned frame
(see ``control.law``), since gravity is symmetric about the vertical.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from autopilot.vehicle.params import VehicleParams

__all__ = ["hover_linearization", "with_motor_lag", "zoh_discretize", "STATE_NAMES",
           "INPUT_NAMES"]

STATE_NAMES = ("Px", "Py", "Pz", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
INPUT_NAMES = ("T", "tau_phi", "tau_theta", "tau_psi")


def hover_linearization(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """A (12x12) and B (12x4) of the hover linearisation, in SI units."""
    g, m = params.gravity_m_s2, params.mass_kg
    a = np.zeros((12, 12))
    a[0:3, 3:6] = np.eye(3)
    a[3:6, 3:6] = -params.drag_n_per_m_s / m * np.eye(3)
    a[3, 7] = g
    a[4, 6] = -g
    a[6:9, 9:12] = np.eye(3)
    b = np.zeros((12, 4))
    b[5, 0] = 1.0 / m
    b[9, 1] = 1.0 / params.ixx_kg_m2
    b[10, 2] = 1.0 / params.iyy_kg_m2
    b[11, 3] = 1.0 / params.izz_kg_m2
    return a, b


def with_motor_lag(a: np.ndarray, b: np.ndarray, time_constant_s: float):
    """Augment (A, B) with a first-order lag on each input.

    The rotor speed lag omega' = (omega_c - omega)/tau, linearised at hover, is the same
    lag on thrust and torques (each is linear in omega^2 there). State [X, u_actual],
    input u_command.
    """
    n, k = b.shape
    aa = np.zeros((n + k, n + k))
    aa[:n, :n] = a
    aa[:n, n:] = b
    aa[n:, n:] = -np.eye(k) / time_constant_s
    ba = np.zeros((n + k, k))
    ba[n:, :] = np.eye(k) / time_constant_s
    return aa, ba


def zoh_discretize(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of x' = A x + B u over `dt_s` [s] with u held: the top rows of
    expm([[A, B], [0, 0]] dt), the identity ``scipy.signal.cont2discrete`` computes for
    "zoh" (scipy.signal itself is not imported: 48 MB and 0.8 s of the start-up)."""
    n, k = b.shape
    m = np.zeros((n + k, n + k))
    m[:n, :n] = a
    m[:n, n:] = b
    top = expm(m * dt_s)[:n]
    return top[:, :n], top[:, n:]
