# sensor_flight.py - the simulator's sensors, the estimator and the LQR in one process
"""Fly the circle with simulated sensors and an estimator in the loop, without sockets.

The same pieces as the two-process stack (``sitl.server.Simulation`` packs each frame's
HIL messages, ``SimDecoder`` turns them into samples, the estimator and the LQR
answer) minus UDP, the commander and the mission protocol: a deterministic bench for
estimator work, a few times faster than lockstep. The vehicle rests on the ground for
`ground_s` (the estimator initialises), then flies ``reproduce_paper``'s quadpilot
trajectory (takeoff, line to the circle, `laps` turns) about where it rested.

Every frame is logged: truth (in the estimator's local frame), estimate, reference, the
filter's covariance diagonal and the IMU's true biases; `observer(t, sim, estimator)`
sees each frame too.

    python -m experiments.sensor_flight --sensors rtk --laps 2
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import pymap3d

from autopilot.control.config import load_controller
from autopilot.control.flatness import setpoint_from_flat
from autopilot.control.law import design_controller
from autopilot.estimation.select import EstimatorConfig, load_estimator_config, make_estimator
from autopilot.links.sim_link import SimDecoder
from autopilot.vehicle.frames import frd_to_flu, quat_to_euler
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import load_vehicle
from experiments.metrics import rms_by_axis
from experiments.reproduce_paper import quadpilot_trajectory
from sitl.server import ARMED_FLAG, Simulation
from sitl.sensors import load_sensor_config

__all__ = ["SensorFlight", "fly_with_sensors"]


@dataclass
class SensorFlight:
    """Per-frame log (numpy arrays after `fly_with_sensors`)."""

    time_s: list = field(default_factory=list)
    true_position_m: list = field(default_factory=list)   # estimator's local ENU
    true_velocity_m_s: list = field(default_factory=list)
    true_quaternion: list = field(default_factory=list)
    est_position_m: list = field(default_factory=list)
    est_velocity_m_s: list = field(default_factory=list)
    est_quaternion: list = field(default_factory=list)
    reference_m: list = field(default_factory=list)       # NaN on the ground
    armed: list = field(default_factory=list)
    saturated: list = field(default_factory=list)
    circle_from_s: float = math.nan    # start of lap 2 (the steady part)

    def arrays(self) -> None:
        for k, v in vars(self).items():
            if isinstance(v, list):
                setattr(self, k, np.asarray(v, dtype=float))


def fly_with_sensors(profile: str = "rtk", seed: int = 0, laps: int = 2,
                     estimator: EstimatorConfig | None = None, ground_s: float = 5.0,
                     control_on_truth: bool = False, duration_s: float | None = None,
                     observer: Callable | None = None, gps_filter: Callable | None = None):
    """Fly and return (SensorFlight, estimator, simulation).

    control_on_truth: the LQR gets the true state (so every seed flies the same path,
    the setting for Monte Carlo tests of the estimator alone); default the estimate.
    duration_s: stop here instead of after the trajectory.
    gps_filter: GpsFix -> GpsFix applied to each fix before the estimator (glitches).
    """
    vehicle = load_vehicle()
    ctl_cfg = load_controller()
    controller, _ = design_controller(vehicle, ctl_cfg)
    mixer = InverseMixer(vehicle)
    sim = Simulation(vehicle, load_sensor_config(profile), seed)
    home = sim.suite.config.home
    decoder = SimDecoder()
    est = make_estimator(estimator or load_estimator_config(), vehicle.gravity_m_s2)
    traj, _, t_lap2 = quadpilot_trajectory(laps)
    end_s = duration_s if duration_s is not None else ground_s + traj.end_time_s + 1.0
    log = SensorFlight(circle_from_s=ground_s + t_lap2)
    offset = start = None          # home in the estimator's frame; where it took off
    k_omega = 1.0 / vehicle.rotor_speed_max_rad_s
    while sim.frame * 0.004 < end_s - 1e-9:
        frame = None
        for datagram in sim.datagrams():
            frame = decoder.decode(datagram) or frame
        est.predict(frame.imu)
        if frame.gps is not None:
            est.update_gps(gps_filter(frame.gps) if gps_filter else frame.gps)
        if frame.baro is not None:
            est.update_baro(frame.baro)
        if frame.mag is not None:
            est.update_mag(frame.mag)
        e = est.estimate()
        t = frame.imu.time_s
        x = sim.x
        if offset is None and est.origin is not None:
            offset = np.array(pymap3d.geodetic2enu(home.lat_deg, home.lon_deg, home.alt_m,
                                                   *est.origin))
        truth_p = np.asarray(x[0:3]) + (offset if offset is not None else 0.0)
        ref = (math.nan,) * 3
        armed = t >= ground_s and e.healthy
        saturated = False
        if armed:
            if start is None:
                # The reference starts where the controller believes the vehicle is: a
                # step there would tip it over on the ground (the LQR has no tilt limit).
                start = truth_p if control_on_truth else np.asarray(e.position_m)
            flat = traj.flat(t - ground_s)
            flat = replace(flat, position_m=flat.position_m + start)
            sp = setpoint_from_flat(flat, vehicle, time_s=t,
                                    attitude_ff=ctl_cfg.attitude_feedforward,
                                    thrust_ff=ctl_cfg.thrust_feedforward)
            state = e.state_vector()
            if control_on_truth:
                state = np.array([*truth_p, *x[3:6], *quat_to_euler(x[6:10]), *x[10:13]])
            mixed = mixer.mix(controller.update(state, sp))
            saturated = mixed.saturated
            sim.command([w * k_omega for w in mixed.omega_rad_s.tolist()], ARMED_FLAG)
            ref = tuple(flat.position_m)
        else:
            sim.command([0.0] * 4, 0)
        log.time_s.append(t)
        log.true_position_m.append(truth_p)
        log.true_velocity_m_s.append(x[3:6])
        log.true_quaternion.append(x[6:10])
        log.est_position_m.append(e.position_m)
        log.est_velocity_m_s.append(e.velocity_m_s)
        log.est_quaternion.append(e.quaternion)
        log.reference_m.append(ref)
        log.armed.append(armed)
        log.saturated.append(saturated)
        if observer is not None:
            observer(t, sim, est)
        sim.advance()
    log.arrays()
    return log, est, sim


def true_imu_bias_flu(sim: Simulation) -> tuple[np.ndarray, np.ndarray]:
    """The simulated IMU's current (accel [m/s^2], gyro [rad/s]) bias in body FLU."""
    b = sim.suite.imu.bias
    return np.array(frd_to_flu(b[0:3])), np.array(frd_to_flu(b[3:6]))


def summary(log: SensorFlight) -> dict:
    """Tracking (true - reference) and estimator (estimate - true) RMS, steady part."""
    steady = log.time_s >= log.circle_from_s
    flying = log.armed > 0
    return {
        "tracking_rms_m": rms_by_axis(log.true_position_m[steady] - log.reference_m[steady]),
        "estimator_rms_m": rms_by_axis(log.est_position_m[flying] - log.true_position_m[flying]),
        "saturated_fraction": float(np.mean(log.saturated[flying])) if flying.any() else 0.0,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.sensor_flight")
    parser.add_argument("--sensors", default="rtk")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--laps", type=int, default=2, help="at least 2 (lap 2 on is steady)")
    parser.add_argument("--estimator", default=None, help="ekf or complementary")
    parser.add_argument("--truth-control", action="store_true",
                        help="the LQR flies on the true state (estimator open loop)")
    args = parser.parse_args(argv)
    log, est, _ = fly_with_sensors(args.sensors, args.seed, args.laps,
                                   load_estimator_config(override_type=args.estimator),
                                   control_on_truth=args.truth_control)
    for k, v in summary(log).items():
        print(f"{k:20s} {v}")
    for name, s in getattr(est, "stats", {}).items():
        print(f"{name:10s} accepted {s.accepted:6d} rejected {s.rejected:4d} "
              f"mean NIS/dof {s.nis_sum / max(s.nis_dof, 1):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
