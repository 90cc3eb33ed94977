# parameters - the MAVLink parameters: one table, a file store, the protocol server (no sockets)
"""Tunable values a ground station reads and sets with PARAM_* messages.

``table``: every parameter (name, unit, limits, default, when it applies) and the
conversion of values into the autopilot's typed settings; ``store``: the persisted
file (read at start, written atomically with fsync); ``server``: the PARAM protocol as a
message handler without sockets, but not pure: given a save path (as ``app.py`` gives
it), each PARAM_SET it takes writes the file inside ``handle()``, on the caller's thread.
"""
from autopilot.parameters.server import ParamServer
from autopilot.parameters.store import load, save
from autopilot.parameters.table import (PARAMS, FromConfig, ParamSpec, commander_settings,
                                        controller_config, defaults, mission_defaults,
                                        navigator_settings, spec, vehicle_params)

__all__ = ["PARAMS", "ParamSpec", "FromConfig", "spec", "defaults", "controller_config",
           "vehicle_params", "navigator_settings", "mission_defaults", "commander_settings",
           "load", "save", "ParamServer"]
