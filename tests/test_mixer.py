# test_mixer.py - the paper's mixer matrix, inverse mixing and its desaturation order
"""Tests for autopilot.vehicle.mixer.

Timing (not asserted): InverseMixer.mix took about 11 us per call when feasible and
14 us when desaturating (timeit, CPython 3.11, the shared 2-core VM under load; the
sequential version before it, 15 and 30 us in the same run).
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
SPEED_REL = 1e-9    # hand-calculated rotor speeds against the mixer's, round-off level

# The paper's table and config/vehicle.toml [motors], typed in here so that the hand
# calculations below do not go through mixer.py or params.py.
CT, CQ, D = 2.98e-6, 1.14e-7, 0.225      # [N/(rad/s)^2], [N m/(rad/s)^2], [m]
T_HOVER = 0.468 * 9.8                    # m g = 4.5864 N
W_MIN, W_MAX = 100.0, 877.0              # [rad/s]
S_MIN, S_MAX = W_MIN ** 2, W_MAX ** 2    # 10000 and 769129 (rad/s)^2
S_HOVER = T_HOVER / (4 * CT)             # 384765.1 (rad/s)^2 per rotor, 620.29 rad/s
# Hand inverse of the matrix, per rotor (front, left, back, right), with s = omega^2:
#   s1 = T/4cT - tau_theta/2dcT - tau_psi/4cQ     s2 = T/4cT + tau_phi/2dcT + tau_psi/4cQ
#   s3 = T/4cT + tau_theta/2dcT - tau_psi/4cQ     s4 = T/4cT - tau_phi/2dcT + tau_psi/4cQ
# At hover the floor is nearer than the ceiling: S_HOVER - S_MIN = 374765.1 and
# S_MAX - S_HOVER = 384363.9, so a rotor being lowered hits omega_min first.


@pytest.fixture(scope="module")
def params():
    return load_vehicle()


@pytest.fixture(scope="module")
def mixer(params):
    return InverseMixer(params)


def hover(params):
    return np.array([params.mass_kg * params.gravity_m_s2, 0.0, 0.0, 0.0])


def paper_wrench(omega) -> np.ndarray:
    """The paper's four rows written out by hand (not mixer.py's matrix)."""
    s1, s2, s3, s4 = np.square(np.asarray(omega, dtype=float))
    return np.array([CT * (s1 + s2 + s3 + s4), D * CT * (s2 - s4), D * CT * (s3 - s1),
                     CQ * (-s1 + s2 - s3 + s4)])


def hand_speeds(w) -> np.ndarray:
    """Rotor speeds from the hand inverse above (valid only when every s_i is in bounds)."""
    t, tau_phi, tau_theta, tau_psi = w
    s = np.array([t / (4 * CT) - tau_theta / (2 * D * CT) - tau_psi / (4 * CQ),
                  t / (4 * CT) + tau_phi / (2 * D * CT) + tau_psi / (4 * CQ),
                  t / (4 * CT) + tau_theta / (2 * D * CT) - tau_psi / (4 * CQ),
                  t / (4 * CT) - tau_phi / (2 * D * CT) + tau_psi / (4 * CQ)])
    return np.sqrt(s)


def assert_mix_is(result: MixResult, omega_expected, wrench_expected):
    """The mixer's speeds and reported wrench equal the hand-derived ones."""
    np.testing.assert_allclose(result.omega_rad_s, omega_expected, rtol=SPEED_REL, atol=0.0)
    np.testing.assert_allclose(result.wrench_achieved, wrench_expected, rtol=0.0,
                               atol=TORQUE_TOL)


def at_a_bound(result: MixResult, mixer: InverseMixer) -> bool:
    omega = result.omega_rad_s
    return bool(np.any(np.isclose(omega, mixer.omega_min_rad_s, rtol=REL_BOUND))
                or np.any(np.isclose(omega, mixer.omega_max_rad_s, rtol=REL_BOUND)))


def infeasible(mixer: InverseMixer, wrench) -> bool:
    """True if the exact allocation of `wrench` needs a rotor outside its bounds."""
    s = mixer.allocate_unbounded(wrench)
    return bool(np.any(s < mixer.omega_min_rad_s ** 2 * (1 - 1e-9))
                or np.any(s > mixer.omega_max_rad_s ** 2 * (1 + 1e-9)))


def expected_thrust(w) -> float:
    """The stated thrust rule: clipped into range, then, when the full roll and pitch do
    not fit under the ceiling, the mean rotor lowered to where they do, s_max - q, but not
    below mid-range (where the most fits) and never raised."""
    t = min(max(w[0], 4 * CT * S_MIN), 4 * CT * S_MAX)
    q = max(abs(w[1]), abs(w[2])) / (2 * D * CT)
    base = t / (4 * CT)
    if base + q > S_MAX:
        base = min(base, max(S_MAX - q, (S_MIN + S_MAX) / 2))
    return 4 * CT * base


def prioritised_scales(w) -> tuple[float, float]:
    """(k, m) of the stated order, [T', k tau_phi, k tau_theta, m tau_psi], found without
    mixer.py's closed form: rotors feasible <=> G [k, m] <= h (a polygon), so the largest
    k and then the largest m at it lie on a vertex; every line pair's crossing is tried.
    """
    base = expected_thrust(w) / (4 * CT)
    rp = np.array([-w[2], w[1], w[2], -w[1]]) / (2 * D * CT)
    yaw = np.array([-w[3], w[3], -w[3], w[3]]) / (4 * CQ)
    g = np.vstack([np.c_[rp, yaw], -np.c_[rp, yaw], [[1, 0], [-1, 0], [0, 1], [0, -1]]])
    h = np.r_[np.full(4, S_MAX - base), np.full(4, base - S_MIN), 1.0, 0.0, 1.0, 0.0]
    norm = np.hypot(g[:, 0], g[:, 1])       # unit rows: one tolerance fits every row
    g, h = g[norm > 0] / norm[norm > 0, None], h[norm > 0] / norm[norm > 0]
    i, j = np.triu_indices(len(g), 1)
    det = g[i, 0] * g[j, 1] - g[i, 1] * g[j, 0]
    i, j, det = i[np.abs(det) > 1e-12], j[np.abs(det) > 1e-12], det[np.abs(det) > 1e-12]
    k = (h[i] * g[j, 1] - g[i, 1] * h[j]) / det
    m = (g[i, 0] * h[j] - h[i] * g[j, 0]) / det
    feasible = np.all(g @ np.vstack([k, m]) <= h[:, None] + 1e-9, axis=0)
    k, m = k[feasible], m[feasible]
    return float(k.max()), float(m[k >= k.max() - 1e-10].max())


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
    # back -> +pitch, right -> -roll; rotors 1, 3 (counter-clockwise from above, the
    # reaction torque opposes the spin) -> -yaw, clockwise 2, 4 -> +yaw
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
        # THEN the speeds, put through the paper's rows by hand, give the wrench back,
        # unsaturated, and the mixer reports that wrench
        assert result.saturated is False
        np.testing.assert_allclose(paper_wrench(result.omega_rad_s), w,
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
    # THEN the clockwise pair (2, 4) speeds up and the counter-clockwise pair (1, 3) slows
    assert omega[1] > w_hover and omega[3] > w_hover
    assert omega[0] < w_hover and omega[2] < w_hover
    assert omega[1] == pytest.approx(omega[3], rel=1e-12)


# --- desaturation -----------------------------------------------------------------
# Each case below is derived by hand from the hand inverse at the top of this file and
# mixer.py's stated definition of the README's order: thrust clipped into range, and at
# the ceiling lowered for roll/pitch down to mid-range at most (hover is below
# mid-range: there thrust is kept); roll/pitch scaled together by the largest k in [0, 1] that fits
# with SOME yaw factor m in [0, 1]; then yaw by the largest m that fits with that k.

@pytest.mark.parametrize("yaw", [10.0, -10.0])
def test_huge_yaw_at_hover_gives_up_only_yaw(params, mixer, yaw):
    # GIVEN hover with a yaw torque far beyond what cQ allows (+-10 N m)
    w = hover(params) + np.array([0.0, 0.0, 0.0, yaw])
    # hand calc: yaw moves the pairs by e = k tau_psi / 4cQ, 2 and 4 by +e, 1 and 3 by -e;
    # the lowered pair reaches the floor first, so |e| = S_HOVER - S_MIN = 374765.1:
    # lowered pair at 100 rad/s, raised pair at sqrt(2 S_HOVER - S_MIN) = 871.51 rad/s,
    # thrust cT (2 S_MIN + 2 (2 S_HOVER - S_MIN)) = m g, yaw 4 cQ e = 0.170893 N m
    e = S_HOVER - S_MIN
    w_up, w_down = math.sqrt(2 * S_HOVER - S_MIN), W_MIN
    assert w_up == pytest.approx(871.51, abs=0.005)
    omega = [w_down, w_up, w_down, w_up] if yaw > 0 else [w_up, w_down, w_up, w_down]
    yaw_kept = math.copysign(4 * CQ * e, yaw)
    assert abs(yaw_kept) == pytest.approx(0.170893, abs=5e-7)
    # WHEN mixed
    result = mixer.mix(w)
    # THEN thrust, roll and pitch are kept and yaw is cut to what the floor allows
    assert result.saturated is True
    assert_mix_is(result, omega, [T_HOVER, 0.0, 0.0, yaw_kept])


@pytest.mark.parametrize("roll", [5.0, -5.0])
def test_roll_too_large_even_without_yaw_is_scaled_down(params, mixer, roll):
    # GIVEN hover with a roll torque no yaw reduction can make feasible
    w = hover(params) + np.array([0.0, roll, 0.0, 0.0])
    assert infeasible(mixer, w)
    # hand calc: roll moves rotor 2 by +b and rotor 4 by -b (b = k tau_phi / 2dcT), 1 and
    # 3 stay at hover; the lowered rotor reaches the floor first: |b| = 374765.1, so
    # tau_phi kept = 2 d cT |b| = 0.50256 N m; raised rotor at 871.51 rad/s
    b = S_HOVER - S_MIN
    w_hover, w_up = math.sqrt(S_HOVER), math.sqrt(S_HOVER + b)
    omega = [w_hover, w_up, w_hover, W_MIN] if roll > 0 else [w_hover, W_MIN, w_hover, w_up]
    roll_kept = math.copysign(2 * D * CT * b, roll)
    assert abs(roll_kept) == pytest.approx(0.50256, abs=5e-7)
    # WHEN mixed
    result = mixer.mix(w)
    # THEN thrust is kept, roll is reduced to that, pitch and yaw stay zero
    assert result.saturated is True
    assert_mix_is(result, omega, [T_HOVER, roll_kept, 0.0, 0.0])


def test_roll_and_pitch_are_scaled_together_keeping_their_direction(params, mixer):
    # GIVEN hover with a roll/pitch torque pair far too large, at a 2:-1 ratio
    w = hover(params) + np.array([0.0, 4.0, -2.0, 0.0])
    # hand calc: with one factor k, rotor 2 gets +b, rotor 4 -b, rotor 1 +b/2, rotor 3 -b/2
    # (b = 4k/2dcT, pitch -2k moves 1 up and 3 down by half as much); rotor 4 hits the
    # floor first: b = 374765.1, tau_phi = 2dcT b = 0.50256, tau_theta = -0.25128 N m
    b = S_HOVER - S_MIN
    omega = [math.sqrt(S_HOVER + b / 2), math.sqrt(S_HOVER + b),
             math.sqrt(S_HOVER - b / 2), W_MIN]
    np.testing.assert_allclose(omega, [756.40, 871.51, 444.28, 100.0], atol=0.005)
    # WHEN mixed
    result = mixer.mix(w)
    # THEN both are cut by the same factor (the tilt direction is kept), thrust is kept
    assert result.saturated is True
    assert_mix_is(result, omega, [T_HOVER, 2 * D * CT * b, -D * CT * b, 0.0])


@pytest.mark.parametrize("yaw", [0.05, -0.05])
def test_roll_too_large_for_any_yaw_keeps_only_the_yaw_that_helps_it(params, mixer, yaw):
    # GIVEN hover, a roll torque too large for any yaw (5 N m), and some yaw
    w = hover(params) + np.array([0.0, 5.0, 0.0, yaw])
    # hand calc: roll b moves rotor 2 by +b and rotor 4 by -b, yaw e moves 2 and 4 by +e,
    # 1 and 3 by -e. At zero yaw rotor 4 stops roll at b = S_HOVER - S_MIN = 374765.1.
    # +yaw lifts rotor 4: b is largest when the pair 2/4 spans the whole range (rotor 2
    # at S_MAX, rotor 4 at S_MIN): b = (S_MAX - S_MIN) / 2 = 379564.5, which needs
    # e = b - (S_HOVER - S_MIN) = 4799.4 (rad/s)^2, 4 cQ e = 0.0021885 of the 0.05 N m
    # asked; more yaw would cost roll, so it is given up. -yaw lowers rotor 4: any of it
    # costs roll, so b = 374765.1 and e = 0 (rotor 4 stays on the floor).
    # (Roll scaled at zero yaw, then yaw re-added, would give b = 374765.1 for +yaw too.)
    if yaw > 0:
        b = (S_MAX - S_MIN) / 2
        e = b - (S_HOVER - S_MIN)
        assert (b, e) == pytest.approx((379564.5, 4799.4), abs=0.05)
    else:
        b, e = S_HOVER - S_MIN, 0.0
    omega = [math.sqrt(S_HOVER - e), math.sqrt(S_HOVER + b + e),
             math.sqrt(S_HOVER - e), math.sqrt(S_HOVER - b + e)]
    # WHEN mixed
    result = mixer.mix(w)
    # THEN thrust is kept, roll is the most that any yaw allows, and the yaw kept is the
    # most that fits with that roll
    assert result.saturated is True
    assert_mix_is(result, omega, [T_HOVER, 2 * D * CT * b, 0.0, 4 * CQ * e])
    if yaw > 0:
        assert result.wrench_achieved[1:] == pytest.approx([0.508996, 0.0, 0.0021885],
                                                           abs=5e-7)
        assert result.omega_rad_s[[1, 3]] == pytest.approx([W_MAX, W_MIN], rel=SPEED_REL)


def test_yaw_that_rescues_a_roll_is_kept_before_roll_is_cut(params, mixer):
    # GIVEN hover with a roll torque just too large at zero yaw (rotor 4 would need
    # omega^2 = 8000 < 100^2) and a positive yaw request, which raises rotor 4
    # hand calc: b = S_HOVER - 8000 = 376765.1 (rad/s)^2, tau_phi = 2 d cT b = 0.50524 N m;
    # yaw asked 0.00912 N m = e 20000; rotor 2 (S_HOVER + b + e) caps e at
    # S_MAX - 2 S_HOVER + 8000 = 7598.8, rotor 4 (8000 + e) needs e >= 2000: e = 7598.8
    b = S_HOVER - 8000.0
    roll = 2 * D * CT * b
    w = hover(params) + np.array([0.0, roll, 0.0, 0.00912])
    assert infeasible(mixer, w) and infeasible(mixer, w * np.array([1, 1, 1, 0]))
    e_max = S_MAX - (S_HOVER + b)
    assert e_max == pytest.approx(7598.8, abs=0.05)
    omega = [math.sqrt(S_HOVER - e_max), W_MAX, math.sqrt(S_HOVER - e_max),
             math.sqrt(8000.0 + e_max)]
    # WHEN mixed
    result = mixer.mix(w)
    # THEN the full roll fits with part of the yaw (k = 1): T and roll are kept in full,
    # and yaw is the largest that fits (rotor 2 at omega_max), not the smallest (rotor 4
    # at omega_min)
    assert result.saturated is True
    assert_mix_is(result, omega, [T_HOVER, roll, 0.0, 4 * CQ * e_max])


def test_thrust_above_maximum_is_clipped_with_all_rotors_at_max(params, mixer):
    # GIVEN a thrust above 4 cT omega_max^2 (= 9.17 N) and no torque
    t_max = 4 * 2.98e-6 * 877.0 ** 2
    # WHEN mixed
    result = mixer.mix(np.array([20.0, 0.0, 0.0, 0.0]))
    # THEN thrust is clipped to its maximum, all rotors at max
    assert result.saturated is True
    np.testing.assert_allclose(result.omega_rad_s, 877.0, rtol=1e-12)
    assert result.wrench_achieved[0] == pytest.approx(t_max, rel=1e-12)
    assert mixer.thrust_range_n[1] == pytest.approx(t_max, rel=1e-12)


def test_at_the_ceiling_thrust_gives_way_to_roll_and_pitch(params, mixer):
    # GIVEN more thrust than the rotors make, with a roll and a pitch torque
    d, t_max = 0.225, 4 * 2.98e-6 * 877.0 ** 2
    w = np.array([20.0, 0.1, -0.1, 0.01])
    # WHEN mixed
    result = mixer.mix(w)
    # THEN roll and pitch are kept in full and the thrust lowered to make room for them:
    # rotors 1 (front, -pitch) and 2 (left, +roll) at omega_max, so the mean rotor is
    # s_max - 0.1 / (2 d cT) and T' = T_max - 2 * 0.1 / d = 8.279 N (PX4's priority)
    assert result.saturated is True
    assert result.omega_rad_s[0] == result.omega_rad_s[1] == pytest.approx(877.0, rel=1e-12)
    assert result.wrench_achieved[0] == pytest.approx(t_max - 2 * 0.1 / d, rel=1e-9)
    np.testing.assert_allclose(result.wrench_achieved[1:3], [0.1, -0.1], rtol=1e-9)
    # AND yaw, last in priority, is given up: +yaw would lift rotor 2 past its ceiling
    assert result.wrench_achieved[3] == pytest.approx(0.0, abs=TORQUE_TOL)


def test_on_the_ground_the_thrust_is_kept_before_roll_and_pitch(params, mixer):
    # GIVEN the request of the ceiling test, from a vehicle not yet off the ground
    t_max = 4 * 2.98e-6 * 877.0 ** 2
    result = mixer.mix(np.array([20.0, 0.1, -0.1, 0.01]), attitude_first=False)
    # THEN the thrust is only clipped (the ground holds the vehicle level: lowering it for
    # a torque there keeps a heavier vehicle on the ground), and no torque fits at all
    assert result.wrench_achieved[0] == pytest.approx(t_max, rel=1e-12)
    np.testing.assert_allclose(result.wrench_achieved[1:], 0.0, atol=TORQUE_TOL)


def test_thrust_is_lowered_only_to_mid_range_and_never_raised(params, mixer):
    # GIVEN a roll torque larger than half the rotor range can make (s_max - s_min over 2,
    # times 2 d cT: 0.509 N m) at full thrust, and the same roll at hover thrust
    s_min, s_max, ct, d = 100.0 ** 2, 877.0 ** 2, 2.98e-6, 0.225
    roll_max = (s_max - s_min) / 2 * 2 * d * ct
    full = mixer.mix(np.array([9.0, 0.6, 0.0, 0.0]))
    hover = mixer.mix(np.array([T_HOVER, 0.6, 0.0, 0.0]))
    # THEN at full thrust the mean rotor goes down to mid-range, where the most roll fits:
    # rotor 2 at max, rotor 4 at min, thrust 4 cT (s_min + s_max) / 2
    assert full.omega_rad_s[1] == pytest.approx(877.0, rel=1e-12)
    assert full.omega_rad_s[3] == pytest.approx(100.0, rel=1e-12)
    assert full.wrench_achieved[0] == pytest.approx(2 * ct * (s_min + s_max), rel=1e-9)
    assert full.wrench_achieved[1] == pytest.approx(roll_max, rel=1e-9)
    # AND at hover (below mid-range) the thrust is kept, never raised to fit more roll
    assert hover.wrench_achieved[0] == pytest.approx(T_HOVER, rel=1e-9)
    assert hover.wrench_achieved[1] < roll_max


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
        # THEN nothing is given up: the speeds are the hand inverse's, the wrench the request
        assert result.saturated is False, w
        assert_mix_is(result, hand_speeds(w), w)


def test_desaturation_invariants_over_random_wrenches(params, mixer):
    # GIVEN 2000 random wrenches, many of them far outside the flight envelope
    rng = np.random.default_rng(7)
    t_min, t_max = mixer.thrust_range_n
    lowered = 0
    for _ in range(2000):
        w = np.array([rng.uniform(-2.0, 15.0), rng.uniform(-1.5, 1.5),
                      rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3)])
        # WHEN mixed
        result = mixer.mix(w)
        a = result.wrench_achieved
        # THEN saturation is reported exactly when the request is infeasible
        assert result.saturated == infeasible(mixer, w), w
        if not result.saturated:
            np.testing.assert_allclose(a, w, rtol=1e-9, atol=TORQUE_TOL)
        # AND yaw is only cut when it has to be: then some rotor sits at a bound (with
        # every rotor strictly inside, more yaw would fit)
        if abs(a[3]) < abs(w[3]) - TORQUE_TOL:
            assert at_a_bound(result, mixer), (w, result.omega_rad_s)
        # AND a cut keeps the most roll/pitch that any yaw allows, then the most yaw that
        # fits with it (the vertex search agrees with mixer.py to ~1e-15 N m; scaling
        # roll/pitch at zero yaw and re-adding yaw misses this in 493 of these 1995 cases)
        if result.saturated:
            k, m = prioritised_scales(w)
            np.testing.assert_allclose(a[1:], [k * w[1], k * w[2], m * w[3]], rtol=0.0,
                                       atol=TORQUE_TOL, err_msg=str(w))
        # AND thrust is clipped, or lowered for roll and pitch (then they are kept in full
        # or the rotors' mean sits mid-range), never raised; torques only ever shrink
        clipped = min(max(w[0], t_min), t_max)
        assert a[0] == pytest.approx(expected_thrust(w), abs=THRUST_TOL)
        assert a[0] <= clipped + THRUST_TOL
        if a[0] < clipped - THRUST_TOL:
            lowered += 1
            full = abs(a[1] - w[1]) < TORQUE_TOL and abs(a[2] - w[2]) < TORQUE_TOL
            assert full or a[0] == pytest.approx(2 * CT * (S_MIN + S_MAX), abs=THRUST_TOL)
        for got, asked in zip(a[1:], w[1:]):
            assert got * math.copysign(1.0, asked) >= -TORQUE_TOL, (w, a)
            assert abs(got) <= abs(asked) + TORQUE_TOL, (w, a)
        # AND roll and pitch keep their ratio (they are scaled together)
        assert a[1] * w[2] == pytest.approx(a[2] * w[1], abs=1e-9)
    # AND the draw holds requests where thrust gave way
    assert lowered > 100


@pytest.mark.parametrize("e", [2000.0, 5000.0])
def test_roll_pitch_are_not_cut_further_than_the_yaw_kept_requires(params, mixer, e):
    # GIVEN hover, a pitch torque too large for any yaw (5 N m), and a small negative yaw
    # (tau_psi = -4 cQ e, e = 2000 or 5000 (rad/s)^2), which raises rotors 1 and 3
    w = hover(params) + np.array([0.0, 0.0, 5.0, -4 * CQ * e])
    # hand calc: pitch b moves rotor 3 by +b and rotor 1 by -b; yaw lifts both by e_kept.
    # Rotor 1 (floor) caps b at S_HOVER - S_MIN + e_kept, rotor 3 (ceiling) at
    # S_MAX - S_HOVER - e_kept; the two meet at e_kept = 4799.4, b = 379564.5.
    # e = 2000 < 4799.4: all the yaw is kept and b = 374765.1 + 2000 = 376765.1
    # (tau_theta 0.505242 N m), rotor 1 on the floor, rotor 3 below the ceiling.
    # e = 5000: e_kept = 4799.4 (96 % of the yaw), b = 379564.5 (0.508996 N m), rotor 1
    # on the floor and rotor 3 on the ceiling. (The full yaw would allow only 0.508727.)
    # Scaling pitch at zero yaw and re-adding yaw gives 0.50256 N m in both cases.
    e_kept = min(e, (S_MAX - 2 * S_HOVER + S_MIN) / 2)
    b = S_HOVER - S_MIN + e_kept
    assert e_kept == pytest.approx(min(e, 4799.4), abs=0.05)
    omega = [W_MIN, math.sqrt(S_HOVER - e_kept), math.sqrt(S_HOVER + b + e_kept),
             math.sqrt(S_HOVER - e_kept)]
    # WHEN mixed
    result = mixer.mix(w)
    # THEN pitch is the most that any yaw allows, with the most yaw that fits beside it
    assert result.saturated is True
    assert_mix_is(result, omega, [T_HOVER, 0.0, 2 * D * CT * b, -4 * CQ * e_kept])
    assert result.wrench_achieved[2] == pytest.approx(0.505242 if e < 4799 else 0.508996,
                                                      abs=5e-7)


# --- construction and input checks -------------------------------------------------

def test_explicit_speed_limits_override_the_vehicle_file(params):
    # GIVEN a mixer limited to [200, 700] rad/s instead of the file's [100, 877]
    mixer = InverseMixer(params, omega_min_rad_s=200.0, omega_max_rad_s=700.0)
    # hand calc: hover (S_HOVER = 384765.1) now lies above mid-range, (200^2 + 700^2) / 2 =
    # 265000, so for a roll that fits nowhere the thrust gives way down to mid-range:
    # rotor 2 at 700 rad/s, rotor 4 at 200, rotors 1 and 3 at sqrt(265000) = 514.78 rad/s,
    # T = 4 cT 265000 = 3.1588 N, tau_phi = 2 d cT (700^2 - 265000) = 0.30173 N m
    mid = (200.0 ** 2 + 700.0 ** 2) / 2
    omega = [math.sqrt(mid), 700.0, math.sqrt(mid), 200.0]
    # WHEN asked for a large roll torque at hover
    result = mixer.mix(hover(params) + np.array([0.0, 5.0, 0.0, 0.0]))
    # THEN the overrides are the bounds that bind (with the file's, hover is below
    # mid-range: the thrust would be kept and tau_phi would be 0.50256 N m)
    assert (mixer.omega_min_rad_s, mixer.omega_max_rad_s) == (200.0, 700.0)
    assert result.saturated is True
    assert_mix_is(result, omega, [4 * CT * mid, 2 * D * CT * (700.0 ** 2 - mid), 0.0, 0.0])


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
