# test_protocol_signs.py - NED/FRD sign conventions at the ground-station boundary, in flight
"""The signs a ground station sees, through the real processes (perfect sensors):

climbing makes LOCAL_POSITION_NED vz and GLOBAL_POSITION_INT vz negative, hovering 3 m
up is z = -3 and relative_alt = +3000 mm; flying north raises x, vx, lat and vx (cm/s) of
GLOBAL_POSITION_INT, flying east raises y, vy and lon. The vehicle starts facing East
(ATTITUDE.yaw = +90 deg, hdg 9000 cdeg), so accelerating east is a nose-down pitch
(ATTITUDE.pitch < 0, pitchspeed < 0 while it tips), decelerating east a nose-up one, and
accelerating north - to the vehicle's left - a left roll (ATTITUDE.roll < 0). Finally
the telemetry is compared with the simulator's ground truth (truth.csv, ENU/FLU), so the
signs are those of the real motion, not only consistent among themselves.

At rest on the ground HIL_SENSOR zacc = -9.8 m/s^2 (FRD specific force) is pinned on
the simulator side by test_sitl_server.py::test_at_rest_on_the_ground_the_sensors_read_gravity_and_home
and not repeated here.

MAVLink definitions: LOCAL_POSITION_NED (x North, y East, z Down), GLOBAL_POSITION_INT
(vx North, vy East, vz Down [cm/s]; relative_alt up [mm]; hdg [cdeg]), ATTITUDE (roll,
pitch, yaw of body FRD in NED: positive roll = right wing down, positive pitch = nose up).
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from stack import HOME, Item, Stack, mavlink as M, read_truth

NAN = math.nan
G = 9.8
EARTH_M_PER_DEG_LAT = 111_194.9      # [m/deg] near 47.4 N (WGS84 meridian arc, rounded)
DEG = math.pi / 180


def _series(gcs, kind: str, fields: list[str], since: float, until: float) -> np.ndarray:
    """[[t_s, field...], ...] of `kind` received in the wall-time window, by sim time."""
    rows = [[m.time_boot_ms / 1000.0] + [float(getattr(m, f)) for f in fields]
            for t, m in gcs.received if m.get_type() == kind and since <= t <= until]
    return np.array(rows)


def _paired(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two series cut to the instants both have. They come from the same frames, so at
    most the window's edge (wall time, which may fall between two messages of one
    frame) differs: one sample at each end."""
    both = np.intersect1d(a[:, 0], b[:, 0])
    a2, b2 = a[np.isin(a[:, 0], both)], b[np.isin(b[:, 0], both)]
    assert len(a) - len(a2) <= 2 and len(b) - len(b2) <= 2
    assert np.array_equal(a2[:, 0], b2[:, 0])
    return a2, b2


def _accel(t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """dv/dt, smoothed over 5 samples (0.1 s at 50 Hz)."""
    a = np.gradient(v, t)
    return np.convolve(a, np.ones(5) / 5, mode="same")


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """Arm, take off to 491.0 m AMSL (home 488 + 3), fly a waypoint 10 m East, then one
    10 m North; everything the GCS received, the leg windows, and the truth file."""
    out = tmp_path_factory.mktemp("signs")
    with Stack(out, sensors="perfect") as stack:
        gcs = stack.gcs
        stack.wait_healthy()
        origin = gcs.wait("GPS_GLOBAL_ORIGIN")
        stack.arm()
        windows = {}
        start = gcs.last_command_s
        # NAV_TAKEOFF as MAVSDK sends it: param7 the altitude AMSL, the rest NaN
        assert gcs.command_once(M.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, NAN, NAN, NAN, 491.0]) == \
            M.MAV_RESULT_ACCEPTED
        gcs.wait("LOCAL_POSITION_NED", 30, lambda m: abs(m.z + 3) < 0.02 and abs(m.vz) < 0.02)
        gcs.collect(0.3)
        windows["climb"] = (start, gcs.received[-1][0])
        for leg, (north, east) in (("east", (0.0, 10.0)), ("north", (10.0, 10.0))):
            mission = [Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_LOCAL_NED, north, east, -3.0)]
            assert gcs.upload(mission) == M.MAV_MISSION_ACCEPTED
            start = time.monotonic()
            assert gcs.command_once(M.MAV_CMD_MISSION_START, [0, 0]) == M.MAV_RESULT_ACCEPTED
            gcs.wait("MISSION_ITEM_REACHED", 30, lambda m: m.seq == 0)
            gcs.collect(0.4)     # ~4 s simulated: settled on the waypoint
            windows[leg] = (start, gcs.received[-1][0])
    assert stack.exit_codes == {"autopilot": 0, "sitl": 0}
    header, rows = read_truth(stack.truth_path)
    truth = {round(r[0] * 1000): dict(zip(header, r)) for r in rows}
    return gcs, windows, truth, origin


def test_climbing_is_negative_down_velocity_and_hovering_3_m_up_is_z_minus_3(flight):
    gcs, windows, _, origin = flight
    a, b = windows["climb"]
    # GIVEN the climb after NAV_TAKEOFF with param7 = 491.0 m AMSL (home 488.0 + 3)
    assert origin.altitude == 488_000
    loc = _series(gcs, "LOCAL_POSITION_NED", ["z", "vz"], a, b)
    glob = _series(gcs, "GLOBAL_POSITION_INT", ["alt", "relative_alt", "vz"], a, b)
    # THEN while climbing the down velocity is negative (LOCAL m/s and GLOBAL cm/s) ...
    assert loc[:, 2].min() < -0.5 and glob[:, 3].min() < -50
    assert loc[:, 2].max() < 0.05 and glob[:, 3].max() <= 5    # never down
    # ... and z goes from 0 to -3 monotonically (within noise)
    assert loc[0, 1] == pytest.approx(0.0, abs=0.05)
    assert np.all(np.diff(loc[:, 1]) < 0.01)
    # AND hovering: z = -3, relative_alt = +3000 mm, alt = 491 000 mm AMSL
    assert loc[-1, 1] == pytest.approx(-3.0, abs=0.03)
    assert glob[-1, 2] == pytest.approx(3000, abs=30)
    assert glob[-1, 1] == pytest.approx(491_000, abs=30)
    # AND the reference published is 3 m up too (POSITION_TARGET_LOCAL_NED z = -3)
    ref = _series(gcs, "POSITION_TARGET_LOCAL_NED", ["z"], a, b)
    assert ref[-1, 1] == pytest.approx(-3.0, abs=1e-3)


def test_the_vehicle_faces_east_yaw_plus_90_deg(flight):
    gcs, windows, _, _ = flight
    a, b = windows["climb"][0], windows["north"][1]
    att = _series(gcs, "ATTITUDE", ["yaw"], a, b)
    glob = _series(gcs, "GLOBAL_POSITION_INT", ["hdg"], a, b)
    # GIVEN the whole flight; THEN ATTITUDE.yaw = +90 deg (East) and hdg = 9000 cdeg
    assert np.all(np.abs(att[:, 1] - math.pi / 2) < 1.0 * DEG)
    assert np.all(np.abs(glob[:, 1] - 9000) < 100)


def test_flying_east_raises_y_vy_and_lon_and_pitches_the_nose_down_first(flight):
    gcs, windows, _, origin = flight
    a, b = windows["east"]
    # GIVEN the leg to a waypoint 10 m East (the vehicle facing East)
    loc = _series(gcs, "LOCAL_POSITION_NED", ["x", "y", "vx", "vy"], a, b)
    att = _series(gcs, "ATTITUDE", ["roll", "pitch", "pitchspeed"], a, b)
    glob = _series(gcs, "GLOBAL_POSITION_INT", ["lat", "lon", "vx", "vy"], a, b)
    loc, att = _paired(loc, att)     # the same 25 Hz instants
    t, vy = loc[:, 0], loc[:, 4]
    accel = _accel(t, vy)
    # THEN y and vy rise, x and vx stay 0; lon rises by 10 m, lat stays
    assert vy.max() > 1.0 and vy.min() > -0.05
    assert loc[-1, 2] == pytest.approx(10.0, abs=0.05)
    assert np.abs(loc[:, 1]).max() < 0.05 and np.abs(loc[:, 3]).max() < 0.05
    assert glob[:, 4].max() > 100 and glob[:, 3].max() < 5 and glob[:, 3].min() > -5
    m_per_deg_lon = EARTH_M_PER_DEG_LAT * math.cos(HOME[0] * DEG)
    assert (glob[-1, 2] - origin.longitude) * 1e-7 * m_per_deg_lon == pytest.approx(10.0, abs=0.1)
    assert abs(glob[-1, 1] - origin.latitude) <= 5
    # AND while it accelerates East (a > 0.5 m/s^2) it pitches nose DOWN (pitch < 0),
    # about atan(a / g); while it brakes (a < -0.5), nose UP (pitch > 0); no roll
    pitch = att[:, 2]
    speeding, braking = accel > 0.5, accel < -0.5
    assert speeding.sum() > 20 and braking.sum() > 20
    assert pitch[speeding].max() < -1.0 * DEG
    assert pitch[braking].min() > 1.0 * DEG
    ratio = np.median(np.tan(-pitch[speeding]) * G / accel[speeding])
    assert 0.7 < ratio < 1.3, ratio
    assert np.abs(att[:, 1]).max() < 1.0 * DEG
    # AND pitchspeed (FRD q) is negative on average while the nose goes down
    lowest = int(np.argmin(pitch))
    tipping = slice(0, lowest + 1)
    rate = (pitch[lowest] - pitch[0]) / (t[lowest] - t[0])
    assert rate < 0 and np.mean(att[tipping, 3]) == pytest.approx(rate, rel=0.5)


def test_flying_north_raises_x_vx_and_lat_and_rolls_left_first(flight):
    gcs, windows, _, origin = flight
    a, b = windows["north"]
    # GIVEN the leg from (0, 10) to a waypoint 10 m North, facing East
    loc = _series(gcs, "LOCAL_POSITION_NED", ["x", "y", "vx", "vy"], a, b)
    att = _series(gcs, "ATTITUDE", ["roll", "pitch", "rollspeed"], a, b)
    glob = _series(gcs, "GLOBAL_POSITION_INT", ["lat", "lon", "vx", "vy"], a, b)
    loc, att = _paired(loc, att)
    t, vx = loc[:, 0], loc[:, 3]
    accel = _accel(t, vx)
    # THEN x and vx rise (flying north raises vn), y stays 10; lat rises by 10 m
    assert vx.max() > 1.0 and vx.min() > -0.05
    assert loc[-1, 1] == pytest.approx(10.0, abs=0.05)
    assert np.abs(loc[:, 2] - 10.0).max() < 0.05 and np.abs(loc[:, 4]).max() < 0.05
    assert glob[:, 3].max() > 100 and np.abs(glob[:, 4]).max() < 5
    assert (glob[-1, 1] - origin.latitude) * 1e-7 * EARTH_M_PER_DEG_LAT == \
        pytest.approx(10.0, abs=0.1)
    # AND accelerating north - to its left - it rolls LEFT (roll < 0), braking right;
    # no pitch
    roll = att[:, 1]
    speeding, braking = accel > 0.5, accel < -0.5
    assert speeding.sum() > 20 and braking.sum() > 20
    assert roll[speeding].max() < -1.0 * DEG
    assert roll[braking].min() > 1.0 * DEG
    ratio = np.median(np.tan(-roll[speeding]) * G / accel[speeding])
    assert 0.7 < ratio < 1.3, ratio
    assert np.abs(att[:, 2]).max() < 1.0 * DEG
    # AND rollspeed (FRD p) is negative on average while it banks left
    lowest = int(np.argmin(roll))
    rate = (roll[lowest] - roll[0]) / (t[lowest] - t[0])
    assert rate < 0 and np.mean(att[:lowest + 1, 3]) == pytest.approx(rate, rel=0.5)


def _truth_euler_ned_frd(row: dict) -> tuple[float, float, float]:
    """Roll, pitch, yaw (MAVLink's: FRD body in NED) of a truth row, whose quaternion
    turns body FLU into world ENU: computed from the body axes, independently of the
    project's frames module."""
    w, x, y, z = row["qw"], row["qx"], row["qy"], row["qz"]
    # columns of the rotation matrix: body forward, left, up in ENU
    fwd = (1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y))
    left = (2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x))
    up = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, fwd[2])))   # nose up: forward axis up
    yaw = math.atan2(fwd[0], fwd[1])                 # from North towards East
    roll = math.atan2(left[2], up[2])                # right wing down: left side up
    return roll, pitch, yaw


def test_telemetry_signs_are_those_of_the_true_motion(flight):
    gcs, windows, truth, _ = flight
    a, b = windows["climb"][0], windows["north"][1]
    # GIVEN everything the autopilot reported in flight and the simulator's truth
    loc = _series(gcs, "LOCAL_POSITION_NED", ["x", "y", "z", "vx", "vy", "vz"], a, b)
    att = _series(gcs, "ATTITUDE", ["roll", "pitch", "yaw"], a, b)
    glob = _series(gcs, "GLOBAL_POSITION_INT", ["lat", "lon", "relative_alt"], a, b)
    assert len(loc) > 500
    # THEN LOCAL_POSITION_NED x/y/z = truth north/east/-up, velocities alike (perfect
    # sensors: within a few cm)
    for t, x, y, z, vx, vy, vz in loc:
        r = truth[round(t * 1000)]
        assert (x, y, z) == pytest.approx((r["north_m"], r["east_m"], -r["up_m"]), abs=0.03), t
        assert (vx, vy, vz) == pytest.approx((r["v_north_m_s"], r["v_east_m_s"], -r["v_up_m_s"]),
                                             abs=0.05), t
    # AND ATTITUDE roll/pitch/yaw are the true body attitude (within 1 deg), so a nose-down
    # pitch and a left roll in telemetry are real
    big = 0
    for t, roll, pitch, yaw in att:
        r_roll, r_pitch, r_yaw = _truth_euler_ned_frd(truth[round(t * 1000)])
        assert roll == pytest.approx(r_roll, abs=1.0 * DEG), t
        assert pitch == pytest.approx(r_pitch, abs=1.0 * DEG), t
        assert math.remainder(yaw - r_yaw, 2 * math.pi) == pytest.approx(0.0, abs=1.0 * DEG), t
        big += abs(r_pitch) > 3 * DEG or abs(r_roll) > 3 * DEG
    assert big > 50     # the comparison covered real manoeuvres
    # AND GLOBAL_POSITION_INT lat/lon/relative_alt are the true geodetic position
    for t, lat, lon, rel in glob:
        r = truth[round(t * 1000)]
        assert lat * 1e-7 == pytest.approx(r["lat_deg"], abs=3e-7), t
        assert lon * 1e-7 == pytest.approx(r["lon_deg"], abs=3e-7), t
        assert rel * 1e-3 == pytest.approx(r["up_m"], abs=0.03), t
