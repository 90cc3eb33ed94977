"""Config files: the shipped ones load, bad ones fail with the key named."""
import re

import pytest

from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.control.config import load_controller
from autopilot.vehicle.params import load_vehicle

VEHICLE = (CONFIG_DIR / "vehicle.toml").read_text()
CONTROLLER = (CONFIG_DIR / "controller.toml").read_text()


def test_shipped_vehicle_is_the_papers_table():
    p = load_vehicle()
    assert (p.mass_kg, p.gravity_m_s2, p.arm_length_m) == (0.468, 9.8, 0.225)
    assert (p.thrust_coeff, p.torque_coeff) == (2.98e-6, 1.14e-7)
    assert (p.ixx_kg_m2, p.iyy_kg_m2, p.izz_kg_m2) == (4.856e-3, 4.856e-3, 8.801e-3)
    assert p.rotor_inertia_kg_m2 == 3.357e-5


def test_shipped_controller_has_the_papers_weights():
    c = load_controller()
    assert c.q_diag == (10, 10, 10, 1, 1, 1, 5, 5, 5, 0.1, 0.1, 0.1)
    assert c.r_diag == (0.01, 0.1, 0.1, 0.1)
    assert c.rate_hz == 250.0


def _write(tmp_path, text, name="f.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _replace_line(text, key, new_value):
    out, n = re.subn(rf"^{key} = .*$", f"{key} = {new_value}", text, flags=re.M)
    assert n == 1
    return out


@pytest.mark.parametrize("key, value, message", [
    ("m", "-0.468", r"'paper.m' = -0.468 is outside \(0.0, inf\] kg"),
    ("m", "0", r"'paper.m' = 0.0 is outside"),
    ("Ixx", '"big"', r"'paper.Ixx' must be a number"),
    ("g", "true", r"'paper.g' must be a number"),
    ("g", "nan", r"'paper.g' must be finite"),
    ("rotor_speed_max_rad_s", "500.0", r"cannot lift the vehicle: hover needs 620.3 rad/s"),
    ("rotor_speed_min_rad_s", "900.0", r"must be below 'motors.rotor_speed_max_rad_s'"),
    ("time_constant_s", "-0.01", r"'motors.time_constant_s' = -0.01 is outside"),
])
def test_bad_vehicle_value_names_its_key(tmp_path, key, value, message):
    path = _write(tmp_path, _replace_line(VEHICLE, key, value))
    with pytest.raises(ConfigError, match=message) as err:
        load_vehicle(path)
    assert str(path) in str(err.value)


def test_missing_vehicle_key_is_named(tmp_path):
    path = _write(tmp_path, re.sub(r"^cQ = .*$", "", VEHICLE, flags=re.M))
    with pytest.raises(ConfigError, match=r"missing key 'paper.cQ'"):
        load_vehicle(path)


def test_unreadable_files_give_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_vehicle(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle(_write(tmp_path, "m = = 1"))


@pytest.mark.parametrize("key, value, message", [
    ("Q_diag", "[10.0, -1.0, 10, 1, 1, 1, 5, 5, 5, 0.1, 0.1, 0.1]",
     r"'lqr.Q_diag\[1\]' = -1.0 is outside"),
    ("R_diag", "[0.01, 0.0, 0.1, 0.1]", r"'lqr.R_diag\[1\]' = 0.0 is outside \(0.0"),
    ("R_diag", "[0.01, 0.1, 0.1]", r"'lqr.R_diag' must be a list of 4 numbers"),
    ("rate_hz", "0", r"'loop.rate_hz' = 0.0 is outside"),
    ("attitude", "1", r"'feedforward.attitude' must be true or false"),
])
def test_bad_controller_value_names_its_key(tmp_path, key, value, message):
    path = _write(tmp_path, _replace_line(CONTROLLER, key, value))
    with pytest.raises(ConfigError, match=message):
        load_controller(path)
