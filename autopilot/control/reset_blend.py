# reset_blend.py - the reference carried over an estimator's reset, then brought back
"""When the estimator resets its position (it jumps to a GPS it had refused too long),
the vehicle has not moved, but its estimate has: tracking the reference unchanged would
see the jump as a step of the position error and fly it out at once. PX4 shifts its
position setpoint by the reset's delta for the same reason (the reset counters and
deltas of its local position, read by every flight task).

Here the reference is shifted by the delta at the reset, so the error does not jump,
and the shift is then brought back to zero along the quintic smoothstep (minimum jerk:
no step in the acceleration, so none in the tilt asked for) in the time that keeps its
speed within ``MAX_SPEED_M_S`` and its acceleration within ``MAX_ACCEL_M_S2``. The
vehicle so rejoins the plan from where it really is, gently. A reset during a blend
is brought back on its own, on top. No I/O, no clock: times are the flight core's.
"""
from __future__ import annotations

import math

import numpy as np

from autopilot.control.trajectory import FlatOutput, smoothstep

__all__ = ["ResetBlend", "MAX_SPEED_M_S", "MAX_ACCEL_M_S2"]

MAX_SPEED_M_S = 2.0      # the blend's peak speed at most [m/s]
MAX_ACCEL_M_S2 = 1.0     # its peak acceleration at most [m/s^2]
# the quintic smoothstep's peak rate and curvature, over its duration T:
# s' <= 15/8 at u = 1/2, |s''| <= 10/sqrt(3) at u = 1/2 -+ sqrt(3)/6
_PEAK_RATE = 15.0 / 8.0
_PEAK_CURVATURE = 10.0 / math.sqrt(3.0)


class ResetBlend:
    """The shift added to the reference after estimator resets; zero when none.

    Each reset's shift is brought back on its own, and the shifts add up: a reset during
    an earlier one's return leaves that return's velocity as it was (restarting one
    blend from the sum stepped the reference's velocity by the first one's 1.9 m/s,
    and the law's answer kicked the vehicle to 66 deg of tilt)."""

    def __init__(self):
        self._blends: list[tuple[np.ndarray, float, float]] = []   # (shift, start, T)

    @property
    def active(self) -> bool:
        return bool(self._blends)

    def remaining_m(self, t_s: float) -> np.ndarray:
        """The shift still applied at `t_s` [m, ENU]."""
        total = np.zeros(3)
        for shift, start_s, duration_s in self._blends:
            u = (t_s - start_s) / duration_s
            if u < 1.0:
                total += shift * (1.0 - smoothstep(max(0.0, u))[0])
        return total

    def start(self, t_s: float, delta_m) -> None:
        """The estimate jumped by `delta_m` [m, ENU] at `t_s`: shift the reference by it
        and bring the shift back from now."""
        shift = np.asarray(delta_m, dtype=float)
        distance = float(np.linalg.norm(shift))
        if distance > 0.0:
            self._blends.append((shift, t_s, max(
                _PEAK_RATE * distance / MAX_SPEED_M_S,
                math.sqrt(_PEAK_CURVATURE * distance / MAX_ACCEL_M_S2))))

    def apply(self, t_s: float, ref: FlatOutput | None, horizontal: bool = True
              ) -> FlatOutput | None:
        """`ref` with the shifts at `t_s` and their rates added (itself when none is
        left). horizontal False: the vertical part only (a reference that takes its
        horizontal position from the estimate jumps with it already)."""
        if ref is None or not self._blends:
            return ref
        self._blends = [b for b in self._blends if t_s < b[1] + b[2]]
        if not self._blends:
            return ref
        p, v, a, j = (ref.position_m.copy(), ref.velocity_m_s.copy(),
                      ref.acceleration_m_s2.copy(), ref.jerk_m_s3.copy())
        axes = slice(0, 3) if horizontal else slice(2, 3)
        for shift, start_s, T in self._blends:
            s, ds, dds, ddds = smoothstep(max(0.0, (t_s - start_s) / T))
            p[axes] += shift[axes] * (1.0 - s)
            v[axes] -= shift[axes] * (ds / T)
            a[axes] -= shift[axes] * (dds / T ** 2)
            j[axes] -= shift[axes] * (ddds / T ** 3)
        return FlatOutput(p, v, a, j, ref.yaw_rad, ref.yaw_rate_rad_s)

    def clear(self) -> None:
        """No shift (on the ground, disarmed: a fresh start takes the estimate)."""
        self._blends = []
