# navigator.py - the reference the controller tracks, for each flight mode
"""Where the vehicle should be: one reference source at a time, switched without a step.

Hold, takeoff, land and return-to-launch are short trajectories built here; a mission
is its executor; offboard is an ``OffboardReference`` that follows the setpoints. Every
switch starts the new source from the reference the old one gives at that instant
(position, velocity, acceleration), so the reference never jumps, except on the
ground, where a fresh start begins at the estimated position at rest, and in the
altitude hold, which leaves the horizontal position free: it takes it from the
estimate (passed in every cycle, ``observe``), a step of the tracking error at entry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.control.trajectory import FlatOutput, Hold, Land, LineTo, Takeoff, Trajectory
from autopilot.offboard import OffboardReference

__all__ = ["NavigatorSettings", "Navigator", "TAKEOFF_HEIGHT_RANGE_M"]

OFFBOARD_FLOOR_M = 0.1     # offboard references end this far below home at the lowest


#: Takeoff height above home a command or MIS_TAKEOFF_ALT may ask for [m]: at least 1 m,
#: above the 0.5 m airborne height; at most 100 m.
TAKEOFF_HEIGHT_RANGE_M = (1.0, 100.0)


@dataclass(frozen=True)
class NavigatorSettings:
    """Speeds and heights of the built-in manoeuvres (PX4's MPC_*/RTL_* in spirit)."""

    takeoff_altitude_m: float = 2.5      # above home, when a takeoff gives none
    climb_rate_m_s: float = 1.0
    descent_rate_m_s: float = 0.5
    cruise_speed_m_s: float = 5.0
    rtl_altitude_m: float = 10.0         # above home


class _HorizontalFree:
    """A plan whose horizontal position is wherever the vehicle is (PX4's altitude mode
    with the sticks centred): height, heading and the plan's braking velocity are kept,
    the horizontal position error is always zero, so nothing pulls the vehicle back."""

    def __init__(self, plan: Trajectory, position_m):
        self.plan = plan
        self.position_m = np.array(position_m, dtype=float)

    def flat(self, t_s: float) -> FlatOutput:
        f = self.plan.flat(t_s)
        p = f.position_m.copy()
        p[:2] = self.position_m[:2]
        return FlatOutput(p, f.velocity_m_s, f.acceleration_m_s2, f.jerk_m_s3, f.yaw_rad,
                          f.yaw_rate_rad_s)


class Navigator:
    """Holds the active reference source and answers ``flat(t)``."""

    def __init__(self, settings: NavigatorSettings):
        self.settings = settings
        self.home_m = np.zeros(3)            # local ENU [m]
        self._source = None                  # Trajectory or MissionExecutor
        self.mission = None                  # the executor while a mission flies
        self.landing = False                 # True while the source ends on the ground
        self.takeoff_done_s = math.inf       # when the takeoff's climb ends (its hold starts)
        self.current: FlatOutput | None = None  # the reference `advance` gave last

    def advance(self, t_s: float) -> FlatOutput | None:
        """The reference at `t_s`: the one call that moves the source's clock (a
        mission's current item, an offboard reference's state) to `t_s`. The flight
        core calls it once per frame; everything else reads `peek` or `current`."""
        ref = None if self._source is None else self._source.flat(t_s)
        self.current = ref
        return ref

    def configure(self, settings: NavigatorSettings) -> None:
        self.settings = settings

    def set_home(self, position_m) -> None:
        """Home [m, local ENU]: the reference heights of takeoff, landing and RTL."""
        self.home_m = np.array(position_m, dtype=float)

    def peek(self, t_s: float) -> FlatOutput | None:
        """The planned reference at any time, moving no clock."""
        if self._source is None:
            return None
        if self.mission is not None:
            return self.mission.trajectory.flat(t_s)
        if isinstance(self._source, OffboardReference):
            return self._source.peek(t_s)
        return self._source.flat(t_s)

    @property
    def follows_estimate_horizontally(self) -> bool:
        """The reference's horizontal position is the estimate's (the altitude hold)."""
        return isinstance(self._source, _HorizontalFree)

    def observe(self, position_m) -> None:
        """The estimated position [m ENU], every cycle (the altitude hold follows it)."""
        if isinstance(self._source, _HorizontalFree):
            self._source.position_m[:] = position_m

    def _start(self, t_s: float, position_m) -> FlatOutput:
        """Where a new source starts: the current reference, or `position_m` at rest."""
        if self._source is None or position_m is not None:
            return FlatOutput.at_rest(position_m if position_m is not None else self.home_m)
        return self._source.flat(t_s)

    def _use(self, source, mission=None) -> None:
        """Make `source` the reference (a mission's executor is both); nothing lands or
        takes off until the method that built it says so."""
        self._source, self.mission, self.landing = source, mission, False
        self.takeoff_done_s = math.inf

    def _trajectory(self, t_s: float, start: FlatOutput) -> Trajectory:
        traj = Trajectory(start, start_time_s=t_s)
        self._use(traj)
        return traj

    def hold(self, t_s: float, ground_position_m=None) -> None:
        """Stop smoothly and stay (or sit at `ground_position_m`, on the ground)."""
        traj = self._trajectory(t_s, self._start(t_s, ground_position_m))
        traj.append(Hold(traj.next_start()))

    def altitude_hold(self, t_s: float, position_m, ground_position_m=None) -> None:
        """Stop climbing or sinking smoothly and keep the height; horizontally brake and
        then go wherever the vehicle drifts (`position_m`: the estimate now)."""
        self.hold(t_s, ground_position_m)
        self._source = _HorizontalFree(self._source, position_m)

    def offboard(self, t_s: float, setpoint, ground_position_m=None) -> None:
        """Follow offboard setpoints from where the reference is, starting with `setpoint`."""
        s = self.settings
        # The floor (a little below home) keeps a descending setpoint from winding the
        # height error up on the ground, and still lets the reference reach home.
        ref = OffboardReference(self._start(t_s, ground_position_m), t_s, s.cruise_speed_m_s,
                                s.climb_rate_m_s, s.descent_rate_m_s,
                                floor_z_m=float(self.home_m[2]) - OFFBOARD_FLOOR_M)
        ref.set(setpoint, t_s)
        self._use(ref)

    def set_offboard(self, setpoint, t_s: float) -> None:
        """A new offboard setpoint (ignored unless offboard is flying)."""
        if isinstance(self._source, OffboardReference):
            self._source.set(setpoint, t_s)

    def takeoff(self, t_s: float, altitude_m: float | None, ground_position_m=None) -> None:
        """Climb vertically to `altitude_m` above home (default from the settings), hold."""
        s = self.settings
        alt = s.takeoff_altitude_m if altitude_m is None else altitude_m
        traj = self._trajectory(t_s, self._start(t_s, ground_position_m))
        traj.append(Takeoff(traj.next_start(), self.home_m[2] + alt, s.climb_rate_m_s))
        self.takeoff_done_s = traj.append(Hold(traj.next_start()))

    def land(self, t_s: float) -> None:
        """Descend where the reference is, to the home height."""
        traj = self._trajectory(t_s, self._start(t_s, None))
        traj.append(Land(traj.next_start(), self.settings.descent_rate_m_s, self.home_m[2]))
        self.landing = True

    def return_to_launch(self, t_s: float) -> None:
        """Climb to the RTL height if below it, fly home, land."""
        s = self.settings
        traj = self._trajectory(t_s, self._start(t_s, None))
        here = traj.next_start().position_m
        safe_z = max(here[2], self.home_m[2] + s.rtl_altitude_m)
        if safe_z > here[2] + 0.01:
            traj.append(LineTo(traj.next_start(), (here[0], here[1], safe_z), s.climb_rate_m_s))
        home_above = (self.home_m[0], self.home_m[1], safe_z)
        if math.dist(traj.next_start().position_m, home_above) > 0.01:
            traj.append(LineTo(traj.next_start(), home_above, s.cruise_speed_m_s))
        traj.append(Land(traj.next_start(), s.descent_rate_m_s, self.home_m[2]))
        self.landing = True

    def restart_mission(self, t_s: float, seq: int) -> None:
        """Re-plan the mission in flight from item `seq`, starting where the reference is
        (a new mission uploaded, or MISSION_SET_CURRENT)."""
        if self.mission is not None:
            self.mission.start(t_s, self._start(t_s, None), seq=seq)

    def fly_mission(self, t_s: float, executor, ground_position_m=None) -> None:
        """Hand the reference to a mission executor, starting where the reference is."""
        executor.start(t_s, self._start(t_s, ground_position_m))
        self._use(executor, mission=executor)

    @property
    def mission_landing(self) -> bool:
        return self.mission is not None and self.mission.landing
