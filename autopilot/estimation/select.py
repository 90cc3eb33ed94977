# select.py - which estimator the autopilot runs (config/estimator.toml's `type`)
"""One place that maps the config file's ``type`` to an estimator class."""
from __future__ import annotations

from pathlib import Path

from autopilot.config import CONFIG_DIR, ConfigError, load_dataclass, read_toml
from autopilot.estimation.complementary import ComplementaryConfig, ComplementaryEstimator
from autopilot.estimation.ekf import Ekf, EkfConfig

__all__ = ["EstimatorConfig", "load_estimator_config", "estimator_for_sensors", "tuning_names",
           "make_estimator", "ESTIMATORS"]

EstimatorConfig = EkfConfig | ComplementaryConfig

#: type name -> estimator class (each names its config dataclass in `config_type`)
ESTIMATORS = {"ekf": Ekf, "complementary": ComplementaryEstimator}


def load_estimator_config(path: Path | str | None = None,
                          override_type: str | None = None,
                          tuning: str | None = None) -> EstimatorConfig:
    """The config of the estimator that `path`'s ``type`` (or `override_type`) names.

    tuning: the name of a ``[tuning.NAME]`` table of the file, whose keys replace the
    file's own (the noise figures of other sensors, as a PX4 airframe file sets
    EKF2_*_NOISE); ConfigError when the file has none of that name."""
    path = Path(path) if path is not None else CONFIG_DIR / "estimator.toml"
    table = read_toml(path)
    if tuning is not None:   # first: a tuning may name the estimator type too
        names = _tunings(table, path)
        if tuning not in names:
            raise ConfigError(f"{path}: no [tuning.{tuning}] table (the file has "
                              f"{', '.join(sorted(names)) or 'none'})")
        if "tuning" in names[tuning]:
            raise ConfigError(f"{path}: [tuning.{tuning}] cannot hold tunings of its own")
        table = _replaced(table, names[tuning], path, f"tuning.{tuning}")
    kind = override_type or table.get("type")
    if kind not in ESTIMATORS:
        raise ConfigError(f"{path}: 'type' must be one of {sorted(ESTIMATORS)}, got {kind!r}")
    return load_dataclass(ESTIMATORS[kind].config_type, table, path)


def tuning_names(path: Path | str | None = None) -> tuple[str, ...]:
    """The names of the file's ``[tuning.NAME]`` tables, sorted."""
    path = Path(path) if path is not None else CONFIG_DIR / "estimator.toml"
    return tuple(sorted(_tunings(read_toml(path), path)))


def estimator_for_sensors(profile: str, path: Path | str | None = None,
                          override_type: str | None = None) -> EstimatorConfig:
    """The estimator config for the simulator's sensor profile `profile`: the file's
    ``[tuning.PROFILE]`` when it has one (the autopilot told what its sensors are, as
    ``fly_circle --sensors PROFILE`` tells it), else the file's own figures."""
    return load_estimator_config(path, override_type,
                                 profile if profile in tuning_names(path) else None)


def _tunings(table: dict, path: Path) -> dict:
    tunings = table.get("tuning", {})
    if not isinstance(tunings, dict) or not all(isinstance(t, dict) for t in tunings.values()):
        raise ConfigError(f"{path}: 'tuning' must hold [tuning.NAME] tables")
    return tunings


def _replaced(base: dict, over: dict, path: Path, where: str) -> dict:
    """`base` with `over`'s values; a key of `over` that `base` lacks is refused (a typo
    must not fly the default silently)."""
    out = dict(base)
    for key, value in over.items():
        if key not in base:
            raise ConfigError(f"{path}: '{where}.{key}' sets a key the file does not have")
        if isinstance(value, dict) != isinstance(base[key], dict):
            raise ConfigError(f"{path}: '{where}.{key}' must be "
                              + ("a table" if isinstance(base[key], dict) else "a value"))
        out[key] = (_replaced(base[key], value, path, f"{where}.{key}")
                    if isinstance(value, dict) else value)
    return out


def make_estimator(config: EstimatorConfig, gravity_m_s2: float):
    """A fresh estimator for `config` (initialises itself on the ground)."""
    for cls in ESTIMATORS.values():
        if isinstance(config, cls.config_type):
            return cls(config, gravity_m_s2)
    raise TypeError(f"no estimator takes {type(config).__name__}")
