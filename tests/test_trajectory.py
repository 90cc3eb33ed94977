"""Reference segments: joins, derivatives, speed limits, the circle and the paper's circle."""
import math

import numpy as np
import pytest

from autopilot.control.trajectory import (CIRCLE_START_TOLERANCE_M, Circle, FlatOutput, Hold,
                                          Land, LineTo, PaperCircle, Takeoff, Trajectory,
                                          paper_circle_reference)

PAPER_SPEED = 2 * math.pi * 10 / 20   # the paper's circle: 10 m radius, 20 s period [m/s]


def sample_times(segment, step=0.05, extra=1.0):
    end = segment.duration_s if math.isfinite(segment.duration_s) else 60.0
    return np.arange(0.0, end + extra, step)


def assert_derivatives_consistent(segment, times, h=1e-4):
    """v, a, j against central differences of p, v, a."""
    for t in times:
        lo, mid, hi = segment.flat(t - h), segment.flat(t), segment.flat(t + h)
        if t - h < 0.0:   # one-sided at the very start: segments clamp t < 0 to 0
            continue
        for low, high, value, name in (
                (lo.position_m, hi.position_m, mid.velocity_m_s, "velocity"),
                (lo.velocity_m_s, hi.velocity_m_s, mid.acceleration_m_s2, "acceleration"),
                (lo.acceleration_m_s2, hi.acceleration_m_s2, mid.jerk_m_s3, "jerk")):
            numeric = (high - low) / (2 * h)
            assert value == pytest.approx(numeric, abs=2e-5, rel=1e-5), (
                f"{type(segment).__name__} {name} at t={t:.4f}")
        yaw_rate = (hi.yaw_rad - lo.yaw_rad) / (2 * h)
        assert mid.yaw_rate_rad_s == pytest.approx(yaw_rate, abs=2e-6)


def max_speed(segment, times):
    return max(float(np.linalg.norm(segment.flat(t).velocity_m_s)) for t in times)


def mission_chain():
    """Takeoff to 5 m, line to the circle's entry, two turns, line back, land."""
    traj = Trajectory(FlatOutput.at_rest((0.0, 0.0, 0.0)))
    traj.append(Takeoff(traj.next_start(), 5.0, 1.0))
    traj.append(LineTo(traj.next_start(), (0.0, 10.0, 5.0), 2.0))
    traj.append(Circle(traj.next_start(), (0.0, 0.0), 10.0, PAPER_SPEED,
                       climb_rate_m_s=0.001, clockwise=True, turns=2.0, ramp_s=5.0))
    traj.append(LineTo(traj.next_start(), (0.0, 0.0, 5.0), 2.0))
    traj.append(Land(traj.next_start(), 0.5))
    return traj


# --- joins and the whole chain ---------------------------------------------------------

def test_chain_is_continuous_at_every_join():
    # GIVEN takeoff -> line -> circle -> line -> land, each built from the previous end
    traj = mission_chain()
    segments = traj.segments
    assert len(segments) == 5
    for i in range(4):
        # WHEN the end of one segment is compared with the start of the next
        before = segments[i].flat(segments[i].duration_s)
        after = segments[i + 1].flat(0.0)
        # THEN position, velocity and acceleration agree to 1e-9
        assert after.position_m == pytest.approx(before.position_m, abs=1e-9)
        assert after.velocity_m_s == pytest.approx(before.velocity_m_s, abs=1e-9)
        assert after.acceleration_m_s2 == pytest.approx(before.acceleration_m_s2, abs=1e-9)
        # AND the trajectory gives the same a hair either side of the join (absolute time)
        t_join = traj.start_time_of(i + 1)
        left, right = traj.flat(t_join - 1e-9), traj.flat(t_join + 1e-9)
        assert right.position_m == pytest.approx(left.position_m, abs=1e-8)
        assert right.velocity_m_s == pytest.approx(left.velocity_m_s, abs=1e-8)


def test_chain_has_no_step_anywhere_and_bounded_acceleration():
    # GIVEN the mission chain sampled every 1 ms from start to past the end
    traj = mission_chain()
    dt = 1e-3
    times = np.arange(traj.start_time_s - 1.0, traj.end_time_s + 2.0, dt)
    states = [traj.flat(t) for t in times]
    p = np.array([s.position_m for s in states])
    v = np.array([s.velocity_m_s for s in states])
    a = np.array([s.acceleration_m_s2 for s in states])
    j = np.array([s.jerk_m_s3 for s in states])
    # THEN each step changes p, v, a by no more than their derivatives allow
    vmax, amax, jmax = (np.max(np.linalg.norm(x, axis=1)) for x in (v, a, j))
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) <= vmax * dt * 1.001
    assert np.max(np.linalg.norm(np.diff(v, axis=0), axis=1)) <= amax * dt * 1.001
    assert np.max(np.linalg.norm(np.diff(a, axis=0), axis=1)) <= jmax * dt * 1.001
    # AND acceleration and jerk stay modest (the default limits and the circle's v^2/r)
    assert amax < 1.5 and jmax < 3.0
    # AND it ends landed, at rest, back over the take-off point
    assert traj.flat(traj.end_time_s + 100.0).position_m == pytest.approx([0, 0, 0], abs=1e-12)
    assert traj.flat(traj.end_time_s + 100.0).is_at_rest()


def test_every_segment_kind_has_consistent_derivatives():
    # GIVEN each segment kind, from rest and from a moving start
    traj = mission_chain()
    fast = traj.segments[2].flat(12.0)   # mid-circle: moving at pi m/s, turning
    assert np.linalg.norm(fast.velocity_m_s) > 3.0
    segments = list(traj.segments) + [
        LineTo(fast, (3.0, -2.0, 6.0), 1.5),
        Hold(fast),
        Land(fast, 0.7),
        Takeoff(fast, 8.0, 1.0),
        LineTo(FlatOutput.at_rest((1, 2, 3), yaw_rad=0.5), (4, 6, 3), 1.0, yaw_rad=-2.5),
        Circle(FlatOutput.at_rest((12.0, 3.0, 4.0)), (10.0, 3.0), 2.0, 1.0,
               climb_rate_m_s=-0.2, clockwise=False, turns=1.25, ramp_s=2.0),
        PaperCircle(),
    ]
    for segment in segments:
        # WHEN v, a, j are compared with central differences of p, v, a
        # THEN they match everywhere (including across the profile's internal corners)
        assert_derivatives_consistent(segment, sample_times(segment, step=0.0371))


def test_segments_clamp_before_start_and_hold_their_end():
    # GIVEN a finite line
    line = LineTo(FlatOutput.at_rest((0, 0, 1)), (5, 0, 1), 1.0)
    # WHEN asked before its start and long after its end
    before, after = line.flat(-3.0), line.flat(line.duration_s + 50.0)
    # THEN it gives the start and the final state at rest
    assert before.position_m == pytest.approx([0, 0, 1])
    assert after.position_m == pytest.approx([5, 0, 1]) and after.is_at_rest()
    assert line.end().position_m == pytest.approx([5, 0, 1])


# --- LineTo, Takeoff, Land, Hold -------------------------------------------------------

@pytest.mark.parametrize("distance", [0.05, 0.5, 3.0, 40.0])
def test_line_peak_speed_never_exceeds_the_limit_and_arrives_at_rest(distance):
    # GIVEN a line of some length at 2 m/s from rest
    start = FlatOutput.at_rest((1.0, -1.0, 2.0))
    target = np.array([1.0, -1.0, 2.0]) + distance * np.array([0.6, 0.0, 0.8])
    line = LineTo(start, target, 2.0)
    times = np.linspace(0.0, line.duration_s, 4001)
    # WHEN it is flown
    peak = max_speed(line, times)
    # THEN the speed stays within 2 m/s, long lines reach it, and it arrives at rest
    assert peak <= 2.0 + 1e-12
    if distance >= 40.0:
        assert peak == pytest.approx(2.0, abs=1e-9)
    assert line.flat(line.duration_s).position_m == pytest.approx(target, abs=1e-12)
    assert line.end().is_at_rest()
    # AND the path is straight: every point lies on the segment start -> target
    direction = (target - start.position_m) / distance
    for t in times[::100]:
        offset = line.flat(t).position_m - start.position_m
        assert np.linalg.norm(offset - (offset @ direction) * direction) < 1e-12


def test_line_respects_acceleration_and_jerk_limits():
    # GIVEN a long line with accel 0.8 m/s^2 and jerk 1.5 m/s^3
    line = LineTo(FlatOutput.at_rest((0, 0, 5)), (30, 0, 5), 3.0, accel_m_s2=0.8, jerk_m_s3=1.5)
    times = np.linspace(0.0, line.duration_s, 6001)
    acc = max(np.linalg.norm(line.flat(t).acceleration_m_s2) for t in times)
    jerk = max(np.linalg.norm(line.flat(t).jerk_m_s3) for t in times)
    # THEN both stay within their limits and at least one is reached
    assert acc <= 0.8 + 1e-9 and jerk <= 1.5 + 1e-9
    assert acc == pytest.approx(0.8, rel=1e-3) or jerk == pytest.approx(1.5, rel=1e-3)


def test_line_from_a_moving_start_is_continuous_and_bounded():
    # GIVEN a reference moving at the circle's speed (3.1 m/s), re-planned to a point
    traj = mission_chain()
    circle_start = traj.start_time_of(2)
    state = traj.cut(circle_start + 15.0)
    speed0 = float(np.linalg.norm(state.velocity_m_s))
    assert speed0 > 3.0
    # WHEN a 1.5 m/s line to a point follows at once
    traj.append(LineTo(traj.next_start(), (0.0, 0.0, 5.0), 1.5))
    line = traj.segments[-1]
    # THEN the join matches in position, velocity and acceleration
    first = line.flat(0.0)
    assert first.position_m == pytest.approx(state.position_m, abs=1e-12)
    assert first.velocity_m_s == pytest.approx(state.velocity_m_s, abs=1e-12)
    assert first.acceleration_m_s2 == pytest.approx(state.acceleration_m_s2, abs=1e-12)
    # AND the speed never exceeds the larger of the start speed and the line's speed
    assert max_speed(line, np.linspace(0, line.duration_s, 3001)) <= speed0 + 1e-9
    # AND it arrives at rest at the target
    assert line.end().position_m == pytest.approx([0, 0, 5]) and line.end().is_at_rest()


def test_line_turns_yaw_the_short_way_within_its_rate_limit():
    # GIVEN a 1 m line at yaw 170 deg with a target yaw of -170 deg (20 deg the short way)
    start = FlatOutput.at_rest((0, 0, 2), yaw_rad=math.radians(170))
    line = LineTo(start, (1, 0, 2), 1.0, yaw_rad=math.radians(-170), yaw_rate_rad_s=0.2)
    yaws = [line.flat(t) for t in np.linspace(0, line.duration_s, 2001)]
    # THEN yaw increases by 20 deg, never faster than 0.2 rad/s, ending at rest
    assert line.end().yaw_rad == pytest.approx(math.radians(190))
    assert max(abs(f.yaw_rate_rad_s) for f in yaws) <= 0.2 + 1e-12
    assert all(f.yaw_rate_rad_s >= 0.0 for f in yaws)


def test_takeoff_climbs_vertically_to_the_altitude():
    # GIVEN the vehicle at rest on the ground at (3, 4, 0)
    takeoff = Takeoff(FlatOutput.at_rest((3.0, 4.0, 0.0)), 10.0, 1.5)
    times = np.linspace(0, takeoff.duration_s, 2001)
    # THEN x, y never change, the climb stays within 1.5 m/s, and it ends at rest at 10 m
    for t in times[::50]:
        assert takeoff.flat(t).position_m[:2] == pytest.approx([3.0, 4.0], abs=1e-15)
    assert max_speed(takeoff, times) <= 1.5 + 1e-12
    assert takeoff.end().position_m == pytest.approx([3.0, 4.0, 10.0])


def test_land_descends_at_the_rate_and_stops_at_the_ground():
    # GIVEN a hover at 6 m over ground at z = 0.5
    land = Land(FlatOutput.at_rest((2.0, 1.0, 6.0)), 0.8, ground_z_m=0.5)
    times = np.linspace(0, land.duration_s + 20.0, 5001)
    z = np.array([land.flat(t).position_m[2] for t in times])
    vz = np.array([land.flat(t).velocity_m_s[2] for t in times])
    # THEN it reaches the descent rate, never goes below the ground, and stays there at rest
    assert vz.min() == pytest.approx(-0.8, abs=1e-9)
    assert z.min() >= 0.5 - 1e-12
    assert np.all(np.diff(z) <= 1e-15)
    after = land.flat(land.duration_s + 30.0)
    assert after.position_m == pytest.approx([2.0, 1.0, 0.5], abs=1e-12) and after.is_at_rest()


def test_hold_brakes_from_motion_without_coming_back():
    # GIVEN a reference moving East at 3 m/s and accelerating North
    start = FlatOutput(np.array([0.0, 0.0, 5.0]), np.array([3.0, 0.0, 0.0]),
                       np.array([0.0, 0.5, 0.0]), np.zeros(3))
    hold = Hold(start)
    assert math.isinf(hold.duration_s)
    times = np.linspace(0, 10.0, 4001)
    vx = [hold.flat(t).velocity_m_s[0] for t in times]
    # THEN it slows monotonically to rest, within the default 1 m/s^2 along x, and holds
    assert min(vx) >= -1e-12 and np.all(np.diff(vx) <= 1e-12)
    assert max(abs(hold.flat(t).acceleration_m_s2[0]) for t in times) <= 1.0 + 1e-9
    assert hold.flat(9.0).is_at_rest()
    assert hold.flat(9.0).position_m == pytest.approx(hold.flat(1e6).position_m)
    assert hold.end().position_m == pytest.approx(hold.flat(9.0).position_m)


def test_timed_hold_lasts_at_least_its_braking():
    # GIVEN a 0.1 s hold from a 3 m/s start
    start = FlatOutput(np.array([0.0, 0.0, 5.0]), np.array([3.0, 0.0, 0.0]), np.zeros(3),
                       np.zeros(3))
    hold = Hold(start, duration_s=0.1)
    # THEN it lasts as long as the braking takes, so that it ends at rest
    assert hold.duration_s > 1.0
    assert hold.flat(hold.duration_s).is_at_rest()
    # AND at rest, a timed hold lasts exactly its duration
    assert Hold(FlatOutput.at_rest((0, 0, 1)), duration_s=7.0).duration_s == 7.0


# --- Circle ----------------------------------------------------------------------------

def paper_speed_circle(clockwise=True, turns=3.0, start=(0.0, 10.0, 5.0), climb=0.001):
    return Circle(FlatOutput.at_rest(start), (0.0, 0.0), 10.0, PAPER_SPEED,
                  climb_rate_m_s=climb, clockwise=clockwise, turns=turns, ramp_s=5.0)


def test_circle_radius_and_speed_are_exact_after_the_ramp():
    # GIVEN three turns of the paper's circle with a 5 s ramp
    circle = paper_speed_circle()
    times = np.linspace(5.0, circle.duration_s - 5.0, 997)
    # THEN in the constant part the radius is 10 m and the horizontal speed pi m/s, exactly
    for t in times:
        f = circle.flat(t)
        assert math.hypot(f.position_m[0], f.position_m[1]) == pytest.approx(10.0, abs=1e-12)
        assert math.hypot(f.velocity_m_s[0], f.velocity_m_s[1]) == pytest.approx(
            PAPER_SPEED, abs=1e-12)
        assert f.velocity_m_s[2] == pytest.approx(0.001, abs=1e-15)
    # AND in the ramps the speed is below it, starting and ending at rest
    assert circle.flat(0.0).is_at_rest() and circle.end().is_at_rest()
    assert max(math.hypot(*circle.flat(t).velocity_m_s[:2])
               for t in np.linspace(0, 5.0, 501)) <= PAPER_SPEED + 1e-12


@pytest.mark.parametrize("clockwise, sign", [(True, -1.0), (False, 1.0)])
def test_circle_direction(clockwise, sign):
    # GIVEN a circle started at the top (0, 10), North of the centre
    circle = paper_speed_circle(clockwise=clockwise)
    for t in (2.0, 10.0, 33.0):
        f = circle.flat(t)
        # THEN the angular momentum about z is negative when clockwise seen from above
        lz = f.position_m[0] * f.velocity_m_s[1] - f.position_m[1] * f.velocity_m_s[0]
        assert math.copysign(1.0, lz) == sign
    # AND clockwise from the top heads East (like the paper's), counter-clockwise West
    assert math.copysign(1.0, circle.flat(1.0).velocity_m_s[0]) == -sign


def test_circle_laps_start_at_the_entry_point_every_period():
    # GIVEN three turns from (0, 10, 5) at 20 s per lap once up to speed
    circle = paper_speed_circle(turns=3.0)
    laps = circle.lap_start_times_s()
    # THEN there are three laps; after the first they are one period (20 s) apart
    assert len(laps) == 3 and laps[0] == 0.0
    assert laps[2] - laps[1] == pytest.approx(20.0, abs=1e-9)
    # AND the first lap lasts one period plus half the ramp (it starts from rest)
    assert laps[1] == pytest.approx(20.0 + 2.5, abs=1e-9)
    for k, t in enumerate(laps):
        f = circle.flat(t)
        # AND each lap starts over the entry point, k * 20 s of climb higher
        assert f.position_m[:2] == pytest.approx([0.0, 10.0], abs=1e-9)
        assert f.position_m[2] == pytest.approx(5.0 + 0.001 * 20.0 * k, abs=1e-12)
    # AND the whole circle, ramps included, is exactly three turns, ending at rest there
    assert circle.end().position_m == pytest.approx([0.0, 10.0, 5.06], abs=1e-9)
    assert circle.duration_s == pytest.approx(60.0 + 5.0)


def test_circle_partial_and_open_ended_laps():
    # GIVEN 1.5 turns and an endless circle
    partial = paper_speed_circle(turns=1.5)
    endless = paper_speed_circle(turns=math.inf)
    # THEN the partial circle has two laps and ends on the opposite side, at rest
    assert len(partial.lap_start_times_s()) == 2
    assert partial.end().position_m[:2] == pytest.approx([0.0, -10.0], abs=1e-9)
    # AND the endless one never ends but can say when its laps start
    assert math.isinf(endless.duration_s)
    assert endless.lap_start_times_s(4)[3] == pytest.approx(22.5 + 40.0)
    with pytest.raises(ValueError):
        endless.end()
    with pytest.raises(ValueError):
        endless.lap_start_times_s()


def test_circle_too_short_for_its_ramps_slows_down_instead():
    # GIVEN a tenth of a turn with 5 s ramps (too short to reach full speed)
    circle = paper_speed_circle(turns=0.1)
    # THEN it still turns exactly 36 degrees and stays below its speed
    end = circle.end().position_m
    assert math.degrees(math.atan2(end[1], end[0])) == pytest.approx(90.0 - 36.0)
    assert max_speed(circle, np.linspace(0, circle.duration_s, 1001)) < PAPER_SPEED


def test_circle_start_must_be_on_the_circle_and_at_rest():
    # GIVEN starts 2 cm off the circle, and one moving
    with pytest.raises(ValueError, match="not on the 10 m circle"):
        paper_speed_circle(start=(0.0, 10.02, 5.0))
    moving = FlatOutput(np.array([0.0, 10.0, 5.0]), np.array([1.0, 0, 0]), np.zeros(3),
                        np.zeros(3))
    with pytest.raises(ValueError, match="at rest"):
        Circle(moving, (0.0, 0.0), 10.0, PAPER_SPEED)


def test_circle_fades_out_a_small_start_offset_during_the_ramp():
    # GIVEN a start 8 mm outside the circle (within the tolerance)
    assert 0.008 < CIRCLE_START_TOLERANCE_M
    circle = paper_speed_circle(start=(0.0, 10.008, 5.0))
    # THEN it starts exactly there, at rest, and is exactly on the circle after the ramp
    first = circle.flat(0.0)
    assert first.position_m == pytest.approx([0.0, 10.008, 5.0], abs=1e-15)
    assert first.is_at_rest()
    f = circle.flat(5.0 + 1e-9)
    assert math.hypot(f.position_m[0], f.position_m[1]) == pytest.approx(10.0, abs=1e-12)
    assert_derivatives_consistent(circle, np.linspace(0.01, 6.0, 37))


def test_circle_entry_point_is_the_nearest_point():
    circle = paper_speed_circle()
    assert circle.entry_point((3.0, 4.0, 7.0)) == pytest.approx((6.0, 8.0, 7.0))


# --- the paper's circle ----------------------------------------------------------------

@pytest.mark.parametrize("t", [0.0, 1.3, 5.0, 10.0, 17.7, 20.0, 123.4])
def test_paper_circle_matches_the_formula(t):
    # GIVEN the paper's reference
    f = paper_circle_reference().flat(t)
    w = 2 * math.pi / 20
    # THEN position is (10 sin(2 pi t/20), 10 cos(2 pi t/20), 0.001 t) and v, a, j its derivatives
    assert f.position_m == pytest.approx([10 * math.sin(w * t), 10 * math.cos(w * t),
                                          0.001 * t], abs=1e-12)
    assert f.velocity_m_s == pytest.approx([10 * w * math.cos(w * t),
                                            -10 * w * math.sin(w * t), 0.001], abs=1e-12)
    assert f.acceleration_m_s2 == pytest.approx([-10 * w * w * math.sin(w * t),
                                                 -10 * w * w * math.cos(w * t), 0.0], abs=1e-12)
    assert f.yaw_rad == 0.0


def test_paper_circle_starts_north_heading_east_clockwise():
    paper = PaperCircle()
    f = paper.flat(0.0)
    assert f.position_m == pytest.approx([0.0, 10.0, 0.0])
    assert f.velocity_m_s == pytest.approx([math.pi, 0.0, 0.001])
    assert paper.lap_start_time_s(3) == 60.0
    assert math.isinf(paper.duration_s)


# --- Trajectory ------------------------------------------------------------------------

def test_trajectory_refuses_a_segment_that_does_not_start_at_its_end():
    # GIVEN a trajectory at rest at the origin
    traj = Trajectory(FlatOutput.at_rest((0, 0, 0)))
    # WHEN a segment built from elsewhere, or the moving paper circle, is appended
    # THEN it is refused
    with pytest.raises(ValueError, match="next_start"):
        traj.append(LineTo(FlatOutput.at_rest((1, 0, 0)), (2, 0, 0), 1.0))
    with pytest.raises(ValueError, match="next_start"):
        Trajectory(FlatOutput.at_rest((0, 10, 0))).append(PaperCircle())
    # AND the paper circle does chain from its own start state
    paper_traj = Trajectory(PaperCircle().flat(0.0), start_time_s=2.0)
    paper_traj.append(PaperCircle())
    assert paper_traj.flat(7.0).position_m == pytest.approx(PaperCircle().flat(5.0).position_m)


def test_trajectory_after_an_open_ended_segment_must_be_cut():
    # GIVEN a trajectory ending in an endless hold
    traj = Trajectory(FlatOutput.at_rest((0, 0, 3)), start_time_s=10.0)
    traj.append(Hold(traj.next_start()))
    with pytest.raises(ValueError, match="cut"):
        traj.next_start()
    # WHEN it is cut at t = 25 s and a line appended
    traj.cut(25.0)
    t0 = traj.append(LineTo(traj.next_start(), (4, 0, 3), 1.0))
    # THEN the line starts at 25 s and the index follows the time
    assert t0 == 25.0
    assert traj.index_at(24.0) == 0 and traj.index_at(26.0) == 1
    assert traj.flat(1e9).position_m == pytest.approx([4, 0, 3])
    assert traj.flat(0.0).position_m == pytest.approx([0, 0, 3])


def test_trajectory_cut_mid_segment_keeps_the_past():
    # GIVEN the mission chain, cut 3 s into the first line
    traj = mission_chain()
    t_cut = traj.start_time_of(1) + 3.0
    before = traj.flat(t_cut - 1.0)
    state = traj.cut(t_cut)
    # THEN the earlier reference is unchanged, the rest is gone, and the state is moving
    assert len(traj) == 2 and traj.end_time_s == t_cut
    assert traj.flat(t_cut - 1.0).position_m == pytest.approx(before.position_m)
    assert np.linalg.norm(state.velocity_m_s) > 0.1
    assert traj.next_start() is state
