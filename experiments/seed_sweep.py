# seed_sweep.py - experiments.sensor_flight over many seeds, and the distribution it gives
"""Fly ``fly_with_sensors(profile, seed)`` for each seed and summarise across seeds.

One flight per seed (default 2 laps, lap 2 on scored, as ``sensor_flight.summary``
does), spread over worker processes. Each flight is deterministic per seed, so the
results do not depend on the worker count. Printed: one line per seed, the
distribution of each figure (mean, sample std, one-sided 95 % Student-t upper bound on
the mean, p95, max, how many seeds under 5 cm), and the ``PINNED`` dict that
tests/test_flight_statistics.py holds (copy it there to re-pin).

    python -m experiments.seed_sweep --sensors rtk --seeds 0-11 [--workers 2] [--out F.json]
    python -m experiments.seed_sweep --sensors perfect --seeds 0 --gyro-cutoff-hz 40
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import pprint
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.stats import t as student_t

from autopilot.estimation.select import EstimatorConfig, estimator_for_sensors
from experiments.sensor_flight import fly_with_sensors, summary
from sitl.sensors import load_sensor_config

__all__ = ["fly_one", "sweep", "sweep_jobs", "distribution", "figures", "pinned",
           "stated_accuracy_m", "parse_seeds", "PAPER_CLAIM_M"]

PAPER_CLAIM_M = 0.05   # the paper's "RMS position error below 0.05 m"
AXES = ("x", "y", "z", "xyz")


def fly_one(profile: str, seed: int, laps: int = 2, estimator: EstimatorConfig | None = None,
            duration_s: float | None = None) -> dict:
    """One in-process flight's figures: tracking RMS (lap 2 on) and estimator RMS (armed)
    per axis [m], saturated fraction of the armed control cycles. duration_s: stop there
    (a flight cut before lap 2 has NaN tracking figures). estimator: default the one
    `profile` is tuned for."""
    log, _, _ = fly_with_sensors(profile, seed, laps, estimator, duration_s=duration_s)
    return {"profile": profile, "seed": int(seed), "laps": int(laps), **summary(log)}


def _fly_args(args: tuple) -> dict:
    return fly_one(*args)


def sweep(profile: str, seeds, workers: int | None = None, laps: int = 2,
          gyro_cutoff_hz: float | None = None, duration_s: float | None = None) -> list[dict]:
    """fly_one for each seed, in seed order; workers=1 flies them in this process.
    gyro_cutoff_hz overrides estimator.toml's gyro_cutoff_hz."""
    config = estimator_for_sensors(profile)
    if gyro_cutoff_hz is not None:
        config = replace(config, gyro_cutoff_hz=float(gyro_cutoff_hz))
    return sweep_jobs([(profile, s) for s in seeds], workers, laps, config, duration_s)


def sweep_jobs(jobs, workers: int | None = None, laps: int = 2,
               estimator: EstimatorConfig | None = None,
               duration_s: float | None = None) -> list[dict]:
    """fly_one for each (profile, seed) job, in order, over `workers` processes.

    The estimator configs (`estimator`, or each profile's own) are read once, here, so
    every flight flies the same one even if config/estimator.toml is edited during the
    sweep."""
    configs = {p: estimator or estimator_for_sensors(p) for p, _ in jobs}
    args = [(p, int(s), laps, configs[p], duration_s) for p, s in jobs]
    workers = min(workers or os.cpu_count() or 1, len(args)) or 1
    if workers == 1:
        return [_fly_args(a) for a in args]
    # spawn: a clean interpreter per worker, whatever threads the caller runs (pytest)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(_fly_args, args))


def distribution(values, threshold: float = PAPER_CLAIM_M) -> dict:
    """Across-seed figures of one per-seed value.

    upper95: one-sided 95 % upper confidence bound on the mean, mean + t(0.95, n-1) s/sqrt(n)
    (Student's t; the per-seed values are independent, their spread is estimated);
    p95: numpy's linear-interpolation 95th percentile; below: how many values < threshold;
    rms, rms_upper95: the quadratic mean sqrt(mean(v^2)) (for per-seed RMS errors of equal
    length, the pooled RMS: the error's 1 sigma) and the same t bound taken on v^2.
    """
    v = np.asarray(values, dtype=float)
    n = len(v)

    def mean_and_upper(x):
        m = float(np.mean(x))
        if n < 2:
            return m, math.nan, math.nan
        s = float(np.std(x, ddof=1))
        return m, s, m + float(student_t.ppf(0.95, n - 1)) * s / math.sqrt(n)

    mean, std, upper = mean_and_upper(v)
    ms, _, ms_upper = mean_and_upper(v * v)
    return {"n": n, "mean": mean, "std": std, "upper95": upper,
            "p95": float(np.percentile(v, 95)), "min": float(np.min(v)),
            "max": float(np.max(v)), "below": int(np.sum(v < threshold)),
            "threshold": threshold, "rms": math.sqrt(ms), "rms_upper95": math.sqrt(ms_upper)}


def figures(results: list[dict]) -> dict:
    """{"tracking_rms_m": {axis: distribution}, "estimator_rms_m": ...,
    "saturated_fraction": distribution}"""
    out = {}
    for key in ("tracking_rms_m", "estimator_rms_m"):
        out[key] = {a: distribution([r[key][a] for r in results]) for a in AXES}
    out["saturated_fraction"] = distribution([r["saturated_fraction"] for r in results],
                                             threshold=math.inf)
    return out


def _sig(x: float, digits: int = 4) -> float | None:
    return float(f"{x:.{digits}g}") if math.isfinite(x) else None


def stated_accuracy_m(profile: str) -> dict:
    """The receiver's stated 1 sigma per axis (HIL_GPS eph, eph, epv) from sensors.toml."""
    gps = load_sensor_config(profile).profile.gps
    return {"x": gps.eph_m, "y": gps.eph_m, "z": gps.epv_m}


def pinned(results: list[dict]) -> dict:
    """The figures tests/test_flight_statistics.py pins, to 4 significant digits."""
    fig = figures(results)
    track, est = fig["tracking_rms_m"], fig["estimator_rms_m"]
    accuracy = stated_accuracy_m(results[0]["profile"])
    keep = ("mean", "std", "upper95", "p95", "max")
    return {
        "seeds": [r["seed"] for r in results],
        "tracking_xyz_m": [_sig(r["tracking_rms_m"]["xyz"]) for r in results],
        "tracking_xyz": {k: _sig(track["xyz"][k]) for k in keep}
                        | {"below_5cm": track["xyz"]["below"]},
        "tracking_mean_m": {a: _sig(track[a]["mean"]) for a in AXES},
        "estimator_mean_m": {a: _sig(est[a]["mean"]) for a in AXES},
        "estimator_upper95_m": {a: _sig(est[a]["upper95"]) for a in AXES},
        "estimator_rms_m": {a: _sig(est[a]["rms"]) for a in AXES},
        "estimator_rms_upper95_m": {a: _sig(est[a]["rms_upper95"]) for a in AXES},
        "estimator_max_m": {a: _sig(est[a]["max"]) for a in AXES},
        "seeds_over_stated_accuracy": {a: sum(r["estimator_rms_m"][a] > accuracy[a]
                                              for r in results) for a in ("x", "y", "z")},
        "saturated_mean": _sig(fig["saturated_fraction"]["mean"]),
    }


def parse_seeds(text: str) -> list[int]:
    """'0-11' -> 0..11; '0,3,5-7' -> [0, 3, 5, 6, 7]."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    return seeds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.seed_sweep")
    parser.add_argument("--sensors", default="rtk", help="perfect, rtk or gps")
    parser.add_argument("--seeds", default="0-11", help="e.g. 0-11 or 0,3,5-7")
    parser.add_argument("--workers", type=int, default=None, help="default os.cpu_count()")
    parser.add_argument("--laps", type=int, default=2, help="at least 2 (lap 2 on is scored)")
    parser.add_argument("--gyro-cutoff-hz", type=float, default=None,
                        help="override estimator.toml gyro_cutoff_hz (0 = off)")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = parser.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    t0 = time.perf_counter()
    results = sweep(args.sensors, seeds, args.workers, args.laps, args.gyro_cutoff_hz)
    wall_s = time.perf_counter() - t0
    cm = 100.0
    print(f"{args.sensors}, {args.laps} laps, lap 2 on scored; RMS [cm], x / y / z / xyz")
    for r in results:
        tr, es = r["tracking_rms_m"], r["estimator_rms_m"]
        print(f"seed {r['seed']:3d}  tracking " + " / ".join(f"{tr[a] * cm:7.3f}" for a in AXES)
              + "  estimator " + " / ".join(f"{es[a] * cm:7.3f}" for a in AXES)
              + f"  saturated {r['saturated_fraction']:.4f}")
    fig = figures(results)
    print(f"across {len(results)} seeds [cm]: mean, std, upper95 (one-sided, Student t), "
          f"p95, max, seeds under {PAPER_CLAIM_M * cm:g} cm")
    for key in ("tracking_rms_m", "estimator_rms_m"):
        for a in AXES:
            d = fig[key][a]
            print(f"  {key[:-6]:9s} {a:3s} " + " ".join(
                f"{d[k] * cm:8.3f}" for k in ("mean", "std", "upper95", "p95", "max"))
                + f"  {d['below']}/{d['n']}   pooled RMS {d['rms'] * cm:8.3f}"
                f" (upper95 {d['rms_upper95'] * cm:8.3f})")
    d = fig["saturated_fraction"]
    print(f"  saturated fraction mean {d['mean']:.4f} max {d['max']:.4f}")
    pins = pinned(results)
    acc = stated_accuracy_m(args.sensors)
    print(f"  receiver's stated accuracy (eph, eph, epv) [cm]: "
          + " / ".join(f"{acc[a] * cm:.3f}" for a in ("x", "y", "z")))
    print(f"# python -m experiments.seed_sweep {' '.join(sys.argv[1:] if argv is None else argv)}")
    print(f"PINNED_{args.sensors.upper()} = "
          + pprint.pformat(pins, width=96, compact=True, sort_dicts=False))
    print(f"wall time {wall_s:.1f} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({
            "command": "python -m experiments.seed_sweep "
                       + " ".join(sys.argv[1:] if argv is None else argv),
            "profile": args.sensors, "laps": args.laps, "gyro_cutoff_hz": args.gyro_cutoff_hz,
            "flights": results, "distribution": fig, "pinned": pins}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
