# test_pid_cascade.py - the PX4-style PID cascade: its tuning against python-control, its flight
"""The cascade of autopilot/control/pid_cascade.py, checked two ways.

- The tuning: loop models built here, independently of the module (the plant from
  ``control.c2d``, the controllers from the gains, the cascade with
  ``control.interconnect``), measured with ``control.margin`` and ``control.step_info``.
- The flight: the nonlinear plant of the simulator (``sitl.dynamics`` RK4 at 1 kHz, 4
  steps a frame, with the motor lag and limits, as ``sitl.server.Simulation`` runs it), the
  controller fed the true state at 250 Hz, through the inverse mixer.
"""
from __future__ import annotations

import dataclasses
import math
import warnings

import control
import numpy as np
import pytest
from scipy.signal import butter

from autopilot.control.pid_cascade import (GAIN_MARGIN_DB, LOOP_RATIO, PHASE_MARGIN_DEG,
                                           YAW_BANDWIDTH_RATIO, PidCascadeController,
                                           design_pid)
from autopilot.messages import Setpoint
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import load_vehicle
from experiments.inprocess import paper_state
from sitl.dynamics import PlantConstants, hover_state, rk4_steps
from sitl.motors import MotorModel

VEHICLE = load_vehicle()
DESIGN = design_pid(VEHICLE)
GAINS = DESIGN.gains
DT = 1.0 / GAINS.rate_hz
TAU_M = VEHICLE.motor_time_constant_s
G = VEHICLE.gravity_m_s2


# --- loop models, built from the gains alone -------------------------------------------

#: Frequencies [rad/s] up to Nyquist for the margins of a late loop's frequency response
FRD_W = np.logspace(-3.0, math.log10(0.999 * math.pi / DT), 4000)


def _margin(loop, frd: bool = False):
    """(crossover [rad/s], phase margin [deg], gain margin [dB]) by control.margin; frd:
    on the frequency response (a loop tens of frames late has a polynomial of that
    order, whose roots control.margin finds wrongly: 2 deg where the response has 75)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # its 'poly' -> 'frd' fallback notice
        gm, pm, _, wgc = control.margin(control.frd(loop, FRD_W) if frd else loop)
    return float(wgc), float(pm), 20.0 * math.log10(gm)


def _rate_loop(inertia, kp, ki, kd):
    """L(z) of one rate axis: PID (D through the 2nd-order Butterworth) times the
    zero-order-held 1 / (I s (tau s + 1))."""
    z = control.tf([1.0, 0.0], [1.0], DT)
    b, a = butter(2, GAINS.d_cutoff_hz, fs=GAINS.rate_hz)
    pid = kp + ki * DT / (z - 1) + kd * (z - 1) / (DT * z) * control.tf(b, a, DT)
    plant = control.c2d(control.tf([1.0], [inertia * TAU_M, inertia, 0.0]), DT, "zoh")
    return pid * plant


def _gain(k, i, o):
    return control.ss([], [], [], [[k]], dt=DT, inputs=i, outputs=o)


def _pi(kp, ki, i, o):      # kp + ki T / (z - 1): the integral is used a frame after
    return control.ss(control.tf([kp, ki * DT - kp], [1.0, -1.0], DT), inputs=i, outputs=o)


def _junction(plus, minus, out):
    return control.summing_junction([plus, "-" + minus], out, dt=DT)


def _late(signal: str, delay_frames: int):
    """The command `signal` + "_cmd" applied `delay_frames` frames later as `signal`."""
    return control.ss(control.tf([1.0], [1.0] + [0.0] * delay_frames, DT),
                      inputs=signal + "_cmd", outputs=signal)


def _horizontal(open_at=None, gains=GAINS, delay_frames=0):
    """The x/pitch cascade, small-angle (x'' = g theta), sampled at 250 Hz, its torque
    command applied `delay_frames` frames late.

    open_at None: the closed loop x_ref -> x. Else one of "q", "th", "v", "x": the loop
    broken at that measurement (the loops outside it removed), L = -(y / y_measured).
    """
    GAINS = gains   # noqa: N806 - the module's gains unless told otherwise
    levels = ["q", "th", "v", "x"]
    top = 3 if open_at is None else levels.index(open_at)
    n = top + 2   # states tau_act, q, theta, vx, x as far as needed
    i_yy = VEHICLE.iyy_kg_m2
    a = np.array([[-1 / TAU_M, 0, 0, 0, 0], [1 / i_yy, 0, 0, 0, 0], [0, 1, 0, 0, 0],
                  [0, 0, G, 0, 0], [0, 0, 0, 1, 0]])[:n, :n]
    b = np.array([[1 / TAU_M], [0], [0], [0], [0]])[:n]
    plant = control.ss(control.c2d(control.ss(a, b, np.eye(n)[1:], 0), DT, "zoh"),
                       inputs="tau", outputs=levels[:n - 1])
    fb, fa = butter(2, GAINS.d_cutoff_hz, fs=GAINS.rate_hz)
    blocks = [plant, _junction("qsp", "q_m", "eq"),
              _pi(GAINS.rate_p[1], GAINS.rate_i[1], "eq", "upi"),
              control.ss(control.tf(GAINS.rate_d[1] / DT * np.polymul([1, -1], fb),
                                    np.polymul([1, 0], fa), DT), inputs="q_m", outputs="ud"),
              _junction("upi", "ud", "tau_cmd"), _late("tau", delay_frames)]
    if top >= 1:
        blocks += [_junction("thsp", "th_m", "eth"), _gain(GAINS.att_p_rp, "eth", "qsp")]
    if top >= 2:
        blocks += [_junction("vsp", "v_m", "ev"), _pi(GAINS.vel_p_xy, GAINS.vel_i_xy, "ev", "a"),
                   _gain(1.0 / G, "a", "thsp")]
    if top >= 3:
        blocks += [_junction("xr", "x_m", "ex"), _gain(GAINS.pos_p_xy, "ex", "vsp")]
    return _close(blocks, levels, top, open_at, ("qsp", "thsp", "vsp", "xr")[top])


def _vertical(open_at=None, gains=GAINS, delay_frames=0):
    """The height cascade: acceleration command (`delay_frames` late) -> motor lag -> vz
    -> z (T = m (a + g))."""
    GAINS = gains   # noqa: N806
    levels = ["vz", "z"]
    top = 1 if open_at is None else levels.index(open_at)
    n = top + 2   # states a_act, vz, z as far as needed
    a = np.array([[-1 / TAU_M, 0, 0], [1, 0, 0], [0, 1, 0]])[:n, :n]
    b = np.array([[1 / TAU_M], [0], [0]])[:n]
    plant = control.ss(control.c2d(control.ss(a, b, np.eye(n)[1:], 0), DT, "zoh"),
                       inputs="acmd", outputs=levels[:n - 1])
    blocks = [plant, _junction("vzsp", "vz_m", "evz"),
              _pi(GAINS.vel_p_z, GAINS.vel_i_z, "evz", "acmd_cmd"), _late("acmd", delay_frames)]
    if top >= 1:
        blocks += [_junction("zr", "z_m", "ez"), _gain(GAINS.pos_p_z, "ez", "vzsp")]
    return _close(blocks, levels, top, open_at, ("vzsp", "zr")[top])


def _close(blocks, levels, top, open_at, setpoint):
    closed = levels[:top] if open_at is not None else levels
    blocks = blocks + [_gain(1.0, s, s + "_m") for s in closed]
    if open_at is None:
        return control.interconnect(blocks, inputs=setpoint, outputs=levels[-1], dt=DT)
    sys = control.interconnect(blocks, inputs=[open_at + "_m", setpoint], outputs=open_at,
                               dt=DT)
    return -sys[0, 0]


# --- the nonlinear plant -----------------------------------------------------------------

def _fly(plant_vehicle, gains, reference, duration_s, x0, *, report=True, mixer_at=None):
    """Fly the PID on the simulator's plant; log t, X (12), saturated, vel_int (3).

    reference(t) -> (Setpoint, accel_ff); mixer_at(t) -> the InverseMixer of that frame
    (default: the vehicle's); report=False never calls ``sent`` (no mixer feedback).
    """
    ctl = PidCascadeController(VEHICLE, gains)
    mixer = InverseMixer(VEHICLE)
    consts = PlantConstants(plant_vehicle)
    motors = MotorModel(plant_vehicle.motor_time_constant_s,
                        plant_vehicle.rotor_speed_max_rad_s, DT / 4)
    x = list(x0)
    omega = [VEHICLE.hover_rotor_speed_rad_s] * 4   # spun up at the hover the autopilot believes
    rows = []
    for k in range(round(duration_s * GAINS.rate_hz)):
        t = k * DT
        state = paper_state(x)
        setpoint, accel_ff = reference(t)
        mixed = (mixer_at(t) if mixer_at else mixer).mix(ctl.update(state, setpoint, accel_ff))
        if report:
            ctl.sent(mixed.wrench_achieved, mixed.saturated)
        rows.append((t, *state, mixed.saturated, *ctl.vel_int))
        x, omega, _ = rk4_steps(x, omega, mixed.omega_rad_s.tolist(), DT / 4, consts, motors, 4)
    log = np.array(rows, dtype=float)
    return log[:, 0], log[:, 1:13], log[:, 13].astype(bool), log[:, 14:17]


def _hold(position, yaw=0.0):
    sp = Setpoint(0.0, np.array([*position, 0, 0, 0, 0, 0, yaw, 0, 0, 0], dtype=float),
                  np.array([VEHICLE.hover_thrust_n, 0, 0, 0]))
    return lambda t: (sp, (0.0, 0.0, 0.0))


def _settling_time(t, y, target, band):
    """First time after which |y - target| stays within band."""
    outside = np.nonzero(np.abs(y - target) > band)[0]
    return 0.0 if outside.size == 0 else float(t[min(outside[-1] + 1, t.size - 1)])


# --- the tuning ----------------------------------------------------------------------------

def test_rate_loop_is_the_fastest_that_keeps_45_deg_and_6_db():
    # GIVEN the roll rate PID the procedure derived for this vehicle
    kp, ki, kd = GAINS.rate_p[0], GAINS.rate_i[0], GAINS.rate_d[0]
    ixx = VEHICLE.ixx_kg_m2
    # WHEN its open loop (inertia + 20 ms motor lag + the frame's hold) is measured
    wc, pm, gm_db = _margin(_rate_loop(ixx, kp, ki, kd))
    # THEN it keeps the targets, one of them binding (the tune is not detuned) ...
    assert pm >= PHASE_MARGIN_DEG - 1e-6 and gm_db >= GAIN_MARGIN_DB - 1e-6
    assert min(pm - PHASE_MARGIN_DEG, gm_db - GAIN_MARGIN_DB) < 0.1
    assert wc == pytest.approx(DESIGN.crossover_rad_s[0], rel=1e-3)
    # ... a 5 % faster tune of the same shape (Ki ~ Kp^2, Kd ~ Kp) breaks one ...
    s = 1.05
    _, pm_fast, gm_fast = _margin(_rate_loop(ixx, s * kp, s * s * ki, s * kd))
    assert pm_fast < PHASE_MARGIN_DEG or gm_fast < GAIN_MARGIN_DB
    # ... and it is faster than PX4's autotune target on any vehicle (MC_AT_RISE_TIME
    # 0.14 s: a first-order loop of 2.2 / 0.14 = 15.7 rad/s). Measured 87.1 rad/s.
    assert wc > 2.2 / 0.14


def test_yaw_rate_loop_at_its_share_of_roll_with_margin():
    # GIVEN the yaw rate PID
    wc, pm, gm_db = _margin(_rate_loop(VEHICLE.izz_kg_m2, GAINS.rate_p[2], GAINS.rate_i[2],
                                       GAINS.rate_d[2]))
    # THEN its crossover is 0.7 of roll's (PX4 autotune: 0.14 s against 0.2 s), with margin
    assert wc == pytest.approx(YAW_BANDWIDTH_RATIO * DESIGN.crossover_rad_s[0], rel=2e-3)
    assert pm >= PHASE_MARGIN_DEG and gm_db >= GAIN_MARGIN_DB


def test_a_late_loop_gets_a_slower_rate_tune_that_keeps_the_margins():
    # GIVEN the lockstep tune flown one frame late: 25.0 deg, 2.6 dB left
    late = control.tf([1.0], [1.0, 0.0], DT)     # z^-1
    fast = _rate_loop(VEHICLE.ixx_kg_m2, GAINS.rate_p[0], GAINS.rate_i[0], GAINS.rate_d[0])
    assert _margin(fast * late)[1] < PHASE_MARGIN_DEG
    # WHEN the procedure is told of the frame in flight
    design = design_pid(VEHICLE, GAINS.rate_hz, delay_frames=1)
    k = design.gains
    wc, pm, gm_db = _margin(_rate_loop(VEHICLE.ixx_kg_m2, k.rate_p[0], k.rate_i[0],
                                       k.rate_d[0]) * late)
    # THEN on the late model it keeps both margins (the gain margin binds: measured 51.8
    # deg, 6.01 dB) at a lower crossover (56.4 rad/s against 87.1)
    assert pm >= PHASE_MARGIN_DEG and gm_db >= GAIN_MARGIN_DB
    assert wc < 0.8 * DESIGN.crossover_rad_s[0]
    assert k.att_p_rp == pytest.approx(wc / LOOP_RATIO, rel=1e-3)


def test_each_outer_loop_is_four_times_slower_than_the_one_inside():
    # GIVEN the cascade's loops, each broken at its measurement with the inner ones closed
    wc = {lv: _margin(_horizontal(lv)) for lv in ("q", "th", "v", "x")}
    wz = {lv: _margin(_vertical(lv)) for lv in ("vz", "z")}
    # THEN the crossovers step down by the procedure's 4 (the inner loops' own dynamics
    # shift them; measured 3.92, 4.10, 3.68 horizontally, 4.11 and 3.60 in height, where
    # the motor's 1 / tau = 50 rad/s is the velocity loop's inner loop) ...
    ratios = [wc["q"][0] / wc["th"][0], wc["th"][0] / wc["v"][0], wc["v"][0] / wc["x"][0],
              (1.0 / TAU_M) / wz["vz"][0], wz["vz"][0] / wz["z"][0]]
    assert ratios == pytest.approx([LOOP_RATIO] * 5, rel=0.125)
    # ... and every loop keeps 45 deg (measured 45.0, 47.4, 71.3, 75.5; 69.0, 75.5)
    for name, (_, pm, gm_db) in {**wc, **wz}.items():
        assert pm >= PHASE_MARGIN_DEG - 1e-6 and gm_db >= GAIN_MARGIN_DB - 1e-6, name


@pytest.mark.parametrize("delay_frames", [5, 25, 50])
def test_a_late_loop_keeps_every_loops_margins(delay_frames):
    # GIVEN the cascade tuned for a loop `delay_frames` late (20, 100, 200 ms), flown on
    # the model with every command that late
    gains = design_pid(VEHICLE, GAINS.rate_hz, delay_frames=delay_frames).gains
    loops = {**{lv: _margin(_horizontal(lv, gains, delay_frames), frd=True)
                for lv in ("q", "th", "v", "x")},
             **{lv: _margin(_vertical(lv, gains, delay_frames), frd=True) for lv in ("vz", "z")}}
    print(delay_frames, {k: tuple(round(v, 2) for v in m) for k, m in loops.items()})
    # THEN every loop, the height's too, keeps 45 deg and 6 dB (measured 45.0-75.5 deg,
    # 6.0-23.4 dB at each delay)
    for name, (_, pm, gm_db) in loops.items():
        assert pm >= PHASE_MARGIN_DEG - 0.05 and gm_db >= GAIN_MARGIN_DB - 0.05, name
    # AND the height loop tuned on the motor alone, (1 / tau) / 4, would not: unstable
    # 200 ms late (flown: a 0.65 Hz, +-0.7 m oscillation, the rotors saturated 80 % of
    # the time, 30 m off the circle)
    if delay_frames == 50:
        motor_only = dataclasses.replace(gains, vel_p_z=GAINS.vel_p_z, vel_i_z=GAINS.vel_i_z)
        _, pm, gm_db = _margin(_vertical("vz", motor_only, delay_frames), frd=True)
        assert pm < 0.0 or gm_db < 0.0, (pm, gm_db)


# --- the flight ----------------------------------------------------------------------------

def test_one_metre_step_settles_as_the_loop_design_predicts():
    # GIVEN the linear sampled cascade's step response: no overshoot (position and
    # velocity 4x apart is the critically damped pair (s + 2 Kp)^2; the velocity
    # integrator a decade below adds none), 2 % settling in 2.61 s
    info = control.step_info(_horizontal(), T=np.arange(0.0, 15.0, DT),
                             SettlingTimeThreshold=0.02)
    assert info["Overshoot"] < 0.5
    # WHEN the nonlinear vehicle hovering at 5 m is given a 1 m step in x (34 deg of
    # tilt, the rate limit and the mixer's saturation in it)
    t, x, _, _ = _fly(VEHICLE, GAINS, _hold((1.0, 0.0, 5.0)), 8.0, hover_state((0, 0, 5)))
    # THEN it stays inside the 2 % band once there and settles within 1.25 x the linear
    # prediction (measured: no overshoot, 1.94 s against 3.26 s)
    assert x[:, 0].max() <= 1.02
    assert _settling_time(t, x[:, 0], 1.0, 0.02) <= 1.25 * info["SettlingTime"]
    assert np.abs(x[:, 2] - 5.0).max() < 0.03   # the height held meanwhile (1.5 cm)


def test_heavier_vehicle_hovers_without_height_error():
    # GIVEN a plant 20 % heavier than the controller believes, asked to hover at 5 m
    heavy = VEHICLE.replace(mass_kg=1.2 * VEHICLE.mass_kg)
    t, x, _, _ = _fly(heavy, GAINS, _hold((0.0, 0.0, 5.0)), 8.0, hover_state((0, 0, 5)))
    # THEN the velocity integrator takes the missing 0.2 m g: within 1 mm from 5 s on
    # (measured: 3.3 cm of transient sag, inside 1 mm after 3.53 s)
    assert np.abs(x[t >= 5.0, 2] - 5.0).max() < 1e-3
    # WHEN the integrators are taken out (a P-only cascade)
    p_only = dataclasses.replace(GAINS, vel_i_xy=0.0, vel_i_z=0.0)
    t, x, _, _ = _fly(heavy, p_only, _hold((0.0, 0.0, 5.0)), 8.0, hover_state((0, 0, 5)))
    # THEN it sags until Kv_z Kp_z e = 0.2 g: e = 0.2 g / (Kv_z Kp_z) = 5.02 cm
    sag = 0.2 * G / (GAINS.vel_p_z * GAINS.pos_p_z)
    assert 5.0 - x[t >= 5.0, 2] == pytest.approx(sag, rel=1e-3)


def test_mixer_saturated_for_two_seconds_does_not_wind_up():
    # GIVEN a hover at 5 m during which, for 2 s, the mixer can only reach 618 rad/s
    # (99.3 % of the weight): the vehicle sinks with its thrust pinned
    top, full = InverseMixer(VEHICLE, omega_max_rad_s=618.0), InverseMixer(VEHICLE)
    def mixer_at(t):
        return top if 1.0 <= t < 3.0 else full

    window = lambda t: (t >= 1.0) & (t < 3.0)   # noqa: E731
    # WHEN the controller hears what the mixer made of each command (``sent``)
    t, x, sat, vel_int = _fly(VEHICLE, GAINS, _hold((0.0, 0.0, 5.0)), 8.0,
                              hover_state((0, 0, 5)), mixer_at=mixer_at)
    # THEN the mixer was saturated throughout, the vertical integrator did not grow
    # (measured 1e-14 m/s^2) and the climb back does not overshoot (measured 0)
    assert sat[window(t)].all()
    assert np.abs(vel_int[window(t), 2]).max() < 0.01
    assert x[t >= 3.0, 2].max() - 5.0 < 0.005
    # ... where without that feedback (PX4's own thrust-limit rule only) the integrator
    # grows to 4.35 m/s^2 and the vehicle overshoots by 5.3 cm
    t, x, _, vel_int = _fly(VEHICLE, GAINS, _hold((0.0, 0.0, 5.0)), 8.0,
                            hover_state((0, 0, 5)), mixer_at=mixer_at, report=False)
    assert np.abs(vel_int[window(t), 2]).max() > 1.0
    assert x[t >= 3.0, 2].max() - 5.0 > 0.02


def test_saturation_stops_an_integrator_only_in_the_saturated_direction():
    # GIVEN a hover with a roll-rate error of +1 rad/s (rolling left is asked for)
    ctl = PidCascadeController(VEHICLE, GAINS)
    x = np.array([0, 0, 5, 0, 0, 0, 0, 0, 0, -1.0, 0, 0])
    sp = _hold((0.0, 0.0, 5.0))(0.0)[0]
    wrench = ctl.update(x, sp, (0.0, 0.0, 0.0))
    grown = ctl.rate_int[0]
    assert grown > 0.0
    # WHEN the mixer reports it delivered less roll torque than asked
    short = wrench.copy()
    short[1] *= 0.5
    ctl.sent(short, True)
    ctl.update(x, sp, (0.0, 0.0, 0.0))
    # THEN the roll integrator holds, while an error the other way still unwinds it
    assert ctl.rate_int[0] == grown
    ctl.sent(short, True)
    ctl.update(np.array([0, 0, 5, 0, 0, 0, 0, 0, 0, 1.0, 0, 0]), sp, (0.0, 0.0, 0.0))
    assert ctl.rate_int[0] < grown
    # ... and reset (disarmed) clears every integrator
    ctl.reset()
    assert ctl.rate_int == [0.0, 0.0, 0.0] and ctl.vel_int == [0.0, 0.0, 0.0]


def test_heading_change_across_180_deg_goes_the_short_way():
    # GIVEN a hover at yaw -3 rad asked to face +3 rad (0.28 rad apart through +-pi)
    t, x, _, _ = _fly(VEHICLE, GAINS, _hold((0.0, 0.0, 5.0), yaw=3.0), 3.0,
                      hover_state((0, 0, 5), yaw_rad=-3.0))
    error = np.angle(np.exp(1j * (x[:, 8] - 3.0)))
    # THEN it turns the 16 deg through +-pi (never through 0), holding its position
    assert np.abs(error).max() <= 2 * math.pi - 6.0 + 0.1   # never the long way round
    assert np.abs(x[:, 8]).min() > 2.5
    assert abs(error[-1]) < math.radians(1.0)
    assert np.abs(x[:, 0:3] - [0, 0, 5]).max() < 0.02
