# items.py - one MAVLink mission item, its checks, and QGC WPL 110 mission files
"""MissionItem (what MISSION_ITEM_INT / MISSION_ITEM carry), validate(), WPL files.

How x and y are held (the MISSION_ITEM_INT encoding where it is exact):

- global frames (GLOBAL*, lat/lon): degrees * 1e7, an integral number. From the
  legacy float MISSION_ITEM the degrees are rounded to 1e-7; a NaN or inf there is kept
  as it is (NaN means "here" for TAKEOFF/LAND and is refused by validate() elsewhere).
- local frames (LOCAL_NED, ...): metres. MISSION_ITEM_INT carries them as metres * 1e4
  (MAVLink mission protocol, "Frames & Positional Information").
- MAV_FRAME_MISSION (items whose params 5/6 are not a position): the values as sent.

z is always a float: metres (altitude, or local z), or param7.

In MISSION_ITEM_INT, a non-INT global frame (GLOBAL, GLOBAL_RELATIVE_ALT) is read as
1e7-encoded too, as PX4 does (the spec's "many systems will assume you have encoded the
value"); in MISSION_ITEM the global frames are plain degrees.

Home and seq 0 (PX4 identity): an uploaded seq 0 is the first real mission item, never
the home position. QGC WPL 110 files (QGC, MAVProxy, pymavlink's mavwp) write the home
position as their first row (seq 0, current=1); that row is NOT uploaded. read_wpl()
returns it apart (`home`) and the other rows renumbered from seq 0 (`items`), which is
exactly what to upload; QGC does the same against PX4. A script using mavwp directly
uploads loader.wp(1) .. wp(n-1) as seq 0 .. n-2.

No I/O except read_wpl/write_wpl; no clocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Iterable, Sequence

from pymavlink.dialects.v20 import common as mavlink

__all__ = [
    "MissionItem", "validate", "SUPPORTED_COMMANDS", "POSITION_FRAMES", "GLOBAL_FRAMES",
    "LOCAL_FRAMES", "RELATIVE_ALT_FRAMES", "WplFile", "read_wpl", "write_wpl", "format_wpl",
]

M = mavlink

#: Frames whose x/y are latitude/longitude (1e7-encoded in MISSION_ITEM_INT).
GLOBAL_FRAMES = frozenset({
    M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
#: Frames whose x/y are metres (metres * 1e4 in MISSION_ITEM_INT).
LOCAL_FRAMES = frozenset({
    M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_ENU, M.MAV_FRAME_LOCAL_OFFSET_NED,
    M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD,
    M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_LOCAL_FLU})
#: Global frames whose altitude is relative to home (the others: AMSL).
RELATIVE_ALT_FRAMES = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
#: The frames quadpilot flies positions in.
POSITION_FRAMES = frozenset({
    M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_LOCAL_NED})

SUPPORTED_COMMANDS = frozenset({
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_DO_CHANGE_SPEED})

_INT32 = (-(2 ** 31), 2 ** 31 - 1)
_INVALID_PARAM = (None, M.MAV_MISSION_INVALID_PARAM1, M.MAV_MISSION_INVALID_PARAM2,
                  M.MAV_MISSION_INVALID_PARAM3, M.MAV_MISSION_INVALID_PARAM4,
                  M.MAV_MISSION_INVALID_PARAM5_X, M.MAV_MISSION_INVALID_PARAM6_Y,
                  M.MAV_MISSION_INVALID_PARAM7)


def _finite(v: float) -> bool:
    return math.isfinite(v)


def _to_int32(v: float) -> int:
    """An int field value: NaN/inf (not representable) become 0, the rest is clamped."""
    if not _finite(v):
        return 0
    return max(_INT32[0], min(_INT32[1], int(round(v))))


def _canon(v):
    """Field value with NaN made comparable (NaN == NaN for item equality)."""
    return "nan" if isinstance(v, float) and math.isnan(v) else v


@dataclass(frozen=True, eq=False)
class MissionItem:
    """One mission item. See the module docstring for how x, y are held.

    seq: position in the mission (0 = first item). frame: MAV_FRAME. command: MAV_CMD.
    current, autocontinue: 0/1. param1..param4: command parameters (NaN = unused/default,
    as MAVSDK and QGC send them). x, y: lat/lon [deg 1e7] or metres or param5/6.
    z: altitude [m] (relative or AMSL by frame), local z [m], or param7.
    mission_type: MAV_MISSION_TYPE. Equality treats NaN as equal to NaN.
    """

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0
    y: float = 0
    z: float = 0.0
    mission_type: int = M.MAV_MISSION_TYPE_MISSION

    # -- comparison ----------------------------------------------------------------
    def _key(self) -> tuple:
        return tuple(_canon(getattr(self, f.name)) for f in fields(self))

    def __eq__(self, other) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    # -- views -----------------------------------------------------------------------
    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    @property
    def is_local(self) -> bool:
        return self.frame in LOCAL_FRAMES

    @property
    def lat_deg(self) -> float:
        """Latitude [deg] of a global-frame item (NaN if it carries none)."""
        if not self.is_global:
            raise ValueError(f"frame {self.frame} is not a global frame")
        return self.x / 1e7 if _finite(self.x) else float(self.x)

    @property
    def lon_deg(self) -> float:
        """Longitude [deg] of a global-frame item (NaN if it carries none)."""
        if not self.is_global:
            raise ValueError(f"frame {self.frame} is not a global frame")
        return self.y / 1e7 if _finite(self.y) else float(self.y)

    def param(self, n: int) -> float:
        """Parameter n = 1..7 as a number in the item's own units (5, 6: x, y as held)."""
        return (self.param1, self.param2, self.param3, self.param4,
                self.x, self.y, self.z)[n - 1]

    def with_seq(self, seq: int) -> "MissionItem":
        return replace(self, seq=int(seq))

    # -- constructors ------------------------------------------------------------------
    @classmethod
    def from_degrees(cls, seq: int, command: int, lat_deg: float, lon_deg: float,
                     alt_m: float, *, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                     param1: float = 0.0, param2: float = 0.0, param3: float = 0.0,
                     param4: float = 0.0, current: int = 0, autocontinue: int = 1
                     ) -> "MissionItem":
        """A global-frame item from degrees (rounded to 1e-7 deg; NaN kept)."""
        if frame not in GLOBAL_FRAMES:
            raise ValueError(f"frame {frame} is not a global frame")
        return cls(int(seq), int(frame), int(command), int(current), int(autocontinue),
                   float(param1), float(param2), float(param3), float(param4),
                   _deg_to_e7(lat_deg), _deg_to_e7(lon_deg), float(alt_m))

    @classmethod
    def from_mission_item_int(cls, msg) -> "MissionItem":
        """From a MISSION_ITEM_INT message (global x/y 1e7, local x/y metres * 1e4)."""
        frame = int(msg.frame)
        if frame in GLOBAL_FRAMES:
            x, y = int(msg.x), int(msg.y)
        elif frame in LOCAL_FRAMES:
            x, y = msg.x / 1e4, msg.y / 1e4
        else:
            x, y = float(msg.x), float(msg.y)
        return cls._with_xy(msg, x, y)

    @classmethod
    def _with_xy(cls, msg, x, y) -> "MissionItem":
        """The item a MISSION_ITEM(_INT) message holds, with x, y already converted."""
        return cls(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                   int(msg.autocontinue), float(msg.param1), float(msg.param2),
                   float(msg.param3), float(msg.param4), x, y, float(msg.z),
                   int(getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)))

    @classmethod
    def from_mission_item(cls, msg) -> "MissionItem":
        """From a legacy float MISSION_ITEM message (global x/y in degrees)."""
        frame = int(msg.frame)
        if frame in GLOBAL_FRAMES:
            x, y = _deg_to_e7(msg.x), _deg_to_e7(msg.y)
        else:
            x, y = float(msg.x), float(msg.y)
        return cls._with_xy(msg, x, y)

    @classmethod
    def from_message(cls, msg) -> "MissionItem":
        """From either MISSION_ITEM_INT or MISSION_ITEM."""
        if msg.get_type() == "MISSION_ITEM_INT":
            return cls.from_mission_item_int(msg)
        if msg.get_type() == "MISSION_ITEM":
            return cls.from_mission_item(msg)
        raise ValueError(f"not a mission item message: {msg.get_type()}")

    # -- to messages (download) ----------------------------------------------------------
    def mission_item_int_xy(self) -> tuple[int, int]:
        """x, y as MISSION_ITEM_INT carries them (NaN, not representable there, -> 0)."""
        if self.is_global:
            return _to_int32(self.x), _to_int32(self.y)
        if self.is_local:
            return _to_int32(self.x * 1e4), _to_int32(self.y * 1e4)
        return _to_int32(self.x), _to_int32(self.y)

    def to_mission_item_int(self, mav, target_system: int, target_component: int,
                            current: int | None = None):
        """A MISSION_ITEM_INT message made with encoder `mav` (pymavlink MAVLink)."""
        x, y = self.mission_item_int_xy()
        return mav.mission_item_int_encode(
            target_system, target_component, self.seq, self.frame, self.command,
            self.current if current is None else current, self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, x, y, self.z,
            self.mission_type)

    def to_mission_item(self, mav, target_system: int, target_component: int,
                        current: int | None = None):
        """A legacy MISSION_ITEM message (global x/y in float degrees)."""
        if self.is_global:
            x, y = self.lat_deg, self.lon_deg
        else:
            x, y = float(self.x), float(self.y)
        return mav.mission_item_encode(
            target_system, target_component, self.seq, self.frame, self.command,
            self.current if current is None else current, self.autocontinue,
            self.param1, self.param2, self.param3, self.param4, x, y, self.z,
            self.mission_type)


def _deg_to_e7(deg: float) -> float:
    deg = float(deg)
    return int(round(deg * 1e7)) if _finite(deg) else deg


# -- validation ---------------------------------------------------------------------------

# For each command, how it uses params 1..7: "used" (must be finite), "here" (NaN allowed:
# TAKEOFF/LAND lat/lon, NaN or 0/0 in a global frame = where the vehicle is), None (unused:
# anything goes, NaN included).
_USE = {
    M.MAV_CMD_NAV_WAYPOINT: ("used", None, None, None, "used", "used", "used"),
    M.MAV_CMD_NAV_LOITER_TURNS: ("used", None, "used", None, "used", "used", "used"),
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: (None,) * 7,
    M.MAV_CMD_NAV_LAND: (None, None, None, None, "here", "here", None),
    M.MAV_CMD_NAV_TAKEOFF: (None, None, None, None, "here", "here", "used"),
    M.MAV_CMD_DO_CHANGE_SPEED: ("used", "used", None, None, None, None, None),
}
#: Commands whose x/y/z are a position: they need a position frame (not MAV_FRAME_MISSION).
_POSITIONAL = frozenset({M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TURNS,
                         M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF})
_SPEED_TYPES = frozenset({M.SPEED_TYPE_AIRSPEED, M.SPEED_TYPE_GROUNDSPEED,
                          M.SPEED_TYPE_CLIMB_SPEED, M.SPEED_TYPE_DESCENT_SPEED})


def validate(item: MissionItem) -> int:
    """MAV_MISSION_RESULT for `item`: MAV_MISSION_ACCEPTED or the first problem found.

    UNSUPPORTED: a command quadpilot does not fly, or a mission type other than MISSION.
    UNSUPPORTED_FRAME: WAYPOINT/LOITER_TURNS/LAND/TAKEOFF need GLOBAL(_INT),
    GLOBAL_RELATIVE_ALT(_INT) or LOCAL_NED; RTL and DO_CHANGE_SPEED also take MISSION.
    INVALID_PARAMn (n = 1..7, 5 = X, 6 = Y): NaN/inf in a parameter the command uses
    (NaN in an unused one is fine), latitude beyond +-90 / longitude beyond +-180, a
    WAYPOINT hold time < 0, LOITER_TURNS turns <= 0 or radius 0, a DO_CHANGE_SPEED speed
    type not in SPEED_TYPE or speed <= 0 other than -1 (no change) and -2 (default).
    TAKEOFF/LAND lat/lon may be NaN (or 0, 0 in a global frame): "here".
    """
    if item.mission_type != M.MAV_MISSION_TYPE_MISSION:
        return M.MAV_MISSION_UNSUPPORTED
    if item.command not in SUPPORTED_COMMANDS:
        return M.MAV_MISSION_UNSUPPORTED
    allowed = POSITION_FRAMES if item.command in _POSITIONAL else (
        POSITION_FRAMES | {M.MAV_FRAME_MISSION})
    if item.frame not in allowed:
        return M.MAV_MISSION_UNSUPPORTED_FRAME
    use = _USE[item.command]
    for n in range(1, 8):
        how, value = use[n - 1], item.param(n)
        if how is None:
            continue
        if how == "here" and math.isnan(value):
            continue
        if not _finite(value):
            return _INVALID_PARAM[n]
        if item.is_global and n == 5 and abs(value) > 90e7:
            return M.MAV_MISSION_INVALID_PARAM5_X
        if item.is_global and n == 6 and abs(value) > 180e7:
            return M.MAV_MISSION_INVALID_PARAM6_Y
    return _check_values(item)


def _check_values(item: MissionItem) -> int:
    c = item.command
    if c == M.MAV_CMD_NAV_WAYPOINT and item.param1 < 0.0:
        return M.MAV_MISSION_INVALID_PARAM1
    if c == M.MAV_CMD_NAV_LOITER_TURNS:
        if item.param1 <= 0.0:
            return M.MAV_MISSION_INVALID_PARAM1
        if item.param3 == 0.0:
            return M.MAV_MISSION_INVALID_PARAM3
    if c == M.MAV_CMD_DO_CHANGE_SPEED:
        if item.param1 not in _SPEED_TYPES:
            return M.MAV_MISSION_INVALID_PARAM1
        if item.param2 <= 0.0 and item.param2 not in (-1.0, -2.0):
            return M.MAV_MISSION_INVALID_PARAM2
    return M.MAV_MISSION_ACCEPTED


# -- QGC WPL 110 files -------------------------------------------------------------------

_WPL_HEADER = "QGC WPL 110"


@dataclass(frozen=True)
class WplFile:
    """A QGC WPL 110 file: `home` is its row 0; `items` the rest, renumbered from seq 0.

    `items` is what to upload (PX4 convention: home is not a mission item).
    """

    home: MissionItem | None
    items: tuple[MissionItem, ...]


def read_wpl(source: str | Path) -> WplFile:
    """Read a QGC WPL 110 file (a path, or the text itself if it starts with the header).

    Columns: seq current frame command p1 p2 p3 p4 x y z autocontinue (tab or space
    separated; x/y in degrees for global frames); '#' lines are comments. Row 0 is the
    home position (QGC, MAVProxy and mavwp write it so).
    """
    text = str(source)
    if not text.startswith(_WPL_HEADER):
        text = Path(source).read_text()
    lines = text.splitlines()
    if not lines or lines[0].strip() != _WPL_HEADER:
        raise ValueError(f"not a {_WPL_HEADER} file (first line {lines[:1]!r})")
    rows: list[MissionItem] = []
    for number, line in enumerate(lines[1:], start=2):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        a = line.split()
        if len(a) != 12:
            raise ValueError(f"line {number}: {len(a)} columns, a WPL 110 row has 12")
        frame = int(a[2])
        x, y = float(a[8]), float(a[9])
        if frame in GLOBAL_FRAMES:
            x, y = _deg_to_e7(x), _deg_to_e7(y)
        rows.append(MissionItem(int(a[0]), frame, int(a[3]), int(a[1]), int(a[11]),
                                float(a[4]), float(a[5]), float(a[6]), float(a[7]),
                                x, y, float(a[10])))
    if not rows:
        return WplFile(None, ())
    return WplFile(rows[0], tuple(item.with_seq(i) for i, item in enumerate(rows[1:])))


def format_wpl(items: Sequence[MissionItem], home: tuple[float, float, float]) -> str:
    """WPL 110 text: the home row (lat, lon [deg], alt [m AMSL]) then `items`.

    The layout is mavwp's (tab separated, same column order), with 8 decimals instead of
    its 6 so that positions keep millimetres (mavwp and MAVProxy read any precision).
    """
    lat, lon, alt = home
    home_item = MissionItem.from_degrees(0, M.MAV_CMD_NAV_WAYPOINT, lat, lon, alt,
                                         frame=M.MAV_FRAME_GLOBAL, current=1)
    out = [_WPL_HEADER]
    for seq, item in enumerate([home_item, *items]):
        x, y = (item.lat_deg, item.lon_deg) if item.is_global else (item.x, item.y)
        out.append("\t".join(
            [f"{seq}", f"{item.current}", f"{item.frame}", f"{item.command}"]
            + [f"{v:.8f}" for v in (item.param1, item.param2, item.param3, item.param4,
                                    x, y, item.z)]
            + [f"{item.autocontinue}"]))
    return "\n".join(out) + "\n"


def write_wpl(path: str | Path, items: Iterable[MissionItem],
              home: tuple[float, float, float]) -> None:
    """Write `items` (seq 0..) as a WPL 110 file with `home` as its row 0."""
    Path(path).write_text(format_wpl(list(items), home))
