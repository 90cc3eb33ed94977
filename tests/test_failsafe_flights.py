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
