"""Which way the rotors spin: the mixer, the plant and the prose must agree.

Body frame FLU (z up), world ENU, yaw psi counter-clockwise from East (README "Frames").
A rotor spinning counter-clockwise seen from above turns about +z body; its drag
torque on the body opposes that spin (-cQ omega^2 about z) and its angular momentum is
+Jr omega e_z. The paper's yaw row (-cQ for rotors 1, 3) and its gyroscopic term
(wG = w1 - w2 + w3 - w4) both mean rotors 1, 3 counter-clockwise and 2, 4 clockwise;
its text says the opposite, and the equations are followed. Figures below are hand
calculations from the paper's table (config/vehicle.toml [paper]).
"""
import math
import re
from pathlib import Path

import numpy as np
import pytest

import autopilot.vehicle.mixer as mixer_module
import sitl.dynamics as dynamics_module
from autopilot.vehicle.frames import quat_to_euler
from autopilot.vehicle.mixer import InverseMixer, effectiveness_matrix, forward_mix
from autopilot.vehicle.params import load_vehicle
from sitl.dynamics import PlantConstants, hover_state, rk4_step, state_derivative
from sitl.motors import MotorModel

P = load_vehicle()
C = PlantConstants(P)
M_KG, G, CT, CQ = 0.468, 9.8, 2.98e-6, 1.14e-7
IXX, IYY, IZZ, JR = 4.856e-3, 4.856e-3, 8.801e-3, 3.357e-5
# The stated spin of rotors 1..4 (front, left, back, right): +1 counter-clockwise seen
# from above (angular velocity along +z body), -1 clockwise.
SPIN = (+1, -1, +1, -1)
S_HOVER = M_KG * G / (4 * CT)          # 384 765.1 (rad/s)^2, each rotor at hover


def test_the_vehicle_file_is_the_papers_table():
    # GIVEN the loaded vehicle  THEN its figures are the paper's, which the hand
    # calculations below use
    assert (P.mass_kg, P.gravity_m_s2, P.thrust_coeff, P.torque_coeff) == (M_KG, G, CT, CQ)
    assert (P.ixx_kg_m2, P.iyy_kg_m2, P.izz_kg_m2, P.rotor_inertia_kg_m2) == (IXX, IYY, IZZ, JR)


def test_mixer_yaw_row_is_the_reaction_to_the_stated_spins():
    # GIVEN rotors 1, 3 counter-clockwise and 2, 4 clockwise seen from above
    # WHEN the mixer's effectiveness matrix is built
    yaw_row = effectiveness_matrix(P)[3]
    # THEN each rotor's yaw torque on the body opposes its spin: -cQ * spin
    np.testing.assert_allclose(yaw_row, [-CQ * s for s in SPIN], rtol=1e-15)


def test_faster_1_and_3_at_equal_thrust_yaw_the_plant_as_the_mixer_predicts():
    # GIVEN a level hover at 10 m; rotors 1, 3 at s0 + e and 2, 4 at s0 - e,
    # e = 10 000 (rad/s)^2 (628.30 and 612.18 rad/s): the total thrust stays m g
    e = 1.0e4
    w = [math.sqrt(S_HOVER + e), math.sqrt(S_HOVER - e)] * 2
    # WHEN the mixer's forward map and the plant each take those speeds
    tau_psi_mixer = forward_mix(w, P)[3]
    d = state_derivative(hover_state((0.0, 0.0, 10.0)), w, C)
    # THEN hand calc: tau_psi = -cQ (s1 + s3 - s2 - s4) = -4 cQ e = -4.56e-3 N m,
    # r' = tau_psi / Izz = -0.51812 rad/s^2: both agree, the body turns clockwise seen
    # from above (against the faster counter-clockwise rotors), and nothing else moves
    assert tau_psi_mixer == pytest.approx(-4 * CQ * e, rel=1e-9)
    assert d[12] == pytest.approx(-0.5181229, rel=1e-6)
    assert d[12] == pytest.approx(tau_psi_mixer / IZZ, rel=1e-9)
    assert d[3:6] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert d[10:12] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_a_mixed_yaw_request_gives_that_yaw_acceleration_in_the_plant():
    # GIVEN the hover thrust and a yaw torque request of +2e-3 N m (counter-clockwise)
    tau = 2.0e-3
    # WHEN the inverse mixer allocates it and the plant takes the rotor speeds
    result = InverseMixer(P).mix([M_KG * G, 0.0, 0.0, tau])
    s = np.square(result.omega_rad_s)
    d = state_derivative(hover_state((0.0, 0.0, 10.0)), result.omega_rad_s.tolist(), C)
    # THEN hand calc: s_i = s0 + spin_i * (-tau / 4cQ), 4385.96 (rad/s)^2 each way: the
    # clockwise rotors 2, 4 speed up; the plant's r' = tau / Izz = 0.22725 rad/s^2
    assert not result.saturated
    np.testing.assert_allclose(s, [S_HOVER - sp * tau / (4 * CQ) for sp in SPIN], rtol=1e-9)
    assert d[12] == pytest.approx(0.2272469, rel=1e-6)
    assert d[3:6] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert d[10:12] == pytest.approx([0.0, 0.0], abs=1e-9)


def test_plant_gyroscopic_term_is_the_momentum_of_the_stated_spins():
    # GIVEN body rates p = 0.3, q = -0.2, r = 0 rad/s; rotors 1, 3 at 640 and 2, 4 at
    # 600 rad/s (no roll or pitch torque: s2 = s4, s1 = s3)
    x = hover_state((0.0, 0.0, 10.0))
    x[10], x[11] = 0.3, -0.2
    w = [640.0, 600.0, 640.0, 600.0]
    # WHEN the plant's rate derivatives are taken
    d = state_derivative(x, w, C)
    # THEN they are the rotors' gyroscopic torque -omega x h over the inertias, with
    # h = Jr sum(spin_i w_i) e_z = 2.6856e-3 N m s along +z (rigid-body terms vanish:
    # r = 0 and Ixx = Iyy); hand calc p' = -q h / Ixx = +0.11061, q' = p h / Iyy = +0.16591
    h = np.array([0.0, 0.0, JR * sum(sp * wi for sp, wi in zip(SPIN, w))])
    torque = -np.cross([0.3, -0.2, 0.0], h)
    assert h[2] == pytest.approx(2.6856e-3, rel=1e-12)
    assert d[10] == pytest.approx(torque[0] / IXX, rel=1e-12)
    assert d[11] == pytest.approx(torque[1] / IYY, rel=1e-12)
    assert (d[10], d[11]) == pytest.approx((0.1106096, 0.1659143), rel=1e-6)


def test_faster_counter_clockwise_rotors_turn_the_flying_vehicle_clockwise():
    # GIVEN a level hover at 10 m facing East, rotors 1, 3 at s0 + e and 2, 4 at s0 - e
    # (e = 10 000 (rad/s)^2) already at speed, the command held
    e, dt = 1.0e4, 1e-3
    w = [math.sqrt(S_HOVER + e), math.sqrt(S_HOVER - e)] * 2
    motors = MotorModel(P.motor_time_constant_s, P.rotor_speed_max_rad_s, dt)
    x, omega = hover_state((0.0, 0.0, 10.0)), list(w)
    # WHEN it flies 0.2 s
    for _ in range(200):
        x, omega = rk4_step(x, omega, w, dt, C, motors)
    # THEN yaw = r' t^2 / 2 = -0.51812 * 0.04 / 2 = -0.010362 rad (clockwise from above),
    # no roll, pitch or climb (RK4 is exact for a constant acceleration)
    roll, pitch, yaw = quat_to_euler(x[6:10])
    assert yaw == pytest.approx(-0.0103625, rel=1e-5)
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert x[2] == pytest.approx(10.0, abs=1e-9)


@pytest.mark.parametrize("where, text", [
    ("autopilot/vehicle/mixer.py", mixer_module.__doc__),
    ("sitl/dynamics.py", dynamics_module.__doc__),
    ("README.md", (Path(__file__).resolve().parents[1] / "README.md").read_text("utf-8")),
])
def test_the_prose_states_the_spins_the_equations_use(where, text):
    # GIVEN a text that explains the rotor directions  WHEN its line breaks are undone
    flat = " ".join(text.split())
    # THEN it says rotors 1 and 3 spin counter-clockwise seen from above (what the
    # tests above hold), never that they spin clockwise
    assert re.search(r"rotors 1 and 3 spin counter-clockwise seen from above", flat,
                     re.IGNORECASE), where
    assert not re.search(r"rotors 1 and 3 (spin|rotate|turn) clockwise", flat,
                         re.IGNORECASE), where
