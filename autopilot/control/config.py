# config.py - the controller's settings file (config/controller.toml)
"""Q, R, loop rate and feedforward switches, validated on load."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.config import CONFIG_DIR, ConfigError, Limits, lookup, number, read_toml

__all__ = ["ControllerConfig", "load_controller"]


@dataclass(frozen=True)
class ControllerConfig:
    """LQR weights (diagonals), loop rate [Hz] and feedforward switches."""

    q_diag: tuple[float, ...]
    r_diag: tuple[float, ...]
    rate_hz: float
    attitude_feedforward: bool
    thrust_feedforward: bool

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)


def _diagonal(table, key: str, size: int, description: str, strictly_positive: bool,
              path: Path) -> tuple[float, ...]:
    values = lookup(table, key, path)
    if not isinstance(values, list) or len(values) != size:
        raise ConfigError(f"{path}: '{key}' must be a list of {size} numbers, got {values!r}")
    return tuple(number(v, Limits(f"{key}[{i}]", "", description, 0.0,
                                  exclusive_minimum=strictly_positive), path)
                 for i, v in enumerate(values))


def _switch(table, key: str, path: Path) -> bool:
    value = lookup(table, key, path)
    if not isinstance(value, bool):
        raise ConfigError(f"{path}: '{key}' must be true or false, got {value!r}")
    return value


def load_controller(path: Path | str | None = None) -> ControllerConfig:
    """Read and validate a controller file (default: config/controller.toml).

    Q must be positive semi-definite and R positive definite; with diagonal weights
    that is every Q entry >= 0 and every R entry > 0.
    """
    path = Path(path) if path is not None else CONFIG_DIR / "controller.toml"
    table = read_toml(path)
    return ControllerConfig(
        q_diag=_diagonal(table, "lqr.Q_diag", 12, "state weight, Q >= 0", False, path),
        r_diag=_diagonal(table, "lqr.R_diag", 4, "input weight, R > 0", True, path),
        rate_hz=number(lookup(table, "loop.rate_hz", path),
                       Limits("loop.rate_hz", "Hz", "control loop rate", 0.0, 2000.0,
                              exclusive_minimum=True), path),
        attitude_feedforward=_switch(table, "feedforward.attitude", path),
        thrust_feedforward=_switch(table, "feedforward.thrust", path),
    )


