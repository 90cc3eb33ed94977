"""The nonlinear plant against hand calculations."""
import math

import pytest

from autopilot.vehicle.frames import quat_to_euler
from autopilot.vehicle.params import load_vehicle
from sitl.dynamics import (PlantConstants, hover_state, rk4_step, specific_force_body,
                           state_derivative)
from sitl.motors import MotorModel

P = load_vehicle()
C = PlantConstants(P)
DT = 1e-3


def fly(x, omega, omega_cmd, seconds, motors=None):
    motors = motors or MotorModel(P.motor_time_constant_s, P.rotor_speed_max_rad_s, DT)
    for _ in range(round(seconds / DT)):
        x, omega = rk4_step(x, omega, omega_cmd, DT, C, motors)
    return x, omega


def test_hover_speed_matches_hand_calculation():
    # sqrt(m g / (4 cT)) with the paper's table
    assert P.hover_rotor_speed_rad_s == pytest.approx(math.sqrt(0.468 * 9.8 / (4 * 2.98e-6)))
    assert P.hover_rotor_speed_rad_s == pytest.approx(620.29, abs=0.01)


def test_hover_at_equilibrium_speed_holds_position_for_10_s():
    # GIVEN a level vehicle at 5 m with every rotor at hover speed
    w = [P.hover_rotor_speed_rad_s] * 4
    # WHEN it flies 10 s with that command held
    x, _ = fly(hover_state((1.0, 2.0, 5.0)), w, w, 10.0)
    # THEN it has not moved or turned
    assert x[0:3] == pytest.approx([1.0, 2.0, 5.0], abs=1e-9)
    assert quat_to_euler(x[6:10]) == pytest.approx((0, 0, 0), abs=1e-12)


def test_free_fall_follows_g_t_squared_over_two():
    # GIVEN a vehicle at 100 m with its motors stopped
    x, _ = fly(hover_state((0, 0, 100.0)), [0.0] * 4, [0.0] * 4, 2.0)
    # THEN after 2 s it fell g t^2 / 2 = 19.6 m and moves at g t = 19.6 m/s
    assert x[2] == pytest.approx(100.0 - 0.5 * 9.8 * 2.0 ** 2, abs=1e-9)
    assert x[5] == pytest.approx(-9.8 * 2.0, abs=1e-9)


def test_gyroscopic_term_sign_against_hand_calculation():
    # GIVEN roll rate p = 1 rad/s and rotors 1, 3 faster than 2, 4 (wG = 640 - 600 + 640 - 600 = +80 rad/s)
    x = hover_state((0, 0, 10.0))
    x[10] = 1.0
    w = [640.0, 600.0, 640.0, 600.0]
    d = state_derivative(x, w, C)
    # THEN q' = (Izz - Ixx)/Iyy p r + Jr/Iyy p wG + tau_theta/Iyy; r = 0, tau_theta = 0
    assert d[11] == pytest.approx(3.357e-5 / 4.856e-3 * 1.0 * 80.0, rel=1e-12)
    assert d[11] > 0
    # and with pitch rate q = 1 instead, p' = -Jr/Ixx q wG
    x[10], x[11] = 0.0, 1.0
    d = state_derivative(x, w, C)
    assert d[10] == pytest.approx(-3.357e-5 / 4.856e-3 * 80.0, rel=1e-12)


def test_torque_signs_follow_the_paper_mixer():
    x = hover_state((0, 0, 10.0))
    h = P.hover_rotor_speed_rad_s
    # Back rotor 3 faster than front rotor 1: tau_theta = d cT (w3^2 - w1^2) > 0
    d = state_derivative(x, [h - 10, h, h + 10, h], C)
    assert d[11] == pytest.approx(0.225 * 2.98e-6 * ((h + 10) ** 2 - (h - 10) ** 2) / 4.856e-3)
    # Left rotor 2 faster than right rotor 4: tau_phi > 0
    d = state_derivative(x, [h, h + 10, h, h - 10], C)
    assert d[10] > 0
    # Rotors 2 and 4 faster: tau_psi = cQ (w2^2 + w4^2 - w1^2 - w3^2) > 0
    d = state_derivative(x, [h - 5, h + 5, h - 5, h + 5], C)
    assert d[12] == pytest.approx(1.14e-7 * 2 * ((h + 5) ** 2 - (h - 5) ** 2) / 8.801e-3)


def test_positive_pitch_accelerates_east_and_positive_roll_south():
    # FLU pitch tilts the thrust toward +x; FLU roll toward -y (the paper's equations)
    h = P.hover_rotor_speed_rad_s
    from autopilot.vehicle.frames import euler_to_quat
    x = hover_state((0, 0, 10.0))
    x[6:10] = euler_to_quat(0.0, 0.1, 0.0)
    d = state_derivative(x, [h] * 4, C)
    assert d[3] == pytest.approx(math.sin(0.1) * 9.8, rel=1e-9)
    x[6:10] = euler_to_quat(0.1, 0.0, 0.0)
    d = state_derivative(x, [h] * 4, C)
    assert d[4] == pytest.approx(-math.sin(0.1) * 9.8, rel=1e-9)


def test_constant_body_rate_integrates_to_the_angle():
    # GIVEN a roll rate of 0.5 rad/s, no torque, in free fall (no ground)
    x = hover_state((0, 0, 1000.0))
    x[10] = 0.5
    x, _ = fly(x, [0.0] * 4, [0.0] * 4, 1.0)
    assert quat_to_euler(x[6:10])[0] == pytest.approx(0.5, abs=1e-9)


def test_vehicle_rests_on_the_ground_and_its_accelerometer_reads_plus_g():
    # GIVEN the vehicle on the ground with rotors below lift-off speed
    w = [400.0] * 4
    x, w = fly(hover_state(), w, w, 1.0)
    # THEN it stays on the ground, and the ground's push reads +g in body z (FLU)
    assert x[0:6] == pytest.approx([0.0] * 6, abs=1e-12)
    assert specific_force_body(x, w, C) == pytest.approx((0.0, 0.0, 9.8), abs=1e-12)


def test_landing_does_not_go_through_the_ground():
    # GIVEN a vehicle falling from 1 m with motors off
    x, _ = fly(hover_state((0, 0, 1.0)), [0.0] * 4, [0.0] * 4, 2.0)
    assert x[2] == 0.0 and x[5] == 0.0


def test_free_fall_accelerometer_reads_zero():
    x = hover_state((0, 0, 50.0))
    assert specific_force_body(x, [0.0] * 4, C) == pytest.approx((0, 0, 0), abs=1e-12)


def test_motor_lag_reaches_63_percent_after_one_time_constant():
    # GIVEN rotors at rest commanded to 500 rad/s
    motors = MotorModel(0.02, 877.0, DT)
    x, w = hover_state((0, 0, 100.0)), [0.0] * 4
    for _ in range(20):  # one time constant, 20 ms
        x, w = rk4_step(x, w, [500.0] * 4, DT, C, motors)
    assert w[0] == pytest.approx(500.0 * (1 - math.exp(-1.0)), rel=1e-12)


def test_rotor_command_saturates_at_max_and_zero():
    motors = MotorModel(0.0, 877.0, DT)  # instantaneous, so the speed is the clamp
    _, w = rk4_step(hover_state((0, 0, 5.0)), [0.0] * 4, [1000.0, -5.0, 877.0, 300.0], DT,
                    C, motors)
    assert w == [877.0, 0.0, 877.0, 300.0]
    _, w = rk4_step(hover_state((0, 0, 5.0)), [0.0] * 4, [2000.0] * 4, DT, C, motors)
    assert w == [877.0] * 4


def test_idealised_reversible_rotor_pushes_down():
    # The paper's ideal actuators may ask for negative thrust: a rotor at -w gives -cT w^2
    motors = MotorModel(0.0, math.inf, DT, omega_min_rad_s=-math.inf)
    x = hover_state((0, 0, 100.0))
    _, w = rk4_step(x, [0.0] * 4, [-300.0] * 4, DT, C, motors)
    assert w == [-300.0] * 4
    d = state_derivative(x, w, C)
    assert d[5] == pytest.approx(-4 * 2.98e-6 * 300.0 ** 2 / 0.468 - 9.8)
