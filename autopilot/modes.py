# modes.py - flight modes and PX4's custom_mode encoding
"""Flight modes, encoded the way PX4 does so that MAVSDK, MAVProxy and pymavlink agree.

HEARTBEAT.autopilot is MAV_AUTOPILOT_PX4 and custom_mode = main_mode << 16 |
sub_mode << 24 (PX4's px4_custom_mode). DO_SET_MODE carries the same pair as param2
(main) and param3 (sub), with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1.
"""
from __future__ import annotations

from enum import Enum

__all__ = ["FlightMode", "mode_from_custom"]


class FlightMode(Enum):
    """(PX4 main mode, PX4 sub mode) of each mode the autopilot flies."""

    ALTCTL = (2, 0)        # altitude hold, sticks centred: level, height and heading held,
                           # the horizontal position free (the vehicle brakes and drifts)
    POSCTL = (3, 0)        # position hold (no sticks in SITL: hold where it is)
    OFFBOARD = (6, 0)      # SET_POSITION_TARGET_LOCAL_NED setpoints from a companion/GCS
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)   # PX4's "Hold"
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return main << 16 | sub << 24

    @property
    def label(self) -> str:
        return self.name.replace("_", ".")


def mode_from_custom(main: int, sub: int) -> FlightMode | None:
    """The mode for a (main, sub) pair; AUTO with sub 0 means AUTO.LOITER as in PX4."""
    if main == 4 and sub == 0:
        sub = 3
    if main != 4:
        sub = 0
    for mode in FlightMode:
        if mode.value == (main, sub):
            return mode
    return None
