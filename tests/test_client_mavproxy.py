# test_client_mavproxy.py - MAVProxy 1.8.75 against the real sitl + autopilot, loopback only
"""MAVProxy as a user runs it: ``mavproxy.py --master udpin:127.0.0.1:P`` with the
autopilot sending to P, commands typed on its stdin (tests/clients.py, ``MavProxy``),
its printout read back. The Stack's pymavlink GcsClient watches the vehicle meanwhile.

How MAVProxy sets each mode against this autopilot's PX4 identity (what is tested):
``long DO_SET_MODE 1 MAIN SUB`` (COMMAND_LONG 176, param1 = 1 = CUSTOM_MODE_ENABLED),
e.g. ``1 4 4`` AUTO.MISSION, ``1 4 3`` AUTO.LOITER (Hold), ``1 3 0`` POSCTL, ``1 2 0``
ALTCTL, ``1 4 2`` AUTO.TAKEOFF (the ground test sets POSCTL and back to Hold, the
flight AUTO.MISSION); ``mode NAME`` does not work (MAVProxy 1.8.75 passes
pymavlink's PX4 mode tuple as DO_SET_MODE's param1: "ERROR in command ['MISSION']:
required argument is not a float", nothing is sent). Arming: ``arm throttle``
(COMMAND_LONG 400, param1 = 1, param2 = 0).

MAVProxy's ``wp load FILE`` uploads EVERY row of a QGC WPL 110 file, row 0 (home)
included, as seq 0 (ArduPilot's convention), while QGC against PX4 leaves row 0 out.
So against this PX4-identity vehicle, seq 0 is a NAV_WAYPOINT at home in
MAV_FRAME_GLOBAL (AMSL), i.e. on the ground: the autopilot accepts it and, armed on the
ground in AUTO.MISSION, reaches it at once and goes on with the takeoff (seq 1).
"""
from __future__ import annotations

import math
import re
import struct
import time
from pathlib import Path

import pytest

from clients import MavProxy, read_wpl_items
from stack import HOME, PROJECT, Stack, mavlink as M
from autopilot.links.mavlink import mavutil

CIRCLE = PROJECT / "config" / "missions" / "circle.waypoints"
ONLINE_S = 20.0          # MAVProxy started -> "online system 1" (wall)
MIS_TAKEOFF_ALT_DEFAULT = 2.5


def f32(x: float) -> float:
    """x as a MAVLink float field carries it."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or f32(a) == f32(b)


def has_location(command: int) -> bool:
    return getattr(M.enums["MAV_CMD"][command], "has_location", True)


def assert_items_match(expected: list, got: list, got_is_int: bool) -> None:
    """`expected`: mavwp's MISSION_ITEMs (x, y in degrees); `got`: MISSION_ITEM_INT
    from the vehicle (x, y in 1e7 degrees, `got_is_int`) or MISSION_ITEMs read back from
    a file MAVProxy saved (mavwp writes params and z with 6 decimals). MAVProxy sends x,
    y as int(degrees * 1e7) (truncated, not rounded), so those may differ by one unit."""
    assert len(got) == len(expected), f"{len(got)} items, expected {len(expected)}"
    for e, g in zip(expected, got):
        where = f"item {e.seq}"
        assert (g.seq, g.frame, g.command, g.autocontinue) == \
            (e.seq, e.frame, e.command, e.autocontinue), where
        for name in ("param1", "param2", "param3", "param4", "z"):
            want, have = getattr(e, name), getattr(g, name)
            # over the link: float32, exactly; from a saved file: its 6 decimals
            ok = same_float(have, want) if got_is_int else have == pytest.approx(want, abs=1e-6)
            assert ok, f"{where}: {name} {have} != {want}"
        for name in ("x", "y"):
            want, have = getattr(e, name), getattr(g, name)
            if got_is_int and has_location(e.command):
                assert abs(have - want * 1e7) <= 1.0, f"{where}: {name} {have} vs {want}"
            elif got_is_int:
                assert have == int(want), f"{where}: {name} {have} vs {want}"
            else:
                assert have == pytest.approx(want, abs=2e-7), f"{where}: {name}"


def write_short_mission(path: Path) -> Path:
    """QGC WPL 110: home; takeoff 2.5 m; one LOITER_TURNS turn of 5 m about home at
    2.5 m; land at home."""
    lat, lon, alt = HOME
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    rows = [(0, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, lat, lon, alt),
            (1, 0, rel, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.5),
            (2, 0, rel, M.MAV_CMD_NAV_LOITER_TURNS, 1, 0, 5, 0, lat, lon, 2.5),
            (3, 0, rel, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, lat, lon, 0)]
    lines = ["QGC WPL 110"] + ["\t".join([str(r[0]), str(r[1]), str(r[2]), str(r[3])]
                                         + [f"{v:.8f}" for v in r[4:]] + ["1"]) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def heartbeat_mode(hb) -> tuple[int, int]:
    return hb.custom_mode >> 16 & 0xFF, hb.custom_mode >> 24 & 0xFF


def start_mavproxy(tmp: Path, name: str = ""):
    mp = MavProxy(tmp / "mavproxy")
    stack = Stack(tmp, sensors="perfect", extra_gcs_urls=[mp.url], name=name)
    stack.__enter__()
    try:
        mp.start(stack)
        mp.expect(r"online system 1", ONLINE_S)
    except BaseException:
        stack.stop()
        mp.close_stdin()
        raise
    return stack, mp


# ------------------------------------------------------------- on the ground
@pytest.fixture(scope="module")
def ground(tmp_path_factory):
    """One stack + MAVProxy for the tests that do not fly (each leaves it disarmed)."""
    stack, mp = start_mavproxy(tmp_path_factory.mktemp("mavproxy_ground"))
    yield stack, mp
    stack.stop()
    mp.close_stdin()


def test_mavproxy_runs_on_loopback_with_its_files_in_its_own_folder(ground):
    stack, mp = ground
    # GIVEN MAVProxy started by the test (udpin on 127.0.0.1, state dir and HOME in tmp)
    out = mp.output()
    # THEN it listened where it was told, found the vehicle, and keeps its files there
    assert f"Connect udpin:127.0.0.1:{mp.port}" in out
    assert "Detected vehicle 1:1 on link 0" in out
    assert f"Telemetry log: {mp.dir / 'mav.tlog'}" in out
    assert (mp.dir / "mav.tlog").exists()
    # AND it sees the vehicle the PX4 way: pymavlink's PX4 table names AUTO.LOITER "LOITER"
    assert re.search(r"LOITER> ", out)


def test_mavproxy_wp_load_uploads_the_circle_mission_as_mavwp_reads_it(ground):
    stack, mp = ground
    expected = read_wpl_items(CIRCLE)          # 6 rows, row 0 = home
    # WHEN MAVProxy uploads the paper's circle mission file
    since = mp.send(f"wp load {CIRCLE}")
    assert mp.expect(r"Got MISSION_ACK: TYPE_MISSION: (\w+)", 10, since).group(1) == "ACCEPTED"
    assert f"Sent all {len(expected)} waypoints" in mp.output(since)
    # THEN the vehicle holds exactly those items: all 6 rows, row 0 (home) as seq 0
    vehicle = stack.gcs.download()
    assert_items_match(expected, vehicle, got_is_int=True)
    assert vehicle[0].command == M.MAV_CMD_NAV_WAYPOINT and vehicle[0].frame == M.MAV_FRAME_GLOBAL
    # AND MAVProxy's own download (wp list, saved to its folder) gives them back again
    since = mp.send("wp list")
    saved = Path(mp.expect(r"Saved waypoints to (\S+)", 10, since).group(1))
    assert saved.parent == mp.dir
    assert_items_match(expected, read_wpl_items(saved), got_is_int=False)


def test_mavproxy_mode_by_name_fails_against_px4_identity_and_long_do_set_mode_works(ground):
    stack, mp = ground
    gcs = stack.gcs
    # WHEN MAVProxy is asked for a mode by name (its documented way)
    since = mp.send("mode POSCTL")
    # THEN 1.8.75 fails inside MAVProxy: pymavlink's PX4 table gives a (base, main, sub)
    # tuple and MAVProxy packs it into DO_SET_MODE's param1
    mp.expect(r"ERROR in command \['POSCTL'\]: required argument is not a float", 5, since)
    t = time.monotonic()
    assert heartbeat_mode(gcs.wait("HEARTBEAT", 3, lambda m: m.get_srcSystem() == 1)) == (4, 3)
    # AND `long DO_SET_MODE 1 MAIN SUB` sets each PX4 mode the vehicle accepts on the ground
    # (one HEARTBEAT a second, wall clock: each mode costs up to a second to see)
    for main, sub, prompt in ((3, 0, "POSCTL"), (4, 3, "LOITER")):
        since = mp.send(f"long DO_SET_MODE 1 {main} {sub}")
        assert mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: (\w+)", 5, since).group(1) == "ACCEPTED"
        t = time.monotonic()
        hb = gcs.seen_or_wait("HEARTBEAT", t, 3,
                              lambda m, ms=(main, sub): heartbeat_mode(m) == ms)
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        # (MAVProxy decodes it with pymavlink's PX4 table: its prompt shows the name)
        mp.expect(rf"{prompt}> ", 5, since)
    # AND "mode MISSION" (the flight test's mode) fails the same way
    since = mp.send("mode MISSION")
    mp.expect(r"ERROR in command \['MISSION'\]: required argument is not a float", 5, since)


def test_mavproxy_param_set_legal_value_is_echoed_and_illegal_value_refused(ground):
    stack, mp = ground
    gcs = stack.gcs
    # GIVEN MAVProxy has fetched the vehicle's parameters (it does so on connecting)
    mp.expect(r"Received \d+ parameters", 15)
    # WHEN it sets a legal value
    t = time.monotonic()
    since = mp.send("param set MIS_TAKEOFF_ALT 4.5")
    # THEN the vehicle echoes it (PARAM_VALUE, to every link) and MAVProxy shows it
    echo = gcs.seen_or_wait("PARAM_VALUE", t, 5, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert echo.param_value == pytest.approx(4.5) and echo.param_type == M.MAV_PARAM_TYPE_REAL32
    since = mp.send("param show MIS_TAKEOFF_ALT")
    mp.expect(r"MIS_TAKEOFF_ALT\s+4\.5", 5, since)
    try:
        # WHEN it sets an illegal one (limits 1..100 m)
        t = time.monotonic()
        since = mp.send("param set MIS_TAKEOFF_ALT 500")
        # THEN the vehicle says why (STATUSTEXT) and keeps the old value
        text = gcs.seen_or_wait("STATUSTEXT", t, 5, lambda m: "MIS_TAKEOFF_ALT" in m.text)
        assert "500" in text.text
        kept = gcs.seen_or_wait("PARAM_VALUE", t, 5, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
        assert kept.param_value == pytest.approx(4.5)
        mp.expect(rf"AP: {re.escape(text.text)}", 5, since)
        # AND MAVProxy gives up after its retries: the value it got back is not 500
        mp.expect(r"Failed to set MIS_TAKEOFF_ALT to 500 \(invalid returned value 4\.5", 8, since)
    finally:
        mp.send(f"param set MIS_TAKEOFF_ALT {MIS_TAKEOFF_ALT_DEFAULT}")


# ----------------------------------------------------------------- the flight
@pytest.fixture(scope="module")
def mission_flight(tmp_path_factory):
    """MAVProxy flies a short mission: wp load, long DO_SET_MODE 1 4 4, arm throttle;
    the watcher records the flight until the vehicle has disarmed by itself."""
    tmp = tmp_path_factory.mktemp("mavproxy_flight")
    mission = write_short_mission(tmp / "short.waypoints")
    stack, mp = start_mavproxy(tmp)
    gcs = stack.gcs
    try:
        acks = {}
        since = mp.send(f"wp load {mission}")
        acks["wp load"] = mp.expect(r"Got MISSION_ACK: TYPE_MISSION: (\w+)", 10, since).group(1)
        stack.wait_healthy()
        since = mp.send("long DO_SET_MODE 1 4 4")
        acks["mode"] = mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: (\w+)", 10, since).group(1)
        armed_at = time.monotonic()
        since = mp.send("arm throttle")
        acks["arm"] = mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: (\w+)", 10,
                                since).group(1)
        # the whole mission is ~40 s simulated, ~5 s wall in lockstep
        gcs.seen_or_wait("HEARTBEAT", armed_at, 10,
                         lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        gcs.wait("HEARTBEAT", 40, lambda m: m.get_srcSystem() == 1
                 and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        mp.expect(r"DISARMED", 5, since)
    finally:
        stack.stop()           # MAVProxy too: its mav.tlog is complete once it has exited
        mp.close_stdin()
    yield {"acks": acks, "armed_at": armed_at, "mission": mission, "mp": mp,
           "received": list(gcs.received), "log": stack.log("autopilot"),
           "exit_codes": stack.exit_codes}


def test_mavproxy_commands_are_accepted(mission_flight):
    # GIVEN the short mission flown through MAVProxy
    # THEN the upload, the mode (long DO_SET_MODE 1 4 4) and the arming were accepted
    assert mission_flight["acks"] == {"wp load": "ACCEPTED", "mode": "ACCEPTED",
                                      "arm": "ACCEPTED"}
    out = mission_flight["mp"].output()
    assert "ARMED" in out and "DISARMED" in out
    assert "AP: Mode AUTO.MISSION" in out                   # the vehicle's STATUSTEXT
    assert "MISSION> " in out                               # MAVProxy's PX4 mode name


def test_mavproxy_mission_is_flown_item_by_item(mission_flight):
    msgs = [(t, m) for t, m in mission_flight["received"] if t >= mission_flight["armed_at"]]
    # THEN every uploaded row is reached in order (seq 0 = the home row, on the ground)
    reached = [m.seq for _, m in msgs if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2, 3]
    # AND while armed the vehicle is in AUTO.MISSION
    armed = [m for _, m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
             and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED]
    assert armed and all(heartbeat_mode(m) == (4, 4) for m in armed)
    # AND it climbed to the takeoff height and flew the 5 m circle about home
    rel = [m.relative_alt / 1000 for _, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    assert max(rel) == pytest.approx(2.5, abs=0.25)
    local = [m for _, m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    radius = max(math.hypot(m.x - local[0].x, m.y - local[0].y) for m in local)
    assert radius == pytest.approx(5.0, abs=0.5)


def test_mavproxy_mission_ends_landed_and_disarmed(mission_flight):
    msgs = [(t, m) for t, m in mission_flight["received"] if t >= mission_flight["armed_at"]]
    # THEN EXTENDED_SYS_STATE goes in air -> landing -> on ground, and the vehicle
    # disarms by itself after the landing
    states = [m.landed_state for _, m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert changes[-3:] == [M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_LANDING,
                            M.MAV_LANDED_STATE_ON_GROUND]
    texts = [m.text for _, m in msgs if m.get_type() == "STATUSTEXT"]
    assert "Landed" in texts and "Disarmed (landed)" in texts
    last_hb = [m for _, m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1][-1]
    assert not last_hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    # AND MAVProxy's telemetry log, in its own folder, has the flight in it
    tlog = mavutil.mavlink_connection(str(mission_flight["mp"].dir / "mav.tlog"))
    kinds = set()
    while (m := tlog.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "EXTENDED_SYS_STATE", "MISSION_ITEM_REACHED"} <= kinds


# ------------------------------------------------------------- two vehicles
def test_mavproxy_sees_two_instances_on_one_port_and_commands_each_by_system_id(tmp_path):
    # GIVEN instances 0 and 1 (system ids 1 and 2), both autopilots sending to the one
    # port MAVProxy listens on (the 14550 of PX4 SITL's scheme)
    mp = MavProxy(tmp_path / "mavproxy")
    with Stack(tmp_path, sensors="perfect", extra_gcs_urls=[mp.url], name="0", instance=0) as a, \
            Stack(tmp_path, sensors="perfect", extra_gcs_urls=[mp.url], name="1", instance=1) as b:
        try:
            mp.start(a)
            # THEN MAVProxy finds both vehicles on that link, told apart by system id
            mp.expect(r"Detected vehicle 1:1 on link 0", ONLINE_S)
            mp.expect(r"Detected vehicle 2:1 on link 0", ONLINE_S,
                      poll=lambda: (a.gcs.recv(0.01), b.gcs.recv(0.01)))
            # AND WHEN it is switched to vehicle 2 and sets POSCTL
            mp.command("vehicle 2", r"[Ss]et vehicle 2|vehicle 2")
            since = time.monotonic()
            mp.command("long DO_SET_MODE 1 3 0", r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED",
                       timeout_s=10.0)
            # THEN vehicle 2 changed mode and vehicle 1 did not (the command went to both
            # over the one link; only its target acted)
            b.gcs.wait("HEARTBEAT", 10.0, lambda h: heartbeat_mode(h) == (3, 0))
            a.gcs.collect(1.5)   # at least one 1 Hz heartbeat
            modes_1 = {heartbeat_mode(h) for h in a.gcs.messages("HEARTBEAT", since=since)
                       if h.type == M.MAV_TYPE_QUADROTOR}
            assert modes_1 == {(4, 3)}
        finally:
            mp.close_stdin()
