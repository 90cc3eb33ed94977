# mixer.py - the paper's effectiveness matrix, forward mixing and inverse mixing with desaturation
"""Rotor speeds <-> wrench for the paper's "+" quadrotor.

Rotor 1 is at the front (+x body), 2 left (+y), 3 back, 4 right; rotors 1 and 3 spin
clockwise, 2 and 4 counter-clockwise. With ``s = omega**2`` (rotor speeds squared,
[(rad/s)^2]) the wrench ``w = [T, tau_phi, tau_theta, tau_psi]`` ([N, N m, N m, N m])
is ``w = M @ s`` with the paper's effectiveness matrix, exactly::

    M = [[ cT,     cT,     cT,     cT   ],
         [ 0,      d cT,   0,     -d cT ],
         [-d cT,   0,      d cT,   0    ],
         [-cQ,     cQ,    -cQ,     cQ   ]]

`InverseMixer` allocates a requested wrench with the inverse of ``M`` (computed once)
and, when a rotor would need ``s_i`` outside ``[omega_min**2, omega_max**2]``, gives up
parts of the request in this order:

1. Keep T, tau_phi and tau_theta; scale tau_psi toward zero (same sign) by the largest
   factor in [0, 1] that makes all four rotors feasible. (That factor can exist even
   when zero yaw is infeasible: yaw lifts one rotor pair, which may be what a large
   roll or pitch torque needs; then roll/pitch are kept in full.)
2. If no yaw factor in [0, 1] works: clip T into
   ``[4 cT omega_min**2, 4 cT omega_max**2]``, then scale (tau_phi, tau_theta) together,
   keeping their direction, by the largest feasible factor in [0, 1].
3. Re-add as much of tau_psi as then fits (possibly none).

Each ``s_i`` is affine in a scale factor ``k`` (``s_i = base_i + k dir_i``), so every
"largest feasible factor" is the upper end of an intersection of four intervals: exact
and cheap, no iteration.

Why this order: thrust and roll/pitch torque keep the vehicle in the air and level,
and a quadrotor's yaw authority (cQ, about 6 times smaller than d cT here) is the
weakest and the least urgent, so yaw is given up first, as PX4's control allocator
and ArduPilot's motor mixer do. Thrust is clipped before roll/pitch are reduced
because no torque at all can be made at a thrust outside the feasible range.

Rotors are never clipped one by one into a different torque: the returned speeds
produce exactly `MixResult.wrench_achieved` (the final clamp into the bounds only
absorbs floating-point round-off), and `MixResult.saturated` says whether any part of
the request was given up.

The hot path (`InverseMixer.mix`, 250 Hz) is plain-float arithmetic on the four
rotors: for 4-vectors numpy's per-call overhead costs more than the arithmetic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from autopilot.vehicle.params import VehicleParams

__all__ = ["effectiveness_matrix", "forward_mix", "MixResult", "InverseMixer"]

# Feasibility tolerance, relative to omega_max**2: a rotor this close outside its
# bounds counts as inside (then clamped), so round-off alone never reports saturation.
_REL_TOL = 1e-12


def effectiveness_matrix(params: VehicleParams) -> np.ndarray:
    """The paper's effectiveness matrix M, ``w = M @ omega**2``.

    Parameters
    ----------
    params : VehicleParams
        Uses ``thrust_coeff`` cT [N/(rad/s)^2], ``torque_coeff`` cQ [N m/(rad/s)^2] and
        ``arm_length_m`` d [m].

    Returns
    -------
    np.ndarray
        (4, 4) matrix; rows T [N], tau_phi, tau_theta, tau_psi [N m], columns rotors
        1..4 (front, left, back, right), entries per [(rad/s)^2].
    """
    ct, cq, d = params.thrust_coeff, params.torque_coeff, params.arm_length_m
    return np.array([[ct, ct, ct, ct],
                     [0.0, d * ct, 0.0, -d * ct],
                     [-d * ct, 0.0, d * ct, 0.0],
                     [-cq, cq, -cq, cq]])


def forward_mix(omega_rad_s: Sequence[float] | np.ndarray, params: VehicleParams) -> np.ndarray:
    """Wrench produced by four rotor speeds.

    Parameters
    ----------
    omega_rad_s : array_like, shape (4,)
        Speeds of rotors 1..4 (front, left, back, right) [rad/s]. The sign is ignored:
        thrust and reaction torque go with ``omega**2``, as in the paper.
    params : VehicleParams
        Vehicle whose cT, cQ and d are used.

    Returns
    -------
    np.ndarray
        ``[T (N), tau_phi (N m), tau_theta (N m), tau_psi (N m)]``.
    """
    omega = np.asarray(omega_rad_s, dtype=float)
    if omega.shape != (4,):
        raise ValueError(f"omega_rad_s must have shape (4,), got {omega.shape}")
    return effectiveness_matrix(params) @ np.square(omega)


@dataclass(frozen=True)
class MixResult:
    """Output of `InverseMixer.mix`.

    Attributes
    ----------
    omega_rad_s : np.ndarray, shape (4,)
        Commanded speeds of rotors 1..4 (front, left, back, right) [rad/s], each within
        ``[omega_min, omega_max]``.
    saturated : bool
        True when part of the requested wrench had to be given up.
    wrench_achieved : np.ndarray, shape (4,)
        ``[T (N), tau_phi, tau_theta, tau_psi (N m)]`` that `omega_rad_s` really
        produces (``forward_mix(omega_rad_s)``); equals the request unless `saturated`.
    """

    omega_rad_s: np.ndarray
    saturated: bool
    wrench_achieved: np.ndarray


def _largest_scale(base: list[float], dirn: list[float], s_min: float, s_max: float,
                   tol: float) -> tuple[float, float]:
    """Feasible interval [lo, hi] of k in [0, 1] with ``s_min <= base + k dirn <= s_max``.

    Returns ``lo > hi`` when no k in [0, 1] is feasible.
    """
    lo, hi = 0.0, 1.0
    for b, d in zip(base, dirn):
        if d > 0.0:
            hi = min(hi, (s_max - b) / d)
            lo = max(lo, (s_min - b) / d)
        elif d < 0.0:
            hi = min(hi, (s_min - b) / d)
            lo = max(lo, (s_max - b) / d)
        elif b < s_min - tol or b > s_max + tol:
            return 1.0, 0.0
    return lo, hi


class InverseMixer:
    """Wrench -> rotor speeds, by the inverse effectiveness matrix plus desaturation.

    Parameters
    ----------
    params : VehicleParams
        Vehicle model (cT, cQ, d and, unless overridden, the rotor speed limits).
    omega_min_rad_s : float, optional
        Lowest rotor speed the mixer commands [rad/s] (armed idle); default
        ``params.rotor_speed_min_rad_s``.
    omega_max_rad_s : float, optional
        Highest rotor speed the mixer commands [rad/s]; default
        ``params.rotor_speed_max_rad_s``.

    Notes
    -----
    The desaturation order is given in the module docstring.
    """

    def __init__(self, params: VehicleParams, omega_min_rad_s: float | None = None,
                 omega_max_rad_s: float | None = None) -> None:
        w_min = params.rotor_speed_min_rad_s if omega_min_rad_s is None else float(omega_min_rad_s)
        w_max = params.rotor_speed_max_rad_s if omega_max_rad_s is None else float(omega_max_rad_s)
        if not (math.isfinite(w_min) and math.isfinite(w_max) and 0.0 <= w_min < w_max):
            raise ValueError(f"need 0 <= omega_min < omega_max, got {w_min}, {w_max} rad/s")
        self._m = effectiveness_matrix(params)
        minv = np.linalg.inv(self._m)
        # Drop the inverse's round-off crumbs (~1e-17 relative) so that structural zeros
        # stay exact: e.g. tau_phi must not touch rotors 1 and 3 at all.
        minv[np.abs(minv) < 1e-12 * np.abs(minv).max()] = 0.0
        self._minv = minv
        self._m_rows = tuple(tuple(row) for row in self._m.tolist())
        self._minv_rows = tuple(tuple(row) for row in minv.tolist())
        self._omega_min = w_min
        self._omega_max = w_max
        self._s_min = w_min * w_min
        self._s_max = w_max * w_max
        self._tol = _REL_TOL * self._s_max
        ct = params.thrust_coeff
        self._thrust_min = 4.0 * ct * self._s_min
        self._thrust_max = 4.0 * ct * self._s_max

    @property
    def omega_min_rad_s(self) -> float:
        """Lowest commanded rotor speed [rad/s]."""
        return self._omega_min

    @property
    def omega_max_rad_s(self) -> float:
        """Highest commanded rotor speed [rad/s]."""
        return self._omega_max

    @property
    def thrust_range_n(self) -> tuple[float, float]:
        """Feasible total thrust with zero torque, ``4 cT omega_{min,max}**2`` [N]."""
        return self._thrust_min, self._thrust_max

    def allocate_unbounded(self, wrench: Sequence[float] | np.ndarray) -> np.ndarray:
        """Ideal allocation ``s = M^-1 w``, no speed limits.

        Parameters
        ----------
        wrench : array_like, shape (4,)
            ``[T (N), tau_phi, tau_theta, tau_psi (N m)]``.

        Returns
        -------
        np.ndarray, shape (4,)
            Rotor speeds squared ``omega_i**2`` [(rad/s)^2] for rotors 1..4. Entries may
            be negative (a wrench no real rotor can make) or above ``omega_max**2``; this
            is for analysis and ideal-actuator models, not for commanding motors.
        """
        w = np.asarray(wrench, dtype=float)
        if w.shape != (4,):
            raise ValueError(f"wrench must have shape (4,), got {w.shape}")
        return self._minv @ w

    def mix(self, wrench: Sequence[float] | np.ndarray) -> MixResult:
        """Rotor speeds for a wrench, desaturated in the module's stated order.

        Parameters
        ----------
        wrench : array_like, shape (4,)
            Requested ``[T (N), tau_phi, tau_theta, tau_psi (N m)]``; must be finite.

        Returns
        -------
        MixResult
            Speeds within ``[omega_min, omega_max]``, whether the request was cut, and
            the wrench those speeds produce.

        Raises
        ------
        ValueError
            If `wrench` does not hold four finite numbers.
        """
        if isinstance(wrench, np.ndarray):
            if wrench.shape != (4,):
                raise ValueError(f"wrench must have shape (4,), got {wrench.shape}")
            t, tau_phi, tau_theta, tau_psi = wrench.tolist()
        else:
            t, tau_phi, tau_theta, tau_psi = map(float, wrench)
        if not (math.isfinite(t) and math.isfinite(tau_phi) and math.isfinite(tau_theta)
                and math.isfinite(tau_psi)):
            raise ValueError(f"wrench must be finite, got {list(wrench)}")
        s_min, s_max, tol = self._s_min, self._s_max, self._tol
        # Per rotor: s_i = thrust part + roll/pitch part + yaw part.
        thrust = [r[0] * t for r in self._minv_rows]
        rollpitch = [r[1] * tau_phi + r[2] * tau_theta for r in self._minv_rows]
        yaw = [r[3] * tau_psi for r in self._minv_rows]
        s = [a + b + c for a, b, c in zip(thrust, rollpitch, yaw)]

        saturated = False
        for si in s:
            if si < s_min - tol or si > s_max + tol:
                saturated = True
                break
        if saturated:
            base = [a + b for a, b in zip(thrust, rollpitch)]
            # 1. Keep T and roll/pitch, give up yaw only as much as needed.
            lo, hi = _largest_scale(base, yaw, s_min, s_max, tol)
            if lo <= hi:
                s = [b + hi * y for b, y in zip(base, yaw)]
            else:
                # 2. Clip T, then scale roll/pitch together. At k = 0 all rotors are
                # equal and within bounds, so the feasible interval contains 0.
                t_clipped = min(max(t, self._thrust_min), self._thrust_max)
                thrust = [r[0] * t_clipped for r in self._minv_rows]
                _, k_rp = _largest_scale(thrust, rollpitch, s_min, s_max, tol)
                base = [a + max(k_rp, 0.0) * b for a, b in zip(thrust, rollpitch)]
                # 3. Re-add what yaw fits; k = 0 is again feasible.
                _, k_yaw = _largest_scale(base, yaw, s_min, s_max, tol)
                s = [b + max(k_yaw, 0.0) * y for b, y in zip(base, yaw)]

        # Clamp only absorbs round-off (the scales above made every s_i feasible).
        omega = [math.sqrt(min(max(si, s_min), s_max)) for si in s]
        s = [w * w for w in omega]
        achieved = [r[0] * s[0] + r[1] * s[1] + r[2] * s[2] + r[3] * s[3] for r in self._m_rows]
        return MixResult(np.array(omega), saturated, np.array(achieved))
