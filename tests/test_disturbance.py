"""The disturbance observer (autopilot/control/disturbance.py) against hand calculations,
and its feedforward through the flight core (controller.toml ``feedforward.disturbance``).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import experiments.sensor_flight as sensor_flight
from autopilot.control.config import load_controller
from autopilot.control.disturbance import TIME_CONSTANT_S, DisturbanceObserver
from autopilot.control.flatness import thrust_attitude_rates
from autopilot.control.trajectory import FlatOutput
from autopilot.vehicle.params import load_vehicle
from experiments.robustness import Case, fly_run
from sitl.server import Simulation
from sitl.wind import Mismatch, World

VEHICLE = load_vehicle()
M, G = VEHICLE.mass_kg, VEHICLE.gravity_m_s2
DRAG = VEHICLE.drag_n_per_m_s
DT = 0.004                      # the 250 Hz frame [s]
LEVEL = (1.0, 0.0, 0.0, 0.0)          # body FLU -> world ENU (w, x, y, z)
ZERO = (0.0, 0.0, 0.0)


def _hovering(thrust_n: float = M * G) -> DisturbanceObserver:
    """An observer whose motor model has settled on `thrust_n`."""
    obs = DisturbanceObserver(M, DRAG, VEHICLE.motor_time_constant_s, G)
    obs.thrust_sent(thrust_n, DT)
    return obs


def test_a_steady_push_is_found_with_the_filters_time_constant():
    # GIVEN a level hover at the weight's thrust and a 0.5 N push East (a wind's drag):
    # the accelerometer reads (0.5 / m, 0, g)
    obs = _hovering()
    push = 0.5 / M
    f = (push, 0.0, G)
    frames = round(TIME_CONSTANT_S / DT)
    for _ in range(frames):
        obs.thrust_sent(M * G, DT)
        d = obs.update(DT, f, ZERO, LEVEL, ZERO, True)
    # THEN after one time constant it holds 1 - 1/e of the push, and nothing else
    assert d[0] == pytest.approx(push * (1.0 - math.exp(-1.0)), rel=1e-9)
    assert d[1] == 0.0 and d[2] == pytest.approx(0.0, abs=1e-12)
    for _ in range(50 * frames):
        obs.update(DT, f, ZERO, LEVEL, ZERO, True)
    assert obs.value[0] == pytest.approx(push, rel=1e-9)


def test_a_heavier_vehicle_is_a_sixth_of_g_down():
    # GIVEN a vehicle 20 % heavier than believed, sent the believed weight's thrust:
    # the accelerometer reads T / (1.2 m) = g / 1.2 along body z
    obs = _hovering()
    for _ in range(5000):
        obs.update(DT, (0.0, 0.0, G / 1.2), ZERO, LEVEL, ZERO, True)
    # THEN the missing acceleration is g / 1.2 - g = -g / 6
    assert obs.value[2] == pytest.approx(-G / 6.0, rel=1e-9)


@pytest.mark.parametrize("delay_frames", [0, 5])
def test_what_the_model_knows_is_no_disturbance(delay_frames):
    # GIVEN flying at 3 m/s North, the model's linear drag in the accelerometer, the
    # estimator's accelerometer bias in the sample, and a thrust step the motors follow
    # with their lag (the model's) after the loop's delay, yawed 90 deg (body x is
    # world North)
    obs = _hovering()
    obs.delay_frames = delay_frames
    tau = VEHICLE.motor_time_constant_s
    on_the_way = [M * G] * delay_frames
    yawed = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    v = (0.0, 3.0, 0.0)
    bias = (0.1, -0.2, 0.05)
    thrust = M * G
    for k in range(500):
        drag_body_x = -DRAG * 3.0 / M          # the North drag, along body x
        f = (drag_body_x + bias[0], bias[1], thrust / M + bias[2])
        # (the sample sees the thrust of the commands before it: update, then send)
        d = obs.update(DT, f, bias, yawed, v, True)
        assert max(abs(c) for c in d) < 1e-9, k
        sent = M * G if k < 100 else 1.3 * M * G
        obs.thrust_sent(sent, DT)
        on_the_way.append(sent)
        # the rotors' thrust over the frame: a first-order lag under a zero-order hold
        thrust += (1.0 - math.exp(-DT / tau)) * (on_the_way.pop(0) - thrust)


def test_it_cancels_only_in_the_air_and_only_so_much():
    obs = _hovering()
    # on the ground the ground's push is no disturbance: nothing held
    assert obs.update(DT, (5.0, 0.0, 2 * G), ZERO, LEVEL, ZERO, False) == ZERO
    # a wild accelerometer asks for at most a 35 deg tilt and half of g
    for _ in range(5000):
        obs.update(DT, (1e3, 1e3, 1e3), ZERO, LEVEL, ZERO, True)
    x, y, z = obs.value
    assert math.hypot(x, y) == pytest.approx(G * math.tan(math.radians(35.0)))
    assert z == 0.5 * G
    # a sample that is not finite is skipped, the estimate held
    assert obs.update(DT, (math.nan, 0.0, G), ZERO, LEVEL, ZERO, True) == (x, y, z)
    # before the motors were sent anything there is no thrust to compare with
    fresh = DisturbanceObserver(M, DRAG, VEHICLE.motor_time_constant_s, G)
    assert fresh.update(DT, (5.0, 0.0, G), ZERO, LEVEL, ZERO, True) == ZERO
    obs.reset()
    assert obs.update(DT, (5.0, 0.0, G), ZERO, LEVEL, ZERO, True) == ZERO


def test_it_holds_what_it_knows_while_the_mixer_gives_up_part_of_the_command():
    # GIVEN an observer that has found a steady push East of 0.1 g
    obs = _hovering()
    for _ in range(5000):
        obs.update(DT, (0.1 * G, 0.0, G), ZERO, LEVEL, ZERO, True)
    held = obs.value
    assert held[0] == pytest.approx(0.1 * G, rel=1e-9)
    # WHEN the push doubles while the mixer saturates THEN d_hat does not follow it
    for _ in range(100):
        assert obs.update(DT, (0.2 * G, 0.0, G), ZERO, LEVEL, ZERO, True, hold=True) == held
    # AND once the mixer delivers again it does, with the filter's time constant
    frames = round(TIME_CONSTANT_S / DT)
    for _ in range(frames):
        d = obs.update(DT, (0.2 * G, 0.0, G), ZERO, LEVEL, ZERO, True)
    assert d[0] == pytest.approx(0.1 * G + 0.1 * G * (1.0 - math.exp(-1.0)), rel=1e-9)
    # AND on the ground it is zero, hold or not
    assert obs.update(DT, (0.2 * G, 0.0, G), ZERO, LEVEL, ZERO, False, hold=True) == ZERO


def test_the_feedforward_tilts_into_a_push_as_far_as_it_pushes():
    # GIVEN hover at yaw 0 and a push of 0.1 g East (ENU x)
    hover = FlatOutput(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0, 0.0)
    thrust, (phi, theta, _), _ = thrust_attitude_rates(hover, VEHICLE, (0.1 * G, 0.0, 0.0))
    # THEN the motors lean against it, toward -x by atan(0.1) (R = Rz Ry Rx takes body
    # z to (sin theta, 0, cos theta): a negative pitch), at a thrust of m g sqrt(1.01)
    assert theta == pytest.approx(-math.atan(0.1))
    assert phi == pytest.approx(0.0, abs=1e-12)
    assert thrust == pytest.approx(M * G * math.sqrt(1.01))


def _heavier(vehicle, sensors, seed):
    return Simulation(replace(vehicle, mass_kg=vehicle.mass_kg * 1.2), sensors, seed)


def test_the_papers_lqr_with_it_does_not_sag_under_a_heavier_vehicle():
    # GIVEN the paper's LQR, perfect sensors, the flown vehicle 20 % heavier
    config = replace(load_controller(), type="lqr", disturbance_feedforward=True)
    log, _, _ = sensor_flight.fly_with_sensors("perfect", laps=2, controller=config,
                                               make_simulation=_heavier)
    steady = sensor_flight.summary(log)["tracking_rms_m"]
    print(f"lqr+dob, +20 % mass: RMS z {1e3 * steady['z']:.2f} mm, xyz "
          f"{1e3 * steady['xyz']:.2f} mm")
    # THEN the 29.0 mm it sags without (tests/test_controllers.py) is gone: its
    # residual is the filter's lag of a steady push, nothing (measured below 1 mm)
    assert steady["z"] < 1e-3
    assert steady["xyz"] < 5e-3


def test_the_combined_world_is_flown_as_close_as_the_nominal_one():
    # GIVEN issue 12's combined case (rtk, +20 % mass, a 5 m/s wind, light turbulence),
    # seed 0, the paper's LQR with and without the observer's feedforward
    without = fly_run("lqr", "combined", 0)["rms_error_steady_m"]["xyz"]
    with_it = fly_run("lqr+dob", "combined", 0)["rms_error_steady_m"]["xyz"]
    nominal = fly_run("lqr", "nominal", 0)["rms_error_steady_m"]["xyz"]
    print(f"combined, seed 0: lqr {1e3 * without:.1f} mm, lqr+dob {1e3 * with_it:.1f} mm; "
          f"nominal lqr {1e3 * nominal:.1f} mm")
    # THEN it meets issue 12's 0.10 m (measured 40.8 mm against 426 mm without), and
    # flies the combined world within 25 % of the nominal one (measured 37.0 mm): what
    # is left is the GPS's, not the wind's
    assert with_it < 0.10
    assert with_it < without / 5.0
    assert with_it < 1.25 * nominal


def test_a_vehicle_at_its_thrust_limit_in_a_strong_wind_is_not_swung_into_the_ground():
    # GIVEN 30 % heavier than believed (thrust-to-weight 1.54) in an 8 m/s wind with
    # light turbulence, rtk, seed 0, armed at 3 s: the world where the observer, following
    # the drag its own tilt made while the rotors were at their limits, swung the
    # attitude 15-47 deg and hit the ground 12 s after arming
    world = World(wind_ned_m_s=(8.0, 0.0, 0.0), turbulence="light",
                  mismatch=Mismatch(mass_scale=1.3))
    config = replace(load_controller(), type="lqr", disturbance_feedforward=True)
    log, _, _ = sensor_flight.fly_with_sensors("rtk", 0, 2, controller=config, ground_s=3.0,
                                               make_simulation=Case(world=world).simulation)
    steady = sensor_flight.summary(log)["tracking_rms_m"]["xyz"]
    flying = log.armed > 0
    print(f"30 % heavy, 8 m/s: armed until {log.time_s[flying][-1]:.1f} s, circle "
          f"{log.circle_from_s:.1f}-{log.circle_to_s:.1f} s, RMS {1e3 * steady:.1f} mm")
    # THEN holding d_hat while the mixer saturates keeps it flying: it flies both laps
    # and lands (disarmed after the circle), and tracks inside issue 12's 0.10 m
    # (measured 39.3 mm)
    assert log.time_s[flying][-1] > log.circle_to_s
    assert np.min(log.true_position_m[(log.time_s >= log.circle_from_s)
                                      & (log.time_s <= log.circle_to_s), 2]) > 0.5
    assert steady < 0.10
