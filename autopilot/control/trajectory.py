# trajectory.py - reference trajectories in the flat outputs (position, yaw)
"""Reference segments (hold, line, takeoff, land, circle, the paper's circle) and a sequence.

A quadrotor is differentially flat in position and yaw: their derivatives fix the
attitude, thrust and body rates (see ``flatness.py``). Each segment gives position,
velocity, acceleration and jerk (world ENU) and yaw, yaw rate at a time ``t_s``
measured from the segment's own start. No I/O and no clocks here.

Every segment starts from a given :class:`FlatOutput` (where the reference is now), so
a chain of segments never steps in position, velocity or acceleration. Finite segments
end at rest and return that final state for any later time; ``duration_s`` is
``math.inf`` for open-ended ones. The speed-up and slow-down profile everywhere is the
same "smooth trapezoid": the rate follows the quintic smoothstep
``s(u) = 10u^3 - 15u^4 + 6u^5`` up to its peak, cruises, and mirrors down, so
acceleration and jerk are continuous too (only snap steps, at the profile's corners).

Yaw: segments keep the start's yaw unless given a target, which they reach with a
quintic smoothstep limited to ``yaw_rate_rad_s``. They assume the start's yaw rate is
zero (every segment here ends with zero yaw rate).

Values are plain floats inside and become four fresh (3,) numpy arrays per call.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from autopilot.vehicle.frames import wrap_pi

__all__ = [
    "FlatOutput", "Segment", "Hold", "LineTo", "Takeoff", "Land", "Circle", "PaperCircle",
    "paper_circle_reference", "Trajectory", "smoothstep",
    "DEFAULT_ACCEL_M_S2", "DEFAULT_JERK_M_S3", "DEFAULT_YAW_RATE_RAD_S",
    "CIRCLE_START_TOLERANCE_M",
]

#: Default limits of the line and brake profiles (quadpilot's choices, not the paper's).
DEFAULT_ACCEL_M_S2 = 1.0
DEFAULT_JERK_M_S3 = 2.0
DEFAULT_YAW_RATE_RAD_S = math.radians(45.0)
#: How far off its circle a Circle's start may be [m]; the offset is faded out in the ramp.
CIRCLE_START_TOLERANCE_M = 0.01

_TWO_PI = 2.0 * math.pi
_REST_TOLERANCE = 1e-9      # |v|, |a| below this count as "at rest"
_JOIN_TOLERANCE = 1e-6      # Trajectory.append: a segment must start where the last ended
_PEAK_RATE = 1.875          # max of s'(u) = 30 u^2 (1-u)^2, at u = 1/2
_PEAK_CURVE = 10.0 / math.sqrt(3.0)   # max |s''(u)| = |60 u (1-u) (1-2u)|, at u = (3 - sqrt 3)/6


@dataclass(frozen=True, eq=False)
class FlatOutput:
    """The flat outputs and their derivatives at one instant (world ENU, SI units).

    position_m, velocity_m_s, acceleration_m_s2, jerk_m_s3: (3,) arrays [m, m/s, m/s^2,
    m/s^3]; yaw_rad [rad], counter-clockwise from East; yaw_rate_rad_s [rad/s].
    (eq=False: `==` on numpy fields would be ambiguous; compare the arrays instead.)
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    jerk_m_s3: np.ndarray
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0

    @classmethod
    def at_rest(cls, position_m: Sequence[float], yaw_rad: float = 0.0) -> "FlatOutput":
        """A state at rest at `position_m` [m] with heading `yaw_rad` [rad] (read-only arrays)."""
        return _readonly(cls(np.array(position_m, dtype=float).reshape(3), np.zeros(3),
                             np.zeros(3), np.zeros(3), float(yaw_rad), 0.0))

    def is_at_rest(self, tolerance: float = _REST_TOLERANCE) -> bool:
        """True when velocity, acceleration and yaw rate are all below `tolerance`."""
        return (float(np.max(np.abs(self.velocity_m_s))) <= tolerance
                and float(np.max(np.abs(self.acceleration_m_s2))) <= tolerance
                and abs(self.yaw_rate_rad_s) <= tolerance)


class Segment(Protocol):
    """What a trajectory piece offers. `t_s` is measured from the segment's start [s]."""

    duration_s: float   # math.inf when open-ended

    def flat(self, t_s: float) -> FlatOutput: ...

    def end(self) -> FlatOutput: ...


def _flat(px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz, yaw, yaw_rate) -> FlatOutput:
    return FlatOutput(np.array((px, py, pz)), np.array((vx, vy, vz)), np.array((ax, ay, az)),
                      np.array((jx, jy, jz)), yaw, yaw_rate)


def _readonly(flat: FlatOutput) -> FlatOutput:
    """Freeze the arrays of a FlatOutput that a segment hands out more than once."""
    for a in (flat.position_m, flat.velocity_m_s, flat.acceleration_m_s2, flat.jerk_m_s3):
        a.flags.writeable = False
    return flat


def smoothstep(u: float) -> tuple[float, float, float, float]:
    """s(u) = 10u^3 - 15u^4 + 6u^5 and its first three derivatives, u in [0, 1]."""
    w = 1.0 - u
    u2 = u * u
    return (u2 * u * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * w * w,
            60.0 * u * w * (1.0 - 2.0 * u), 60.0 - 360.0 * u + 360.0 * u2)


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not value > 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


class _SmoothTrapezoid:
    """A 1-D progress x(t) from 0 to `distance`: ramp up, cruise at `peak`, ramp down.

    In a ramp the rate is ``peak * s(u)``, u = t / ramp_s, so x gains peak * ramp_s / 2.
    If the distance is too short to reach `peak` the peak is lowered (same ramp time).
    An infinite distance never ramps down.
    """

    __slots__ = ("distance", "peak", "ramp_s", "cruise_s", "duration_s")

    def __init__(self, distance: float, peak: float, ramp_s: float):
        self.distance, self.ramp_s = distance, ramp_s
        if distance <= 0.0:
            self.peak, self.cruise_s, self.duration_s = 0.0, 0.0, 0.0
        elif math.isinf(distance):
            self.peak, self.cruise_s, self.duration_s = peak, math.inf, math.inf
        else:
            self.peak = min(peak, distance / ramp_s)
            self.cruise_s = max(0.0, distance / self.peak - ramp_s)
            self.duration_s = 2.0 * ramp_s + self.cruise_s

    def at(self, t: float) -> tuple[float, float, float, float]:
        """(x, dx/dt, d2x/dt2, d3x/dt3) at time t."""
        ramp, v = self.ramp_s, self.peak
        if t <= 0.0 or v == 0.0:
            return 0.0, 0.0, 0.0, 0.0
        if t < ramp:
            s, ds, dds, _ = smoothstep(t / ramp)
            u = t / ramp
            big_s = u * u * u * u * (2.5 - 3.0 * u + u * u)   # integral of s from 0 to u
            return v * ramp * big_s, v * s, v * ds / ramp, v * dds / (ramp * ramp)
        tc = t - ramp
        if tc < self.cruise_s:
            return v * (0.5 * ramp + tc), v, 0.0, 0.0
        td = self.duration_s - t
        if td > 0.0:
            u = td / ramp
            s, ds, dds, _ = smoothstep(u)
            big_s = u * u * u * u * (2.5 - 3.0 * u + u * u)
            return (self.distance - v * ramp * big_s, v * s, -v * ds / ramp,
                    v * dds / (ramp * ramp))
        return self.distance, 0.0, 0.0, 0.0

    def time_at(self, x: float) -> float:
        """The first time at which the progress reaches x (bisection inside the ramps)."""
        ramp, v = self.ramp_s, self.peak
        if x <= 0.0 or v == 0.0:
            return 0.0
        if x >= self.distance:
            return self.duration_s
        half = 0.5 * v * ramp
        if x <= half:
            return ramp * _invert_ramp_integral(x / (v * ramp))
        if x < self.distance - half:
            return ramp + (x - half) / v
        return self.duration_s - ramp * _invert_ramp_integral((self.distance - x) / (v * ramp))


def _invert_ramp_integral(target: float) -> float:
    """u in [0, 1] with 2.5u^4 - 3u^5 + u^6 = target (the function rises from 0 to 1/2)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if mid ** 4 * (2.5 - 3.0 * mid + mid * mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _line_profile(distance: float, speed: float, accel: float, jerk: float) -> _SmoothTrapezoid:
    """The fastest smooth trapezoid over `distance` within speed, acceleration and jerk.

    A ramp to rate v takes max(1.875 v / a, sqrt(5.77 v / j)) seconds and covers v*ramp/2;
    when two ramps do not fit in the distance the peak is lowered until they just do.
    """
    def ramp_for(v: float) -> float:
        return max(_PEAK_RATE * v / accel, math.sqrt(_PEAK_CURVE * v / jerk))

    v = speed
    if v * ramp_for(v) > distance:
        v = min(math.sqrt(accel * distance / _PEAK_RATE),
                (distance * distance * jerk / _PEAK_CURVE) ** (1.0 / 3.0))
    return _SmoothTrapezoid(distance, v, ramp_for(v) if v > 0.0 else 1.0)


class _Yaw:
    """Yaw from `start` to `target` (shortest way) by a quintic smoothstep."""

    __slots__ = ("start", "delta", "duration_s")

    def __init__(self, start: float, target: float | None, rate_max: float):
        self.start = start
        self.delta = 0.0 if target is None else wrap_pi(target - start)
        self.duration_s = _PEAK_RATE * abs(self.delta) / _positive("yaw_rate_rad_s", rate_max)

    def at(self, t: float) -> tuple[float, float]:
        if t <= 0.0 or self.delta == 0.0:
            return self.start, 0.0
        if t >= self.duration_s:
            return self.start + self.delta, 0.0
        s, ds, _, _ = smoothstep(t / self.duration_s)
        return self.start + self.delta * s, self.delta * ds / self.duration_s

    @property
    def end(self) -> float:
        return self.start + self.delta


class _Brake:
    """Quintic from a moving start (p0, v0, a0) to rest at the stop point p1.

    p1 = p0 + v0 T/2 + a0 T^2/12: for a0 = 0 the speed then fades as the cubic
    smoothstep v0 (1 - 3u^2 + 2u^3), whose peak deceleration is 1.5 |v0| / T. T is the
    longest of 0.5 s, 1.5 |v0| / accel and 3 |a0| / jerk (approximate limits).
    """

    __slots__ = ("duration_s", "coeffs", "stop")

    def __init__(self, start: FlatOutput, accel: float, jerk: float):
        p0, v0, a0 = (start.position_m.tolist(), start.velocity_m_s.tolist(),
                      start.acceleration_m_s2.tolist())
        speed, acc = math.sqrt(sum(v * v for v in v0)), math.sqrt(sum(a * a for a in a0))
        if speed <= _REST_TOLERANCE and acc <= _REST_TOLERANCE:
            self.duration_s, self.coeffs, self.stop = 0.0, (), tuple(p0)
            return
        T = max(0.5, 1.5 * speed / accel, 3.0 * acc / jerk)
        self.duration_s = T
        self.stop = tuple(p + v * T / 2.0 + a * T * T / 12.0 for p, v, a in zip(p0, v0, a0))
        self.coeffs = tuple(_quintic_to_rest(p, v, a, q, T)
                            for p, v, a, q in zip(p0, v0, a0, self.stop))

    def at(self, t: float) -> tuple[float, ...]:
        """(px, py, pz, vx, vy, vz, ax, ay, az, jx, jy, jz) at 0 <= t <= duration."""
        out = [0.0] * 12
        for i, (c0, c1, c2, c3, c4, c5) in enumerate(self.coeffs):
            out[i] = c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * c5))))
            out[3 + i] = c1 + t * (2 * c2 + t * (3 * c3 + t * (4 * c4 + t * 5 * c5)))
            out[6 + i] = 2 * c2 + t * (6 * c3 + t * (12 * c4 + t * 20 * c5))
            out[9 + i] = 6 * c3 + t * (24 * c4 + t * 60 * c5)
        return tuple(out)


def _quintic_to_rest(p0: float, v0: float, a0: float, p1: float, T: float) -> tuple[float, ...]:
    """Coefficients c0..c5 of the quintic with p, v, a = (p0, v0, a0) at 0, (p1, 0, 0) at T."""
    d = p1 - p0
    return (p0, v0, 0.5 * a0,
            (20.0 * d - 12.0 * v0 * T - 3.0 * a0 * T * T) / (2.0 * T ** 3),
            (-30.0 * d + 16.0 * v0 * T + 3.0 * a0 * T * T) / (2.0 * T ** 4),
            (12.0 * d - 6.0 * v0 * T - a0 * T * T) / (2.0 * T ** 5))


class LineTo:
    """Straight line to `target_m` [m], arriving at rest, peak speed <= `speed_m_s`.

    From a moving start the reference first brakes to rest (a quintic, see ``_Brake``),
    then flies the line from that stop point; the peak speed is then max(speed_m_s, the
    start speed), plus up to about a0^2 / (2 jerk) if the start accelerates (a0) across
    its motion, since acceleration cannot vanish at once. The line's speed follows a
    smooth trapezoid within
    `accel_m_s2` and `jerk_m_s3`. `yaw_rad`: heading to turn to (None: keep the start's).
    """

    def __init__(self, start: FlatOutput, target_m: Sequence[float], speed_m_s: float, *,
                 accel_m_s2: float = DEFAULT_ACCEL_M_S2, jerk_m_s3: float = DEFAULT_JERK_M_S3,
                 yaw_rad: float | None = None,
                 yaw_rate_rad_s: float = DEFAULT_YAW_RATE_RAD_S):
        speed = _positive("speed_m_s", speed_m_s)
        accel, jerk = _positive("accel_m_s2", accel_m_s2), _positive("jerk_m_s3", jerk_m_s3)
        self.target_m = tuple(float(x) for x in np.asarray(target_m, dtype=float).reshape(3))
        self._brake = _Brake(start, accel, jerk)
        self._origin = self._brake.stop
        delta = [b - a for a, b in zip(self._origin, self.target_m)]
        length = math.sqrt(sum(d * d for d in delta))
        self._dir = tuple(d / length for d in delta) if length > 0.0 else (0.0, 0.0, 0.0)
        self._line = _line_profile(length, speed, accel, jerk)
        self._yaw = _Yaw(start.yaw_rad, yaw_rad, yaw_rate_rad_s)
        self._t_line = self._brake.duration_s
        self.duration_s = max(self._t_line + self._line.duration_s, self._yaw.duration_s)
        self._end = FlatOutput.at_rest(self.target_m, self._yaw.end)

    def flat(self, t_s: float) -> FlatOutput:
        if t_s >= self.duration_s:
            return self._end
        t = max(t_s, 0.0)
        yaw, yaw_rate = self._yaw.at(t)
        if t < self._t_line:
            return _flat(*self._brake.at(t), yaw, yaw_rate)
        x, v, a, j = self._line.at(t - self._t_line)
        (ox, oy, oz), (dx, dy, dz) = self._origin, self._dir
        return _flat(ox + x * dx, oy + x * dy, oz + x * dz, v * dx, v * dy, v * dz,
                     a * dx, a * dy, a * dz, j * dx, j * dy, j * dz, yaw, yaw_rate)

    def end(self) -> FlatOutput:
        return self._end


class Hold(LineTo):
    """Hold position: brake to rest if the start moves (quintic), then stay there.

    `duration_s`: how long the segment lasts (inf: until cut); it is never shorter than
    the braking and the turn to `yaw_rad`, so it always ends at rest.
    """

    def __init__(self, start: FlatOutput, *, duration_s: float = math.inf,
                 yaw_rad: float | None = None,
                 accel_m_s2: float = DEFAULT_ACCEL_M_S2, jerk_m_s3: float = DEFAULT_JERK_M_S3,
                 yaw_rate_rad_s: float = DEFAULT_YAW_RATE_RAD_S):
        stop = _Brake(start, _positive("accel_m_s2", accel_m_s2),
                      _positive("jerk_m_s3", jerk_m_s3)).stop
        super().__init__(start, stop, 1.0, accel_m_s2=accel_m_s2, jerk_m_s3=jerk_m_s3,
                         yaw_rad=yaw_rad, yaw_rate_rad_s=yaw_rate_rad_s)
        if not duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        self.duration_s = max(float(duration_s), self.duration_s)


class Takeoff(LineTo):
    """Climb vertically to height `altitude_m` [m, world z] at up to `climb_rate_m_s`.

    The height is absolute in the local ENU frame (home is z = 0), not relative to the
    start. Arrives at rest.
    """

    def __init__(self, start: FlatOutput, altitude_m: float, climb_rate_m_s: float, *,
                 accel_m_s2: float = DEFAULT_ACCEL_M_S2, jerk_m_s3: float = DEFAULT_JERK_M_S3):
        x, y, _ = _Brake(start, _positive("accel_m_s2", accel_m_s2),
                         _positive("jerk_m_s3", jerk_m_s3)).stop
        super().__init__(start, (x, y, float(altitude_m)), climb_rate_m_s,
                         accel_m_s2=accel_m_s2, jerk_m_s3=jerk_m_s3)


class Land(LineTo):
    """Descend vertically at `descent_rate_m_s`, arriving at rest at `ground_z_m` [m].

    The descent rate is reached with a smooth ramp, held, and smoothly taken back to
    zero at the ground; the reference then stays at ground_z_m (it never goes below:
    pushing a reference into the ground would wind up the controller's height error).
    Touchdown detection is the commander's job.
    """

    def __init__(self, start: FlatOutput, descent_rate_m_s: float, ground_z_m: float = 0.0, *,
                 accel_m_s2: float = DEFAULT_ACCEL_M_S2, jerk_m_s3: float = DEFAULT_JERK_M_S3):
        x, y, _ = _Brake(start, _positive("accel_m_s2", accel_m_s2),
                         _positive("jerk_m_s3", jerk_m_s3)).stop
        self.ground_z_m = float(ground_z_m)
        super().__init__(start, (x, y, self.ground_z_m), descent_rate_m_s,
                         accel_m_s2=accel_m_s2, jerk_m_s3=jerk_m_s3)


class Circle:
    """Fly `turns` turns of a circle (a helix when climbing), from rest to rest.

    The start must be at rest on the circle (within CIRCLE_START_TOLERANCE_M; that
    small offset is faded out during the first ramp): fly a LineTo to the entry point
    first. The angle starts at the start's bearing from `centre_m` (x, y; a z, if
    given, is ignored) and advances clockwise seen from above if `clockwise`. The
    angular rate rises from 0 to speed_m_s / radius_m along the quintic smoothstep in
    `ramp_s` seconds, holds, and falls the same way so that the total angle, ramps
    included, is exactly 2 pi turns. `speed_m_s` is the horizontal speed; for a period
    T use speed = 2 pi radius / T. turns = inf flies forever.

    The climb is tied to the angle: z = z0 + climb_rate_m_s * (angle turned) / omega,
    a constant-pitch helix. So vz is continuous and equals climb_rate_m_s during the
    constant part, where z = z0 + climb_rate_m_s * (t - ramp_s / 2): the ramp delays
    the climb by half its length, and height is a fixed function of the angle.
    """

    def __init__(self, start: FlatOutput, centre_m: Sequence[float], radius_m: float,
                 speed_m_s: float, *, climb_rate_m_s: float = 0.0, clockwise: bool = True,
                 turns: float = 1.0, ramp_s: float = 5.0):
        self.radius_m = _positive("radius_m", radius_m)
        self.speed_m_s = _positive("speed_m_s", speed_m_s)
        self.turns = _positive("turns", turns)
        self.ramp_s = _positive("ramp_s", ramp_s)
        self.clockwise = bool(clockwise)
        self.climb_rate_m_s = float(climb_rate_m_s)
        self.centre_m = (float(centre_m[0]), float(centre_m[1]))
        if not start.is_at_rest(1e-6):
            raise ValueError(
                "Circle must start at rest (velocity "
                f"{np.round(start.velocity_m_s, 4).tolist()} m/s): fly a LineTo to the entry "
                "point first")
        x0, y0, z0 = start.position_m.tolist()
        cx, cy = self.centre_m
        dist = math.hypot(x0 - cx, y0 - cy)
        if abs(dist - self.radius_m) > CIRCLE_START_TOLERANCE_M:
            raise ValueError(
                f"Circle start ({x0:.3f}, {y0:.3f}) is {dist:.3f} m from the centre "
                f"({cx:.3f}, {cy:.3f}), not on the {self.radius_m:g} m circle (tolerance "
                f"{CIRCLE_START_TOLERANCE_M} m): fly a LineTo to an entry point such as "
                f"{tuple(round(v, 3) for v in self.entry_point(start.position_m.tolist()))} first")
        self._theta0 = math.atan2(y0 - cy, x0 - cx) if dist > 0.0 else 0.0
        self._sign = -1.0 if self.clockwise else 1.0
        self._z0, self._yaw = z0, start.yaw_rad
        self._offset = (x0 - cx - self.radius_m * math.cos(self._theta0),
                        y0 - cy - self.radius_m * math.sin(self._theta0))
        self.omega_rad_s = self.speed_m_s / self.radius_m
        self._rise = self.climb_rate_m_s / self.omega_rad_s   # metres of climb per radian
        self._angle = _SmoothTrapezoid(_TWO_PI * self.turns, self.omega_rad_s, self.ramp_s)
        self.duration_s = self._angle.duration_s
        self._end = None if math.isinf(self.duration_s) else _readonly(self.flat(self.duration_s))

    def entry_point(self, position_m: Sequence[float]) -> tuple[float, float, float]:
        """The point of the circle nearest `position_m`, at its height (where to start)."""
        x, y, z = (float(v) for v in position_m)
        cx, cy = self.centre_m
        bearing = math.atan2(y - cy, x - cx) if (x, y) != (cx, cy) else 0.0
        return (cx + self.radius_m * math.cos(bearing), cy + self.radius_m * math.sin(bearing),
                z)

    def flat(self, t_s: float) -> FlatOutput:
        t = min(max(t_s, 0.0), self.duration_s)
        ang, w, al, be = self._angle.at(t)
        sg, r = self._sign, self.radius_m
        th = self._theta0 + sg * ang
        c, s = math.cos(th), math.sin(th)
        w, al, be = sg * w, sg * al, sg * be
        # p = c + r e_r; v = r w e_t; a = r al e_t - r w^2 e_r; j = r (be - w^3) e_t - 3 r w al e_r
        tang, rad = r * (be - w * w * w), -3.0 * r * w * al
        cx, cy = self.centre_m
        px, py = cx + r * c, cy + r * s
        vx, vy = -r * w * s, r * w * c
        ax, ay = -r * al * s - r * w * w * c, r * al * c - r * w * w * s
        jx, jy = -tang * s + rad * c, tang * c + rad * s
        if t < self.ramp_s and self._offset != (0.0, 0.0):
            f, df, ddf, dddf = smoothstep(t / self.ramp_s)
            k = 1.0 / self.ramp_s
            (ox, oy) = self._offset
            px, py = px + ox * (1.0 - f), py + oy * (1.0 - f)
            vx, vy = vx - ox * df * k, vy - oy * df * k
            ax, ay = ax - ox * ddf * k * k, ay - oy * ddf * k * k
            jx, jy = jx - ox * dddf * k ** 3, jy - oy * dddf * k ** 3
        rise, ang_rate = self._rise, abs(w)
        return _flat(px, py, self._z0 + rise * ang, vx, vy, rise * ang_rate, ax, ay,
                     rise * sg * al, jx, jy, rise * sg * be, self._yaw, 0.0)

    def end(self) -> FlatOutput:
        if self._end is None:
            raise ValueError("an open-ended Circle (turns = inf) has no end: cut it first")
        return self._end

    def lap_start_time_s(self, lap: int) -> float:
        """Time [s, from the segment start] at which lap `lap` (0, 1, ...) begins."""
        if lap < 0 or lap >= self.turns:
            raise ValueError(f"lap {lap} is not among the {self.turns:g} turns")
        return self._angle.time_at(_TWO_PI * lap)

    def lap_start_times_s(self, count: int | None = None) -> list[float]:
        """Start times of the first `count` laps (default: every lap, a partial last one too)."""
        if count is None:
            if math.isinf(self.turns):
                raise ValueError("an open-ended Circle has endless laps: give a count")
            count = math.ceil(self.turns - 1e-12)
        return [self.lap_start_time_s(k) for k in range(count)]


class PaperCircle:
    """The paper's reference exactly, from t = 0 and with no ramp (open-ended).

    Px = R sin(2 pi t / T), Py = R cos(2 pi t / T), Pz = climb t, with R = 10 m,
    T = 20 s and climb = 0.001 m/s by default: clockwise seen from above, starting at
    (0, R, 0) with velocity (2 pi R / T, 0, climb), so it does not start at rest and
    cannot be chained after a segment that ends at rest. Yaw stays at `yaw_rad`.
    """

    duration_s = math.inf

    def __init__(self, radius_m: float = 10.0, period_s: float = 20.0,
                 climb_rate_m_s: float = 0.001, yaw_rad: float = 0.0):
        self.radius_m = _positive("radius_m", radius_m)
        self.period_s = _positive("period_s", period_s)
        self.climb_rate_m_s = float(climb_rate_m_s)
        self.yaw_rad = float(yaw_rad)
        self.omega_rad_s = _TWO_PI / self.period_s

    def flat(self, t_s: float) -> FlatOutput:
        t = max(t_s, 0.0)
        r, w = self.radius_m, self.omega_rad_s
        s, c = math.sin(w * t), math.cos(w * t)
        rw, rw2, rw3 = r * w, r * w * w, r * w * w * w
        return _flat(r * s, r * c, self.climb_rate_m_s * t,
                     rw * c, -rw * s, self.climb_rate_m_s,
                     -rw2 * s, -rw2 * c, 0.0,
                     -rw3 * c, rw3 * s, 0.0, self.yaw_rad, 0.0)

    def end(self) -> FlatOutput:
        raise ValueError("the paper's circle is open-ended and has no end")

    def lap_start_time_s(self, lap: int) -> float:
        """Time [s] at which lap `lap` (0, 1, ...) begins: lap * period."""
        return lap * self.period_s


def paper_circle_reference() -> PaperCircle:
    """The reference trajectory of the paper's simulation (R = 10 m, T = 20 s, 1 mm/s climb)."""
    return PaperCircle()


class Trajectory:
    """Segments chained in time: each starts at the previous one's end time and state.

    Build the next segment from ``next_start()``; ``append`` checks that it really
    starts there. ``flat(t)`` takes absolute time [s]; before the first segment it gives
    the first segment's start, after the last finite one its final state.
    ``cut(t)`` ends the sequence at t (to re-plan mid-segment).
    """

    def __init__(self, start: FlatOutput, start_time_s: float = 0.0):
        self._tail: FlatOutput | None = start
        self._segments: list[Segment] = []
        self._starts: list[float] = []
        self._durations: list[float] = []
        self.start_time_s = float(start_time_s)
        self.end_time_s = self.start_time_s

    def __len__(self) -> int:
        return len(self._segments)

    @property
    def segments(self) -> tuple[Segment, ...]:
        return tuple(self._segments)

    def start_time_of(self, index: int) -> float:
        """Absolute start time [s] of segment `index`."""
        return self._starts[index]

    def next_start(self) -> FlatOutput:
        """The state the next segment must start from (the last one's end)."""
        if self._tail is None:
            raise ValueError("the last segment is open-ended: cut() the trajectory first")
        return self._tail

    def append(self, segment: Segment) -> float:
        """Add `segment` at the current end time; returns its absolute start time [s]."""
        start = self.next_start()
        first = segment.flat(0.0)
        if (np.max(np.abs(first.position_m - start.position_m)) > _JOIN_TOLERANCE
                or np.max(np.abs(first.velocity_m_s - start.velocity_m_s)) > _JOIN_TOLERANCE):
            raise ValueError(
                f"{type(segment).__name__} starts at {first.position_m.tolist()} m, "
                f"{first.velocity_m_s.tolist()} m/s but the trajectory is at "
                f"{start.position_m.tolist()} m, {start.velocity_m_s.tolist()} m/s: build it "
                "from next_start()")
        t0 = self.end_time_s
        self._segments.append(segment)
        self._starts.append(t0)
        self._durations.append(segment.duration_s)
        self.end_time_s = t0 + segment.duration_s
        self._tail = None if math.isinf(segment.duration_s) else segment.end()
        return t0

    def index_at(self, t_s: float) -> int:
        """Index of the segment active at absolute time t_s (-1 when there is none)."""
        if not self._segments:
            return -1
        return max(bisect.bisect_right(self._starts, t_s) - 1, 0)

    def flat(self, t_s: float) -> FlatOutput:
        i = self.index_at(t_s)
        if i < 0:
            return self._tail
        local = t_s - self._starts[i]
        return self._segments[i].flat(min(local, self._durations[i]))

    def cut(self, t_s: float) -> FlatOutput:
        """Drop everything after t_s and return the state there; append the next segment."""
        i = self.index_at(t_s)
        if i < 0 or t_s >= self.end_time_s:
            return self.next_start()
        local = max(t_s - self._starts[i], 0.0)
        state = self._segments[i].flat(local)
        del self._segments[i + 1:], self._starts[i + 1:], self._durations[i + 1:]
        self._durations[i] = local
        self.end_time_s = self._starts[i] + local
        self._tail = state
        return state
