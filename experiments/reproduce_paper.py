# reproduce_paper.py - the paper's simulation, reproduced in-process and deterministically
"""Reproduce the paper's LQR circle-tracking study honestly, in four cases.

  paper_as_written         hover at the origin, the circle reference from t = 0 (10 m
                           away), u = u_hover - K (X - X_ref), ideal actuators
  paper_with_motor_limits  the same, through the mixer, rotor limits and motor lag
  paper_on_trajectory      the paper's controller started on its reference, ideal
                           actuators
  quadpilot                this project's controller: flatness feedforward, wrapped
                           angles, takeoff from the ground and a smooth entry into the
                           circle, rotor limits and lag, 250 Hz zero-order hold

The paper's controller runs at the physics rate (1 kHz), standing in for its
continuous-time Simulink loop; its X_ref holds the reference position and velocity and
zero angles and rates. The paper's frame has no ground, so its three cases are flown
50 m up (the dynamics do not depend on height) and every position is reported relative
to that offset. Errors are TRUE position minus reference.

    python -m experiments.reproduce_paper --out DIR    -> DIR/paper.json, DIR/paper.png
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from autopilot.control.config import load_controller
from autopilot.control.flatness import setpoint_from_flat
from autopilot.control.law import design_controller
from autopilot.control.trajectory import (Circle, FlatOutput, LineTo, PaperCircle, Takeoff,
                                          Trajectory)
from autopilot.vehicle.params import load_vehicle
from experiments.inprocess import fly
from experiments.metrics import tracking_figures
from sitl.dynamics import hover_state

PAPER_ALTITUDE_M = 50.0   # where the paper's ground-less cases are flown
LAPS = 3
PERIOD_S = 20.0
RADIUS_M = 10.0
SPEED_M_S = 2 * math.pi * RADIUS_M / PERIOD_S
CLIMB_M_S = 0.001
QUADPILOT_ALTITUDE_M = 5.0  # the quadpilot case takes off to this height
PAPER_CLAIM_M = 0.05
FLY_ON_S = 1.0  # a diverged case is flown on this long to show where it goes

CASES = ("paper_as_written", "paper_with_motor_limits", "paper_on_trajectory", "quadpilot")


def _shifted(flat: FlatOutput, dz: float) -> FlatOutput:
    return replace(flat, position_m=flat.position_m + np.array([0.0, 0.0, dz]))


def paper_reference(vehicle):
    """The paper's X_ref(t) (position and velocity of its circle, zero angles), 50 m up."""
    circle = PaperCircle(RADIUS_M, PERIOD_S, CLIMB_M_S)
    return lambda t: setpoint_from_flat(_shifted(circle.flat(t), PAPER_ALTITUDE_M), vehicle,
                                        time_s=t, attitude_ff=False, thrust_ff=False)


def quadpilot_trajectory(laps: int = LAPS) -> tuple[Trajectory, float, float]:
    """Takeoff at the circle's centre, line to the paper's start point, `laps` turns.

    Returns the trajectory, the circle's start time and the start of its second lap [s].
    """
    traj = Trajectory(FlatOutput.at_rest((0.0, 0.0, 0.0)))
    traj.append(Takeoff(traj.next_start(), QUADPILOT_ALTITUDE_M, 1.0))
    traj.append(LineTo(traj.next_start(), (0.0, RADIUS_M, QUADPILOT_ALTITUDE_M), 2.0))
    circle = Circle(traj.next_start(), (0.0, 0.0), RADIUS_M, SPEED_M_S,
                    climb_rate_m_s=CLIMB_M_S, clockwise=True, turns=laps)
    t_circle = traj.append(circle)
    return traj, t_circle, t_circle + circle.lap_start_time_s(1)


def _case_result(log, steady_from_s: float, altitude_offset_m: float) -> dict:
    t, x, xr, omega = log.arrays()
    figures = tracking_figures(t, x[:, 0:3], xr[:, 0:3], steady_from_s)
    tilt = np.degrees(np.arccos(np.clip(np.cos(x[:, 6]) * np.cos(x[:, 7]), -1, 1)))
    return {
        **figures,
        "peak_tilt_deg": float(np.max(tilt)),
        "rotor_speed_rad_s": {"min": float(np.min(omega)), "max": float(np.max(omega))},
        "saturated_fraction": float(np.mean(log.saturated)),
        "diverged": log.diverged_at_s is not None,
        "diverged_at_s": log.diverged_at_s,
        "duration_s": float(t[-1]),
        "steady_from_s": steady_from_s,
        "_plot": {"t": t, "pos": x[:, 0:3] - [0, 0, altitude_offset_m],
                  "ref": xr[:, 0:3] - [0, 0, altitude_offset_m]},
    }


def run_cases(laps: int = LAPS) -> dict:
    vehicle = load_vehicle()
    config = load_controller()
    # The paper's law as written: no limit on the tilt or the speed a large error asks
    # for (its 10 m start is the case the limits exist for)
    paper_controller, _ = design_controller(vehicle, replace(config, rate_hz=1000.0),
                                            max_tilt_error_rad=None, speed_limits_m_s=None)
    duration = laps * PERIOD_S
    ref = paper_reference(vehicle)
    results = {}
    start = hover_state((0.0, 0.0, PAPER_ALTITUDE_M))
    for name, ideal in (("paper_as_written", True), ("paper_with_motor_limits", False)):
        log = fly(vehicle, paper_controller, ref, start, duration, control_hz=1000.0,
                  ideal_actuators=ideal, fly_on_after_divergence_s=FLY_ON_S)
        results[name] = _case_result(log, PERIOD_S, PAPER_ALTITUDE_M)
    on_track = ref(0.0).x_ref
    log = fly(vehicle, paper_controller, ref, hover_state(on_track[0:3], on_track[3:6]),
              duration, control_hz=1000.0, ideal_actuators=True)
    results["paper_on_trajectory"] = _case_result(log, PERIOD_S, PAPER_ALTITUDE_M)

    controller, _ = design_controller(vehicle, config)
    traj, t_circle, t_lap2 = quadpilot_trajectory(laps)
    log = fly(vehicle, controller,
              lambda t: setpoint_from_flat(traj.flat(t), vehicle, time_s=t,
                                           attitude_ff=config.attitude_feedforward,
                                           thrust_ff=config.thrust_feedforward),
              hover_state(), traj.end_time_s + 2.0, control_hz=config.rate_hz)
    results["quadpilot"] = _case_result(log, t_lap2, 0.0)
    results["quadpilot"]["circle_start_s"] = t_circle
    return results


def _fmt(v: float) -> str:
    return f"{'-':>8s}" if v != v else f"{v:8.3g}"  # NaN: that lap was never flown


def table(results: dict) -> str:
    head = (f"{'case':24s} {'RMS whole x / y / z [m]':>26s}   {'RMS steady x / y / z [m]':>26s} "
            f"{'max [m]':>8s} {'tilt':>6s} {'rotor [rad/s]':>14s}  diverged")
    rows = [head, "-" * len(head)]
    for name in CASES:
        r = results[name]
        w, s = r["rms_whole_m"], r["rms_steady_m"]
        div = f"at {r['diverged_at_s']:.2f} s" if r["diverged"] else "no"
        rows.append(f"{name:24s} {_fmt(w['x'])} {_fmt(w['y'])} {_fmt(w['z'])}   "
                    f"{_fmt(s['x'])} {_fmt(s['y'])} {_fmt(s['z'])} {r['max_error_m']:8.3g} "
                    f"{r['peak_tilt_deg']:5.1f}° {r['rotor_speed_rad_s']['min']:6.0f}.."
                    f"{r['rotor_speed_rad_s']['max']:<6.0f}  {div}")
    return "\n".join(rows)


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, len(CASES), figsize=(4.2 * len(CASES), 8))
    for col, name in enumerate(CASES):
        p = results[name]["_plot"]
        ax = axes[0, col]
        ax.plot(p["ref"][:, 0], p["ref"][:, 1], "k--", lw=1, label="reference")
        ax.plot(p["pos"][:, 0], p["pos"][:, 1], lw=1, label="true")
        ax.set_title(name + (" (diverged)" if results[name]["diverged"] else ""))
        ax.set_xlabel("East [m]")
        ax.set_ylabel("North [m]")
        ax.set_aspect("equal", "datalim")
        ax.legend(fontsize=8)
        ax = axes[1, col]
        err = p["pos"] - p["ref"]
        for i, axis in enumerate("xyz"):
            ax.plot(p["t"], err[:, i], lw=1, label=f"e_{axis}")
        ax.axvline(results[name]["steady_from_s"], color="grey", lw=0.8, ls=":")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("true - reference [m]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _json_safe(v):
    """NaN (no steady lap flown) as null: JSON has no NaN."""
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    return None if isinstance(v, float) and v != v else v


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/paper"))
    parser.add_argument("--laps", type=int, default=LAPS)
    args = parser.parse_args(argv)
    results = run_cases(args.laps)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(results, args.out / "paper.png")
    public = {k: {f: _json_safe(v) for f, v in r.items() if not f.startswith("_")}
              for k, r in results.items()}
    (args.out / "paper.json").write_text(json.dumps(public, indent=2) + "\n")
    print(table(results))
    steady = results["quadpilot"]["rms_steady_m"]
    held = all(steady[a] < PAPER_CLAIM_M for a in "xyz")
    print(f"\npaper's claim (RMS < {PAPER_CLAIM_M} m per axis): "
          f"{'holds' if held else 'does not hold'} for quadpilot's steady lap; "
          f"wrote {args.out / 'paper.json'} and {args.out / 'paper.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
