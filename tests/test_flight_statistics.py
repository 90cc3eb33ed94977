"""The README's circle figures over seeds ("The circle flown over MAVLink"), in-process.

`experiments.seed_sweep` flies `experiments.sensor_flight.fly_with_sensors(profile, seed)`
(sensors, EKF, LQR, mixer, motors; no sockets; 2 laps, lap 2 on scored) for each seed.
The module fixture flies every flight the tests need once, over 2 worker processes.
"""
import json
import math

import pytest
from scipy.stats import t as student_t

from experiments.seed_sweep import (PAPER_CLAIM_M, distribution, pinned, stated_accuracy_m,
                                    sweep, sweep_jobs)

# ---------------------------------------------------------------- pinned figures
# Everything this file pins, as `python -m experiments.seed_sweep` prints it (its
# PINNED_* lines, 4 significant digits): to re-pin, run the command above each table and
# paste its output over it. The flights are deterministic per seed, so here they repeat
# to the last digit; rel 1e-3 leaves room for the 4-digit rounding (<= 5e-4). It does not
# leave room for a change of rounding anywhere in the loop: the closed-loop flight
# amplifies it (the EKF's compiled kernels, same arithmetic in another order, moved the
# figures by up to 0.6 %), so a machine with another BLAS may have to re-pin too.
REL = 1e-3

# python -m experiments.seed_sweep --sensors rtk --seeds 0-11
PINNED_RTK = {'seeds': [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11],
 'tracking_xyz_m': [0.03936, 0.06549, 0.04041, 0.02895, 0.02274, 0.04436, 0.03882, 0.02701,
                    0.03382, 0.03269, 0.05595, 0.03823],
 'tracking_xyz': {'mean': 0.03899,
                  'std': 0.01205,
                  'upper95': 0.04523,
                  'p95': 0.06024,
                  'max': 0.06549,
                  'below_5cm': 10},
 'tracking_mean_m': {'x': 0.02077, 'y': 0.02077, 'z': 0.02346, 'xyz': 0.03899},
 'estimator_mean_m': {'x': 0.01863, 'y': 0.01706, 'z': 0.02218, 'xyz': 0.03524},
 'estimator_upper95_m': {'x': 0.02301, 'y': 0.01988, 'z': 0.0283, 'xyz': 0.04087},
 'estimator_rms_m': {'x': 0.02031, 'y': 0.01783, 'z': 0.0249, 'xyz': 0.03675},
 'estimator_rms_upper95_m': {'x': 0.02414, 'y': 0.02045, 'z': 0.03123, 'xyz': 0.04254},
 'estimator_max_m': {'x': 0.03207, 'y': 0.02642, 'z': 0.04916, 'xyz': 0.06134},
 'seeds_over_stated_accuracy': {'x': 6, 'y': 2, 'z': 3},
 'saturated_mean': 0.009521}

# python -m experiments.seed_sweep --sensors gps --seeds 0-5
# (6 seeds, not 12, to keep the suite's time down: each flight costs ~14 s of a core)
PINNED_GPS = {'seeds': [0, 1, 2, 3, 4, 5],
 'tracking_xyz_m': [0.5915, 1.885, 0.3922, 0.3382, 0.4103, 0.902],
 'tracking_xyz': {'mean': 0.7533,
                  'std': 0.5917,
                  'upper95': 1.24,
                  'p95': 1.64,
                  'max': 1.885,
                  'below_5cm': 0},
 'tracking_mean_m': {'x': 0.446, 'y': 0.3474, 'z': 0.4172, 'xyz': 0.7533},
 'estimator_mean_m': {'x': 0.4089, 'y': 0.318, 'z': 0.4327, 'xyz': 0.7235},
 'estimator_upper95_m': {'x': 0.5855, 'y': 0.4766, 'z': 0.9018, 'xyz': 1.194},
 'estimator_rms_m': {'x': 0.4535, 'y': 0.3635, 'z': 0.6769, 'xyz': 0.8922},
 'estimator_rms_upper95_m': {'x': 0.5879, 'y': 0.5035, 'z': 1.139, 'xyz': 1.354},
 'estimator_max_m': {'x': 0.6447, 'y': 0.6112, 'z': 1.593, 'xyz': 1.824},
 'seeds_over_stated_accuracy': {'x': 2, 'y': 1, 'z': 1},
 'saturated_mean': 0.02413}

# python -m experiments.seed_sweep --sensors perfect --seeds 0
# (no noise: the seed changes nothing, one flight is the whole distribution; the EKF
# flies estimator.toml's [tuning.perfect], as fly_circle --spawn --sensors perfect does)
PINNED_PERFECT = {'seeds': [0],
 'tracking_xyz_m': [0.0007354],
 'tracking_xyz': {'mean': 0.0007354,
                  'std': None,
                  'upper95': None,
                  'p95': 0.0007354,
                  'max': 0.0007354,
                  'below_5cm': 1},
 'tracking_mean_m': {'x': 0.0004003, 'y': 0.0006153, 'z': 4.41e-05, 'xyz': 0.0007354},
 'estimator_mean_m': {'x': 0.0006241, 'y': 0.001915, 'z': 0.0002239, 'xyz': 0.002027},
 'estimator_upper95_m': {'x': None, 'y': None, 'z': None, 'xyz': None},
 'estimator_rms_m': {'x': 0.0006241, 'y': 0.001915, 'z': 0.0002239, 'xyz': 0.002027},
 'estimator_rms_upper95_m': {'x': None, 'y': None, 'z': None, 'xyz': None},
 'estimator_max_m': {'x': 0.0006241, 'y': 0.001915, 'z': 0.0002239, 'xyz': 0.002027},
 'seeds_over_stated_accuracy': {'x': 0, 'y': 0, 'z': 0},
 'saturated_mean': 0.0}

WORKERS = 2   # the development machine's cores


@pytest.fixture(scope="module")
def flights():
    """{profile: [fly_one result per seed]}: every pinned flight, flown once in one pool."""
    tables = {"rtk": PINNED_RTK, "gps": PINNED_GPS, "perfect": PINNED_PERFECT}
    jobs = [(p, s) for p, table in tables.items() for s in table["seeds"]]
    results = sweep_jobs(jobs, WORKERS)
    return {p: [r for r in results if r["profile"] == p] for p in tables}


def _flat(d, prefix=""):
    """{'a': {'b': 1}, 'c': [2, 3]} -> {'a.b': 1, 'c[0]': 2, 'c[1]': 3}"""
    if isinstance(d, dict):
        return {k: v for key, sub in d.items() for k, v in _flat(sub, f"{prefix}.{key}").items()}
    if isinstance(d, list):
        return {k: v for i, sub in enumerate(d) for k, v in _flat(sub, f"{prefix}[{i}]").items()}
    return {prefix: d}


def _assert_pinned(measured: dict, table: dict) -> None:
    got, want = _flat(measured), _flat(table)
    assert got.keys() == want.keys()
    off = {k: (got[k], w) for k, w in want.items()
           if (got[k] is None) != (w is None)
           or (w is not None and got[k] != pytest.approx(w, rel=REL))}
    assert not off, f"moved (measured, pinned): {off}"


# ---------------------------------------------------------------- the statistics themselves

def test_distribution_against_a_hand_calculation():
    # GIVEN five values 1..5
    d = distribution([1.0, 2.0, 3.0, 4.0, 5.0], threshold=3.5)
    # THEN mean 3, sample std sqrt(2.5), and the one-sided 95 % bound uses Student's
    # t(0.95, 4 dof) = 2.132 (the printed table's value): 3 + 2.132 * 1.5811 / sqrt(5)
    assert d["n"] == 5 and d["mean"] == pytest.approx(3.0)
    assert d["std"] == pytest.approx(math.sqrt(2.5))
    assert d["upper95"] == pytest.approx(3.0 + 2.132 * math.sqrt(2.5) / math.sqrt(5), rel=1e-4)
    # AND p95 interpolates between the 4th and 5th sorted values (rank 0.95 * 4 = 3.8)
    assert d["p95"] == pytest.approx(4.8)
    assert (d["min"], d["max"], d["below"]) == (1.0, 5.0, 3)
    # AND the quadratic mean is sqrt((1 + 4 + 9 + 16 + 25) / 5) = sqrt(11)
    assert d["rms"] == pytest.approx(math.sqrt(11.0))
    # AND its bound is the t bound on the squares' mean (11, std sqrt(93.5)), square-rooted
    assert d["rms_upper95"] == pytest.approx(
        math.sqrt(11.0 + 2.132 * math.sqrt(93.5) / math.sqrt(5)), rel=1e-4)


def test_the_t_quantile_is_the_tabulated_one_for_twelve_seeds():
    # The 12-seed bound's factor: t(0.95, 11 dof) = 1.796 (printed tables), not 1.645 (z)
    assert student_t.ppf(0.95, 11) == pytest.approx(1.796, abs=5e-4)


def test_results_do_not_depend_on_the_worker_count():
    # GIVEN two rtk seeds, flown 10 s (5 s on the ground, the takeoff) to keep it cheap
    # WHEN flown in this process (1 worker) and over 2 worker processes
    one = sweep("rtk", [0, 1], workers=1, duration_s=10.0)
    two = sweep("rtk", [0, 1], workers=2, duration_s=10.0)
    # THEN every figure is the same to the last bit (json: NaN tracking, no lap 2, compares)
    assert json.dumps(one) == json.dumps(two)
    # AND the two seeds did fly differently (the seed reaches the sensors)
    assert one[0]["estimator_rms_m"] != one[1]["estimator_rms_m"]


# ---------------------------------------------------------------- rtk: the paper's 0.05 m

def test_rtk_distribution_is_the_pinned_one(flights):
    # GIVEN 12 rtk flights, seeds 0..11, lap 2 scored
    # THEN every figure the README quotes is the one measured
    _assert_pinned(pinned(flights["rtk"]), PINNED_RTK)


def test_rtk_mean_lap2_rms_is_below_the_papers_5cm_with_95_percent_confidence(flights):
    # GIVEN the lap-2 xyz RMS of 12 rtk flights
    d = distribution([r["tracking_rms_m"]["xyz"] for r in flights["rtk"]])
    # THEN the README's claim: the one-sided 95 % upper bound on the mean is below 5 cm
    # (measured 4.52 cm: 10 % headroom)
    assert d["upper95"] < PAPER_CLAIM_M
    # AND its caveat: not every flight is (10 of 12 under 5 cm, the worst 6.5 cm: pinned)
    assert d["max"] > PAPER_CLAIM_M


# ---------------------------------------------------------------- gps: the estimator

def test_gps_distribution_is_the_pinned_one(flights):
    # GIVEN 6 gps flights, seeds 0..5; THEN every figure the README quotes is the one measured
    _assert_pinned(pinned(flights["gps"]), PINNED_GPS)


def test_gps_receivers_stated_accuracy_is_the_readmes():
    # sensors.toml gps: hypot(0.3, 0.5) = 0.583 m per horizontal axis, hypot(0.5, 0.8) =
    # 0.943 m vertical; this is what HIL_GPS eph / epv carry
    acc = stated_accuracy_m("gps")
    assert (acc["x"], acc["y"], acc["z"]) == pytest.approx(
        (math.hypot(0.3, 0.5), math.hypot(0.3, 0.5), math.hypot(0.5, 0.8)))


def test_gps_estimator_error_is_below_the_receivers_stated_accuracy_on_average(flights):
    # GIVEN the estimator's RMS error per axis in 6 gps flights
    acc = stated_accuracy_m("gps")
    for axis in ("x", "y", "z"):
        d = distribution([r["estimator_rms_m"][axis] for r in flights["gps"]])
        # THEN the README's claim: the pooled RMS (the error's 1 sigma over the seeds) is
        # below the receiver's stated 1 sigma on each axis, and so is the mean (measured
        # pooled 0.454 / 0.363 / 0.677 m against 0.583 / 0.583 / 0.943 m)
        assert d["rms"] < acc[axis], axis
        assert d["mean"] < acc[axis], axis
    # AND its caveat: single flights are not (2, 1, 1 of 6 over it on x, y, z: pinned)
    for axis in ("x", "y", "z"):
        assert max(r["estimator_rms_m"][axis] for r in flights["gps"]) > acc[axis], axis


# ---------------------------------------------------------------- perfect

def test_perfect_lap2_is_pinned_and_inside_a_millimetre(flights):
    # GIVEN the perfect-sensor flight (EKF in the loop, told its sensors: [tuning.perfect])
    (flight,) = flights["perfect"]
    _assert_pinned(pinned([flight]), PINNED_PERFECT)
    # THEN issue 12's target, 1 mm steady RMS, is met (0.735 mm; armed after 2.5-8 s on
    # the ground instead of 5 s, 8 flights, the same flight gives 0.72-0.95 mm: what is
    # left is HIL_GPS's 1e-7 deg steps averaged, and where they fall moves with the timing)
    assert flight["tracking_rms_m"]["xyz"] < 1e-3
    # AND the README's "more than 50x" margin on the paper's 0.05 m (68x)
    assert PAPER_CLAIM_M / flight["tracking_rms_m"]["xyz"] > 50.0
    # AND no control cycle saturates
    assert flight["saturated_fraction"] == 0.0
