"""Flatness feedforward: thrust, attitude and body rates from the reference's derivatives."""
import math

import numpy as np
import pytest

from autopilot.control.flatness import setpoint_from_flat, thrust_attitude_rates
from autopilot.control.trajectory import Circle, FlatOutput, LineTo, PaperCircle
from autopilot.messages import Setpoint
from autopilot.vehicle.frames import euler_to_quat, quat_to_rotation
from autopilot.vehicle.params import load_vehicle

P = load_vehicle()
DRAGGY = P.replace(drag_n_per_m_s=0.12)
G = P.gravity_m_s2


def flat(acc=(0, 0, 0), vel=(0, 0, 0), jerk=(0, 0, 0), yaw=0.0, yaw_rate=0.0, pos=(1, 2, 3)):
    return FlatOutput(np.array(pos, float), np.array(vel, float), np.array(acc, float),
                      np.array(jerk, float), yaw, yaw_rate)


def rotation(setpoint):
    """Body-to-world R from the setpoint's Euler angles, through frames.py (independent path)."""
    phi, theta, psi = setpoint.x_ref[6:9]
    return np.array(quat_to_rotation(euler_to_quat(phi, theta, psi)))


def test_hover_needs_weight_and_no_tilt():
    # GIVEN a reference at rest
    sp = setpoint_from_flat(flat(), P, time_s=4.2)
    # THEN thrust is m g, the attitude level, the rates zero, and X_ref carries the position
    assert isinstance(sp, Setpoint) and sp.time_s == 4.2
    assert sp.x_ref.shape == (12,) and sp.u_ff.shape == (4,)
    assert sp.u_ff == pytest.approx([P.mass_kg * G, 0, 0, 0])
    assert sp.x_ref == pytest.approx([1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0], abs=1e-15)


def test_accelerating_east_pitches_positive():
    # GIVEN a_x = +1 m/s^2 (East) at yaw 0
    sp = setpoint_from_flat(flat(acc=(1, 0, 0)), P, time_s=0.0)
    phi, theta, psi = sp.x_ref[6:9]
    # THEN pitch is +atan(1/g) (FLU: nose down), no roll, and the thrust is m sqrt(1 + g^2)
    assert theta == pytest.approx(math.atan(1 / G)) and theta > 0
    assert phi == pytest.approx(0.0, abs=1e-15) and psi == 0.0
    assert sp.u_ff[0] == pytest.approx(P.mass_kg * math.hypot(1.0, G))
    # AND the body z axis (R e_z), along which the thrust acts, points along a + g e_z
    z_body = rotation(sp)[:, 2]
    assert z_body == pytest.approx(np.array([1.0, 0.0, G]) / math.hypot(1.0, G))


def test_accelerating_north_rolls_negative():
    # GIVEN a_y = +1 m/s^2 (North) at yaw 0
    sp = setpoint_from_flat(flat(acc=(0, 1, 0)), P, time_s=0.0)
    phi, theta, _ = sp.x_ref[6:9]
    # THEN roll is -atan(1/g) (FLU: right side up, thrust tilts left = North), no pitch
    assert phi == pytest.approx(-math.atan(1 / G)) and theta == pytest.approx(0, abs=1e-15)
    assert rotation(sp)[:, 2] == pytest.approx(np.array([0.0, 1.0, G]) / math.hypot(1.0, G))


def test_facing_north_an_acceleration_north_is_pitch():
    # GIVEN yaw 90 deg (facing North) and a_y = +1
    sp = setpoint_from_flat(flat(acc=(0, 1, 0), yaw=math.pi / 2), P, time_s=0.0)
    phi, theta, psi = sp.x_ref[6:9]
    # THEN it pitches forward, and yaw is kept
    assert theta == pytest.approx(math.atan(1 / G)) and phi == pytest.approx(0, abs=1e-12)
    assert psi == pytest.approx(math.pi / 2)


def test_any_reference_tilts_thrust_along_the_required_force():
    # GIVEN assorted accelerations, velocities (with drag) and yaws
    rng = np.random.default_rng(3)
    for _ in range(50):
        acc, vel = rng.uniform(-4, 4, 3), rng.uniform(-5, 5, 3)
        yaw = rng.uniform(-4, 4)
        sp = setpoint_from_flat(flat(acc=acc, vel=vel, yaw=yaw), DRAGGY, time_s=0.0)
        R = rotation(sp)
        force = DRAGGY.mass_kg * (acc + [0, 0, G]) + DRAGGY.drag_n_per_m_s * vel
        # THEN T R e_z is the force the motors must supply, and the heading is the yaw
        assert sp.u_ff[0] * R[:, 2] == pytest.approx(force, abs=1e-12)
        assert math.atan2(R[1, 0], R[0, 0]) == pytest.approx(math.remainder(yaw, 2 * math.pi))


def test_drag_needs_thrust_forward_at_constant_speed():
    # GIVEN a constant 4 m/s East with 0.12 N/(m/s) of drag
    sp = setpoint_from_flat(flat(vel=(4, 0, 0)), DRAGGY, time_s=0.0)
    # THEN the thrust leans East by atan(drag v / m g) to balance the drag
    assert sp.x_ref[7] == pytest.approx(math.atan(0.12 * 4 / (DRAGGY.mass_kg * G)))


def test_yaw_rate_gives_r():
    # GIVEN hover while turning at 0.5 rad/s
    sp = setpoint_from_flat(flat(yaw=0.3, yaw_rate=0.5), P, time_s=0.0)
    # THEN r = 0.5 and p = q = 0
    assert sp.x_ref[9:12] == pytest.approx([0.0, 0.0, 0.5], abs=1e-15)


def numeric_body_rates(flat_at, params, t, h=1e-5):
    """vee(R^T dR/dt) with dR/dt by central differences of the setpoints' attitude."""
    R = rotation(setpoint_from_flat(flat_at(t), params, time_s=t))
    dR = (rotation(setpoint_from_flat(flat_at(t + h), params, time_s=t))
          - rotation(setpoint_from_flat(flat_at(t - h), params, time_s=t))) / (2 * h)
    S = R.T @ dR
    S = 0.5 * (S - S.T)
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def aggressive_helix(t):
    """2 m radius at 1.5 rad/s (4.5 m/s^2 inward), climbing, speeding up, yaw turning."""
    r, w0, dw, yaw_rate = 2.0, 1.5, 0.1, 0.4
    th, w, al = w0 * t + 0.5 * dw * t * t, w0 + dw * t, dw
    c, s = math.cos(th), math.sin(th)
    tang, rad = r * (-w ** 3), -3 * r * w * al
    return FlatOutput(
        np.array([r * c, r * s, 0.5 * t]), np.array([-r * w * s, r * w * c, 0.5]),
        np.array([-r * al * s - r * w * w * c, r * al * c - r * w * w * s, 0.0]),
        np.array([-tang * s + rad * c, tang * c + rad * s, 0.0]), 0.3 + yaw_rate * t, yaw_rate)


@pytest.mark.parametrize("name, flat_at, params, times", [
    ("circle ramp, with drag", Circle(FlatOutput.at_rest((0.0, 10.0, 5.0)), (0.0, 0.0), 10.0,
                                      math.pi, climb_rate_m_s=0.2, ramp_s=5.0).flat,
     DRAGGY, [0.7, 2.5, 4.1, 12.0, 31.0]),
    ("paper circle", PaperCircle().flat, P, [0.5, 7.0, 13.3]),
    ("aggressive helix turning yaw", aggressive_helix, DRAGGY, [0.2, 1.0, 2.7, 4.4]),
    ("line with yaw", LineTo(FlatOutput.at_rest((0, 0, 2), 0.2), (6, 3, 4), 2.0,
                             yaw_rad=2.0, accel_m_s2=3.0, jerk_m_s3=6.0).flat,
     DRAGGY, [0.3, 0.9, 1.7, 2.6]),
])
def test_body_rates_from_jerk_match_the_attitude_derivative(name, flat_at, params, times):
    # GIVEN a reference whose attitude changes (and, for some, whose yaw turns)
    for t in times:
        # WHEN the rates from the jerk are compared with vee(R^T dR/dt) of the attitude
        sp = setpoint_from_flat(flat_at(t), params, time_s=t)
        # THEN they agree to 1e-4 rad/s in the FLU body frame
        assert sp.x_ref[9:12] == pytest.approx(numeric_body_rates(flat_at, params, t),
                                               abs=1e-4), f"{name} at t={t}"


def test_rates_are_not_zero_on_the_paper_circle():
    # GIVEN the paper's circle (the tilt turns around once per 20 s)
    sp = setpoint_from_flat(PaperCircle().flat(3.0), P, time_s=3.0)
    # THEN the body rates are of order the tilt (0.1 rad) times 2 pi / 20
    tilt = math.atan((2 * math.pi / 20) ** 2 * 10 / G)
    assert np.linalg.norm(sp.x_ref[9:12]) == pytest.approx(tilt * 2 * math.pi / 20, rel=0.02)


def test_paper_controller_gets_position_velocity_and_yaw_only():
    # GIVEN a tilting, turning reference
    f = aggressive_helix(1.0)
    # WHEN the attitude feedforward is off
    sp = setpoint_from_flat(f, P, time_s=1.0, attitude_ff=False)
    # THEN phi, theta, p, q, r are zero, psi is the (wrapped) yaw, the rest is the reference
    assert sp.x_ref[0:3] == pytest.approx(f.position_m)
    assert sp.x_ref[3:6] == pytest.approx(f.velocity_m_s)
    assert sp.x_ref[6:8] == pytest.approx([0.0, 0.0])
    assert sp.x_ref[8] == pytest.approx(0.7)
    assert sp.x_ref[9:12] == pytest.approx([0.0, 0.0, 0.0])
    # AND the thrust feedforward still follows the reference
    assert sp.u_ff[0] == pytest.approx(thrust_attitude_rates(f, P)[0])


def test_thrust_feedforward_switch():
    # GIVEN the paper's circle, which needs more than m g to turn
    f = PaperCircle().flat(2.0)
    on = setpoint_from_flat(f, P, time_s=2.0)
    off = setpoint_from_flat(f, P, time_s=2.0, thrust_ff=False)
    neither = setpoint_from_flat(f, P, time_s=2.0, thrust_ff=False, attitude_ff=False)
    centripetal = (2 * math.pi / 20) ** 2 * 10
    # THEN with it on, T = m sqrt(g^2 + (w^2 R)^2); off, hover thrust; torques always zero
    assert on.u_ff == pytest.approx([P.mass_kg * math.hypot(G, centripetal), 0, 0, 0])
    assert off.u_ff == pytest.approx([P.hover_thrust_n, 0, 0, 0])
    assert neither.u_ff == pytest.approx([P.hover_thrust_n, 0, 0, 0])
    # AND the attitude is the same either way
    assert off.x_ref == pytest.approx(on.x_ref)


def test_free_fall_reference_stays_level():
    # GIVEN a reference falling at exactly g (no thrust needed, attitude undefined)
    sp = setpoint_from_flat(flat(acc=(0, 0, -G), yaw=1.0), P, time_s=0.0)
    # THEN thrust is zero and the attitude level at the reference yaw, without NaN
    assert sp.u_ff[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.isfinite(sp.x_ref))
    assert sp.x_ref[6:9] == pytest.approx([0.0, 0.0, 1.0])


def test_the_compiled_feedforward_takes_sequences_and_refuses_a_wrong_length():
    # The built kernel reads exact tuples of floats and checks nothing (a list or a
    # tuple of another length crashed the process): the wrapper makes them, or refuses
    ref = flat(acc=(0.3, -0.2, 0.1), vel=(1.0, 0.5, 0.0), jerk=(0.01, 0.0, -0.02), yaw=0.4)
    want = thrust_attitude_rates(ref, DRAGGY, (0.1, 0.2, -0.05))
    # GIVEN the disturbance as a list, an int array and numpy scalars THEN the same answer
    for same in ([0.1, 0.2, -0.05], np.array([0.1, 0.2, -0.05]),
                 tuple(np.array([0.1, 0.2, -0.05]))):
        assert thrust_attitude_rates(ref, DRAGGY, same) == want
    assert thrust_attitude_rates(ref, DRAGGY, np.zeros(3, int)) == thrust_attitude_rates(ref, DRAGGY)
    # AND a disturbance or a reference of another length is a ValueError
    with pytest.raises(ValueError):
        thrust_attitude_rates(ref, DRAGGY, (0.1, 0.2))
    with pytest.raises(ValueError):
        thrust_attitude_rates(flat(acc=(0.3, -0.2, 0.1, 0.0)), DRAGGY)
