# stack_sweep.py - `make run`'s flight through the three processes, over seeds
"""Fly ``python -m gcs_scripts.fly_circle --spawn`` once per seed and summarise across seeds.

The same flight as ``make run`` (simulator, autopilot and ground-station script in three
processes, lockstep, deterministic per seed), so its figures are the process stack's own,
not the in-process core's (``experiments.seed_sweep``). The flights run one after another
(each is three processes on this machine's two cores). Printed: one line per seed and the
distribution of each figure (``seed_sweep.distribution``: mean, sample std, one-sided
95 % Student-t upper bound on the mean, p95, max, seeds under 5 cm); written:
OUT/seed_N/ (each flight's report and files) and OUT/stack_sweep.json.

    python -m experiments.stack_sweep --sensors rtk --seeds 0-9 --out runs/stack_rtk
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

from experiments.seed_sweep import PAPER_CLAIM_M, distribution, parse_seeds
from gcs_scripts.report import strict_json

__all__ = ["fly_spawned", "FIGURES", "sweep", "summarise", "main"]

#: name -> (report.json key, axis): the figures summarised [m]
FIGURES = {
    "circle_rms_xyz_m": ("rms_error_m", "xyz"),
    "steady_rms_xyz_m": ("rms_error_steady_m", "xyz"),   # lap 2 on (NaN with one lap)
    "radial_rms_m": ("radial_rms_m", "radial"),
    "estimator_rms_xyz_m": ("estimator_rms_error_m", "xyz"),
}
FLIGHT_TIMEOUT_S = 600.0


def fly_spawned(out: Path, sensors: str, seed: int, laps: int, instance: int = 0) -> dict:
    """One `fly_circle --spawn` flight into `out`; its report.json. RuntimeError if the
    flight fails (its last stderr lines)."""
    cmd = [sys.executable, "-m", "gcs_scripts.fly_circle", "--spawn", "--laps", str(laps),
           "--sensors", sensors, "--seed", str(seed), "--instance", str(instance),
           "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=FLIGHT_TIMEOUT_S)
    if done.returncode != 0:
        raise RuntimeError(f"flight failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    return json.loads((out / "report.json").read_text())


def sweep(out: Path, sensors: str, seeds, laps: int = 3, instance: int = 0) -> list[dict]:
    """fly_spawned for each seed, in order, into OUT/seed_N; the reports."""
    return [fly_spawned(out / f"seed_{s}", sensors, int(s), laps, instance) for s in seeds]


def summarise(reports: list[dict]) -> dict:
    """{figure: distribution over the reports} for each of FIGURES, and the rows [m]."""
    # report.json is strict JSON: a figure it lacks (one lap's lap 2) is null there
    rows = [{"seed": r["seed"], **{name: math.nan if r[key][axis] is None else r[key][axis]
                                   for name, (key, axis) in FIGURES.items()},
             "saturated_fraction": r["saturated_fraction"],
             "real_time_factor": r["real_time_factor"]} for r in reports]
    return {"rows": rows,
            "distribution": {name: distribution([row[name] for row in rows])
                             for name in FIGURES}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.stack_sweep")
    parser.add_argument("--sensors", default="rtk", help="perfect, rtk or gps")
    parser.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,3,5-7")
    parser.add_argument("--laps", type=int, default=3, help="default 3, as make run")
    parser.add_argument("--instance", type=int, default=0,
                        help="the stack's instance (ports, start position), default 0")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    reports = sweep(args.out, args.sensors, parse_seeds(args.seeds), args.laps, args.instance)
    wall_s = time.perf_counter() - t0
    result = summarise(reports)
    mm = 1e3
    print(f"{args.sensors}, {args.laps} laps through the processes; RMS [mm]: circle, lap 2 "
          f"on, radial, estimator")
    for row in result["rows"]:
        print(f"seed {row['seed']:3d}  " + "  ".join(f"{row[n] * mm:8.2f}" for n in FIGURES)
              + f"  saturated {row['saturated_fraction']:.4f}"
              f"  x{row['real_time_factor']:.1f}")
    print(f"across {len(reports)} seeds [mm]: mean, std, upper95 (one-sided, Student t), "
          f"p95, max, seeds under {PAPER_CLAIM_M * mm:g} mm")
    for name, d in result["distribution"].items():
        print(f"  {name:20s} " + " ".join(f"{d[k] * mm:8.2f}" for k in
                                          ("mean", "std", "upper95", "p95", "max"))
              + f"  {d['below']}/{d['n']}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "stack_sweep.json").write_text(json.dumps(strict_json(
        {"sensors": args.sensors, "laps": args.laps, "instance": args.instance,
         "wall_s": wall_s, **result}), indent=2, allow_nan=False) + "\n")
    print(f"wall time {wall_s:.0f} s; wrote {args.out / 'stack_sweep.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
