"""Each failsafe end to end, through the three processes (issue 11): a mission in flight,
the fault made by a simulator flag (or by the ground station going silent), the action
taken within its timeout, and the vehicle on the ground, disarmed, where that action puts
it (a return: within 1 m of home), read from the simulator's truth file.

The mission: take off to 5 m, fly 15 m north, circle there (radius 5 m, many turns: the
fault always comes while it circles), land. Perfect sensors, lockstep, so that each
figure is a property of the failsafe and not of noise. Measured times (fault -> action)
are printed (``pytest -s``) and quoted in the README's failsafe table.
"""
from __future__ import annotations

import math
import re
import time

import pytest

from stack import Item, Stack, read_truth, mavlink as M

REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
LAT, LON = 47.397742, 8.545594            # the simulator's home (config/sensors.toml)
NORTH_15_M = 15.0 / 111_194.9             # degrees of latitude for 15 m
MISSION = [
    Item(M.MAV_CMD_NAV_TAKEOFF, REL, LAT, LON, 5.0),
    Item(M.MAV_CMD_NAV_WAYPOINT, REL, LAT + NORTH_15_M, LON, 5.0),
    Item(M.MAV_CMD_NAV_LOITER_TURNS, REL, LAT + NORTH_15_M, LON, 5.0, p1=50.0, p3=5.0),
    Item(M.MAV_CMD_NAV_LAND, REL, LAT + NORTH_15_M, LON, 0.0),
]
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
RTL_MODE = (4 << 16) | (5 << 24)          # PX4 AUTO.RTL
LAND_MODE = (4 << 16) | (6 << 24)         # PX4 AUTO.LAND
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
IDLE_RAD_S = 100.0                        # MOT_SPD_MIN, config/vehicle.toml


def vehicle_heartbeats(gcs, since, condition):
    return [m for m in gcs.messages("HEARTBEAT", since)
            if m.type == M.MAV_TYPE_QUADROTOR and condition(m)]


class HeartbeatEverySecond:
    """An idle hook: the ground station's HEARTBEAT at 1 Hz (wall), as every GCS sends;
    `sent_at` is when the last one went."""

    def __init__(self, gcs):
        self.gcs, self.sent_at = gcs, -math.inf

    def __call__(self):
        now = time.monotonic()
        if now >= self.sent_at + 1.0:
            self.gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                        M.MAV_STATE_ACTIVE)
            self.sent_at = now


def start_mission(stack: Stack) -> None:
    """Upload the mission, arm, start it, and wait until the vehicle circles."""
    gcs = stack.gcs
    stack.wait_healthy()
    assert gcs.upload(MISSION) == M.MAV_MISSION_ACCEPTED
    stack.arm()
    assert gcs.command(M.MAV_CMD_MISSION_START, [0, 0]) == [M.MAV_RESULT_ACCEPTED]
    gcs.wait("MISSION_CURRENT", 60.0, lambda m: m.seq == 2)


def wait_disarmed(gcs, timeout_s: float):
    return gcs.wait("HEARTBEAT", timeout_s,
                    lambda m: m.type == M.MAV_TYPE_QUADROTOR and not m.base_mode & ARMED)


def final_rest(stack: Stack):
    """(east, north, up) [m] where the truth file ends (the clock stops on the frame the
    autopilot disarms on), the rotor speeds there [rad/s], and the file."""
    stack.stop()
    header, rows = read_truth(stack.truth_path)
    last = dict(zip(header, rows[-1]))
    return ((last["east_m"], last["north_m"], last["up_m"]),
            [last[f"omega{i}_rad_s"] for i in range(1, 5)], header, rows)


def test_datalink_loss_returns_home_and_lands_there(tmp_path):
    # GIVEN a mission in flight with a ground station that sends its HEARTBEAT each second
    # (COM_DL_LOSS_T at PX4's minimum, 5 s; NAV_DLL_ACT 2 = Return, the default)
    with Stack(tmp_path, sim_args=["--hold-disarmed-after", "8"]) as stack:
        gcs = stack.gcs
        beat = HeartbeatEverySecond(gcs)
        gcs.idle_hooks.append(beat)
        assert gcs.param_set("COM_DL_LOSS_T", 5.0).param_value == 5.0
        start_mission(stack)
        # WHEN the ground station falls silent (it keeps listening)
        gcs.idle_hooks.remove(beat)
        silent_at = beat.sent_at
        # THEN COM_DL_LOSS_T after its last HEARTBEAT (never sooner; later by at most the
        # loop's poll and a loaded machine's delays: 3 s allowed) the vehicle says so,
        # switches to Return and reports CRITICAL
        rtl = gcs.wait("HEARTBEAT", 5.0 + 3.0,
                       lambda m: m.type == M.MAV_TYPE_QUADROTOR and m.custom_mode == RTL_MODE)
        took_s = time.monotonic() - silent_at
        assert 5.0 <= took_s <= 5.0 + 3.0, took_s
        assert rtl.system_status == M.MAV_STATE_CRITICAL
        assert "Datalink lost: return" in gcs.statustexts(silent_at)
        # AND it lands and disarms
        wait_disarmed(gcs, 90.0)
        where, rotors, _, _ = final_rest(stack)
    print(f"datalink: silent -> Return {took_s:.1f} s (wall, COM_DL_LOSS_T 5 s); "
          f"landed {math.hypot(where[0], where[1]):.2f} m from home")
    assert math.hypot(where[0], where[1]) < 1.0 and where[2] == 0.0
    assert max(rotors) <= IDLE_RAD_S + 1e-6      # at idle on the ground when it disarmed


def test_a_geofence_breach_returns_home_and_lands_there(tmp_path):
    # GIVEN a mission circling 15 m north of home (radius 5 m: 10..20 m from home)
    with Stack(tmp_path, sim_args=["--hold-disarmed-after", "8"]) as stack:
        gcs = stack.gcs
        assert gcs.param_set("GF_ACTION", 3.0).param_value == 3.0      # Return
        start_mission(stack)
        # WHEN the fence is drawn at 12 m (a circle that crosses it)
        since = time.monotonic()
        assert gcs.param_set("GF_MAX_HOR_DIST", 12.0).param_value == 12.0
        # THEN it is breached at once (within a frame once beyond 12 m): said, Return
        rtl = gcs.wait("HEARTBEAT", 10.0,
                       lambda m: m.type == M.MAV_TYPE_QUADROTOR and m.custom_mode == RTL_MODE)
        took_s = time.monotonic() - since
        assert rtl.system_status == M.MAV_STATE_CRITICAL
        texts = [t for t in gcs.statustexts(since) if t.startswith("Geofence: ")]
        assert texts and texts[0].endswith(" m from home"), texts
        # AND SYS_STATUS shows the geofence present, enabled and not healthy
        fence = M.MAV_SYS_STATUS_GEOFENCE
        status = gcs.wait("SYS_STATUS", 5.0)
        assert (status.onboard_control_sensors_present & fence
                and status.onboard_control_sensors_enabled & fence
                and not status.onboard_control_sensors_health & fence)
        wait_disarmed(gcs, 90.0)
        where, rotors, _, _ = final_rest(stack)
    print(f"geofence: fence drawn -> Return {took_s * 1e3:.0f} ms (wall); landed "
          f"{math.hypot(where[0], where[1]):.2f} m from home")
    assert math.hypot(where[0], where[1]) < 1.0 and where[2] == 0.0
    assert max(rotors) <= IDLE_RAD_S + 1e-6


FAULT_AT_S = 25.0    # simulated: the clock holds at 8 s until armed; circling by ~20 s


def circle_until_fault(stack: Stack) -> float:
    """Start the mission and wait until the simulator logs the fault; returns the wall
    time the vehicle was circling at, before the fault (in lockstep the autopilot may
    act on it before this process reads the simulator's log)."""
    start_mission(stack)
    circling = time.monotonic()
    gcs = stack.gcs
    deadline = circling + 60.0
    while "starts at t=" not in stack.log("sitl"):
        assert time.monotonic() < deadline, "the fault never started"
        gcs.recv(0.05)
    return circling


def said_at_s(stack: Stack, text: str) -> float:
    """The simulated time [s] at which the autopilot said `text` (its log stamps each
    status text with it)."""
    found = re.search(rf"{re.escape(text)} \[t=([0-9.]+) s\]", stack.log("autopilot"))
    assert found, f"the autopilot never said {text!r}"
    return float(found.group(1))


def test_a_critical_battery_returns_home_and_lands_there(tmp_path):
    # GIVEN a mission circling; the charge drops to 7 % (BAT_CRIT_THR 0.07) at 25 s.
    # BAT_EMERGEN_THR 0.03 and a return at the circle's height leave the return 4 % of the
    # pack (~23 s at hover power), so that it ends at home, not in a landing on the way.
    with Stack(tmp_path, sim_args=["--hold-disarmed-after", "8",
                                   "--fault", f"battery:7@{FAULT_AT_S:g}"]) as stack:
        gcs = stack.gcs
        for name, value in (("BAT_EMERGEN_THR", 0.03), ("RTL_RETURN_ALT", 5.0)):
            assert gcs.param_set(name, value).param_value == pytest.approx(value)
        since = circle_until_fault(stack)
        rtl = gcs.seen_or_wait("HEARTBEAT", since, 10.0, lambda m: m.type == M.MAV_TYPE_QUADROTOR
                               and m.custom_mode == RTL_MODE)
        assert rtl.system_status == M.MAV_STATE_CRITICAL
        assert "Battery critical: 7%, returning" in gcs.statustexts(since)
        took_s = said_at_s(stack, "Battery critical: 7%, returning") - FAULT_AT_S
        wait_disarmed(gcs, 90.0)
        where, rotors, _, _ = final_rest(stack)
    print(f"battery: 7 % -> Return {took_s:.3f} s after the drop (simulated); landed "
          f"{math.hypot(where[0], where[1]):.2f} m from home")
    # a level counts after 1 s of readings at or below it (BATTERY_CONFIRM_S); the pack
    # reports at 10 Hz, so the first report after the drop starts that second
    assert 1.0 - 1e-9 <= took_s <= 1.0 + 0.1
    assert math.hypot(where[0], where[1]) < 1.0 and where[2] == 0.0


def test_a_battery_emergency_lands_where_it_is(tmp_path):
    with Stack(tmp_path, sim_args=["--hold-disarmed-after", "8",
                                   "--fault", f"battery:4@{FAULT_AT_S:g}"]) as stack:
        gcs = stack.gcs
        since = circle_until_fault(stack)
        land = gcs.seen_or_wait("HEARTBEAT", since, 10.0, lambda m: m.type == M.MAV_TYPE_QUADROTOR
                                and m.custom_mode == LAND_MODE)
        assert land.system_status == M.MAV_STATE_CRITICAL
        assert "Battery emergency: 4%, landing" in gcs.statustexts(since)
        wait_disarmed(gcs, 90.0)
        where, _, _, _ = final_rest(stack)
    # on the circle of radius 5 m about (0, 15 m): it came down there, not at home
    off_circle = abs(math.hypot(where[0], where[1] - 15.0) - 5.0)
    print(f"battery emergency: landed {off_circle:.2f} m off the circle it flew")
    assert off_circle < 1.5 and where[2] == 0.0


def test_gps_loss_lands_where_it_is_on_the_barometer(tmp_path):
    # GIVEN a mission circling; the GPS receiver goes silent at 25 s for good
    with Stack(tmp_path, sim_args=["--hold-disarmed-after", "8",
                                   "--fault", f"gps-loss@{FAULT_AT_S:g}"]) as stack:
        gcs = stack.gcs
        since = circle_until_fault(stack)
        # THEN the estimate's position goes invalid 1 s later (no fix for GPS_TIMEOUT_S),
        # it dead-reckons COM_POS_FS_DELAY (1 s) more, then lands without position
        land = gcs.seen_or_wait("HEARTBEAT", since, 20.0, lambda m: m.type == M.MAV_TYPE_QUADROTOR
                                and m.custom_mode == LAND_MODE)
        assert land.system_status == M.MAV_STATE_CRITICAL
        assert "Position lost: landing on baro height" in gcs.statustexts(since)
        took_s = said_at_s(stack, "Position lost: landing on baro height") - FAULT_AT_S
        # AND a mode that needs a position is refused meanwhile
        assert gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, []) == [M.MAV_RESULT_DENIED]
        wait_disarmed(gcs, 90.0)
        where, rotors, header, rows = final_rest(stack)
    def state_at(t_s):
        return next(dict(zip(header, r)) for r in rows if r[0] >= t_s)

    def distance_from(then):
        return math.hypot(where[0] - then["east_m"], where[1] - then["north_m"])
    then = state_at(FAULT_AT_S + took_s)
    drift = distance_from(then)
    # The landing reference brakes from the speed flown then at the planner's 1 m/s^2
    # (jerk-limited: a little longer), tracked on the dead-reckoned velocity.
    speed = math.hypot(then["v_east_m_s"], then["v_north_m_s"])
    braking_m = speed ** 2 / (2 * 1.0)
    print(f"gps loss: -> Land {took_s:.2f} s (simulated; 1 s timeout + COM_POS_FS_DELAY 1 s); "
          f"landed {drift:.2f} m from where it was then (braking from {speed:.2f} m/s: "
          f"{braking_m:.2f} m), {distance_from(state_at(FAULT_AT_S)):.2f} m from where the "
          f"GPS went")
    # 2 s from the last fix, which came up to 0.1 s (10 Hz) before the fault
    assert 2.0 - 0.1 - 1e-9 <= took_s <= 2.0 + 0.01
    # Measured 4.4 m (braking ~1.8 m, the jerk-limited ramp and the turn of the circle
    # the rest). Without braking the 7 s descent would carry it 13 m on; 5 m tells the
    # two apart.
    assert drift < 5.0 and where[2] == 0.0 and max(rotors) <= IDLE_RAD_S + 1e-6


@pytest.mark.parametrize("fault, text", [
    # The front and left rotors stop: it flips. (The front one alone no longer flips it:
    # the mixer gives up thrust for roll and pitch, and with a thrust-to-weight of 2 the
    # left and right rotors hold it level and let it down, spinning in yaw.)
    ("motor:1:0,motor:2:0", "Attitude failure"),
    ("imu-nan", "Estimator failed: no attitude, terminating"),
])
def test_a_lost_vehicle_is_terminated_motors_off(tmp_path, fault, text):
    faults = [arg for spec in fault.split(",") for arg in ("--fault", f"{spec}@{FAULT_AT_S:g}")]
    with Stack(tmp_path, sim_args=faults) as stack:
        gcs = stack.gcs
        since = circle_until_fault(stack)
        term = gcs.seen_or_wait("HEARTBEAT", since, 10.0, lambda m: m.type == M.MAV_TYPE_QUADROTOR
                                and m.system_status == M.MAV_STATE_FLIGHT_TERMINATION)
        assert not term.base_mode & ARMED
        texts = gcs.statustexts(since)
        assert any(t.startswith(text) for t in texts), texts
        assert "Flight terminated: motors off" in texts
        took_s = said_at_s(stack, "Flight terminated: motors off") - FAULT_AT_S
        # AND arming is refused from then on
        assert gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1.0]) == [M.MAV_RESULT_DENIED]
        gcs.collect(1.0)                 # it falls, rotors off, onto the ground
        where, rotors, _, _ = final_rest(stack)
    print(f"{fault}: -> terminated {took_s:.3f} s after the fault (simulated)")
    assert where[2] == 0.0 and max(rotors) < 1.0
    if fault == "imu-nan":       # IMU_LOSS_S after the last finite sample (to a frame)
        assert took_s == pytest.approx(0.2, abs=0.0041)


def fault_until_disarmed(tmp_path, fault: str, timeout_s: float, duration: str = ""):
    """Fly the circle, `--fault fault@FAULT_AT_S` (+duration: "+8" for 8 s; default it
    lasts), wait until disarmed, and let the truth
    run on 0.5 s: (stack, status texts since circling, where it rests and its rotor
    speeds (`final_rest`), truth columns by name, truth rows)."""
    with Stack(tmp_path, sim_args=["--fault", f"{fault}@{FAULT_AT_S:g}{duration}"]) as stack:
        since = circle_until_fault(stack)
        wait_disarmed(stack.gcs, timeout_s)
        texts = stack.gcs.statustexts(since)
        stack.gcs.collect(0.5)
        where, rotors, header, rows = final_rest(stack)
    return stack, texts, where, rotors, {name: k for k, name in enumerate(header)}, rows


def test_a_vehicle_down_on_a_stopped_rotor_is_disarmed_by_the_crash_check(tmp_path):
    # GIVEN the circle in flight, WHEN the front rotor stops: the mixer keeps it level
    # and it comes down (spinning in yaw), the reference still at 5 m
    stack, texts, where, rotors, col, rows = fault_until_disarmed(tmp_path, "motor:1:0", 30.0)
    took_s = said_at_s(stack, "Crash detected: disarming") - FAULT_AT_S
    # THEN the crash check (ArduPilot's) disarms it on the ground, instead of leaving it
    # there at full thrust against the ground for the rest of the mission (measured: 40 s,
    # until the mission's own landing), and it is no termination: the motors simply stop
    print(f"motor 1 stopped: crash check disarmed {took_s:.2f} s after the fault (simulated)")
    assert "Disarmed (crash)" in texts and "Flight terminated: motors off" not in texts
    touchdown_s = next(row[col["time_s"]] for row in rows
                       if row[col["time_s"]] > FAULT_AT_S and row[col["up_m"]] <= 0.0)
    # on the ground, then CRASH_TIME_S (2 s) after the low-passed (0.5 s) height and
    # vertical speed say still; measured 2.9 s from touch-down
    assert 2.0 <= took_s - (touchdown_s - FAULT_AT_S) <= 4.0, (took_s, touchdown_s)
    assert where[2] == 0.0 and max(rotors) < 1.0


def test_a_long_gps_glitch_is_flown_through_at_the_speed_limits(tmp_path):
    # GIVEN the circle in flight, WHEN every fix jumps 20 m north for 8 s: longer than
    # the EKF's 5 s gate, so the estimate is reset to the glitch and, when it ends, back
    _, texts, where, _, col, rows = fault_until_disarmed(tmp_path, "gps-glitch", 120.0, "+8")
    after = [row for row in rows if FAULT_AT_S <= row[col["time_s"]] < FAULT_AT_S + 20.0]
    speed = max(math.hypot(r[col["v_east_m_s"]], r[col["v_north_m_s"]]) for r in after)
    lowest = min(r[col["up_m"]] for r in after)
    tilt = max(math.degrees(math.acos(min(1.0, 1.0 - 2.0 * (r[col["qx"]] ** 2
                                                        + r[col["qy"]] ** 2))))
               for r in after)
    land_north = 15.0
    print(f"gps glitch 20 m for 8 s: in the 20 s after it fastest {speed:.1f} m/s, lowest "
          f"{lowest:.2f} m, tilt {tilt:.0f} deg at most; landed "
          f"{math.hypot(where[0], where[1] - land_north):.2f} m from the land point")
    # THEN each reset (to the glitch after 5 s, back 5 s later) shifts the reference by
    # its jump, which comes back at 2 m/s at most (autopilot/control/reset_blend.py): the
    # vehicle flies the loiter's 5 m/s plus that (measured 6.9 m/s), at the loiter's tilt
    # (27 deg; measured 29 at most), and holds its height (measured 5.00 m at the
    # lowest). Before: 10.8 m/s, 66 deg, down to 0.26 m; before the law's speed limits
    # too, into the ground at 11.5 m/s. The mission ends with its own landing.
    assert speed < 5.0 + 2.0 + 0.5
    assert tilt < 35.0 and lowest > 4.5
    assert "Disarmed (landed)" in texts and "Disarmed (crash)" not in texts
    assert math.hypot(where[0], where[1] - land_north) < 1.0 and where[2] == 0.0


def test_a_rotor_at_half_thrust_is_seen_at_its_limit_and_the_vehicle_lands(tmp_path):
    # GIVEN the circle in flight, WHEN rotor 2 gives half its thrust: the mixer asks it
    # for more until it is pinned at its maximum speed, the other three below theirs
    # (measured before: on this 5 m/s loiter the vehicle lost roll and pitch 4.5 s later,
    # 61 deg, and hit the ground at 6.4 m/s; on make run's circle it spun up past the
    # gyros' range instead)
    stack, texts, where, rotors, col, rows = fault_until_disarmed(tmp_path, "motor:2:0.5",
                                                                 120.0)
    said_s = said_at_s(stack, "Motor 2 at its limit: landing") - FAULT_AT_S
    after = [r for r in rows if r[col["time_s"]] >= FAULT_AT_S]
    tilt = max(math.degrees(math.acos(min(1.0, 1.0 - 2.0 * (r[col["qx"]] ** 2
                                                        + r[col["qy"]] ** 2))))
               for r in after)
    print(f"rotor 2 at half thrust: 'at its limit' {said_s:.2f} s after, landed; "
          f"tilt {tilt:.0f} deg at most")
    # THEN after ACTUATOR_S (3 s) pinned it lands (the first command after the fault
    # pins it: within a frame or two), and lands as a landing does, level
    assert 3.0 <= said_s <= 3.1
    assert "Disarmed (landed)" in texts and "Flight terminated: motors off" not in texts
    assert tilt < 45.0 and where[2] == 0.0 and max(rotors) < 1.0
