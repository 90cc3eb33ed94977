# bench_stack.py - speed of the whole MAVLink stack in lockstep: sitl + autopilot + script
"""Fly the paper's circle through the three processes and time it.

Runs `python -m gcs_scripts.fly_circle --spawn` (perfect sensors, one lap) REPEATS
times and reports the median lockstep real-time factor and the autopilot's cycle time
(HIL_SENSOR read -> HIL_ACTUATOR_CONTROLS sent) p50/p99 from each run's report.json,
next to the in-process figure of bench_core (the same flight, the same FlightCore,
without the sockets), and where each process's frame time goes: the medians, over the
runs, of each stage's median from the processes' ``--stage-times`` files.

    python -m bench.bench_stack --out runs/bench_stack.json [--instance N]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

from bench.output import publish
from experiments.stack_sweep import fly_spawned
from gcs_scripts.fly_circle import STAGE_TIMES

REPEATS = 3


def fly_once(instance: int, out: Path) -> tuple[dict, dict]:
    """One flight: its report, and {process: its --stage-times summary}."""
    report = fly_spawned(out, "perfect", 0, 1, instance)
    stages = {name: json.loads((out / file).read_text()) for name, file in STAGE_TIMES.items()}
    return report, stages


def stage_medians(runs: list[dict]) -> dict:
    """{stage: median over the runs of its median [us]} for one process's summaries."""
    names = runs[0]["stages"]
    return {name: statistics.median(r["stages"][name]["median_us"] for r in runs)
            for name in names}


def run(instance: int, repeats: int = REPEATS) -> dict:
    reports, stages = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            report, times = fly_once(instance, Path(tmp) / f"run{k}")
            reports.append(report)
            stages.append(times)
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
        "autopilot_stage_median_us": stage_medians([s["autopilot"] for s in stages]),
        "sitl_stage_median_us": stage_medians([s["sitl"] for s in stages]),
        "sitl_cpu_per_frame_us_median": statistics.median(
            s["sitl"]["cpu_per_frame_us"] for s in stages),
        "autopilot_cpu_per_frame_us_median": statistics.median(
            s["autopilot"]["cpu_per_frame_us"] for s in stages),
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
