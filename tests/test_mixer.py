# test_mixer.py - the paper's mixer matrix, inverse mixing and its desaturation order
"""Tests for autopilot.vehicle.mixer.

Timing (not asserted): InverseMixer.mix took about 5 us per call when feasible and
about 12 us in the worst desaturating case (timeit, CPython 3, this project's venv).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.vehicle.mixer import InverseMixer, MixResult, effectiveness_matrix, forward_mix
from autopilot.vehicle.params import load_vehicle

TORQUE_TOL = 1e-9   # [N m], round-off level for torques of ~0.01..1 N m
THRUST_TOL = 1e-9   # [N]
REL_BOUND = 1e-9    # relative tolerance for "this rotor sits at its bound"


@pytest.fixture(scope="module")
def params():
    return load_vehicle()


@pytest.fixture(scope="module")
def mixer(params):
    return InverseMixer(params)


def hover(params):
    return np.array([params.mass_kg * params.gravity_m_s2, 0.0, 0.0, 0.0])


def assert_within_bounds(result: MixResult, mixer: InverseMixer):
    lo, hi = mixer.omega_min_rad_s, mixer.omega_max_rad_s
    assert np.all(result.omega_rad_s >= lo * (1 - REL_BOUND)), result.omega_rad_s
    assert np.all(result.omega_rad_s <= hi * (1 + REL_BOUND)), result.omega_rad_s


def at_a_bound(result: MixResult, mixer: InverseMixer) -> bool:
    omega = result.omega_rad_s
    return bool(np.any(np.isclose(omega, mixer.omega_min_rad_s, rtol=REL_BOUND))
                or np.any(np.isclose(omega, mixer.omega_max_rad_s, rtol=REL_BOUND)))


def infeasible(mixer: InverseMixer, wrench) -> bool:
    """True if the exact allocation of `wrench` needs a rotor outside its bounds."""
    s = mixer.allocate_unbounded(wrench)
    return bool(np.any(s < mixer.omega_min_rad_s ** 2 * (1 - 1e-9))
                or np.any(s > mixer.omega_max_rad_s ** 2 * (1 + 1e-9)))


# --- the matrix and forward mixing -------------------------------------------------

def test_matrix_is_the_papers_entries(params):
    # GIVEN the paper's table: cT = 2.98e-6, cQ = 1.14e-7, d = 0.225, so d cT = 6.705e-7
    ct, cq, dct = 2.98e-6, 1.14e-7, 0.225 * 2.98e-6
    expected = np.array([[ct, ct, ct, ct],
                         [0.0, dct, 0.0, -dct],
                         [-dct, 0.0, dct, 0.0],
                         [-cq, cq, -cq, cq]])
    # WHEN the matrix is built from the project's vehicle file
    m = effectiveness_matrix(params)
    # THEN it has the paper's entries, in the paper's places
    assert m.shape == (4, 4)
    np.testing.assert_allclose(m, expected, rtol=1e-12, atol=0.0)
    assert dct == pytest.approx(6.705e-7, rel=1e-12)


def test_forward_mix_is_matrix_times_speed_squared(params):
    # GIVEN four different rotor speeds [rad/s]
    omega = np.array([600.0, 610.0, 630.0, 640.0])
    s = omega ** 2
    # WHEN they are forward-mixed
    w = forward_mix(omega, params)
    # THEN each component is the hand-expanded row of the paper's matrix
    ct, cq, d = 2.98e-6, 1.14e-7, 0.225
    assert w[0] == pytest.approx(ct * s.sum(), rel=1e-12)
    assert w[1] == pytest.approx(d * ct * (s[1] - s[3]), rel=1e-12)
    assert w[2] == pytest.approx(d * ct * (s[2] - s[0]), rel=1e-12)
    assert w[3] == pytest.approx(cq * (-s[0] + s[1] - s[2] + s[3]), rel=1e-12)


def test_forward_mix_rotor_positions_give_right_hand_torques(params):
    # GIVEN hover speeds with one rotor sped up at a time (front, left, back, right)
    base = np.full(4, params.hover_rotor_speed_rad_s)
    hover_w = forward_mix(base, params)
    signs = []
    for i in range(4):
        omega = base.copy()
        omega[i] += 10.0
        # WHEN forward-mixed
        dw = forward_mix(omega, params) - hover_w
        signs.append(np.sign(dw[1:]).tolist())
    # THEN r x F with r along +x/+y/-x/-y and F up: front -> -pitch, left -> +roll,
    # back -> +pitch, right -> -roll; CW rotors 1, 3 -> -yaw, CCW 2, 4 -> +yaw
    assert signs == [[0, -1, -1], [1, 0, 1], [0, 1, -1], [-1, 0, 1]]


def test_forward_mix_rejects_wrong_shape(params):
    # GIVEN three speeds instead of four  WHEN forward-mixed  THEN it refuses
    with pytest.raises(ValueError):
        forward_mix([600.0, 600.0, 600.0], params)


# --- ideal allocation --------------------------------------------------------------

def test_hover_gives_hand_calculated_rotor_speed(params, mixer):
    # GIVEN the hover wrench [m g, 0, 0, 0] with m = 0.468 kg, g = 9.8 m/s^2
    # hand calc: sqrt(0.468 * 9.8 / (4 * 2.98e-6)) = sqrt(384765.1) = 620.30 rad/s
    expected = math.sqrt(0.468 * 9.8 / (4 * 2.98e-6))
    # WHEN it is mixed
    result = mixer.mix(hover(params))
    # THEN all four rotors turn at that speed and nothing saturates
    assert expected == pytest.approx(620.3, abs=0.05)
    np.testing.assert_allclose(result.omega_rad_s, expected, rtol=1e-12)
    assert result.saturated is False
    np.testing.assert_allclose(result.wrench_achieved, hover(params), atol=THRUST_TOL)


def test_round_trip_for_random_feasible_wrenches(params, mixer):
    # GIVEN 500 random wrenches near hover: thrust +-20 %, small torques [N m]
    rng = np.random.default_rng(20240601)
    t_hover = params.mass_kg * params.gravity_m_s2
    for _ in range(500):
        w = np.array([t_hover * rng.uniform(0.8, 1.2), rng.uniform(-0.1, 0.1),
                      rng.uniform(-0.1, 0.1), rng.uniform(-0.01, 0.01)])
        # WHEN mixed
        result = mixer.mix(w)
        # THEN the forward mix of the speeds gives the wrench back, unsaturated
        assert result.saturated is False
        np.testing.assert_allclose(forward_mix(result.omega_rad_s, params), w,
                                   rtol=1e-9, atol=TORQUE_TOL)
        np.testing.assert_allclose(result.wrench_achieved, w, rtol=1e-9, atol=TORQUE_TOL)


def test_allocate_unbounded_inverts_the_matrix_and_may_go_negative(params, mixer):
    # GIVEN a low thrust with a large roll torque, which no real rotor can make
    w = np.array([1.0, 0.5, 0.0, 0.0])
    # WHEN allocated without bounds
    s = mixer.allocate_unbounded(w)
    # THEN M s = w exactly, and rotor 4 would need a negative omega^2
    np.testing.assert_allclose(effectiveness_matrix(params) @ s, w, atol=1e-12)
    assert s[3] < 0.0


# --- signs of the inverse mixer ---------------------------------------------------

def test_positive_pitch_torque_speeds_up_rotor_3_and_slows_rotor_1(params, mixer):
    # GIVEN hover plus a positive tau_theta
    w = hover(params) + np.array([0.0, 0.0, 0.05, 0.0])
    w_hover = params.hover_rotor_speed_rad_s
    # WHEN mixed
    omega = mixer.mix(w).omega_rad_s
    # THEN the back rotor speeds up, the front slows, left and right are untouched
    assert omega[2] > w_hover > omega[0]
    np.testing.assert_allclose(omega[[1, 3]], w_hover, rtol=1e-12)


def test_positive_roll_torque_speeds_up_rotor_2(params, mixer):
    # GIVEN hover plus a positive tau_phi
    w = hover(params) + np.array([0.0, 0.05, 0.0, 0.0])
    w_hover = params.hover_rotor_speed_rad_s
    # WHEN mixed
    omega = mixer.mix(w).omega_rad_s
    # THEN the left rotor speeds up, the right slows, front and back are untouched
    assert omega[1] > w_hover > omega[3]
    np.testing.assert_allclose(omega[[0, 2]], w_hover, rtol=1e-12)


def test_positive_yaw_torque_speeds_up_rotors_2_and_4(params, mixer):
    # GIVEN hover plus a positive tau_psi
    w = hover(params) + np.array([0.0, 0.0, 0.0, 0.01])
    w_hover = params.hover_rotor_speed_rad_s
    # WHEN mixed
    omega = mixer.mix(w).omega_rad_s
    # THEN the counter-clockwise pair (2, 4) speeds up and the clockwise pair slows
    assert omega[1] > w_hover and omega[3] > w_hover
    assert omega[0] < w_hover and omega[2] < w_hover
    assert omega[1] == pytest.approx(omega[3], rel=1e-12)


# --- desaturation -----------------------------------------------------------------

@pytest.mark.parametrize("yaw", [10.0, -10.0])
def test_huge_yaw_at_hover_gives_up_only_yaw(params, mixer, yaw):
    # GIVEN hover with a yaw torque far beyond what cQ allows (+-10 N m)
    w = hover(params) + np.array([0.0, 0.0, 0.0, yaw])
    # WHEN mixed
    result = mixer.mix(w)
    achieved = result.wrench_achieved
    # THEN thrust, roll and pitch are kept, yaw is cut but keeps its sign
    assert result.saturated is True
    assert achieved[0] == pytest.approx(w[0], abs=THRUST_TOL)
    assert achieved[1] == pytest.approx(0.0, abs=TORQUE_TOL)
    assert achieved[2] == pytest.approx(0.0, abs=TORQUE_TOL)
    assert 0.0 < achieved[3] / yaw < 1.0
    assert_within_bounds(result, mixer)
    # AND the yaw kept is the most possible: a rotor is at a bound, 0.1 % more is infeasible
    assert at_a_bound(result, mixer)
    assert infeasible(mixer, achieved * np.array([1.0, 1.0, 1.0, 1.001]))
    np.testing.assert_allclose(forward_mix(result.omega_rad_s, params), achieved,
                               rtol=1e-9, atol=TORQUE_TOL)


@pytest.mark.parametrize("roll", [5.0, -5.0])
def test_roll_too_large_even_without_yaw_is_scaled_down(params, mixer, roll):
    # GIVEN hover with a roll torque no yaw reduction can make feasible
    w = hover(params) + np.array([0.0, roll, 0.0, 0.0])
    assert infeasible(mixer, w)
    # WHEN mixed
    result = mixer.mix(w)
    achieved = result.wrench_achieved
    # THEN thrust is kept, roll is reduced with the same sign, pitch and yaw stay zero
    assert result.saturated is True
    assert achieved[0] == pytest.approx(w[0], abs=THRUST_TOL)
    assert 0.0 < achieved[1] / roll < 1.0
    assert achieved[2] == pytest.approx(0.0, abs=TORQUE_TOL)
    assert achieved[3] == pytest.approx(0.0, abs=TORQUE_TOL)
    assert_within_bounds(result, mixer)
    # AND the roll kept is maximal
    assert at_a_bound(result, mixer)
    assert infeasible(mixer, achieved * np.array([1.0, 1.001, 1.0, 1.0]))


def test_roll_and_pitch_are_scaled_together_keeping_their_direction(params, mixer):
    # GIVEN hover with a roll/pitch torque pair far too large, at a 2:-1 ratio
    w = hover(params) + np.array([0.0, 4.0, -2.0, 0.0])
    # WHEN mixed
    result = mixer.mix(w)
    achieved = result.wrench_achieved
    # THEN both are cut by the same factor, so the tilt direction is kept
    assert result.saturated is True
    k = achieved[1] / 4.0
    assert 0.0 < k < 1.0
    assert achieved[2] == pytest.approx(-2.0 * k, abs=TORQUE_TOL)
    assert achieved[0] == pytest.approx(w[0], abs=THRUST_TOL)
    assert_within_bounds(result, mixer)
    assert at_a_bound(result, mixer)


@pytest.mark.parametrize("yaw, expect_some_yaw", [(0.05, True), (-0.05, False)])
def test_yaw_is_re_added_after_roll_is_scaled(params, mixer, yaw, expect_some_yaw):
    # GIVEN hover, a roll torque too large even with zero yaw, and some yaw.
    # After roll scaling rotor 4 sits at omega_min (hover is nearer the floor than the
    # ceiling here): +yaw raises rotors 2, 4 so some fits, -yaw lowers them so none does.
    w = hover(params) + np.array([0.0, 5.0, 0.0, yaw])
    # WHEN mixed
    result = mixer.mix(w)
    achieved = result.wrench_achieved
    # THEN the roll kept is the same as with no yaw requested (roll before yaw) ...
    roll_only = mixer.mix(hover(params) + np.array([0.0, 5.0, 0.0, 0.0]))
    assert achieved[1] == pytest.approx(roll_only.wrench_achieved[1], abs=TORQUE_TOL)
    assert achieved[0] == pytest.approx(w[0], abs=THRUST_TOL)
    # ... and as much yaw as then fits is re-added, never more than asked, same sign
    if expect_some_yaw:
        assert 0.0 < achieved[3] / yaw < 1.0
        assert infeasible(mixer, achieved * np.array([1.0, 1.0, 1.0, 1.001]))
    else:
        assert achieved[3] == pytest.approx(0.0, abs=TORQUE_TOL)
    assert_within_bounds(result, mixer)


def test_yaw_that_rescues_a_roll_is_kept_before_roll_is_cut(params, mixer):
    # GIVEN hover with a roll torque just too large at zero yaw (rotor 4 would need
    # omega^2 = 8000 < 100^2) and a positive yaw request, which raises rotor 4
    # hand calc: b = s_hover - 8000 = 376765 (rad/s)^2, tau_phi = 2 d cT b = 0.50524 N m;
    # yaw e in [2000, 7599] (rad/s)^2 is feasible, 4 cQ e = 0.000912 .. 0.003465 N m
    s_hover = params.hover_thrust_n / (4 * 2.98e-6)
    roll = 2 * 0.225 * 2.98e-6 * (s_hover - 8000.0)
    w = hover(params) + np.array([0.0, roll, 0.0, 0.00912])
    assert infeasible(mixer, w) and infeasible(mixer, w * np.array([1, 1, 1, 0]))
    # WHEN mixed
    result = mixer.mix(w)
    achieved = result.wrench_achieved
    # THEN step 1 finds a yaw scale that works: T and roll are kept in full, and yaw is
    # the largest that fits (rotor 2 at omega_max), not the smallest (rotor 4 at min)
    assert result.saturated is True
    assert achieved[0] == pytest.approx(w[0], abs=THRUST_TOL)
    assert achieved[1] == pytest.approx(roll, abs=TORQUE_TOL)
    e_max = 877.0 ** 2 - (s_hover + (s_hover - 8000.0))
    assert achieved[3] == pytest.approx(4 * 1.14e-7 * e_max, rel=1e-6)
    assert result.omega_rad_s[1] == pytest.approx(877.0, rel=REL_BOUND)
    assert_within_bounds(result, mixer)


def test_thrust_above_maximum_is_clipped_with_all_rotors_at_max(params, mixer):
    # GIVEN a thrust above 4 cT omega_max^2 (= 9.17 N) plus small torques
    t_max = 4 * 2.98e-6 * 877.0 ** 2
    w = np.array([20.0, 0.1, -0.1, 0.01])
    # WHEN mixed
    result = mixer.mix(w)
    # THEN thrust is clipped to its maximum, all rotors at max, no torque left
    assert result.saturated is True
    np.testing.assert_allclose(result.omega_rad_s, 877.0, rtol=1e-12)
    assert result.wrench_achieved[0] == pytest.approx(t_max, rel=1e-12)
    np.testing.assert_allclose(result.wrench_achieved[1:], 0.0, atol=TORQUE_TOL)
    assert mixer.thrust_range_n[1] == pytest.approx(t_max, rel=1e-12)


@pytest.mark.parametrize("torques", [(0.0, 0.0, 0.0), (0.1, 0.1, 0.01)])
def test_zero_thrust_puts_all_rotors_at_idle(params, mixer, torques):
    # GIVEN zero thrust (with or without torques)
    w = np.array([0.0, *torques])
    # WHEN mixed
    result = mixer.mix(w)
    # THEN every rotor sits at omega_min and thrust is the idle thrust 4 cT omega_min^2
    assert result.saturated is True
    np.testing.assert_allclose(result.omega_rad_s, 100.0, rtol=1e-12)
    assert result.wrench_achieved[0] == pytest.approx(4 * 2.98e-6 * 100.0 ** 2, rel=1e-12)
    np.testing.assert_allclose(result.wrench_achieved[1:], 0.0, atol=TORQUE_TOL)


def test_feasible_inputs_up_to_the_bounds_are_not_saturated(params, mixer):
    # GIVEN feasible wrenches: one large but inside, and exactly full thrust / idle
    t_max = 4 * 2.98e-6 * 877.0 ** 2
    t_min = 4 * 2.98e-6 * 100.0 ** 2
    cases = [hover(params) + np.array([0.0, 0.3, -0.3, 0.05]),
             np.array([t_max, 0.0, 0.0, 0.0]),
             np.array([t_min, 0.0, 0.0, 0.0])]
    for w in cases:
        # WHEN mixed
        result = mixer.mix(w)
        # THEN nothing is given up
        assert result.saturated is False, w
        np.testing.assert_allclose(result.wrench_achieved, w, rtol=1e-9, atol=TORQUE_TOL)
        assert_within_bounds(result, mixer)


def test_desaturation_invariants_over_random_wrenches(params, mixer):
    # GIVEN 2000 random wrenches, many of them far outside the flight envelope
    rng = np.random.default_rng(7)
    t_min, t_max = mixer.thrust_range_n
    for _ in range(2000):
        w = np.array([rng.uniform(-2.0, 15.0), rng.uniform(-1.5, 1.5),
                      rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3)])
        # WHEN mixed
        result = mixer.mix(w)
        a = result.wrench_achieved
        # THEN speeds are in bounds and really produce the reported wrench
        assert_within_bounds(result, mixer)
        np.testing.assert_allclose(forward_mix(result.omega_rad_s, params), a,
                                   rtol=1e-9, atol=TORQUE_TOL)
        # AND saturation is reported exactly when the request is infeasible
        assert result.saturated == infeasible(mixer, w), w
        if not result.saturated:
            np.testing.assert_allclose(a, w, rtol=1e-9, atol=TORQUE_TOL)
        # AND thrust is only ever clipped, torques only ever shrunk toward zero
        assert a[0] == pytest.approx(min(max(w[0], t_min), t_max), abs=THRUST_TOL)
        for got, asked in zip(a[1:], w[1:]):
            assert got * math.copysign(1.0, asked) >= -TORQUE_TOL, (w, a)
            assert abs(got) <= abs(asked) + TORQUE_TOL, (w, a)
        # AND roll and pitch keep their ratio (they are scaled together)
        assert a[1] * w[2] == pytest.approx(a[2] * w[1], abs=1e-9)


# --- construction and input checks -------------------------------------------------

def test_explicit_speed_limits_override_the_vehicle_file(params):
    # GIVEN a mixer limited to [200, 700] rad/s instead of the file's [100, 877]
    mixer = InverseMixer(params, omega_min_rad_s=200.0, omega_max_rad_s=700.0)
    # WHEN asked for a large roll torque at hover
    result = mixer.mix(hover(params) + np.array([0.0, 5.0, 0.0, 0.0]))
    # THEN the overrides are the bounds that hold
    assert (mixer.omega_min_rad_s, mixer.omega_max_rad_s) == (200.0, 700.0)
    assert result.omega_rad_s.max() <= 700.0 * (1 + REL_BOUND)
    assert result.omega_rad_s.min() >= 200.0 * (1 - REL_BOUND)
    assert result.omega_rad_s.max() > 650.0  # the roll used the room it had


@pytest.mark.parametrize("w_min, w_max", [(500.0, 400.0), (-1.0, 800.0), (100.0, math.inf)])
def test_bad_speed_limits_are_rejected(params, w_min, w_max):
    # GIVEN inconsistent limits  WHEN a mixer is built  THEN it refuses
    with pytest.raises(ValueError):
        InverseMixer(params, omega_min_rad_s=w_min, omega_max_rad_s=w_max)


@pytest.mark.parametrize("bad", [[math.nan, 0.0, 0.0, 0.0], [4.6, math.inf, 0.0, 0.0],
                                 [4.6, 0.0, 0.0], np.zeros((4, 1))])
def test_non_finite_or_misshapen_wrench_is_rejected(mixer, bad):
    # GIVEN a NaN, infinite or wrongly shaped wrench  WHEN mixed  THEN ValueError, not NaN speeds
    with pytest.raises(ValueError):
        mixer.mix(np.asarray(bad) if isinstance(bad, np.ndarray) else bad)


def test_mix_accepts_lists_and_arrays_alike(params, mixer):
    # GIVEN the same wrench as a list and as an array
    w = [4.5, 0.02, -0.03, 0.004]
    # WHEN mixed  THEN the speeds are identical
    np.testing.assert_array_equal(mixer.mix(w).omega_rad_s, mixer.mix(np.array(w)).omega_rad_s)
