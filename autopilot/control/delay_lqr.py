# delay_lqr.py - the LQR redesigned for a late loop: motor lag and link delay in the model
"""A tracking law for a loop whose commands take effect `d` frames late.

The paper's K is designed in continuous time for a plant with neither the 20 ms motor
lag nor any delay. Its attitude loop is fast (closed-loop poles near -18 +- 100j rad/s
with the lag), so its margin is thin: sampled at 250 Hz with the lag it is stable with
no delay, and unstable with one frame of it (spectral radius 1.04; tests prove both).
A real-time link adds that delay and more (``sitl --link-delay-ms``).

This design puts what the loop really is into the model, and minimises the paper's cost
on it (its Q and R, sampled: Q h and R h). The discrete model, one frame h long, has the
state

    z = [e (12), w (4), u_{k-1}, ..., u_{k-d}]

e the tracking error as the paper's law forms it, w the wrench the motors deliver now
(first-order lag, ``with_motor_lag``; deviations from the feedforward), and the commands
sent but not yet applied; u_{k-d} is applied in this frame. Its gain uses all of them:
it knows what is already on the way, which is what the paper's K cannot.

The LQI (``--controller lqi``) is the same design with three more states at the end,
the integrals of the x, y, z errors, i_{k+1} = i_k + h e_k[0:3] [m s], weighted by
``q_integral_diag``: a vehicle heavier than the model, or a steady wind, leaves no
steady error. They do not integrate while the mixer gives up part of the command (its
anti-windup: conditional integration, as PX4's rate loop stops its integrators when
the actuators saturate), nor on the ground, and each is held within
``INTEGRAL_LIMIT_M_S``.

The delay is measured (TIMESYNC on the simulator link) and jitters, and a design for
exactly `d` frames is stable only near `d`. So the design is checked for the loop as it
will fly (the controller's own, model-based w) at every delay from one frame below the
shortest measured to one above the longest, and R is scaled up (a slower, more damped
loop) until all of those are stable with a margin (radius below RADIUS_LIMIT, or just
above the design's own slowest mode when that is slower: an LQI's integrators): the
smallest scale of ``R_SCALES`` that is. Pure functions and a small class; no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.control.config import ControllerConfig
from autopilot.control.law import LqrController
from autopilot.control.linear_model import hover_linearization, with_motor_lag, zoh_discretize
from autopilot.control.lqr import dlqr_gain
from autopilot.messages import Setpoint
from autopilot.vehicle.params import VehicleParams

__all__ = ["DelayDesign", "DelayedLqrController", "design_for_delay", "loop_radius",
           "INTEGRAL_LIMIT_M_S",
           "delay_frames", "MAX_DELAY_FRAMES", "R_SCALES", "RADIUS_LIMIT"]

MAX_DELAY_FRAMES = 25          # 100 ms at 250 Hz; a longer delay is designed as this one
R_SCALES = (1.0, 1.5, 2.0, 3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0)
RADIUS_LIMIT = 0.995           # the margin: every checked delay's loop radius below this
INTEGRAL_LIMIT_M_S = 0.2       # each LQI integrator's bound [m s]: 20 % more mass needs
                               # 0.03 m s of the z one (its gain is about 30 N / (m s))
_N_X, _N_U, _N_I = 12, 4, 3
_N_Z = _N_X + _N_U             # error and motor wrench


@dataclass(frozen=True)
class DelayDesign:
    """Gains on [e, w, u_{k-1}..u_{k-d}] (4 x (16 + 4 d)), and on [.., i] (3 more) with
    `integrators`, for `delay_frames` d, with the R scale it needed and the delays
    [lo, hi] it was checked at (its worst radius)."""

    K: np.ndarray
    delay_frames: int
    r_scale: float
    checked_frames: tuple[int, int]
    worst_radius: float
    lag_pole: float            # exp(-h / tau): the motor lag over one frame
    frame_s: float = 0.004     # h [s]
    integrators: bool = False
    radius_limit: float = RADIUS_LIMIT   # what `worst_radius` must stay below

    @property
    def robust(self) -> bool:
        return self.worst_radius < self.radius_limit


def _sampled_plant(vehicle: VehicleParams, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of [e, w] over one frame, zero-order hold on the command."""
    a, b = hover_linearization(vehicle)
    aa, ba = with_motor_lag(a, b, vehicle.motor_time_constant_s)
    return zoh_discretize(aa, ba, 1.0 / rate_hz)


def _augmented(phi: np.ndarray, gamma: np.ndarray, d: int, frame_s: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """The model with `d` frames of delay: state [e, w, u_{k-1}..u_{k-d}], input u_k;
    with `frame_s` [s], the error integrators [i_x, i_y, i_z] [m s] after them."""
    n_q = _N_Z + _N_U * d
    n = n_q + (_N_I if frame_s is not None else 0)
    a = np.zeros((n, n))
    b = np.zeros((n, _N_U))
    a[:_N_Z, :_N_Z] = phi
    if frame_s is not None:
        a[n_q:, n_q:] = np.eye(_N_I)
        a[n_q:, :_N_I] = frame_s * np.eye(_N_I)     # i += h e[0:3]
    if d == 0:
        b[:_N_Z] = gamma
        return a, b
    a[:_N_Z, n_q - _N_U:n_q] = gamma                # u_{k-d} is applied this frame
    b[_N_Z:_N_Z + _N_U] = np.eye(_N_U)              # u_k joins the queue
    a[_N_Z + _N_U:n_q, _N_Z:n_q - _N_U] = np.eye(_N_U * (d - 1))   # the queue moves on
    return a, b


def loop_radius(phi: np.ndarray, gamma: np.ndarray, K: np.ndarray, design_frames: int,
                true_frames: int, frame_s: float = 0.004) -> float:
    """Spectral radius of the loop flown with gains `K` designed for `design_frames` when
    commands really take `true_frames` to apply. The controller's w is its own model's
    (its commands through the lag, `design_frames` late), as ``DelayedLqrController``
    runs it; the plant's w is the real one. A K with integrator columns (an LQI's) flies
    with its integrators (`frame_s` [s] apart)."""
    dd, dt = design_frames, true_frames
    depth = max(dd, dt, 1)
    n_int = K.shape[1] - (_N_Z + _N_U * dd)
    # state: plant [e, w], controller w_hat, queue u_{k-1}..u_{k-depth}, integrators
    n = _N_Z + _N_U + _N_U * depth + n_int
    q0 = _N_Z + _N_U
    i0 = n - n_int
    slot = lambda j: slice(q0 + _N_U * j, q0 + _N_U * (j + 1))  # noqa: E731  u_{k-1-j}
    law = np.zeros((_N_U, n))                       # u_k = law @ state
    law[:, :_N_X] = -K[:, :_N_X]
    law[:, _N_Z:q0] = -K[:, _N_X:_N_Z]
    for j in range(dd):
        law[:, slot(j)] = -K[:, _N_Z + _N_U * j:_N_Z + _N_U * (j + 1)]
    law[:, i0:] = -K[:, K.shape[1] - n_int:]
    m = np.zeros((n, n))
    m[:_N_Z, :_N_Z] = phi
    if dt == 0:
        m[:_N_Z] += gamma @ law
    else:
        m[:_N_Z, slot(dt - 1)] += gamma
    lag = phi[_N_X:, _N_X:]                         # the lag block: exp(-h/tau) I
    m[_N_Z:q0, _N_Z:q0] = lag
    hat_in = gamma[_N_X:]
    if dd == 0:
        m[_N_Z:q0] += hat_in @ law
    else:
        m[_N_Z:q0, slot(dd - 1)] += hat_in
    m[slot(0)] = law
    for j in range(1, depth):
        m[slot(j), slot(j - 1)] = np.eye(_N_U)
    if n_int:
        m[i0:, i0:] = np.eye(n_int)
        m[i0:, :n_int] = frame_s * np.eye(n_int)
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def design_for_delay(vehicle: VehicleParams, config: ControllerConfig, lo_frames: int,
                     hi_frames: int) -> DelayDesign:
    """The least-damped design (smallest R scale) whose loop is stable with a margin at
    every delay in [lo - 1, hi + 1] frames; designed for the middle of [lo, hi]. With none
    robust, the largest scale's (``robust`` False: the caller says so). A delay beyond
    MAX_DELAY_FRAMES is not designed for: the design for that many, not robust."""
    lo = max(0, min(int(lo_frames), MAX_DELAY_FRAMES))
    hi = max(lo, min(int(hi_frames), MAX_DELAY_FRAMES))
    d = (lo + hi + 1) // 2
    phi, gamma = _sampled_plant(vehicle, config.rate_hz)
    lag_pole = float(phi[_N_X, _N_X])
    h = 1.0 / config.rate_hz
    lqi = config.type == "lqi"
    a, b = _augmented(phi, gamma, d, h if lqi else None)
    q = np.zeros((a.shape[0],) * 2)
    q[:_N_X, :_N_X] = config.Q * h
    if lqi:
        q[-_N_I:, -_N_I:] = np.diag(config.q_integral_diag) * h

    def design(scale: float, worst: float | None, checked: tuple[int, int]) -> DelayDesign:
        k = dlqr_gain(a, b, q, config.R * (h * scale))
        # The margin: RADIUS_LIMIT, or just above the design's own slowest mode at its
        # delay (an LQI's integrators, about 1 1/s, sit at 0.9958 by design)
        limit = RADIUS_LIMIT
        if worst is None:
            limit = max(limit, loop_radius(phi, gamma, k, d, d, h) + 1e-4)
            worst = max(loop_radius(phi, gamma, k, d, t, h)
                        for t in range(checked[0], checked[1] + 1))
        return DelayDesign(k, d, scale, checked, worst, lag_pole, h, lqi, limit)

    if hi_frames > MAX_DELAY_FRAMES:
        return design(R_SCALES[-1], math.inf, (lo, int(hi_frames)))
    checked = (max(0, lo - 1), hi + 1)
    for scale in R_SCALES:
        best = design(scale, None, checked)
        if best.robust:
            break
    return best


class DelayedLqrController(LqrController):
    """u = u_ff - K [e, w, u_{k-1}..u_{k-d} (, i)] for a `DelayDesign`.

    w and the queue are the controller's own: the wrench deviations it sent (as the mixer
    achieved them, ``sent``) and their lagged effect, modelled, frame by frame of
    simulated time. A frame not controlled (a backlog skipped: the frames came in a
    burst) kept the command before it, as the simulator does, and enters the model so.
    The queue holds MAX_DELAY_FRAMES commands whatever the design, so that a new design
    takes over what its predecessor sent (``follows``). An LQI design's integrators
    integrate the position error over the frames since the last update, unless ``sent``
    says not to (saturated, on the ground). ``reset`` when nothing is being flown
    (disarmed, spooling, no reference)."""

    def __init__(self, design: DelayDesign, follows: DelayedLqrController | None = None):
        super().__init__(design.K[:, :_N_X])
        self.design = design
        d = self._d = design.delay_frames
        self._k_w = design.K[:, _N_X:_N_Z]
        self._k_queue = design.K[:, _N_Z:_N_Z + _N_U * d]
        self._k_i = design.K[:, _N_Z + _N_U * d:] if design.integrators else None
        self._lag = design.lag_pole
        self._h = design.frame_s
        self._queue = np.zeros((MAX_DELAY_FRAMES, _N_U))   # row j: u_{k-1-j}
        self.reset()
        if follows is not None:
            self._queue[:] = follows._queue
            self._w = follows._w.copy()
            self._i = follows._i.copy()
            self._last_du = follows._last_du.copy()
            self._last_frame = follows._last_frame

    @property
    def integrals_m_s(self) -> tuple[float, float, float]:
        """The LQI's integrals of the x, y, z errors [m s] (yaw-aligned; zeros for an
        LQR)."""
        return tuple(self._i.tolist())

    def reset(self) -> None:
        self._queue[:] = 0.0
        self._w = np.zeros(_N_U)
        self._i = np.zeros(_N_I)
        self._e_pos = np.zeros(_N_I)
        self._frames = 1
        self._last_du = np.zeros(_N_U)
        self._last_frame: int | None = None

    def update(self, x: np.ndarray, setpoint: Setpoint, frame: int | None = None
               ) -> np.ndarray:
        """Thrust and torques [N, N m, N m, N m] for state `x` tracking `setpoint`, on
        frame number `frame` (None: the one after the last)."""
        last = self._last_frame
        self._frames = 1
        if frame is not None and last is not None:
            # The frames between were not controlled: each applied the command before
            # (bounded: beyond the queue's length and the lag's settling all is held)
            skipped = min(frame - last - 1, MAX_DELAY_FRAMES + 100)
            for _ in range(skipped):
                self._advance(self._last_du)
            self._frames = max(1, skipped + 1)
        self._last_frame = frame
        e = self.error(x, setpoint.x_ref)
        u = setpoint.u_ff - self.K @ e - self._k_w @ self._w
        if self._d:
            u -= self._k_queue @ self._queue[:self._d].ravel()
        if self._k_i is not None:
            self._e_pos = e[:_N_I].copy()
            u -= self._k_i @ self._i
        return u

    def sent(self, wrench: np.ndarray, setpoint: Setpoint, integrate: bool = True) -> None:
        """The wrench the mixer achieved for the last ``update`` [N, N m x3]: it joins the
        queue, and the command applied now (d frames old) moves the motors' w. The LQI's
        integrators take that update's position error unless `integrate` is False (the
        mixer gave part of it up; the vehicle is on the ground)."""
        du = np.asarray(wrench, dtype=float) - setpoint.u_ff
        self._last_du = du
        self._advance(du)
        if integrate and self._k_i is not None:
            i = self._i + (self._h * self._frames) * self._e_pos
            self._i = np.clip(i, -INTEGRAL_LIMIT_M_S, INTEGRAL_LIMIT_M_S)

    def _advance(self, du: np.ndarray) -> None:
        """One frame: the command d frames old moves w; `du` joins the queue."""
        d, q = self._d, self._queue
        applied = q[d - 1] if d else du
        self._w = self._lag * self._w + (1.0 - self._lag) * applied
        q[1:] = q[:-1]
        q[0] = du


def delay_frames(delay_s: float, rate_hz: float) -> int:
    """A measured loop delay [s] in whole frames (the simulator applies a command from
    a frame boundary, so a delay is a whole number of them; rounded for float noise)."""
    return max(0, int(math.floor(delay_s * rate_hz + 0.5)))
