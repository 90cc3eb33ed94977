# params.py - the quadrotor's physical parameters
"""Physical parameters of the "+" quadrotor (the paper's table plus motor limits)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from autopilot.config import CONFIG_DIR, ConfigError, load_dataclass, read_toml, setting

__all__ = ["VehicleParams", "load_vehicle"]


@dataclass(frozen=True)
class VehicleParams:
    """Vehicle parameters in SI units; see config/vehicle.toml for their sources."""

    mass_kg: float = setting("paper.m", "kg", "mass")
    gravity_m_s2: float = setting("paper.g", "m/s^2", "gravitational acceleration")
    arm_length_m: float = setting("paper.d", "m", "arm length")
    thrust_coeff: float = setting("paper.cT", "N/(rad/s)^2", "thrust coefficient cT")
    torque_coeff: float = setting("paper.cQ", "N m/(rad/s)^2", "reaction-torque coefficient cQ")
    ixx_kg_m2: float = setting("paper.Ixx", "kg m^2", "moment of inertia about x")
    iyy_kg_m2: float = setting("paper.Iyy", "kg m^2", "moment of inertia about y")
    izz_kg_m2: float = setting("paper.Izz", "kg m^2", "moment of inertia about z")
    rotor_inertia_kg_m2: float = setting("paper.Jr", "kg m^2", "rotor inertia", exclusive_minimum=False)
    rotor_speed_max_rad_s: float = setting("motors.rotor_speed_max_rad_s", "rad/s",
                                          "maximum rotor speed")
    rotor_speed_min_rad_s: float = setting("motors.rotor_speed_min_rad_s", "rad/s",
                                          "armed idle rotor speed", exclusive_minimum=False)
    motor_time_constant_s: float = setting("motors.time_constant_s", "s",
                                          "motor lag time constant (0 = instantaneous)",
                                          maximum=1.0, exclusive_minimum=False)
    drag_n_per_m_s: float = setting("airframe.drag_n_per_m_s", "N/(m/s)",
                                   "linear translational drag", exclusive_minimum=False)

    def __post_init__(self) -> None:
        if self.rotor_speed_min_rad_s >= self.rotor_speed_max_rad_s:
            raise ConfigError(
                f"'motors.rotor_speed_min_rad_s' ({self.rotor_speed_min_rad_s}) must be below "
                f"'motors.rotor_speed_max_rad_s' ({self.rotor_speed_max_rad_s})")
        if self.hover_rotor_speed_rad_s >= self.rotor_speed_max_rad_s:
            raise ConfigError(
                f"'motors.rotor_speed_max_rad_s' ({self.rotor_speed_max_rad_s}) cannot lift the "
                f"vehicle: hover needs {self.hover_rotor_speed_rad_s:.1f} rad/s")

    @property
    def hover_thrust_n(self) -> float:
        """Total thrust that balances gravity [N]."""
        return self.mass_kg * self.gravity_m_s2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Speed of each rotor in hover [rad/s]."""
        return math.sqrt(self.hover_thrust_n / (4.0 * self.thrust_coeff))

    def replace(self, **changes) -> "VehicleParams":
        """A copy with some fields changed (e.g. a heavier payload for the simulator)."""
        return dataclasses.replace(self, **changes)


def load_vehicle(path: Path | str | None = None) -> VehicleParams:
    """Read and validate a vehicle file (default: the project's config/vehicle.toml)."""
    path = Path(path) if path is not None else CONFIG_DIR / "vehicle.toml"
    return load_dataclass(VehicleParams, read_toml(path), path)
