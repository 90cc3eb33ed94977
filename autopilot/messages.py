# messages.py - the timestamped values passed between trajectory, controller and mixer
"""Small frozen messages with a time stamp and units, the contract between modules."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Setpoint", "RotorCommand"]


@dataclass(frozen=True)
class Setpoint:
    """What the controller tracks at `time_s` [s].

    x_ref: reference state [Px, Py, Pz (m), vx, vy, vz (m/s), phi, theta, psi (rad),
    p, q, r (rad/s)], world ENU / body FLU.
    u_ff: feedforward input [T (N), tau_phi, tau_theta, tau_psi (N m)].
    """

    time_s: float
    x_ref: np.ndarray
    u_ff: np.ndarray


@dataclass(frozen=True)
class RotorCommand:
    """Rotor speeds for rotors 1..4 (front, left, back, right) [rad/s] at `time_s` [s]."""

    time_s: float
    omega_rad_s: np.ndarray
    saturated: bool
