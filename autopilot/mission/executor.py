# executor.py - mission items -> a smooth reference trajectory on the simulated clock
"""MissionExecutor: plans the whole mission as one chain of trajectory segments.

Each item becomes segments of ``autopilot.control.trajectory``, each built from the end
of the one before, so the reference never steps in position, velocity or acceleration
at an item boundary. Planning happens once, in ``start(t_s, start)``, from where the
reference is then; afterwards the reference is a fixed function of time (a circle is
never re-planned from where the vehicle happens to be). Time is the simulated clock,
passed in. No I/O.

Frames: items are converted to the local ENU frame of the estimator's origin
(``origin_geodetic`` = lat0, lon0, alt0 AMSL) with ``vehicle.geodetic``; relative altitudes
(GLOBAL_RELATIVE_ALT*) are above home (``home_enu_m``, where the vehicle armed); LOCAL_NED
items are metres north/east/down from the origin (``frames.ned_to_enu``).

Items (PX4-flavoured multicopter semantics):

- NAV_TAKEOFF: climb vertically at the climb rate to param7 (e.g. metres above home);
  lat/lon NaN or 0/0 (NaN in LOCAL_NED) mean "here"; a position given is then flown to
  at that height.
- NAV_WAYPOINT: a line to the point at the cruise speed, arriving at rest (reached
  there); then hold param1 seconds. param2-4 are not used (NaN is fine).
- DO_CHANGE_SPEED: param2 [m/s] sets the speed of the following items: cruise for
  speed type (param1) 0 airspeed / 1 ground speed, the climb rate for 2, the descent
  rate for 3; -1 = no change, -2 = back to the default. Starting a mission at a later
  item applies the DO_CHANGE_SPEED items before it.
- NAV_LOITER_TURNS: a line to the entry point, the point of the circle nearest the
  reference (if the reference is within ``centre_fraction`` of the radius of the centre,
  the point due NORTH of the centre), at the item's altitude; then a trajectory Circle
  of param1 turns and radius |param3| (param3 > 0 clockwise, < 0 counter-clockwise seen
  from above, MAVLink spec) at the cruise speed, angular rate ramped over
  ``circle_ramp_s``. If the next navigation item (DO items skipped) is a WAYPOINT or
  LOITER_TURNS, the circle climbs to its altitude over the turns at
  rate = height difference / (turns * 2 pi r / speed); otherwise it keeps its height.
  Reached on arrival at the circle.
- NAV_LAND: if lat/lon are given (not NaN, not 0/0), fly there at the current height
  first; then descend at the descent rate to the ground = home height (param7 is not
  used). The mission ends there: items after a LAND are not flown.
- NAV_RETURN_TO_LAUNCH: climb to home + rtl_altitude_m if lower, fly above home, land as
  NAV_LAND does. The mission ends there too.

Sequence numbers are PX4's: seq 0 is the first real item (a QGC WPL file's row 0, the
home position, is not uploaded; see ``items``). `autocontinue` is not used (PX4 ignores
it too): the mission flows on.

Events: ``flat(t)`` moves the executor's clock to t (never back); ``current_seq``,
``pop_reached()``, ``finished`` and ``landing`` refer to that clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.control.trajectory import (DEFAULT_ACCEL_M_S2, DEFAULT_JERK_M_S3, Circle,
                                          FlatOutput, Hold, Land, LineTo, Takeoff,
                                          Trajectory)
from autopilot.mission.items import RELATIVE_ALT_FRAMES, MissionItem, validate
from autopilot.vehicle.frames import ned_to_enu
from autopilot.vehicle.geodetic import local_frame

__all__ = ["MissionDefaults", "MissionExecutor", "CircleInfo", "ItemWindow"]

M = mavlink
_MIN_MOVE_M = 1e-3     # a line shorter than this is not flown
_GROUND_TOLERANCE_M = 0.5   # an item this far below home is still on its ground (GPS
                            # altitude noise; relative 0 m items are on it exactly)


@dataclass(frozen=True)
class MissionDefaults:
    """Speeds and heights the items do not give (PX4's MPC_*/RTL_* in spirit)."""

    cruise_speed_m_s: float = 5.0     # horizontal/line speed until a DO_CHANGE_SPEED
    climb_rate_m_s: float = 1.0       # takeoff and RTL climb
    land_rate_m_s: float = 0.5        # landing descent
    rtl_altitude_m: float = 10.0      # RTL climbs to this height above home if lower
    circle_ramp_s: float = 5.0        # LOITER_TURNS angular-rate ramp up and down
    accel_m_s2: float = DEFAULT_ACCEL_M_S2
    jerk_m_s3: float = DEFAULT_JERK_M_S3
    centre_fraction: float = 0.1      # this close to a loiter centre (x radius): enter north


@dataclass(frozen=True)
class ItemWindow:
    """When item `seq` runs on the simulated clock [s]: starts, is reached, ends."""

    seq: int
    command: int
    start_s: float
    reached_s: float
    end_s: float


@dataclass(frozen=True, eq=False)
class CircleInfo:
    """A planned LOITER_TURNS circle (what the autopilot may publish, and metrics use).

    centre_enu_m (x East, y North) [m], radius_m [m], clockwise seen from above,
    speed_m_s (horizontal), turns, climb_rate_m_s (during the constant part), ramp_s,
    z_start_m / z_end_m [m ENU], start_angle_rad (bearing of the entry from the centre,
    counter-clockwise from East: pi/2 = due north), start_time_s / end_time_s (absolute
    simulated time of the Circle segment, at rest on the circle at both),
    lap_period_s = 2 pi r / speed. `segment` is the trajectory Circle itself.
    """

    seq: int
    centre_enu_m: tuple[float, float]
    radius_m: float
    clockwise: bool
    speed_m_s: float
    turns: float
    climb_rate_m_s: float
    ramp_s: float
    z_start_m: float
    z_end_m: float
    start_angle_rad: float
    start_time_s: float
    end_time_s: float
    lap_period_s: float
    segment: Circle

    @property
    def constant_speed_s(self) -> tuple[float, float]:
        """Absolute time interval [s] in which the circle runs at constant speed."""
        return self.start_time_s + self.ramp_s, self.end_time_s - self.ramp_s

    def lap_start_times_s(self) -> tuple[float, ...]:
        """Absolute time [s] at which each lap begins."""
        return tuple(self.start_time_s + t for t in self.segment.lap_start_times_s())

    def flat(self, t_s: float) -> FlatOutput:
        """The circle's reference at absolute time t_s."""
        return self.segment.flat(t_s - self.start_time_s)


class MissionExecutor:
    """Turns mission items into the reference the controller tracks.

    Parameters
    ----------
    items : the mission (seq 0 ..), each valid (``validate``) or ValueError.
    origin_geodetic : (lat_deg, lon_deg, alt_m AMSL) of the local ENU origin.
    home_enu_m : home in that frame [m] (relative altitudes, RTL, landing height).
    defaults : speeds and heights the items leave open.
    """

    def __init__(self, items: Sequence[MissionItem], origin_geodetic: Sequence[float],
                 home_enu_m: Sequence[float], defaults: MissionDefaults = MissionDefaults()):
        self.items = tuple(items)
        for item in self.items:
            result = validate(item)
            if result != M.MAV_MISSION_ACCEPTED:
                name = M.enums["MAV_MISSION_RESULT"][result].name
                raise ValueError(f"mission item {item.seq} (command {item.command}) is "
                                 f"not flyable: {name}")
        self.origin_geodetic = tuple(float(v) for v in origin_geodetic)
        if len(self.origin_geodetic) != 3:
            raise ValueError("origin_geodetic is (lat_deg, lon_deg, alt_m)")
        self.home_enu_m = np.array(home_enu_m, dtype=float).reshape(3)
        self.defaults = defaults
        self._local = local_frame(self.origin_geodetic)
        self._home_alt_amsl = self._local.to_geodetic(*map(float, self.home_enu_m))[2]
        self._traj: Trajectory | None = None
        self._windows: tuple[ItemWindow, ...] = ()
        self._circles: tuple[CircleInfo, ...] = ()
        self._landing_from = math.inf
        self._now = -math.inf
        self._current_index = 0
        self._reached_index = 0

    # -- planning ---------------------------------------------------------------------------
    def start(self, t_s: float, start: FlatOutput, seq: int | None = None) -> None:
        """Plan the mission from item `seq` (default: the first) at time t_s [s].

        `start` is where the reference is now (it may be moving; the first segment brakes
        it smoothly). Calling start again re-plans (e.g. after MISSION_SET_CURRENT).
        """
        first = 0
        if seq is not None:
            first = next((i for i, item in enumerate(self.items) if item.seq == seq), -1)
            if first < 0:
                raise ValueError(f"no mission item {seq}")
        d = self.defaults
        rates = {"cruise": d.cruise_speed_m_s, "climb": d.climb_rate_m_s,
                 "descent": d.land_rate_m_s}
        for item in self.items[:first]:
            if item.command == M.MAV_CMD_DO_CHANGE_SPEED:
                self._change_speed(item, rates)
        traj = Trajectory(start, start_time_s=float(t_s))
        windows: list[ItemWindow] = []
        circles: list[CircleInfo] = []
        self._landing_from = math.inf
        for i in range(first, len(self.items)):
            item = self.items[i]
            t0 = traj.end_time_s
            if item.command == M.MAV_CMD_DO_CHANGE_SPEED:
                self._change_speed(item, rates)
                windows.append(ItemWindow(item.seq, item.command, t0, t0, t0))
                continue
            if item.command == M.MAV_CMD_NAV_TAKEOFF:
                reached = self._takeoff(traj, item, rates)
            elif item.command == M.MAV_CMD_NAV_WAYPOINT:
                reached = self._waypoint(traj, item, rates)
            elif item.command == M.MAV_CMD_NAV_LOITER_TURNS:
                reached, circle = self._loiter(traj, i, rates)
                circles.append(circle)
            else:   # LAND or RETURN_TO_LAUNCH: the mission ends on the ground
                if item.command == M.MAV_CMD_NAV_LAND:
                    self._fly_to_land_point(traj, item, rates)
                else:
                    self._return_home(traj, rates)
                self._landing_from = traj.end_time_s
                traj.append(Land(traj.next_start(), rates["descent"],
                                 float(self.home_enu_m[2]), **self._limits()))
                reached = traj.end_time_s
                windows.append(ItemWindow(item.seq, item.command, t0, reached, reached))
                break
            windows.append(ItemWindow(item.seq, item.command, t0, reached, traj.end_time_s))
        traj.append(Hold(traj.next_start(), duration_s=0.0, **self._limits()))
        self._traj, self._windows, self._circles = traj, tuple(windows), tuple(circles)
        self._now, self._current_index, self._reached_index = -math.inf, 0, 0

    def _limits(self) -> dict:
        return {"accel_m_s2": self.defaults.accel_m_s2, "jerk_m_s3": self.defaults.jerk_m_s3}

    def _line(self, traj: Trajectory, target, speed: float) -> None:
        """A LineTo to `target` unless the reference is already there (and at rest)."""
        here = traj.next_start()
        if math.dist(here.position_m, target) < _MIN_MOVE_M and here.is_at_rest():
            return
        traj.append(LineTo(here, target, speed, **self._limits()))

    def _takeoff(self, traj: Trajectory, item: MissionItem, rates: dict) -> float:
        here = traj.next_start().position_m
        x, y, z = self._position(item, here, here_allowed=True)
        traj.append(Takeoff(traj.next_start(), z, rates["climb"], **self._limits()))
        if x is not None:
            self._line(traj, (x, y, z), rates["cruise"])
        return traj.end_time_s

    def _waypoint(self, traj: Trajectory, item: MissionItem, rates: dict) -> float:
        here = traj.next_start().position_m
        target = self._position(item, here, here_allowed=False)
        traj.append(LineTo(traj.next_start(), target, rates["cruise"], **self._limits()))
        reached = traj.end_time_s
        if item.param1 > 0.0:
            traj.append(Hold(traj.next_start(), duration_s=float(item.param1),
                             **self._limits()))
        return reached

    def _loiter(self, traj: Trajectory, index: int, rates: dict) -> tuple[float, CircleInfo]:
        item = self.items[index]
        here = traj.next_start().position_m
        cx, cy, z_loiter = self._position(item, here, here_allowed=False)
        radius, clockwise, turns = abs(item.param3), item.param3 > 0.0, float(item.param1)
        dx, dy = here[0] - cx, here[1] - cy
        dist = math.hypot(dx, dy)
        if dist <= self.defaults.centre_fraction * radius:
            bearing = math.pi / 2.0                     # at the centre: enter due north
        else:
            bearing = math.atan2(dy, dx)
        entry = (cx + radius * math.cos(bearing), cy + radius * math.sin(bearing), z_loiter)
        traj.append(LineTo(traj.next_start(), entry, rates["cruise"], **self._limits()))
        reached = traj.end_time_s
        speed = rates["cruise"]
        lap = 2.0 * math.pi * radius / speed
        z_next = self._next_altitude(index, here)
        climb = 0.0 if z_next is None else (z_next - z_loiter) / (turns * lap)
        circle = Circle(traj.next_start(), (cx, cy), radius, speed, climb_rate_m_s=climb,
                        clockwise=clockwise, turns=turns, ramp_s=self.defaults.circle_ramp_s)
        t_circle = traj.end_time_s
        traj.append(circle)
        info = CircleInfo(
            seq=item.seq, centre_enu_m=(cx, cy), radius_m=radius, clockwise=clockwise,
            speed_m_s=speed, turns=turns, climb_rate_m_s=climb,
            ramp_s=self.defaults.circle_ramp_s, z_start_m=z_loiter,
            z_end_m=float(circle.end().position_m[2]), start_angle_rad=bearing,
            start_time_s=t_circle, end_time_s=traj.end_time_s, lap_period_s=lap,
            segment=circle)
        return reached, info

    def _next_altitude(self, index: int, here) -> float | None:
        """Altitude [m ENU] of the next NAV item after `index` if it has one we climb to."""
        for item in self.items[index + 1:]:
            if item.command == M.MAV_CMD_DO_CHANGE_SPEED:
                continue
            if item.command in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TURNS):
                return self._position(item, here, here_allowed=False)[2]
            return None
        return None

    def _fly_to_land_point(self, traj: Trajectory, item: MissionItem, rates: dict) -> None:
        here = traj.next_start().position_m
        x, y, _ = self._position(item, here, here_allowed=True)
        if x is not None:
            self._line(traj, (x, y, float(here[2])), rates["cruise"])

    def _return_home(self, traj: Trajectory, rates: dict) -> None:
        here = traj.next_start().position_m
        safe_z = max(float(here[2]), float(self.home_enu_m[2]) + self.defaults.rtl_altitude_m)
        if safe_z > here[2] + _MIN_MOVE_M:
            traj.append(Takeoff(traj.next_start(), safe_z, rates["climb"],
                                **self._limits()))
        self._line(traj, (float(self.home_enu_m[0]), float(self.home_enu_m[1]), safe_z),
                   rates["cruise"])

    def _change_speed(self, item: MissionItem, rates: dict) -> None:
        speed = float(item.param2)
        if speed == -1.0:
            return
        key = {M.SPEED_TYPE_CLIMB_SPEED: "climb",
               M.SPEED_TYPE_DESCENT_SPEED: "descent"}.get(int(item.param1), "cruise")
        default = {"cruise": self.defaults.cruise_speed_m_s,
                   "climb": self.defaults.climb_rate_m_s,
                   "descent": self.defaults.land_rate_m_s}[key]
        rates[key] = default if speed == -2.0 else speed

    def _position(self, item: MissionItem, here, here_allowed: bool):
        """(x, y, z) ENU [m] of an item; x = y = None when it means "here"."""
        x_here, y_here = float(here[0]), float(here[1])
        if item.is_global:
            lat, lon = item.lat_deg, item.lon_deg
            is_here = here_allowed and (math.isnan(lat) or math.isnan(lon)
                                        or (item.x == 0 and item.y == 0))
            if is_here:
                lat, lon, _ = self._local.to_geodetic(x_here, y_here, 0.0)
            alt = item.z + (self._home_alt_amsl if item.frame in RELATIVE_ALT_FRAMES else 0.0)
            e, n, u = self._local.to_enu(lat, lon, alt)
        else:   # LOCAL_NED: metres north, east, down from the origin
            is_here = here_allowed and (math.isnan(item.x) or math.isnan(item.y))
            e, n, u = ned_to_enu((float(item.x), float(item.y), float(item.z)))
        return (None, None, u) if is_here else (e, n, u)

    # -- feasibility ----------------------------------------------------------------------
    def problem(self, fence_horizontal_m: float = 0.0,
                fence_vertical_m: float = 0.0) -> tuple[int, int, str] | None:
        """The first item that cannot be flown from this home, as (seq,
        MAV_MISSION_RESULT, a status text naming the item and the figure), or None.

        An item below the home's ground (a QGC WPL home row at 0 m AMSL, uploaded by
        MAVProxy as item 0, is one: a waypoint hundreds of metres underground) is
        INVALID_PARAM7; with a geofence (limits > 0, as the failsafe's) an item farther
        from home than ``fence_horizontal_m`` (a circle's centre plus its radius) is
        INVALID_PARAM5_X, higher above it than ``fence_vertical_m`` INVALID_PARAM7.
        LAND's altitude is not used (it lands on the home's ground), and a "here"
        position is home's."""
        hx, hy, hz = map(float, self.home_enu_m)
        for item in self.items:
            if item.command not in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TURNS,
                                    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND):
                continue
            x, y, z = self._position(item, self.home_enu_m, here_allowed=item.command in (
                M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND))
            height = z - hz
            if item.command != M.MAV_CMD_NAV_LAND:
                if height < -_GROUND_TOLERANCE_M:
                    return (item.seq, M.MAV_MISSION_INVALID_PARAM7,
                            f"Item {item.seq}: {-height:.0f} m below home, refused")
                if 0 < fence_vertical_m < height:
                    return (item.seq, M.MAV_MISSION_INVALID_PARAM7,
                            f"Item {item.seq}: {height:.0f} m above home > fence "
                            f"{fence_vertical_m:g} m")
            if x is None or fence_horizontal_m <= 0:
                continue
            reach = math.hypot(x - hx, y - hy) + (
                abs(item.param3) if item.command == M.MAV_CMD_NAV_LOITER_TURNS else 0.0)
            if reach > fence_horizontal_m:
                return (item.seq, M.MAV_MISSION_INVALID_PARAM5_X,
                        f"Item {item.seq}: {reach:.0f} m from home > fence "
                        f"{fence_horizontal_m:g} m")
        return None

    # -- running ------------------------------------------------------------------------------
    def _require_started(self) -> Trajectory:
        if self._traj is None:
            raise RuntimeError("MissionExecutor.start() has not been called")
        return self._traj

    def flat(self, t_s: float) -> FlatOutput:
        """The reference at t_s [s, simulated]; moves the executor's clock to t_s."""
        traj = self._require_started()
        if t_s > self._now:
            self._now = float(t_s)
        return traj.flat(t_s)

    @property
    def trajectory(self) -> Trajectory:
        """The planned chain (evaluate it at any time without moving the clock)."""
        return self._require_started()

    @property
    def schedule(self) -> tuple[ItemWindow, ...]:
        """Start, reached and end times of every planned item."""
        return self._windows

    @property
    def circles(self) -> tuple[CircleInfo, ...]:
        """Every planned LOITER_TURNS circle, in order."""
        return self._circles

    @property
    def circle_info(self) -> CircleInfo | None:
        """The circle of the current LOITER_TURNS item, or of the last one begun; None
        before the first."""
        latest = None
        for c in self._circles:
            window = next(w for w in self._windows if w.seq == c.seq)
            if window.start_s <= self._now:
                latest = c
        return latest

    @property
    def current_seq(self) -> int:
        """The item being flown: the first whose window has not ended (or the last one);
        0 for an empty mission."""
        w = self._windows
        if not w:
            return self.items[0].seq if self.items else 0
        while self._current_index < len(w) - 1 and w[self._current_index].end_s <= self._now:
            self._current_index += 1
        return w[self._current_index].seq

    def pop_reached(self) -> list[int]:
        """Sequence numbers of the items reached since the last call, in order."""
        out = []
        w = self._windows
        while self._reached_index < len(w) and w[self._reached_index].reached_s <= self._now:
            out.append(w[self._reached_index].seq)
            self._reached_index += 1
        return out

    @property
    def end_time_s(self) -> float:
        """When the reference comes to its final rest [s]."""
        return self._require_started().end_time_s

    @property
    def finished(self) -> bool:
        """The last planned item is done and the reference is at rest."""
        return self._traj is not None and self._now >= self._traj.end_time_s

    @property
    def landing(self) -> bool:
        """True from the start of the final descent (LAND, RTL) on, also once the
        reference is on the ground: touchdown is the commander's to detect."""
        return self._now >= self._landing_from

    @property
    def ends_on_ground(self) -> bool:
        """The planned mission ends with a landing (LAND or RTL)."""
        return math.isfinite(self._landing_from)
