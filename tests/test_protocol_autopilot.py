# test_protocol_autopilot.py - the autopilot's ground-station side, through the real processes
"""``python -m autopilot`` (with ``python -m sitl`` behind it) seen by a pymavlink client,
checked against the MAVLink specs: the heartbeat (https://mavlink.io/en/services/heartbeat.html),
the command protocol (https://mavlink.io/en/services/command.html: one COMMAND_ACK per
command, MAV_RESULT) and the mission protocol (https://mavlink.io/en/services/mission.html:
upload, download, "Mission update must be robust", out-of-sequence items re-requested,
errors leave the old mission unchanged, MISSION_CLEAR_ALL), plus docs/mavlink_interface.md.

Every stack runs on its own free ports (tests/stack.py); nothing here uses 14540/14550.
"""
from __future__ import annotations

import math
import socket
import struct
import time

import pytest

from stack import GCS_COMPID, GCS_SYSID, Item, Stack, healthy_vehicle, mavlink as M

NAN = math.nan
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
LAT, LON = 47.397742, 8.545594
PX4_AUTO, PX4_LOITER, PX4_MISSION, PX4_POSCTL, PX4_STABILIZED = 4, 3, 4, 3, 7
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return main << 16 | sub << 24


AUTO_LOITER = px4_custom_mode(PX4_AUTO, PX4_LOITER)


def f32(x: float) -> float:
    """`x` as a MAVLink float field carries it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


# A mission using every item kind and frame the autopilot supports (and a NaN in an
# unused parameter, as QGC and MAVSDK send them).
MISSION = [
    Item(M.MAV_CMD_NAV_TAKEOFF, REL, LAT, LON, 5.0, p4=NAN),
    Item(M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, 0, 0, 0.0, p1=1.0, p2=math.pi, p3=-1.0),
    Item(M.MAV_CMD_NAV_LOITER_TURNS, REL, LAT, LON, 5.0, p1=2.0, p3=10.0),
    Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT, LAT + 0.0000899, LON, 493.06, p2=0.5),
    Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_LOCAL_NED, 12.3456, -7.8912, -4.5, p1=1.5),
    Item(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_FRAME_MISSION),
    Item(M.MAV_CMD_NAV_LAND, REL, LAT + 0.0000899, LON - 0.0000123, 0.0),
]
OLD = [Item(M.MAV_CMD_NAV_TAKEOFF, REL, LAT, LON, 7.0),
       Item(M.MAV_CMD_NAV_LAND, REL, LAT, LON, 0.0)]


def assert_downloaded_int(got: list, sent: list[Item]) -> None:
    """MISSION_ITEM_INT messages `got` carry `sent`, field by field."""
    assert len(got) == len(sent)
    for seq, (m, item) in enumerate(zip(got, sent)):
        x, y = item.xy_int()
        where = f"item {seq}"
        assert (m.seq, m.frame, m.command, m.autocontinue, m.mission_type) == (
            seq, item.frame, item.command, item.autocontinue, M.MAV_MISSION_TYPE_MISSION), where
        assert m.current == (1 if seq == 0 else 0), where   # the current item is the first
        assert (m.x, m.y) == (x, y), where
        assert same(m.z, f32(item.z)), where
        for n, (value, want) in enumerate(zip((m.param1, m.param2, m.param3, m.param4),
                                              item.params), start=1):
            assert same(value, f32(want)), f"{where} param{n}: {value} != {want}"
        assert (m.target_system, m.target_component) == (GCS_SYSID, GCS_COMPID), where


# ------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """One sitl + autopilot pair for the module; the estimator healthy, disarmed."""
    # Every test leaves it disarmed in AUTO.LOITER (the next one relies on it).
    yield from healthy_vehicle(tmp_path_factory.mktemp("vehicle"))


@pytest.fixture
def gcs(vehicle):
    g = vehicle.gcs
    g.collect(0.05)      # drop what is queued
    yield g
    # leave the shared vehicle as we found it: disarmed, AUTO.LOITER
    g.command(ARM, [0.0], settle_s=0.0)
    g.command(M.MAV_CMD_DO_SET_MODE, [CUSTOM, PX4_AUTO, PX4_LOITER], settle_s=0.0)


def next_heartbeat(gcs, timeout_s: float = 3.0):
    return gcs.wait("HEARTBEAT", timeout_s, lambda m: m.type == M.MAV_TYPE_QUADROTOR)


def assert_disarmed_since(gcs, since: float) -> None:
    """No vehicle HEARTBEAT since wall time `since` had the armed bit (an arming sends
    one at once), and there was at least one."""
    beats = [m for m in gcs.messages("HEARTBEAT", since=since) if m.type == M.MAV_TYPE_QUADROTOR]
    if not beats:
        beats = [next_heartbeat(gcs)]
    assert not any(m.base_mode & ARMED for m in beats)


def heartbeat_after_change(gcs, condition, timeout_s: float = 0.5):
    """The vehicle HEARTBEAT meeting `condition` that followed the last command sent: the
    autopilot sends one at once on an arming or mode change (docs/mavlink_interface.md
    says 1 Hz; app.py also sends on change), so it comes well within `timeout_s`."""
    return gcs.seen_or_wait("HEARTBEAT", gcs.last_command_s, timeout_s,
                            lambda m: m.type == M.MAV_TYPE_QUADROTOR and condition(m))


# ------------------------------------------------------------------------ heartbeat
@pytest.fixture
def fresh(tmp_path):
    """An autopilot just started, its simulator not yet (``fresh.start_sim()`` starts it)."""
    with Stack(tmp_path, start_sim=False, truth=False) as stack:
        yield stack
    assert stack.exit_codes["autopilot"] == 0, stack.log("autopilot")


def test_heartbeat_identifies_a_px4_quadrotor_in_auto_loiter(fresh):
    # GIVEN an autopilot just started (the heartbeat needs no simulator)
    # WHEN a ground station listens for the next three heartbeats
    gcs = fresh.gcs
    first = next(i for i, (_, m) in enumerate(gcs.received) if m.get_type() == "HEARTBEAT")
    for _ in range(3):
        gcs.wait("HEARTBEAT", 4.0)
    received = [(t, m) for t, m in gcs.received[first:] if m.get_type() == "HEARTBEAT"]
    beats = [m for _, m in received]
    # THEN they come at 1 Hz on the wall clock (a link's liveness, so timed on it): each
    # gap 0.5..2 s, 2x either side of the period since both processes share 2 loaded
    # cores (two a second, or one every 3 s, still fails)
    gaps = [b - a for (a, _), (b, _) in zip(received, received[1:])]
    assert len(gaps) >= 3 and all(0.5 <= gap <= 2.0 for gap in gaps), gaps
    # AND every heartbeat is MAVLink 2, from system 1 component 1 (autopilot), type
    # quadrotor, autopilot PX4, custom-mode bit set and not armed, custom_mode PX4's
    # AUTO.LOITER (main 4 << 16 | sub 3 << 24), STANDBY
    for hb in beats:
        assert hb.get_msgbuf()[0] == 0xFD                       # MAVLink 2 framing
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, M.MAV_COMP_ID_AUTOPILOT1)
        assert hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4
        assert hb.base_mode & CUSTOM
        assert not hb.base_mode & ARMED
        assert hb.custom_mode == AUTO_LOITER == 0x03040000
        assert hb.system_status == M.MAV_STATE_STANDBY
        assert hb.mavlink_version == 3


def test_instance_n_is_system_n_plus_1_and_ignores_commands_for_others(tmp_path):
    # GIVEN an autopilot started with --instance 3 (its ports given explicitly)
    with Stack(tmp_path, start_sim=False, instance=3) as stack:
        gcs = stack.gcs
        hb = gcs.messages("HEARTBEAT")[0]
        # THEN it is system 4
        assert hb.get_srcSystem() == 4 and gcs.target == (4, 1)
        # WHEN a command addressed to system 1 arrives THEN it is not answered
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0)
        assert not [m for m in gcs.collect(0.5, "COMMAND_ACK")]
        # WHEN it is addressed to system 4, or broadcast (0) THEN each gets one answer
        assert gcs.command_once(M.MAV_CMD_DO_SET_SERVO, [1, 1500]) == M.MAV_RESULT_UNSUPPORTED
        gcs.mav.command_long_send(0, 0, M.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0)
        assert gcs.acks_for(M.MAV_CMD_DO_SET_SERVO) == [M.MAV_RESULT_UNSUPPORTED]


# ------------------------------------------------------------------------- commands
def test_arm_is_temporarily_rejected_until_the_estimator_is_healthy(fresh):
    # GIVEN an autopilot whose simulator is not running yet (no sensor data at all)
    stack, gcs = fresh, fresh.gcs
    # WHEN it is asked to arm
    # THEN exactly one COMMAND_ACK: TEMPORARILY_REJECTED (retry later), with a
    # STATUSTEXT saying why, and it stays disarmed
    sent = time.monotonic()
    assert gcs.command_once(ARM, [1.0]) == M.MAV_RESULT_TEMPORARILY_REJECTED
    texts = [m for m in gcs.messages("STATUSTEXT", since=sent) if "Arming denied" in m.text]
    assert len(texts) == 1 and texts[0].severity <= M.MAV_SEVERITY_CRITICAL
    assert_disarmed_since(gcs, sent)
    # WHEN the simulator runs and the estimate becomes healthy
    stack.start_sim()
    stack.wait_healthy()
    # THEN arming is ACCEPTED (one ACK), the heartbeat has the armed bit and ACTIVE
    assert gcs.command_once(ARM, [1.0]) == M.MAV_RESULT_ACCEPTED
    hb = heartbeat_after_change(gcs, lambda m: m.base_mode & ARMED)
    assert hb.base_mode & CUSTOM and hb.system_status == M.MAV_STATE_ACTIVE
    # AND a disarm on the ground is ACCEPTED and clears the bit
    assert gcs.command_once(ARM, [0.0]) == M.MAV_RESULT_ACCEPTED
    hb = heartbeat_after_change(gcs, lambda m: not m.base_mode & ARMED)
    assert hb.system_status == M.MAV_STATE_STANDBY


@pytest.mark.parametrize("as_int", [False, True], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_unknown_command_is_unsupported_with_exactly_one_ack(gcs, as_int):
    # GIVEN the vehicle; WHEN a command it does not implement (DO_SET_SERVO) comes once
    results = gcs.command(M.MAV_CMD_DO_SET_SERVO, [1, 1500], as_int=as_int,
                          **({"frame": M.MAV_FRAME_MISSION} if as_int else {}))
    # THEN one COMMAND_ACK, MAV_RESULT_UNSUPPORTED, addressed to the sender
    assert results == [M.MAV_RESULT_UNSUPPORTED]


def test_every_command_message_gets_its_own_single_ack(gcs):
    # GIVEN the vehicle; WHEN the same command is sent three times (a GCS resending it
    # with confirmation 0, 1, 2 because it missed the ACK)
    for confirmation in range(3):
        gcs.send_command_long(M.MAV_CMD_DO_SET_SERVO, [1, 1500], confirmation)
    # THEN three ACKs come, one per message, no more
    acks = [m for m in gcs.collect(1.0, "COMMAND_ACK") if m.command == M.MAV_CMD_DO_SET_SERVO]
    assert [m.result for m in acks] == [M.MAV_RESULT_UNSUPPORTED] * 3


def test_mavsdk_style_nan_params_arm_and_disarm(gcs):
    # GIVEN the vehicle disarmed; WHEN arm comes as MAVSDK sends it: 1, NaN x 6
    assert gcs.command_once(ARM, [1.0] + [NAN] * 6) == M.MAV_RESULT_ACCEPTED
    # THEN it is armed
    assert heartbeat_after_change(gcs, lambda m: m.base_mode & ARMED)
    # WHEN disarm comes as 0, NaN x 6 THEN it is accepted and disarms
    assert gcs.command_once(ARM, [0.0] + [NAN] * 6) == M.MAV_RESULT_ACCEPTED
    assert heartbeat_after_change(gcs, lambda m: not m.base_mode & ARMED)


def test_an_arm_param_that_is_neither_0_nor_1_is_denied(gcs):
    # GIVEN the vehicle disarmed; WHEN ARM_DISARM param1 is 0.5 (invalid per the spec)
    # THEN DENIED (supported, invalid parameters) and still disarmed
    assert gcs.command_once(ARM, [0.5]) == M.MAV_RESULT_DENIED
    assert_disarmed_since(gcs, gcs.last_command_s)


def test_command_int_arms_disarms_and_sets_modes(gcs):
    # GIVEN the vehicle; WHEN ARM_DISARM and DO_SET_MODE come as COMMAND_INT
    assert gcs.command_once(ARM, [1.0], as_int=True) == M.MAV_RESULT_ACCEPTED
    assert heartbeat_after_change(gcs, lambda m: m.base_mode & ARMED)
    assert gcs.command_once(ARM, [0.0], as_int=True) == M.MAV_RESULT_ACCEPTED
    assert heartbeat_after_change(gcs, lambda m: not m.base_mode & ARMED)
    result = gcs.command_once(M.MAV_CMD_DO_SET_MODE, [CUSTOM, PX4_POSCTL, 0, NAN], as_int=True,
                              frame=M.MAV_FRAME_MISSION)
    # THEN they act exactly as the COMMAND_LONG forms
    assert result == M.MAV_RESULT_ACCEPTED
    assert heartbeat_after_change(gcs, lambda m: m.custom_mode == px4_custom_mode(PX4_POSCTL))


def test_do_set_mode_takes_px4_main_and_sub_modes(gcs):
    # GIVEN the vehicle disarmed in AUTO.LOITER with a mission on board
    assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
    since = time.monotonic()
    cases = [  # (param1 base mode, param2 main, param3 sub) -> HEARTBEAT custom_mode
        ((CUSTOM, PX4_POSCTL, 0), px4_custom_mode(PX4_POSCTL)),
        ((CUSTOM, PX4_AUTO, PX4_MISSION), px4_custom_mode(PX4_AUTO, PX4_MISSION)),
        ((CUSTOM, PX4_AUTO, 0), AUTO_LOITER),               # AUTO without sub: LOITER (PX4)
        ((CUSTOM, PX4_POSCTL, NAN), px4_custom_mode(PX4_POSCTL)),   # NaN sub: none
        ((CUSTOM, PX4_AUTO, PX4_LOITER), AUTO_LOITER),
    ]
    for params, custom_mode in cases:
        # WHEN DO_SET_MODE names a PX4 (main, sub) mode
        # THEN one ACK, ACCEPTED, and the heartbeat's custom_mode is that mode
        assert gcs.command_once(M.MAV_CMD_DO_SET_MODE, list(params)) == M.MAV_RESULT_ACCEPTED, params
        hb = heartbeat_after_change(gcs, lambda m: m.custom_mode == custom_mode)
        assert hb.base_mode & CUSTOM and not hb.base_mode & ARMED, params
    # AND a mode change while disarmed does not arm
    assert_disarmed_since(gcs, since)


def test_do_set_mode_refusals_leave_the_mode_alone(gcs):
    # GIVEN the vehicle in AUTO.LOITER and no mission on board
    assert gcs.command_once(M.MAV_CMD_DO_SET_MODE, [CUSTOM, PX4_AUTO, PX4_LOITER]) == \
        M.MAV_RESULT_ACCEPTED
    gcs.mav.mission_clear_all_send(*gcs.target, M.MAV_MISSION_TYPE_MISSION)
    assert gcs.mission_message("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    refused = [
        [CUSTOM, PX4_AUTO, PX4_MISSION],   # a mission mode without a mission: DENIED
        [0, PX4_POSCTL, 0],                # no custom-mode bit (ArduPilot-style): DENIED
        [CUSTOM, NAN, 0],                  # no main mode
        [CUSTOM, PX4_STABILIZED, 0],       # a PX4 mode quadpilot does not fly
        [CUSTOM, PX4_AUTO, 9],             # an AUTO sub mode that does not exist
    ]
    since = time.monotonic()
    for params in refused:
        # WHEN DO_SET_MODE asks for it THEN exactly one ACK, not ACCEPTED
        result = gcs.command_once(M.MAV_CMD_DO_SET_MODE, params)
        assert result in (M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED), (params, result)
    # AND the mode stayed AUTO.LOITER (a mode change sends a HEARTBEAT at once, so every
    # heartbeat since the first refusal must say LOITER, and so must the next one)
    next_heartbeat(gcs)
    modes = {m.custom_mode for m in gcs.messages("HEARTBEAT", since=since)
             if m.type == M.MAV_TYPE_QUADROTOR}
    assert modes == {AUTO_LOITER}
    # AND MISSION_START without a mission is DENIED too
    assert gcs.command_once(M.MAV_CMD_MISSION_START, [0, 0]) == M.MAV_RESULT_DENIED


def test_a_command_for_another_system_is_not_answered(gcs):
    # GIVEN the vehicle (system 1); WHEN a command for system 42 comes
    sent = time.monotonic()
    gcs.mav.command_long_send(42, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
    # THEN no COMMAND_ACK and it does not arm
    assert not [m for m in gcs.collect(0.5, "COMMAND_ACK")]
    assert_disarmed_since(gcs, sent)


# --------------------------------------------------------------------- missions
def test_mission_round_trip_with_mission_item_int(gcs):
    # GIVEN the vehicle; WHEN a mission is uploaded with MISSION_ITEM_INT
    assert gcs.upload(MISSION) == M.MAV_MISSION_ACCEPTED
    # THEN downloading it with MISSION_REQUEST_INT gives every item back, field by field
    assert_downloaded_int(gcs.download(), MISSION)
    # AND MISSION_CURRENT reports the new mission: item 0 of len(MISSION)
    cur = gcs.wait("MISSION_CURRENT", 3.0, lambda m: m.total == len(MISSION))
    assert cur.seq == 0 and cur.mission_state == M.MISSION_STATE_NOT_STARTED


def test_mission_round_trip_with_legacy_mission_item(gcs):
    # GIVEN the vehicle; WHEN a mission is uploaded with the legacy float MISSION_ITEM
    # (lat/lon in degrees as float32)
    assert gcs.upload(MISSION, legacy=True) == M.MAV_MISSION_ACCEPTED
    # THEN a legacy download (MISSION_REQUEST -> MISSION_ITEM, as PX4 answers) gives each
    # field back as the float32 that was sent
    got = gcs.download(legacy=True)
    assert len(got) == len(MISSION)
    for seq, (m, item) in enumerate(zip(got, MISSION)):
        assert (m.seq, m.frame, m.command, m.autocontinue) == (seq, item.frame, item.command,
                                                               item.autocontinue)
        assert m.current == (seq == 0)
        for value, want in zip((m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z),
                               item.params + [item.x, item.y, item.z]):
            assert same(value, f32(want)), (seq, value, want)
    # AND a MISSION_ITEM_INT download of the same mission carries the float32 degrees
    # as degrees * 1e7 (metres * 1e4 in a local frame)
    got = gcs.download()
    for m, item in zip(got, MISSION):
        if item.is_global:
            assert (m.x, m.y) == (round(f32(item.x) * 1e7), round(f32(item.y) * 1e7))
        elif item.frame == M.MAV_FRAME_LOCAL_NED:
            assert (m.x, m.y) == (round(f32(item.x) * 1e4), round(f32(item.y) * 1e4))


def test_an_empty_upload_and_mission_clear_all_clear_the_mission(gcs):
    for how in ("MISSION_COUNT 0", "MISSION_CLEAR_ALL"):
        # GIVEN a mission on board
        assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
        assert len(gcs.download()) == len(OLD)
        # WHEN it is cleared
        if how == "MISSION_CLEAR_ALL":
            gcs.mav.mission_clear_all_send(*gcs.target, M.MAV_MISSION_TYPE_MISSION)
        else:
            gcs.mav.mission_count_send(*gcs.target, 0, M.MAV_MISSION_TYPE_MISSION)
        # THEN exactly one MISSION_ACK ACCEPTED, a download finds no items, and
        # MISSION_CURRENT says there is no mission (total UINT16_MAX, NO_MISSION)
        acks = [m for m in gcs.collect(0.5, "MISSION_ACK")]
        assert [a.type for a in acks] == [M.MAV_MISSION_ACCEPTED], how
        assert gcs.download() == [], how
        cur = gcs.wait("MISSION_CURRENT", 3.0)
        assert (cur.total, cur.mission_state) == (65535, M.MISSION_STATE_NO_MISSION), how


REFUSED = {
    # name: (bad item, send it as legacy MISSION_ITEM, expected MAV_MISSION_RESULT)
    "NaN altitude of a waypoint": (
        Item(M.MAV_CMD_NAV_WAYPOINT, REL, LAT, LON, NAN), False, M.MAV_MISSION_INVALID_PARAM7),
    "NaN loiter radius": (
        Item(M.MAV_CMD_NAV_LOITER_TURNS, REL, LAT, LON, 5.0, p1=1.0, p3=NAN), False,
        M.MAV_MISSION_INVALID_PARAM3),
    "NaN latitude (legacy float item)": (
        Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, NAN, LON, 5.0), True,
        M.MAV_MISSION_INVALID_PARAM5_X),
    "NaN speed of DO_CHANGE_SPEED": (
        Item(M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, p1=1.0, p2=NAN), False,
        M.MAV_MISSION_INVALID_PARAM2),
    "unsupported command DO_SET_SERVO": (
        Item(M.MAV_CMD_DO_SET_SERVO, M.MAV_FRAME_MISSION, p1=1, p2=1500), False,
        M.MAV_MISSION_UNSUPPORTED),
    "unsupported command NAV_LOITER_UNLIM": (
        Item(M.MAV_CMD_NAV_LOITER_UNLIM, REL, LAT, LON, 5.0), False, M.MAV_MISSION_UNSUPPORTED),
    "unsupported frame BODY_FRD": (
        Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_BODY_FRD, 1.0, 0.0, 0.0), False,
        M.MAV_MISSION_UNSUPPORTED_FRAME),
    "unsupported frame GLOBAL_TERRAIN_ALT_INT": (
        Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, LAT, LON, 5.0), False,
        M.MAV_MISSION_UNSUPPORTED_FRAME),
    "waypoint in MAV_FRAME_MISSION": (
        Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_MISSION, 0, 0, 5.0), False,
        M.MAV_MISSION_UNSUPPORTED_FRAME),
    "zero loiter radius": (
        Item(M.MAV_CMD_NAV_LOITER_TURNS, REL, LAT, LON, 5.0, p1=1.0, p3=0.0), False,
        M.MAV_MISSION_INVALID_PARAM3),
    "latitude beyond 90 deg": (
        Item(M.MAV_CMD_NAV_WAYPOINT, REL, 91.0, LON, 5.0), False, M.MAV_MISSION_INVALID_PARAM5_X),
}


@pytest.mark.parametrize("name", list(REFUSED))
def test_a_refused_upload_acks_its_error_and_keeps_the_old_mission(gcs, name):
    bad, legacy, expected = REFUSED[name]
    # GIVEN an OLD mission on board
    assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
    # WHEN a new mission [good, BAD, good] is uploaded
    new = [MISSION[0], bad, MISSION[-1]]
    gcs.mav.mission_count_send(*gcs.target, len(new), M.MAV_MISSION_TYPE_MISSION)
    first = gcs.mission_message(("MISSION_REQUEST_INT", "MISSION_REQUEST"))
    assert first.seq == 0
    gcs.send(new[0].message_int(0, gcs.target))
    request = gcs.mission_message(("MISSION_REQUEST_INT", "MISSION_REQUEST"))
    assert request.seq == 1
    gcs.send(bad.message_float(1, gcs.target) if legacy else bad.message_int(1, gcs.target))
    # THEN the answer to the bad item is one MISSION_ACK with its MAV_MISSION_RESULT
    # (and no request for item 2: an error cancels the operation)
    answers = [m for m in gcs.collect(0.3, ("MISSION_ACK", "MISSION_REQUEST_INT",
                                            "MISSION_REQUEST"))
               if m.target_system == GCS_SYSID]
    assert [(a.get_type(), getattr(a, "type", None)) for a in answers] == [
        ("MISSION_ACK", expected)], name
    assert answers[0].mission_type == M.MAV_MISSION_TYPE_MISSION
    # AND the OLD mission is on board, unchanged
    assert_downloaded_int(gcs.download(), OLD)


INFEASIBLE = {
    # name: (bad item, parameters set for the test, MAV_MISSION_RESULT, STATUSTEXT)
    # The QGC WPL trap: a home row at 0 m AMSL, uploaded by MAVProxy as item 0, is a
    # waypoint 488 m under the home's ground.
    "a waypoint at 0 m AMSL": (
        Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_GLOBAL_INT, LAT, LON, 0.0), {},
        M.MAV_MISSION_INVALID_PARAM7, "Item 1: 488 m below home, refused"),
    "a waypoint 5 m below home": (
        Item(M.MAV_CMD_NAV_WAYPOINT, REL, LAT, LON, -5.0), {},
        M.MAV_MISSION_INVALID_PARAM7, "Item 1: 5 m below home, refused"),
    # 0.001 deg of latitude is 111.2 m; with the circle's 20 m radius 131 m
    "a circle beyond GF_MAX_HOR_DIST": (
        Item(M.MAV_CMD_NAV_LOITER_TURNS, REL, LAT + 0.001, LON, 5.0, p1=1.0, p3=20.0),
        {"GF_MAX_HOR_DIST": 100.0}, M.MAV_MISSION_INVALID_PARAM5_X,
        "Item 1: 131 m from home > fence 100 m"),
    "a waypoint above GF_MAX_VER_DIST": (
        Item(M.MAV_CMD_NAV_WAYPOINT, REL, LAT, LON, 60.0), {"GF_MAX_VER_DIST": 50.0},
        M.MAV_MISSION_INVALID_PARAM7, "Item 1: 60 m above home > fence 50 m"),
}


@pytest.mark.parametrize("name", list(INFEASIBLE))
def test_an_item_below_ground_or_outside_the_fence_is_refused_and_the_old_mission_kept(
        gcs, name):
    bad, params, expected, text = INFEASIBLE[name]
    # GIVEN an OLD mission on board and the fence parameters of the case
    assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
    for pname, value in params.items():
        assert gcs.param_set(pname, value).param_value == value
    try:
        # WHEN a mission [good, BAD, good] is uploaded
        since = time.monotonic()
        result = gcs.upload([MISSION[0], bad, MISSION[-1]])
        # THEN the upload ends with the result that names the field, a STATUSTEXT names
        # the item and the figure, and the OLD mission is on board, unchanged
        assert result == expected, name
        assert gcs.seen_or_wait("STATUSTEXT", since, 2.0, lambda m: m.text == text), name
        assert_downloaded_int(gcs.download(), OLD)
    finally:
        for pname in params:
            gcs.param_set(pname, 0.0)


def test_an_out_of_sequence_item_is_dropped_and_the_expected_one_re_requested(gcs):
    # GIVEN an OLD mission on board, and an upload of a new 3-item mission under way
    assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
    new = MISSION[:3]
    gcs.mav.mission_count_send(*gcs.target, len(new), M.MAV_MISSION_TYPE_MISSION)
    assert gcs.mission_message("MISSION_REQUEST_INT").seq == 0
    gcs.send(new[0].message_int(0, gcs.target))
    assert gcs.mission_message("MISSION_REQUEST_INT").seq == 1
    # WHEN item 2 is sent although item 1 was requested, between two parameter reads
    # (index 0 before, 1 after: the autopilot answers its messages in arrival order)
    mark = len(gcs.received)
    gcs.mav.param_request_read_send(*gcs.target, b"", 0)
    gcs.send(new[2].message_int(2, gcs.target))
    gcs.mav.param_request_read_send(*gcs.target, b"", 1)
    gcs.wait("PARAM_VALUE", 3.0, lambda m: m.param_index == 1)
    # THEN item 1 is requested again (spec: "the expected item should be re-requested by
    # the vehicle (the out-of-sequence item is dropped)"), at once: between the answers
    # to the two reads, where the 250 ms item timer (wall clock) would not put it
    replies = [m for _, m in gcs.received[mark:]
               if m.get_type() in ("PARAM_VALUE", "MISSION_REQUEST_INT", "MISSION_ACK")
               and (m.get_type() == "PARAM_VALUE" or m.target_system == GCS_SYSID)]
    kinds = [(m.get_type(), m.param_index if m.get_type() == "PARAM_VALUE"
              else getattr(m, "seq", None)) for m in replies]
    between = kinds[kinds.index(("PARAM_VALUE", 0)) + 1:kinds.index(("PARAM_VALUE", 1))]
    assert between and set(between) == {("MISSION_REQUEST_INT", 1)}, kinds
    # AND the upload goes on (if this test lagged 250 ms, the item timer re-requests
    # item 1 once more before our answer lands: that is the protocol too)
    gcs.send(new[1].message_int(1, gcs.target))
    while (request := gcs.mission_message("MISSION_REQUEST_INT")).seq == 1:
        pass
    assert request.seq == 2
    gcs.send(new[2].message_int(2, gcs.target))
    assert gcs.mission_message("MISSION_ACK").type == M.MAV_MISSION_ACCEPTED
    # AND the mission on board is the new one, the dropped item counted once
    assert_downloaded_int(gcs.download(), new)


def test_an_upload_that_stays_out_of_sequence_fails_and_keeps_the_old_mission(gcs):
    # GIVEN an OLD mission on board, and an upload of a new mission at item 1
    assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
    new = MISSION[:3]
    gcs.mav.mission_count_send(*gcs.target, len(new), M.MAV_MISSION_TYPE_MISSION)
    assert gcs.mission_message("MISSION_REQUEST_INT").seq == 0
    gcs.send(new[0].message_int(0, gcs.target))
    # WHEN every request for item 1 is answered with item 2
    re_requests = 0
    while True:
        msg = gcs.mission_message(("MISSION_REQUEST_INT", "MISSION_ACK"))
        if msg.get_type() == "MISSION_ACK":
            break
        assert msg.seq == 1
        re_requests += 1
        gcs.send(new[2].message_int(2, gcs.target))
        assert re_requests <= 10, "the vehicle never gives up"
    # THEN item 1 is re-requested each time, then (after the spec's 5 retries) the upload
    # ends with MISSION_ACK MAV_MISSION_INVALID_SEQUENCE
    assert re_requests == 1 + 5
    assert msg.type == M.MAV_MISSION_INVALID_SEQUENCE
    # AND the OLD mission is on board, unchanged
    assert_downloaded_int(gcs.download(), OLD)


def test_download_past_the_end_is_invalid_sequence(gcs):
    # GIVEN the OLD mission; WHEN item len(OLD) is requested
    assert gcs.upload(OLD) == M.MAV_MISSION_ACCEPTED
    gcs.mav.mission_request_int_send(*gcs.target, len(OLD), M.MAV_MISSION_TYPE_MISSION)
    # THEN MISSION_ACK MAV_MISSION_INVALID_SEQUENCE
    assert gcs.mission_message(("MISSION_ACK", "MISSION_ITEM_INT")).type == \
        M.MAV_MISSION_INVALID_SEQUENCE


# ------------------------------------------------------------------ malformed input
def _send_raw(gcs, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, gcs.vehicle_address)


def _arm_packet(gcs) -> bytearray:
    enc = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
    return bytearray(enc.command_long_encode(*gcs.target, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc))


@pytest.mark.parametrize("kind", ["garbage", "bad CRC", "MAVLink 1 with bad CRC"])
def test_a_malformed_datagram_is_dropped_and_the_link_keeps_working(gcs, kind):
    # GIVEN the vehicle disarmed; WHEN a datagram that is not a valid MAVLink message
    # comes to its GCS port: random bytes, or an ARM command whose CRC is wrong
    if kind == "garbage":
        data = bytes(range(7, 250, 3)) + b"\x00\xff not mavlink"
    elif kind == "bad CRC":
        data = _arm_packet(gcs)
        data[-1] ^= 0x5A
    else:
        enc = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        m = enc.command_long_encode(*gcs.target, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        data = bytearray(m.pack(enc, force_mavlink1=True))
        data[-2] ^= 0x5A
    sent = time.monotonic()
    _send_raw(gcs, bytes(data))
    # THEN it is not acted on (no ACK, not armed) ...
    assert not [m for m in gcs.collect(0.3, "COMMAND_ACK")]
    assert_disarmed_since(gcs, sent)
    # ... AND the very next command, sent once, is answered once
    assert gcs.command_once(M.MAV_CMD_DO_SET_SERVO, [1, 1500]) == M.MAV_RESULT_UNSUPPORTED


def test_a_truncated_datagram_does_not_stop_the_link_for_a_retrying_gcs(gcs):
    # GIVEN the vehicle; WHEN a datagram holding only the start of a MAVLink 2 frame
    # (a header that announces a 255-byte signed payload) comes to its GCS port
    _send_raw(gcs, b"\xfd\xff\x01")
    # THEN a command resent as the command protocol says (confirmation counting up, a
    # resend when no ACK comes) is answered within a few resends
    for confirmation in range(12):
        gcs.send_command_long(M.MAV_CMD_DO_SET_SERVO, [1, 1500], confirmation)
        ack = gcs.wait("COMMAND_ACK", 0.3, lambda m: m.command == M.MAV_CMD_DO_SET_SERVO,
                       required=False)
        if ack is not None:
            break
    assert ack is not None and ack.result == M.MAV_RESULT_UNSUPPORTED


def test_a_truncated_datagram_does_not_swallow_the_next_message(gcs):
    # GIVEN the vehicle; WHEN a datagram holding only the start of a MAVLink 2 frame comes
    _send_raw(gcs, b"\xfd\xff\x01")
    try:
        # THEN the next command (a datagram of its own: UDP carries whole MAVLink frames)
        # is answered at once
        gcs.send_command_long(M.MAV_CMD_DO_SET_SERVO, [1, 1500])
        assert gcs.wait("COMMAND_ACK", 1.0, lambda m: m.command == M.MAV_CMD_DO_SET_SERVO,
                        required=False) is not None
    finally:
        # fill the frame the parser waits for, so that the next test finds a clean link
        _send_raw(gcs, bytes(300))
        gcs.collect(0.2)
