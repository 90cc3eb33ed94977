# mixer.py - the paper's effectiveness matrix, forward mixing and inverse mixing with desaturation
"""Rotor speeds <-> wrench for the paper's "+" quadrotor.

Rotor 1 is at the front (+x body), 2 left (+y), 3 back, 4 right. Rotors 1 and 3 spin
counter-clockwise seen from above (about +z body, FLU), 2 and 4 clockwise: the yaw row
below (a rotor's reaction torque opposes its spin, so -cQ for rotors 1 and 3) and the
plant's gyroscopic term (``sitl/dynamics.py``: rotor momentum Jr (w1 - w2 + w3 - w4) e_z)
both say so; the paper's text calls 1 and 3 clockwise, and the equations are followed
(``tests/test_rotor_directions.py`` holds the mixer, the plant and this text together).
With ``s = omega**2`` (rotor speeds squared, [(rad/s)^2]) the wrench
``w = [T, tau_phi, tau_theta, tau_psi]`` ([N, N m, N m, N m]) is ``w = M @ s`` with the
paper's effectiveness matrix, exactly::

    M = [[ cT,     cT,     cT,     cT   ],
         [ 0,      d cT,   0,     -d cT ],
         [-d cT,   0,      d cT,   0    ],
         [-cQ,     cQ,    -cQ,     cQ   ]]

whose inverse is, per rotor, with ``c = T/4cT``, ``R = tau_phi/2dcT``,
``P = tau_theta/2dcT`` and ``Y = tau_psi/4cQ``::

    s1 = c - P - Y     s2 = c + R + Y     s3 = c + P - Y     s4 = c - R + Y

`InverseMixer` allocates a requested wrench with that inverse. When a rotor would need
``s_i`` outside ``[omega_min**2, omega_max**2]`` it keeps the wrench
``[T', k tau_phi, k tau_theta, m tau_psi]`` defined by, in order of priority:

1. Thrust: ``T' = T`` clipped into ``[4 cT omega_min**2, 4 cT omega_max**2]`` (outside
   that range no torque at all can be made), then lowered, never raised, until the full
   roll and pitch fit under the ceiling: the mean rotor ``c`` goes down to
   ``s_max - max(|P|, |R|)``, but not below the middle of the range, where the most roll
   and pitch fit (PX4's desaturation with airmode off: thrust is reduced for attitude,
   never increased). Not with ``attitude_first=False`` (a vehicle still on the ground,
   which the ground holds level: there a torque asked for an estimator's tilt error of
   2 deg kept the thrust below the weight, and it never took off).
2. Roll and pitch: ``k`` is the largest factor in [0, 1] for which SOME yaw factor
   ``m`` in [0, 1] makes all four rotors feasible. Roll and pitch are scaled together,
   so the tilt direction is kept.
3. Yaw: ``m`` is the largest factor in [0, 1] that is feasible with that ``k``.

This is the lexicographic (prioritised) optimum: roll/pitch are never cut while any
reduction of yaw, partial or total, would let more of them fit, and yaw is never cut
further than the roll/pitch kept require. The subtle case: yaw shifts the mean of each
rotor pair (1, 3 by -Y, 2, 4 by +Y), so a yaw of the right sign moves a pair away from
the bound that limits its roll or pitch, and a larger roll/pitch fits WITH part of the
yaw than with none. E.g. at hover the floor is nearer than the ceiling, so a pitch that
drives rotor 1 to the floor gains from a negative yaw (it lifts 1 and 3) until the pair
1/3 spans exactly [omega_min**2, omega_max**2]; the yaw beyond that is given up, even
if all of it would fit with a smaller pitch. (The older order, roll/pitch scaled at
zero yaw and yaw re-added afterwards, as PX4's sequential desaturation and ArduPilot's
matrix mixer do, leaves that roll/pitch authority unused.) When the full roll/pitch
fits with some yaw, step 2 gives k = 1 and step 3 keeps the most yaw with it.

With ``p = |P|``, ``r = |R|``, ``u = m Y`` and ``c`` (after the clip) in
``[s_min, s_max]``, ``A = c - s_min``, ``B = s_max - c``, the four rotors are feasible
iff ``p k - B <= u <= A - p k`` (pair 1/3) and ``r k - A <= u <= B - r k`` (pair 2/4),
with ``u`` between 0 and Y. Eliminating ``u`` (every lower bound below every upper
bound) gives ``k`` in closed form; ``u`` is then the end of its interval towards Y.
Exact, a few float operations, no iteration. Its arithmetic is compiled
(``autopilot.control.control_kernels.mix``).

Why this order: thrust and roll/pitch torque keep the vehicle in the air and level,
and a quadrotor's yaw authority (cQ, about 6 times smaller than d cT here) is the
weakest and the least urgent, so yaw is given up first. At the ceiling, attitude comes
before thrust, as in PX4 and ArduPilot: a vehicle that keeps its attitude and sinks
recovers, one that keeps its thrust and loses its attitude does not. Keeping the thrust
flipped a 20 % heavier vehicle taking off into a 5 m/s wind with turbulence
(experiments.robustness, case combined, seed 17): thrust-to-weight 1.67, so at 40 deg of
tilt the thrust asked for left no roll authority, and it rolled past 78 deg.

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

from autopilot.control.control_native import mix as _mix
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
        # The hot path uses the inverse's structure (module docstring): one coefficient
        # each for thrust, roll/pitch and yaw. Taken from the inverse itself, and the
        # inverse checked to have that structure, so the two cannot drift apart.
        a_t, a_rp, a_y = minv[0, 0], minv[2, 2], minv[1, 3]
        pattern = np.array([[a_t, 0.0, -a_rp, -a_y], [a_t, a_rp, 0.0, a_y],
                            [a_t, 0.0, a_rp, -a_y], [a_t, -a_rp, 0.0, a_y]])
        if not np.allclose(minv, pattern, rtol=1e-9, atol=0.0):
            raise ValueError("the effectiveness matrix is not the paper's '+' layout")
        self._a_t, self._a_rp, self._a_y = float(a_t), float(a_rp), float(a_y)
        self._omega_min = w_min
        self._omega_max = w_max
        self._s_min = w_min * w_min
        self._s_max = w_max * w_max
        self._tol = _REL_TOL * self._s_max
        # what the compiled mix takes (control_kernels.mix)
        self._coeffs = (self._a_t, self._a_rp, self._a_y, self._s_min, self._s_max, self._tol)
        self._m = np.ascontiguousarray(self._m, dtype=np.float64)   # (the kernel reads it so)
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

    def mix(self, wrench: Sequence[float] | np.ndarray,
            attitude_first: bool = True) -> MixResult:
        """Rotor speeds for a wrench, desaturated in the module's stated order.

        Parameters
        ----------
        wrench : array_like, shape (4,)
            Requested ``[T (N), tau_phi, tau_theta, tau_psi (N m)]``; must be finite.
        attitude_first : bool
            At the ceiling, lower the thrust for roll and pitch (in the air); False keeps
            the thrust (on the ground, before lift-off).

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
        # (four floats, unpacked above: the built kernel checks nothing, and another
        # length is memory it misreads)
        omega, saturated, achieved = _mix((t, tau_phi, tau_theta, tau_psi),
                                          bool(attitude_first), self._coeffs, self._m)
        return MixResult(np.array(omega), saturated, np.array(achieved))
