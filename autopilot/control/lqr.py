# lqr.py - LQR gain design and its checks
"""Design K with scipy's Riccati solvers and prove it: residual and discrete stability.

The paper's law u = -K (X - X_ref) is designed in continuous time but runs as a
sampled loop with a zero-order hold (and the motors lag behind); ``check_discrete``
tells whether that sampled loop is still stable at a given rate.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are, solve_discrete_are

from autopilot.control.linear_model import with_motor_lag, zoh_discretize

__all__ = ["LqrDesign", "design_lqr", "dlqr_gain", "riccati_residual",
           "discrete_spectral_radius", "minimum_stable_rate_hz", "UnstableLoopError"]


class UnstableLoopError(RuntimeError):
    """The sampled closed loop is unstable at the configured rate."""


@dataclass(frozen=True)
class LqrDesign:
    """K (4x12), Riccati solution S (12x12), continuous closed-loop eigenvalues."""

    K: np.ndarray
    S: np.ndarray
    eigenvalues: np.ndarray
    riccati_residual: float  # ||S A + A'S - S B R^-1 B' S + Q|| / ||Q||


def riccati_residual(a, b, q, r, s) -> float:
    """Relative residual of the continuous algebraic Riccati equation."""
    res = s @ a + a.T @ s - s @ b @ np.linalg.solve(r, b.T @ s) + q
    return float(np.linalg.norm(res) / np.linalg.norm(q))


def design_lqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
               tolerance: float = 1e-8) -> LqrDesign:
    """K = R^-1 B' S minimising the integral of x'Qx + u'Ru.

    The computation ``control.lqr`` makes without slycot (python-control, with matplotlib
    behind it, would cost the autopilot about 33 MB and 0.3 s at start-up: it is
    imported only where the PID cascade is designed).
    """
    s = solve_continuous_are(a, b, q, r)
    k = np.linalg.solve(r, b.T @ s)
    e = np.linalg.eigvals(a - b @ k)
    residual = riccati_residual(a, b, q, r, s)
    if residual > tolerance:
        raise ArithmeticError(f"Riccati residual {residual:.2e} exceeds {tolerance:.0e}")
    return LqrDesign(K=k, S=s, eigenvalues=np.asarray(e), riccati_residual=residual)


def dlqr_gain(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """K = (R + B'SB)^-1 B'SA minimising the sum of x'Qx + u'Ru for x+ = A x + B u (what
    ``control.dlqr`` computes without slycot)."""
    s = solve_discrete_are(a, b, q, r)
    return np.linalg.solve(b.T @ s @ b + r, b.T @ s @ a)


def discrete_spectral_radius(a, b, k, rate_hz: float, motor_time_constant_s: float = 0.0):
    """Largest |eigenvalue| of the loop sampled at `rate_hz` with a zero-order hold.

    With a motor time constant > 0 the plant is augmented with the motor lag first.
    Below 1 the sampled loop is stable.
    """
    if motor_time_constant_s > 0.0:
        a, b = with_motor_lag(a, b, motor_time_constant_s)
        k = np.hstack([k, np.zeros((k.shape[0], a.shape[0] - k.shape[1]))])
    ad, bd = zoh_discretize(a, b, 1.0 / rate_hz)
    return float(np.max(np.abs(np.linalg.eigvals(ad - bd @ k))))


def minimum_stable_rate_hz(a, b, k, motor_time_constant_s: float = 0.0,
                           lo_hz: float = 1.0, hi_hz: float = 10_000.0) -> float:
    """Lowest loop rate at which the sampled loop is stable (bisection, to 0.1 Hz)."""
    while hi_hz - lo_hz > 0.1:
        mid = 0.5 * (lo_hz + hi_hz)
        if discrete_spectral_radius(a, b, k, mid, motor_time_constant_s) < 1.0:
            hi_hz = mid
        else:
            lo_hz = mid
    return hi_hz
