# failsafe.py - what goes wrong in flight, and what the vehicle does about it (no I/O)
"""The failsafe conditions and their actions, PX4's parameters and meanings.

Each frame the flight core gives `FailsafeMonitor.update` a `Situation` (the estimate,
the battery, the link's liveness, where home is); the monitor says which conditions hold
(`active`) and returns the ones that have just begun, each with the action its
parameters choose. The commander carries an action out as a mode change the ground
station sees (Hold, Return, Land), the same mode a pilot could pick, and a pilot may
pick another afterwards, as PX4 allows (a condition that persists does not fire again;
one that gets worse does). Flight termination is the exception: motors off, disarmed,
and no arming until the autopilot restarts.

Conditions (all timed on the simulated clock but for the datalink, which is a link's
liveness and so a wall-clock matter):

- datalink: a ground station's HEARTBEAT was seen, then none for ``COM_DL_LOSS_T`` s ->
  ``NAV_DLL_ACT`` (0 off, 1 Hold, 2 Return, 3 Land); ``COM_DLL_EXCEPT`` bit 0: a
  mission flies on.
- battery: charge at or below ``BAT_LOW_THR`` warns; ``BAT_CRIT_THR`` ->
  ``COM_LOW_BAT_ACT`` (0 warn, 2 Land, 3 Return at critical and Land at emergency);
  ``BAT_EMERGEN_THR`` -> Land (unless the action is 0). A level counts once the
  readings have stayed at or below it for ``BATTERY_CONFIRM_S`` (one glitched reading
  of 0 % once latched an emergency for good), and is then kept for the flight (a pack
  does not recharge; a sagging voltage that recovers under a lighter load must not
  toggle it).
- position: the estimate's position is not valid (no GPS in use) for
  ``COM_POS_FS_DELAY`` s -> Land without position: descend on the barometric height,
  level, heading held (PX4's Descend).
- geofence: farther than ``GF_MAX_HOR_DIST`` from home horizontally or
  ``GF_MAX_VER_DIST`` above it (0: that limit off) -> ``GF_ACTION`` (0 none, 1 warn,
  2 Hold, 3 Return, 4 terminate, 5 Land).
- estimator: no finite IMU sample for ``IMU_LOSS_S``, or a non-finite attitude or
  height: no mode can fly the vehicle, so flight termination (PX4 too has no fallback
  without attitude); a non-finite horizontal position or velocity alone: Land without
  position (the descent needs only the height).
- attitude (PX4's failure detector): roll beyond ``FD_FAIL_R`` for ``FD_FAIL_R_TTRI`` s
  or pitch beyond ``FD_FAIL_P`` for ``FD_FAIL_P_TTRI`` s -> flight termination: a
  flipped or crashed vehicle never sits with its rotors running. The angles are the
  estimate's, and also the accelerometer's tilt from gravity when it feels more than
  half a g: in flight the specific force is the thrust, along body up, whatever the
  attitude, so it can only point away from body up when the vehicle lies on its side
  (measured: a tumble on a stopped rotor saturated the gyros, the estimate stayed near
  level, and the vehicle lay at 96 deg with its rotors at full speed). PX4 guards this with
  the circuit breaker CBRK_FLIGHTTERM (off by default there); here it is on, since the
  simulator cannot be hurt and a tumbling vehicle under power is the worst outcome.
  (The accelerometer's tilt is no sign in flight when drag is large: holding station
  in a strong wind, thrust and drag together balance gravity. Beyond 60 deg it is,
  since holding that tilt takes twice the weight in thrust.)
- actuator (ours, after ArduPilot's thrust-loss check, which only warns): in the air,
  one rotor held at its maximum speed by the mixer while the other three are below it,
  for ``ACTUATOR_S`` -> Land, kept until disarmed. A rotor that lost thrust is asked
  for more until it is pinned there; a healthy vehicle pins all of them together (a
  climb) or one for a moment (a 10 m/s wind: 1 s at most, measured).
- yaw spin (ours: neither PX4 nor ArduPilot acts on it): in the air, the body yaw rate
  beyond ``YAW_SPIN_RAD_S`` for ``YAW_SPIN_S`` -> Land. The mixer gives yaw up first, so
  a rotor that lost half its thrust spins the vehicle up slowly (measured: 19 rad/s
  20 s after, 35 after 25 s); at the gyros' 35 rad/s (2000 deg/s) range the attitude
  estimate is lost and it tumbled from 5 m. No flight asks for more than a few rad/s.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

from autopilot.links.mavlink import mavlink
from autopilot.messages import StateEstimate

__all__ = ["Action", "Condition", "FailsafeSettings", "Situation", "Trigger",
           "FailsafeMonitor", "IMU_LOSS_S", "YAW_SPIN_RAD_S", "YAW_SPIN_S", "ACTUATOR_S",
           "FELT_M_S2"]

IMU_LOSS_S = 0.2      # no finite IMU sample this long: the attitude is unknown [s]
YAW_SPIN_RAD_S = 10.0  # yaw rate beyond this in the air is a spin [rad/s]: the gyros end
YAW_SPIN_S = 1.0       # at 35, the law never asks for more than ~1; for this long [s]
ACTUATOR_S = 3.0       # one rotor held at its maximum alone this long in the air [s]:
                       # a 10 m/s wind pinned a healthy one for 1 s
FELT_M_S2 = 0.5 * 9.80665   # below this the accelerometer's direction means nothing
BATTERY_CONFIRM_S = 1.0   # a battery level counts once every reading has been at or
                          # below it this long [s]: one bad sample (0 %) must not latch


class Action(enum.IntEnum):
    """What a failsafe does, in increasing severity (a weaker one never replaces a
    stronger one in force)."""

    WARN = 0
    HOLD = 1
    RETURN = 2
    LAND = 3
    DESCEND = 4        # land without position: level, baro height, heading held
    TERMINATE = 5


class Condition(enum.Enum):
    DATALINK = "datalink lost"
    BATTERY_LOW = "battery low"
    BATTERY_CRITICAL = "battery critical"
    BATTERY_EMERGENCY = "battery emergency"
    POSITION = "position lost"
    GEOFENCE = "geofence breached"
    ESTIMATOR = "estimator failed"
    ATTITUDE = "attitude failure"
    YAW_SPIN = "yaw spin"
    ACTUATOR = "actuator at its limit"


@dataclass(frozen=True)
class FailsafeSettings:
    """The failsafe parameters (PX4's names in the comments; defaults PX4's unless said)."""

    datalink_loss_s: float = 10.0          # COM_DL_LOSS_T [s, wall clock]
    datalink_action: int = 2               # NAV_DLL_ACT: DESIGN's default Return (PX4: 0)
    datalink_exceptions: int = 0           # COM_DLL_EXCEPT: bit 0 mission continues
    battery_low: float = 0.15              # BAT_LOW_THR [0..1]
    battery_critical: float = 0.07         # BAT_CRIT_THR
    battery_emergency: float = 0.05        # BAT_EMERGEN_THR
    low_battery_action: int = 3            # COM_LOW_BAT_ACT (PX4: 0, warn only)
    position_loss_s: float = 1.0           # COM_POS_FS_DELAY [s]
    fence_horizontal_m: float = 0.0        # GF_MAX_HOR_DIST [m], 0: off
    fence_vertical_m: float = 0.0          # GF_MAX_VER_DIST [m], 0: off
    fence_action: int = 1                  # GF_ACTION
    fail_roll_deg: float = 60.0            # FD_FAIL_R [deg], 0: off
    fail_pitch_deg: float = 60.0           # FD_FAIL_P [deg], 0: off
    fail_roll_s: float = 0.3               # FD_FAIL_R_TTRI [s]
    fail_pitch_s: float = 0.3              # FD_FAIL_P_TTRI [s]


_DLL_ACTIONS = {1: Action.HOLD, 2: Action.RETURN, 3: Action.LAND}
_FENCE_ACTIONS = {1: Action.WARN, 2: Action.HOLD, 3: Action.RETURN, 4: Action.TERMINATE,
                  5: Action.LAND}


class Situation(NamedTuple):
    """What the failsafes look at in one frame (a named tuple, not a frozen dataclass:
    one is built every frame, and a tuple is built in a third of the time).

    t_s: simulated time [s]; wall_s: wall clock now [s, monotonic]; gcs_heard_wall_s:
    when a ground station's HEARTBEAT last came [s, wall clock], None: never;
    in_air: armed and not on the ground; in_mission: Mission mode; imu_valid: the frame
    carried a finite IMU sample; home_m: home [m, local ENU] (None: not set);
    battery_remaining: charge left [0..1] (None or NaN: no battery monitor);
    specific_force_flu: the frame's accelerometer reading (None: none).
    """

    t_s: float
    wall_s: float
    gcs_heard_wall_s: float | None
    armed: bool
    in_air: bool
    in_mission: bool
    imu_valid: bool
    estimate: StateEstimate | None
    home_m: tuple | None
    battery_remaining: float | None
    specific_force_flu: tuple | None = None   # the frame's accelerometer [m/s^2, body FLU]
    rotor_at_max: int | None = None   # the one rotor (1..4) the mixer holds at its
                                      # maximum speed while the others are below (None)


@dataclass(frozen=True)
class Trigger:
    """A condition that has just begun, what to do about it, and what to say."""

    condition: Condition
    action: Action
    severity: int        # MAV_SEVERITY of the STATUSTEXT
    text: str            # at most 50 characters (STATUSTEXT)


class FailsafeMonitor:
    """Tracks the conditions frame by frame; see the module docstring."""

    def __init__(self, settings: FailsafeSettings = FailsafeSettings()):
        self.settings = settings
        self.active: set[Condition] = set()
        self._since: dict = {}   # when a timed condition (or a tilt axis) began [s]
        self._battery_level = 0                    # 0 ok, 1 low, 2 critical, 3 emergency
        self._battery_below: dict[int, float] = {}  # level -> since when readings are at
                                                    # or below it [s]
        self._imu_valid_s: float | None = None     # the last finite IMU sample [s]
        self.regained: list[Condition] = []        # the link or position back this frame

    def configure(self, settings: FailsafeSettings) -> None:
        self.settings = settings

    def reset_flight(self) -> None:
        """A new flight (armed): timers restart; the battery's level is kept."""
        self._since.clear()
        self.active &= {Condition.BATTERY_LOW, Condition.BATTERY_CRITICAL,
                        Condition.BATTERY_EMERGENCY}

    def arming_refusal(self) -> str | None:
        """Why arming must be refused now (a condition holds), or None."""
        for condition in (Condition.ESTIMATOR, Condition.ATTITUDE, Condition.BATTERY_CRITICAL,
                          Condition.BATTERY_EMERGENCY, Condition.GEOFENCE):
            if condition in self.active:
                return condition.value
        return None

    def update(self, s: Situation) -> list[Trigger]:
        """The conditions at `s`; returns those that began now, with their actions."""
        before = set(self.active)
        triggers: list[Trigger] = []
        self._datalink(s, triggers)
        self._battery(s, triggers)
        est = s.estimate
        if s.imu_valid:
            self._imu_valid_s = s.t_s
        attitude_known = (self._imu_valid_s is not None and s.t_s - self._imu_valid_s < IMU_LOSS_S
                          and est is not None and all(map(math.isfinite, est.euler_rad)))
        height_known = est is not None and math.isfinite(est.position_m[2]) \
            and math.isfinite(est.velocity_m_s[2])
        position_finite = height_known and all(map(math.isfinite, (
            est.position_m[0], est.position_m[1], est.velocity_m_s[0], est.velocity_m_s[1])))
        if not attitude_known or not height_known:   # nothing can fly it: terminate
            action, severity = Action.TERMINATE, mavlink.MAV_SEVERITY_EMERGENCY
            text = ("Estimator failed: no attitude, terminating" if not attitude_known
                    else "Estimator failed: no height, terminating")
        else:                                         # a descent needs only the height
            action, severity = Action.DESCEND, mavlink.MAV_SEVERITY_CRITICAL
            text = "Estimator failed: landing without position"
        self._hold(Condition.ESTIMATOR, self._imu_valid_s is not None
                   and (not attitude_known or not position_finite), s, triggers,
                   action, severity, text)
        self._position(s, triggers, position_finite)
        self._geofence(s, triggers, position_finite)
        if attitude_known:
            self._attitude(s, triggers)
            # kept for the flight once it holds: a failed rotor does not heal, and the
            # landing's own manoeuvres unpin it now and then
            rotor = s.rotor_at_max
            pinned = s.in_air and rotor is not None
            self._hold(Condition.ACTUATOR,
                       pinned or (s.armed and Condition.ACTUATOR in self.active), s,
                       triggers, Action.LAND, mavlink.MAV_SEVERITY_CRITICAL,
                       f"Motor {rotor} at its limit: landing" if pinned else "", ACTUATOR_S)
            spin = est.rates_rad_s[2]
            spinning = s.in_air and abs(spin) > YAW_SPIN_RAD_S
            self._hold(Condition.YAW_SPIN, spinning, s, triggers, Action.LAND,
                       mavlink.MAV_SEVERITY_CRITICAL,
                       f"Yaw spin: {spin:.0f} rad/s, landing" if spinning else "", YAW_SPIN_S)
        new = self.active - before
        self.regained = [c for c in (Condition.DATALINK, Condition.POSITION)
                         if c in before and c not in self.active]
        return [t for t in triggers if t.condition in new]

    # -- one condition each ----------------------------------------------------------
    def _hold(self, condition: Condition, holds: bool, s: Situation, triggers: list,
              action: Action, severity: int, text: str, after_s: float = 0.0) -> None:
        """`condition` is active once `holds` has been true for `after_s` [s]."""
        if not holds:
            self._since.pop(condition, None)
            self.active.discard(condition)
            return
        since = self._since.setdefault(condition, s.t_s)
        if s.t_s - since >= after_s - 1e-9 and condition not in self.active:
            self.active.add(condition)
            triggers.append(Trigger(condition, action, severity, text))

    def _datalink(self, s: Situation, triggers: list) -> None:
        c = self.settings
        action = _DLL_ACTIONS.get(int(c.datalink_action))
        lost = (s.gcs_heard_wall_s is not None
                and s.wall_s - s.gcs_heard_wall_s > c.datalink_loss_s)
        if action is not None and s.in_mission and int(c.datalink_exceptions) & 1:
            action = None          # COM_DLL_EXCEPT: the mission flies on
        if not lost:
            self._hold(Condition.DATALINK, False, s, triggers, Action.WARN, 0, "")
            return
        text = "Datalink lost" + (f": {action.name.lower()}" if action and s.in_air else "")
        self._hold(Condition.DATALINK, True, s, triggers,
                   action if action is not None and s.in_air else Action.WARN,
                   mavlink.MAV_SEVERITY_CRITICAL, text)

    def _battery(self, s: Situation, triggers: list) -> None:
        c = self.settings
        r = s.battery_remaining
        if r is None or not math.isfinite(r):
            return
        reading = 3 if r <= c.battery_emergency else 2 if r <= c.battery_critical \
            else 1 if r <= c.battery_low else 0
        below = self._battery_below
        for lv in (1, 2, 3):
            if reading >= lv:
                below.setdefault(lv, s.t_s)
            else:
                below.pop(lv, None)
        confirmed = [lv for lv, since in below.items()
                     if s.t_s - since >= BATTERY_CONFIRM_S - 1e-9]
        level = max(confirmed, default=0)
        if level <= self._battery_level:
            return                 # a pack does not recharge in flight: levels only rise
        self._battery_level = level
        act = int(c.low_battery_action)
        pct = f"{r * 100:.0f}%"
        for lv, condition in ((1, Condition.BATTERY_LOW), (2, Condition.BATTERY_CRITICAL),
                              (3, Condition.BATTERY_EMERGENCY)):
            if level >= lv and condition not in self.active:
                self.active.add(condition)
        if level == 1:
            triggers.append(Trigger(Condition.BATTERY_LOW, Action.WARN,
                                    mavlink.MAV_SEVERITY_WARNING, f"Battery low: {pct}"))
        elif level == 2:
            action = {2: Action.LAND, 3: Action.RETURN}.get(act, Action.WARN)
            word = {Action.LAND: ", landing", Action.RETURN: ", returning"}.get(action, "")
            triggers.append(Trigger(Condition.BATTERY_CRITICAL,
                                    action if s.in_air else Action.WARN,
                                    mavlink.MAV_SEVERITY_CRITICAL,
                                    f"Battery critical: {pct}{word if s.in_air else ''}"))
        else:
            action = Action.LAND if act in (2, 3) else Action.WARN
            triggers.append(Trigger(Condition.BATTERY_EMERGENCY,
                                    action if s.in_air else Action.WARN,
                                    mavlink.MAV_SEVERITY_EMERGENCY,
                                    f"Battery emergency: {pct}"
                                    + (", landing" if action is Action.LAND and s.in_air
                                       else "")))

    def _position(self, s: Situation, triggers: list, position_finite: bool) -> None:
        est = s.estimate
        lost = s.in_air and position_finite and est is not None and not est.healthy
        self._hold(Condition.POSITION, lost, s, triggers, Action.DESCEND,
                   mavlink.MAV_SEVERITY_CRITICAL, "Position lost: landing on baro height",
                   after_s=self.settings.position_loss_s)

    def _geofence(self, s: Situation, triggers: list, position_finite: bool) -> None:
        c = self.settings
        est = s.estimate
        breach = ""
        if s.home_m is not None and position_finite and est is not None and est.healthy:
            dx, dy = est.position_m[0] - s.home_m[0], est.position_m[1] - s.home_m[1]
            dz = est.position_m[2] - s.home_m[2]
            if c.fence_horizontal_m > 0 and math.hypot(dx, dy) > c.fence_horizontal_m:
                breach = f"{math.hypot(dx, dy):.0f} m from home"
            elif c.fence_vertical_m > 0 and dz > c.fence_vertical_m:
                breach = f"{dz:.0f} m above home"
        action = _FENCE_ACTIONS.get(int(c.fence_action))
        holds = bool(breach) and action is not None
        if holds and not s.in_air:
            action = Action.WARN
        self._hold(Condition.GEOFENCE, holds, s, triggers, action or Action.WARN,
                   mavlink.MAV_SEVERITY_CRITICAL, f"Geofence: {breach}")

    def _attitude(self, s: Situation, triggers: list) -> None:
        """Tilted beyond a limit: armed, for its trigger time -> terminate; disarmed, it
        only refuses arming (a vehicle on its side must not spin up)."""
        c = self.settings
        roll, pitch, _ = s.estimate.euler_rad
        angles = [("roll", roll, ""), ("pitch", pitch, "")]
        f = s.specific_force_flu
        if f is not None and math.sqrt(f[0] ** 2 + f[1] ** 2 + f[2] ** 2) > FELT_M_S2:
            # tilt from the gravity the accelerometer feels (FLU: at rest f = +g body up)
            angles += [("roll", math.atan2(f[1], f[2]), " (accel)"),
                       ("pitch", math.atan2(-f[0], math.hypot(f[1], f[2])), " (accel)")]
        tilted = False
        for axis, angle, source in angles:
            limit_deg, after_s = ((c.fail_roll_deg, c.fail_roll_s) if axis == "roll"
                                  else (c.fail_pitch_deg, c.fail_pitch_s))
            key = axis + source
            beyond = limit_deg > 0 and abs(math.degrees(angle)) > limit_deg
            tilted = tilted or beyond
            if not (beyond and s.armed):
                self._since.pop(key, None)
                continue
            since = self._since.setdefault(key, s.t_s)
            if s.t_s - since >= after_s - 1e-9 and Condition.ATTITUDE not in self.active:
                self.active.add(Condition.ATTITUDE)
                triggers.append(Trigger(Condition.ATTITUDE, Action.TERMINATE,
                                        mavlink.MAV_SEVERITY_EMERGENCY,
                                        f"Attitude failure: {axis} "
                                        f"{math.degrees(angle):.0f} deg{source}, terminating"))
        if not s.armed:
            if tilted:
                self.active.add(Condition.ATTITUDE)
            else:
                self.active.discard(Condition.ATTITUDE)
