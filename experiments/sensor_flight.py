# sensor_flight.py - the simulator and the flight core in one process, no sockets
"""Fly the circle mission with simulated sensors through the autopilot's flight core.

The same code as the two-process stack minus UDP: ``sitl.server.Simulation`` packs each
frame's HIL messages, ``SimDecoder`` turns them into a SensorFrame, and
``autopilot.core.FlightCore`` (estimator, commander, navigator, mission executor, LQR,
mixer) answers it. The vehicle rests on the ground for `ground_s` (the estimator
initialises), then the commander is given the circle mission of ``make run``
(config/missions/circle.waypoints, its LOITER_TURNS set to `laps`: takeoff, the circle,
the paper's climb, land), Mission mode and the arm command, as a ground station would;
the flight ends when the vehicle has landed and disarmed. A deterministic bench for
estimator and control work, several times faster than lockstep.

Every frame is logged: truth (in the estimator's local frame), estimate, reference;
`observer(t, sim, estimator)` sees each frame too.

    python -m experiments.sensor_flight --sensors rtk --laps 2
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
import pymap3d

from autopilot import parameters
from autopilot.config import CONFIG_DIR
from autopilot.control.config import ControllerConfig, load_controller
from autopilot.core import FlightCore
from autopilot.estimation.select import EstimatorConfig, estimator_for_sensors
from autopilot.links.mavlink import mavlink
from autopilot.links.sim_link import SimDecoder
from autopilot.messages import StateEstimate
from autopilot.mission.items import MissionItem
from autopilot.vehicle.frames import frd_to_flu, quat_to_euler
from autopilot.vehicle.params import load_vehicle
from experiments.metrics import rms_by_axis
from gcs_scripts.fly_circle import DEFAULT_MISSION, prepare_circle_mission
from gcs_scripts.upload_mission import load_mission
from sitl.server import ARMED_FLAG, Simulation
from sitl.geodesy import instance_home
from sitl.sensors import load_sensor_config

__all__ = ["SensorFlight", "fly_with_sensors", "circle_mission"]

FRAME_S = 0.004            # the simulator's frame [s]
MAX_FLIGHT_S = 600.0       # a mission that has not landed by then is cut [s, simulated]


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
    reference_m: list = field(default_factory=list)       # NaN when none is flown
    armed: list = field(default_factory=list)
    saturated: list = field(default_factory=list)
    gps_bias_m: list = field(default_factory=list)        # the simulator's, in the last fix
    circle_from_s: float = math.nan    # start of lap 2 (the steady part)
    circle_to_s: float = math.nan      # end of the circle

    def arrays(self) -> None:
        for k, v in vars(self).items():
            if isinstance(v, list):
                setattr(self, k, np.asarray(v, dtype=float))


def circle_mission(laps: float) -> tuple[MissionItem, ...]:
    """``make run``'s circle mission with `laps` turns, as the autopilot holds it."""
    rows = prepare_circle_mission(load_mission(DEFAULT_MISSION), laps).items
    return tuple(MissionItem.from_mission_item(r) for r in rows)


def fly_with_sensors(profile: str = "rtk", seed: int = 0, laps: int = 2,
                     estimator: EstimatorConfig | None = None, ground_s: float = 5.0,
                     control_on_truth: bool = False, duration_s: float | None = None,
                     observer: Callable | None = None, gps_filter: Callable | None = None,
                     instance: int = 0, controller: ControllerConfig | None = None,
                     make_simulation: Callable | None = None):
    """Fly and return (SensorFlight, estimator, simulation).

    estimator: default the one `profile` is tuned for (config/estimator.toml's
    [tuning.PROFILE] when there is one, as ``fly_circle --spawn`` tells the autopilot).
    control_on_truth: the commander, the navigator and the LQR fly on the true state (so
    the estimate's error does not move the vehicle: the setting for Monte Carlo tests of
    the estimator alone); default the estimate. duration_s: stop here instead of once landed and disarmed.
    gps_filter: GpsFix -> GpsFix applied to each fix before the estimator (glitches).
    instance: start where ``python -m sitl --instance N`` starts (25 N m East of the
    circle's centre: the mission then begins with the flight there). controller: the
    law and weights (default config/controller.toml). make_simulation(vehicle, sensors,
    seed) -> Simulation: the world flown (default ``Simulation``; a study passes one
    with wind or a vehicle that differs from the autopilot's).
    """
    vehicle = load_vehicle()
    core = FlightCore(vehicle, controller or load_controller(),
                      estimator or estimator_for_sensors(profile),
                      parameters.defaults(CONFIG_DIR))
    sensors = load_sensor_config(profile)
    sensors = replace(sensors, home=instance_home(sensors.home, instance))
    sim = (make_simulation or Simulation)(vehicle, sensors, seed)
    home = sim.suite.config.home
    decoder = SimDecoder()
    est = core.estimator
    end_s = duration_s if duration_s is not None else ground_s + MAX_FLIGHT_S
    log = SensorFlight()
    offset = None              # home in the estimator's frame
    flown = False              # the mission was started (armed once)
    nan3 = (math.nan,) * 3
    while sim.frame * FRAME_S < end_s - 1e-9:
        frame = decoder.decode(sim.frame_datagram())   # the datagram the server sends
        if gps_filter is not None and frame.gps is not None:
            frame = replace(frame, gps=gps_filter(frame.gps))
        t = frame.imu.time_s
        x = sim.x
        core.estimate(frame)
        if offset is None and est.origin is not None:
            offset = np.array(pymap3d.geodetic2enu(home.lat_deg, home.lon_deg, home.alt_m,
                                                   *est.origin))
        truth_p = np.asarray(x[0:3]) + (offset if offset is not None else 0.0)
        truth = None
        if control_on_truth:
            e = est.estimate()
            truth = StateEstimate(t, tuple(truth_p), tuple(x[3:6]), tuple(x[6:10]),
                                  quat_to_euler(x[6:10]), tuple(x[10:13]), e.healthy)
        controls = core.control(frame, truth)
        armed = ARMED_FLAG if core.commander.armed else 0   # as the process answers
        core.supervise(frame, 0.0)                          # once the answer is out
        if not flown and t >= ground_s and core.commander.armable:
            flown = _start_mission(core, laps, log)
        elif flown and not core.commander.armed and duration_s is None:
            break
        sim.command(list(controls), armed)
        snap = core.snapshot(estimator_status=False)
        if truth is None:
            e = snap.estimate
        log.time_s.append(t)
        log.true_position_m.append(truth_p)
        log.true_velocity_m_s.append(x[3:6])
        log.true_quaternion.append(x[6:10])
        log.est_position_m.append(e.position_m)
        log.est_velocity_m_s.append(e.velocity_m_s)
        log.est_quaternion.append(e.quaternion)
        log.reference_m.append(nan3 if snap.reference is None
                               else tuple(snap.reference.position_m))
        log.armed.append(snap.armed)
        log.saturated.append(snap.saturated)
        log.gps_bias_m.append(sim.suite.gps.bias_enu_m)
        if observer is not None:
            observer(t, sim, est)
        sim.advance()
    log.arrays()
    return log, est, sim


def _start_mission(core: FlightCore, laps: int, log: SensorFlight) -> bool:
    """Upload, Mission mode, arm (PX4's order: the mission starts on arming)."""
    core.replace_mission(circle_mission(laps), 0)
    assert core.handle_command(mavlink.MAV_CMD_MISSION_START, [0.0] * 7) == \
        mavlink.MAV_RESULT_ACCEPTED
    if core.handle_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0] + [0.0] * 6) != \
            mavlink.MAV_RESULT_ACCEPTED:
        return False
    (circle,) = core.nav.mission.circles
    laps_s = circle.lap_start_times_s()
    log.circle_from_s = laps_s[1] if len(laps_s) > 1 else math.inf   # one lap: no steady part
    log.circle_to_s = circle.end_time_s
    return True


def true_imu_bias_flu(sim: Simulation) -> tuple[np.ndarray, np.ndarray]:
    """The simulated IMU's current (accel [m/s^2], gyro [rad/s]) bias in body FLU."""
    b = sim.suite.imu.bias
    return np.array(frd_to_flu(b[0:3])), np.array(frd_to_flu(b[3:6]))


def summary(log: SensorFlight) -> dict:
    """Tracking (true - reference) RMS over the steady part, estimator (estimate - true)
    RMS while armed, and the GPS bias's RMS over the steady part: the floor of the
    tracking, since an estimator that trusts the GPS takes its bias for position."""
    steady = (log.time_s >= log.circle_from_s) & (log.time_s <= log.circle_to_s)
    flying = log.armed > 0
    return {
        "tracking_rms_m": rms_by_axis(log.true_position_m[steady] - log.reference_m[steady]),
        "estimator_rms_m": rms_by_axis(log.est_position_m[flying] - log.true_position_m[flying]),
        "gps_bias_rms_m": rms_by_axis(log.gps_bias_m[steady]),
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
                                   estimator_for_sensors(args.sensors, override_type=args.estimator),
                                   control_on_truth=args.truth_control)
    for k, v in summary(log).items():
        print(f"{k:20s} {v}")
    for name, s in getattr(est, "stats", {}).items():
        print(f"{name:10s} accepted {s.accepted:6d} rejected {s.rejected:4d} "
              f"mean NIS/dof {s.nis_sum / max(s.nis_dof, 1):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
