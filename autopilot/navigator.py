# navigator.py - the reference the controller tracks, for each flight mode
"""Where the vehicle should be: one reference source at a time, switched without a step.

Hold, takeoff, land and return-to-launch are short trajectories built here; a mission
is its executor. Every switch starts the new source from the reference the old one
gives at that instant (position, velocity, acceleration), so the reference never jumps,
except on the ground, where a fresh start begins at the estimated position at rest.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.control.trajectory import FlatOutput, Hold, Land, LineTo, Takeoff, Trajectory

__all__ = ["NavigatorSettings", "Navigator"]


@dataclass(frozen=True)
class NavigatorSettings:
    """Speeds and heights of the built-in manoeuvres (PX4's MPC_*/RTL_* in spirit)."""

    takeoff_altitude_m: float = 2.5      # above home, when a takeoff gives none
    climb_rate_m_s: float = 1.0
    descent_rate_m_s: float = 0.5
    cruise_speed_m_s: float = 5.0
    rtl_altitude_m: float = 10.0         # above home


class Navigator:
    """Holds the active reference source and answers ``flat(t)``."""

    def __init__(self, settings: NavigatorSettings):
        self.settings = settings
        self.home_m = np.zeros(3)            # local ENU [m]
        self._source = None                  # Trajectory or MissionExecutor
        self.mission = None                  # the executor while a mission flies
        self.landing = False                 # True while the source ends on the ground

    def flat(self, t_s: float) -> FlatOutput | None:
        """The reference now (this advances a mission's clock)."""
        return None if self._source is None else self._source.flat(t_s)

    def peek(self, t_s: float) -> FlatOutput | None:
        """The planned reference at any time, without advancing anything."""
        if self._source is None:
            return None
        plan = self._source if self.mission is None else self.mission.trajectory
        return plan.flat(t_s)

    def _start(self, t_s: float, position_m) -> FlatOutput:
        """Where a new source starts: the current reference, or `position_m` at rest."""
        if self._source is None or position_m is not None:
            return FlatOutput.at_rest(position_m if position_m is not None else self.home_m)
        return self._source.flat(t_s)

    def _trajectory(self, t_s: float, start: FlatOutput) -> Trajectory:
        traj = Trajectory(start, start_time_s=t_s)
        self._source, self.mission, self.landing = traj, None, False
        return traj

    def hold(self, t_s: float, ground_position_m=None) -> None:
        """Stop smoothly and stay (or sit at `ground_position_m`, on the ground)."""
        traj = self._trajectory(t_s, self._start(t_s, ground_position_m))
        traj.append(Hold(traj.next_start()))

    def takeoff(self, t_s: float, altitude_m: float | None, ground_position_m=None) -> None:
        """Climb vertically to `altitude_m` above home (default from the settings), hold."""
        s = self.settings
        alt = s.takeoff_altitude_m if altitude_m is None else altitude_m
        traj = self._trajectory(t_s, self._start(t_s, ground_position_m))
        traj.append(Takeoff(traj.next_start(), self.home_m[2] + alt, s.climb_rate_m_s))
        traj.append(Hold(traj.next_start()))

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

    def fly_mission(self, t_s: float, executor, ground_position_m=None) -> None:
        """Hand the reference to a mission executor, starting where the reference is."""
        executor.start(t_s, self._start(t_s, ground_position_m))
        self._source, self.mission, self.landing = executor, executor, False

    @property
    def mission_landing(self) -> bool:
        return self.mission is not None and self.mission.landing
