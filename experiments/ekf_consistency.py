# ekf_consistency.py - Monte Carlo consistency of the EKF: NEES per state block, NIS per group
"""Fly the `gps` profile over seeds in-process (the LQR on the true state, so every seed
flies the same path: 5 s on the ground, the takeoff, the line to the circle), and compare
the EKF's errors with its own covariance: the figures of the README and the statistics
behind tests/test_ekf.py (Bar-Shalom, Li and Kirubarajan, "Estimation with Applications
to Tracking and Navigation", 2001, 5.4.2).

    python -m experiments.ekf_consistency --runs 12

NEES samples come as an array ``nees[run, epoch]`` of one state block of `dof` states.
Two questions, two statistics:

- *At each epoch*, is the N-run average inside the 99 % band of chi2(dof N) / N? A
  consistent filter misses it at 1 % of epochs; epochs are correlated, so misses come in
  clusters, and the count allowed is the binomial 99.9 % quantile (a looser bound than
  the binomial's own spread, which is what correlation needs).
- *Over the whole run*, is the grand mean inside the band of its own distribution? The
  K epochs of a run are not independent (an attitude error lives for seconds), so the
  grand mean of N K values is worth ``n_eff = N K / tau`` independent ones, with tau the
  integrated autocorrelation time of the NEES series (pooled over the runs, summed up to
  the first non-positive lag: Geyer's initial positive sequence). The band is then
  chi2(dof n_eff) / n_eff. Using all N K values as if independent (the old test) gives a
  band ~tau times too narrow in variance; using one epoch's band (the test before it)
  one ~K/tau times too wide.
"""
from __future__ import annotations

import argparse
import math
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pymap3d
from scipy.stats import binom, chi2

from experiments.sensor_flight import fly_with_sensors, true_imu_bias_flu

__all__ = ["NEES_BLOCKS", "attitude_error", "true_local_position", "nees_run", "monte_carlo",
           "epoch_band", "epoch_misses", "allowed_misses", "integrated_autocorrelation",
           "mean_band", "truncated_chi2_moments", "nis_band"]

#: error-state blocks whose NEES is checked: name -> slice of the 15 core states
NEES_BLOCKS = {"all 15": slice(0, 15), "position": slice(0, 3), "velocity": slice(3, 6),
               "attitude": slice(6, 9), "gyro bias": slice(9, 12), "accel bias": slice(12, 15)}
FLIGHT_S = 25.0         # each run: 5 s on the ground, takeoff, the line to the circle
SAMPLE_EVERY = 125      # frames (0.5 s); from 2 s on: 46 epochs


def attitude_error(q_est, q_true):
    """Body rotation vector theta with q_true = q_est (x) exp(theta) [rad]."""
    w0, x0, y0, z0 = q_est
    a, b, c, d = w0, -x0, -y0, -z0
    e, f, g, h = q_true
    w = a * e - b * f - c * g - d * h
    v = np.array((a * f + b * e + c * h - d * g, a * g - b * h + c * e + d * f,
                  a * h + b * g - c * f + d * e))
    return 2.0 * v * math.copysign(1.0, w)


def true_local_position(sim, est) -> np.ndarray:
    """The simulator's true position in the estimator's local ENU frame [m]."""
    home = sim.suite.config.home
    offset = pymap3d.geodetic2enu(home.lat_deg, home.lon_deg, home.alt_m, *est.origin)
    return np.asarray(sim.x[0:3]) + np.asarray(offset)


def nees_run(seed: int, duration_s: float = FLIGHT_S):
    """One run: ({block: [NEES every 0.5 s from 2 s]}, the EKF's fusion statistics)."""
    run = {block: [] for block in NEES_BLOCKS}

    def observer(t, sim, est):
        if round(t * 250) % SAMPLE_EVERY or t < 2.0 or not est.initialised:
            return
        n = est.nominal()
        accel_bias, gyro_bias = true_imu_bias_flu(sim)
        e = np.concatenate((
            true_local_position(sim, est) - n.position_m,
            np.asarray(sim.x[3:6]) - n.velocity_m_s,
            attitude_error(n.quaternion, sim.x[6:10]),
            gyro_bias - n.gyro_bias_rad_s, accel_bias - n.accel_bias_m_s2))
        for block, s in NEES_BLOCKS.items():
            run[block].append(float(e[s] @ np.linalg.solve(est.P[s, s], e[s])))

    _, est, _ = fly_with_sensors("gps", seed, duration_s=duration_s, control_on_truth=True,
                                 observer=observer)
    return run, est.stats


def monte_carlo(runs: int, workers: int | None = None) -> dict:
    """{"nees": {block: array[run, epoch]}, "stats": [per run]} for seeds 0..runs-1, on
    worker processes (each run is deterministic in its seed: the pool changes nothing)."""
    workers = workers or min(2, os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        out = list(pool.map(nees_run, range(runs)))
    return {"nees": {b: np.array([r[b] for r, _ in out]) for b in NEES_BLOCKS},
            "stats": [stats for _, stats in out]}


LEVEL = 0.99


def epoch_band(dof: int, runs: int) -> tuple[float, float]:
    """99 % band of one epoch's average over `runs` runs of a chi2(dof) NEES."""
    lo, hi = chi2.ppf([(1 - LEVEL) / 2, (1 + LEVEL) / 2], dof * runs) / runs
    return float(lo), float(hi)


def epoch_misses(nees: np.ndarray, dof: int) -> int:
    """Epochs whose run-average lies outside `epoch_band`."""
    lo, hi = epoch_band(dof, nees.shape[0])
    avg = nees.mean(axis=0)
    return int(np.sum((avg < lo) | (avg > hi)))


def allowed_misses(epochs: int) -> int:
    """Misses a consistent filter exceeds with probability below 0.1 % (binomial)."""
    return int(binom.ppf(0.999, epochs, 1 - LEVEL))


def integrated_autocorrelation(nees: np.ndarray) -> float:
    """tau = 1 + 2 sum rho_j of the NEES series, pooled over runs (rows): rho_j from the
    grand mean and variance, summed while positive. At least 1."""
    x = nees - nees.mean()
    var = float(np.mean(x * x))
    runs, k = x.shape
    tau = 1.0
    for lag in range(1, k):
        rho = float(np.mean(x[:, :-lag] * x[:, lag:])) / var
        if rho <= 0.0:
            break
        tau += 2.0 * rho
    return tau


def mean_band(nees: np.ndarray, dof: int) -> tuple[float, float, float]:
    """(lo, hi, n_eff): 99 % band of the grand mean of `nees` for a consistent filter."""
    runs, k = nees.shape
    n_eff = runs * k / integrated_autocorrelation(nees)
    lo, hi = chi2.ppf([(1 - LEVEL) / 2, (1 + LEVEL) / 2], dof * n_eff) / n_eff
    return float(lo), float(hi), n_eff


def truncated_chi2_moments(dof: int, gate_sigma: float) -> tuple[float, float]:
    """Mean and variance of a scalar NIS (dof 1) that passed a gate of `gate_sigma`
    standard deviations, i.e. chi2(1) conditioned on x <= gate^2; for dof > 1 the same
    per dof with each row gated (as the EKF's groups are), to first order.

    Uses x f_k(x) = k f_{k+2}(x) for the chi-square densities: E[x | x < c] =
    F_3(c) / F_1(c), E[x^2 | x < c] = 3 F_5(c) / F_1(c).
    """
    if dof != 1:
        raise ValueError("scalar groups only: a multi-row gate has no closed form here")
    c = gate_sigma * gate_sigma
    p = chi2.cdf(c, 1)
    mean = chi2.cdf(c, 3) / p
    second = 3.0 * chi2.cdf(c, 5) / p
    return float(mean), float(second - mean * mean)


def nis_band(stats: list, group: str, gate_sigma: float, rows: int):
    """(mean NIS per fusion, 99 % band lo, hi, fusions) of a group over runs: each NIS a
    chi2(1) truncated by its gate for a scalar group; chi2(rows) for a multi-row group
    (whose 5-sigma gate cuts off 6e-7 per row, left out). Normal approximation."""
    total = sum(s[group].nis_sum for s in stats)
    n = sum(s[group].accepted for s in stats)
    if rows == 1:
        mean, var = truncated_chi2_moments(1, gate_sigma)
    else:
        if gate_sigma < 5.0:
            raise ValueError("the multi-row band leaves out the gate: needs >= 5 sigma")
        mean, var = float(rows), 2.0 * rows
    half = 2.576 * math.sqrt(n * var)
    return total / n, (n * mean - half) / n, (n * mean + half) / n, n


def main(argv=None) -> int:
    from autopilot.estimation.ekf import load_ekf_config
    parser = argparse.ArgumentParser(prog="python -m experiments.ekf_consistency")
    parser.add_argument("--runs", type=int, default=12)
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args(argv)
    mc = monte_carlo(args.runs, args.workers)
    print(f"NEES over {args.runs} runs x {FLIGHT_S:g} s (gps profile), 99 % bands")
    print(f"{'block':12s} {'mean':>6s} {'dof':>3s} {'band of the mean':>17s} {'n_eff':>5s} "
          f"{'epochs outside':>14s}")
    for block, s in NEES_BLOCKS.items():
        nees, dof = mc["nees"][block], s.stop - s.start
        lo, hi, n_eff = mean_band(nees, dof)
        epochs = nees.shape[1]
        print(f"{block:12s} {nees.mean():6.2f} {dof:3d} {lo:8.2f}..{hi:<7.2f} {n_eff:5.0f} "
              f"{epoch_misses(nees, dof):6d} of {epochs} (<= {allowed_misses(epochs)})")
    cfg = load_ekf_config()
    gates = {"gps_hpos": (cfg.gps_gate_sigma, 2), "gps_vpos": (cfg.gps_gate_sigma, 1),
             "gps_vel": (cfg.gps_gate_sigma, 3), "baro": (cfg.baro_gate_sigma, 1),
             "mag": (cfg.mag_gate_sigma, 1)}
    print("NIS per fusion, 99 % band (scalar groups: chi2(1) truncated by the gate)")
    for group, (gate, rows) in gates.items():
        mean, lo, hi, n = nis_band(mc["stats"], group, gate, rows)
        rejected = sum(s[group].rejected for s in mc["stats"])
        print(f"{group:9s} {mean:6.3f} per fusion (dof {rows}), band {lo:.3f}..{hi:.3f}, "
              f"{n} fused, {rejected} refused")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
