# commander.py - arming, flight modes, commands and the landed state (no I/O)
"""The vehicle's state machine: what the pilot asked for and what is allowed.

Commands arrive as (command id, params) from COMMAND_LONG or COMMAND_INT and each gets
one MAV_RESULT (the app sends the COMMAND_ACK). Refusals say why in a status text.
Unused parameters may be NaN (MAVSDK sends them so). Flight logic runs on the
simulated clock passed in as `t_s`.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from autopilot.failsafe import (FELT_M_S2, Action, Condition, FailsafeMonitor,
                                FailsafeSettings, Situation)
from autopilot.links.mavlink import mavlink
from autopilot.messages import StateEstimate
from autopilot.modes import FlightMode, mode_from_custom
from autopilot.navigator import TAKEOFF_HEIGHT_RANGE_M, Navigator

__all__ = ["Commander", "CommanderSettings", "FORCE_DISARM_MAGIC", "InvalidParam",
           "command_param", "command_integer"]

FORCE_DISARM_MAGIC = 21196   # param2 of ARM_DISARM that overrides the checks (MAVLink spec)
# Landed: the reference is on the ground and, low-passed over LANDED_FILTER_S (GPS
# velocity noise is ~0.1 m/s per axis), the vehicle is within LANDED_HEIGHT_M of home,
# sinks slower than LANDED_VZ_M_S and drifts slower than LANDED_VXY_M_S, for
# LANDED_TIME_S (PX4's land detector has the same shape: LNDMC_Z_VEL_MAX, _XY_VEL_MAX).
# Or, as PX4's land detector sees it without trusting the height (a GPS-grade estimate
# can be 0.5 m off after a flight: the vehicle then sat on the ground, the controller
# pushing down at idle, for 150 s), the collective thrust has stayed below
# LANDED_THRUST_SHARE of hover (LNDMC_LOW_T_THR): no vehicle in the air holds still so.
LANDED_FILTER_S = 0.5
LANDED_HEIGHT_M = 0.3
LANDED_THRUST_SHARE = 0.3
LANDED_VZ_M_S = 0.2
LANDED_VXY_M_S = 1.0
LANDED_TIME_S = 1.0
AIRBORNE_HEIGHT_M = 0.5      # above home: in the air
# Crash (ArduPilot's crash check, FS_CRASH_CHECK, in this vehicle's terms): in the air by
# the landed detector, yet within CRASH_HEIGHT_M of home and as still as a landed vehicle,
# while the reference is more than CRASH_BELOW_REF_M above: the vehicle is on the ground
# where nobody asked it to be (a stopped rotor brought it down and the controller pushes
# at full thrust against the ground). For CRASH_TIME_S (ArduPilot's 2 s) -> disarm. The
# height bound is loose (a GPS-grade estimate can put the ground 0.8 m above home): a
# vehicle that sits still 1 m below its reference this low cannot fly anyway.
# Or, as low and as still, the accelerometer (low-passed like the rest) reads its push
# more than CRASH_TILT_DEG from body up (ArduPilot's 30 deg, there of attitude error): a
# heavy vehicle blown over at lift-off in a gusty 8 m/s wind lay at 35 deg with one rotor
# at full speed for 8 s. Only that low: holding station against a strong wind, thrust
# and drag together balance gravity, so the accelerometer reads the tilt as well.
# Or, as low and as still, some rotors held at their maximum speed and not all: the law
# out of torque against the ground (the PID cascade on motors 3x slower than it was
# tuned for tipped at lift-off and lay at 28.7 deg, under the tilt bound, two rotors at
# full speed for 8 s until "no takeoff" disarmed it). All of them there is a vehicle
# too heavy to lift: level, left to the no-takeoff check, as PX4 leaves it.
CRASH_HEIGHT_M = 1.0
CRASH_BELOW_REF_M = 1.0
CRASH_TILT_DEG = 30.0
CRASH_TIME_S = 2.0
_COS_CRASH_TILT = math.cos(math.radians(CRASH_TILT_DEG))
IDLE_LOOKAHEAD_S = 0.5         # a reference climbing more than ...
IDLE_CLIMB_M = 0.01            # ... this within that time ends idling

MAV = mavlink


@dataclass(frozen=True)
class CommanderSettings:
    """Failsafe timings (PX4's COM_* parameters): on the simulated clock, but for the
    offboard setpoint loss, which the caller times on the wall clock."""

    auto_disarm_s: float = 2.0          # disarm this long after landing (COM_DISARM_LAND)
    preflight_disarm_s: float = 10.0    # armed on the ground without taking off (COM_DISARM_PRFLT)
    offboard_loss_s: float = 1.0        # no setpoint this long: leave offboard (COM_OF_LOSS_T);
                                        # timed by the caller on the wall clock (link liveness)
    crash_check: int = 1                # 1: disarm on a crash, 0: off (ArduPilot FS_CRASH_CHECK)
    failsafe: FailsafeSettings = field(default_factory=FailsafeSettings)


#: Modes that fly to or hold a position: refused while the position is lost (PX4's mode
#: requirements); Land (then a descent) and Altitude need only the height.
_NEEDS_POSITION = frozenset((FlightMode.POSCTL, FlightMode.OFFBOARD, FlightMode.AUTO_TAKEOFF,
                             FlightMode.AUTO_LOITER, FlightMode.AUTO_MISSION,
                             FlightMode.AUTO_RTL))
_FAILSAFE_MODES = {Action.HOLD: FlightMode.AUTO_LOITER, Action.RETURN: FlightMode.AUTO_RTL,
                   Action.LAND: FlightMode.AUTO_LAND, Action.DESCEND: FlightMode.AUTO_LAND}


class Commander:
    """Arming state, flight mode and landed state; turns commands into navigator actions.

    Parameters
    ----------
    navigator : the reference source it switches.
    make_executor : builds a mission executor from (items, origin) when a mission starts.
    estimator_name : named in the arming message.
    settings : failsafe timings.
    """

    def __init__(self, navigator: Navigator, make_executor: Callable,
                 estimator_name: str = "unknown",
                 settings: CommanderSettings = CommanderSettings()):
        self.nav = navigator
        self.settings = settings
        self.estimator_name = estimator_name
        self.make_executor = make_executor
        self.armed = False
        self.mode = FlightMode.AUTO_LOITER
        self.on_ground = True
        self.home_set = False
        self.mission_items: tuple = ()
        self.origin = None                 # the estimator's geodetic origin, once known
        self.status = deque(maxlen=32)     # (MAV_SEVERITY, text) for STATUSTEXT
        self._estimate: StateEstimate | None = None
        self._still_since: float | None = None
        self._filtered = None              # low-passed (height, vz, speed, thrust, accel)
        self._filter_time: float | None = None
        self._landed_at: float | None = None
        self._crashed_since: float | None = None   # when the crash check's conditions began
        self._pending_takeoff_alt: float | None = None
        self._setpoint = None                # the newest offboard setpoint
        self._streaming = False              # the caller's judgement: one came within
                                             # offboard_loss_s (wall clock, link liveness)
        self._armed_at: float | None = None  # arming time while not yet airborne [s]
        self.failsafe = FailsafeMonitor(settings.failsafe)
        self.failsafe_action: Action | None = None  # the action in force (None: none, or
                                                    # the pilot took over since)
        self.descending = False      # landing without position: no horizontal feedback
        self.terminated = False      # flight terminated: no arming until a restart
        self._control_unfit: str | None = None   # why the control law cannot fly now

    # -- what the rest of the autopilot reads -------------------------------------
    @property
    def landed_state(self) -> int:
        if self.on_ground:
            return MAV.MAV_LANDED_STATE_ON_GROUND
        if self.nav.landing or self.nav.mission_landing:
            return MAV.MAV_LANDED_STATE_LANDING
        if self.mode is FlightMode.AUTO_TAKEOFF:
            return MAV.MAV_LANDED_STATE_TAKEOFF
        return MAV.MAV_LANDED_STATE_IN_AIR

    def motors_idle(self, t_s: float) -> bool:
        """Armed on the ground and not about to climb: spin at idle, do not run the LQR.

        Looks IDLE_LOOKAHEAD_S ahead, so a takeoff starting from rest spools up at once.
        """
        if not (self.armed and self.on_ground):
            return False
        ahead = self.nav.peek(t_s + IDLE_LOOKAHEAD_S)
        return ahead is None or ahead.position_m[2] <= self.nav.home_m[2] + IDLE_CLIMB_M

    def say(self, severity: int, text: str) -> None:
        self.status.append((severity, text))

    @property
    def system_status(self) -> int:
        """HEARTBEAT's MAV_STATE: terminated, critical while a failsafe condition beyond a
        warning holds (or its action is in force), else active when armed, standby."""
        if self.terminated:
            return MAV.MAV_STATE_FLIGHT_TERMINATION
        if self.failsafe_action is not None or self.failsafe.active - {Condition.BATTERY_LOW}:
            return MAV.MAV_STATE_CRITICAL
        return MAV.MAV_STATE_ACTIVE if self.armed else MAV.MAV_STATE_STANDBY

    # -- commands -------------------------------------------------------------------
    def handle_command(self, command: int, params: list[float], t_s: float) -> int:
        """Act on one command; returns its MAV_RESULT."""
        handler = {
            MAV.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            MAV.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            MAV.MAV_CMD_NAV_LAND: lambda p, t: self.set_mode(FlightMode.AUTO_LAND, t),
            MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                lambda p, t: self.set_mode(FlightMode.AUTO_RTL, t),
            MAV.MAV_CMD_MISSION_START: lambda p, t: self.set_mode(FlightMode.AUTO_MISSION, t),
            MAV.MAV_CMD_DO_SET_MODE: self._do_set_mode,
        }.get(command)
        if handler is None:
            return MAV.MAV_RESULT_UNSUPPORTED
        mode_before = self.mode
        try:
            result = handler(params, t_s)
            if result == MAV.MAV_RESULT_ACCEPTED and self.mode is not mode_before:
                self.failsafe_action = None    # the pilot took over from the failsafe
            return result
        except InvalidParam as bad:
            # MAV_RESULT_DENIED: supported, but invalid parameters (the MAVLink spec)
            self.say(MAV.MAV_SEVERITY_WARNING, f"Command {command} denied: {bad}")
            return MAV.MAV_RESULT_DENIED

    def _arm_disarm(self, p, t_s) -> int:
        force = command_param(p[1]) == FORCE_DISARM_MAGIC
        if command_param(p[0]) == 1.0:
            return self.arm(t_s)
        if command_param(p[0]) == 0.0:
            return self.disarm(t_s, force)
        return MAV.MAV_RESULT_DENIED

    def arm(self, t_s: float) -> int:
        if self.armed:
            return MAV.MAV_RESULT_ACCEPTED
        if self.terminated:
            self.say(MAV.MAV_SEVERITY_CRITICAL, "Arming denied: flight terminated, restart")
            return MAV.MAV_RESULT_DENIED
        refusal = self.failsafe.arming_refusal() or self._control_unfit
        if refusal is not None:
            self.say(MAV.MAV_SEVERITY_CRITICAL, f"Arming denied: {refusal}")
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        est = self._estimate
        if est is None or not est.healthy:
            self.say(MAV.MAV_SEVERITY_CRITICAL, "Arming denied: estimate not healthy yet")
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        if not self.on_ground:
            self.say(MAV.MAV_SEVERITY_CRITICAL, "Arming denied: not on the ground")
            return MAV.MAV_RESULT_DENIED
        self.armed = True
        self._armed_at = t_s
        self.failsafe.reset_flight()
        self.failsafe_action = None
        self.descending = False
        self.nav.set_home(est.position_m)
        self.home_set = True
        self.say(MAV.MAV_SEVERITY_INFO, f"Armed (estimator {self.estimator_name})")
        # A mode chosen while disarmed starts now (PX4: arm in Mission or Takeoff).
        self._enter(self.mode, t_s)
        return MAV.MAV_RESULT_ACCEPTED

    def disarm(self, t_s: float, force: bool = False, reason: str = "") -> int:
        if not self.armed:
            return MAV.MAV_RESULT_ACCEPTED
        if not self.on_ground and not force:
            self.say(MAV.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return MAV.MAV_RESULT_DENIED
        self.armed = False
        self._armed_at = None
        self.descending = False
        self.failsafe_action = None
        self.say(MAV.MAV_SEVERITY_INFO, "Disarmed" + (f" ({reason})" if reason else ""))
        if self.mode in (FlightMode.AUTO_MISSION, FlightMode.AUTO_LAND, FlightMode.AUTO_RTL,
                         FlightMode.AUTO_TAKEOFF):
            self.mode = FlightMode.AUTO_LOITER
        return MAV.MAV_RESULT_ACCEPTED

    def _takeoff(self, p, t_s) -> int:
        # param7 is the altitude AMSL (PX4); NaN: the default takeoff height.
        alt_amsl = command_param(p[6])
        height = None
        if alt_amsl is not None and self.origin is not None:
            height = alt_amsl - self.origin[2] - float(self.nav.home_m[2])
            lo, hi = TAKEOFF_HEIGHT_RANGE_M
            if height > hi:
                raise InvalidParam(f"takeoff to {height:.3g} m, above {hi:g} m")
            height = max(lo, height)   # PX4 too: never below the minimum clearance
        self._pending_takeoff_alt = height
        return self.set_mode(FlightMode.AUTO_TAKEOFF, t_s)

    def _do_set_mode(self, p, t_s) -> int:
        base, main = command_integer(p[0]), command_integer(p[1])
        sub = command_integer(p[2]) or 0
        if base is None or not base & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or main is None:
            self.say(MAV.MAV_SEVERITY_WARNING, "Mode change denied: use PX4 custom modes")
            return MAV.MAV_RESULT_DENIED
        mode = mode_from_custom(main, sub)
        if mode is None:
            self.say(MAV.MAV_SEVERITY_WARNING,
                     f"Mode change denied: mode {main}/{sub} not supported")
            return MAV.MAV_RESULT_DENIED  # a known command with a mode we do not fly
        return self.set_mode(mode, t_s)

    def terminate(self, t_s: float, text: str) -> None:
        """Flight termination: motors off and disarmed now, in the air or not; no arming
        until the autopilot restarts (MAV_CMD_DO_FLIGHTTERMINATION's meaning)."""
        self.say(MAV.MAV_SEVERITY_EMERGENCY, text)
        if self.armed:
            self.on_ground = True    # falling, not flying: nothing is controlled any more
            self.disarm(t_s, force=True, reason="flight terminated")
        self.terminated = True

    def mission_problem(self, items) -> tuple[int, int, str] | None:
        """Why `items` cannot be flown from home, inside the geofence:
        (seq, MAV_MISSION_RESULT, status text) of the first bad item; None when they
        can, or when home is not known yet (then checked again at the mission's start)."""
        if self.origin is None or not self.home_set or not items:
            return None
        fs = self.settings.failsafe
        return self.make_executor(items, self.origin, self.nav.home_m).problem(
            fs.fence_horizontal_m, fs.fence_vertical_m)

    def set_mode(self, mode: FlightMode, t_s: float) -> int:
        if self.descending and mode in _NEEDS_POSITION:
            self.say(MAV.MAV_SEVERITY_WARNING, f"{mode.label} denied: no position")
            return MAV.MAV_RESULT_DENIED
        if mode is FlightMode.AUTO_MISSION and not self.mission_items:
            self.say(MAV.MAV_SEVERITY_WARNING, "Mission denied: no mission uploaded")
            return MAV.MAV_RESULT_DENIED
        if mode is FlightMode.AUTO_MISSION and mode is not self.mode:
            problem = self.mission_problem(self.mission_items)
            if problem is not None:     # uploaded before home was known
                self.say(MAV.MAV_SEVERITY_CRITICAL, problem[2])
                return MAV.MAV_RESULT_DENIED
        if mode in (FlightMode.AUTO_LAND, FlightMode.AUTO_RTL) and not self.armed:
            self.say(MAV.MAV_SEVERITY_WARNING, f"{mode.label} denied: disarmed")
            return MAV.MAV_RESULT_DENIED
        if mode is FlightMode.OFFBOARD and not (self._setpoint is not None
                                               and self._streaming):
            # PX4 too: stream setpoints first, then switch (else there is nothing to fly).
            self.say(MAV.MAV_SEVERITY_WARNING, "Offboard denied: no setpoints streaming")
            return MAV.MAV_RESULT_TEMPORARILY_REJECTED
        if mode is self.mode:
            # Already there: a resent command (MAVLink resends until it sees the ACK)
            # must not restart the mission or the landing.
            return MAV.MAV_RESULT_ACCEPTED
        self.mode = mode
        if self.armed:
            self._enter(mode, t_s)
        return MAV.MAV_RESULT_ACCEPTED

    def _enter(self, mode: FlightMode, t_s: float) -> None:
        """Give the navigator the source for `mode` (only while armed)."""
        ground = np.array(self._estimate.position_m) if self.on_ground else None
        if mode is FlightMode.AUTO_TAKEOFF:
            self.nav.takeoff(t_s, self._pending_takeoff_alt, ground)
        elif mode is FlightMode.AUTO_MISSION:
            self.nav.fly_mission(t_s, self.make_executor(self.mission_items, self.origin,
                                                         self.nav.home_m), ground)
        elif mode is FlightMode.AUTO_LAND:
            self.nav.land(t_s)
        elif mode is FlightMode.AUTO_RTL:
            self.nav.return_to_launch(t_s)
        elif mode is FlightMode.OFFBOARD:
            self.nav.offboard(t_s, self._setpoint, ground)
        elif mode is FlightMode.ALTCTL:
            self.nav.altitude_hold(t_s, self._estimate.position_m, ground)
        else:
            self.nav.hold(t_s, ground)
        self.say(MAV.MAV_SEVERITY_INFO, f"Mode {mode.label}")

    def offboard_setpoint(self, setpoint, t_s: float) -> None:
        """The newest SET_POSITION_TARGET_LOCAL_NED, parsed (kept in any mode, so that a
        switch to offboard has one; followed at once while offboard flies)."""
        self._setpoint = setpoint
        self._streaming = True
        if self.mode is FlightMode.OFFBOARD and self.armed:
            self.nav.set_offboard(setpoint, t_s)

    @property
    def armable(self) -> bool:
        """Whether arming would pass its checks now (SYS_STATUS's pre-arm bit)."""
        est = self._estimate
        return (not self.armed and est is not None and est.healthy and self.on_ground
                and not self.terminated and self.failsafe.arming_refusal() is None
                and self._control_unfit is None)

    def control_fitness(self, unfit: str | None) -> None:
        """Why the control law in force cannot fly the loop as measured now (the flight
        core's judgement: a loop delay it is not designed for), or None: a pre-arm
        check, as PX4's are (a vehicle in flight flies on)."""
        self._control_unfit = unfit

    # -- every cycle -------------------------------------------------------------------
    def set_origin(self, origin) -> None:
        """The estimator's geodetic origin (lat [deg], lon [deg], alt [m AMSL]), once known."""
        self.origin = tuple(origin)

    def set_mission(self, items: tuple) -> None:
        """The mission items a mission start will fly (a new upload replaces them)."""
        self.mission_items = tuple(items)

    def configure(self, settings: CommanderSettings) -> None:
        self.settings = settings
        self.failsafe.configure(settings.failsafe)

    def update(self, t_s: float, estimate: StateEstimate, reference,
               thrust_share: float | None = None, setpoints_streaming: bool = False,
               wall_s: float = 0.0, gcs_heard_wall_s: float | None = None,
               imu_valid: bool = True, battery_remaining: float | None = None,
               specific_force_flu: tuple | None = None,
               rotor_at_max: int | None = None, torque_pinned: bool = False) -> None:
        """Failsafes, landed detection, auto-disarm, offboard loss, end of takeoff.

        reference: the reference flown last (FlatOutput or None; the flight core gives
        the one of the frame it just flew: this update may switch the source, and the
        new one starts from where the old one was).
        thrust_share: the collective thrust last commanded over hover thrust (None:
        unknown; then only the height tells a landing).
        setpoints_streaming: an offboard setpoint came within offboard_loss_s (the
        caller times it on the wall clock: link liveness).
        wall_s, gcs_heard_wall_s: the wall clock now and when a ground station's HEARTBEAT
        last came (None: never) [s]; imu_valid: this frame carried a finite IMU sample;
        battery_remaining: the newest charge reading [0..1] (None: none);
        specific_force_flu: this frame's accelerometer [m/s^2, body FLU]: the failsafes'
        inputs (`autopilot.failsafe`).
        rotor_at_max: the one rotor (1..4) the last mix held at its maximum alone;
        torque_pinned: the last mix held some rotors there, not all (out of torque).
        """
        self._estimate = estimate
        self._streaming = setpoints_streaming
        situation = Situation(t_s, wall_s, gcs_heard_wall_s, self.armed,
                              self.armed and not self.on_ground,
                              self.mode is FlightMode.AUTO_MISSION, imu_valid, estimate,
                              tuple(self.nav.home_m.tolist()) if self.home_set else None,
                              battery_remaining, specific_force_flu, rotor_at_max)
        for trigger in self.failsafe.update(situation):
            self._act(trigger, t_s)
        for condition in self.failsafe.regained:   # said; the action in force goes on
            self.say(MAV.MAV_SEVERITY_INFO, f"{condition.value.split()[0].title()} regained")
        if not imu_valid or not (estimate.healthy or (self.descending and self.armed)):
            return      # nothing new to judge the flight on (a stale or invalid estimate)
        self.nav.observe(estimate.position_m)
        if self.mode is FlightMode.OFFBOARD and not setpoints_streaming:
            self.say(MAV.MAV_SEVERITY_WARNING, "Offboard setpoints lost: position hold")
            self.set_mode(FlightMode.POSCTL, t_s)
        if self.mode is FlightMode.AUTO_TAKEOFF and self.armed \
                and t_s >= self.nav.takeoff_done_s:
            # PX4: a finished takeoff is Hold. The reference already holds there: only
            # the mode changes, nothing is re-planned.
            self.mode = FlightMode.AUTO_LOITER
            self.say(MAV.MAV_SEVERITY_INFO, f"Takeoff done: mode {self.mode.label}")
        if not self.armed and self.on_ground and not self.home_set:
            # PX4 too: home at the first good position on the ground (reset on arming),
            # so a ground station knows it before the flight.
            self.nav.set_home(estimate.position_m)
            self.home_set = True
        height = estimate.position_m[2] - float(self.nav.home_m[2])
        vx, vy, vz = estimate.velocity_m_s
        fx, fy, fz = specific_force_flu or (0.0, 0.0, 0.0)
        height_lp, vz_lp, vxy_lp, thrust_lp, fx, fy, fz = self._low_pass(
            t_s, (height, vz, math.hypot(vx, vy), 1.0 if thrust_share is None else thrust_share,
                  fx, fy, fz))
        # Without position the horizontal velocity is dead-reckoned: it drifts, and is
        # no sign of flight.
        drifting_ok = self.descending or vxy_lp < LANDED_VXY_M_S
        still = abs(vz_lp) < LANDED_VZ_M_S and drifting_ok
        if self._crashed(t_s, reference, height_lp, still, (fx, fy, fz), torque_pinned):
            return
        if self.on_ground:
            # Airborne takes thrust too: a height estimate that improved during a flight
            # can put the ground 0.8 m above home, and the vehicle sitting there with the
            # controller pushing down is not flying (it toggled Landed 23 times so).
            if self.armed and height > AIRBORNE_HEIGHT_M and thrust_lp >= LANDED_THRUST_SHARE:
                self.on_ground = False
                self._still_since = None
                self._crashed_since = None
                self._armed_at = None
            elif self.armed and self._landed_at is not None \
                    and t_s - self._landed_at >= self.settings.auto_disarm_s:
                self._landed_at = None
                self.disarm(t_s, reason="landed")
            elif self.armed and self._armed_at is not None \
                    and 0 < self.settings.preflight_disarm_s <= t_s - self._armed_at:
                self.disarm(t_s, reason="no takeoff")
            return
        ref_on_ground = reference is not None \
            and reference.position_m[2] <= self.nav.home_m[2] + 1e-3
        down = height_lp < LANDED_HEIGHT_M or thrust_lp < LANDED_THRUST_SHARE
        if ref_on_ground and down and still:
            if self._still_since is None:
                self._still_since = t_s
            elif t_s - self._still_since >= LANDED_TIME_S:
                self.on_ground = True
                self._landed_at = t_s
                self.say(MAV.MAV_SEVERITY_INFO, "Landed")
        else:
            self._still_since = None


    def _crashed(self, t_s: float, reference, height_lp: float, still: bool,
                 force_flu: tuple, pinned: bool) -> bool:
        """The crash check (see CRASH_HEIGHT_M): True once it has disarmed the vehicle.
        force_flu: the low-passed accelerometer [m/s^2, body FLU]; pinned: some rotors
        at their maximum speed, not all (the mixer out of torque)."""
        if not (self.settings.crash_check and self.armed and still
                and height_lp < CRASH_HEIGHT_M):
            self._crashed_since = None
            return False
        fx, fy, fz = force_flu
        felt = math.sqrt(fx * fx + fy * fy + fz * fz)
        lying = felt > FELT_M_S2 and fz < felt * _COS_CRASH_TILT
        below_ref = (not self.on_ground and reference is not None
                     and reference.position_m[2] - self.nav.home_m[2] - height_lp
                     > CRASH_BELOW_REF_M)
        # (idling on the ground, landed, it is not flown: a landing in a 10 m/s wind
        # froze the vehicle at its 30 deg of tilt in the simulator, a false "crash")
        if not ((lying or below_ref or pinned) and not self.motors_idle(t_s)):
            self._crashed_since = None
            return False
        if self._crashed_since is None:
            self._crashed_since = t_s
        if t_s - self._crashed_since < CRASH_TIME_S:
            return False
        self._crashed_since = None
        self.say(MAV.MAV_SEVERITY_CRITICAL, "Crash detected: disarming")
        self.on_ground = True     # it lies there: the landed state says so
        self.disarm(t_s, force=True, reason="crash")
        return True

    def _act(self, trigger, t_s: float) -> None:
        """Carry out a failsafe that has just begun: say it, then its mode change (unless
        an action at least as strong is already in force) or the termination."""
        self.say(trigger.severity, trigger.text)
        action = trigger.action
        if action is Action.WARN or not self.armed:
            return
        if action is Action.TERMINATE:
            self.terminate(t_s, "Flight terminated: motors off")
            return
        if self.failsafe_action is not None and self.failsafe_action >= action:
            return
        if action is Action.DESCEND:
            self.descending = True
        self.failsafe_action = action
        # Already in that mode (landing when the position goes): it flies on as it is.
        self.set_mode(_FAILSAFE_MODES[action], t_s)

    def _low_pass(self, t_s: float, values: tuple) -> tuple:
        """First-order low-pass with time constant LANDED_FILTER_S."""
        if self._filtered is None or self._filter_time is None or t_s <= self._filter_time:
            self._filtered, self._filter_time = values, t_s
            return values
        k = min(1.0, (t_s - self._filter_time) / LANDED_FILTER_S)
        self._filter_time = t_s
        self._filtered = tuple(f + k * (v - f) for f, v in zip(self._filtered, values))
        return self._filtered


class InvalidParam(ValueError):
    """A command parameter that no reading makes valid (infinite, not an integer where
    one is needed, out of range): the command is DENIED and says why."""


#: Integer command parameters travel as float32; past 2^24 they are not exact.
_INTEGER_LIMIT = 2 ** 24


def command_param(x) -> float | None:
    """A command parameter, or None when it is NaN (unused, as MAVSDK sends it);
    InvalidParam when it is infinite."""
    x = float(x)
    if math.isnan(x):
        return None
    if math.isinf(x):
        raise InvalidParam(f"parameter {x} is not finite")
    return x


def command_integer(x) -> int | None:
    """An integer command parameter (a mode, a message id), or None when NaN;
    InvalidParam when it is not a whole number that float32 carries exactly."""
    v = command_param(x)
    if v is None:
        return None
    if v != round(v) or abs(v) > _INTEGER_LIMIT:
        raise InvalidParam(f"parameter {v:g} is not an integer")
    return int(v)
