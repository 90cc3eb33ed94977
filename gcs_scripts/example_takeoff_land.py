# example_takeoff_land.py - the smallest flight: connect, arm, take off to 3 m, land
"""A short pymavlink script to copy from: what any user's own script does.

    python -m gcs_scripts.example_takeoff_land [URL]     (default udpin:127.0.0.1:14540)

Start the simulator and the autopilot first (``python -m sitl`` and ``python -m
autopilot``). The autopilot identifies as PX4, so the commands are PX4's: NAV_TAKEOFF's
param7 is the altitude above MEAN SEA LEVEL (home altitude + 3 m, as MAVSDK sends it),
NaN parameters mean "use the default / current position", and the vehicle disarms by
itself after landing. Ground stations send a HEARTBEAT once a second; so does this one.
"""
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink's mavutil is imported
from pymavlink import mavutil  # noqa: E402

TAKEOFF_M = 3.0
NAN = math.nan


def main(url="udpin:127.0.0.1:14540"):
    conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    mav = mavutil.mavlink
    last_heartbeat = [0.0]

    def wait(message_type, condition=lambda m: True, timeout=30.0):
        """Next message of `message_type` meeting `condition`, sending our heartbeat meanwhile."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            if time.time() - last_heartbeat[0] > 1.0 and conn.target_system:
                conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_heartbeat[0] = time.time()
            m = conn.recv_match(type=message_type, blocking=True, timeout=0.2)
            if m is not None and condition(m):
                return m
        sys.exit(f"no {message_type} within {timeout:g} s")

    def pause(seconds):
        """Wait, reading meanwhile: a lockstep vehicle sends thousands of messages a
        second, and a socket left unread fills up and drops the next COMMAND_ACK."""
        end = time.time() + seconds
        while time.time() < end:
            conn.recv_match(blocking=True, timeout=min(0.05, max(0.0, end - time.time())))

    def command(cmd, *params):
        """COMMAND_LONG, returns the COMMAND_ACK's result."""
        p = list(params) + [0.0] * (7 - len(params))
        conn.mav.command_long_send(conn.target_system, conn.target_component, cmd, 0, *p)
        return wait("COMMAND_ACK", lambda m: m.command == cmd, timeout=3.0).result

    print(f"listening on {url} for the autopilot's heartbeat")
    if conn.wait_heartbeat(timeout=10) is None:
        sys.exit("no heartbeat within 10 s")
    print(f"connected to system {conn.target_system}")

    # Arm; the estimator may still be starting, so retry for a while.
    for _ in range(30):
        result = command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result == mav.MAV_RESULT_ACCEPTED:
            break
        pause(0.5)
    else:
        sys.exit(f"arming refused: {mav.enums['MAV_RESULT'][result].name}")
    print("armed")

    # Home is where the vehicle armed; PX4's takeoff altitude is AMSL.
    home = wait("HOME_POSITION")
    target_amsl = home.altitude / 1000.0 + TAKEOFF_M
    result = command(mav.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, target_amsl)
    if result != mav.MAV_RESULT_ACCEPTED:
        sys.exit(f"takeoff refused: {mav.enums['MAV_RESULT'][result].name}")
    wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt >= (TAKEOFF_M - 0.1) * 1000, timeout=60)
    print(f"at {TAKEOFF_M:g} m, landing")

    result = command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, NAN, NAN, NAN)
    if result != mav.MAV_RESULT_ACCEPTED:
        sys.exit(f"land refused: {mav.enums['MAV_RESULT'][result].name}")
    wait("HEARTBEAT", lambda m: m.type != mav.MAV_TYPE_GCS
         and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, timeout=60)
    print("landed and disarmed")


if __name__ == "__main__":
    main(*sys.argv[1:2])
