# select.py - which estimator the autopilot runs (config/estimator.toml's `type`)
"""One place that maps the config file's ``type`` to an estimator class."""
from __future__ import annotations

from pathlib import Path

from autopilot.config import CONFIG_DIR, ConfigError, load_dataclass, read_toml
from autopilot.estimation.complementary import ComplementaryConfig, ComplementaryEstimator
from autopilot.estimation.ekf import Ekf, EkfConfig

__all__ = ["EstimatorConfig", "load_estimator_config", "make_estimator", "ESTIMATORS"]

EstimatorConfig = EkfConfig | ComplementaryConfig

#: type name -> estimator class (each names its config dataclass in `config_type`)
ESTIMATORS = {"ekf": Ekf, "complementary": ComplementaryEstimator}


def load_estimator_config(path: Path | str | None = None,
                          override_type: str | None = None) -> EstimatorConfig:
    """The config of the estimator that `path`'s ``type`` (or `override_type`) names."""
    path = Path(path) if path is not None else CONFIG_DIR / "estimator.toml"
    table = read_toml(path)
    kind = override_type or table.get("type")
    if kind not in ESTIMATORS:
        raise ConfigError(f"{path}: 'type' must be one of {sorted(ESTIMATORS)}, got {kind!r}")
    return load_dataclass(ESTIMATORS[kind].config_type, table, path)


def make_estimator(config: EstimatorConfig, gravity_m_s2: float):
    """A fresh estimator for `config` (initialises itself on the ground)."""
    for cls in ESTIMATORS.values():
        if isinstance(config, cls.config_type):
            return cls(config, gravity_m_s2)
    raise TypeError(f"no estimator takes {type(config).__name__}")
