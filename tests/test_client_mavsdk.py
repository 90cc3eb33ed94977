# test_client_mavsdk.py - MAVSDK-Python (gRPC, mavsdk_server) against sitl + autopilot
"""MAVSDK as a user's script runs it: ``mavsdk_server`` (shipped in the mavsdk-grpc
wheel) on ``udpin://127.0.0.1:P`` with the autopilot sending to P, and a
``mavsdk_grpc.System`` talking gRPC to it (tests/clients.py, ``MavsdkClient``). Every
await has a timeout; each test's body runs in its own event loop within a wall-clock
bound. A ``Tap`` between the autopilot and mavsdk_server records what MAVSDK sends.

How MAVSDK sets each mode (PX4's encoding, what is tested): ``Action.takeoff()``
(NAV_TAKEOFF, every param NaN), ``Action.land()`` (NAV_LAND, all NaN),
``Offboard.start()`` / ``stop()`` (DO_SET_MODE param1 = 129 = CUSTOM_MODE_ENABLED |
SAFETY_ARMED, 6/0 OFFBOARD, 4/3 HOLD); it decodes AUTO.LOITER as HOLD, AUTO.TAKEOFF as
TAKEOFF, AUTO.LAND as LAND. ``Action.arm()`` is COMMAND_LONG 400 with param1 = 1 and
NaN elsewhere.

The simulator's lockstep clock runs ~8x the wall clock here: one wall second is about
eight simulated ones, so the flights take a few wall seconds.
"""
from __future__ import annotations

import asyncio
import importlib.metadata
import math
import re
import time

import pytest

from clients import MavsdkClient, first, watched, within
from stack import HOME, Stack, mavlink as M

from mavsdk_grpc.mission_raw import MissionItem
from mavsdk_grpc.offboard import PositionNedYaw
from mavsdk_grpc.param import ParamError
from mavsdk_grpc.telemetry import FlightMode

NAN = float("nan")
LAT, LON = round(HOME[0] * 1e7), round(HOME[1] * 1e7)
REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
TAKEOFF_ALT_M = 2.5            # MIS_TAKEOFF_ALT's default; NAV_TAKEOFF with NaN param7 flies it


def start(tmp, tap: bool = True) -> tuple[Stack, MavsdkClient]:
    sdk = MavsdkClient(tmp, tap=tap)
    stack = Stack(tmp, sensors="perfect", extra_gcs_urls=[sdk.url])
    try:
        stack.__enter__()
        sdk.start(stack)
    except BaseException:
        stack.stop()
        sdk.close_tap()
        raise
    return stack, sdk


def stop(stack: Stack, sdk: MavsdkClient) -> None:
    codes = stack.stop()
    sdk.close_tap()
    return codes


async def healthy(drone, timeout_s: float = 20.0):
    """What a MAVSDK script waits for before arming here: global and local position ok
    (MAVSDK's examples also wait for is_home_position_ok: see the test below)."""
    return await first(drone.telemetry.health(),
                       lambda h: h.is_global_position_ok and h.is_local_position_ok,
                       timeout_s, "health: global and local position ok")


def nan_equal(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


ITEM_FIELDS = ("seq", "frame", "command", "current", "autocontinue", "param1", "param2",
               "param3", "param4", "x", "y", "z", "mission_type")


# ------------------------------------------------------------- on the ground
@pytest.fixture(scope="module")
def ground(tmp_path_factory):
    """One stack + mavsdk_server for the tests that do not fly."""
    stack, sdk = start(tmp_path_factory.mktemp("mavsdk_ground"))
    yield stack, sdk
    stop(stack, sdk)


def test_mavsdk_discovers_the_px4_vehicle_on_loopback(ground):
    stack, sdk = ground

    async def body(drone):
        # (flight mode and armed come with the 1 Hz HEARTBEAT: wait for them together)
        return await asyncio.gather(
            first(drone.core.connection_state(), lambda s: s.is_connected, 5, "connected"),
            first(drone.telemetry.flight_mode(), lambda m: True, 5, "a flight mode"),
            first(drone.telemetry.armed(), lambda a: True, 5, "armed state"),
            healthy(drone))
    state, mode, armed, health = sdk.run(stack, body, 30)
    # THEN mavsdk_server found system 1's autopilot component on the loopback link
    log = sdk.log()
    assert f"Waiting to discover system on udpin://127.0.0.1:{sdk.port}" in log
    assert re.search(r"New system on: 127\.0\.0\.1:\d+ \(system ID: 1\)", log)
    assert "Component Autopilot (component ID: 1) added" in log
    # AND decodes the PX4 identity: AUTO.LOITER is MAVSDK's HOLD; disarmed; positions ok
    assert state.is_connected and mode == FlightMode.HOLD and armed is False
    assert health.is_global_position_ok and health.is_local_position_ok
    # AND MAVSDK itself is a GCS with sysid 245, compid 190 on that link
    hb = [m for m in sdk.tap.messages("HEARTBEAT")]
    assert hb and {(m.get_srcSystem(), m.get_srcComponent(), m.type) for m in hb} == \
        {(245, 190, M.MAV_TYPE_GCS)}


def test_mavsdk_sees_home_before_arming_as_with_px4(ground):
    stack, sdk = ground

    async def body(drone):
        await healthy(drone)
        return await first(drone.telemetry.health(), lambda h: h.is_home_position_ok, 5.0,
                           "is_home_position_ok")
    assert sdk.run(stack, body, 30).is_home_position_ok


def test_mavsdk_health_says_armable_when_arming_would_pass(ground):
    stack, sdk = ground

    async def body(drone):
        await healthy(drone)
        return await first(drone.telemetry.health(), lambda h: h.is_armable, 5.0, "is_armable")
    assert sdk.run(stack, body, 30).is_armable


def test_mavsdk_mission_raw_upload_download_round_trip(ground):
    stack, sdk = ground
    # GIVEN a mission as a MAVSDK user writes it for PX4: seq 0 is the first real item
    # (no home row), x/y as MISSION_ITEM_INT ints, NaN yaw where it is "unchanged"
    items = [MissionItem(0, REL_INT, M.MAV_CMD_NAV_TAKEOFF, 1, 1, 0, 0, 0, NAN, 0, 0, 2.5, 0),
             MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 1, 2.0, -1, 0,
                         0, 0, 0, 0),
             MissionItem(2, REL_INT, M.MAV_CMD_NAV_LOITER_TURNS, 0, 1, 1, 0, 5, 0, LAT, LON,
                         2.5, 0),
             MissionItem(3, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0.5, 0, NAN,
                         30000, -20000, -3.0, 0),
             MissionItem(4, REL_INT, M.MAV_CMD_NAV_LAND, 0, 1, 0, 0, 0, NAN, LAT, LON, 0, 0)]

    async def body(drone):
        await within(drone.mission_raw.upload_mission(items), 10, "MissionRaw.upload_mission")
        down = await within(drone.mission_raw.download_mission(), 10,
                            "MissionRaw.download_mission")
        return down
    down = sdk.run(stack, body, 30)
    # THEN MAVSDK gets back every field as it sent it (NaN as NaN; MissionItem's own ==
    # says NaN != NaN, so compare field by field)
    assert len(down) == len(items)
    for sent, got in zip(items, down):
        for name in ITEM_FIELDS:
            assert nan_equal(getattr(got, name), getattr(sent, name)), (sent.seq, name)
    # AND on the wire MAVSDK used the MISSION_ITEM_INT protocol, item by item
    wire = sdk.tap.messages("MISSION_ITEM_INT")
    assert [m.seq for m in wire] == [0, 1, 2, 3, 4]
    assert not sdk.tap.messages("MISSION_ITEM")
    # AND the vehicle holds the same (a pymavlink download on the watcher's own link)
    vehicle = stack.gcs.download()
    for sent, got in zip(items, vehicle):
        for name in ITEM_FIELDS:
            want = getattr(sent, name)
            assert nan_equal(float(getattr(got, name)), float(want)), (sent.seq, name)


def test_mavsdk_mission_raw_clear_leaves_no_mission(ground):
    stack, sdk = ground

    async def body(drone):
        await within(drone.mission_raw.clear_mission(), 10, "MissionRaw.clear_mission")
        return await within(drone.mission_raw.download_mission(), 10, "download")
    assert sdk.run(stack, body, 30) == []
    assert sdk.tap.messages("MISSION_CLEAR_ALL")


def test_mavsdk_info_reads_the_autopilot_version(ground):
    stack, sdk = ground

    async def body(drone):
        return await within(drone.info.get_version(), 10, "Info.get_version")
    version = sdk.run(stack, body, 30)
    # THEN it is quadpilot's own version, from AUTOPILOT_VERSION
    major, minor, patch = (int(v) for v in importlib.metadata.version("quadpilot").split(".")[:3])
    assert (version.flight_sw_major, version.flight_sw_minor, version.flight_sw_patch) == \
        (major, minor, patch)
    asked = [m for m in sdk.tap.commands(M.MAV_CMD_REQUEST_MESSAGE)
             if m.param1 == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION]
    assert asked


def test_mavsdk_param_get_set_legal_and_illegal(ground):
    stack, sdk = ground
    gcs = stack.gcs

    async def body(drone):
        assert await within(drone.param.get_param_float("MIS_TAKEOFF_ALT"), 10, "get") == \
            pytest.approx(TAKEOFF_ALT_M)
        assert await within(drone.action.get_takeoff_altitude(), 10, "get_takeoff_altitude") \
            == pytest.approx(TAKEOFF_ALT_M)
        try:
            # WHEN a legal value is set (Action.set_takeoff_altitude writes MIS_TAKEOFF_ALT)
            t = time.monotonic()
            await within(drone.action.set_takeoff_altitude(4.0), 10, "set_takeoff_altitude")
            echo = await watched(gcs, "PARAM_VALUE", t, 5,
                                 lambda m: m.param_id == "MIS_TAKEOFF_ALT", "MIS_TAKEOFF_ALT")
            assert echo.param_value == pytest.approx(4.0)
            assert await within(drone.param.get_param_float("MIS_TAKEOFF_ALT"), 10, "get") == \
                pytest.approx(4.0)
            # WHEN an illegal one is (limits 1..100 m): refused, old value kept, reason said
            t = time.monotonic()
            with pytest.raises(ParamError):
                await within(drone.param.set_param_float("MIS_TAKEOFF_ALT", 500.0), 15, "set")
            text = await watched(gcs, "STATUSTEXT", t, 5, lambda m: "MIS_TAKEOFF_ALT" in m.text)
            assert "500" in text.text
            assert await within(drone.param.get_param_float("MIS_TAKEOFF_ALT"), 10, "get") == \
                pytest.approx(4.0)
        finally:
            await within(drone.param.set_param_float("MIS_TAKEOFF_ALT", TAKEOFF_ALT_M), 10,
                         "restore MIS_TAKEOFF_ALT")
    sdk.run(stack, body, 60)


def test_mavsdk_set_rate_changes_the_stream_interval(ground):
    stack, sdk = ground
    gcs = stack.gcs

    async def body(drone):
        # WHEN MAVSDK asks for GLOBAL_POSITION_INT at 2 Hz (SET_MESSAGE_INTERVAL, 500 ms)
        t = time.monotonic()
        await within(drone.telemetry.set_rate_position(2.0), 10, "set_rate_position")
        # (the vehicle sent our watcher everything up to its ACK before the ACK: read it
        # all, and the newest time_boot_ms is within a 25 Hz stream's 40 ms of the
        # simulated time the new rate took effect at)
        while gcs.recv(0.001) is not None:
            pass
        changed_ms = gcs.sim_ms
        # skip the one message the change sends at once; then 3 s of simulated time
        after_ms = changed_ms + 500
        await watched(gcs, "GLOBAL_POSITION_INT", t, 30,
                      lambda m: m.time_boot_ms >= after_ms + 3000, "3 s after the change")
        stamps = [m.time_boot_ms for m in gcs.messages("GLOBAL_POSITION_INT", t)
                  if m.time_boot_ms > after_ms]
        spacing = [b - a for a, b in zip(stamps, stamps[1:])]
        await within(drone.telemetry.set_rate_position(10.0), 10, "restore the rate")
        return spacing
    spacing = sdk.run(stack, body, 60)
    # THEN the vehicle sends it every 500 ms of simulated time (the watcher sees it too:
    # the rate is the vehicle's, not the link's), on its grid: exactly 500 ms apart
    assert len(spacing) >= 5
    assert all(s == 500 for s in spacing), spacing
    cmd = sdk.tap.commands(M.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert any(m.param1 == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and m.param2 == 500000
               for m in cmd)


# ----------------------------------------------------------------- the flight
class Timeline:
    """(wall time, value) of every update of some telemetry streams."""

    def __init__(self):
        self.modes: list = []
        self.positions: list = []
        self.in_air: list = []
        self.armed: list = []

    async def record(self, drone) -> None:
        async def modes():
            async for m in drone.telemetry.flight_mode():
                if not self.modes or self.modes[-1][1] != m:
                    self.modes.append((time.monotonic(), m))

        async def positions():
            async for p in drone.telemetry.position():
                self.positions.append((time.monotonic(), p))

        async def in_air():
            async for v in drone.telemetry.in_air():
                self.in_air.append((time.monotonic(), v))

        async def armed():
            async for v in drone.telemetry.armed():
                self.armed.append((time.monotonic(), v))
        await asyncio.gather(modes(), positions(), in_air(), armed())

    def mode_names(self) -> list[str]:
        return [m.name for _, m in self.modes]


@pytest.fixture(scope="module")
def flyer(tmp_path_factory):
    """One stack + mavsdk_server for the flights: each test leaves the vehicle landed
    and disarmed (``settle``), so the next one starts from the ground."""
    stack, sdk = start(tmp_path_factory.mktemp("mavsdk_flights"))
    yield stack, sdk
    stop(stack, sdk)


async def settle(drone) -> None:
    """After a flight test, pass or fail: if still armed, land and wait for the disarm."""
    armed = await first(drone.telemetry.armed(), lambda v: True, 5, "armed state")
    if armed:
        await within(drone.action.land(), 10, "Action.land (settling)")
        await first(drone.telemetry.armed(), lambda v: v is False, 30, "disarmed (settling)")


def fly(stack, sdk, body, timeout_s: float = 60.0):
    """``body(drone)`` on `stack`, then ``settle``: a failing flight does not leave the
    next test a vehicle in the air."""
    async def flight_then_settle(drone):
        try:
            return await body(drone)
        finally:
            await settle(drone)
    return sdk.run(stack, flight_then_settle, timeout_s)


@pytest.fixture(scope="module")
def flight(flyer):
    """Action.arm -> takeoff -> (hover ~1 s wall, ~8 s simulated) -> land -> the vehicle
    disarms by itself; the telemetry streams recorded meanwhile."""
    stack, sdk = flyer
    timeline = Timeline()
    marks = {}
    started = time.monotonic()

    async def body(drone):
        recorder = asyncio.ensure_future(timeline.record(drone))
        try:
            await healthy(drone)
            marks["arm"] = time.monotonic()
            await within(drone.action.arm(), 10, "Action.arm")
            await within(drone.action.takeoff(), 10, "Action.takeoff")
            await first(drone.telemetry.position(),
                        lambda p: p.relative_altitude_m > TAKEOFF_ALT_M - 0.1, 15,
                        "relative altitude at the takeoff height")
            marks["up"] = time.monotonic()
            await asyncio.sleep(1.0)
            marks["land"] = time.monotonic()
            await within(drone.action.land(), 10, "Action.land")
            await first(drone.telemetry.in_air(), lambda v: v is False, 20, "on the ground")
            marks["landed"] = time.monotonic()
            await first(drone.telemetry.armed(), lambda v: v is False, 10, "auto-disarm")
            marks["disarmed"] = time.monotonic()
            await asyncio.sleep(0.3)      # the mode after the disarm
        finally:
            recorder.cancel()
    fly(stack, sdk, body)
    yield {"timeline": timeline, "marks": marks, "sent": sdk.tap.messages(since=started),
           "received": [(t, m) for t, m in stack.gcs.received if t >= started]}


def test_mavsdk_arm_takeoff_land_and_auto_disarm(flight):
    tl, marks = flight["timeline"], flight["marks"]
    # THEN the vehicle climbed to the takeoff height and held it (+-0.2 m) until LAND
    hover = [p.relative_altitude_m for t, p in tl.positions if marks["up"] <= t <= marks["land"]]
    assert hover and all(abs(h - TAKEOFF_ALT_M) < 0.2 for h in hover)
    assert max(p.relative_altitude_m for _, p in tl.positions) < TAKEOFF_ALT_M + 0.2
    # AND it ended on the ground (relative altitude ~0), no longer in air, disarmed
    assert abs(tl.positions[-1][1].relative_altitude_m) < 0.1
    assert [v for _, v in tl.in_air if v][:1] == [True] and tl.in_air[-1][1] is False
    assert [v for _, v in tl.armed if v][:1] == [True] and tl.armed[-1][1] is False
    # AND the modes MAVSDK decoded: HOLD (disarmed), TAKEOFF, LAND, then HOLD again
    names = tl.mode_names()
    assert names[0] == "HOLD" and names[-1] == "HOLD"
    assert names.index("TAKEOFF") < names.index("LAND")


def commands(sent: list, command: int) -> list:
    return [m for m in sent if m.get_type() in ("COMMAND_LONG", "COMMAND_INT")
            and m.command == command]


def test_mavsdk_sends_px4_style_commands(flight):
    sent_all = flight["sent"]
    # THEN what MAVSDK sent (the quirks the autopilot must take): arm = param1 1 and NaN
    # elsewhere; takeoff and land: every param NaN (the vehicle's MIS_TAKEOFF_ALT default)
    arm = commands(sent_all, M.MAV_CMD_COMPONENT_ARM_DISARM)
    assert arm and arm[0].param1 == 1 and all(math.isnan(getattr(arm[0], f"param{i}"))
                                              for i in range(2, 8))
    for command in (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND):
        sent = commands(sent_all, command)
        assert sent and all(math.isnan(getattr(sent[0], f"param{i}")) for i in range(1, 8))
    # AND the vehicle said it back (STATUSTEXT on every link)
    texts = [m.text for _, m in flight["received"] if m.get_type() == "STATUSTEXT"]
    for expected in ("Mode AUTO.TAKEOFF", "Mode AUTO.LAND", "Landed", "Disarmed (landed)"):
        assert expected in texts


def test_mavsdk_flight_mode_is_hold_once_the_takeoff_is_done(flight):
    tl, marks = flight["timeline"], flight["marks"]
    # ~8 s simulated at the takeoff height before LAND
    between = [m.name for t, m in tl.modes if marks["up"] <= t <= marks["land"]]
    mode_at_land = [m.name for t, m in tl.modes if t <= marks["land"]][-1]
    assert mode_at_land == "HOLD", (between, tl.mode_names())


def test_mavsdk_takeoff_flies_to_the_takeoff_altitude_it_set(flyer):
    # GIVEN MAVSDK's takeoff altitude set to 4 m (Action.set_takeoff_altitude writes the
    # vehicle's MIS_TAKEOFF_ALT; Action.takeoff then sends NAV_TAKEOFF with param7 NaN)
    stack, sdk = flyer
    started = time.monotonic()

    async def body(drone):
        await within(drone.action.set_takeoff_altitude(4.0), 10, "set_takeoff_altitude")
        try:
            await healthy(drone)
            await within(drone.action.arm(), 10, "arm")
            await within(drone.action.takeoff(), 10, "takeoff")
            await first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 3.9, 15,
                        "4 m")
            await asyncio.sleep(0.5)                          # ~4 s simulated
            heights = []
            await first(drone.telemetry.position(),
                        lambda p: heights.append(p.relative_altitude_m) or len(heights) > 5, 5,
                        "a few positions at the top")
            await within(drone.action.land(), 10, "land")
            await first(drone.telemetry.armed(), lambda v: v is False, 20, "auto-disarm")
            return heights
        finally:
            await within(drone.action.set_takeoff_altitude(TAKEOFF_ALT_M), 10, "restore")
    heights = fly(stack, sdk, body)
    # THEN the vehicle climbed to 4 m, not to the 2.5 m default
    assert all(abs(h - 4.0) < 0.2 for h in heights), heights
    takeoff = commands(sdk.tap.messages(since=started), M.MAV_CMD_NAV_TAKEOFF)
    assert takeoff and math.isnan(takeoff[0].param7)


def test_mavsdk_offboard_position_setpoints(flyer):
    stack, sdk = flyer
    started = time.monotonic()
    target = (3.0, 2.0, -3.5)            # north, east, down [m] from the local origin

    async def body(drone):
        await healthy(drone)
        await within(drone.action.arm(), 10, "arm")
        await within(drone.action.takeoff(), 10, "takeoff")
        await first(drone.telemetry.position(),
                    lambda p: p.relative_altitude_m > TAKEOFF_ALT_M - 0.1, 15, "takeoff height")
        # PX4's rule: a setpoint first, then start (MAVSDK resends it at 20 Hz)
        await within(drone.offboard.set_position_ned(PositionNedYaw(0, 0, -TAKEOFF_ALT_M, 90)),
                     5, "first setpoint")
        await within(drone.offboard.start(), 10, "Offboard.start")
        await first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5,
                    "OFFBOARD")
        await within(drone.offboard.set_position_ned(PositionNedYaw(*target, 90)), 5, "target")
        there = await first(drone.telemetry.position_velocity_ned(),
                            lambda pv: math.dist((pv.position.north_m, pv.position.east_m,
                                                  pv.position.down_m), target) < 0.15,
                            20, "the vehicle at the offboard target")
        await within(drone.offboard.stop(), 10, "Offboard.stop")
        mode = await first(drone.telemetry.flight_mode(), lambda m: m != FlightMode.OFFBOARD,
                           5, "a mode after offboard")
        await within(drone.action.land(), 10, "land")
        await first(drone.telemetry.armed(), lambda v: v is False, 20, "auto-disarm")
        return there, mode
    there, mode = fly(stack, sdk, body)
    # THEN Offboard.stop left the vehicle in HOLD (MAVSDK sends DO_SET_MODE 4/3)
    assert mode == FlightMode.HOLD
    # AND the setpoints were SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED, ending on target
    sp = sdk.tap.messages("SET_POSITION_TARGET_LOCAL_NED", since=started)
    assert sp and all(m.coordinate_frame == M.MAV_FRAME_LOCAL_NED for m in sp)
    assert (sp[-1].x, sp[-1].y, sp[-1].z) == pytest.approx(target)
