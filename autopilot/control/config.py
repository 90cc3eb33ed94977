# config.py - the controller's settings file (config/controller.toml)
"""Which law, Q, R (and the LQI's integrator weights), loop rate and feedforward
switches, validated on load."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from autopilot.config import CONFIG_DIR, ConfigError, Limits, lookup, number, read_toml

__all__ = ["ControllerConfig", "load_controller", "CONTROLLERS", "Q_LIMITS", "R_LIMITS",
           "RATE_LIMITS", "QI_LIMITS"]

#: The laws ``--controller`` and controller.toml's ``type`` choose from: the paper's LQR
#: (redesigned for a late loop when one is measured), the LQI (the discrete LQR on the
#: model as flown, with position-error integrators: autopilot.control.delay_lqr), and the
#: baseline PID cascade built as PX4 builds it (autopilot.control.pid_cascade).
CONTROLLERS = ("lqr", "lqi", "pid")

# The rules for each weight and the rate, here and for the MAVLink parameters that set
# them (autopilot/parameters/table.py): Q positive semi-definite, R positive definite
# (with diagonal weights: every Q entry >= 0, every R entry > 0); the maxima of the
# weights only catch typing errors (the paper's largest weight is 10).
Q_LIMITS = Limits("lqr.Q_diag", "", "state weight, Q >= 0", 0.0, 1e6)
R_LIMITS = Limits("lqr.R_diag", "", "input weight, R > 0", 0.0, 1e6, exclusive_minimum=True)
RATE_LIMITS = Limits("loop.rate_hz", "Hz", "control loop rate", 0.0, 2000.0,
                     exclusive_minimum=True)
QI_LIMITS = Limits("lqi.Q_integral_diag", "", "integrator weight, >= 0", 0.0, 1e6)


@dataclass(frozen=True)
class ControllerConfig:
    """The law (`CONTROLLERS`), LQR weights (diagonals), loop rate [Hz], feedforward
    switches, and the LQI's weights on the integrals of the x, y, z errors [per m^2 s^2]."""

    q_diag: tuple[float, ...]
    r_diag: tuple[float, ...]
    rate_hz: float
    attitude_feedforward: bool
    thrust_feedforward: bool
    type: str = "lqr"
    q_integral_diag: tuple[float, ...] = (10.0, 10.0, 10.0)
    #: cancel the acceleration the accelerometer measures beyond the model's
    #: (autopilot.control.disturbance), in every law's feedforward
    disturbance_feedforward: bool = False

    @property
    def Q(self) -> np.ndarray:
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        return np.diag(self.r_diag)


def _diagonal(table, limits: Limits, size: int, path: Path) -> tuple[float, ...]:
    values = lookup(table, limits.key, path)
    if not isinstance(values, list) or len(values) != size:
        raise ConfigError(
            f"{path}: '{limits.key}' must be a list of {size} numbers, got {values!r}")
    return tuple(number(v, replace(limits, key=f"{limits.key}[{i}]"), path)
                 for i, v in enumerate(values))


def _switch(table, key: str, path: Path) -> bool:
    value = lookup(table, key, path)
    if not isinstance(value, bool):
        raise ConfigError(f"{path}: '{key}' must be true or false, got {value!r}")
    return value


def load_controller(path: Path | str | None = None, kind: str | None = None
                    ) -> ControllerConfig:
    """Read and validate a controller file (default: config/controller.toml).

    Each value is checked against Q_LIMITS, R_LIMITS, RATE_LIMITS and QI_LIMITS; `kind`
    (``--controller``) overrides the file's ``controller.type``.
    """
    path = Path(path) if path is not None else CONFIG_DIR / "controller.toml"
    table = read_toml(path)
    kind = lookup(table, "controller.type", path) if kind is None else kind
    if kind not in CONTROLLERS:
        raise ConfigError(f"{path}: 'controller.type' must be one of {', '.join(CONTROLLERS)}, "
                          f"got {kind!r}")
    return ControllerConfig(
        type=kind,
        q_integral_diag=_diagonal(table, QI_LIMITS, 3, path),
        q_diag=_diagonal(table, Q_LIMITS, 12, path),
        r_diag=_diagonal(table, R_LIMITS, 4, path),
        rate_hz=number(lookup(table, RATE_LIMITS.key, path), RATE_LIMITS, path),
        attitude_feedforward=_switch(table, "feedforward.attitude", path),
        thrust_feedforward=_switch(table, "feedforward.thrust", path),
        disturbance_feedforward=_switch(table, "feedforward.disturbance", path),
    )


