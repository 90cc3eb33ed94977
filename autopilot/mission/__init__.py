"""Missions: items and their checks, the MAVLink mission protocol, and the executor.

``items``     MissionItem (one MAVLink mission item), validate(), QGC WPL 110 files.
``protocol``  MissionServer: the MAVLink mission micro-service (upload, download, clear).
``executor``  MissionExecutor: items -> a smooth reference on the simulated clock.

Sequence numbers follow PX4: the uploaded seq 0 is the first real item, never home.
A QGC WPL file's row 0 is the home position and is not uploaded (see ``items``).
"""
from autopilot.mission.executor import CircleInfo, ItemWindow, MissionDefaults, MissionExecutor
from autopilot.mission.items import MissionItem, WplFile, read_wpl, validate, write_wpl
from autopilot.mission.protocol import CurrentRequested, MissionReplaced, MissionServer

__all__ = [
    "MissionItem", "validate", "WplFile", "read_wpl", "write_wpl",
    "MissionServer", "MissionReplaced", "CurrentRequested",
    "MissionExecutor", "MissionDefaults", "CircleInfo", "ItemWindow",
]
