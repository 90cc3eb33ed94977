"""MAVLink parameters: the table, the file store, the PARAM protocol (no sockets)."""
import math
import os
import tomllib

import pytest

from autopilot.commander import CommanderSettings
from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.control.config import load_controller
from autopilot.links.mavlink import encoder, mavlink
from autopilot.mission.executor import MissionDefaults
from autopilot.navigator import NavigatorSettings
from autopilot.parameters import (PARAMS, FromConfig, ParamServer, ParamSpec,
                                  commander_settings, controller_config, defaults, load,
                                  mission_defaults, navigator_settings, save, spec,
                                  vehicle_params)
from autopilot.vehicle.params import load_vehicle

M = mavlink
AP = encoder(1)            # the autopilot: system 1, component 1
GCS = encoder(255, 190)    # a ground station
DEFAULTS = defaults(CONFIG_DIR)


def _wire(msg, packer):
    """`msg` as the other side decodes it (a real MAVLink 2 round trip)."""
    return GCS.decode(bytearray(msg.pack(packer)))


class Vehicle:
    """A ParamServer persisting to a temporary file, with an arming switch."""

    def __init__(self, tmp_path, persisted=None, save_to=None):
        self.armed = False
        self.path = tmp_path / "params.txt"
        self.server = ParamServer(AP, DEFAULTS, persisted,
                                  save=self.path if save_to is None else save_to,
                                  is_armed=lambda: self.armed)

    def send(self, msg, apply=None):
        replies = self.server.handle(_wire(msg, GCS), apply)
        return [_wire(r, AP) for r in replies]

    def set(self, name, value, apply=None, param_type=M.MAV_PARAM_TYPE_REAL32, target=(1, 1)):
        return self.send(GCS.param_set_encode(*target, name.encode(), value, param_type), apply)

    def read(self, name="", index=-1):
        return self.send(GCS.param_request_read_encode(1, 1, name.encode(), index))


def _kinds(replies):
    return [r.get_type() for r in replies]


def _f32(x):
    return _wire(AP.param_value_encode(b"X", x, 9, 1, 0), AP).param_value


# -- the table ------------------------------------------------------------------------------
def test_names_fit_param_id_are_unique_and_few():
    names = [s.name for s in PARAMS]
    # Few: every ground station downloads them all on connecting (42 with the failsafes)
    assert len(set(names)) == len(names) <= 64
    assert all(len(n) <= 16 and n.isascii() and n == n.upper() for n in names)
    assert all(spec(n) is PARAMS[i] for i, n in enumerate(names))
    with pytest.raises(KeyError):
        spec("NO_SUCH_PARAM")


def test_a_spec_checks_itself():
    with pytest.raises(ValueError, match="1..16"):
        ParamSpec("A_NAME_OF_17_CHRS", "", 0.0, 1.0, "too long", "live", 0.5)
    with pytest.raises(ValueError, match="1..16"):
        ParamSpec("lower_case", "", 0.0, 1.0, "not PX4 style", "live", 0.5)
    with pytest.raises(ValueError, match="applies"):
        ParamSpec("X", "", 0.0, 1.0, "no such rule", "soon", 0.5)
    with pytest.raises(ValueError, match="X: 2 above max 1"):
        ParamSpec("X", "", 0.0, 1.0, "default outside", "live", 2.0)


def test_config_defaults_are_the_files_values():
    controller = tomllib.loads((CONFIG_DIR / "controller.toml").read_text())
    vehicle = tomllib.loads((CONFIG_DIR / "vehicle.toml").read_text())
    q = [DEFAULTS[s.name] for s in PARAMS if s.name.startswith("LQR_Q_")]
    r = [DEFAULTS[s.name] for s in PARAMS if s.name.startswith("LQR_R_")]
    assert q == controller["lqr"]["Q_diag"] and r == controller["lqr"]["R_diag"]
    assert DEFAULTS["LQR_RATE_HZ"] == controller["loop"]["rate_hz"]
    assert DEFAULTS["MOT_SPD_MAX"] == vehicle["motors"]["rotor_speed_max_rad_s"]
    assert DEFAULTS["MOT_SPD_MIN"] == vehicle["motors"]["rotor_speed_min_rad_s"]
    assert list(DEFAULTS) == [s.name for s in PARAMS]


def test_code_defaults_are_the_settings_defaults_and_round_trip():
    nav, mission, cmd = NavigatorSettings(), MissionDefaults(), CommanderSettings()
    d = DEFAULTS
    assert (d["MIS_TAKEOFF_ALT"], d["RTL_RETURN_ALT"], d["MPC_XY_CRUISE"],
            d["MPC_Z_V_AUTO_UP"], d["MPC_LAND_SPEED"]) == (
        nav.takeoff_altitude_m, nav.rtl_altitude_m, nav.cruise_speed_m_s,
        nav.climb_rate_m_s, nav.descent_rate_m_s)
    # One parameter sets both: the mission's defaults must have agreed with the navigator's.
    assert (d["RTL_RETURN_ALT"], d["MPC_XY_CRUISE"], d["MPC_Z_V_AUTO_UP"],
            d["MPC_LAND_SPEED"]) == (mission.rtl_altitude_m, mission.cruise_speed_m_s,
                                     mission.climb_rate_m_s, mission.land_rate_m_s)
    assert (d["COM_DISARM_LAND"], d["COM_OF_LOSS_T"]) == (cmd.auto_disarm_s, cmd.offboard_loss_s)
    assert navigator_settings(d) == nav and mission_defaults(d) == mission
    assert commander_settings(d) == cmd
    assert controller_config(load_controller(), d) == load_controller()
    assert vehicle_params(load_vehicle(), d) == load_vehicle()


def test_values_reach_the_typed_settings():
    values = {**DEFAULTS, "LQR_Q_VX": 2.0, "LQR_R_TZ": 0.5, "MPC_XY_CRUISE": 3.0,
              "MPC_LAND_SPEED": 0.3, "MOT_SPD_MIN": 50.0, "COM_DISARM_LAND": 4.0}
    c = controller_config(load_controller(), values)
    assert c.q_diag[3] == 2.0 and c.r_diag[3] == 0.5 and c.attitude_feedforward
    assert navigator_settings(values).cruise_speed_m_s == 3.0
    assert mission_defaults(values).cruise_speed_m_s == 3.0
    assert mission_defaults(values).land_rate_m_s == 0.3
    assert navigator_settings(values).descent_rate_m_s == 0.3
    assert vehicle_params(load_vehicle(), values).rotor_speed_min_rad_s == 50.0
    assert commander_settings(values).auto_disarm_s == 4.0
    with pytest.raises(ConfigError, match="cannot lift the vehicle"):
        vehicle_params(load_vehicle(), {**DEFAULTS, "MOT_SPD_MAX": 500.0})


def _config_dir(tmp_path, file, old, new):
    for name in ("controller.toml", "vehicle.toml"):
        text = (CONFIG_DIR / name).read_text()
        if name == file:
            assert text.count(old) == 1
            text = text.replace(old, new)
        (tmp_path / name).write_text(text)
    return tmp_path


def test_config_default_out_of_range_names_file_and_key(tmp_path):
    folder = _config_dir(tmp_path, "controller.toml", "[10.0, 10.0, 10.0, 1.0,",
                         "[10.0, 10.0, 10.0, 2e6,")
    with pytest.raises(ConfigError, match=r"controller.toml: 'lqr.Q_diag\[3\]' = 2000000.0 "
                                          r"is outside \[0.0, 1000000.0\]"):
        defaults(folder)
    with pytest.raises(ConfigError, match=r"'lqr.Q_diag\[3\]'"):   # the loader: same limits
        load_controller(folder / "controller.toml")
    folder = _config_dir(tmp_path, "vehicle.toml", "rotor_speed_min_rad_s = 100.0",
                         "rotor_speed_min_rad_s = -1.0")
    with pytest.raises(ConfigError, match=r"vehicle.toml: 'motors.rotor_speed_min_rad_s'"):
        defaults(folder)


def test_config_index_beyond_the_list_is_a_config_error(tmp_path):
    folder = _config_dir(tmp_path, "controller.toml", "R_diag = [0.01, 0.1, 0.1, 0.1]",
                         "R_diag = [0.01, 0.1]")
    with pytest.raises(ConfigError, match=r"'lqr.R_diag' must be a list of at least 3"):
        defaults(folder)
    assert spec("LQR_R_TY").default == FromConfig("controller.toml", "lqr.R_diag", 2)


# -- reading --------------------------------------------------------------------------------
def test_request_list_sends_every_parameter_in_index_order(tmp_path):
    replies = Vehicle(tmp_path).send(GCS.param_request_list_encode(1, 0))
    assert _kinds(replies) == ["PARAM_VALUE"] * len(PARAMS)
    assert [r.param_index for r in replies] == list(range(len(PARAMS)))
    assert {r.param_count for r in replies} == {len(PARAMS)}
    assert [r.param_id for r in replies] == [s.name for s in PARAMS]
    assert {r.param_type for r in replies} == {M.MAV_PARAM_TYPE_REAL32}
    assert [r.param_value for r in replies] == [_f32(DEFAULTS[s.name]) for s in PARAMS]


def test_requests_for_another_vehicle_are_ignored(tmp_path):
    v = Vehicle(tmp_path)
    assert v.send(GCS.param_request_list_encode(2, 0)) == []
    assert v.send(GCS.param_request_list_encode(1, 5)) == []
    assert v.set("MPC_XY_CRUISE", 3.0, target=(2, 1)) == []
    assert v.server.values["MPC_XY_CRUISE"] == 5.0


def test_read_by_name_and_by_index_agree(tmp_path):
    v = Vehicle(tmp_path)
    for i, s in enumerate(PARAMS):
        (by_name,), (by_index,) = v.read(s.name), v.read(index=i)
        assert (by_name.param_id, by_name.param_index, by_name.param_value) == \
            (by_index.param_id, by_index.param_index, by_index.param_value) == \
            (s.name, i, _f32(DEFAULTS[s.name]))


def test_unknown_read_gets_no_value_but_a_status_text(tmp_path):
    v = Vehicle(tmp_path)
    (reply,) = v.read("NO_SUCH_PARAM")
    assert reply.get_type() == "STATUSTEXT" and "NO_SUCH_PARAM" in reply.text
    (reply,) = v.read(index=len(PARAMS))
    assert reply.get_type() == "STATUSTEXT" and str(len(PARAMS)) in reply.text


# -- setting --------------------------------------------------------------------------------
def test_set_in_range_is_taken_persisted_and_reported(tmp_path):
    v = Vehicle(tmp_path)
    (reply,) = v.set("MPC_XY_CRUISE", 3.7)
    assert (reply.get_type(), reply.param_id, reply.param_index) == \
        ("PARAM_VALUE", "MPC_XY_CRUISE", PARAMS.index(spec("MPC_XY_CRUISE")))
    assert reply.param_value == _f32(3.7)
    assert v.server.values["MPC_XY_CRUISE"] == 3.7       # the decimal sent, not float32's
    assert v.server.pop_changes() == ["MPC_XY_CRUISE"] and v.server.pop_changes() == []
    assert load(v.path) == ({"MPC_XY_CRUISE": 3.7}, [])
    again = Vehicle(tmp_path, persisted=load(v.path)[0])  # a restart sees it
    assert again.read("MPC_XY_CRUISE")[0].param_value == _f32(3.7)


def test_set_out_of_range_echoes_the_old_value_and_says_why(tmp_path):
    v = Vehicle(tmp_path)
    value, text = v.set("LQR_Q_PX", 1e9)
    assert (value.get_type(), value.param_id, value.param_value) == \
        ("PARAM_VALUE", "LQR_Q_PX", 10.0)
    assert text.get_type() == "STATUSTEXT" and text.severity == M.MAV_SEVERITY_WARNING
    assert text.text == "LQR_Q_PX: 1e9 above max 1e6"
    value, text = v.set("LQR_R_T", 0.0)
    assert value.param_value == _f32(0.01) and text.text == "LQR_R_T: 0 must be > 0"
    value, text = v.set("MIS_TAKEOFF_ALT", 0.5)
    assert value.param_value == 2.5 and text.text == "MIS_TAKEOFF_ALT: 0.5 below min 1"
    assert v.server.pop_changes() == [] and not v.path.exists()


@pytest.mark.parametrize("value, param_type, reason", [
    (math.nan, M.MAV_PARAM_TYPE_REAL32, "LQR_Q_PX: nan not finite"),
    (math.inf, M.MAV_PARAM_TYPE_REAL32, "LQR_Q_PX: inf not finite"),
    (20.0, M.MAV_PARAM_TYPE_INT32, "LQR_Q_PX: type 6, not REAL32"),
])
def test_set_not_a_real32_number_is_refused(tmp_path, value, param_type, reason):
    v = Vehicle(tmp_path)
    old, text = v.set("LQR_Q_PX", value, param_type=param_type)
    assert old.param_value == 10.0 and text.text == reason
    assert v.server.values["LQR_Q_PX"] == 10.0


def test_disarmed_only_parameter_is_refused_while_armed(tmp_path):
    v = Vehicle(tmp_path)
    v.armed = True
    old, text = v.set("LQR_Q_PZ", 20.0)
    assert old.param_value == 10.0 and text.text == "LQR_Q_PZ: only while disarmed"
    (taken,) = v.set("MPC_XY_CRUISE", 2.0)            # a live one is fine in flight
    assert taken.param_value == 2.0
    v.armed = False
    (taken,) = v.set("LQR_Q_PZ", 20.0)
    assert taken.param_value == 20.0
    assert v.server.pop_changes() == ["MPC_XY_CRUISE", "LQR_Q_PZ"]


def test_reboot_parameter_is_taken_with_a_restart_note(tmp_path):
    v = Vehicle(tmp_path)
    value, note = v.set("LQR_RATE_HZ", 500.0)
    assert value.param_value == 500.0
    assert (note.severity, note.text) == (M.MAV_SEVERITY_INFO, "LQR_RATE_HZ: applies after restart")
    assert load(v.path)[0] == {"LQR_RATE_HZ": 500.0}


def test_apply_refusal_rolls_back(tmp_path):
    v = Vehicle(tmp_path)
    asked = []

    def apply(name, value):
        asked.append((name, value, v.server.values[name]))
        return "closed loop unstable" if value > 100.0 else None

    old, text = v.set("LQR_Q_ROLL", 500.0, apply)
    assert old.param_value == 5.0 and text.text == "LQR_Q_ROLL: closed loop unstable"
    assert v.server.values["LQR_Q_ROLL"] == 5.0 and v.server.pop_changes() == []
    assert not v.path.exists()
    (taken,) = v.set("LQR_Q_ROLL", 50.0, apply)
    assert taken.param_value == 50.0 and v.server.values["LQR_Q_ROLL"] == 50.0
    assert asked == [("LQR_Q_ROLL", 500.0, 5.0), ("LQR_Q_ROLL", 50.0, 5.0)]  # before taking


def test_same_value_answers_without_changing_anything(tmp_path):
    saves = []
    v = Vehicle(tmp_path, save_to=saves.append)
    v.armed = True                                     # even a disarmed-only one
    (reply,) = v.set("LQR_R_T", 0.01, apply=lambda *_: pytest.fail("applied"))
    assert reply.get_type() == "PARAM_VALUE" and reply.param_value == _f32(0.01)
    assert saves == [] and v.server.pop_changes() == []
    assert v.server.values["LQR_R_T"] == 0.01


def test_messages_built_here_work_without_a_round_trip(tmp_path):
    server = Vehicle(tmp_path).server
    (reply,) = server.handle(GCS.param_set_encode(1, 0, b"MPC_XY_CRUISE\0\0\0", 3.0,
                                                  M.MAV_PARAM_TYPE_REAL32))
    assert _wire(reply, AP).param_value == 3.0 and server.values["MPC_XY_CRUISE"] == 3.0
    assert server.handle(GCS.heartbeat_encode(6, 8, 0, 0, 0)) == []


def test_unknown_set_gets_only_a_status_text(tmp_path):
    (reply,) = Vehicle(tmp_path).set("NO_SUCH_PARAM", 1.0)
    assert reply.get_type() == "STATUSTEXT" and reply.text == "unknown param: NO_SUCH_PARAM"


def test_a_failed_save_keeps_the_value_and_says_so(tmp_path):
    def full_disk(values):
        raise OSError(28, "No space left on device")

    v = Vehicle(tmp_path, save_to=full_disk)
    value, text = v.set("COM_DISARM_LAND", 5.0)
    assert value.param_value == 5.0 and v.server.values["COM_DISARM_LAND"] == 5.0
    assert text.text == "COM_DISARM_LAND: unsaved: No space left on device"


def test_persisted_values_override_the_defaults(tmp_path):
    v = Vehicle(tmp_path, persisted={"RTL_RETURN_ALT": 25.0})
    assert v.read("RTL_RETURN_ALT")[0].param_value == 25.0
    with pytest.raises(ValueError, match="above max"):
        ParamServer(AP, DEFAULTS, {"RTL_RETURN_ALT": 1e4})


def test_status_texts_fit_50_characters():
    for s in PARAMS:
        assert s.check(DEFAULTS[s.name]) is None
        reasons = [s.check(v) for v in (-1.2345678e38, 1.2345678e38, math.nan,
                                        s.minimum + 0.123456)]
        assert reasons[0] and reasons[2]
        assert all(len(r) <= 50 for r in reasons if r)


def test_an_enumeration_takes_only_its_values():
    # GIVEN PX4's COM_LOW_BAT_ACT, whose values are 0, 2, 3 (1 was removed from PX4)
    s = spec("COM_LOW_BAT_ACT")
    # THEN 0, 2, 3 pass; 1 and a fraction in range are refused, naming what is allowed
    assert [s.check(v) for v in (0.0, 2.0, 3.0)] == [None, None, None]
    assert s.check(1.0) == "COM_LOW_BAT_ACT: 1 not one of 0,2,3"
    assert s.check(2.5) == "COM_LOW_BAT_ACT: 2.5 not one of 0,2,3"


# -- the file -------------------------------------------------------------------------------
def test_save_writes_only_non_defaults_and_loads_back(tmp_path):
    path = tmp_path / "params.txt"
    values = {**DEFAULTS, "LQR_Q_PX": 12.5, "MOT_SPD_MIN": 80.0}
    save(path, values, DEFAULTS)
    text = path.read_text()
    assert "LQR_Q_PY" not in text and "LQR_Q_PX         12.5\n" in text
    assert load(path) == ({"LQR_Q_PX": 12.5, "MOT_SPD_MIN": 80.0}, [])
    save(path, DEFAULTS, DEFAULTS)                     # back to defaults: out of the file
    assert load(path) == ({}, [])


def test_a_save_that_fails_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "params.txt"
    save(path, {**DEFAULTS, "LQR_Q_PX": 12.5}, DEFAULTS)
    before = path.read_bytes()

    def crash(src, dst):
        raise OSError("power cut")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="power cut"):
        save(path, {**DEFAULTS, "LQR_Q_PX": 99.0}, DEFAULTS)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.txt"]   # no temp left


def test_load_skips_bad_lines_with_a_warning_each(tmp_path):
    path = tmp_path / "params.txt"
    path.write_text("# saved by MAVProxy\n"
                    "MPC_XY_CRUISE    3.000000\n"
                    "RTL_RETURN_ALT,20   # comma-separated, as MAVProxy allows\n"
                    "\n"
                    "NO_SUCH_PARAM 1\n"
                    "LQR_Q_PX 1 2\n"
                    "LQR_Q_PY ten\n"
                    "LQR_Q_PZ 1e9\n"
                    "LQR_R_T nan\n")
    values, warnings = load(path)
    assert values == {"MPC_XY_CRUISE": 3.0, "RTL_RETURN_ALT": 20.0}
    assert len(warnings) == 5
    assert all(w.startswith(f"{path}:") for w in warnings)
    assert [w.split(":")[1] for w in warnings] == ["5", "6", "7", "8", "9"]


def test_load_of_a_missing_or_unreadable_file_never_fails(tmp_path):
    assert load(tmp_path / "absent.txt") == ({}, [])
    # a line that is not UTF-8 costs that line, not the file
    (tmp_path / "binary.txt").write_bytes(b"\xff\xfe\x00\nMPC_XY_CRUISE 3\n")
    values, (warning,) = load(tmp_path / "binary.txt")
    assert values == {"MPC_XY_CRUISE": 3.0} and ":1: not UTF-8" in warning
    # a file that cannot be read at all (a folder here): defaults, with a warning
    values, (warning,) = load(tmp_path)
    assert values == {} and "defaults used" in warning
