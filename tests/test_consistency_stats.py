"""experiments/ekf_consistency.py, the statistics of the EKF's consistency tests, on data whose
answer is known: independent chi-square draws, and correlated ones."""
import numpy as np
import pytest
from scipy.stats import chi2

from experiments import ekf_consistency as consistency


def test_truncated_chi2_moments_match_sampling_and_the_untruncated_limit():
    # GIVEN chi2(1) draws kept below 3^2 (the heading gate)
    x = np.random.default_rng(0).chisquare(1, 2_000_000)
    kept = x[x <= 9.0]
    mean, var = consistency.truncated_chi2_moments(1, 3.0)
    # THEN the closed form is the sample's (0.973, the figure) and a wide gate
    # is the plain chi2(1)
    assert mean == pytest.approx(0.9733, abs=1e-4)
    assert mean == pytest.approx(kept.mean(), abs=3e-3)
    assert var == pytest.approx(kept.var(), rel=0.01)
    assert consistency.truncated_chi2_moments(1, 8.0) == pytest.approx((1.0, 2.0), abs=1e-9)


def test_independent_epochs_are_worth_their_count():
    # GIVEN 8 runs x 46 epochs of independent chi2(3) NEES
    nees = np.random.default_rng(1).chisquare(3, (8, 46))
    lo, hi, n_eff = consistency.mean_band(nees, 3)
    # THEN tau is ~1 (n_eff ~ all 368) and the band is chi2(3 n) / n
    assert 250 < n_eff <= 368
    assert lo < 3.0 < hi and hi - lo < 2 * 2.576 * np.sqrt(6 / 250)


def test_correlated_epochs_are_worth_fewer_and_the_band_widens():
    # GIVEN NEES that keeps its value over 5 epochs (each draw repeated 5 times)
    draws = np.random.default_rng(2).chisquare(3, (8, 10))
    nees = np.repeat(draws, 5, axis=1)
    lo, hi, n_eff = consistency.mean_band(nees, 3)
    # THEN n_eff is about the 80 independent draws (tau = 1 + 2 (0.8+0.6+0.4+0.2) = 5)
    assert 50 < n_eff < 130
    lo_iid, hi_iid = chi2.ppf([0.005, 0.995], 3 * 400) / 400
    assert hi - lo > 1.8 * (hi_iid - lo_iid)


def test_epoch_misses_count_a_biased_filter_and_not_a_consistent_one():
    rng = np.random.default_rng(3)
    consistent = rng.chisquare(3, (8, 46))
    overconfident = 1.6 * rng.chisquare(3, (8, 46))     # errors 1.26x what P says
    allowed = consistency.allowed_misses(46)
    assert allowed == 4      # binomial(46, 1 %) exceeds 3 with probability 0.12 %, 4 with 0.01 %
    assert consistency.epoch_misses(consistent, 3) <= allowed
    assert consistency.epoch_misses(overconfident, 3) > allowed
