# offboard.py - offboard control: SET_POSITION_TARGET_LOCAL_NED in, a smooth reference out
"""Offboard setpoints, parsed and followed smoothly (pure code: no I/O, no clocks).

``parse_position_target(msg, t_s)`` turns one SET_POSITION_TARGET_LOCAL_NED into an
:class:`OffboardSetpoint` in the autopilot's frames (world ENU, yaw counter-clockwise
from East) or a :class:`Refusal` that says why. ``OffboardReference`` is the reference
source while offboard flies: it follows the newest setpoint with a jerk-limited tracker,
so the LQR downstream never sees a step.

What is accepted (the bits are MAVLink's POSITION_TARGET_TYPEMASK, a set bit = ignore):

- ``coordinate_frame`` MAV_FRAME_LOCAL_NED (1) only. Positions are relative to the
  autopilot's local origin (the estimator's origin, the frame LOCAL_POSITION_NED is
  published in). MAV_FRAME_LOCAL_OFFSET_NED (7), MAV_FRAME_BODY_NED (8) and
  MAV_FRAME_BODY_OFFSET_NED (9) are refused with a reason (they are relative to the
  vehicle's present position or heading at reception; send LOCAL_NED instead).
- Position only: x, y, z used, vx..vz ignored (bits 0x38). "Go there and stop."
- Velocity only: x, y, z ignored (bits 0x07), vx..vz used. "Fly at this velocity."
- Position + velocity: both used. The target is the point moving with that velocity,
  ``p(t) = p + v (t - t_received)``; the velocity is also the feedforward.
- Acceleration and force must be ignored (bits 0x1C0 all set); an acceleration or force
  setpoint is refused. The FORCE_SET bit (0x200) is meaningless then and not looked at.
- Each group (position, velocity) is all three axes or none: a mask that ignores some
  axes of a group and not others (PX4's "altitude from z, horizontal from vx, vy") is
  refused. Bits above 0x800 (PX4's old setpoint-type bits) are refused too.
- Yaw (0x400 clear): turn to it, rate-limited. Yaw and yaw rate both used: the yaw
  target moves at the yaw rate (feedforward, as position + velocity). Yaw ignored and
  yaw rate used: turn at that rate. Both ignored: keep the heading the reference has
  (its yaw rate is brought to zero).
- A NaN or infinite value in a used field is refused; ignored fields may hold anything.

MAVSDK's Offboard plugin (src/mavsdk/plugins/offboard/offboard_impl.cpp) sends, in
MAV_FRAME_LOCAL_NED: ``set_position_ned`` 0x09F8 = 2552 (position + yaw),
``set_velocity_ned`` 0x09C7 = 2503 (velocity + yaw), ``set_position_velocity_ned``
0x09C0 = 2496 (position + velocity + yaw); all three are accepted.
``set_acceleration_ned`` (0x0C3F) is refused, and so is ``set_velocity_body``
(MAV_FRAME_BODY_NED).

The tracker (see :class:`OffboardReference`) is the square-root shaping cascade that
ArduPilot's position controller uses (position error -> velocity -> acceleration ->
jerk-limited acceleration), with gains chosen so that its linear part is critically
damped: position setpoints are approached without overshoot. It is integrated exactly
(piecewise-constant jerk) on a fixed grid of `step_s` from the start time, so its output
is a function of the setpoints and their times only, not of how often it is asked.
Cost, on the 2-core development VM: a ``flat()`` call at 250 Hz (one 4 ms step and the
FlatOutput's four arrays) takes 6.7-6.8 µs median (p99 13-15 µs) over 20 000 calls
tracking a position + velocity setpoint streamed at 20 Hz (five runs; one noisy run gave
11.8 µs); ``peek()`` about 3 µs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.control.trajectory import (DEFAULT_ACCEL_M_S2, DEFAULT_JERK_M_S3,
                                          DEFAULT_YAW_RATE_RAD_S, FlatOutput)
from autopilot.links.mavlink import mavlink
from autopilot.vehicle.frames import euler_ned_frd_to_enu_flu, ned_to_enu, wrap_pi

__all__ = [
    "OffboardSetpoint", "Refusal", "parse_position_target", "OffboardReference",
    "MAVSDK_POSITION_MASK", "MAVSDK_VELOCITY_MASK", "MAVSDK_POSITION_VELOCITY_MASK",
    "DEFAULT_HORIZONTAL_SPEED_M_S", "DEFAULT_CLIMB_RATE_M_S", "DEFAULT_DESCENT_RATE_M_S",
    "DEFAULT_YAW_ACCEL_RAD_S2", "DEFAULT_STEP_S",
]

_M = mavlink
_POSITION_BITS = (_M.POSITION_TARGET_TYPEMASK_X_IGNORE | _M.POSITION_TARGET_TYPEMASK_Y_IGNORE
                  | _M.POSITION_TARGET_TYPEMASK_Z_IGNORE)                      # 0x007
_VELOCITY_BITS = (_M.POSITION_TARGET_TYPEMASK_VX_IGNORE
                  | _M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                  | _M.POSITION_TARGET_TYPEMASK_VZ_IGNORE)                     # 0x038
_ACCEL_BITS = (_M.POSITION_TARGET_TYPEMASK_AX_IGNORE | _M.POSITION_TARGET_TYPEMASK_AY_IGNORE
               | _M.POSITION_TARGET_TYPEMASK_AZ_IGNORE)                        # 0x1C0
_FORCE_BIT = _M.POSITION_TARGET_TYPEMASK_FORCE_SET                             # 0x200
_YAW_BIT = _M.POSITION_TARGET_TYPEMASK_YAW_IGNORE                              # 0x400
_YAW_RATE_BIT = _M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE                    # 0x800
_KNOWN_BITS = 0xFFF

#: The masks MAVSDK's Offboard plugin sends (offboard_impl.cpp), all in MAV_FRAME_LOCAL_NED.
MAVSDK_POSITION_MASK = _VELOCITY_BITS | _ACCEL_BITS | _YAW_RATE_BIT              # 2552
MAVSDK_VELOCITY_MASK = _POSITION_BITS | _ACCEL_BITS | _YAW_RATE_BIT              # 2503
MAVSDK_POSITION_VELOCITY_MASK = _ACCEL_BITS | _YAW_RATE_BIT                      # 2496

#: Default limits: the navigator's cruise, climb and descent speeds (NavigatorSettings).
DEFAULT_HORIZONTAL_SPEED_M_S = 5.0
DEFAULT_CLIMB_RATE_M_S = 1.0
DEFAULT_DESCENT_RATE_M_S = 0.5
#: Yaw acceleration limit: the default yaw rate is reached in 0.5 s.
DEFAULT_YAW_ACCEL_RAD_S2 = 2.0 * DEFAULT_YAW_RATE_RAD_S
#: The tracker's fixed integration step: one per 250 Hz control cycle.
DEFAULT_STEP_S = 0.004

_FRAME_REASONS = {
    _M.MAV_FRAME_LOCAL_OFFSET_NED:
        "MAV_FRAME_LOCAL_OFFSET_NED (relative to the vehicle's position) is not "
        "supported: send MAV_FRAME_LOCAL_NED",
    _M.MAV_FRAME_BODY_NED:
        "MAV_FRAME_BODY_NED (relative to the vehicle's heading) is not supported: send "
        "MAV_FRAME_LOCAL_NED",
    _M.MAV_FRAME_BODY_OFFSET_NED:
        "MAV_FRAME_BODY_OFFSET_NED (relative to the vehicle's position and heading) is "
        "not supported: send MAV_FRAME_LOCAL_NED",
}

_TIME_EPS_S = 1e-9        # time comparisons on the step grid (frame times are whole us)


@dataclass(frozen=True)
class OffboardSetpoint:
    """One accepted offboard setpoint, in the autopilot's frames.

    time_s: when it was received [s, simulated clock]. position_m: (x East, y North,
    z Up) [m] about the local origin, or None (not given); velocity_m_s: ENU [m/s] or
    None; yaw_rad: heading [rad, counter-clockwise from East] or None; yaw_rate_rad_s:
    [rad/s, counter-clockwise seen from above] or None. type_mask and coordinate_frame
    are the message's, for telemetry and logs.
    """

    time_s: float
    position_m: tuple[float, float, float] | None
    velocity_m_s: tuple[float, float, float] | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None
    type_mask: int
    coordinate_frame: int

    @property
    def kind(self) -> str:
        """"position", "velocity" or "position_velocity"."""
        if self.position_m is None:
            return "velocity"
        return "position" if self.velocity_m_s is None else "position_velocity"


@dataclass(frozen=True)
class Refusal:
    """A SET_POSITION_TARGET_LOCAL_NED that is not followed, and why (for a STATUSTEXT)."""

    reason: str
    type_mask: int
    coordinate_frame: int


def _group(mask: int, bits: int) -> bool | None:
    """True: used, False: ignored, None: some axes ignored and others not."""
    part = mask & bits
    return True if part == 0 else False if part == bits else None


def parse_position_target(msg, t_s: float) -> OffboardSetpoint | Refusal:
    """A SET_POSITION_TARGET_LOCAL_NED (pymavlink message, or anything with its fields)
    received at `t_s` [s, simulated] -> an OffboardSetpoint in ENU, or a Refusal.

    The message's own time_boot_ms (the sender's clock) is not used. Whether the
    message is addressed to this vehicle (target_system/target_component) is the
    caller's check.
    """
    frame, mask = int(msg.coordinate_frame), int(msg.type_mask)

    def refuse(reason: str) -> Refusal:
        return Refusal(reason, mask, frame)

    if frame != _M.MAV_FRAME_LOCAL_NED:
        return refuse(_FRAME_REASONS.get(
            frame, f"coordinate_frame {frame} is not supported: send MAV_FRAME_LOCAL_NED (1)"))
    if mask & ~_KNOWN_BITS:
        return refuse(f"type_mask 0x{mask:04X} has unknown bits 0x{mask & ~_KNOWN_BITS:04X}")
    if mask & _ACCEL_BITS != _ACCEL_BITS:
        what = "force" if mask & _FORCE_BIT else "acceleration"
        return refuse(f"{what} setpoints are not supported (type_mask 0x{mask:04X}): "
                      "ignore afx, afy, afz (bits 0x1C0)")
    use_position, use_velocity = _group(mask, _POSITION_BITS), _group(mask, _VELOCITY_BITS)
    if use_position is None or use_velocity is None:
        which = "x, y, z" if use_position is None else "vx, vy, vz"
        return refuse(f"type_mask 0x{mask:04X} ignores only some of {which}: use all three "
                      "axes of a group or none")
    if not (use_position or use_velocity):
        return refuse(f"type_mask 0x{mask:04X} gives neither a position nor a velocity")
    use_yaw, use_yaw_rate = not mask & _YAW_BIT, not mask & _YAW_RATE_BIT
    used = []
    if use_position:
        used += [("x", msg.x), ("y", msg.y), ("z", msg.z)]
    if use_velocity:
        used += [("vx", msg.vx), ("vy", msg.vy), ("vz", msg.vz)]
    if use_yaw:
        used.append(("yaw", msg.yaw))
    if use_yaw_rate:
        used.append(("yaw_rate", msg.yaw_rate))
    bad = [name for name, value in used if not math.isfinite(float(value))]
    if bad:
        return refuse(f"{', '.join(bad)} not finite in a used field (type_mask 0x{mask:04X})")
    position = ned_to_enu((float(msg.x), float(msg.y), float(msg.z))) if use_position else None
    velocity = (ned_to_enu((float(msg.vx), float(msg.vy), float(msg.vz))) if use_velocity
                else None)
    yaw = euler_ned_frd_to_enu_flu(0.0, 0.0, float(msg.yaw))[2] if use_yaw else None
    yaw_rate = -float(msg.yaw_rate) if use_yaw_rate else None   # NED's yaw turns clockwise
    return OffboardSetpoint(float(t_s), position, velocity, yaw, yaw_rate, mask, frame)


def _shaped(error: float, gain: float, limit: float) -> float:
    """ArduPilot's square-root controller for error >= 0: gain * error near zero, and
    sqrt(2 limit (error - d/2)) beyond d = limit / gain^2, so that following the output
    needs a second derivative of at most `limit` (continuous with its slope at d)."""
    linear = limit / (gain * gain)
    if error <= linear:
        return gain * error
    return math.sqrt(2.0 * limit * (error - 0.5 * linear))


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (value > 0.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


class OffboardReference:
    """The reference in offboard mode: follows the newest setpoint without a step.

    Parameters
    ----------
    start : where the reference is when offboard begins (its first output, exactly).
    start_time_s : the time of `start` [s, simulated]; the step grid starts here.
    max_horizontal_speed_m_s, max_climb_rate_m_s, max_descent_rate_m_s : speed limits
        [m/s] (defaults: the navigator's cruise, climb and descent speeds); a faster
        setpoint is flown at the limit.
    max_accel_m_s2, max_jerk_m_s3 : limits of the horizontal acceleration and jerk
        (vector norms) and, separately, of the vertical ones (as PX4's MPC_ACC_HOR and
        MPC_ACC_UP_MAX); defaults DEFAULT_ACCEL_M_S2, DEFAULT_JERK_M_S3.
    max_yaw_rate_rad_s, max_yaw_accel_rad_s2 : yaw limits [rad/s, rad/s^2].
    step_s : integration step [s].
    floor_z_m : if given, the lowest height (ENU z) [m] the reference goes to: a position
        target below it is raised to it, and a descent (velocity setpoint or moving
        point) is braked along the same square-root curve so that it stops there
        without going below (a reference pushed into the ground would wind up the
        height error). None (default): no floor, as PX4.

    How it follows (per step, horizontal as a 2-D vector, vertical as a scalar): the
    position error e gives a velocity target ``v_ff + dir(e) * shaped(|e|)`` (square
    root far away, braking at half the acceleration limit; linear, gain Kp, near),
    clipped to the speed limits; the velocity error gives an acceleration target
    ``Kv (v_target - v)`` clipped to the acceleration limit; the acceleration moves
    towards it by at most jerk_max * step. With Kv = jerk_max / accel_max (so the
    velocity loop never needs more than the jerk limit) and Kp = Kv / 4 the linear part
    is critically damped (a double pole at -Kv / 2): no overshoot. So: position, velocity
    and acceleration are continuous, |acceleration| <= accel_max and |jerk| <= jerk_max
    by construction; the speed stays within its limits (the velocity loop approaches
    its target from below, first-order). Yaw is a second-order shaping the same way
    (yaw rate continuous, |yaw rate| <= max, |yaw acceleration| <= max). Without any
    setpoint the reference brakes to rest and keeps its heading.

    Timing: the state advances on the grid start_time_s + k * step_s; the jerk of the
    step from t_k is decided from the state at t_k and the newest setpoint set with a
    time <= t_k (a setpoint set at exactly a grid time governs the step starting there,
    if that step has not been decided yet; one set late governs the next undecided
    step). ``flat(t)`` between grid times evaluates the step's polynomial. Time never
    goes back: ``flat`` at a time before the latest grid time reached gives the state at
    that grid time; asking twice for the same time gives the same output.
    """

    def __init__(self, start: FlatOutput, start_time_s: float,
                 max_horizontal_speed_m_s: float = DEFAULT_HORIZONTAL_SPEED_M_S,
                 max_climb_rate_m_s: float = DEFAULT_CLIMB_RATE_M_S,
                 max_descent_rate_m_s: float = DEFAULT_DESCENT_RATE_M_S, *,
                 max_accel_m_s2: float = DEFAULT_ACCEL_M_S2,
                 max_jerk_m_s3: float = DEFAULT_JERK_M_S3,
                 max_yaw_rate_rad_s: float = DEFAULT_YAW_RATE_RAD_S,
                 max_yaw_accel_rad_s2: float = DEFAULT_YAW_ACCEL_RAD_S2,
                 step_s: float = DEFAULT_STEP_S, floor_z_m: float | None = None):
        self.max_horizontal_speed_m_s = _positive("max_horizontal_speed_m_s",
                                                  max_horizontal_speed_m_s)
        self.max_climb_rate_m_s = _positive("max_climb_rate_m_s", max_climb_rate_m_s)
        self.max_descent_rate_m_s = _positive("max_descent_rate_m_s", max_descent_rate_m_s)
        self.max_accel_m_s2 = _positive("max_accel_m_s2", max_accel_m_s2)
        self.max_jerk_m_s3 = _positive("max_jerk_m_s3", max_jerk_m_s3)
        self.max_yaw_rate_rad_s = _positive("max_yaw_rate_rad_s", max_yaw_rate_rad_s)
        self.max_yaw_accel_rad_s2 = _positive("max_yaw_accel_rad_s2", max_yaw_accel_rad_s2)
        self.step_s = _positive("step_s", step_s)
        self.start_time_s = float(start_time_s)
        self.floor_z_m = None if floor_z_m is None else float(floor_z_m)
        # Gains (see the class docstring).
        self._kv = self.max_jerk_m_s3 / self.max_accel_m_s2
        self._kp = 0.25 * self._kv
        self._brake = 0.5 * self.max_accel_m_s2
        self._k_yaw = self.max_yaw_accel_rad_s2 / self.max_yaw_rate_rad_s
        self._yaw_brake = 0.5 * self.max_yaw_accel_rad_s2
        # State at grid index k: position, velocity, acceleration (ENU), yaw, yaw rate.
        self._start = start
        self._k = 0
        self._p = start.position_m.tolist()
        self._v = start.velocity_m_s.tolist()
        self._a = start.acceleration_m_s2.tolist()
        self._yaw, self._r = float(start.yaw_rad), float(start.yaw_rate_rad_s)
        self._last_jerk = start.jerk_m_s3.tolist()   # reported at a grid time
        self._decided = None       # (jx, jy, jz, yaw_accel) of the step from k, once decided
        self._active: OffboardSetpoint | None = None   # governs the steps being decided
        self._pending: list[tuple[float, OffboardSetpoint]] = []
        self._newest: OffboardSetpoint | None = None   # the last one set (peek's)

    def set(self, setpoint: OffboardSetpoint, t_s: float) -> None:
        """Take `setpoint` (received at `t_s` [s]) as the newest; it governs from the
        first grid step at or after t_s (see the class docstring)."""
        if not isinstance(setpoint, OffboardSetpoint):
            raise TypeError(f"OffboardReference.set takes an OffboardSetpoint, got "
                            f"{type(setpoint).__name__} (a Refusal is not followed)")
        t_s = float(t_s)
        self._pending.append((t_s, setpoint))
        self._newest = setpoint

    def flat(self, t_s: float) -> FlatOutput:
        """The reference at `t_s` [s]: advances the state up to t_s (fresh arrays)."""
        h, t0 = self.step_s, self.start_time_s
        while t0 + (self._k + 1) * h <= t_s + _TIME_EPS_S:
            self._advance()
        tau = t_s - (t0 + self._k * h)
        if tau <= _TIME_EPS_S:
            if self._k == 0:
                s = self._start
                return FlatOutput(s.position_m.copy(), s.velocity_m_s.copy(),
                                  s.acceleration_m_s2.copy(), s.jerk_m_s3.copy(),
                                  s.yaw_rad, s.yaw_rate_rad_s)
            return self._output(0.0, self._last_jerk, 0.0)
        jx, jy, jz, yaw_acc = self._decide()
        return self._output(tau, (jx, jy, jz), yaw_acc)

    def peek(self, t_s: float) -> FlatOutput:
        """Where the newest setpoint leads, at `t_s`, without advancing anything.

        Position (and position + velocity) setpoints: the target point at t_s (the
        moving point for position + velocity, with its velocity), at rest otherwise.
        Velocity setpoints: the reference's position now extrapolated to t_s with the
        setpoint's velocity (clipped to the limits), and that velocity. No setpoint: the
        reference's position now, at rest. Yaw: the setpoint's (moving) yaw if it gives
        one, else the reference's yaw now (turned at the yaw rate setpoint, if one).
        The height is never below ``floor_z_m``. Acceleration and jerk are zero. (The
        commander uses the height to see whether the vehicle is about to climb.)
        """
        sp = self._newest
        now = self.start_time_s + self._k * self.step_s
        zero = (0.0, 0.0, 0.0)
        yaw = self._yaw
        yaw_rate = 0.0
        if sp is None:
            return FlatOutput(np.array(self._p), np.zeros(3), np.zeros(3), np.zeros(3), yaw)
        if sp.position_m is not None:
            vel = sp.velocity_m_s or zero
            dt = t_s - sp.time_s if sp.velocity_m_s is not None else 0.0
            pos = tuple(p + v * dt for p, v in zip(sp.position_m, vel))
        else:
            vel = self._clip_velocity(*sp.velocity_m_s)
            dt = max(t_s - now, 0.0)
            pos = tuple(p + v * dt for p, v in zip(self._p, vel))
        if self.floor_z_m is not None and pos[2] < self.floor_z_m:
            pos = (pos[0], pos[1], self.floor_z_m)
        if sp.yaw_rad is not None:
            yaw_rate = self._clip_yaw_rate(sp.yaw_rate_rad_s or 0.0)
            yaw = sp.yaw_rad + yaw_rate * (t_s - sp.time_s)
        elif sp.yaw_rate_rad_s is not None:
            yaw_rate = self._clip_yaw_rate(sp.yaw_rate_rad_s)
            yaw = self._yaw + yaw_rate * max(t_s - now, 0.0)
        return FlatOutput(np.array(pos), np.array(vel, dtype=float), np.zeros(3), np.zeros(3),
                          yaw, yaw_rate)

    # -- the tracker ---------------------------------------------------------------------
    def _clip_velocity(self, vx: float, vy: float, vz: float) -> tuple[float, float, float]:
        speed, vmax = math.hypot(vx, vy), self.max_horizontal_speed_m_s
        if speed > vmax:
            vx, vy = vx * vmax / speed, vy * vmax / speed
        return vx, vy, min(max(vz, -self.max_descent_rate_m_s), self.max_climb_rate_m_s)

    def _clip_yaw_rate(self, rate: float) -> float:
        return min(max(rate, -self.max_yaw_rate_rad_s), self.max_yaw_rate_rad_s)

    def _decide(self) -> tuple[float, float, float, float]:
        """The jerk (ENU) and yaw acceleration of the step from grid time k (cached)."""
        if self._decided is not None:
            return self._decided
        t = self.start_time_s + self._k * self.step_s
        if self._pending:
            due = [item for item in self._pending if item[0] <= t + _TIME_EPS_S]
            if due:
                self._active = due[-1][1]
                self._pending = [item for item in self._pending if item[0] > t + _TIME_EPS_S]
        sp, h = self._active, self.step_s
        (px, py, pz), (vx, vy, vz), (ax, ay, az) = self._p, self._v, self._a
        # Velocity target.
        if sp is None:
            tx = ty = tz = 0.0
        elif sp.position_m is None:
            tx, ty, tz = self._clip_velocity(*sp.velocity_m_s)
        else:
            gx, gy, gz = sp.position_m
            fx = fy = fz = 0.0
            if sp.velocity_m_s is not None:
                fx, fy, fz = sp.velocity_m_s
                dt = t - sp.time_s
                gx, gy, gz = gx + fx * dt, gy + fy * dt, gz + fz * dt
            if self.floor_z_m is not None and gz < self.floor_z_m:
                gz = self.floor_z_m
            ex, ey, ez = gx - px, gy - py, gz - pz
            dist = math.hypot(ex, ey)
            if dist > 0.0:
                k = _shaped(dist, self._kp, self._brake) / dist
                fx, fy = fx + k * ex, fy + k * ey
            fz += math.copysign(_shaped(abs(ez), self._kp, self._brake), ez)
            tx, ty, tz = self._clip_velocity(fx, fy, fz)
        if self.floor_z_m is not None:   # brake to stop at the floor
            tz = max(tz, -_shaped(max(pz - self.floor_z_m, 0.0), self._kp, self._brake))
        # Acceleration target, then the jerk-limited change of acceleration.
        kv, amax, dmax = self._kv, self.max_accel_m_s2, self.max_jerk_m_s3 * h
        bx, by = kv * (tx - vx), kv * (ty - vy)
        n = math.hypot(bx, by)
        if n > amax:
            bx, by = bx * amax / n, by * amax / n
        bz = min(max(kv * (tz - vz), -amax), amax)
        dx, dy, dz = bx - ax, by - ay, bz - az
        n = math.hypot(dx, dy)
        if n > dmax:
            dx, dy = dx * dmax / n, dy * dmax / n
        dz = min(max(dz, -dmax), dmax)
        # Yaw rate target, then the acceleration-limited change of yaw rate.
        if sp is None or (sp.yaw_rad is None and sp.yaw_rate_rad_s is None):
            rt = 0.0
        elif sp.yaw_rad is None:
            rt = self._clip_yaw_rate(sp.yaw_rate_rad_s)
        else:
            rff = self._clip_yaw_rate(sp.yaw_rate_rad_s or 0.0)
            e = wrap_pi(sp.yaw_rad + rff * (t - sp.time_s) - self._yaw)
            rt = self._clip_yaw_rate(
                rff + math.copysign(_shaped(abs(e), self._k_yaw, self._yaw_brake), e))
        rmax = self.max_yaw_accel_rad_s2 * h
        dr = min(max(rt - self._r, -rmax), rmax)
        self._decided = (dx / h, dy / h, dz / h, dr / h)
        return self._decided

    def _advance(self) -> None:
        """One whole step: the state at grid time k + 1."""
        jx, jy, jz, yaw_acc = self._decide()
        h = self.step_s
        h2, h3 = h * h / 2.0, h * h * h / 6.0
        (px, py, pz), (vx, vy, vz), (ax, ay, az) = self._p, self._v, self._a
        self._p = [px + vx * h + ax * h2 + jx * h3, py + vy * h + ay * h2 + jy * h3,
                   pz + vz * h + az * h2 + jz * h3]
        self._v = [vx + ax * h + jx * h2, vy + ay * h + jy * h2, vz + az * h + jz * h2]
        self._a = [ax + jx * h, ay + jy * h, az + jz * h]
        self._yaw += self._r * h + yaw_acc * h2
        self._r += yaw_acc * h
        self._last_jerk = [jx, jy, jz]
        self._k += 1
        self._decided = None

    def _output(self, tau: float, jerk, yaw_acc: float) -> FlatOutput:
        """The state at grid time k advanced by tau (< step) with the step's jerk."""
        jx, jy, jz = jerk
        (px, py, pz), (vx, vy, vz), (ax, ay, az) = self._p, self._v, self._a
        t2, t3 = tau * tau / 2.0, tau * tau * tau / 6.0
        return FlatOutput(
            np.array((px + vx * tau + ax * t2 + jx * t3, py + vy * tau + ay * t2 + jy * t3,
                      pz + vz * tau + az * t2 + jz * t3)),
            np.array((vx + ax * tau + jx * t2, vy + ay * tau + jy * t2,
                      vz + az * tau + jz * t2)),
            np.array((ax + jx * tau, ay + jy * tau, az + jz * tau)),
            np.array((jx, jy, jz)),
            self._yaw + self._r * tau + yaw_acc * t2, self._r + yaw_acc * tau)
