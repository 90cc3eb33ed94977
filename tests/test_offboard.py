"""Offboard: SET_POSITION_TARGET_LOCAL_NED parsing (MAVSDK's masks), and the smooth reference."""
import math

import numpy as np
import pytest

from autopilot.control.trajectory import (DEFAULT_ACCEL_M_S2, DEFAULT_JERK_M_S3,
                                          DEFAULT_YAW_RATE_RAD_S, FlatOutput)
from autopilot.links.mavlink import encoder, mavlink
from autopilot.offboard import (DEFAULT_CLIMB_RATE_M_S, DEFAULT_DESCENT_RATE_M_S,
                                DEFAULT_HORIZONTAL_SPEED_M_S, DEFAULT_YAW_ACCEL_RAD_S2,
                                MAVSDK_POSITION_MASK, MAVSDK_POSITION_VELOCITY_MASK,
                                MAVSDK_VELOCITY_MASK, OffboardReference, OffboardSetpoint,
                                Refusal, parse_position_target)

M = mavlink
NAN = float("nan")
TOL = 1e-9
VH, VUP, VDOWN = DEFAULT_HORIZONTAL_SPEED_M_S, DEFAULT_CLIMB_RATE_M_S, DEFAULT_DESCENT_RATE_M_S
AMAX, JMAX = DEFAULT_ACCEL_M_S2, DEFAULT_JERK_M_S3

# MAVSDK's offboard_impl.cpp, bit by bit (set = ignore):
#   send_position_ned:          IGNORE_VX|VY|VZ|AX|AY|AZ|YAW_RATE
#   send_velocity_ned:          IGNORE_X|Y|Z|AX|AY|AZ|YAW_RATE
#   send_position_velocity_ned: IGNORE_AX|AY|AZ|YAW_RATE
#   send_acceleration_ned:      IGNORE_X|Y|Z|VX|VY|VZ|YAW|YAW_RATE
MAVSDK_ACCEL_MASK = 0x0C3F


def message(mask, frame=M.MAV_FRAME_LOCAL_NED, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0,
            afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=0.0):
    """A SET_POSITION_TARGET_LOCAL_NED as it arrives: packed and decoded (float32 fields)."""
    enc = encoder(245, 190)
    msg = M.MAVLink_set_position_target_local_ned_message(
        1234, 1, 1, frame, mask, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate)
    return enc.decode(bytearray(msg.pack(enc)))


def setpoint(position=None, velocity=None, yaw=None, yaw_rate=None, t=0.0):
    return OffboardSetpoint(t, position, velocity, yaw, yaw_rate, 0, M.MAV_FRAME_LOCAL_NED)


# -- parsing -----------------------------------------------------------------------------

def test_mavsdk_masks_are_the_ones_mavsdk_sends():
    assert MAVSDK_POSITION_MASK == 0x09F8 == 2552
    assert MAVSDK_VELOCITY_MASK == 0x09C7 == 2503
    assert MAVSDK_POSITION_VELOCITY_MASK == 0x09C0 == 2496
    ignore = {name: getattr(M, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE")
              for name in ("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW", "YAW_RATE")}
    accel = ignore["AX"] | ignore["AY"] | ignore["AZ"]
    assert MAVSDK_POSITION_MASK == ignore["VX"] | ignore["VY"] | ignore["VZ"] | accel \
        | ignore["YAW_RATE"]
    assert MAVSDK_VELOCITY_MASK == ignore["X"] | ignore["Y"] | ignore["Z"] | accel \
        | ignore["YAW_RATE"]
    assert MAVSDK_POSITION_VELOCITY_MASK == accel | ignore["YAW_RATE"]


def test_mavsdk_set_position_ned():
    # north 10, east 2, down -3 (3 m up), yaw 0 (facing north)
    sp = parse_position_target(message(MAVSDK_POSITION_MASK, x=10.0, y=2.0, z=-3.0,
                                       yaw=0.0, vx=7.0, yaw_rate=9.0), 12.5)
    assert isinstance(sp, OffboardSetpoint)
    assert sp.kind == "position"
    assert sp.position_m == pytest.approx((2.0, 10.0, 3.0))   # ENU: north is +y, up is +z
    assert sp.velocity_m_s is None                              # ignored, whatever vx says
    assert sp.yaw_rad == pytest.approx(math.pi / 2)             # north = ENU pi/2
    assert sp.yaw_rate_rad_s is None
    assert sp.time_s == 12.5
    assert (sp.type_mask, sp.coordinate_frame) == (2552, M.MAV_FRAME_LOCAL_NED)


def test_mavsdk_set_velocity_ned():
    # 1 m/s north, 2 m/s east, climbing 0.5 m/s; facing east (NED yaw +90 deg)
    sp = parse_position_target(message(MAVSDK_VELOCITY_MASK, vx=1.0, vy=2.0, vz=-0.5,
                                       yaw=math.pi / 2, x=NAN), 3.0)
    assert isinstance(sp, OffboardSetpoint)
    assert sp.kind == "velocity"
    assert sp.position_m is None
    assert sp.velocity_m_s == pytest.approx((2.0, 1.0, 0.5))
    assert sp.yaw_rad == pytest.approx(0.0, abs=1e-7)            # east = ENU 0
    assert sp.yaw_rate_rad_s is None


def test_mavsdk_set_position_velocity_ned():
    sp = parse_position_target(message(MAVSDK_POSITION_VELOCITY_MASK, x=-4.0, y=1.0, z=-2.0,
                                       vx=0.0, vy=-1.5, vz=0.25, yaw=math.pi), 0.0)
    assert isinstance(sp, OffboardSetpoint)
    assert sp.kind == "position_velocity"
    assert sp.position_m == pytest.approx((1.0, -4.0, 2.0))
    assert sp.velocity_m_s == pytest.approx((-1.5, 0.0, -0.25))
    assert abs(sp.yaw_rad) == pytest.approx(math.pi / 2)        # south = ENU -pi/2
    assert sp.yaw_rad == pytest.approx(-math.pi / 2)


def test_yaw_ignored_and_yaw_rate():
    yaw_bit, rate_bit = M.POSITION_TARGET_TYPEMASK_YAW_IGNORE, \
        M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    sp = parse_position_target(message(MAVSDK_POSITION_MASK | yaw_bit, yaw=NAN), 0.0)
    assert isinstance(sp, OffboardSetpoint) and sp.yaw_rad is None and sp.yaw_rate_rad_s is None
    # yaw ignored, yaw rate used: NED's +0.3 rad/s (clockwise seen from above) is ENU -0.3
    sp = parse_position_target(
        message((MAVSDK_VELOCITY_MASK | yaw_bit) & ~rate_bit, yaw_rate=0.3), 0.0)
    assert sp.yaw_rad is None and sp.yaw_rate_rad_s == pytest.approx(-0.3)
    # both used: yaw with a rate feedforward
    sp = parse_position_target(message(MAVSDK_POSITION_MASK & ~rate_bit, yaw=0.0,
                                       yaw_rate=-0.2), 0.0)
    assert sp.yaw_rad == pytest.approx(math.pi / 2) and sp.yaw_rate_rad_s == pytest.approx(0.2)


@pytest.mark.parametrize("frame, words", [
    (M.MAV_FRAME_LOCAL_OFFSET_NED, "LOCAL_OFFSET_NED"),
    (M.MAV_FRAME_BODY_NED, "BODY_NED"),
    (M.MAV_FRAME_BODY_OFFSET_NED, "BODY_OFFSET_NED"),
    (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, "coordinate_frame 3"),
    (M.MAV_FRAME_LOCAL_FRD, "coordinate_frame 20"),
])
def test_other_frames_refused(frame, words):
    r = parse_position_target(message(MAVSDK_POSITION_MASK, frame=frame), 0.0)
    assert isinstance(r, Refusal)
    assert words in r.reason and "MAV_FRAME_LOCAL_NED" in r.reason
    assert (r.type_mask, r.coordinate_frame) == (MAVSDK_POSITION_MASK, frame)


@pytest.mark.parametrize("mask, words", [
    (MAVSDK_ACCEL_MASK, "acceleration"),                         # MAVSDK set_acceleration_ned
    (MAVSDK_ACCEL_MASK | M.POSITION_TARGET_TYPEMASK_FORCE_SET, "force"),
    (0, "acceleration"),                                         # everything used
    (MAVSDK_POSITION_VELOCITY_MASK & ~M.POSITION_TARGET_TYPEMASK_AZ_IGNORE, "acceleration"),
    # PX4-style altitude from z with horizontal velocity: mixed groups
    (M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
     | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | 0x1C0 | 0x800, "only some of x, y, z"),
    (MAVSDK_POSITION_MASK & ~M.POSITION_TARGET_TYPEMASK_VX_IGNORE, "only some of vx, vy, vz"),
    (0x07 | 0x38 | 0x1C0 | 0x800, "neither"),                     # yaw only
    (MAVSDK_POSITION_MASK | 0x1000, "unknown bits 0x1000"),       # PX4's old takeoff bit
])
def test_unsupported_masks_refused(mask, words):
    r = parse_position_target(message(mask), 0.0)
    assert isinstance(r, Refusal), mask
    assert words in r.reason


def test_nan_in_a_used_field_refused_and_ignored_fields_free():
    r = parse_position_target(message(MAVSDK_POSITION_MASK, x=1.0, y=NAN), 0.0)
    assert isinstance(r, Refusal) and "y" in r.reason and "not finite" in r.reason
    r = parse_position_target(message(MAVSDK_VELOCITY_MASK, vz=float("inf")), 0.0)
    assert isinstance(r, Refusal) and "vz" in r.reason
    r = parse_position_target(message(MAVSDK_POSITION_MASK, yaw=NAN), 0.0)
    assert isinstance(r, Refusal) and "yaw" in r.reason
    ok = parse_position_target(message(MAVSDK_POSITION_MASK, vx=NAN, vy=NAN, afx=NAN,
                                       yaw_rate=NAN), 0.0)
    assert isinstance(ok, OffboardSetpoint)


# -- the reference: helpers ----------------------------------------------------------------

def sample(ref, t_end, dt=0.001, t_start=0.0, events=()):
    """Sample ref.flat every dt from t_start to t_end; events: (time, setpoint) to set."""
    events = sorted(events, key=lambda e: e[0])
    out = []
    n = int(round((t_end - t_start) / dt))
    for i in range(n + 1):
        t = t_start + i * dt
        while events and events[0][0] <= t + 1e-12:
            ref.set(events[0][1], events[0][0])
            events.pop(0)
        out.append(ref.flat(t))
    ts = t_start + dt * np.arange(n + 1)
    return (ts, np.array([f.position_m for f in out]), np.array([f.velocity_m_s for f in out]),
            np.array([f.acceleration_m_s2 for f in out]), np.array([f.jerk_m_s3 for f in out]),
            np.array([f.yaw_rad for f in out]), np.array([f.yaw_rate_rad_s for f in out]))


def assert_within_limits(V, A, J, vh=VH, vup=VUP, vdown=VDOWN, amax=AMAX, jmax=JMAX):
    assert np.hypot(V[:, 0], V[:, 1]).max() <= vh + 1e-6
    assert V[:, 2].max() <= vup + 1e-6 and V[:, 2].min() >= -vdown - 1e-6
    assert np.hypot(A[:, 0], A[:, 1]).max() <= amax + TOL
    assert np.abs(A[:, 2]).max() <= amax + TOL
    assert np.hypot(J[:, 0], J[:, 1]).max() <= jmax + TOL
    assert np.abs(J[:, 2]).max() <= jmax + TOL


def assert_continuous(dt, P, V, A, vmax=math.hypot(VH, VUP), amax=AMAX * math.sqrt(2),
                      jmax=JMAX * math.sqrt(2)):
    """Consecutive samples differ by at most (bound of the derivative) * dt."""
    assert np.linalg.norm(np.diff(P, axis=0), axis=1).max() <= vmax * dt * (1 + 1e-6)
    assert np.linalg.norm(np.diff(V, axis=0), axis=1).max() <= amax * dt * (1 + 1e-6)
    assert np.linalg.norm(np.diff(A, axis=0), axis=1).max() <= jmax * dt * (1 + 1e-6)


# -- the reference ---------------------------------------------------------------------

def test_first_output_is_the_start_exactly():
    start = FlatOutput(np.array([1.0, 2.0, 3.0]), np.array([0.5, -0.2, 0.1]),
                       np.array([0.1, 0.0, -0.05]), np.array([0.01, 0.02, 0.0]), 0.7, 0.05)
    ref = OffboardReference(start, 17.0)
    ref.set(setpoint(position=(10.0, 0.0, 3.0)), 17.0)
    first = ref.flat(17.0)
    for name in ("position_m", "velocity_m_s", "acceleration_m_s2", "jerk_m_s3"):
        assert np.array_equal(getattr(first, name), getattr(start, name)), name
    assert (first.yaw_rad, first.yaw_rate_rad_s) == (0.7, 0.05)
    nxt = ref.flat(17.001)   # and it moves on from there without a jump
    assert np.linalg.norm(nxt.position_m - start.position_m) < 1e-3
    assert np.linalg.norm(nxt.velocity_m_s - start.velocity_m_s) < 2e-3
    assert np.linalg.norm(nxt.acceleration_m_s2 - start.acceleration_m_s2) < 5e-3


def test_position_setpoint_10_m_from_rest():
    start = FlatOutput.at_rest((0.0, 0.0, 5.0), yaw_rad=0.3)
    ref = OffboardReference(start, 0.0)
    ref.set(setpoint(position=(10.0, 0.0, 5.0)), 0.0)
    ts, P, V, A, J, yaw, _ = sample(ref, 25.0)
    assert np.array_equal(P[0], start.position_m)
    assert_within_limits(V, A, J)
    assert_continuous(0.001, P, V, A)
    assert P[:, 0].max() <= 10.0 + 1e-3           # no overshoot
    assert np.abs(P[:, 1:] - [0.0, 5.0]).max() < 1e-12 and np.all(yaw == 0.3)
    err = np.linalg.norm(P - [10.0, 0.0, 5.0], axis=1)
    arrived = ts[np.argmax(err < 0.01)]
    assert arrived < 13.0                          # measured 11.75 s
    after = ts >= arrived
    assert err[after].max() < 0.01                 # and stays: at rest there
    assert np.linalg.norm(V[ts >= 15.0], axis=1).max() < 5e-3
    assert err[-1] < 1e-4 and np.linalg.norm(V[-1]) < 1e-4 and np.linalg.norm(A[-1]) < 1e-4
    # the speed, acceleration and jerk limits are used, not just respected
    assert np.abs(A[:, 0]).max() > 0.99 * AMAX and np.abs(J[:, 0]).max() > 0.99 * JMAX


@pytest.mark.parametrize("target", [(7.0, -7.0, 5.0), (0.0, 0.0, 12.0), (0.0, 0.0, 0.5),
                                    (0.2, 0.1, 5.1), (60.0, 0.0, 5.0), (-3.0, 4.0, 2.0)])
def test_position_setpoints_do_not_overshoot(target):
    start = FlatOutput.at_rest((0.0, 0.0, 5.0))
    ref = OffboardReference(start, 0.0)
    ref.set(setpoint(position=target), 0.0)
    ts, P, V, A, J, _, _ = sample(ref, 40.0, dt=0.004)
    assert_within_limits(V, A, J)
    delta = np.array(target) - start.position_m
    horizontal = np.hypot(delta[0], delta[1])
    if horizontal > 0:
        along = (P[:, :2] - start.position_m[:2]) @ (delta[:2] / horizontal)
        assert along.max() <= horizontal + 1e-3
    if delta[2] != 0:
        assert ((P[:, 2] - start.position_m[2]) * np.sign(delta[2])).max() <= abs(delta[2]) + 1e-3
    if np.linalg.norm(delta) > 20:   # long enough to cruise at the limit
        assert np.hypot(V[:, 0], V[:, 1]).max() > VH - 1e-3
    assert np.linalg.norm(P[-1] - target) < 0.01


def test_velocity_setpoint_reached_and_held():
    start = FlatOutput.at_rest((0.0, 0.0, 5.0))
    ref = OffboardReference(start, 0.0)
    ref.set(setpoint(velocity=(2.0, -1.0, 0.8)), 0.0)
    ts, P, V, A, J, _, _ = sample(ref, 15.0)
    assert_within_limits(V, A, J)
    assert_continuous(0.001, P, V, A)
    err = np.linalg.norm(V - [2.0, -1.0, 0.8], axis=1)
    reached = ts[np.argmax(err < 1e-3)]
    assert reached < 6.0
    assert err[ts >= reached].max() < 1e-3
    # the position integrates the velocity
    k = np.searchsorted(ts, 10.0)
    assert P[-1] - P[k] == pytest.approx(np.array([2.0, -1.0, 0.8]) * 5.0, abs=5e-3)


def test_velocity_setpoint_above_the_limits_is_flown_at_the_limits():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0)), 0.0)
    ref.set(setpoint(velocity=(6.0, 8.0, 3.0)), 0.0)
    ts, P, V, A, J, _, _ = sample(ref, 15.0, dt=0.004)
    assert_within_limits(V, A, J)
    assert V[-1] == pytest.approx([3.0, 4.0, VUP], abs=1e-6)   # direction kept, norm 5
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 50.0)), 0.0)
    ref.set(setpoint(velocity=(0.0, 0.0, -3.0)), 0.0)
    _, _, V, _, _, _, _ = sample(ref, 10.0, dt=0.004)
    assert V[:, 2].min() >= -VDOWN - 1e-6 and V[-1, 2] == pytest.approx(-VDOWN)


def test_custom_limits_are_respected():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0)), 0.0, 2.0, 0.4, 0.3,
                            max_accel_m_s2=0.5, max_jerk_m_s3=0.8)
    ref.set(setpoint(position=(30.0, 10.0, 9.0)), 0.0)
    _, P, V, A, J, _, _ = sample(ref, 60.0, dt=0.004)
    assert_within_limits(V, A, J, vh=2.0, vup=0.4, vdown=0.3, amax=0.5, jmax=0.8)
    assert np.hypot(V[:, 0], V[:, 1]).max() > 2.0 - 1e-6
    assert np.linalg.norm(P[-1] - (30.0, 10.0, 9.0)) < 0.01


def test_switching_setpoints_mid_flight_is_continuous():
    start = FlatOutput.at_rest((0.0, 0.0, 5.0))
    ref = OffboardReference(start, 0.0)
    events = [
        (0.0, setpoint(position=(10.0, 0.0, 5.0), yaw=1.0)),
        (3.0, setpoint(position=(-5.0, 8.0, 8.0), yaw=-2.5, t=3.0)),      # reverse mid-run
        (6.5, setpoint(velocity=(-4.0, -3.0, -0.5), t=6.5)),
        (9.0, setpoint(position=(0.0, 0.0, 5.0), velocity=(1.0, 0.5, 0.0), t=9.0)),
        (12.0, setpoint(velocity=(0.0, 0.0, 0.0), yaw_rate=0.5, t=12.0)),
        (14.0, setpoint(position=(3.0, 3.0, 3.0), t=14.0)),
    ]
    dt = 0.001
    ts, P, V, A, J, yaw, rate = sample(ref, 30.0, dt=dt, events=events)
    assert_within_limits(V, A, J)
    assert_continuous(dt, P, V, A)
    assert np.abs(np.diff(yaw)).max() <= DEFAULT_YAW_RATE_RAD_S * dt * (1 + 1e-6)
    assert np.abs(np.diff(rate)).max() <= DEFAULT_YAW_ACCEL_RAD_S2 * dt * (1 + 1e-6)
    assert np.abs(rate).max() <= DEFAULT_YAW_RATE_RAD_S + TOL
    assert np.linalg.norm(P[-1] - (3.0, 3.0, 3.0)) < 0.01


def test_position_velocity_tracks_the_moving_point():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0)), 0.0)
    v = np.array([1.5, -0.5, 0.2])
    # streamed at 20 Hz as MAVSDK does, each message the point's position at its time
    events = [(t, setpoint(position=tuple(np.array([2.0, 1.0, 5.0]) + v * t),
                           velocity=tuple(v), t=t)) for t in np.arange(0.0, 20.0, 0.05)]
    ts, P, V, A, J, _, _ = sample(ref, 20.0, dt=0.004, events=events)
    assert_within_limits(V, A, J)
    late = ts >= 15.0
    point = np.array([2.0, 1.0, 5.0]) + np.outer(ts[late], v)
    assert np.linalg.norm(P[late] - point, axis=1).max() < 0.01
    assert np.linalg.norm(V[late] - v, axis=1).max() < 1e-3


def test_yaw_turns_the_short_way_within_limits_and_holds_without_setpoint_yaw():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0), yaw_rad=3.0), 0.0)
    ref.set(setpoint(position=(0.0, 0.0, 5.0), yaw=-3.0), 0.0)      # 0.283 rad the short way
    ts, _, _, _, _, yaw, rate = sample(ref, 10.0)
    assert yaw.max() <= 3.0 + (2 * math.pi - 6.0) + 1e-4 and yaw.min() >= 3.0 - 1e-12
    assert math.cos(yaw[-1] + 3.0) == pytest.approx(1.0, abs=1e-8)
    assert np.abs(rate).max() <= DEFAULT_YAW_RATE_RAD_S + TOL
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0), yaw_rad=0.0), 0.0)
    ref.set(setpoint(position=(0.0, 0.0, 5.0), yaw=math.pi * 0.9), 0.0)
    ts, _, _, _, _, yaw, rate = sample(ref, 15.0)
    assert yaw.max() <= math.pi * 0.9 + 1e-3                      # no overshoot
    assert rate.max() == pytest.approx(DEFAULT_YAW_RATE_RAD_S)    # the rate limit is used
    assert yaw[-1] == pytest.approx(math.pi * 0.9, abs=1e-3)
    # a velocity setpoint without yaw keeps the heading
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0), yaw_rad=1.2), 0.0)
    ref.set(setpoint(velocity=(1.0, 0.0, 0.0)), 0.0)
    _, _, _, _, _, yaw, _ = sample(ref, 5.0, dt=0.01)
    assert np.all(yaw == 1.2)


def test_yaw_rate_setpoint_turns_at_that_rate():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0), yaw_rad=0.0), 0.0)
    ref.set(setpoint(velocity=(0.0, 0.0, 0.0), yaw_rate=-0.4), 0.0)
    ts, _, _, _, _, yaw, rate = sample(ref, 5.0)
    assert rate[ts >= 1.0] == pytest.approx(-0.4)
    assert np.all(np.diff(yaw) <= 0.0)


def test_floor_stops_a_descent_without_going_below():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 3.0)), 0.0, floor_z_m=0.2)
    ref.set(setpoint(velocity=(0.5, 0.0, -2.0)), 0.0)
    ts, P, V, A, J, _, _ = sample(ref, 20.0, dt=0.002)
    assert_within_limits(V, A, J)
    assert_continuous(0.002, P, V, A)
    assert P[:, 2].min() >= 0.2 - 1e-4
    assert P[-1, 2] == pytest.approx(0.2, abs=2e-3) and abs(V[-1, 2]) < 1e-3
    assert V[-1, 0] == pytest.approx(0.5)          # horizontally it flies on
    assert ref.peek(30.0).position_m[2] == 0.2
    ref.set(setpoint(position=(0.0, 0.0, -5.0), t=20.0), 20.0)   # below the floor: raised
    _, P, _, _, _, _, _ = sample(ref, 40.0, dt=0.01, t_start=20.0)
    assert P[:, 2].min() >= 0.2 - 1e-4 and ref.peek(40.0).position_m[2] == 0.2


def test_without_a_setpoint_a_moving_start_brakes_to_rest():
    start = FlatOutput(np.array([0.0, 0.0, 5.0]), np.array([3.0, 0.0, -0.4]),
                       np.array([0.5, 0.0, 0.0]), np.zeros(3), 0.0, 0.2)
    ref = OffboardReference(start, 4.0)
    ts, P, V, A, J, yaw, rate = sample(ref, 20.0, t_start=4.0)
    assert_continuous(0.001, P, V, A)
    assert np.abs(A[:, 2]).max() <= AMAX + TOL and np.abs(J).max() <= JMAX + TOL
    assert np.linalg.norm(V[-1]) < 1e-4 and abs(rate[-1]) < 1e-12
    # no setpoint: peek says "here, at rest"
    assert ref.peek(30.0).position_m == pytest.approx(P[-1], abs=1e-9)
    assert not ref.peek(30.0).velocity_m_s.any()


def test_deterministic_and_independent_of_how_often_it_is_asked():
    def run(dt, peeks=False):
        ref = OffboardReference(FlatOutput.at_rest((1.0, 2.0, 3.0), yaw_rad=0.5), 10.0)
        events = [(10.0, setpoint(position=(8.0, -3.0, 6.0), yaw=2.0, t=10.0)),
                  (13.0, setpoint(velocity=(-1.0, 2.0, 0.3), t=13.0)),
                  (15.0, setpoint(position=(0.0, 0.0, 4.0), velocity=(0.5, 0.0, 0.0),
                                  yaw=-1.0, t=15.0))]
        out = {}
        n = int(round(10.0 / dt))
        for i in range(n + 1):
            t = 10.0 + i * dt
            while events and events[0][0] <= t + 1e-12:
                ref.set(events[0][1], events[0][0])
                events.pop(0)
            if peeks:
                ref.peek(t + 0.5)
                ref.peek(t - 3.0)
            f = ref.flat(t)
            out[round(t * 1000)] = (*f.position_m, *f.velocity_m_s, *f.acceleration_m_s2,
                                    f.yaw_rad, f.yaw_rate_rad_s)
        return out
    a, b = run(0.004), run(0.004)
    assert a == b                                     # bit for bit
    assert run(0.004, peeks=True) == a                # peek changes nothing
    fine = run(0.001)                                 # asked 4x as often: same values
    common = [k for k in a if k in fine]
    assert len(common) == len(a)
    diff = max(abs(x - y) for k in common for x, y in zip(a[k], fine[k]))
    assert diff < 1e-9


def test_the_same_time_twice_gives_the_same_output():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0)), 0.0)
    ref.set(setpoint(position=(5.0, 0.0, 5.0)), 0.0)
    for t in (0.004, 0.0062, 1.0):
        f1, f2 = ref.flat(t), ref.flat(t)
        assert np.array_equal(f1.position_m, f2.position_m)
        assert np.array_equal(f1.acceleration_m_s2, f2.acceleration_m_s2)


def test_peek_shows_where_the_setpoint_leads():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 0.0), yaw_rad=0.0), 0.0)
    assert np.array_equal(ref.peek(0.5).position_m, [0.0, 0.0, 0.0])   # no setpoint: here
    ref.set(setpoint(position=(1.0, 2.0, 2.5), yaw=1.0, t=0.0), 0.0)
    p = ref.peek(0.5)
    assert np.array_equal(p.position_m, [1.0, 2.0, 2.5]) and p.is_at_rest() and p.yaw_rad == 1.0
    ref.set(setpoint(velocity=(0.0, 0.0, 0.6), t=0.1), 0.1)
    p = ref.peek(0.5)     # the state is still at t = 0: 0.5 s of climbing at 0.6 m/s
    assert p.position_m == pytest.approx([0.0, 0.0, 0.3]) and p.velocity_m_s[2] == 0.6
    ref.set(setpoint(velocity=(0.0, 0.0, -0.3), t=0.2), 0.2)
    assert ref.peek(0.5).position_m[2] < 0.0      # not about to climb
    ref.set(setpoint(position=(0.0, 0.0, 1.0), velocity=(1.0, 0.0, 0.0), t=0.3), 0.3)
    p = ref.peek(0.5)
    assert p.position_m == pytest.approx([0.2, 0.0, 1.0]) and p.velocity_m_s[0] == 1.0


def test_set_refuses_a_refusal():
    ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 0.0)), 0.0)
    with pytest.raises(TypeError, match="Refusal"):
        ref.set(Refusal("no", 0, 1), 0.0)
    with pytest.raises(ValueError, match="max_accel_m_s2"):
        OffboardReference(FlatOutput.at_rest((0.0, 0.0, 0.0)), 0.0, max_accel_m_s2=0.0)


def test_random_setpoint_streams_stay_within_limits():
    rng = np.random.default_rng(7)
    for trial in range(6):
        ref = OffboardReference(FlatOutput.at_rest((0.0, 0.0, 5.0)), 0.0)
        events, t = [], 0.0
        while t < 40.0:
            kind = rng.integers(3)
            pos = tuple(rng.uniform(-15, 15, 3) + [0, 0, 5])
            vel = tuple(rng.uniform(-6, 6, 3))
            yaw = float(rng.uniform(-4, 4))
            sp = [setpoint(position=pos, yaw=yaw, t=t), setpoint(velocity=vel, t=t),
                  setpoint(position=pos, velocity=tuple(np.array(vel) * 0.3), t=t)][kind]
            events.append((t, sp))
            t += float(rng.uniform(0.05, 4.0))
        ts, P, V, A, J, yaw, rate = sample(ref, 40.0, dt=0.004, events=events)
        assert_within_limits(V, A, J)
        assert_continuous(0.004, P, V, A)
        assert np.abs(rate).max() <= DEFAULT_YAW_RATE_RAD_S + TOL


# -- closed loop: the project's plant, LQR and mixer fly the reference ---------------------

def test_closed_loop_5_m_step_tracks_without_saturating():
    from autopilot.control.config import load_controller
    from autopilot.control.flatness import setpoint_from_flat
    from autopilot.control.law import design_controller
    from autopilot.vehicle.params import load_vehicle
    from experiments.inprocess import fly
    from sitl.dynamics import hover_state

    # GIVEN the project's plant, LQR and mixer hovering at 5 m, and an offboard setpoint
    vehicle, config = load_vehicle(), load_controller()
    controller, _ = design_controller(vehicle, config)
    start = FlatOutput.at_rest((0.0, 0.0, 5.0))
    ref = OffboardReference(start, 0.0)
    ref.set(setpoint(position=(5.0, 0.0, 7.0), yaw=0.5), 0.0)   # 5 m east, 2 m up, turn
    # WHEN it flies the smoothed reference for 15 s
    log = fly(vehicle, controller,
              lambda t: setpoint_from_flat(ref.flat(t), vehicle, time_s=t),
              hover_state((0.0, 0.0, 5.0)), 15.0, control_hz=config.rate_hz)
    t, X, X_ref, _ = log.arrays()
    # Deterministic in-process run (no noise, true state); measured with this test's own
    # flight: worst tracking error 0.713 mm (t = 0.55 s), 0 saturated cycles of 3750,
    # 0.0768 mm from the target at 15 s (the reference itself is 0.075 mm short of it).
    # Headroom rel 0.2.
    # THEN it tracks to the measured error, never saturates, and arrives
    assert log.diverged_at_s is None
    err = np.linalg.norm(X[:, 0:3] - X_ref[:, 0:3], axis=1)
    assert err.max() == pytest.approx(0.000713, rel=0.2)
    assert not any(log.saturated)
    assert np.linalg.norm(X[-1, 0:3] - (5.0, 0.0, 7.0)) == pytest.approx(7.68e-5, rel=0.2)
