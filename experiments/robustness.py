# robustness.py - controllers x cases x seeds in-process, on a Dask cluster
"""The robustness study (DESIGN "Controllers and studies"): each controller flies the
circle mission in each case with each seed, in-process on the flight core
(`experiments.sensor_flight`, the same FlightCore the autopilot process runs), and the
distribution of each figure is tabulated.

    python -m experiments.robustness --out DIR [--seeds N] [--scheduler ADDRESS]
        [--controllers lqr,lqi,lqr+dob] [--cases nominal,mass+20,...] [--workers N]
        [--laps L]

A controller is a law of ``--controller``'s, and ``LAW+dob`` the same law with the
disturbance observer's feedforward (controller.toml ``feedforward.disturbance``).

Writes DIR/robustness.json (``rows``: one per run, ``controller``, ``case``, ``seed``,
``rms_error_steady_m`` {x, y, z, xyz} and ``max_error_m``, both over lap 2 on,
``saturated_fraction``, ``diverged``, ``wall_s``, and ``gps_bias_rms_steady_m`` {x, y, z,
xyz}, the RMS over lap 2 on of the simulated GPS's Gauss-Markov bias: the floor of the
tracking error, since an estimator that trusts the GPS takes its bias for position;
``summary``: mean and p95 per controller and case; the study's wall time),
DIR/robustness.txt (the table) and DIR/robustness.png.

The runs go to Dask distributed: a ``LocalCluster`` of worker processes on this machine
(one thread each: a flight is pure Python, the GIL allows one per process), or the
cluster at ``--scheduler tcp://HOST:8786``; a progress bar shows while they run. Each
run is a pure function of (controller, case, seed), so the rows do not depend on where
or in which order they ran (tests/test_robustness.py checks them against serial runs).

A case is a sensor profile and a world (`sitl.wind.World`, what ``python -m sitl
--wind/--turbulence/--mass-scale/...`` flies): wind, Dryden turbulence, the drag model
(config/vehicle.toml [aero]) and the flown vehicle's mass, inertia and rotor thrust
scaled; the autopilot keeps believing config/vehicle.toml.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from autopilot.control.config import CONTROLLERS, load_controller
from experiments.sensor_flight import MAX_FLIGHT_S, fly_with_sensors, summary
from sitl.server import Simulation
from sitl.wind import Mismatch, World, load_aero_config

__all__ = ["Case", "CASES", "STUDY_CONTROLLERS", "fly_run", "run_study", "summarise",
           "DIVERGED_M"]

DIVERGED_M = 1.0       # a run whose circle error ever exceeds this has lost the track [m]
GROUND_S = 5.0         # fly_with_sensors' default rest before the mission [s]


@dataclass(frozen=True)
class Case:
    """A sensor profile and the world flown (the simulator's)."""

    sensors: str = "rtk"
    world: World = World()

    def simulation(self, vehicle, sensors, seed) -> Simulation:
        """The simulator of this case (``sensor_flight``'s make_simulation)."""
        aero = load_aero_config() if self.world.drag else None
        return Simulation(vehicle, sensors, seed, world=self.world, aero=aero)


_NORTH_5 = (5.0, 0.0, 0.0)      # a 5 m/s wind from the south [m/s, NED]
CASES: dict[str, Case] = {
    "nominal": Case(),
    "perfect": Case(sensors="perfect"),
    "gps": Case(sensors="gps"),
    "wind5": Case(world=World(wind_ned_m_s=_NORTH_5)),
    "turb-light": Case(world=World(turbulence="light")),
    "turb-moderate": Case(world=World(turbulence="moderate")),
    "mass+20": Case(world=World(mismatch=Mismatch(mass_scale=1.2))),
    "inertia+30": Case(world=World(mismatch=Mismatch(inertia_scale=1.3))),
    "thrust-10": Case(world=World(mismatch=Mismatch(thrust_scale=0.9))),
    # issue 12's target case: all of it at once
    "combined": Case(world=World(wind_ned_m_s=_NORTH_5, turbulence="light",
                                 mismatch=Mismatch(mass_scale=1.2))),
}


_DOB = "+dob"
#: What ``--controllers`` chooses from: each law, and each with the observer
STUDY_CONTROLLERS = CONTROLLERS + tuple(k + _DOB for k in CONTROLLERS)


def fly_run(controller: str, case: str, seed: int, laps: int = 2) -> dict:
    """One run's row (a pure function of its arguments: the same row wherever it runs)."""
    c = CASES[case]
    start = time.perf_counter()
    law = controller.removesuffix(_DOB)
    config = replace(load_controller(), type=law, disturbance_feedforward=law != controller)
    log, _, _ = fly_with_sensors(c.sensors, seed, laps, controller=config,
                                 make_simulation=c.simulation)
    figures = summary(log)
    scored = (log.time_s >= log.circle_from_s) & (log.time_s <= log.circle_to_s)
    error = np.linalg.norm(log.true_position_m - log.reference_m, axis=1)[scored]
    max_error = float(np.max(error)) if error.size else math.nan
    # fly_with_sensors ends a flight once it has landed and disarmed, else at its cap
    landed = bool(len(log.time_s)) and log.time_s[-1] < GROUND_S + MAX_FLIGHT_S - 1.0
    return {"controller": controller, "case": case, "seed": int(seed),
            "rms_error_steady_m": figures["tracking_rms_m"],
            "max_error_m": max_error,
            "gps_bias_rms_steady_m": figures["gps_bias_rms_m"],
            "saturated_fraction": figures["saturated_fraction"],
            "diverged": bool(not landed or not math.isfinite(max_error)
                             or max_error > DIVERGED_M),
            "wall_s": time.perf_counter() - start}


def _jobs(controllers, cases, seeds) -> list[tuple[str, str, int]]:
    return [(k, c, s) for k in controllers for c in cases for s in seeds]


def run_study(controllers, cases, seeds, laps: int = 2, scheduler: str | None = None,
              workers: int = 2, serial: bool = False, progress: bool = True) -> list[dict]:
    """Every (controller, case, seed) flown, rows in that order. serial: here, one by
    one; else on Dask (the cluster at `scheduler`, or a LocalCluster of `workers`
    processes, one thread each)."""
    jobs = _jobs(controllers, cases, seeds)
    if serial:
        return [fly_run(k, c, s, laps) for k, c, s in jobs]
    try:
        from dask.distributed import Client, LocalCluster, progress as show_progress
    except ImportError:   # `make run` installs only what flying needs
        raise SystemExit("experiments.robustness: Dask is not installed: "
                         "pip install -e '.[study]' (make test installs it)")
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, host="127.0.0.1")
    with Client(scheduler or cluster) as client:
        futures = client.map(fly_run, *zip(*jobs), laps=laps, pure=True)
        if progress:
            show_progress(futures)
            print(file=sys.stderr)
        rows = client.gather(futures)
    if cluster is not None:
        cluster.close()
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Mean and p95 of the steady RMS xyz, the max error and the GPS bias's RMS (the
    floor) per controller and case, with the runs diverged (the statistics of the
    others)."""
    out = []
    keys = sorted({(r["controller"], r["case"]) for r in rows},
                  key=lambda k: (list(CASES).index(k[1]) if k[1] in CASES else 99, k[0]))
    for controller, case in keys:
        mine = [r for r in rows if r["controller"] == controller and r["case"] == case]
        ok = [r for r in mine if not r["diverged"]]
        rms = np.array([r["rms_error_steady_m"]["xyz"] for r in ok], dtype=float)
        mx = np.array([r["max_error_m"] for r in ok], dtype=float)
        floor = np.array([r["gps_bias_rms_steady_m"]["xyz"] for r in ok], dtype=float)
        out.append({"controller": controller, "case": case, "runs": len(mine),
                    "diverged": len(mine) - len(ok),
                    "rms_xyz_mean_m": float(np.mean(rms)) if rms.size else math.nan,
                    "rms_xyz_p95_m": float(np.percentile(rms, 95)) if rms.size else math.nan,
                    "max_error_mean_m": float(np.mean(mx)) if mx.size else math.nan,
                    "gps_bias_rms_mean_m": float(np.mean(floor)) if floor.size else math.nan,
                    "gps_bias_rms_p95_m": (float(np.percentile(floor, 95)) if floor.size
                                           else math.nan)})
    return out


def format_table(summary_rows: list[dict]) -> str:
    lines = ["| case | controller | runs | diverged | RMS xyz mean | RMS xyz p95 | max error mean "
             "| GPS bias RMS mean / p95 (the floor) |",
             "|---|---|---|---|---|---|---|---|"]
    for s in summary_rows:
        lines.append(f"| {s['case']} | {s['controller']} | {s['runs']} | {s['diverged']} | "
                     f"{1e3 * s['rms_xyz_mean_m']:.2f} mm | {1e3 * s['rms_xyz_p95_m']:.2f} mm | "
                     f"{1e3 * s['max_error_mean_m']:.1f} mm | "
                     f"{1e3 * s['gps_bias_rms_mean_m']:.1f} / "
                     f"{1e3 * s['gps_bias_rms_p95_m']:.1f} mm |")
    return "\n".join(lines)


def plot(summary_rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = list(dict.fromkeys(s["case"] for s in summary_rows))
    controllers = list(dict.fromkeys(s["controller"] for s in summary_rows))
    fig, ax = plt.subplots(figsize=(1.6 * len(cases) + 2, 4))
    width = 0.8 / max(1, len(controllers))
    for j, k in enumerate(controllers):
        mean = [next((1e3 * s["rms_xyz_mean_m"] for s in summary_rows
                      if s["case"] == c and s["controller"] == k), math.nan) for c in cases]
        p95 = [next((1e3 * s["rms_xyz_p95_m"] for s in summary_rows
                     if s["case"] == c and s["controller"] == k), math.nan) for c in cases]
        x = np.arange(len(cases)) + j * width
        ax.bar(x, mean, width, label=f"{k} (mean)")
        ax.plot(x, p95, "k_", markersize=12)
    floor = [next(1e3 * s["gps_bias_rms_mean_m"] for s in summary_rows if s["case"] == c)
             for c in cases]
    ax.plot(np.arange(len(cases)) + 0.4 - width / 2, floor, "x", color="0.3",
            label="GPS bias (the floor, mean)")
    ax.set_xticks(np.arange(len(cases)) + 0.4 - width / 2, cases)
    ax.set_ylabel("steady RMS xyz [mm] (mean; dash: p95)")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.robustness",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 (default 20)")
    parser.add_argument("--controllers", default=",".join(STUDY_CONTROLLERS),
                        help=f"comma-separated, of {', '.join(STUDY_CONTROLLERS)}")
    parser.add_argument("--cases", default=",".join(CASES),
                        help=f"comma-separated, of {', '.join(CASES)}")
    parser.add_argument("--laps", type=int, default=2, help="at least 2 (lap 2 on is scored)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="an existing Dask scheduler, e.g. tcp://HOST:8786 (default: a "
                             "LocalCluster on this machine)")
    parser.add_argument("--workers", type=int, default=2,
                        help="LocalCluster worker processes (default 2: this machine's cores)")
    args = parser.parse_args(argv)
    controllers = [c for c in args.controllers.split(",") if c]
    cases = [c for c in args.cases.split(",") if c]
    for name, known in (("controller", STUDY_CONTROLLERS), ("case", CASES)):
        bad = [v for v in (controllers if name == "controller" else cases) if v not in known]
        if bad:
            parser.error(f"unknown {name} {bad[0]!r} (choose from {', '.join(known)})")
    if args.seeds < 1 or args.laps < 2:
        parser.error("--seeds must be >= 1 and --laps >= 2")
    start = time.perf_counter()
    rows = run_study(controllers, cases, range(args.seeds), args.laps, args.scheduler,
                     args.workers)
    wall = time.perf_counter() - start
    table = summarise(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robustness.json").write_text(json.dumps(
        {"rows": rows, "summary": table, "wall_s": wall, "runs": len(rows),
         "scheduler": args.scheduler or f"LocalCluster({args.workers} processes)"},
        indent=1, allow_nan=True) + "\n")
    text = format_table(table)
    (args.out / "robustness.txt").write_text(text + "\n")
    plot(table, args.out / "robustness.png")
    print(text)
    print(f"{len(rows)} runs in {wall:.0f} s wall; wrote {args.out}/robustness.json, "
          f"robustness.txt, robustness.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
