"""The failsafe monitor (autopilot/failsafe.py) and the commander carrying its actions out:
each condition against its PX4 parameter's threshold and timing, the action its
parameters choose, the pilot's override, arming refusals, flight termination."""
import dataclasses
import math
import types

import numpy as np
import pytest

from autopilot import parameters
from autopilot.commander import Commander, CommanderSettings
from autopilot.config import CONFIG_DIR
from autopilot.control.config import load_controller
from autopilot.core import FlightCore
from autopilot.estimation.select import load_estimator_config
from autopilot.failsafe import (ACTUATOR_S, IMU_LOSS_S, Action, Condition,
                                FailsafeMonitor, FailsafeSettings, Situation)
from autopilot.links.mavlink import mavlink as M
from autopilot.messages import StateEstimate
from autopilot.modes import FlightMode
from autopilot.navigator import Navigator, NavigatorSettings
from autopilot.vehicle.params import load_vehicle

NAN = float("nan")
DT = 0.004                  # one simulator frame [s]


def estimate(t=0.0, position=(0.0, 0.0, 5.0), euler=(0.0, 0.0, 0.0), healthy=True):
    return StateEstimate(t, position, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), euler,
                         (0.0, 0.0, 0.0), healthy)


def situation(t=0.0, *, wall=None, heard=None, armed=True, in_air=True, mission=False,
              imu=True, est=None, battery=None, home=(0.0, 0.0, 0.0)):
    return Situation(t, t if wall is None else wall, heard, armed, in_air, mission, imu,
                     est if est is not None else estimate(t), home, battery)


def run(monitor, t0, t1, est_at=None, **kw):
    """Frames from t0 to t1 [s] (the estimate est_at(t)); every trigger seen, with the
    frame time it came at."""
    seen = []
    for k in range(round((t1 - t0) / DT) + 1):
        t = t0 + k * DT
        est = est_at(t) if est_at is not None else None
        seen += [(t, tr) for tr in monitor.update(situation(t, est=est, **kw))]
    return seen


# -- datalink ---------------------------------------------------------------------------
def test_datalink_loss_after_com_dl_loss_t_returns_and_regaining_clears_it():
    m = FailsafeMonitor()          # COM_DL_LOSS_T 10 s, NAV_DLL_ACT 2 (Return)
    # GIVEN no ground station ever heard: no loss, however long
    assert m.update(situation(100.0, wall=100.0)) == []
    # WHEN one was heard at wall 0: still fine at exactly 10 s, lost just after
    assert m.update(situation(1.0, wall=10.0, heard=0.0)) == []
    (trigger,) = m.update(situation(1.1, wall=10.01, heard=0.0))
    assert (trigger.condition, trigger.action) == (Condition.DATALINK, Action.RETURN)
    assert trigger.text == "Datalink lost: return" and len(trigger.text) <= 50
    # THEN it fires once while it lasts, clears when a heartbeat comes, fires again
    assert m.update(situation(1.2, wall=20.0, heard=0.0)) == []
    assert m.update(situation(1.3, wall=20.1, heard=20.0)) == [] and not m.active
    assert m.regained == [Condition.DATALINK]
    assert len(m.update(situation(1.4, wall=30.2, heard=20.0))) == 1


@pytest.mark.parametrize("act, action", [(0, Action.WARN), (1, Action.HOLD), (3, Action.LAND)])
def test_nav_dll_act_chooses_the_action(act, action):
    m = FailsafeMonitor(FailsafeSettings(datalink_action=act))
    (trigger,) = m.update(situation(wall=11.0, heard=0.0))
    assert trigger.action is action


def test_com_dll_except_bit_0_lets_a_mission_fly_on_and_on_the_ground_it_only_warns():
    m = FailsafeMonitor(FailsafeSettings(datalink_exceptions=1))
    (trigger,) = m.update(situation(wall=11.0, heard=0.0, mission=True))
    assert trigger.action is Action.WARN
    m = FailsafeMonitor()
    (trigger,) = m.update(situation(wall=11.0, heard=0.0, in_air=False))
    assert trigger.action is Action.WARN


# -- battery ----------------------------------------------------------------------------
def test_battery_levels_warn_return_and_land_and_never_go_back():
    m = FailsafeMonitor()          # 0.15 / 0.07 / 0.05, COM_LOW_BAT_ACT 3
    assert run(m, 0.0, 2.0, battery=0.151) == []
    # each level counts once the readings have stayed at or below it for 1 s
    (t_low, low), = run(m, 2.004, 4.0, battery=0.15)
    (t_crit, crit), = run(m, 4.004, 6.0, battery=0.07)
    assert (t_low, t_crit) == (pytest.approx(3.004), pytest.approx(5.004))
    # a sagging voltage that recovers under a lighter load changes nothing
    assert run(m, 6.004, 8.0, battery=0.2) == []
    (_, emergency), = run(m, 8.004, 10.0, battery=0.05)
    assert [(t.condition, t.action) for t in (low, crit, emergency)] == [
        (Condition.BATTERY_LOW, Action.WARN), (Condition.BATTERY_CRITICAL, Action.RETURN),
        (Condition.BATTERY_EMERGENCY, Action.LAND)]
    assert crit.text == "Battery critical: 7%, returning"
    assert m.arming_refusal() == "battery critical"


@pytest.mark.parametrize("act, critical, emergency", [
    (0, Action.WARN, Action.WARN), (2, Action.LAND, Action.LAND)])
def test_com_low_bat_act_chooses_the_actions(act, critical, emergency):
    m = FailsafeMonitor(FailsafeSettings(low_battery_action=act))
    (_, c), = run(m, 0.0, 1.5, battery=0.06)
    (_, e), = run(m, 1.504, 3.0, battery=0.01)
    assert (c.action, e.action) == (critical, emergency)


def test_one_glitched_battery_reading_latches_nothing():
    # GIVEN a pack at 99 % whose monitor once reads 0 % (a glitch the fuzz harness sent:
    # it latched "Battery emergency" for the rest of the run)
    m = FailsafeMonitor()
    assert run(m, 0.0, 0.996, battery=0.99) == []
    assert run(m, 1.0, 1.096, battery=0.0) == []          # one 10 Hz sample's frames
    assert run(m, 1.1, 5.0, battery=0.99) == []
    assert m.arming_refusal() is None and not m.active


def test_a_battery_without_a_charge_reading_is_no_condition():
    m = FailsafeMonitor()
    assert m.update(situation(battery=NAN)) == [] and m.update(situation(battery=None)) == []


# -- position ---------------------------------------------------------------------------
def test_position_invalid_for_com_pos_fs_delay_lands_without_position():
    m = FailsafeMonitor()          # COM_POS_FS_DELAY 1 s
    seen = run(m, 0.0, 2.0, est_at=lambda t: estimate(t, healthy=False))
    (t, trigger), = seen
    assert t == pytest.approx(1.0, abs=DT / 2)
    assert (trigger.condition, trigger.action) == (Condition.POSITION, Action.DESCEND)
    # a valid position clears it, and the next loss waits its full delay again
    m.update(situation(2.1))
    assert Condition.POSITION not in m.active
    assert run(m, 2.2, 3.1, est_at=lambda t: estimate(t, healthy=False)) == []


def test_position_loss_on_the_ground_is_no_condition():
    m = FailsafeMonitor()
    assert run(m, 0.0, 3.0, in_air=False, est_at=lambda t: estimate(t, healthy=False)) == []


# -- geofence ---------------------------------------------------------------------------
@pytest.mark.parametrize("where, breach", [((30.0, 40.0, 5.0), False), ((30.0, 40.1, 5.0), True),
                                           ((0.0, 0.0, 20.0), False), ((0.0, 0.0, 20.1), True)])
def test_geofence_limits_are_distances_from_home(where, breach):
    m = FailsafeMonitor(FailsafeSettings(fence_horizontal_m=50.0, fence_vertical_m=15.0,
                                         fence_action=3))
    # home at 5 m up (the estimator's frame): 20.1 m is 15.1 m above it
    seen = m.update(situation(est=estimate(position=where), home=(0.0, 0.0, 5.0)))
    assert [t.action for t in seen] == ([Action.RETURN] if breach else [])


def test_geofence_off_by_default_and_gf_action_0_does_nothing():
    far = estimate(position=(1e4, 0.0, 500.0))
    assert FailsafeMonitor().update(situation(est=far)) == []
    m = FailsafeMonitor(FailsafeSettings(fence_horizontal_m=50.0, fence_action=0))
    assert m.update(situation(est=far)) == []


# -- the failure detector -----------------------------------------------------------------
@pytest.mark.parametrize("axis", [0, 1])
def test_roll_or_pitch_beyond_60_deg_for_0_3_s_terminates(axis):
    m = FailsafeMonitor()          # FD_FAIL_R/P 60 deg, FD_FAIL_R/P_TTRI 0.3 s
    tilted = [0.0, 0.0, 0.0]
    tilted[axis] = math.radians(61.0)
    # a 0.2 s excursion, back level, another 0.2 s: the timer restarts, nothing fires
    assert run(m, 0.0, 0.2, est_at=lambda t: estimate(t, euler=tuple(tilted))) == []
    m.update(situation(0.204))
    assert run(m, 0.208, 0.4, est_at=lambda t: estimate(t, euler=tuple(tilted))) == []
    m.update(situation(0.404))
    (t, trigger), = run(m, 1.0, 2.0, est_at=lambda t: estimate(t, euler=tuple(tilted)))
    assert t == pytest.approx(1.3, abs=DT / 2)
    assert (trigger.condition, trigger.action) == (Condition.ATTITUDE, Action.TERMINATE)
    assert trigger.severity == M.MAV_SEVERITY_EMERGENCY
    assert trigger.text == f"Attitude failure: {('roll', 'pitch')[axis]} 61 deg, terminating"


def spinning(t, yaw_rate_rad_s):
    return StateEstimate(t, (0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0),
                         (0.0, 0.0, 0.0), (0.0, 0.0, yaw_rate_rad_s), True)


@pytest.mark.parametrize("rate, in_air, lands", [(-12.0, True, True), (9.0, True, False),
                                                  (12.0, False, False)])
def test_a_yaw_spin_in_the_air_lands_before_the_gyros_run_out(rate, in_air, lands):
    # GIVEN a vehicle spinning at `rate` about its yaw axis for 2 s (a rotor that lost
    # half its thrust: the mixer gives yaw up first)
    from autopilot.failsafe import YAW_SPIN_S
    m = FailsafeMonitor()
    seen = run(m, 0.0, 2.0, est_at=lambda t: spinning(t, rate), in_air=in_air)
    # THEN beyond 10 rad/s in the air it lands after YAW_SPIN_S (1 s), said; below it, or
    # on the ground, nothing
    if not lands:
        assert seen == []
        return
    (t, trigger), = seen
    assert t == pytest.approx(YAW_SPIN_S, abs=DT / 2)
    assert (trigger.condition, trigger.action) == (Condition.YAW_SPIN, Action.LAND)
    assert trigger.text == "Yaw spin: -12 rad/s, landing"


def test_one_rotor_pinned_at_its_maximum_for_3_s_in_the_air_lands_and_stays_so():
    def frames(m, t0, t1, rotor, in_air=True):
        seen = []
        for k in range(round((t1 - t0) / DT)):
            t = t0 + k * DT
            sit = situation(t, in_air=in_air)._replace(rotor_at_max=rotor)
            seen += [(t, tr) for tr in m.update(sit)]
        return seen
    # GIVEN rotor 2 pinned for 2.9 s, a frame unpinned, then pinned again
    m = FailsafeMonitor()
    assert frames(m, 0.0, 2.9, 2) == [] and frames(m, 2.9, 2.9 + DT, None) == []
    # THEN the timer restarted: it lands ACTUATOR_S (3 s) after the second pinning, said
    (t, trigger), = frames(m, 3.0, 7.0, 2)
    assert t == pytest.approx(3.0 + ACTUATOR_S, abs=DT / 2)
    assert (trigger.condition, trigger.action) == (Condition.ACTUATOR, Action.LAND)
    assert trigger.text == "Motor 2 at its limit: landing"
    # AND it is kept while armed (unpinned by the landing's manoeuvres: no second text)
    assert frames(m, 7.0, 8.0, None) == [] and Condition.ACTUATOR in m.active
    assert frames(m, 8.0, 12.0, 2) == []
    # AND on the ground, or with several rotors at their maximum (None), nothing
    m = FailsafeMonitor()
    assert frames(m, 0.0, 4.0, 3, in_air=False) == [] and frames(m, 4.0, 8.0, None) == []


def test_a_vehicle_on_its_side_is_seen_by_the_accelerometer_when_the_estimate_is_wrong():
    # GIVEN an armed vehicle whose estimate says level (its gyros saturated in a tumble)
    # while the accelerometer feels gravity along body +y: it lies on its side
    m = FailsafeMonitor()
    on_side = dict(specific_force_flu=(0.0, 9.81, 0.3))
    seen = []
    for k in range(100):
        seen += m.update(situation(k * DT)._replace(**on_side))
    (trigger,) = seen
    assert trigger.action is Action.TERMINATE
    assert trigger.text == "Attitude failure: roll 88 deg (accel), terminating"
    # AND in flight the specific force is the thrust, along body up, however tilted the
    # vehicle is, and in free fall it is nothing: neither is a failure
    m = FailsafeMonitor()
    for k in range(200):
        for f in ((0.0, 0.5, 12.0), (0.1, 0.0, 0.2)):
            assert m.update(situation(k * DT, est=estimate(euler=(0.5, 0.0, 0.0)))._replace(
                specific_force_flu=f)) == []


def test_a_tilted_vehicle_on_the_ground_refuses_arming_without_a_trigger():
    m = FailsafeMonitor()
    on_side = estimate(euler=(math.radians(90.0), 0.0, 0.0))
    assert m.update(situation(armed=False, in_air=False, est=on_side)) == []
    assert m.arming_refusal() == "attitude failure"
    m.update(situation(armed=False, in_air=False))
    assert m.arming_refusal() is None


# -- the estimator ------------------------------------------------------------------------
def test_no_imu_for_imu_loss_s_terminates_a_non_finite_position_descends():
    m = FailsafeMonitor()
    m.update(situation(0.0))
    # GIVEN IMU samples refused from t = 0.004 on
    seen = run(m, DT, 1.0, imu=False)
    (t, trigger), = seen
    assert t == pytest.approx(IMU_LOSS_S, abs=DT / 2)
    assert (trigger.condition, trigger.action) == (Condition.ESTIMATOR, Action.TERMINATE)
    m = FailsafeMonitor()
    (trigger,) = m.update(situation(est=estimate(position=(NAN, 0.0, 5.0))))
    assert (trigger.condition, trigger.action) == (Condition.ESTIMATOR, Action.DESCEND)
    # AND without a height no descent can be flown either: terminate
    m = FailsafeMonitor()
    (trigger,) = m.update(situation(est=estimate(position=(0.0, 0.0, NAN))))
    assert (trigger.action, trigger.text) == (Action.TERMINATE,
                                              "Estimator failed: no height, terminating")


# -- the commander carries them out ----------------------------------------------------------
def commander_in_flight(**failsafe):
    settings = CommanderSettings(failsafe=FailsafeSettings(**failsafe))
    c = Commander(Navigator(NavigatorSettings()), make_executor=lambda *a: None,
                  settings=settings)
    c.set_origin((47.397742, 8.545594, 488.0))
    c.update(0.0, estimate(0.0, position=(0.0, 0.0, 0.0)), None)
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1] + [NAN] * 6, 0.0) == \
        M.MAV_RESULT_ACCEPTED
    c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [NAN] * 7, 0.0)
    c.update(3.0, estimate(3.0), c.nav.advance(3.0), 1.0)
    assert not c.on_ground
    return c


def test_a_failsafe_is_a_mode_change_the_pilot_can_override_until_it_gets_worse():
    c = commander_in_flight()

    def fly(t0, battery, frames=251):          # 1 s: what a battery level needs
        for k in range(frames):
            t = t0 + k * DT
            c.update(t, estimate(t), c.nav.advance(t), 1.0, battery_remaining=battery)
    # WHEN the battery goes critical: Return, said, and the heartbeat says CRITICAL
    fly(3.004, 0.06)
    assert c.mode is FlightMode.AUTO_RTL and c.failsafe_action is Action.RETURN
    assert (M.MAV_SEVERITY_CRITICAL, "Battery critical: 6%, returning") in c.status
    assert c.system_status == M.MAV_STATE_CRITICAL
    # THEN the pilot may pick Hold instead, and the same condition does not fire again
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, [1, 4, 3, NAN, NAN, NAN, NAN], 4.1) == \
        M.MAV_RESULT_ACCEPTED
    assert c.mode is FlightMode.AUTO_LOITER and c.failsafe_action is None
    fly(4.2, 0.06, frames=10)
    assert c.mode is FlightMode.AUTO_LOITER
    # AND when it gets worse (emergency) it lands
    fly(4.3, 0.04)
    assert c.mode is FlightMode.AUTO_LAND


def test_a_weaker_failsafe_never_replaces_a_stronger_one_in_force():
    c = commander_in_flight()
    for k in range(251):
        t = 3.004 + k * DT
        c.update(t, estimate(t), c.nav.advance(t), 1.0, battery_remaining=0.04)
    assert c.mode is FlightMode.AUTO_LAND
    # the datalink goes while landing: Return would fly away from the landing spot
    c.update(4.1, estimate(4.1), c.nav.advance(4.1), 1.0, wall_s=20.0, gcs_heard_wall_s=0.0)
    assert c.mode is FlightMode.AUTO_LAND
    assert (M.MAV_SEVERITY_CRITICAL, "Datalink lost: return") in c.status


def test_termination_cuts_the_motors_in_flight_and_refuses_arming_until_a_restart():
    c = commander_in_flight()
    flipped = (math.radians(120.0), 0.0, 0.0)
    for k in range(100):
        t = 3.1 + k * DT
        c.update(t, estimate(t, euler=flipped), c.nav.advance(t), 1.0)
    assert not c.armed and c.terminated
    assert c.system_status == M.MAV_STATE_FLIGHT_TERMINATION
    assert any(sev == M.MAV_SEVERITY_EMERGENCY and "terminat" in text
               for sev, text in c.status)
    c.update(4.0, estimate(4.0, position=(0.0, 0.0, 0.0)), None)   # righted, on the ground
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1] + [NAN] * 6, 4.0) == \
        M.MAV_RESULT_DENIED
    assert c.status[-1] == (M.MAV_SEVERITY_CRITICAL, "Arming denied: flight terminated, restart")


def test_without_position_it_lands_level_and_refuses_the_modes_that_need_one():
    c = commander_in_flight()
    for k in range(300):                 # 1.2 s without position (COM_POS_FS_DELAY 1 s)
        t = 3.1 + k * DT
        c.update(t, estimate(t, healthy=False), c.nav.advance(t), 1.0)
    assert c.mode is FlightMode.AUTO_LAND and c.descending
    assert c.handle_command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, [NAN] * 7, 4.5) == \
        M.MAV_RESULT_DENIED
    assert c.status[-1] == (M.MAV_SEVERITY_WARNING, "AUTO.RTL denied: no position")
    # AND it still sees the landing (height and thrust; the drifting velocity ignored)
    for k in range(5000):                # 20 s: down from 5 m, still 1 s, disarm after 2 s
        t = 4.5 + k * DT
        ref = c.nav.advance(t)
        z = max(0.0, float(ref.position_m[2]))
        drifting = dataclasses.replace(estimate(t, position=(3.0, 0.0, z), healthy=False),
                                       velocity_m_s=(1.5, 0.0, 0.0))
        c.update(t, drifting, ref, 0.2 if z == 0.0 else 1.0)
    assert c.on_ground and not c.armed


def test_arming_names_the_condition_that_refuses_it():
    c = Commander(Navigator(NavigatorSettings()), make_executor=lambda *a: None)
    c.set_origin((47.397742, 8.545594, 488.0))
    for k in range(251):
        c.update(k * DT, estimate(k * DT, position=(0.0, 0.0, 0.0)), None,
                 battery_remaining=0.06)
    assert not c.armable
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1] + [NAN] * 6, 0.0) == \
        M.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.status[-1] == (M.MAV_SEVERITY_CRITICAL, "Arming denied: battery critical")


@pytest.mark.parametrize("omegas, alone, pinned", [
    ((877.0, 500.0, 500.0, 500.0), 1, True),      # one at its maximum
    ((877.0, 877.0, 101.0, 101.0), None, True),   # a tipped vehicle's fight: two up, two idle
    ((877.0, 877.0, 877.0, 877.0), None, False),  # a full-power climb, or too heavy to lift
    ((870.0, 500.0, 500.0, 500.0), None, False)])  # below it
def test_the_flight_core_tells_a_rotor_alone_at_its_maximum_and_a_mixer_out_of_torque(
        omegas, alone, pinned):
    vehicle = load_vehicle()
    assert vehicle.rotor_speed_max_rad_s == pytest.approx(877.0, abs=0.5)
    core = FlightCore(vehicle, load_controller(), load_estimator_config(),
                      parameters.defaults(CONFIG_DIR))
    scale = core.mixer.omega_max_rad_s / vehicle.rotor_speed_max_rad_s   # the mixer's units
    mix = types.SimpleNamespace(omega_rad_s=np.array(omegas) * scale)
    assert core._rotors_at_max(mix) == (alone, pinned)
