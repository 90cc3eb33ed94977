"""Hover linearisation against the plant, and the LQR design's checks."""
import math

import control
import numpy as np
import pytest
from scipy.signal import cont2discrete

from autopilot.control.config import load_controller
from autopilot.control.law import LqrController, design_controller
from autopilot.control.linear_model import hover_linearization, with_motor_lag, zoh_discretize
from autopilot.control.lqr import (UnstableLoopError, design_lqr, discrete_spectral_radius,
                                   dlqr_gain, minimum_stable_rate_hz)
from autopilot.messages import Setpoint
from autopilot.vehicle.frames import euler_to_quat, quat_to_euler
from autopilot.vehicle.params import load_vehicle
from sitl.dynamics import PlantConstants, state_derivative

P = load_vehicle()
CFG = load_controller()


def _rotor_speeds(wrench):
    # omega^2 from the paper's mixer, inverted without limits (tiny perturbations only)
    cT, cQ, d = P.thrust_coeff, P.torque_coeff, P.arm_length_m
    m = np.array([[cT, cT, cT, cT], [0, d * cT, 0, -d * cT],
                  [-d * cT, 0, d * cT, 0], [-cQ, cQ, -cQ, cQ]])
    return np.sqrt(np.linalg.solve(m, wrench))


def paper_state_derivative(X, u):
    """dX/dt of the 12-state paper model, computed through the quaternion plant."""
    c = PlantConstants(P)
    q = euler_to_quat(*X[6:9])
    x13 = [*X[0:6], *q, *X[9:12]]
    w = _rotor_speeds(np.array([P.hover_thrust_n + u[0], *u[1:]]))
    d = state_derivative(x13, list(w), c)
    # Euler rates: numerical derivative of the Euler angles along the quaternion rate
    h = 1e-7
    qd = np.array(d[6:10])
    e_plus = quat_to_euler(tuple(np.array(q) + h * qd))
    e_minus = quat_to_euler(tuple(np.array(q) - h * qd))
    euler_rate = (np.array(e_plus) - np.array(e_minus)) / (2 * h)
    return np.array([*d[0:6], *euler_rate, *d[10:13]])


def test_hand_derived_a_b_match_numerical_jacobian_of_the_plant():
    # GIVEN hover at 10 m, and the plant's derivative as a function of (X, u)
    a, b = hover_linearization(P)
    x0 = np.zeros(12)
    x0[2] = 10.0
    u0 = np.zeros(4)
    eps = 1e-6
    a_num = np.column_stack([(paper_state_derivative(x0 + eps * e, u0)
                              - paper_state_derivative(x0 - eps * e, u0)) / (2 * eps)
                             for e in np.eye(12)])
    b_num = np.column_stack([(paper_state_derivative(x0, u0 + eps * e)
                              - paper_state_derivative(x0, u0 - eps * e)) / (2 * eps)
                             for e in np.eye(4)])
    # THEN they agree entry by entry
    np.testing.assert_allclose(a_num, a, atol=1e-5)
    np.testing.assert_allclose(b_num, b, rtol=1e-5, atol=1e-5)
    assert a[3, 7] == 9.8 and a[4, 6] == -9.8 and b[5, 0] == pytest.approx(1 / 0.468)


def test_lqr_gain_solves_the_riccati_equation_and_stabilises():
    a, b = hover_linearization(P)
    d = design_lqr(a, b, CFG.Q, CFG.R)
    assert d.riccati_residual < 1e-10
    # K = R^-1 B' S, and the closed loop's eigenvalues are those reported, all stable
    np.testing.assert_allclose(d.K, np.linalg.solve(CFG.R, b.T @ d.S), atol=1e-9)
    eig = np.linalg.eigvals(a - b @ d.K)
    assert np.all(eig.real < 0)
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(d.eigenvalues), atol=1e-6)
    # z loop by hand: scalar LQR on (z, vz) with thrust: k_z = sqrt(q_z / r_T) = sqrt(1000)
    assert d.K[0, 2] == pytest.approx(math.sqrt(10 / 0.01), rel=1e-9)


def test_sampled_loop_needs_about_110_hz_and_141_with_motor_lag():
    # The paper's K: continuous design, sampled with a zero-order hold
    a, b = hover_linearization(P)
    k = design_lqr(a, b, CFG.Q, CFG.R).K
    assert 100 < minimum_stable_rate_hz(a, b, k) < 120
    assert 130 < minimum_stable_rate_hz(a, b, k, 0.02) < 150
    assert discrete_spectral_radius(a, b, k, 250.0, 0.02) < 1.0
    assert discrete_spectral_radius(a, b, k, 100.0, 0.02) > 1.0


def test_controller_refuses_an_unstable_loop_rate():
    from dataclasses import replace
    with pytest.raises(UnstableLoopError, match="needs more than 14[01] Hz"):
        design_controller(P, replace(CFG, rate_hz=100.0))


def _controller():
    return design_controller(P, CFG)[0]


def test_angle_errors_are_wrapped():
    # GIVEN measured yaw +179 deg and reference -179 deg
    c = _controller()
    x, xr = np.zeros(12), np.zeros(12)
    x[8], xr[8] = math.radians(179), math.radians(-179)
    # THEN the yaw error is -2 deg, not 358 deg
    assert c.error(x, xr)[8] == pytest.approx(math.radians(-2))


def test_law_is_the_same_at_any_heading_in_the_yaw_frame():
    # GIVEN a 1 m position error straight ahead of the vehicle at yaw 0 and at yaw 90 deg
    c = _controller()
    sp = Setpoint(0.0, np.zeros(12), np.array([P.hover_thrust_n, 0, 0, 0]))
    x0 = np.zeros(12)
    x0[0] = -1.0                      # reference 1 m East of a vehicle facing East
    x90 = np.zeros(12)
    x90[1], x90[8] = -1.0, math.pi / 2  # reference 1 m North of a vehicle facing North
    sp90 = Setpoint(0.0, np.r_[np.zeros(8), math.pi / 2, np.zeros(3)], sp.u_ff)
    # THEN both command the same thrust and the same (nose-down) pitch torque
    np.testing.assert_allclose(c.update(x90, sp90), c.update(x0, sp), atol=1e-12)
    assert c.update(x0, sp)[2] > 0


def test_law_is_u_ff_minus_k_e():
    c = LqrController(np.arange(48.0).reshape(4, 12))
    x = np.linspace(0.01, 0.12, 12)
    x[8] = 0.0
    sp = Setpoint(0.0, np.zeros(12), np.array([1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_allclose(c.update(x, sp), sp.u_ff - c.K @ x)


def test_the_compiled_law_takes_any_numbers_and_refuses_a_wrong_length():
    # The built kernels read the memory they are handed as 12 float64s, checking
    # nothing: a float32 state crashed the process (SIGSEGV) before the law converted it
    c = LqrController(np.arange(48.0).reshape(4, 12))
    x = np.linspace(0.01, 0.12, 12)
    x[8] = 0.0
    sp = Setpoint(0.0, np.zeros(12), np.array([1.0, 2.0, 3.0, 4.0]))
    want = c.update(x, sp)
    # GIVEN the same state as float32 values, as a list, and strided in a larger array
    # THEN each gives the float64 state's command (float32 to its own rounding)
    np.testing.assert_allclose(c.update(x.astype(np.float32), sp), want, rtol=1e-6)
    np.testing.assert_array_equal(c.update(x.tolist(), sp), want)
    np.testing.assert_array_equal(c.update(np.repeat(x, 2)[::2], sp), want)
    # AND a state, a reference or a feedforward of another length is refused, not read
    for bad_x, bad_sp in ((x[:11], sp), (np.r_[x, 0.0], sp),
                          (x, Setpoint(0.0, np.zeros(6), sp.u_ff)),
                          (x, Setpoint(0.0, np.zeros(12), np.zeros(3)))):
        with pytest.raises(ValueError):
            c.update(bad_x, bad_sp)
    with pytest.raises(ValueError):
        LqrController(np.ones((4, 11)))


def test_a_large_horizontal_error_asks_for_35_degrees_of_tilt_at_most():
    from autopilot.control.law import MAX_TILT_ERROR_RAD
    law, _ = design_controller(load_vehicle(), load_controller())
    k = law.K
    # GIVEN the vehicle 1.9 m behind its reference in x at 2.4 m/s (blown off by a wind):
    # the paper's K would hold it at (10 * 1.9 + 6.09 * 2.4) / 13.26 = 2.5 rad of pitch
    x, ref = np.zeros(12), np.zeros(12)
    x[0], x[3] = -1.9, -2.4
    assert (k[2, 0] * 1.9 + k[2, 3] * 2.4) / k[2, 7] == pytest.approx(2.535, abs=1e-3)
    e = law.error(x, ref)
    # THEN both errors are scaled down together to the 35 degrees' worth
    assert abs((k[2, 0] * e[0] + k[2, 3] * e[3]) / k[2, 7]) == pytest.approx(MAX_TILT_ERROR_RAD)
    assert e[0] / e[3] == pytest.approx(1.9 / 2.4)
    # AND an error of the circle's size (centimetres) is not touched
    x[0], x[1], x[3], x[4] = 0.03, -0.02, 0.01, 0.02
    np.testing.assert_array_equal(law.error(x, ref)[[0, 1, 3, 4]], [0.03, -0.02, 0.01, 0.02])


def test_a_large_position_error_is_closed_at_the_speed_limits():
    from autopilot.control.law import SPEED_LIMITS_M_S
    law, _ = design_controller(load_vehicle(), load_controller())
    k = law.K
    v_xy, v_up, v_down = SPEED_LIMITS_M_S
    # GIVEN the estimate 20 m off its reference (an estimator reset to a glitched GPS),
    # 12 m East and 16 m North, closing on it at 5 m/s
    x, ref = np.zeros(12), np.zeros(12)
    x[0], x[1], x[3], x[4] = 12.0, 16.0, -0.6 * v_xy, -0.8 * v_xy
    e = law.error(x, ref)
    # THEN the error is held at v K_v / K_p = 5 m/s x 6.088 / 10 = 3.04 m, its direction
    # kept: the law settles where K_p e_p = -K_v e_v, so at 5 m/s it asks for no tilt
    # (it would hold 5 m/s, not go faster)
    held = v_xy * k[2, 3] / k[2, 0]
    assert held == pytest.approx(3.044, abs=1e-3)
    assert math.hypot(e[0], e[1]) == pytest.approx(held) and e[0] / e[1] == pytest.approx(0.75)
    assert k[2, 0] * e[0] + k[2, 3] * e[3] == pytest.approx(0.0, abs=1e-9)
    # AND vertically: 2 m above the reference is held at 1 m/s x 11.38 / 31.62 = 0.36 m
    # (a descent at 1 m/s), 5 m below at 3 m/s x 0.36 = 1.08 m
    x[:5] = 0.0
    x[2] = 2.0
    assert law.error(x, ref)[2] == pytest.approx(v_down * k[0, 5] / k[0, 2]) == \
        pytest.approx(0.360, abs=1e-3)
    x[2] = -5.0
    assert law.error(x, ref)[2] == pytest.approx(-v_up * k[0, 5] / k[0, 2])
    # AND the paper's law as written limits nothing
    paper, _ = design_controller(load_vehicle(), load_controller(), max_tilt_error_rad=None,
                                 speed_limits_m_s=None)
    x[0], x[1], x[2] = 12.0, 16.0, -5.0
    np.testing.assert_array_equal(paper.error(x, ref)[:3], [12.0, 16.0, -5.0])


def test_the_design_is_python_controls_lqr():
    # The autopilot solves the Riccati equation with scipy itself (python-control is not
    # on its start path): K and S are control.lqr's to the last bit (it makes the same
    # scipy call without slycot), the closed-loop poles the same to rounding
    a, b = hover_linearization(P)
    design = design_lqr(a, b, CFG.Q, CFG.R)
    k, s, e = control.lqr(a, b, CFG.Q, CFG.R)
    np.testing.assert_array_equal(design.K, k)
    np.testing.assert_array_equal(design.S, s)
    np.testing.assert_allclose(np.sort_complex(design.eigenvalues), np.sort_complex(e),
                               rtol=1e-9)


def test_the_zero_order_hold_and_the_discrete_gain_are_the_libraries():
    # The plant with its motor lag sampled at 250 Hz: zoh_discretize is
    # scipy.signal.cont2discrete's "zoh", dlqr_gain is control.dlqr's K
    aa, ba = with_motor_lag(*hover_linearization(P), P.motor_time_constant_s)
    phi, gamma = zoh_discretize(aa, ba, 0.004)
    ref_phi, ref_gamma, *_ = cont2discrete((aa, ba, np.eye(16), 0.0), 0.004, method="zoh")
    np.testing.assert_allclose(phi, ref_phi, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(gamma, ref_gamma, rtol=1e-12, atol=1e-15)
    q = np.zeros((16, 16))
    q[:12, :12] = CFG.Q * 0.004
    k = dlqr_gain(phi, gamma, q, CFG.R * 0.004)
    np.testing.assert_allclose(k, control.dlqr(phi, gamma, q, CFG.R * 0.004)[0],
                               rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(np.linalg.eigvals(phi - gamma @ k))) < 1.0
