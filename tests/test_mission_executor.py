"""MissionExecutor: mission items -> a smooth reference, and the paper's circle from its file."""
import math
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as M

from autopilot.control.trajectory import FlatOutput, PaperCircle
from autopilot.mission.executor import MissionDefaults, MissionExecutor
from autopilot.mission.items import MissionItem, read_wpl
from autopilot.mission.protocol import MissionServer

CIRCLE_FILE = Path(__file__).resolve().parents[1] / "config" / "missions" / "circle.waypoints"
ORIGIN = (47.397742, 8.545594, 488.0)    # the estimator's origin = PX4 SITL home here
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
NED = M.MAV_FRAME_LOCAL_NED


def geodetic(east, north):
    """lat, lon [deg] of a point east/north [m] of the origin."""
    lat, lon, _ = pymap3d.enu2geodetic(east, north, 0.0, *ORIGIN)
    return float(lat), float(lon)


def item(seq, command, east=None, north=None, alt=0.0, frame=REL, **params):
    """A global-frame item at (east, north) [m] of the origin, alt above home; no position
    given = lat/lon 0 ("here" for TAKEOFF/LAND)."""
    if east is None:
        return MissionItem(seq, frame, command, z=float(alt), **params)
    return MissionItem.from_degrees(seq, command, *geodetic(east, north), alt, frame=frame,
                                    **params)


def enu(it, home=(0.0, 0.0, 0.0)):
    """Where a global-frame item is in local ENU [m] (pymap3d; 1e-7 deg ~ 1 cm steps)."""
    home_alt = float(pymap3d.enu2geodetic(*home, *ORIGIN)[2])
    alt = it.z + (home_alt if it.frame == REL else 0.0)
    return np.array([float(v) for v in pymap3d.geodetic2enu(it.lat_deg, it.lon_deg, alt,
                                                            *ORIGIN)])


def takeoff(seq, alt):
    return item(seq, M.MAV_CMD_NAV_TAKEOFF, alt=alt)


def waypoint(seq, east, north, alt, **kw):
    return item(seq, M.MAV_CMD_NAV_WAYPOINT, east, north, alt, **kw)


def loiter(seq, east, north, alt, turns, radius):
    return item(seq, M.MAV_CMD_NAV_LOITER_TURNS, east, north, alt, param1=turns, param3=radius)


def speed(seq, v, kind=1):
    return MissionItem(seq, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=kind,
                       param2=v)


def land(seq, east=None, north=None):
    return item(seq, M.MAV_CMD_NAV_LAND, east, north)


def rtl(seq):
    return MissionItem(seq, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)


def run(items, home=(0.0, 0.0, 0.0), start=None, defaults=MissionDefaults(), seq=None):
    ex = MissionExecutor(items, ORIGIN, home, defaults)
    ex.start(0.0, start if start is not None else FlatOutput.at_rest(home), seq=seq)
    return ex


def uploaded_circle_items():
    """The paper's mission as the vehicle stores it after a MISSION_ITEM_INT upload."""
    gcs, vehicle = M.MAVLink(None, 255, 190), M.MAVLink(None, 1, 1)
    server, rx = MissionServer(vehicle), M.MAVLink(None, 0, 0)
    items = read_wpl(CIRCLE_FILE).items

    def send(msg):
        return [rx.parse_char(m.pack(vehicle)) for m in
                server.handle(rx.parse_char(msg.pack(gcs)), 0.0)]

    (reply,) = send(gcs.mission_count_encode(1, 1, len(items)))
    while reply.get_type() != "MISSION_ACK":
        (reply,) = send(items[reply.seq].to_mission_item_int(gcs, 1, 1))
    assert reply.type == M.MAV_MISSION_ACCEPTED
    return server.items


def sample(ex, step=0.02):
    times = np.arange(ex.trajectory.start_time_s, ex.end_time_s + 1.0, step)
    return times, [ex.trajectory.flat(t) for t in times]


def boundaries(ex):
    """Every item boundary and every segment join of the planned chain [s]."""
    traj = ex.trajectory
    times = {w.start_s for w in ex.schedule} | {w.reached_s for w in ex.schedule}
    times |= {w.end_s for w in ex.schedule}
    times |= {traj.start_time_of(i) for i in range(len(traj))}
    return sorted(t for t in times if t > traj.start_time_s)


def assert_continuous(ex, eps=1e-7):
    """No step in position, velocity or acceleration across any boundary."""
    for t in boundaries(ex):
        a, b = ex.trajectory.flat(t - eps), ex.trajectory.flat(t + eps)
        assert np.max(np.abs(b.position_m - a.position_m)) < 1e-5, t
        assert np.max(np.abs(b.velocity_m_s - a.velocity_m_s)) < 1e-5, t
        assert np.max(np.abs(b.acceleration_m_s2 - a.acceleration_m_s2)) < 1e-4, t


# --- the paper's circle --------------------------------------------------------------------

def test_the_circle_mission_flies_exactly_the_papers_reference_during_the_circle():
    # GIVEN circle.waypoints uploaded over MAVLink (float32 speed), home at the origin
    ex = run(uploaded_circle_items())
    (circle,) = ex.circles
    # THEN the circle is the paper's: radius 10, centre home, clockwise, pi m/s, 20 s laps
    assert circle.radius_m == 10.0 and circle.clockwise
    assert circle.centre_enu_m == pytest.approx((0.0, 0.0), abs=1e-6)
    assert circle.speed_m_s == pytest.approx(math.pi, rel=1e-7)
    assert circle.lap_period_s == pytest.approx(20.0, rel=1e-7)
    assert circle.start_angle_rad == pytest.approx(math.pi / 2)          # from north
    # AND it climbs 1 mm/s (the 0.060 m to the next waypoint over 3 laps; the tangent
    # plane drops 8 um in 10 m, which the ENU conversion honestly keeps)
    assert circle.climb_rate_m_s == pytest.approx(0.001, abs=2e-7)
    # WHEN the reference is compared with the paper's Px = R sin(wt), Py = R cos(wt),
    # Pz = 0.001 t (shifted to the circle's height) during the constant-speed part;
    # the ramp delays the angle by half its length
    paper = PaperCircle()
    t_shift = circle.start_time_s + circle.ramp_s / 2.0
    t0, t1 = circle.constant_speed_s
    assert t1 - t0 == pytest.approx(60.0 - 5.0, abs=1e-5)
    worst = [0.0, 0.0, 0.0]
    for t in np.arange(t0, t1, 0.1):
        ours, theirs = ex.flat(t), paper.flat(t - t_shift)
        theirs_p = theirs.position_m + np.array([0.0, 0.0, circle.z_start_m])
        worst[0] = max(worst[0], float(np.max(np.abs(ours.position_m - theirs_p))))
        worst[1] = max(worst[1], float(np.max(np.abs(ours.velocity_m_s - theirs.velocity_m_s))))
        worst[2] = max(worst[2], float(np.max(np.abs(ours.acceleration_m_s2
                                                     - theirs.acceleration_m_s2))))
    # THEN position, velocity and acceleration are the paper's to float32 precision
    assert worst[0] < 1e-4 and worst[1] < 1e-5 and worst[2] < 1e-5, worst
    # AND the circle starts at rest due north of the centre, at 5 m
    start = ex.flat(circle.start_time_s)
    assert start.position_m == pytest.approx([0.0, 10.0, 5.0], abs=1e-6)
    assert start.is_at_rest(1e-9)


def test_the_circle_mission_is_continuous_at_every_item_boundary_and_ends_landed():
    # GIVEN the paper's mission
    ex = run(uploaded_circle_items())
    # THEN takeoff, speed, loiter, waypoint, land are all planned
    assert [w.command for w in ex.schedule] == [
        M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_NAV_LOITER_TURNS,
        M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LAND]
    # AND no boundary steps in position, velocity or acceleration
    assert_continuous(ex)
    # AND densely sampled, velocity never changes faster than the limits allow
    times, flats = sample(ex)
    dv = max(float(np.max(np.abs(b.velocity_m_s - a.velocity_m_s)))
             for a, b in zip(flats, flats[1:]))
    assert dv < 1.2 * 0.02          # accel <= ~1 m/s^2 (line limit, circle: pi^2/10)
    # AND it ends at rest on the ground, 10 m north of home (to the file's 1e-7 deg)
    end = ex.flat(ex.end_time_s)
    assert end.position_m == pytest.approx([0.0, 10.0, 0.0], abs=6e-3)
    assert end.position_m[2] == pytest.approx(0.0, abs=1e-9) and end.is_at_rest()
    assert ex.finished and ex.landing


def test_events_current_seq_and_reached_follow_the_clock():
    ex = run(uploaded_circle_items())
    w = {s.seq: s for s in ex.schedule}
    # before anything: item 0 current, nothing reached
    ex.flat(0.0)
    assert ex.current_seq == 0 and ex.pop_reached() == [] and not ex.landing
    # after the takeoff: takeoff and the speed change reached, loiter current
    ex.flat(w[0].end_s + 0.01)
    assert ex.pop_reached() == [0, 1] and ex.current_seq == 2
    # on arrival at the circle the loiter is reached (MAVLink: then it circles)
    ex.flat(w[2].reached_s + 0.01)
    assert ex.pop_reached() == [2] and ex.current_seq == 2
    assert ex.circle_info is ex.circles[0]
    # the clock never goes back
    ex.flat(0.0)
    assert ex.current_seq == 2
    # during the landing
    ex.flat(w[4].start_s + 1.0)
    assert ex.pop_reached() == [3] and ex.current_seq == 4 and ex.landing
    assert not ex.finished
    ex.flat(ex.end_time_s)
    assert ex.pop_reached() == [4] and ex.finished and ex.pop_reached() == []


def test_the_file_items_fly_the_same_as_the_uploaded_ones():
    a, b = run(read_wpl(CIRCLE_FILE).items), run(uploaded_circle_items())
    assert a.end_time_s == pytest.approx(b.end_time_s, abs=1e-5)
    assert a.circles[0].climb_rate_m_s == pytest.approx(b.circles[0].climb_rate_m_s, rel=1e-6)


# --- loiter details -------------------------------------------------------------------------

def test_loiter_climbs_to_the_next_waypoint_altitude_over_its_turns():
    # GIVEN a 2-turn, 5 m loiter at 4 m, a speed change in between, a waypoint at 7 m
    items = [takeoff(0, 4.0), speed(1, 2.0), loiter(2, 0, 0, 4.0, 2.0, 5.0), speed(3, 3.0),
             waypoint(4, 0, 5, 7.0)]
    ex = run(items)
    (c,) = ex.circles
    # THEN climb = 3 m / (2 turns * 2 pi 5 m / 2 m/s), the DO item skipped
    expected = 3.0 / (2.0 * 2.0 * math.pi * 5.0 / 2.0)
    assert c.climb_rate_m_s == pytest.approx(expected, rel=1e-6)
    # AND during the constant part vz is that rate; the circle ends at the waypoint height
    t0, t1 = c.constant_speed_s
    assert ex.flat(0.5 * (t0 + t1)).velocity_m_s[2] == pytest.approx(expected, rel=1e-6)
    assert c.z_end_m == pytest.approx(enu(items[4])[2], abs=1e-9)
    assert ex.flat(c.end_time_s).position_m[2] == pytest.approx(7.0, abs=1e-4)
    assert_continuous(ex)


@pytest.mark.parametrize("after", ["land", "rtl", "nothing", "takeoff"])
def test_loiter_keeps_its_height_when_the_next_item_gives_none_to_climb_to(after):
    items = [takeoff(0, 4.0), loiter(1, 0, 0, 4.0, 1.0, 5.0)]
    items += {"land": [land(2)], "rtl": [rtl(2)], "nothing": [],
              "takeoff": [takeoff(2, 9.0)]}[after]
    ex = run(items)
    (c,) = ex.circles
    assert c.climb_rate_m_s == 0.0 and c.z_end_m == pytest.approx(4.0, abs=1e-9)


@pytest.mark.parametrize("radius, clockwise", [(8.0, True), (-8.0, False)])
def test_the_radius_sign_sets_the_direction(radius, clockwise):
    # GIVEN a loiter with radius +8 (clockwise, MAVLink) or -8 (counter-clockwise)
    ex = run([takeoff(0, 3.0), loiter(1, 0, 0, 3.0, 1.0, radius)])
    (c,) = ex.circles
    assert c.clockwise is clockwise and c.radius_m == 8.0
    # THEN seen from above the angular momentum (r x v)_z is < 0 clockwise, > 0 not
    t = sum(c.constant_speed_s) / 2.0
    f = ex.flat(t)
    r = f.position_m[:2] - np.array(c.centre_enu_m)
    lz = r[0] * f.velocity_m_s[1] - r[1] * f.velocity_m_s[0]
    assert bool(lz < 0) is clockwise
    assert np.linalg.norm(r) == pytest.approx(8.0, abs=1e-9)


@pytest.mark.parametrize("offset_east, entry", [
    (0.0, (20.0, 10.0 + 6.0)),       # at the centre: due north
    (0.5, (20.0, 10.0 + 6.0)),       # within 10 % of the radius: still north
    (3.0, (20.0 + 6.0, 10.0)),       # farther: the nearest point (east)
])
def test_the_entry_point_is_due_north_at_the_centre_else_the_nearest_point(offset_east, entry):
    # GIVEN the reference above (20 + offset, 10), a 6 m loiter centred at (20, 10)
    it = loiter(0, 20.0, 10.0, 4.0, 1.0, 6.0)
    centre = enu(it)
    start = FlatOutput.at_rest((centre[0] + offset_east, centre[1], 4.0))
    ex = run([it], start=start)
    (c,) = ex.circles
    assert c.centre_enu_m == pytest.approx(centre[:2], abs=1e-9)
    # THEN the circle begins, at rest, at the expected entry point and the loiter height
    p = ex.flat(c.start_time_s).position_m
    expected = np.array([*entry, 0.0]) - np.array([20.0, 10.0, 0.0]) + centre
    assert p == pytest.approx(expected, abs=1e-6)
    assert_continuous(ex)


# --- land, RTL, takeoff, waypoints -------------------------------------------------------

def test_land_ends_on_the_ground_at_home_height():
    # GIVEN home 0.3 m above the origin and a mission ending with LAND "here"
    home = (1.0, -2.0, 0.3)
    items = [takeoff(0, 4.0), waypoint(1, 11.0, -2.0, 4.0), land(2)]
    ex = run(items, home=home)
    w = ex.schedule
    # THEN the takeoff goes to 4 m above home, and "landing" is set from the descent on
    assert ex.trajectory.flat(w[0].end_s).position_m[2] == pytest.approx(4.3, abs=1e-6)
    ex.flat(w[2].start_s - 0.01)
    assert not ex.landing and ex.ends_on_ground
    ex.flat(w[2].start_s + 0.01)
    assert ex.landing and not ex.finished
    # AND the reference ends at rest at the waypoint's x, y, at home height
    end = ex.flat(ex.end_time_s)
    x, y, _ = enu(items[1], home)
    assert end.position_m == pytest.approx([x, y, 0.3], abs=1e-9) and end.is_at_rest()
    assert ex.landing and ex.finished
    assert_continuous(ex)


def test_land_at_a_given_point_flies_there_at_height_first():
    items = [takeoff(0, 5.0), land(1, 0.0, 15.0)]
    ex = run(items)
    x, y, _ = enu(items[1])
    times, flats = sample(ex)
    above = [f for t, f in zip(times, flats) if ex.schedule[1].start_s <= t
             and f.position_m[1] < y - 1e-6]
    assert len(above) > 50
    assert all(f.position_m[2] == pytest.approx(5.0, abs=1e-4) for f in above)
    assert ex.flat(ex.end_time_s).position_m == pytest.approx([x, y, 0.0], abs=1e-9)


def test_rtl_climbs_to_the_rtl_height_flies_home_and_lands():
    # GIVEN a waypoint 20 m north at 3 m (below the 10 m RTL height), then RTL
    home = (0.5, 0.5, 0.0)
    items = [takeoff(0, 3.0), waypoint(1, 0.5, 20.0, 3.0), rtl(2)]
    ex = run(items, home=home)
    times, flats = sample(ex)
    rtl_start = ex.schedule[2].start_s
    during = [f for t, f in zip(times, flats) if t >= rtl_start]
    # THEN it first climbs straight up to 10 m above home ...
    top = next(i for i, f in enumerate(during) if f.position_m[2] >= 10.0 - 1e-9)
    assert top > 20
    for f in during[:top]:
        assert f.position_m[:2] == pytest.approx(enu(items[1], home)[:2], abs=1e-9)
    # ... flies home at that height, and lands there
    assert max(f.position_m[2] for f in during) == pytest.approx(10.0, abs=1e-9)
    end = ex.flat(ex.end_time_s)
    assert end.position_m == pytest.approx([0.5, 0.5, 0.0], abs=1e-6) and end.is_at_rest()
    assert ex.landing and ex.finished
    assert_continuous(ex)


def test_rtl_from_above_the_rtl_height_does_not_climb():
    ex = run([takeoff(0, 15.0), rtl(1)])
    times, flats = sample(ex)
    assert max(f.position_m[2] for f in flats) == pytest.approx(15.0, abs=1e-9)


def test_items_after_a_landing_are_not_flown():
    ex = run([takeoff(0, 3.0), land(1), takeoff(2, 5.0)])
    assert [w.seq for w in ex.schedule] == [0, 1]
    assert ex.flat(ex.end_time_s + 10).position_m[2] == pytest.approx(0.0, abs=1e-9)


def test_waypoint_hold_time_and_speed_changes():
    # GIVEN a 30 m line at the default 5 m/s, a 2 m/s line, hold 3 s, then -2 (default)
    # (a 5 m/s line needs ~47 m to reach its speed within 1 m/s^2 and 2 m/s^3)
    items = [takeoff(0, 2.0), waypoint(1, 60.0, 0.0, 2.0), speed(2, 2.0),
             waypoint(3, 60.0, 30.0, 2.0, param1=3.0), speed(4, -1.0),
             waypoint(5, 0.0, 30.0, 2.0), speed(6, -2.0), waypoint(7, 0.0, -30.0, 2.0)]
    ex = run(items)
    w = {s.seq: s for s in ex.schedule}

    def peak(seq_from, seq_to):
        ts = np.arange(w[seq_from].start_s, w[seq_to].reached_s, 0.05)
        return max(float(np.linalg.norm(ex.trajectory.flat(t).velocity_m_s)) for t in ts)

    assert peak(1, 1) == pytest.approx(5.0, rel=1e-3)
    assert peak(3, 3) == pytest.approx(2.0, rel=1e-3)
    assert peak(5, 5) == pytest.approx(2.0, rel=1e-3)      # -1: no change
    assert peak(7, 7) == pytest.approx(5.0, rel=1e-3)      # -2: back to the default
    # AND item 3 is reached on arrival, then held for 3 s before item 4
    assert w[3].end_s - w[3].reached_s == pytest.approx(3.0, abs=1e-9)
    assert ex.trajectory.flat(w[3].reached_s + 1.5).position_m == pytest.approx(
        enu(items[3]), abs=1e-9)
    assert_continuous(ex)


def test_climb_and_descent_speed_types_set_takeoff_and_land_rates():
    ex = run([speed(0, 2.0, kind=2), speed(1, 0.25, kind=3), takeoff(2, 10.0), land(3)])
    w = {s.seq: s for s in ex.schedule}
    vz = [ex.trajectory.flat(t).velocity_m_s[2] for t in np.arange(0, ex.end_time_s, 0.05)]
    assert max(vz) == pytest.approx(2.0, rel=1e-3) and min(vz) == pytest.approx(-0.25, rel=1e-3)
    assert w[2].reached_s < w[3].start_s + 1e-9


def test_local_ned_items_are_north_east_down_from_the_origin():
    wp = MissionItem(1, NED, M.MAV_CMD_NAV_WAYPOINT, x=10.0, y=5.0, z=-3.0)
    ex = run([takeoff(0, 3.0), wp])
    assert ex.flat(ex.end_time_s).position_m == pytest.approx([5.0, 10.0, 3.0], abs=1e-6)


def test_amsl_altitudes_are_not_relative_to_home():
    home = (0.0, 0.0, 2.0)
    wp = item(1, M.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, ORIGIN[2] + 6.0, frame=M.MAV_FRAME_GLOBAL)
    ex = run([takeoff(0, 3.0), wp], home=home)
    assert ex.flat(ex.end_time_s).position_m[2] == pytest.approx(6.0, abs=1e-6)


def test_takeoff_to_a_given_position_climbs_then_flies_there():
    it = item(0, M.MAV_CMD_NAV_TAKEOFF, 8.0, 0.0, 4.0)
    ex = run([it])
    w = ex.schedule[0]
    mid_climb = ex.trajectory.flat(2.0).position_m
    assert mid_climb[:2] == pytest.approx([0.0, 0.0], abs=1e-9) and 0.5 < mid_climb[2] < 4.0
    assert ex.flat(w.end_s).position_m == pytest.approx(enu(it), abs=1e-9)
    assert enu(it) == pytest.approx([8.0, 0.0, 4.0], abs=1e-2)


# --- starting, restarting, refusing ------------------------------------------------------

def test_starting_at_a_later_item_applies_earlier_speed_changes():
    # GIVEN the reference hovering at the circle's centre, the mission started at the loiter
    items = uploaded_circle_items()
    ex = run(items, start=FlatOutput.at_rest((0.0, 0.0, 5.0)), seq=2)
    # THEN the circle is flown at the DO_CHANGE_SPEED speed set before it (pi m/s)
    assert ex.schedule[0].seq == 2
    assert ex.circles[0].speed_m_s == pytest.approx(math.pi, rel=1e-6)


def test_a_moving_start_is_braked_smoothly():
    start = FlatOutput(np.array([0.0, 0.0, 5.0]), np.array([3.0, 0.0, 0.0]), np.zeros(3),
                       np.zeros(3))
    it = waypoint(0, 0.0, 20.0, 5.0)
    ex = run([it], start=start)
    first = ex.flat(0.0)
    assert first.velocity_m_s == pytest.approx([3.0, 0.0, 0.0])
    assert_continuous(ex)
    assert ex.flat(ex.end_time_s).position_m == pytest.approx(enu(it), abs=1e-9)


def test_an_empty_mission_holds_where_it_is():
    ex = run([], start=FlatOutput.at_rest((1.0, 2.0, 3.0)))
    assert ex.finished is False
    ex.flat(0.0)
    assert ex.finished and ex.current_seq == 0 and ex.pop_reached() == []
    assert ex.flat(5.0).position_m == pytest.approx([1.0, 2.0, 3.0])


def test_invalid_items_are_refused_and_start_needs_a_known_seq():
    bad = MissionItem(0, REL, M.MAV_CMD_NAV_LOITER_TURNS, param1=1.0, param3=0.0, z=3.0)
    with pytest.raises(ValueError, match="INVALID_PARAM3"):
        MissionExecutor([bad], ORIGIN, (0, 0, 0))
    ex = MissionExecutor([takeoff(0, 2.0)], ORIGIN, (0, 0, 0))
    with pytest.raises(RuntimeError):
        ex.flat(0.0)
    with pytest.raises(ValueError):
        ex.start(0.0, FlatOutput.at_rest((0, 0, 0)), seq=7)
