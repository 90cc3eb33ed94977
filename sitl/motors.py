# motors.py - first-order rotor-speed lag with saturation
"""Motor model: each rotor follows its speed command through a first-order lag.

The command is first clamped to [omega_min, omega_max] (a real motor neither reverses,
omega_min = 0, nor exceeds its top speed); the lag is integrated exactly, omega(t) = c + (omega0 - c) exp(-t / tau),
so the update is exact for a command held over a step and never overshoots.
"""
from __future__ import annotations

import math

__all__ = ["MotorModel"]


class MotorModel:
    """Exact first-order lag for four rotors with a held command.

    Parameters
    ----------
    time_constant_s : motor time constant tau [s]; 0 makes the rotors follow at once.
    omega_max_rad_s : top rotor speed [rad/s].
    omega_min_rad_s : lowest rotor speed [rad/s]; 0 for a real motor, -inf only for the
        paper's idealised reversible actuators.
    dt_s : physics step [s]; the decay factors for a full and a half step are precomputed
        because RK4 needs the rotor speed at the middle of the step too.

    The plant's integrator (``sitl.dynamics.rk4_steps``) applies them: the command
    clamped into [omega_min, omega_max], then c + (omega - c) decay at each stage.
    """

    __slots__ = ("omega_min_rad_s", "omega_max_rad_s", "decay_full", "decay_half")

    def __init__(self, time_constant_s: float, omega_max_rad_s: float, dt_s: float,
                 omega_min_rad_s: float = 0.0):
        self.omega_min_rad_s = omega_min_rad_s
        self.omega_max_rad_s = omega_max_rad_s
        if time_constant_s > 0.0:
            self.decay_full = math.exp(-dt_s / time_constant_s)
            self.decay_half = math.exp(-0.5 * dt_s / time_constant_s)
        else:
            self.decay_full = self.decay_half = 0.0
