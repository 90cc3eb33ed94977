"""estimator.toml's `type` picks the estimator and its [tuning.NAME] tables other noise
figures; a bad one is refused by name."""
import dataclasses

import pytest

from autopilot.config import CONFIG_DIR, ConfigError, read_toml
from autopilot.estimation.complementary import ComplementaryConfig, ComplementaryEstimator
from autopilot.estimation.ekf import Ekf, EkfConfig
from autopilot.estimation.select import (estimator_for_sensors, load_estimator_config,
                                         make_estimator, tuning_names)


def test_the_shipped_file_flies_the_ekf_and_the_override_picks_the_other():
    assert isinstance(make_estimator(load_estimator_config(), 9.81), Ekf)
    cfg = load_estimator_config(override_type="complementary")
    assert isinstance(make_estimator(cfg, 9.81), ComplementaryEstimator)


@pytest.mark.parametrize("line", ['type = "kalman"', "type = 3", ""])
def test_an_unknown_or_missing_type_is_refused_naming_the_key(tmp_path, line):
    text = (CONFIG_DIR / "estimator.toml").read_text()
    path = tmp_path / "estimator.toml"
    path.write_text(text.replace('type = "ekf"', line, 1))
    with pytest.raises(ConfigError, match=r"'type' must be one of \['complementary', 'ekf'\]"):
        load_estimator_config(path)


def test_a_bad_ekf_value_names_its_key(tmp_path):
    text = (CONFIG_DIR / "estimator.toml").read_text()
    path = tmp_path / "estimator.toml"
    path.write_text(text.replace("gps_delay_s = 0.1", "gps_delay_s = 0.9", 1))
    with pytest.raises(ConfigError, match=r"'ekf.gps_delay_s' = 0.9 is outside"):
        load_estimator_config(path)


# ---------------------------------------------------------------- [tuning.NAME]

def test_a_tuning_replaces_only_the_keys_it_names():
    # GIVEN the shipped file's [tuning.perfect] (the simulator's noiseless sensors)
    base, tuned = load_estimator_config(), load_estimator_config(tuning="perfect")
    # THEN its keys replace the file's, and every other figure is the file's own
    table = read_toml(CONFIG_DIR / "estimator.toml")["tuning"]["perfect"]["ekf"]
    assert table and all(getattr(tuned, k) == v for k, v in table.items())
    assert tuned.accel_noise_density < base.accel_noise_density / 100
    untouched = [f.name for f in dataclasses.fields(EkfConfig) if f.name not in table]
    assert untouched and all(getattr(tuned, k) == getattr(base, k) for k in untouched)


def test_the_experiments_fly_the_tuning_named_as_the_sensor_profile_and_else_the_file():
    assert tuning_names() == ("perfect",)
    assert estimator_for_sensors("perfect") == load_estimator_config(tuning="perfect")
    assert estimator_for_sensors("rtk") == load_estimator_config()
    assert isinstance(estimator_for_sensors("perfect", override_type="complementary"),
                      ComplementaryConfig)


def test_a_tuning_may_name_the_estimator_it_flies(tmp_path):
    path = _file_with(tmp_path, '[tuning.simple]\ntype = "complementary"\n')
    assert isinstance(load_estimator_config(path, tuning="simple"), ComplementaryConfig)
    assert isinstance(load_estimator_config(path), EkfConfig)


def _file_with(tmp_path, text: str):
    path = tmp_path / "estimator.toml"
    path.write_text((CONFIG_DIR / "estimator.toml").read_text() + text)
    return path


def test_an_unknown_tuning_is_refused_naming_the_ones_there_are(tmp_path):
    with pytest.raises(ConfigError, match=r"no \[tuning.bench\] table \(the file has perfect\)"):
        load_estimator_config(tuning="bench")


@pytest.mark.parametrize("text, message", [
    # a typo must not fly the default figure silently
    ("[tuning.odd.ekf]\naccel_noise_densty = 1e-6\n",
     r"'tuning.odd.ekf.accel_noise_densty' sets a key the file does not have"),
    ("[tuning.odd]\nekf = 3\n", r"'tuning.odd.ekf' must be a table"),
    # the tuned value is checked against the key's limits as the file's own is
    ("[tuning.odd.ekf]\ngps_delay_s = 0.9\n", r"'ekf.gps_delay_s' = 0.9 is outside"),
    ('[tuning.odd]\ntype = "kalman"\n', r"'type' must be one of"),
    ("[tuning.odd.tuning.deeper.ekf]\ngps_delay_s = 0.2\n", r"cannot hold tunings"),
])
def test_a_bad_tuning_is_refused_naming_its_key(tmp_path, text, message):
    path = _file_with(tmp_path, text)
    with pytest.raises(ConfigError, match=message):
        load_estimator_config(path, tuning="odd")
    # AND the file without the tuning still loads (the bad table is read only when named)
    assert load_estimator_config(path) == load_estimator_config()
