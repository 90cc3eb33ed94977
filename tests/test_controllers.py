"""The laws besides the paper's LQR, through the flight core: the LQI (``--controller
lqi``: the discrete LQR on the model as flown with integrators of the position error,
autopilot.control.delay_lqr with ``type = "lqi"``) and the PID cascade (``--controller
pid``: autopilot.control.pid_cascade, whose own design tests are tests/test_pid_cascade.py).

The reference figures are hand calculations: the paper's LQR holds a vehicle 20 % heavier
than it believes 0.2 m g / K_z below its reference (K_z = 31.62 N/m, the paper's thrust
gain on z: 29.0 mm), and an integrator leaves no steady error at all.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import experiments.sensor_flight as sensor_flight
from autopilot.config import ConfigError
from autopilot.control.config import load_controller
from autopilot.control.delay_lqr import (INTEGRAL_LIMIT_M_S, DelayedLqrController,
                                         _sampled_plant, design_for_delay)
from autopilot.control.law import design_controller
from autopilot.messages import Setpoint
from autopilot.vehicle.params import load_vehicle
from sitl.server import Simulation

VEHICLE = load_vehicle()
LQI = replace(load_controller(), type="lqi")
HOVER = Setpoint(0.0, np.zeros(12), np.zeros(4))


def test_the_integrators_are_weighted_into_a_one_second_mode():
    # GIVEN the LQI for no delay
    design = design_for_delay(VEHICLE, LQI, 0, 0)
    assert design.integrators and design.K.shape == (4, 19) and design.robust
    # THEN its slowest mode (the integrators) decays at ~1 1/s: radius exp(-1.06 h)
    assert design.worst_radius == pytest.approx(np.exp(-1.06 * 0.004), abs=2e-5)


def test_a_steady_force_leaves_no_steady_error_with_integrators():
    # GIVEN the sampled linear plant pushed down by 20 % of the weight (a heavier vehicle)
    phi, gamma = _sampled_plant(VEHICLE, LQI.rate_hz)
    weight = VEHICLE.mass_kg * VEHICLE.gravity_m_s2
    push = np.array([-0.2 * weight, 0.0, 0.0, 0.0])
    law = DelayedLqrController(design_for_delay(VEHICLE, LQI, 0, 0))
    z = np.zeros(16)
    for k in range(5000):                    # 20 s
        u = law.update(z[:12].copy(), HOVER, k)
        law.sent(u, HOVER)
        z = phi @ z + gamma @ (u + push)
    # THEN the height error is gone (the paper's K would hold it 29 mm low)
    paper_sag_m = 0.2 * weight / design_controller(VEHICLE, LQI)[0].K[0, 2]
    assert paper_sag_m == pytest.approx(0.0290, abs=2e-4)
    assert abs(z[2]) < 1e-4
    # AND the z integral carries the missing thrust: at rest u_T = 0.2 m g, the
    # controller's model of the motors w_T = u_T, so u_T = -K_wT w_T - K_iz i_z gives
    # i_z = -0.2 m g (1 + K_wT) / K_iz
    k = law.design.K
    assert law.integrals_m_s[2] == pytest.approx(-0.2 * weight * (1 + k[0, 12]) / k[0, -1],
                                                 rel=1e-3)


def test_the_integrators_hold_still_when_told_and_stay_bounded():
    law = DelayedLqrController(design_for_delay(VEHICLE, LQI, 0, 0))
    x = np.zeros(12)
    x[2] = -5.0                               # far below the reference
    law.sent(law.update(x, HOVER, 0), HOVER, integrate=False)   # saturated, on the ground
    assert law.integrals_m_s == (0.0, 0.0, 0.0)
    for k in range(1, 1000):
        law.sent(law.update(x, HOVER, k), HOVER)
    assert law.integrals_m_s[2] == -INTEGRAL_LIMIT_M_S
    law.reset()
    assert law.integrals_m_s == (0.0, 0.0, 0.0)


def test_the_controller_type_is_checked_and_overridable(tmp_path):
    text = (load_controller.__globals__["CONFIG_DIR"] / "controller.toml").read_text()
    bad = tmp_path / "controller.toml"
    bad.write_text(text.replace('type = "lqr"', 'type = "mpc"'))
    with pytest.raises(ConfigError, match="controller.type"):
        load_controller(bad)
    assert load_controller(bad, "lqi").type == "lqi"


def fly_heavier(kind: str, mass_scale: float) -> dict:
    """The circle (2 laps, perfect sensors) in-process, the flown vehicle `mass_scale`
    times as heavy as the one the autopilot believes in; the steady tracking RMS [m].
    The law alone: without the disturbance observer's feedforward (on in
    controller.toml since it became the default; tests/test_disturbance.py flies it)."""
    def heavier(vehicle, sensors, seed):
        return Simulation(replace(vehicle, mass_kg=vehicle.mass_kg * mass_scale), sensors, seed)
    log, _, _ = sensor_flight.fly_with_sensors(
        "perfect", laps=2,
        controller=replace(load_controller(), type=kind, disturbance_feedforward=False),
        make_simulation=heavier)
    return sensor_flight.summary(log)["tracking_rms_m"]


def test_a_heavier_vehicle_sags_under_the_lqr_and_not_under_the_lqi():
    # GIVEN the circle flown in-process with the vehicle 20 % heavier than configured
    lqr = fly_heavier("lqr", 1.2)
    lqi = fly_heavier("lqi", 1.2)
    print(f"+20 % mass, steady RMS z: lqr {1e3 * lqr['z']:.2f} mm, lqi {1e3 * lqi['z']:.2f} mm; "
          f"xyz: lqr {1e3 * lqr['xyz']:.2f} mm, lqi {1e3 * lqi['xyz']:.2f} mm")
    # THEN the paper's LQR holds it the hand-computed 29.0 mm low (5 % for the climb's
    # and the circle's own small errors: 29.13 mm measured), the LQI within 1 mm
    assert lqr["z"] == pytest.approx(0.0290, rel=0.05)
    assert lqi["z"] < 1e-3
    assert lqi["xyz"] < 5e-3      # measured 3.27 mm


def test_a_weight_changed_by_parameter_redesigns_the_lqi(tmp_path):
    from autopilot import parameters
    from autopilot.config import CONFIG_DIR
    from autopilot.core import FlightCore
    from autopilot.estimation.select import load_estimator_config
    values = parameters.defaults(CONFIG_DIR)
    core = FlightCore(VEHICLE, LQI, load_estimator_config(), values)
    before = core.delayed.design.K.copy()
    assert before.shape == (4, 19)           # the LQI flies from the start, no delay
    # WHEN the z weight is doubled by PARAM_SET THEN the LQI's gain on z grows with it
    assert core.apply_parameter("LQR_Q_PZ", {**values, "LQR_Q_PZ": 20.0}) is None
    after = core.delayed.design.K
    assert after.shape == (4, 19) and after[0, 2] > before[0, 2]
    # AND a weight no design takes is refused, the gain kept
    assert core.apply_parameter("LQR_R_T", {**values, "LQR_R_T": 0.0}) is not None
    np.testing.assert_array_equal(core.delayed.design.K, after)


def test_the_pid_cascade_flies_the_mission_through_the_flight_core():
    # GIVEN --controller pid (autopilot.control.pid_cascade, wired into the FlightCore)
    nominal = fly_heavier("pid", 1.0)
    heavy = fly_heavier("pid", 1.2)
    print(f"pid: nominal RMS xyz {1e3 * nominal['xyz']:.2f} mm; +20 % mass: z "
          f"{1e3 * heavy['z']:.2f} mm, xyz {1e3 * heavy['xyz']:.2f} mm")
    # THEN it tracks the circle (measured 2.55 mm, the LQR's 3.47 mm), and its velocity
    # integrator takes up the wrong mass in height (measured 0.23 mm; the paper's LQR
    # sags 29 mm); the heavier vehicle lags in x, y until the horizontal velocity
    # integrators catch up (measured 21.9 mm xyz)
    assert nominal["xyz"] < 5e-3
    assert heavy["z"] < 1e-3 and heavy["xyz"] < 0.05


def test_on_the_true_state_the_papers_law_leaves_no_residual_of_the_motor_lag():
    # GIVEN perfect sensors, the paper's LQR (with its flatness feedforward, without the
    # disturbance observer's) fed the true state instead of the estimate, and the
    # simulator's 20 ms motor lag in the loop. (The observer would take the EKF's
    # accelerometer bias, 0.01 m/s^2 off on this flight, with the true attitude it is
    # not consistent with: 1.6 mm.)
    log, _, _ = sensor_flight.fly_with_sensors(
        "perfect", seed=0, laps=2, control_on_truth=True,
        controller=replace(load_controller(), disturbance_feedforward=False))
    # WHEN it flies the circle, THEN from lap 2 on it tracks to within 0.1 mm (measured
    # 0.017 mm): the lag needs no feedforward of its own, and the 2.8-3.2 mm flown on the
    # estimate is the estimator's error (HIL_GPS's 1e-7 deg steps are 11 mm North,
    # 7.5 mm East), not the law's
    steady = sensor_flight.summary(log)["tracking_rms_m"]
    assert steady["xyz"] < 1e-4
