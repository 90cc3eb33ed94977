# bench_stack.py - speed of the whole MAVLink stack in lockstep: sitl + autopilot + script
"""Fly the paper's circle through the three processes and time it.

Runs `python -m gcs_scripts.fly_circle --spawn` (perfect sensors, one lap) REPEATS
times and reports the median lockstep real-time factor and the autopilot's cycle time
(HIL_SENSOR read -> HIL_ACTUATOR_CONTROLS sent) p50/p99 from each run's report.json,
next to the in-process ceiling of bench_core (the same flight without MAVLink).

    python -m bench.bench_stack --out runs/bench_stack.json [--instance N]
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.output import publish

REPEATS = 3


def fly_once(instance: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "gcs_scripts.fly_circle", "--spawn", "--laps", "1",
           "--sensors", "perfect", "--instance", str(instance), "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"flight failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    return json.loads((out / "report.json").read_text())


def run(instance: int, repeats: int = REPEATS) -> dict:
    reports = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            reports.append(fly_once(instance, Path(tmp) / f"run{k}"))
    rtf = [r["real_time_factor"] for r in reports]
    p50 = [r["autopilot_cycle_us"]["p50"] for r in reports]
    p99 = [r["autopilot_cycle_us"]["p99"] for r in reports]
    return {
        "runs": repeats,
        "lockstep_real_time_factor_median": statistics.median(rtf),
        "lockstep_real_time_factor_runs": rtf,
        "autopilot_cycle_p50_us_median": statistics.median(p50),
        "autopilot_cycle_p99_us_median": statistics.median(p99),
        "rms_error_xyz_m_runs": [r["rms_error_m"]["xyz"] for r in reports],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Benchmark the lockstep MAVLink stack.")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_stack.json"))
    parser.add_argument("--instance", type=int, default=9,
                        help="PX4-style instance for the ports (default 9: 4569, 14549)")
    parser.add_argument("--core", type=Path, default=Path("runs/bench_core.json"),
                        help="bench_core's JSON, for the ratio to the in-process ceiling")
    args = parser.parse_args(argv)
    figures = run(args.instance)
    if args.core.exists():
        ceiling = json.loads(args.core.read_text())["inprocess_real_time_factor"]
        figures["inprocess_real_time_factor"] = ceiling
        figures["lockstep_over_inprocess"] = figures["lockstep_real_time_factor_median"] / ceiling
    publish(figures, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
