# test_protocol_params.py - the parameter protocol through the real sitl + autopilot
"""``python -m autopilot`` (with ``python -m sitl`` behind it where a test flies) seen by a
pymavlink ground station, against the parameter protocol
(https://mavlink.io/en/services/parameter.html) and docs/mavlink_interface.md:

- PARAM_REQUEST_LIST: one PARAM_VALUE per parameter, param_count the number of them,
  param_index 0..n-1; here every parameter is MAV_PARAM_TYPE_REAL32.
- PARAM_REQUEST_READ by param_id (param_index -1) or by param_index. A name or index
  that does not exist has no PARAM_VALUE to send; the spec says the drone should emit a
  STATUSTEXT then, and so does this one.
- PARAM_SET of a known parameter is always acknowledged by broadcasting a PARAM_VALUE
  (to every link, "so that multiple GCS all have an up-to-date list"): the new value if
  it was taken, "the current/unchanged parameter value" if it was not (that is how a
  GCS learns that the write failed); here with a STATUSTEXT saying why.
- Persistence (autopilot/parameters/store.py): ``--params FILE`` keeps the values that
  differ from the config files' defaults, is read at start, and a line it cannot use is
  skipped with a warning.

Tests that start their own autopilot come first (pytest runs a module in file order), so
that they do not share the two CPUs with the module's lockstep pair, which is started
for the first test that needs it and runs until the module ends; the one flight is last.
The expected defaults come from the config files through
``autopilot.parameters.defaults(CONFIG_DIR)``, the expected table from ``PARAMS``.
Every stack runs on its own free loopback ports (tests/stack.py).
"""
from __future__ import annotations

import math
import struct
import time

import pytest

from autopilot.config import CONFIG_DIR
from autopilot.control.config import load_controller
from autopilot.control.law import design_controller
from autopilot.control.lqr import UnstableLoopError
from autopilot.parameters import PARAMS, controller_config, defaults, load, vehicle_params
from autopilot.vehicle.params import load_vehicle
from stack import GcsClient, Stack, mavlink as M

NAN = math.nan
REAL32 = M.MAV_PARAM_TYPE_REAL32
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
DEFAULTS = defaults(CONFIG_DIR)
NAMES = [s.name for s in PARAMS]


def f32(x: float) -> float:
    """`x` as a MAVLink float field carries it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def texts_since(gcs, since: float, timeout_s: float = 0.1) -> list:
    """STATUSTEXT messages from wall time `since`, after waiting `timeout_s` for more."""
    gcs.collect(timeout_s)
    return gcs.messages("STATUSTEXT", since)


def heartbeat(gcs, condition, timeout_s: float = 3.0):
    return gcs.wait("HEARTBEAT", timeout_s,
                    lambda m: m.type == M.MAV_TYPE_QUADROTOR and condition(m))


# ------------------------------------------- persistence (each test its own autopilot)
def test_set_values_are_loaded_again_by_the_next_start_with_the_same_file(tmp_path):
    # GIVEN an autopilot with --params FILE, and two values set over MAVLink: a live one
    # and a reboot one (LQR_RATE_HZ: used by the next start)
    with Stack(tmp_path, start_sim=False, truth=False) as first:
        assert first.gcs.param_set("MIS_TAKEOFF_ALT", 4.0).param_value == 4.0
        assert first.gcs.param_set("LQR_RATE_HZ", 200.0).param_value == 200.0
        path = first.params_path
    assert first.exit_codes["autopilot"] == 0
    assert "LQR at 250 Hz" in first.log("autopilot")
    # WHEN it is stopped and a new autopilot starts with the same file
    with Stack(tmp_path, start_sim=False, truth=False) as second:
        assert second.params_path == path
        values = {m.param_id: m.param_value for m in second.gcs.param_list()}
        log = second.log("autopilot")
    # THEN it has the values that were set, and every other parameter at its default
    assert values == {name: f32(v) for name, v in
                      {**DEFAULTS, "MIS_TAKEOFF_ALT": 4.0, "LQR_RATE_HZ": 200.0}.items()}
    # AND the reboot parameter is in force now: the loop was designed for 200 Hz
    assert "LQR at 200 Hz" in log
    assert second.exit_codes["autopilot"] == 0


def test_a_corrupt_line_in_the_params_file_is_skipped_with_a_warning(tmp_path):
    # GIVEN a --params file with good lines (one in MAVProxy's comma form) and bad ones
    stack = Stack(tmp_path, start_sim=False, truth=False)
    stack.params_path.write_text(
        "# saved by hand\n"
        "MIS_TAKEOFF_ALT 4.0\n"                # 2: good
        "RTL_RETURN_ALT banana\n"              # 3: not a number
        "MPC_XY_CRUISE\n"                      # 4: no value
        "NO_SUCH_PARAM 1.0\n"                  # 5: unknown name
        "MPC_LAND_SPEED 9.0\n"                 # 6: above its maximum (2 m/s)
        "\x00\x01garbage\n"                   # 7: control characters
        "COM_DISARM_LAND, 5.0   # comment\n")  # 8: good (MAVProxy's comma form)
    # WHEN the autopilot starts with it
    with stack:
        values = {m.param_id: m.param_value for m in stack.gcs.param_list()}
        log = stack.log("autopilot")
    assert stack.exit_codes["autopilot"] == 0
    # THEN the good lines are in force and every bad one left its parameter at default
    assert values == {name: f32(v) for name, v in
                      {**DEFAULTS, "MIS_TAKEOFF_ALT": 4.0, "COM_DISARM_LAND": 5.0}.items()}
    # AND the log has one warning per skipped line, naming the file and the line
    for line in (3, 4, 5, 6, 7):
        assert f"{stack.params_path}:{line}:" in log, (line, log)
    for line in (1, 2, 8):
        assert f"{stack.params_path}:{line}:" not in log, (line, log)


def test_a_line_with_bytes_that_are_not_utf8_is_skipped_and_the_rest_loads(tmp_path):
    # GIVEN a --params file with a good line, a corrupt line holding a byte that is not
    # UTF-8 (0xFF), and another good line
    stack = Stack(tmp_path, start_sim=False, truth=False)
    stack.params_path.write_bytes(b"MIS_TAKEOFF_ALT 4.0\nRTL_RETURN_ALT \xff\x00\x13\n"
                                  b"COM_DISARM_LAND 5.0\n")
    # WHEN the autopilot starts with it
    with stack:
        values = {m.param_id: m.param_value for m in stack.gcs.param_list()}
        log = stack.log("autopilot")
    # THEN the corrupt line is skipped with a warning naming it, and the good ones load
    assert f"{stack.params_path}:2:" in log, log
    assert (values["MIS_TAKEOFF_ALT"], values["COM_DISARM_LAND"]) == (4.0, 5.0)
    assert values["RTL_RETURN_ALT"] == f32(DEFAULTS["RTL_RETURN_ALT"])


def test_a_loop_rate_the_lqr_cannot_fly_is_refused_with_the_old_value(tmp_path):
    # GIVEN an autopilot; in-process, the loop is unstable at 100 Hz with the defaults
    base = load_controller(CONFIG_DIR / "controller.toml")
    airframe = vehicle_params(load_vehicle(CONFIG_DIR / "vehicle.toml"), DEFAULTS)
    with pytest.raises(UnstableLoopError):
        design_controller(airframe, controller_config(base, {**DEFAULTS, "LQR_RATE_HZ": 100.0}))
    with Stack(tmp_path, start_sim=False, truth=False) as stack:
        since = time.monotonic()
        # WHEN LQR_RATE_HZ = 100 is set
        answer = stack.gcs.param_set("LQR_RATE_HZ", 100.0)
        # THEN the old value (250) comes back with a WARNING, and nothing is saved
        assert answer.param_value == 250.0
        texts = [m for m in texts_since(stack.gcs, since) if m.text.startswith("LQR_RATE_HZ")]
        assert [m.severity for m in texts] == [M.MAV_SEVERITY_WARNING]
    assert not stack.params_path.exists() or load(stack.params_path)[0] == {}


# -------------------------------------------------------------- the design crashes
@pytest.mark.parametrize("name, value", [("LQR_R_T", 1e6)])
def test_an_lqr_weight_whose_design_fails_is_refused_and_the_autopilot_lives_on(
        tmp_path, name, value):
    # GIVEN an autopilot (no simulator needed: a PARAM_SET is served without one)
    assert PARAMS[NAMES.index(name)].check(value) is None     # inside the limits
    with Stack(tmp_path, start_sim=False, truth=False) as stack:
        gcs = stack.gcs
        since = time.monotonic()
        # WHEN the weight is set
        answer = gcs.param_set(name, value, required=False)
        # THEN the old value comes back with a STATUSTEXT, and the autopilot runs on
        assert answer is not None, "no PARAM_VALUE"
        assert answer.param_value == f32(DEFAULTS[name])
        assert any(m.text.startswith(name) for m in texts_since(gcs, since))
        heartbeat(gcs, lambda m: True)
    assert stack.exit_codes["autopilot"] == 0


# ------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """sitl + autopilot for the module, estimator healthy, disarmed; with a second ground
    station on another link (``vehicle.other``) that only listens."""
    other = GcsClient()
    try:
        with Stack(tmp_path_factory.mktemp("params"), truth=False,
                   extra_gcs_urls=[f"udpout:127.0.0.1:{other.port}"]) as stack:
            stack.other = other
            stack.wait_healthy()
            yield stack
            assert stack.exit_codes is None, "the stack stopped early"
        assert stack.exit_codes == {"autopilot": 0, "sitl": 0}, stack.log("autopilot")
    finally:
        other.close()


@pytest.fixture
def gcs(vehicle):
    g = vehicle.gcs
    g.collect(0.05)
    yield g
    # leave the vehicle disarmed with every parameter at its default (file empty)
    g.command(ARM, [0.0], settle_s=0.0)
    for name, value in load(vehicle.params_path)[0].items():
        g.param_set(name, DEFAULTS[name])
    assert load(vehicle.params_path)[0] == {}


# ------------------------------------------------------------------------- reading
def test_request_list_sends_every_parameter_once_with_its_default(vehicle, gcs):
    # GIVEN a freshly started autopilot whose --params file does not exist yet
    assert not vehicle.params_path.exists()
    # WHEN a ground station sends PARAM_REQUEST_LIST once
    values = gcs.param_list()
    # THEN one PARAM_VALUE per parameter of the table, no more, no less
    assert len(values) == len(PARAMS), [m.param_id for m in values]
    # AND param_count is the number of parameters, param_index runs 0..n-1, each once,
    # in table order, every one REAL32
    assert {m.param_count for m in values} == {len(PARAMS)}
    assert sorted(m.param_index for m in values) == list(range(len(PARAMS)))
    for m in values:
        assert m.param_id == NAMES[m.param_index], m
        assert m.param_type == REAL32, m
        # AND each value is the default the config files (or the code) give
        assert m.param_value == f32(DEFAULTS[m.param_id]), (m.param_id, m.param_value)


def test_request_read_by_name_and_by_index_agree(gcs):
    for index, name in enumerate(NAMES):
        # WHEN a parameter is read by its index, then by its name
        by_index = gcs.param_read(index=index)
        by_name = gcs.param_read(name)
        # THEN both answers name the same parameter, index and value
        for m in (by_index, by_name):
            assert (m.param_id, m.param_index, m.param_count, m.param_type) == \
                (name, index, len(PARAMS), REAL32), m
        assert by_index.param_value == by_name.param_value == f32(DEFAULTS[name])


@pytest.mark.parametrize("how", ["name", "index"])
def test_reading_an_unknown_parameter_gets_no_value_but_a_statustext(gcs, how):
    since = time.monotonic()
    # WHEN a parameter that does not exist is read (name NO_SUCH_PARAM, or index n)
    if how == "name":
        gcs.mav.param_request_read_send(*gcs.target, b"NO_SUCH_PARAM", -1)
        what = "NO_SUCH_PARAM"
    else:
        gcs.mav.param_request_read_send(*gcs.target, b"", len(PARAMS))
        what = str(len(PARAMS))
    # THEN no PARAM_VALUE (there is no value to send) and one STATUSTEXT naming it
    replies = gcs.collect(0.3, ("PARAM_VALUE", "STATUSTEXT"))
    assert [m.get_type() for m in replies] == ["STATUSTEXT"], replies
    assert "unknown param" in replies[0].text and what in replies[0].text
    assert not gcs.messages("PARAM_VALUE", since)


def test_setting_an_unknown_parameter_gets_no_value_but_a_statustext(vehicle, gcs):
    # WHEN PARAM_SET names a parameter that does not exist
    gcs.mav.param_set_send(*gcs.target, b"NO_SUCH_PARAM", 1.0, REAL32)
    # THEN no PARAM_VALUE, one STATUSTEXT naming it, and nothing is saved
    replies = gcs.collect(0.3, ("PARAM_VALUE", "STATUSTEXT"))
    assert [m.get_type() for m in replies] == ["STATUSTEXT"], replies
    assert "NO_SUCH_PARAM" in replies[0].text
    assert not vehicle.params_path.exists() or load(vehicle.params_path)[0] == {}


# ------------------------------------------------------------------------- setting
def test_a_legal_set_is_answered_everywhere_with_the_new_value_and_saved(vehicle, gcs):
    index = NAMES.index("MIS_TAKEOFF_ALT")
    vehicle.other.collect(0.05)
    # WHEN MIS_TAKEOFF_ALT (default 2.5 m) is set to 4.0
    answer = gcs.param_set("MIS_TAKEOFF_ALT", 4.0)
    # THEN the PARAM_VALUE carries the new value, its index and the count
    assert (answer.param_value, answer.param_index, answer.param_count, answer.param_type) \
        == (4.0, index, len(PARAMS), REAL32)
    # AND it was broadcast: the other ground station, which sent nothing, got it too
    assert vehicle.other.wait("PARAM_VALUE", 1.0,
                              lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value == 4.0
    # AND the --params file holds it (and only it: the rest are defaults)
    assert load(vehicle.params_path) == ({"MIS_TAKEOFF_ALT": 4.0}, [])
    # AND reading it back gives it
    assert gcs.param_read("MIS_TAKEOFF_ALT").param_value == 4.0
    # AND a set back to the default drops it from the file again
    assert gcs.param_set("MIS_TAKEOFF_ALT", DEFAULTS["MIS_TAKEOFF_ALT"]).param_value == 2.5
    assert load(vehicle.params_path) == ({}, [])


ILLEGAL = {
    # name: (parameter, value, what the STATUSTEXT must say)
    "below minimum": ("MIS_TAKEOFF_ALT", 0.5, "MIS_TAKEOFF_ALT: 0.5 below min 1"),
    "above maximum": ("MIS_TAKEOFF_ALT", 150.0, "MIS_TAKEOFF_ALT: 150 above max 100"),
    "NaN": ("MIS_TAKEOFF_ALT", NAN, "MIS_TAKEOFF_ALT: nan not finite"),
    "infinity": ("RTL_RETURN_ALT", math.inf, "RTL_RETURN_ALT: inf not finite"),
    "zero where > 0 is needed": ("COM_OF_LOSS_T", 0.0, "COM_OF_LOSS_T: 0 must be > 0"),
    "negative LQR weight": ("LQR_Q_PX", -1.0, "LQR_Q_PX: -1 below min 0"),
}


@pytest.mark.parametrize("case", list(ILLEGAL))
def test_an_illegal_value_is_answered_with_the_old_value_and_a_reason(vehicle, gcs, case):
    name, value, reason = ILLEGAL[case]
    old = f32(DEFAULTS[name])
    since = time.monotonic()
    # WHEN a value outside the parameter's limits (or not a number) is set
    answer = gcs.param_set(name, value)
    # THEN the PARAM_VALUE carries the OLD value (the spec's "write failed")
    assert answer.param_value == old, answer
    # AND one WARNING STATUSTEXT says why
    texts = [m for m in texts_since(gcs, since) if m.text.startswith(name)]
    assert [m.text for m in texts] == [reason]
    assert texts[0].severity == M.MAV_SEVERITY_WARNING
    # AND nothing changed: read back and on disk
    assert gcs.param_read(name).param_value == old
    assert not vehicle.params_path.exists() or name not in load(vehicle.params_path)[0]


def test_a_param_type_other_than_real32_is_refused_with_the_old_value(gcs):
    since = time.monotonic()
    # WHEN MIS_TAKEOFF_ALT is set with param_type INT32 (every parameter here is REAL32)
    answer = gcs.param_set("MIS_TAKEOFF_ALT", 4.0, param_type=M.MAV_PARAM_TYPE_INT32)
    # THEN the old value comes back and a STATUSTEXT names the type
    assert answer.param_value == 2.5 and answer.param_type == REAL32
    texts = [m.text for m in texts_since(gcs, since) if m.text.startswith("MIS_TAKEOFF_ALT")]
    assert texts == [f"MIS_TAKEOFF_ALT: type {M.MAV_PARAM_TYPE_INT32}, not REAL32"]


def test_an_lqr_weight_is_refused_while_armed_and_taken_disarmed(vehicle, gcs):
    # GIVEN the vehicle armed (on the ground)
    vehicle.arm()
    heartbeat(gcs, lambda m: m.base_mode & ARMED)
    since = time.monotonic()
    # WHEN LQR_Q_PX (default 10) is set to 20 (a stable design: it is the arming that
    # forbids it, a new Q would redesign the gain in flight)
    answer = gcs.param_set("LQR_Q_PX", 20.0)
    # THEN the old value comes back with a WARNING STATUSTEXT saying why
    assert answer.param_value == 10.0
    texts = [m for m in texts_since(gcs, since) if m.text.startswith("LQR_Q_PX")]
    assert [m.text for m in texts] == ["LQR_Q_PX: only while disarmed"]
    assert texts[0].severity == M.MAV_SEVERITY_WARNING
    assert not vehicle.params_path.exists() or "LQR_Q_PX" not in load(vehicle.params_path)[0]
    # WHEN the vehicle is disarmed and the same PARAM_SET comes again
    assert gcs.command_once(ARM, [0.0]) == M.MAV_RESULT_ACCEPTED
    heartbeat(gcs, lambda m: not m.base_mode & ARMED)
    since = time.monotonic()
    answer = gcs.param_set("LQR_Q_PX", 20.0)
    # THEN it is taken (the new value comes back, no warning) and saved
    assert answer.param_value == 20.0
    assert not [m for m in texts_since(gcs, since) if m.severity <= M.MAV_SEVERITY_WARNING]
    assert load(vehicle.params_path)[0] == {"LQR_Q_PX": 20.0}


def test_an_lqr_weight_whose_design_is_unstable_is_refused_with_the_old_value(vehicle, gcs):
    # GIVEN LQR_Q_VX = 1000 (inside its limits 0..1e6): in-process, the discrete loop at
    # 250 Hz with the 20 ms motor lag is unstable with it (spectral radius 1.04)
    base = load_controller(CONFIG_DIR / "controller.toml")
    airframe = vehicle_params(load_vehicle(CONFIG_DIR / "vehicle.toml"), DEFAULTS)
    design_controller(airframe, controller_config(base, DEFAULTS))           # default: fine
    with pytest.raises(UnstableLoopError):
        design_controller(airframe, controller_config(base, {**DEFAULTS, "LQR_Q_VX": 1000.0}))
    since = time.monotonic()
    # WHEN it is set, disarmed
    answer = gcs.param_set("LQR_Q_VX", 1000.0)
    # THEN the old value (1.0) comes back, with a WARNING STATUSTEXT saying why
    assert answer.param_value == f32(DEFAULTS["LQR_Q_VX"]) == 1.0
    texts = [m for m in texts_since(gcs, since) if m.text.startswith("LQR_Q_VX")]
    assert len(texts) == 1 and texts[0].text.endswith("loop would be unstable"), texts
    assert texts[0].severity == M.MAV_SEVERITY_WARNING
    assert gcs.param_read("LQR_Q_VX").param_value == 1.0
    assert not vehicle.params_path.exists() or "LQR_Q_VX" not in load(vehicle.params_path)[0]


@pytest.mark.parametrize("name, value", [("MOT_SPD_MIN", 900.0), ("MOT_SPD_MAX", 600.0)])
def test_rotor_limits_that_cannot_fly_are_refused_with_the_old_value(vehicle, gcs, name, value):
    # GIVEN an idle speed above the maximum (877 rad/s), or a maximum below hover
    # (620.3 rad/s): each inside its parameter's own limits, but no vehicle flies so
    # (MOT_SPD_MAX is a "reboot" parameter: checked now, used at the next start)
    assert PARAMS[NAMES.index(name)].check(value) is None
    since = time.monotonic()
    # WHEN it is set, disarmed
    answer = gcs.param_set(name, value)
    # THEN the old value comes back, with a WARNING STATUSTEXT saying why
    assert answer.param_value == f32(DEFAULTS[name])
    texts = [m for m in texts_since(gcs, since) if m.text.startswith(name)]
    assert len(texts) == 1 and "cannot fly" in texts[0].text, texts
    assert texts[0].severity == M.MAV_SEVERITY_WARNING
    assert not vehicle.params_path.exists() or name not in load(vehicle.params_path)[0]

