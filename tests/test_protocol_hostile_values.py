# test_protocol_hostile_values.py - no field value of a handled message ends the autopilot
"""Every ground-station message the autopilot handles, fed NaN, +-inf, float32's extremes
and negative values in each field, through the real processes: each command still gets
exactly one COMMAND_ACK (the MAVLink command protocol), none of them arms the vehicle or
changes a parameter or the mission, no handler raises (the exit line counts them), and
the vehicle keeps flying its loop (heartbeats on schedule, a well-formed command served
afterwards). Before this test a DO_SET_MODE with param1 = inf ended the process through
int(inf) and the simulator cut the motors.

The last test checks the boundary's net itself in-process: a handler that raises is
answered with COMMAND_ACK FAILED / MISSION_ACK ERROR, counted and said, and the loop goes
on.
"""
from __future__ import annotations

import math
import re

import pytest

from stack import GCS_COMPID, GCS_SYSID, Stack, free_udp_port, mavlink as M

BAD_FLOATS = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, -1.0, 1e9)
INT32_MAX = 2 ** 31 - 1
# Commands the autopilot handles, with parameters that are harmless on a disarmed vehicle
# (disarm, a mode without a mission, requests): one field at a time is made hostile.
COMMANDS = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: [0, 0, 0, 0, 0, 0, 0],
    M.MAV_CMD_NAV_TAKEOFF: [0, 0, 0, math.nan, math.nan, math.nan, math.nan],
    M.MAV_CMD_NAV_LAND: [0] * 7,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: [0] * 7,
    M.MAV_CMD_MISSION_START: [0] * 7,
    M.MAV_CMD_DO_SET_MODE: [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0],
    M.MAV_CMD_SET_MESSAGE_INTERVAL: [M.MAVLINK_MSG_ID_ATTITUDE, 100000, 0, 0, 0, 0, 0],
    M.MAV_CMD_GET_MESSAGE_INTERVAL: [M.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0],
    M.MAV_CMD_REQUEST_MESSAGE: [M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0],
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: [1, 0, 0, 0, 0, 0, 0],
}
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


def _hostile_commands():
    """(command, params) with one field hostile, for every command and field."""
    for command, base in COMMANDS.items():
        for i in range(7):
            for bad in BAD_FLOATS:
                params = list(base)
                params[i] = bad
                yield command, params


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """One stack fed everything below; its messages and the autopilot's exit line."""
    out = {}
    with Stack(tmp_path_factory.mktemp("hostile"), truth=False) as stack:
        stack.wait_healthy()
        gcs = stack.gcs
        params_before = {m.param_id: m.param_value for m in gcs.param_list()}
        # -- commands, COMMAND_LONG: one ACK each, however hostile
        acks = {}
        for command, params in _hostile_commands():
            results = gcs.command(command, params, settle_s=0.0)
            acks.setdefault(command, []).extend(results)
        out["acks"] = acks
        # COMMAND_INT with hostile x, y, z (x, y are int32 in the message)
        out["int_acks"] = [
            gcs.command(M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, math.nan], as_int=True, settle_s=0.0,
                        x=x, y=y, z=z)
            for x, y in ((INT32_MAX, -INT32_MAX), (0, 0)) for z in BAD_FLOATS]
        # -- parameters: hostile values for a real name, an unknown name, odd indices
        for value in BAD_FLOATS:
            gcs.mav.param_set_send(*gcs.target, b"MPC_XY_CRUISE", value,
                                   M.MAV_PARAM_TYPE_REAL32)
            gcs.mav.param_set_send(*gcs.target, b"NO_SUCH_PARAM", value,
                                   M.MAV_PARAM_TYPE_REAL32)
        for index in (-1, -32768, 32767, 27, 28):
            gcs.mav.param_request_read_send(*gcs.target, b"", index)
        # -- offboard setpoints: every float field hostile, with MAVSDK's masks
        for mask in (0x09F8, 0x09C7, 0x09C0, 0x0000, 0xFFFF):
            for bad in BAD_FLOATS:
                gcs.mav.set_position_target_local_ned_send(
                    0, *gcs.target, M.MAV_FRAME_LOCAL_NED, mask, *([bad] * 11))
        # -- missions: a hostile upload (refused, the old empty mission stays), odd
        # sequence numbers and types
        for bad in BAD_FLOATS:
            gcs.mav.mission_count_send(*gcs.target, 1, M.MAV_MISSION_TYPE_MISSION)
            gcs.wait("MISSION_REQUEST_INT", 3.0)
            gcs.mav.mission_item_int_send(
                *gcs.target, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_TAKEOFF,
                0, 1, bad, bad, bad, bad, INT32_MAX, -INT32_MAX, bad,
                M.MAV_MISSION_TYPE_MISSION)
            gcs.wait("MISSION_ACK", 3.0)
        for seq in (65535, 1, 0):
            gcs.mav.mission_request_int_send(*gcs.target, seq, M.MAV_MISSION_TYPE_MISSION)
            gcs.mav.mission_set_current_send(*gcs.target, seq)
        gcs.mav.mission_count_send(*gcs.target, 65535, 255)
        gcs.mav.mission_clear_all_send(*gcs.target, 255)
        gcs.collect(1.0)
        # -- afterwards: alive, on schedule, serving, unchanged
        out["heartbeats"] = gcs.collect(3.0, "HEARTBEAT")
        out["served"] = gcs.command(M.MAV_CMD_GET_MESSAGE_INTERVAL,
                                    [M.MAVLINK_MSG_ID_ATTITUDE])
        out["params_after"] = {m.param_id: m.param_value for m in gcs.param_list()}
        out["params_before"] = params_before
        out["mission_after"] = gcs.download()
        out["statustexts"] = gcs.statustexts()
        out["all_heartbeats"] = [m for _, m in gcs.received if m.get_type() == "HEARTBEAT"
                                 and m.type == M.MAV_TYPE_QUADROTOR]
    out["codes"] = stack.exit_codes
    out["log"] = stack.log("autopilot")
    return out


def test_every_hostile_command_gets_exactly_one_ack(flown):
    # GIVEN 10 commands x 7 fields x 7 hostile values, each sent once
    per_command = 7 * len(BAD_FLOATS)
    for command, results in flown["acks"].items():
        # THEN each got one COMMAND_ACK (the command protocol's one answer)
        assert len(results) == per_command, (command, len(results))
        # AND none of them failed inside the autopilot (FAILED is the net's answer)
        assert M.MAV_RESULT_FAILED not in results, command
    # AND an infinite mode is DENIED (MAV_RESULT_DENIED: supported, invalid parameters),
    # the command that used to end the process
    set_mode = flown["acks"][M.MAV_CMD_DO_SET_MODE]
    assert BAD_FLOATS[1] == math.inf
    assert set_mode[1] == M.MAV_RESULT_DENIED     # param1 = inf: the second one sent
    assert all(len(r) == 1 and r[0] != M.MAV_RESULT_FAILED for r in flown["int_acks"])
    assert any("not finite" in t for t in flown["statustexts"])


def test_nothing_hostile_armed_the_vehicle_or_changed_its_state(flown):
    # THEN every heartbeat of the whole run says disarmed
    assert flown["all_heartbeats"] and not any(m.base_mode & ARMED
                                                for m in flown["all_heartbeats"])
    # AND every parameter has its old value (a refused SET keeps it)
    assert flown["params_after"] == flown["params_before"]
    # AND the mission is still the empty one
    assert flown["mission_after"] == []


def test_the_autopilot_flies_on_and_no_handler_raised(flown):
    # THEN heartbeats keep their 1 Hz (3 s collected: 3, or 4 with a mode-change beat)
    assert 2 <= len(flown["heartbeats"]) <= 5
    # AND a well-formed command is served afterwards
    assert flown["served"] == [M.MAV_RESULT_ACCEPTED]
    # AND the processes exit cleanly, the autopilot's exit line counting no handler error
    assert flown["codes"] == {"autopilot": 0, "sitl": 0}, flown["log"][-3000:]
    counts = re.search(r"handler errors (\d+)", flown["log"])
    assert counts and counts.group(1) == "0", flown["log"][-3000:]


def test_a_handler_that_raises_is_answered_failed_and_the_loop_goes_on(monkeypatch):
    # GIVEN an autopilot (in-process, loopback sockets) whose commander raises on a command
    from autopilot import parameters
    from autopilot.config import CONFIG_DIR
    from autopilot.app import Autopilot, AutopilotConfig
    from autopilot.control.config import load_controller
    from autopilot.estimation.select import load_estimator_config
    from autopilot.links.mavlink import encoder
    from autopilot.vehicle.params import load_vehicle
    ap = Autopilot(AutopilotConfig(
        load_vehicle(), load_controller(), load_estimator_config(),
        f"udp:127.0.0.1:{free_udp_port()}", [f"udpout:127.0.0.1:{free_udp_port()}"],
        param_defaults=parameters.defaults(CONFIG_DIR)))
    try:
        def boom(*_):
            raise RuntimeError("a bug")
        monkeypatch.setattr(ap.core.commander, "handle_command", boom)
        gcs = encoder(GCS_SYSID, GCS_COMPID)
        messages = [gcs.command_long_encode(1, 1, M.MAV_CMD_NAV_LAND, 0, *[0.0] * 7),
                    gcs.command_long_encode(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                            M.MAVLINK_MSG_ID_ATTITUDE, *[0.0] * 6)]
        for m in messages:
            m.pack(gcs)   # gives it a source system and component
        monkeypatch.setattr(ap.gcs, "poll", lambda: ((None, m) for m in messages))
        replies = []
        monkeypatch.setattr(ap.gcs, "reply", lambda link, msg: replies.append(msg))
        # WHEN both arrive
        ap.service.serve(0.0)
        # THEN the first is answered FAILED, the second is still served, the error counted
        acks = [(r.command, r.result) for r in replies if r.get_type() == "COMMAND_ACK"]
        assert acks == [(M.MAV_CMD_NAV_LAND, M.MAV_RESULT_FAILED),
                        (M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED)]
        assert ap.service.handler_errors == 1
        assert any("Internal error #1 on COMMAND_LONG" in text
                   for _, text in ap.core.status)
    finally:
        ap.close()


# ------------------------------------------------- the commander's own checks, unit level
def _armed_commander():
    from autopilot.commander import Commander
    from autopilot.messages import StateEstimate
    from autopilot.navigator import Navigator, NavigatorSettings
    c = Commander(Navigator(NavigatorSettings()), make_executor=lambda *a: None)
    c.set_origin((47.397742, 8.545594, 488.0))
    c.update(0.0, StateEstimate(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                                (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True), None)
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1] + [math.nan] * 6, 0.0) == \
        M.MAV_RESULT_ACCEPTED
    return c


@pytest.mark.parametrize("param7, expected_height_m", [
    (488.0 + 100.0, 100.0),     # the highest MIS_TAKEOFF_ALT allows
    (488.0 + 0.2, 1.0),         # below the minimum clearance: raised to it, as PX4 does
    (0.0, 1.0),                 # "0 m" meant relative: 488 m below home, raised to 1 m
])
def test_a_takeoff_height_is_kept_inside_what_the_vehicle_may_fly(param7, expected_height_m):
    c = _armed_commander()
    assert c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [math.nan] * 6 + [param7], 0.0) == \
        M.MAV_RESULT_ACCEPTED
    assert c.nav.peek(600.0).position_m[2] == pytest.approx(expected_height_m)


@pytest.mark.parametrize("param7", [488.0 + 100.5, 3.4e38, math.inf, -math.inf])
def test_a_takeoff_beyond_the_limit_or_infinite_is_denied_and_changes_nothing(param7):
    c = _armed_commander()
    mode = c.mode
    assert c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [math.nan] * 6 + [param7], 0.0) == \
        M.MAV_RESULT_DENIED
    assert c.mode is mode and c.armed
    assert "denied" in c.status[-1][1]


@pytest.mark.parametrize("params", [
    [1, 4.5, 3], [1, 4, 3.25], [math.inf, 4, 3], [1, -math.inf, 3], [1, 4, math.inf],
    [1, 2.0 ** 31, 3], [1.5, 4, 3]])
def test_a_mode_that_is_not_an_integer_is_denied(params):
    c = _armed_commander()
    mode = c.mode
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, params + [0] * 4, 0.0) == \
        M.MAV_RESULT_DENIED
    assert c.mode is mode
