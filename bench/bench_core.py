# bench_core.py - speed of the core: plant step, control law, and an in-process flight
"""Benchmark the pure-algorithm hot path.

Prints medians over repeated batches (the machines are shared and noisy, so a single
absolute time means little) and writes them to a JSON file:
  plant_rk4_step_us     one 1 kHz RK4 step of the nonlinear plant with motor lag
  control_law_us        u = u_ff - K (X - X_ref), wrapped and yaw-aligned
  mixer_us              inverse mixer with desaturation check
  setpoint_us           trajectory flat outputs + flatness feedforward
  control_cycle_us      setpoint + law + mixer, what one 250 Hz control step costs
  ekf_predict_us        one EKF prediction (nominal state + 19x19 covariance), no fusion
  ekf_fuse_*_us         one accepted fusion of a queued group: GPS position (3 rows,
                        with the delay buffer), GPS velocity (3), barometer (1),
                        heading (1), plus a 19x19 copy (~1 us); a cycle pays for a
                        prediction and at most one of these
  inprocess_real_time_factor  simulated / wall time of bench_stack's flight (the circle
                        mission, one lap, perfect sensors) flown by the same FlightCore
                        and Simulation in one process (experiments.sensor_flight, from
                        the same instance's start): the lockstep figure without sockets

    python -m bench.bench_core --out runs/bench_core.json
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from autopilot.control.config import load_controller
from autopilot.control.flatness import setpoint_from_flat
from autopilot.control.law import design_controller
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import load_vehicle
from bench.output import publish
from experiments.inprocess import paper_state
from experiments.reproduce_paper import quadpilot_trajectory
from experiments.sensor_flight import fly_with_sensors
from autopilot.messages import ImuSample
from sitl.dynamics import PlantConstants, hover_state, rk4_step
from sitl.motors import MotorModel

REPEATS = 7


def median_us(fn, calls: int, repeats: int = REPEATS) -> float:
    """Median over `repeats` batches of the mean time of one call [us]."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(samples)


def run(instance: int) -> dict:
    vehicle = load_vehicle()
    config = load_controller()
    consts = PlantConstants(vehicle)
    motors = MotorModel(vehicle.motor_time_constant_s, vehicle.rotor_speed_max_rad_s, 1e-3)
    x = hover_state((0.0, 0.0, 5.0))
    w = [vehicle.hover_rotor_speed_rad_s] * 4
    w_cmd = [vehicle.hover_rotor_speed_rad_s + 5.0] * 4
    controller, _ = design_controller(vehicle, config)
    mixer = InverseMixer(vehicle)
    traj, t_circle, _ = quadpilot_trajectory()
    t_probe = t_circle + 30.0
    X = paper_state(x)

    def setpoint():
        return setpoint_from_flat(traj.flat(t_probe), vehicle, time_s=t_probe)

    sp = setpoint()

    def cycle():
        mixer.mix(controller.update(X, setpoint()))

    figures = {
        "plant_rk4_step_us": median_us(lambda: rk4_step(x, w, w_cmd, 1e-3, consts, motors), 5000),
        "control_law_us": median_us(lambda: controller.update(X, sp), 5000),
        "mixer_us": median_us(lambda: mixer.mix(np.array([4.6, 0.01, -0.01, 0.001])), 5000),
        "setpoint_us": median_us(setpoint, 5000),
        "control_cycle_us": median_us(cycle, 5000),
    }
    figures.update(ekf_figures())
    walls, flown_s = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        log, _, _ = fly_with_sensors("perfect", seed=0, laps=1, instance=instance)
        walls.append(time.perf_counter() - t0)
        flown_s.append(float(log.time_s[-1]))
    figures["inprocess_flight_s"] = statistics.median(flown_s)
    figures["inprocess_wall_s_median"] = statistics.median(walls)
    figures["inprocess_real_time_factor"] = statistics.median(flown_s) / statistics.median(walls)
    figures["machine"] = {"python": platform.python_version(), "processor": platform.machine(),
                          "numpy": np.__version__}
    return figures


def ekf_figures() -> dict:
    """Costs of the EKF's steps, on a filter 8 s into a gps-profile flight."""
    _, est, _ = fly_with_sensors("gps", seed=0, duration_s=8.0)
    est._queue.clear()
    imu = est._last_imu
    clock = [imu.time_s]

    def predict():
        clock[0] += 0.004
        est.predict(ImuSample(clock[0], imu.accel_m_s2, imu.gyro_rad_s))

    figures = {}
    fix = est._last_gps
    p_then, _ = est._delayed(clock[0] - 0.1)
    z = tuple(p + d for p, d in zip(p_then, (0.1, -0.2, 0.05)))   # a plausible fix
    P0 = est.P.copy()

    def fresh(fuse):
        # The same measurement fused again and again would shrink P until the gate
        # refuses it (and a refusal costs less): every call starts from the same P.
        def call():
            est.P = P0.copy()
            fuse()
        return call

    fusions = {
        "gps_position": lambda: est._fuse_gps_position(z, clock[0] - 0.1, fix),
        "gps_velocity": lambda: est._fuse_gps_velocity(clock[0] - 0.1, fix),
        "baro": lambda: est._fuse_baro(est._last_baro),
        "mag": lambda: est._fuse_mag(est._last_mag)}
    for name, fuse in fusions.items():
        before = sum(s.accepted for s in est.stats.values())
        figures[f"ekf_fuse_{name}_us"] = median_us(fresh(fuse), 1000)
        if sum(s.accepted for s in est.stats.values()) == before:
            raise RuntimeError(f"benchmark fusion {name} was never accepted")
    est._queue.clear()
    figures["ekf_predict_us"] = median_us(predict, 2000)   # last: it dead-reckons on
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Benchmark the core hot path.")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_core.json"))
    parser.add_argument("--instance", type=int, default=9,
                        help="the in-process flight starts where bench_stack's instance "
                             "does (default 9, as bench_stack)")
    args = parser.parse_args(argv)
    figures = run(args.instance)
    publish(figures, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
