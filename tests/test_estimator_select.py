"""estimator.toml's `type` picks the estimator; a bad one is refused by name."""
import pytest

from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.estimation.complementary import ComplementaryEstimator
from autopilot.estimation.ekf import Ekf
from autopilot.estimation.select import load_estimator_config, make_estimator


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
