"""Error-state EKF: its Jacobians against numbers, its behaviour on hand-made samples,
and its statistics on the simulator's sensor models (Monte Carlo over seeds)."""
import math
from dataclasses import replace

import numpy as np
import pymap3d
import pytest
from scipy.stats import binom, chi2

from experiments import ekf_consistency as consistency

import still_samples
from autopilot.estimation.ekf import N_STATES, Ekf, load_ekf_config
from autopilot.estimation.ekf_kernels import error_transition
from autopilot.messages import BaroSample, GpsFix, ImuSample, MagSample
from autopilot.vehicle.frames import euler_to_quat, quat_integrate, quat_to_rotation
from experiments.sensor_flight import fly_with_sensors, true_imu_bias_flu
from still_samples import ALT0, G, LAT0, LON0

CFG = load_ekf_config()


def at_rest(est, seconds, *args, **kw):
    return still_samples.at_rest(est, seconds, *args, declination_deg=CFG.mag_declination_deg,
                                 **kw)


attitude_error = consistency.attitude_error


# ------------------------------------------------------------------ hand-made samples
def test_initialises_level_and_heading_then_reports_healthy():
    # GIVEN a vehicle resting with 5 deg roll, -3 deg pitch, facing 30 deg (CCW from East)
    est = Ekf(CFG, G)
    angles = [math.radians(a) for a in (5.0, -3.0, 30.0)]
    at_rest(est, 0.2, *angles)
    assert not est.initialised and not est.estimate().healthy
    at_rest(est, 1.0, *angles, t0=0.2)
    e = est.estimate()
    # THEN after init_time_s it knows its attitude, and its origin is the GPS fix
    assert e.healthy
    assert [math.degrees(a) for a in e.euler_rad] == pytest.approx([5, -3, 30], abs=0.05)
    assert est.origin == (LAT0, LON0, ALT0)
    assert e.position_m == pytest.approx((0, 0, 0), abs=1e-3)


def test_without_gps_the_estimate_turns_unhealthy_after_a_second():
    est = Ekf(CFG, G)
    t = at_rest(est, 1.0)
    for k in range(300):   # 1.2 s of IMU only
        est.predict(ImuSample(t + k / 250, (0.0, 0.0, G), (0.0, 0.0, 0.0)))
        if k == 200:
            assert est.estimate().healthy       # 0.8 s: still fine
    assert not est.estimate().healthy


def test_propagate_leaves_the_covariance_and_fusion_to_settle_and_together_they_predict():
    # GIVEN two filters initialised alike at rest, and a GPS fix and a baro sample more
    # queued in each
    a, b = Ekf(CFG, G), Ekf(CFG, G)
    t = at_rest(a, 1.5)
    assert at_rest(b, 1.5) == t and a.initialised
    for est in (a, b):
        est.update_gps(GpsFix(t - 0.004, LAT0, LON0, ALT0, (0.0, 0.0, 0.0), 0.01, 0.01, 3, 10))
        est.update_baro(BaroSample(t - 0.004, ALT0, 955.0))
    imu = [ImuSample(t + k / 250, (0.0, 0.0, G), (0.0, 0.0, 0.0)) for k in range(3)]
    queued, P0 = len(b._queue), b.P.copy()
    # WHEN one filter predicts and the other only propagates
    a.predict(imu[0])
    b.propagate(imu[0])
    # THEN the propagated one has moved its nominal state on, its covariance and queue
    # untouched (the control flies on it; a fusion's correction comes after the command)
    assert b.estimate().time_s == a.estimate().time_s
    assert np.array_equal(b.P, P0) and len(b._queue) == queued
    assert len(a._queue) == queued - 1 and not np.array_equal(a.P, P0)
    # AND once settled it is the predicted one, bit for bit
    b.settle()
    assert np.array_equal(a.P, b.P) and a.nominal() == b.nominal()
    # AND a propagation not settled is settled by the next (a backlog of frames)
    a.predict(imu[1])
    a.predict(imu[2])
    b.propagate(imu[1])
    b.propagate(imu[2])
    b.settle()
    assert np.array_equal(a.P, b.P) and a.nominal() == b.nominal()
    assert len(b._queue) == queued - 3


def _filter_in_motion():
    est = Ekf(CFG, 9.81)
    est.origin = (LAT0, LON0, ALT0)
    est._time_s = 0.0
    est._q = euler_to_quat(0.2, -0.1, 0.8)
    est._p, est._v = [3.0, 4.0, 5.0], [1.0, -2.0, 0.5]
    est._bg, est._ba = [0.01, -0.02, 0.005], [0.1, -0.2, 0.05]
    est._last_imu = ImuSample(0.0, (0.5, -0.3, 9.9), (0.3, -0.2, 0.4))
    est._record()
    return est


def test_error_propagation_matrix_matches_the_nonlinear_prediction():
    # GIVEN a moving, rotating filter and one IMU step, WHEN each error state is nudged
    # by 1e-6 before the step, THEN the nudge after it is the matching column of F.
    imu = ImuSample(0.004, (0.6, -0.2, 9.7), (0.35, -0.25, 0.3))
    base = _filter_in_motion()
    base.predict(imu)
    dt = imu.time_s   # the filter stood at t = 0
    F = np.empty((N_STATES, N_STATES))   # the transition that prediction used
    error_transition(F, base._last_rotation, base._last_force, base._last_rate, dt,
                     base._decay(dt))
    s0 = base.nominal()
    eps = 1e-6
    for j in range(15):
        est = _filter_in_motion()
        est._dx = np.zeros(N_STATES)
        est._dx[j] = eps
        est._inject()
        est.predict(imu)
        s = est.nominal()
        column = np.concatenate((
            np.subtract(s.position_m, s0.position_m), np.subtract(s.velocity_m_s, s0.velocity_m_s),
            attitude_error(s0.quaternion, s.quaternion),
            np.subtract(s.gyro_bias_rad_s, s0.gyro_bias_rad_s),
            np.subtract(s.accel_bias_m_s2, s0.accel_bias_m_s2))) / eps
        # first order in dt: the dt^2 terms (7.8e-5 for g) are left out of F
        assert column == pytest.approx(F[:15, j], abs=2e-4), f"column {j}"


def test_heading_row_is_the_derivative_of_the_field_bearing():
    # The magnetometer's bearing in the world, for the site's field seen at attitude q,
    # moves with a body rotation theta as the fused row h says.
    est = Ekf(CFG, G)
    q = euler_to_quat(0.1, -0.2, 0.7)
    dec, dip = math.radians(CFG.mag_declination_deg), math.radians(CFG.mag_inclination_deg)
    north = math.pi / 2 - dec
    world = np.array((math.cos(dip) * math.cos(north), math.cos(dip) * math.sin(north),
                      -math.sin(dip)))
    body = np.array(quat_to_rotation(q)).T @ world

    def bearing(q_est):
        m = np.array(quat_to_rotation(q_est)) @ body
        return math.atan2(m[1], m[0])

    h = np.asarray(est._mag_bearing_row) @ np.array(quat_to_rotation(q))
    eps = 1e-6
    numeric = [(bearing(quat_integrate(q, tuple(eps * np.eye(3)[j]), 1.0)) - bearing(q)) / eps
               for j in range(3)]
    assert h == pytest.approx(numeric, abs=1e-5)


def _cruise(est, seconds, speed_east_m_s, delay_s):
    """Constant velocity east with exact IMU, fixes `delay_s` old (10 Hz)."""
    for k in range(round(seconds * 250)):
        t = k / 250
        est.predict(ImuSample(t, (0.0, 0.0, G), (0.0, 0.0, 0.0)))
        if k % 25 == 0:
            east = speed_east_m_s * max(0.0, t - delay_s)
            lat, lon, alt = pymap3d.enu2geodetic(east, 0.0, 0.0, LAT0, LON0, ALT0)
            est.update_gps(GpsFix(t, float(lat), float(lon), float(alt),
                                  (speed_east_m_s, 0.0, 0.0), 0.01, 0.01, 3, 10))
        if k % 5 == 0:
            est.update_baro(BaroSample(t, ALT0, 955.0))
            est.update_mag(MagSample(
                t, still_samples.field_body(0.0, 0.0, 0.0, CFG.mag_declination_deg)))
    return speed_east_m_s * (seconds - 1 / 250)


@pytest.mark.parametrize("compensated", [True, False])
def test_gps_latency_is_compensated_by_the_state_buffer(compensated):
    # GIVEN fixes 0.1 s old while cruising east at 2 m/s
    cfg = CFG if compensated else replace(CFG, gps_delay_s=0.0)
    est = Ekf(cfg, G)
    true_east = _cruise(est, 8.0, 2.0, delay_s=0.1)
    origin_east = pymap3d.geodetic2enu(*est.origin, LAT0, LON0, ALT0)[0]
    lag = true_east - origin_east - est.estimate().position_m[0]
    # THEN the compensated filter is where the vehicle is; the uncompensated one trails
    # by speed x delay = 0.2 m
    if compensated:
        assert abs(lag) < 0.002
    else:
        assert lag == pytest.approx(0.2, abs=0.005)


def test_a_backlog_of_measurements_is_fused_one_group_per_cycle():
    est = Ekf(CFG, G)
    t = at_rest(est, 1.0)
    for k in range(10):                     # drain what at_rest queued
        t += 0.004
        est.predict(ImuSample(t, (0.0, 0.0, G), (0.0, 0.0, 0.0)))
    before = sum(s.accepted for s in est.stats.values())
    fix = GpsFix(t, LAT0, LON0, ALT0, (0.0, 0.0, 0.0), 0.01, 0.01, 3, 10)
    est.update_gps(fix)                     # two groups: position, velocity
    est.update_baro(BaroSample(t, ALT0, 955.0))
    # THEN the next cycle fuses the GPS position (horizontal and vertical groups), the
    # one after the velocity, the third the barometer
    for k, fused in enumerate((2, 3, 4)):
        est.predict(ImuSample(t + 0.004 * (k + 1), (0.0, 0.0, G), (0.0, 0.0, 0.0)))
        assert sum(s.accepted for s in est.stats.values()) == before + fused


# ------------------------------------------------------------------ the simulator's sensors
_true_local_position = consistency.true_local_position


def test_biases_converge_while_resting_on_the_ground():
    # GIVEN the gps profile's IMU (turn-on bias 0.5 deg/s, 20 mg), 60 s on the ground
    _, est, sim = fly_with_sensors("gps", seed=3, ground_s=1e9, duration_s=60.0)
    n = est.nominal()
    accel_bias, gyro_bias = true_imu_bias_flu(sim)
    sigma = np.sqrt(np.diag(est.P))
    gyro_error = np.abs(np.asarray(n.gyro_bias_rad_s) - gyro_bias)
    # THEN the gyro bias is known to a small part of its turn-on spread (0.0087 rad/s),
    # within the filter's own 3 sigma, and so is the vertical accelerometer bias
    assert np.all(gyro_error < 0.1 * CFG.gyro_bias_init_rad_s), gyro_error
    assert np.all(gyro_error < 3.0 * sigma[9:12])
    assert np.all(sigma[9:12] < 0.1 * CFG.gyro_bias_init_rad_s)
    assert abs(n.accel_bias_m_s2[2] - accel_bias[2]) < 0.02 < 0.1 * CFG.accel_bias_init_m_s2
    # while the horizontal accelerometer bias cannot be told from a tilt at rest: its
    # sigma stays near the prior (and the error inside it)
    assert np.all(sigma[12:14] > 0.5 * CFG.accel_bias_init_m_s2)
    assert np.all(np.abs(np.asarray(n.accel_bias_m_s2[:2]) - accel_bias[:2]) < 3 * sigma[12:14])


# 12 runs: with 8 the epoch test could not see the over-confidence of the filter before
# issue 9 (its 15-state NEES left the band at 7 of 46 epochs with 12 runs).
MONTE_CARLO_RUNS = 12
NEES_BLOCKS = consistency.NEES_BLOCKS


@pytest.fixture(scope="module")
def monte_carlo():
    """experiments.ekf_consistency's runs: {"nees": {block: [run, epoch]}, "stats": [...]}."""
    return consistency.monte_carlo(MONTE_CARLO_RUNS)


@pytest.mark.parametrize("block", NEES_BLOCKS)
def test_nees_of_each_epoch_is_inside_its_band_but_for_chance_misses(monte_carlo, block):
    # Each epoch's run-average against the 99 % band of one epoch's run-average
    # (chi2(dof N) / N); a consistent filter misses 1 % of epochs (experiments/ekf_consistency.py).
    nees = monte_carlo["nees"][block]
    dof = NEES_BLOCKS[block].stop - NEES_BLOCKS[block].start
    misses = consistency.epoch_misses(nees, dof)
    assert misses <= consistency.allowed_misses(nees.shape[1]), (
        misses, consistency.epoch_band(dof, nees.shape[0]), nees.mean(axis=0).round(1))


@pytest.mark.parametrize("block", NEES_BLOCKS)
def test_nees_averaged_over_runs_and_epochs_is_inside_its_band(monte_carlo, block):
    # The grand mean of N K correlated values against the band of n_eff = N K / tau
    # independent ones (tau: the NEES series' integrated autocorrelation time).
    nees = monte_carlo["nees"][block]
    dof = NEES_BLOCKS[block].stop - NEES_BLOCKS[block].start
    lo, hi, n_eff = consistency.mean_band(nees, dof)
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi, n_eff)


#: (gate [sigma], rows) of each fused group, as the EKF gates them
NIS_GROUPS = {"gps_hpos": (CFG.gps_gate_sigma, 2), "gps_vpos": (CFG.gps_gate_sigma, 1),
              "gps_vel": (CFG.gps_gate_sigma, 3), "baro": (CFG.baro_gate_sigma, 1),
              "mag": (CFG.mag_gate_sigma, 1)}


@pytest.mark.parametrize("group", NIS_GROUPS)
def test_average_nis_is_inside_its_band(monte_carlo, group):
    # Every accepted fusion of the group in every run. A consistent filter's innovations
    # are white, so the summed NIS of n fusions is a sum of n independent values: for a
    # scalar group, each chi2(1) truncated by its gate (the 3-sigma heading gate makes the
    # mean 0.973, not 1); for the multi-row GPS groups chi2(rows), whose 5-sigma gate
    # cuts off 6e-7 of it per row (left out). 99 % band, normal approximation.
    mean, lo, hi, n = consistency.nis_band(monte_carlo["stats"], group, *NIS_GROUPS[group])
    assert n > 100 and lo < mean < hi, (mean, lo, hi)


def test_the_heading_gate_refuses_what_chance_explains(monte_carlo):
    # A 3-sigma gate refuses 0.27 % of a consistent filter's headings; with no outliers
    # in the simulated field, the count stays below the binomial 99.9 % quantile.
    gate = CFG.mag_gate_sigma
    rejected = sum(s["mag"].rejected for s in monte_carlo["stats"])
    tried = rejected + sum(s["mag"].accepted for s in monte_carlo["stats"])
    assert rejected <= binom.ppf(0.999, tried, 1.0 - chi2.cdf(gate * gate, 1)), (rejected, tried)


def _glitch(start_s, length_s, north_m=20.0):
    dlat = north_m / 111_200.0

    def fix_filter(fix):
        if start_s <= fix.time_s < start_s + length_s:
            return replace(fix, lat_deg=fix.lat_deg + dlat)
        return fix
    return fix_filter


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_one_second_gps_glitch_is_rejected_and_the_estimate_stays_in_its_bound(seed):
    # GIVEN the gps profile hovering then flying, WHEN every fix jumps 20 m north for 1 s
    worst = []

    def observer(t, sim, est):
        if est.initialised and t >= 10.0:
            err = est.nominal().position_m[1] - _true_local_position(sim, est)[1]
            worst.append(abs(err) / math.sqrt(est.P[1, 1]))

    _, est, _ = fly_with_sensors("gps", seed=seed, duration_s=25.0, control_on_truth=True,
                                 observer=observer, gps_filter=_glitch(15.0, 1.0))
    # THEN exactly the 10 glitched fixes are refused, nothing is reset, and the north
    # error stays inside 3 sigma throughout
    assert est.stats["gps_hpos"].rejected == 10
    assert est.gps_resets == 0
    assert max(worst) < 3.0
    assert est.estimate().healthy


def test_the_status_says_a_glitch_is_refused_while_it_lasts():
    # GIVEN the gps profile, every fix 20 m north from 15 s to 16 s (as above)
    seen = {}

    def observer(t, sim, est):
        seen[round(t, 3)] = est.status()

    fly_with_sensors("gps", seed=1, duration_s=20.0, control_on_truth=True,
                     observer=observer, gps_filter=_glitch(15.0, 1.0))
    during = [s for t, s in seen.items() if 15.25 <= t < 16.0]
    after = [s for t, s in seen.items() if t >= 17.0]
    # THEN (ESTIMATOR_STATUS's content) while the glitched fixes come the newest one is
    # refused: its horizontal test ratio above 1, GPS_GLITCH, and the solution still
    # valid (the IMU carries it); once they are good again, nothing is refused
    assert during and all(s.gps_refused and s.pos_horiz_ratio > 1.0 and s.horizontal
                          for s in during)
    assert after and not any(s.gps_refused for s in after)
    assert all(s.attitude and s.vertical and s.horizontal and s.pos_horiz_ratio <= 1.0
               and 0.0 < s.pos_horiz_accuracy_m < 5.0 for s in after)


def test_the_status_says_so_when_the_filter_is_told_the_wrong_sensors():
    # GIVEN the rtk receiver, and the EKF flown once with its own tuning (estimator.toml's
    # defaults) and once with the perfect sensors' (it then trusts the fixes far more than they deserve: the README's
    # mis-tuning, 359 of 807 fixes refused on the circle)
    from autopilot.estimation.select import load_estimator_config
    refused = {}
    for tuning in (None, "perfect"):
        statuses = []
        fly_with_sensors("rtk", seed=0, duration_s=30.0, control_on_truth=True,
                         estimator=load_estimator_config(tuning=tuning),
                         observer=lambda t, sim, est: statuses.append(est.status()))
        ready = statuses[round(10.0 / 0.004):]     # from 10 s on (a status every frame)
        refused[tuning] = sum(s.gps_refused for s in ready) / len(ready)
    # THEN told the right sensors its newest fix is refused almost never, and told the
    # wrong ones much of the time: what a ground station shows its user as GPS_GLITCH
    # (measured, the flights deterministic: 0.0 and 0.255 of the frames from 10 s on)
    assert refused[None] < 0.02
    assert refused["perfect"] > 0.2


@pytest.mark.parametrize("profile, seed", [("gps", 1), ("gps", 2), ("rtk", 1)])
def test_a_lasting_gps_jump_is_taken_after_the_reset_timeout(profile, seed):
    # GIVEN a jump that does not end, THEN after gps_reset_timeout_s of refusals the
    # filter resets to the GPS once, and is healthy again on the new position.
    _, est, _ = fly_with_sensors(profile, seed=seed, duration_s=25.0, control_on_truth=True,
                                 gps_filter=_glitch(12.0, 1e9))
    assert est.gps_resets == 1
    # refused from the first jumped fix to the one 5 s later (10 Hz): 51, then taken, and
    # the next ones too: the reset keeps the motion since the fix's time (the rtk
    # receiver's 2 cm gate refused the fixes after a reset that set the state to the
    # fix itself, 0.1 s behind the vehicle, and reset again 5 s later)
    assert est.stats["gps_hpos"].rejected == round(CFG.gps_reset_timeout_s * 10) + 1
    assert est.estimate().healthy
    assert est.nominal().position_m[1] > 15.0


def test_a_reset_tells_how_far_the_estimate_jumped():
    # GIVEN a filter at rest, WHEN the fixes jump 20 m north and stay
    est = Ekf(CFG, G)
    t = at_rest(est, 20.0)
    assert est.take_reset_shift() is None
    at_rest(est, 6.0, t0=t, fix=(LAT0 + 20.0 / 111_200.0, LON0, ALT0))
    # THEN after the reset the flight core can take the jump (PX4's reset deltas), once
    east, north, up = est.take_reset_shift()
    assert est.gps_resets == 1
    assert north == pytest.approx(20.0, abs=0.05) and abs(east) < 0.05 and up == 0.0
    assert est.take_reset_shift() is None


def _still(est, t0, seconds, gps_alt_m=ALT0, imu_force=(0.0, 0.0, G)):
    """`seconds` of samples at 250 Hz of a vehicle still at the origin, but for what the
    IMU reads (`imu_force`, body FLU) and the GPS's altitude; the baro reads ALT0."""
    n = round(seconds * 250)
    for k in range(n):
        t = t0 + k / 250
        est.predict(ImuSample(t, imu_force, (0.0, 0.0, 0.0)))
        if k % 25 == 0:
            est.update_gps(GpsFix(t, LAT0, LON0, gps_alt_m, (0.0, 0.0, 0.0), 0.01, 0.01, 3, 10))
        if k % 5 == 0:
            est.update_baro(BaroSample(t, ALT0, 955.0))
    return t0 + n / 250


def test_an_impact_the_imu_did_not_feel_is_reset_to_the_gps_height():
    # GIVEN a filter at rest for 20 s, WHEN the accelerometer reads free fall for 0.5 s
    # while GPS and barometer say the vehicle did not move (what an impact the IMU
    # missed looks like: it felt the fall and not the stop)
    est = Ekf(CFG, G)
    t = at_rest(est, 20.0)
    t = _still(est, t, 0.5, imu_force=(0.0, 0.0, 0.0))
    t = at_rest(est, 3.0, t0=t)
    # THEN both height sources are refused (the filter is sure it falls at 4.9 m/s)...
    assert est.height_resets == 0 and est.stats["gps_vpos"].rejected >= 25
    assert est.estimate().velocity_m_s[2] < -4.0
    t = at_rest(est, 3.0, t0=t)
    # ... until gps_reset_timeout_s (5 s) of refusals, and then the filter takes the GPS
    # height and climb rate, and the barometer agrees again
    assert est.height_resets == 1
    baro_rejected = est.stats["baro"].rejected
    at_rest(est, 2.0, t0=t)
    e = est.estimate()
    assert abs(e.position_m[2]) < 0.05 and abs(e.velocity_m_s[2]) < 0.05 and e.healthy
    assert est.stats["baro"].rejected == baro_rejected


def test_a_lasting_gps_height_jump_is_not_taken_while_the_barometer_holds():
    # GIVEN a filter at rest, WHEN the GPS altitude jumps 20 m up and stays (a vertical
    # glitch) while the barometer does not move
    est = Ekf(CFG, G)
    t = at_rest(est, 20.0)
    _still(est, t, 15.0, gps_alt_m=ALT0 + 20.0)
    # THEN the GPS height is refused throughout, nothing is reset (taking it would put
    # the vehicle 20 m lower than it believes: into the ground), and the height stays
    # where the barometer says
    assert est.stats["gps_vpos"].rejected >= 140 and est.height_resets == 0
    assert abs(est.estimate().position_m[2]) < 0.1


def test_the_same_seed_gives_the_same_estimates():
    a = fly_with_sensors("gps", seed=5, duration_s=12.0)[0]
    b = fly_with_sensors("gps", seed=5, duration_s=12.0)[0]
    c = fly_with_sensors("gps", seed=6, duration_s=12.0)[0]
    assert np.array_equal(a.est_position_m, b.est_position_m)
    assert np.array_equal(a.est_quaternion, b.est_quaternion)
    assert not np.array_equal(a.est_position_m, c.est_position_m)
