"""Mission items: MAVLink encodings, validate(), QGC WPL files and circle.waypoints."""
import math
from pathlib import Path

import pymap3d
import pytest

import autopilot.links.mavlink  # noqa: F401  (sets MAVLINK20 before mavwp imports mavutil)
from pymavlink import mavwp
from pymavlink.dialects.v20 import common as M

from autopilot.mission.items import MissionItem, format_wpl, read_wpl, validate

CIRCLE_FILE = Path(__file__).resolve().parents[1] / "config" / "missions" / "circle.waypoints"
HOME = (47.397742, 8.545594, 488.0)       # PX4 SITL's home
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
NAN = float("nan")
ENC = M.MAVLink(None, 255, 190)


def wire(msg):
    """Pack and parse a message: what the other end really gets (float32 fields)."""
    return M.MAVLink(None, 1, 1).parse_char(msg.pack(ENC))


def waypoint(**kw):
    args = dict(seq=0, command=M.MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1],
                alt_m=10.0, frame=REL)
    args.update(kw)
    return MissionItem.from_degrees(**args)


# --- encodings ----------------------------------------------------------------------------

def test_global_item_int_keeps_1e7_degrees_exactly():
    # GIVEN a MISSION_ITEM_INT at the SITL home, 1e7-encoded
    msg = wire(ENC.mission_item_int_encode(1, 1, 3, REL, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                           0, 0, 0, NAN, 473977420, 85455940, 12.5))
    # WHEN it becomes a MissionItem and goes back out
    item = MissionItem.from_mission_item_int(msg)
    back = MissionItem.from_mission_item_int(wire(item.to_mission_item_int(ENC, 1, 1)))
    # THEN x/y stay 1e7 integers, degrees read right, and the round trip is exact
    assert (item.x, item.y) == (473977420, 85455940)
    assert item.lat_deg == pytest.approx(47.397742, abs=1e-9)
    assert item.seq == 3 and math.isnan(item.param4) and item.z == 12.5
    assert back == item


def test_local_ned_item_int_is_metres_times_1e4():
    # GIVEN a LOCAL_NED waypoint 12.3456 m north, -4.5 m east, 3 m up (z down)
    item = MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT,
                       x=12.3456, y=-4.5, z=-3.0)
    # WHEN it is encoded as MISSION_ITEM_INT and decoded
    msg = wire(item.to_mission_item_int(ENC, 1, 1))
    # THEN the int fields carry metres * 1e4 (MAVLink spec) and decode back to metres
    assert (msg.x, msg.y) == (123456, -45000)
    assert MissionItem.from_mission_item_int(msg) == item


def test_legacy_float_item_degrees_become_1e7_and_back():
    # GIVEN a legacy MISSION_ITEM with float degrees (float32 on the wire)
    msg = wire(ENC.mission_item_encode(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                       M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                       47.397742, 8.545594, 10.0))
    # WHEN it is read
    item = MissionItem.from_mission_item(msg)
    # THEN x/y are integral 1e7 degrees within float32 precision of the sent value
    assert isinstance(item.x, int) and isinstance(item.y, int)
    assert item.lat_deg == pytest.approx(47.397742, abs=5e-6)
    assert item.lon_deg == pytest.approx(8.545594, abs=1e-6)
    # AND going out as MISSION_ITEM gives float degrees again
    out = wire(item.to_mission_item(ENC, 1, 1))
    assert out.x == pytest.approx(47.397742, abs=5e-6)


def test_legacy_nan_position_survives_as_here():
    # GIVEN a legacy TAKEOFF whose lat/lon are NaN ("here", PX4)
    msg = wire(ENC.mission_item_encode(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                       M.MAV_CMD_NAV_TAKEOFF, 0, 1, NAN, NAN, NAN, NAN,
                                       NAN, NAN, 5.0))
    item = MissionItem.from_mission_item(msg)
    # THEN NaN is kept, the item is valid, and MISSION_ITEM_INT (no NaN) carries 0, 0
    assert math.isnan(item.x) and math.isnan(item.lat_deg)
    assert validate(item) == M.MAV_MISSION_ACCEPTED
    assert item.mission_item_int_xy() == (0, 0)


def test_equality_treats_nan_as_equal():
    a = waypoint(param4=NAN)
    assert a == waypoint(param4=NAN)
    assert a != waypoint(param4=0.0)
    assert len({a, waypoint(param4=NAN)}) == 1


# --- validate -------------------------------------------------------------------------------

def loiter(**kw):
    args = dict(seq=0, command=M.MAV_CMD_NAV_LOITER_TURNS, lat_deg=HOME[0], lon_deg=HOME[1],
                alt_m=5.0, frame=REL, param1=3.0, param3=10.0)
    args.update(kw)
    return MissionItem.from_degrees(**args)


def speed(p1=1.0, p2=3.0, **kw):
    return MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=p1,
                       param2=p2, **kw)


def takeoff(**kw):
    return MissionItem(0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_TAKEOFF,
                       **{"z": 5.0, **kw})


REFUSED = [
    # (what, item, expected MAV_MISSION_RESULT)
    ("NaN hold time", waypoint(param1=NAN), M.MAV_MISSION_INVALID_PARAM1),
    ("inf altitude", waypoint(alt_m=math.inf), M.MAV_MISSION_INVALID_PARAM7),
    ("NaN altitude", waypoint(alt_m=NAN), M.MAV_MISSION_INVALID_PARAM7),
    ("NaN waypoint latitude", waypoint(lat_deg=NAN), M.MAV_MISSION_INVALID_PARAM5_X),
    ("NaN waypoint longitude", waypoint(lon_deg=NAN), M.MAV_MISSION_INVALID_PARAM6_Y),
    ("negative hold", waypoint(param1=-1.0), M.MAV_MISSION_INVALID_PARAM1),
    ("latitude 91", waypoint(lat_deg=91.0), M.MAV_MISSION_INVALID_PARAM5_X),
    ("latitude -90.5", waypoint(lat_deg=-90.5), M.MAV_MISSION_INVALID_PARAM5_X),
    ("longitude 181", waypoint(lon_deg=181.0), M.MAV_MISSION_INVALID_PARAM6_Y),
    ("zero radius", loiter(param3=0.0), M.MAV_MISSION_INVALID_PARAM3),
    ("NaN radius", loiter(param3=NAN), M.MAV_MISSION_INVALID_PARAM3),
    ("zero turns", loiter(param1=0.0), M.MAV_MISSION_INVALID_PARAM1),
    ("negative turns", loiter(param1=-2.0), M.MAV_MISSION_INVALID_PARAM1),
    ("speed 0", speed(p2=0.0), M.MAV_MISSION_INVALID_PARAM2),
    ("speed -3", speed(p2=-3.0), M.MAV_MISSION_INVALID_PARAM2),
    ("speed NaN", speed(p2=NAN), M.MAV_MISSION_INVALID_PARAM2),
    ("speed type 7", speed(p1=7.0), M.MAV_MISSION_INVALID_PARAM1),
    ("takeoff inf latitude", takeoff(x=math.inf), M.MAV_MISSION_INVALID_PARAM5_X),
    ("takeoff NaN altitude", takeoff(z=NAN), M.MAV_MISSION_INVALID_PARAM7),
    ("LOITER_UNLIM", MissionItem(0, REL, M.MAV_CMD_NAV_LOITER_UNLIM), M.MAV_MISSION_UNSUPPORTED),
    ("DO_JUMP", MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_JUMP, param1=1, param2=2),
     M.MAV_MISSION_UNSUPPORTED),
    ("fence mission type", MissionItem(0, REL, M.MAV_CMD_NAV_WAYPOINT, z=5.0,
                                       mission_type=M.MAV_MISSION_TYPE_FENCE),
     M.MAV_MISSION_UNSUPPORTED),
    ("LOCAL_ENU frame", MissionItem(0, M.MAV_FRAME_LOCAL_ENU, M.MAV_CMD_NAV_WAYPOINT),
     M.MAV_MISSION_UNSUPPORTED_FRAME),
    ("terrain frame", waypoint(frame=M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT),
     M.MAV_MISSION_UNSUPPORTED_FRAME),
    ("waypoint in MISSION frame", MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_WAYPOINT),
     M.MAV_MISSION_UNSUPPORTED_FRAME),
    ("speed in BODY_FRD frame", MissionItem(0, M.MAV_FRAME_BODY_FRD, M.MAV_CMD_DO_CHANGE_SPEED,
                                            param1=1, param2=2),
     M.MAV_MISSION_UNSUPPORTED_FRAME),
]


@pytest.mark.parametrize("what, item, expected", REFUSED, ids=[r[0] for r in REFUSED])
def test_validate_refuses_with_the_right_result(what, item, expected):
    # GIVEN an item with one problem  WHEN validated  THEN that problem's result code
    assert validate(item) == expected, M.enums["MAV_MISSION_RESULT"][validate(item)].name


ACCEPTED = [
    ("QGC waypoint, yaw NaN", waypoint(param2=NAN, param3=NAN, param4=NAN)),
    ("loiter, unused NaN", loiter(param2=NAN, param4=NAN)),
    ("counter-clockwise loiter", loiter(param3=-10.0)),
    ("fractional turns", loiter(param1=0.5)),
    ("takeoff here (0, 0), NaN unused", takeoff(param1=NAN, param2=NAN, param3=NAN,
                                                param4=NAN)),
    ("takeoff here (NaN)", takeoff(x=NAN, y=NAN)),
    ("land here, NaN altitude", MissionItem(0, REL, M.MAV_CMD_NAV_LAND, param4=NAN, z=NAN)),
    ("RTL all NaN", MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                                param1=NAN, param2=NAN, param3=NAN, param4=NAN,
                                x=NAN, y=NAN, z=NAN)),
    ("speed no change", speed(p2=-1.0)),
    ("speed default", speed(p2=-2.0)),
    ("speed, NaN reserved", speed(param3=NAN, param4=NAN, x=NAN, y=NAN, z=NAN)),
    ("climb speed", speed(p1=2.0, p2=0.7)),
    ("speed in a global frame", MissionItem(0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                            M.MAV_CMD_DO_CHANGE_SPEED, param1=1, param2=2)),
    ("LOCAL_NED waypoint", MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT,
                                       x=1e5, y=-3.0, z=-5.0)),
    ("AMSL waypoint", waypoint(frame=M.MAV_FRAME_GLOBAL_INT, alt_m=500.0)),
    ("latitude -90", waypoint(lat_deg=-90.0, lon_deg=-180.0)),
]


@pytest.mark.parametrize("what, item", ACCEPTED, ids=[a[0] for a in ACCEPTED])
def test_validate_accepts_nan_in_unused_params_and_edge_values(what, item):
    assert validate(item) == M.MAV_MISSION_ACCEPTED, M.enums["MAV_MISSION_RESULT"][
        validate(item)].name


# --- WPL files ----------------------------------------------------------------------------

def test_wpl_write_then_read_keeps_items_and_puts_home_in_row_0(tmp_path):
    # GIVEN three items and a home position
    items = [takeoff(), speed(), loiter(seq=2, param3=-4.0)]
    text = format_wpl(items, HOME)
    # WHEN the text is read back
    wpl = read_wpl(text)
    # THEN row 0 is home (current=1, AMSL), and the items are the same, numbered from 0
    assert text.splitlines()[0] == "QGC WPL 110"
    assert wpl.home.current == 1 and wpl.home.frame == M.MAV_FRAME_GLOBAL
    assert wpl.home.lat_deg == pytest.approx(HOME[0], abs=1e-9) and wpl.home.z == HOME[2]
    assert [i.seq for i in wpl.items] == [0, 1, 2]
    assert list(wpl.items) == [i.with_seq(n) for n, i in enumerate(items)]


def test_read_wpl_refuses_other_formats():
    with pytest.raises(ValueError):
        read_wpl("QGC WPL 110\n0\t1\t0\t16\t0\t0\n")


def test_circle_waypoints_loads_with_mavwp_and_every_item_validates():
    # GIVEN the paper's mission file  WHEN pymavlink's mavwp loads it
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(CIRCLE_FILE)) == 6
    home = loader.wp(0)
    # THEN row 0 is the home position at PX4's SITL home, current=1 (QGC/mavwp convention)
    assert (home.seq, home.current, home.command) == (0, 1, M.MAV_CMD_NAV_WAYPOINT)
    assert (home.x, home.y, home.z) == pytest.approx(HOME, abs=1e-9)
    # AND rows 1..5, numbered from seq 0 as they are uploaded, are all valid items
    items = [MissionItem.from_mission_item(loader.wp(i)).with_seq(i - 1) for i in range(1, 6)]
    assert [validate(i) for i in items] == [M.MAV_MISSION_ACCEPTED] * 5
    # AND they are what read_wpl gives
    assert list(read_wpl(CIRCLE_FILE).items) == items


def test_circle_waypoints_is_the_papers_circle():
    # GIVEN the items of the paper's mission file
    takeoff_, speed_, loiter_, wp, land = read_wpl(CIRCLE_FILE).items
    # THEN: takeoff to 5 m above home, straight up
    assert takeoff_.command == M.MAV_CMD_NAV_TAKEOFF and takeoff_.z == 5.0
    assert (takeoff_.x, takeoff_.y) == (0, 0)
    # AND the ground speed of a 10 m circle in 20 s
    assert speed_.command == M.MAV_CMD_DO_CHANGE_SPEED and speed_.param1 == 1
    assert speed_.param2 == pytest.approx(2 * math.pi * 10 / 20, abs=1e-8)
    # AND 3 clockwise turns of radius 10 m around home at 5 m
    assert loiter_.command == M.MAV_CMD_NAV_LOITER_TURNS
    assert (loiter_.param1, loiter_.param3, loiter_.z) == (3.0, 10.0, 5.0)
    assert (loiter_.lat_deg, loiter_.lon_deg) == pytest.approx(HOME[:2], abs=1e-9)
    # AND a waypoint at the circle's end, 10 m due north of home (to 1e-7 deg), at 5.060 m
    e, n, _ = pymap3d.geodetic2enu(wp.lat_deg, wp.lon_deg, HOME[2], *HOME)
    assert (e, n) == pytest.approx((0.0, 10.0), abs=0.006)
    assert wp.command == M.MAV_CMD_NAV_WAYPOINT and wp.z == pytest.approx(5.060)
    # AND a landing there; every altitude is relative to home
    assert land.command == M.MAV_CMD_NAV_LAND and (land.x, land.y) == (wp.x, wp.y)
    assert {i.frame for i in (takeoff_, loiter_, wp, land)} == {M.MAV_FRAME_GLOBAL_RELATIVE_ALT}
