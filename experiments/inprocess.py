# inprocess.py - one readable loop: true plant, LQR on the true state, mixer, motors
"""Fly the plant in-process with the controller fed the TRUE state.

No MAVLink, no sensors, no estimator: this is the paper's own setting, and the ceiling
for what the full stack can do. Physics runs with fixed-step RK4 at `physics_hz`; the
controller runs every `physics_hz / control_hz` steps and its command is held in
between (a zero-order hold, as on a flight controller).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from autopilot.control.law import LqrController
from autopilot.messages import Setpoint
from autopilot.vehicle.frames import quat_to_euler
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import VehicleParams
from sitl.dynamics import PlantConstants, rk4_step
from sitl.motors import MotorModel

__all__ = ["Flight", "fly", "paper_state"]

# A flight has diverged once it is upside down or this far from its reference [m].
DIVERGED_ERROR_M = 50.0


@dataclass
class Flight:
    """What one in-process flight logged, once per control step."""

    time_s: list[float] = field(default_factory=list)
    state: list[np.ndarray] = field(default_factory=list)      # paper's 12-state X, true
    reference: list[np.ndarray] = field(default_factory=list)  # X_ref
    rotor_speed_rad_s: list[list[float]] = field(default_factory=list)  # actual speeds
    saturated: list[bool] = field(default_factory=list)
    diverged_at_s: float | None = None

    def arrays(self):
        """(t, X, X_ref, omega) as numpy arrays."""
        return (np.asarray(self.time_s), np.asarray(self.state),
                np.asarray(self.reference), np.asarray(self.rotor_speed_rad_s))


def paper_state(x13) -> np.ndarray:
    """The paper's X = [P, v, phi, theta, psi, p, q, r] from the plant's quaternion state."""
    return np.array([*x13[0:6], *quat_to_euler(x13[6:10]), *x13[10:13]])


def _signed_sqrt(s):
    return [math.copysign(math.sqrt(abs(v)), v) for v in s]


def fly(vehicle: VehicleParams, controller: LqrController,
        reference: Callable[[float], Setpoint], x0: list[float], duration_s: float,
        physics_hz: float = 1000.0, control_hz: float = 1000.0,
        ideal_actuators: bool = False, fly_on_after_divergence_s: float = 0.0) -> Flight:
    """Fly `duration_s` from plant state `x0` tracking `reference(t)`.

    ideal_actuators: the paper's setting, where the commanded thrust and torques are
    produced exactly and at once (rotors without lag, speed limit or lower bound, so
    they may reverse). Otherwise the inverse mixer with its desaturation feeds the
    motor model (lag, [0, max] speed).
    fly_on_after_divergence_s: how long to keep flying once the flight has diverged
        (to show what happens next); the flight stops after that.
    """
    dt = 1.0 / physics_hz
    steps_per_control = round(physics_hz / control_hz)
    if abs(steps_per_control * control_hz - physics_hz) > 1e-9 * physics_hz:
        raise ValueError("physics_hz must be a whole multiple of control_hz")
    consts = PlantConstants(vehicle)
    mixer = InverseMixer(vehicle)
    if ideal_actuators:
        motors = MotorModel(0.0, math.inf, dt, omega_min_rad_s=-math.inf)
    else:
        motors = MotorModel(vehicle.motor_time_constant_s, vehicle.rotor_speed_max_rad_s, dt)
    x = list(map(float, x0))
    omega = [vehicle.hover_rotor_speed_rad_s if x[2] > 0 else 0.0] * 4
    omega_cmd = omega
    log = Flight()
    for i in range(round(duration_s * physics_hz)):
        if i % steps_per_control == 0:
            t = i * dt
            X = paper_state(x)
            sp = reference(t)
            u = controller.update(X, sp)
            if ideal_actuators:
                omega_cmd, saturated = _signed_sqrt(mixer.allocate_unbounded(u)), False
            else:
                mixed = mixer.mix(u)
                omega_cmd, saturated = mixed.omega_rad_s.tolist(), mixed.saturated
            log.time_s.append(t)
            log.state.append(X)
            log.reference.append(sp.x_ref)
            log.rotor_speed_rad_s.append(list(omega))
            log.saturated.append(saturated)
            tilt_cos = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
            off = math.dist(x[0:3], sp.x_ref[0:3])
            if log.diverged_at_s is None and not (tilt_cos > 0.0 and off < DIVERGED_ERROR_M):
                log.diverged_at_s = t  # the negated test also catches NaN
            if log.diverged_at_s is not None and t >= log.diverged_at_s + fly_on_after_divergence_s:
                break
        x, omega = rk4_step(x, omega, omega_cmd, dt, consts, motors)
    return log
