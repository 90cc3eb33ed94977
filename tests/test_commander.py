"""Commander: arming checks, commands and their results, PX4 mode encoding."""
import math

import pytest

from autopilot.commander import FORCE_DISARM_MAGIC, Commander, CommanderSettings
from autopilot.links.mavlink import mavlink as M
from autopilot.messages import StateEstimate
from autopilot.modes import FlightMode, mode_from_custom
from autopilot.navigator import Navigator, NavigatorSettings

NAN = float("nan")
FRAME_HZ = 250             # the autopilot's loop rate: one update per simulator frame
FRAME_S = 1.0 / FRAME_HZ


def estimate(t=0.0, z=0.0, vz=0.0, healthy=True):
    return StateEstimate(t, (0.0, 0.0, z), (0.0, 0.0, vz), (1.0, 0.0, 0.0, 0.0),
                         (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), healthy)


def step(c, t, est, thrust_share=None, streaming=True):
    """One frame as the flight core runs it: the reference advanced once, then the
    commander's update (streaming: offboard setpoints keep coming)."""
    c.update(t, est, c.nav.advance(t), thrust_share, streaming)


def commander(healthy=True):
    c = Commander(Navigator(NavigatorSettings()), make_executor=lambda *a: None)
    c.set_origin((47.397742, 8.545594, 488.0))
    step(c, 0.0, estimate(healthy=healthy))
    return c


def arm_params(value, force=NAN):
    # MAVSDK style: unused parameters are NaN
    return [value, force, NAN, NAN, NAN, NAN, NAN]


def test_px4_custom_mode_encoding():
    # PX4: custom_mode = main << 16 | sub << 24; AUTO.MISSION = main 4, sub 4
    assert FlightMode.AUTO_MISSION.custom_mode == (4 << 16) | (4 << 24) == 67371008
    assert FlightMode.POSCTL.custom_mode == 3 << 16
    assert mode_from_custom(4, 4) is FlightMode.AUTO_MISSION
    assert mode_from_custom(4, 0) is FlightMode.AUTO_LOITER
    assert mode_from_custom(9, 0) is None


def test_arming_is_refused_until_the_estimate_is_healthy():
    c = commander(healthy=False)
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0) == \
        M.MAV_RESULT_TEMPORARILY_REJECTED
    assert not c.armed
    assert "not healthy" in c.status[-1][1]
    step(c, 0.1, estimate(0.1))
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.1) == \
        M.MAV_RESULT_ACCEPTED
    assert c.armed and c.home_set


def test_unknown_command_is_unsupported_and_changes_nothing():
    c = commander()
    assert c.handle_command(M.MAV_CMD_DO_SET_SERVO, [1, 1500, NAN, NAN, NAN, NAN, NAN], 0.0) \
        == M.MAV_RESULT_UNSUPPORTED
    assert not c.armed and c.mode is FlightMode.AUTO_LOITER


def test_disarm_in_the_air_is_denied_unless_forced():
    c = commander()
    c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0)
    step(c, 1.0, estimate(1.0, z=2.0))          # airborne
    assert not c.on_ground
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(0), 1.0) == \
        M.MAV_RESULT_DENIED
    assert c.armed
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM,
                            arm_params(0, FORCE_DISARM_MAGIC), 1.0) == M.MAV_RESULT_ACCEPTED
    assert not c.armed


def test_do_set_mode_with_px4_main_and_sub_mode():
    c = commander()
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    # no mission uploaded: AUTO.MISSION is denied with a reason
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, [base, 4, 4, NAN, NAN, NAN, NAN], 0.0) \
        == M.MAV_RESULT_DENIED
    assert "no mission" in c.status[-1][1]
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, [base, 3, 0, 0, 0, 0, 0], 0.0) == \
        M.MAV_RESULT_ACCEPTED
    assert c.mode is FlightMode.POSCTL
    # without the custom-mode flag the request means nothing to a PX4-style autopilot
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, [0, 3, 0, 0, 0, 0, 0], 0.0) == \
        M.MAV_RESULT_DENIED
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, [base, 8, 0, 0, 0, 0, 0], 0.0) == \
        M.MAV_RESULT_DENIED


def test_takeoff_climbs_to_the_amsl_altitude_asked_and_lands_then_disarms():
    # GIVEN an armed vehicle on the ground at the origin (488 m AMSL)
    c = commander()
    c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0)
    assert c.motors_idle(0.0)
    # WHEN it is told to take off to 491 m AMSL (PX4's param7)
    assert c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [NAN] * 6 + [491.0], 0.0) == \
        M.MAV_RESULT_ACCEPTED
    assert not c.motors_idle(0.0)
    assert c.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    ref = c.nav.peek(60.0)
    assert ref.position_m[2] == pytest.approx(3.0)
    # THEN, flying the reference, it is airborne, taking off; at the height the takeoff
    # is done and the mode is Hold (PX4's AUTO.LOITER), the reference unchanged
    step(c, 1.5, estimate(1.5, z=1.0))
    assert not c.on_ground and c.landed_state == M.MAV_LANDED_STATE_TAKEOFF
    step(c, 30.0, estimate(30.0, z=3.0))
    assert c.mode is FlightMode.AUTO_LOITER and c.landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert "Takeoff done" in c.status[-1][1]
    assert c.nav.peek(60.0).position_m[2] == pytest.approx(3.0)
    # AND landing and stillness disarm it
    assert c.handle_command(M.MAV_CMD_NAV_LAND, [NAN] * 7, 30.0) == M.MAV_RESULT_ACCEPTED
    assert c.landed_state == M.MAV_LANDED_STATE_LANDING
    t_ground = 30.0 + next(t for t in range(1, 60) if c.nav.peek(30.0 + t).position_m[2] <= 1e-3)
    landed_at = disarmed_at = None
    for k in range(5 * FRAME_HZ):               # still on the ground, at the loop's 250 Hz
        t = t_ground + k / FRAME_HZ
        step(c, t, estimate(t, z=0.02))
        if c.on_ground and landed_at is None:
            landed_at = t
            assert c.armed
        if not c.armed:
            disarmed_at = t
            break
    # landed after LANDED_TIME_S (1 s) of stillness, disarmed COM_DISARM_LAND (PX4's
    # default 2 s) later, each to one frame
    assert landed_at is not None and disarmed_at is not None, (landed_at, disarmed_at)
    assert landed_at - t_ground == pytest.approx(1.0, abs=FRAME_S)
    assert disarmed_at - landed_at == pytest.approx(2.0, abs=FRAME_S)
    assert c.mode is FlightMode.AUTO_LOITER
    assert math.isclose(c.nav.home_m[2], 0.0)
    assert "Disarmed (landed)" in [text for _, text in c.status]     # not a crash


def _landing_commander():
    """Armed, taken off to 2.5 m, told to land: (commander, time its reference is down)."""
    c = commander()
    c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0)
    c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [NAN] * 7, 0.0)
    step(c, 20.0, estimate(20.0, z=2.5))
    c.handle_command(M.MAV_CMD_NAV_LAND, [NAN] * 7, 20.0)
    return c, 20.0 + next(t for t in range(1, 60) if c.nav.peek(20.0 + t).position_m[2] <= 1e-3)


@pytest.mark.parametrize("thrust_share, lands", [(0.05, True), (0.29, True), (0.5, False),
                                                  (1.0, False), (None, False)])
def test_a_landing_whose_height_estimate_is_off_is_told_by_low_thrust(thrust_share, lands):
    # GIVEN a landing whose estimate still says 0.8 m above home when the vehicle is on
    # the ground and still (a GPS-grade height error: measured in a gps-profile flight,
    # where the vehicle then sat pushing down at idle for 150 s before it was detected)
    c, t_ground = _landing_commander()
    landed_at = None
    for k in range(4 * FRAME_HZ):
        t = t_ground + k / FRAME_HZ
        step(c, t, estimate(t, z=0.8), thrust_share)
        if c.on_ground and landed_at is None:
            landed_at = t
    # THEN with the thrust below 0.3 of hover (PX4's LNDMC_LOW_T_THR) it is landed
    # LANDED_TIME_S (1 s) after its reference is down (the low-pass takes the first
    # sample after the gap as it is); hovering thrust (or none known) is not a landing
    # at that height
    if lands:
        assert landed_at is not None and landed_at - t_ground == pytest.approx(1.0, abs=FRAME_S)
        # AND it stays landed at that height (airborne needs the thrust as well), and
        # disarms COM_DISARM_LAND later
        assert c.on_ground and not c.armed
        assert sum("Landed" in text for _, text in c.status) == 1
    else:
        assert landed_at is None and c.landed_state == M.MAV_LANDED_STATE_LANDING


def test_landing_is_detected_through_gps_velocity_noise():
    # GIVEN a vehicle that has landed (reference on the ground) but whose estimate carries
    # 0.1 m/s of velocity noise per axis and 5 cm of height noise, as with a plain GPS
    import random
    rng = random.Random(3)
    c = commander()
    c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0)
    c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [NAN] * 7, 0.0)
    step(c, 20.0, estimate(20.0, z=2.5))
    c.handle_command(M.MAV_CMD_NAV_LAND, [NAN] * 7, 20.0)
    t_ground = 20.0 + next(t for t in range(1, 60) if c.nav.peek(20.0 + t).position_m[2] <= 1e-3)
    # WHEN it sits there, sampled at 250 Hz
    landed_at = None
    for k in range(int(5 * 250)):
        t = t_ground + k / 250
        noisy = StateEstimate(t, (0.0, 0.0, rng.gauss(0, 0.05)),
                              tuple(rng.gauss(0, 0.1) for _ in range(3)), (1.0, 0.0, 0.0, 0.0),
                              (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)
        step(c, t, noisy)
        if c.on_ground and landed_at is None:
            landed_at = t
    # THEN it is on the ground within ~2 s (filter settling + LANDED_TIME_S), then disarms
    assert landed_at is not None and landed_at - t_ground < 2.5
    assert not c.armed


# ---------------------------------------------------------------- crash check
def _held_on_the_ground(c, t0, seconds, z=0.02):
    """Frames at 250 Hz from t0 with the estimate still on the ground while the
    reference stays where it was; returns when it was disarmed (None: it was not)."""
    for k in range(int(seconds * FRAME_HZ)):
        t = t0 + k / FRAME_HZ
        step(c, t, estimate(t, z=z), thrust_share=1.6)
        if not c.armed:
            return t
    return None


@pytest.mark.parametrize("check", [1, 0])
def test_a_vehicle_brought_down_below_its_reference_is_disarmed_as_a_crash(check):
    # GIVEN a vehicle holding 3 m (ArduPilot's crash check on, or off)
    c = commander()
    c.settings = CommanderSettings(crash_check=check)
    airborne(c, t=30.0, z=3.0)
    # WHEN it is suddenly still on the ground (a stopped rotor brought it down) while the
    # reference stays at 3 m and the controller pushes at full thrust
    disarmed_at = _held_on_the_ground(c, 30.0, 5.0)
    if not check:
        # THEN with the check off it stays armed and in the air, as before
        assert disarmed_at is None and c.armed and not c.on_ground
        return
    # THEN it is disarmed CRASH_TIME_S (2 s) after the low-passed height fell below 1 m
    # (one frame here: the first sample after 30 s of flight resets the filter), and the
    # ground station is told; it lies on the ground
    assert disarmed_at == pytest.approx(30.0 + 2.0, abs=FRAME_S)
    texts = [text for _, text in c.status]
    assert "Crash detected: disarming" in texts and "Disarmed (crash)" in texts
    assert c.on_ground and c.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # AND it may be armed again (ArduPilot too: a crash is no termination)
    assert c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 40.0) == \
        M.MAV_RESULT_ACCEPTED


def test_the_crash_check_leaves_a_sinking_vehicle_and_a_low_hover_alone():
    c = commander()
    airborne(c, t=30.0, z=3.0)
    # a vehicle sinking through 0.5 m at 0.5 m/s below a 3 m reference is not still
    for k in range(3 * FRAME_HZ):
        t = 30.0 + k / FRAME_HZ
        step(c, t, estimate(t, z=0.5, vz=-0.5), thrust_share=1.6)
    assert c.armed
    # a vehicle held still 0.7 m below a low reference (1 m, the lowest takeoff) is not
    # crashed either: it may be close to the ground on purpose
    low = commander()
    airborne(low, t=30.0, z=1.0)
    assert low.nav.peek(60.0).position_m[2] == pytest.approx(1.0)
    assert _held_on_the_ground(low, 30.0, 3.0, z=0.3) is None and low.armed
    assert not any("Crash" in text for _, text in low.status)
    assert not any("Crash" in text for _, text in c.status)


def _tilted_push(deg):
    """The accelerometer of a vehicle whose push (ground or thrust and drag) comes `deg`
    from body up, about body x [m/s^2, FLU]."""
    return (0.0, 9.80665 * math.sin(math.radians(deg)), 9.80665 * math.cos(math.radians(deg)))


def _taking_off_still(z: float, tilt_deg: float, pinned: bool = False):
    """A vehicle armed and taking off (the reference climbing from the ground), its
    estimate still at height z, its accelerometer's push tilt_deg off body up, the mixer
    out of torque or not, for 4 s at 250 Hz from t = 1 s: (commander, when it was
    disarmed or None)."""
    c = commander()
    c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0)
    c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [NAN] * 6 + [491.0], 0.0)
    for k in range(4 * FRAME_HZ):
        t = 1.0 + k / FRAME_HZ
        c.update(t, estimate(t, z=z), c.nav.advance(t), 1.2, True,
                 specific_force_flu=_tilted_push(tilt_deg), torque_pinned=pinned)
        if not c.armed:
            return c, t
    return c, None


def _assert_crash_after_2_s(c, disarmed_at, crashed: bool) -> None:
    """Disarmed CRASH_TIME_S (2 s: the filter starts on the first sample) after the
    start at 1 s, and said; or not at all."""
    if crashed:
        assert disarmed_at == pytest.approx(3.0, abs=FRAME_S)
        assert "Crash detected: disarming" in [text for _, text in c.status]
    else:
        assert disarmed_at is None and c.armed


@pytest.mark.parametrize("z, tilt_deg, crashed", [(0.02, 35.0, True), (0.02, 25.0, False),
                                                  (3.0, 35.0, False)])
def test_a_vehicle_lying_on_its_side_near_the_ground_is_disarmed(z, tilt_deg, crashed):
    # GIVEN a vehicle taking off (it has not left the ground yet, or holds 3 m), still,
    # its accelerometer's push tilt_deg off body up
    c, disarmed_at = _taking_off_still(z, tilt_deg)
    # THEN lying 35 deg on the ground it is disarmed after CRASH_TIME_S; 25 deg is not
    # lying; and at 3 m the same reading is a vehicle holding station against a strong
    # wind (thrust and drag balance gravity)
    _assert_crash_after_2_s(c, disarmed_at, crashed)


@pytest.mark.parametrize("pinned, crashed", [(True, True), (False, False)])
def test_a_vehicle_pushing_at_full_power_against_the_ground_is_disarmed(pinned, crashed):
    # GIVEN a vehicle taking off that has not left the ground, still and level enough
    # (20 deg: under the lying bound), and the mixer out of torque (some rotors at their
    # maximum speed, not all), or not
    c, disarmed_at = _taking_off_still(0.02, 20.0, pinned)
    # THEN pinned it is disarmed after CRASH_TIME_S; rotors below their maximum are a
    # vehicle still spooling up to lift off
    _assert_crash_after_2_s(c, disarmed_at, crashed)


# ---------------------------------------------------------------- altitude hold, offboard
def estimate_at(t, position, velocity=(0.0, 0.0, 0.0)):
    return StateEstimate(t, tuple(position), tuple(velocity), (1.0, 0.0, 0.0, 0.0),
                         (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True)


def airborne(c, t=30.0, z=3.0):
    """Arm, take off to `z` above home and be there at `t` (the estimate says so)."""
    c.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, arm_params(1), 0.0)
    c.handle_command(M.MAV_CMD_NAV_TAKEOFF, [NAN] * 6 + [488.0 + z], 0.0)
    step(c, t, estimate_at(t, (0.0, 0.0, z)))
    assert not c.on_ground


def position_setpoint(t, east, north, up):
    from autopilot.offboard import OffboardSetpoint
    return OffboardSetpoint(time_s=t, position_m=(east, north, up), velocity_m_s=None,
                            yaw_rad=None, yaw_rate_rad_s=None, type_mask=0x9F8,
                            coordinate_frame=M.MAV_FRAME_LOCAL_NED)


def test_altitude_hold_keeps_the_height_and_leaves_the_horizontal_position_free():
    # GIVEN a vehicle hovering at 3 m
    c = commander()
    airborne(c)
    # WHEN it is switched to ALTCTL (PX4 main mode 2) and then drifts 4 m east
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE,
                            [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 2, 0, NAN, NAN, NAN, NAN],
                            30.0) == M.MAV_RESULT_ACCEPTED
    assert c.mode is FlightMode.ALTCTL and c.mode.custom_mode == 2 << 16
    step(c, 40.0, estimate_at(40.0, (4.0, 1.0, 2.8)))
    ref = c.nav.peek(40.0)
    # THEN the reference is where the vehicle is horizontally (nothing pulls it back)
    # and at the held height
    assert ref.position_m[:2] == pytest.approx([4.0, 1.0])
    assert ref.position_m[2] == pytest.approx(3.0)
    assert ref.velocity_m_s == pytest.approx([0.0, 0.0, 0.0])


def test_offboard_needs_streaming_setpoints_follows_them_and_falls_back_on_loss():
    c = commander()
    airborne(c)
    offboard = [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, NAN, NAN, NAN, NAN]
    # GIVEN no setpoint yet: offboard is refused (PX4: stream first, then switch)
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, offboard, 30.0) == \
        M.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.mode is not FlightMode.OFFBOARD and "no setpoints" in c.status[-1][1]
    # WHEN setpoints stream and offboard is asked
    t = 30.0
    c.offboard_setpoint(position_setpoint(t, 5.0, 0.0, 3.0), t)
    assert c.handle_command(M.MAV_CMD_DO_SET_MODE, offboard, t) == M.MAV_RESULT_ACCEPTED
    assert c.mode is FlightMode.OFFBOARD and c.mode.custom_mode == 6 << 16
    while t < 50.0:
        t += 0.5
        c.offboard_setpoint(position_setpoint(t, 5.0, 0.0, 3.0), t)
        step(c, t, estimate_at(t, tuple(c.nav.peek(t).position_m)))
    # THEN the reference went to the setpoint
    assert c.nav.peek(t).position_m == pytest.approx([5.0, 0.0, 3.0], abs=0.01)
    assert c.mode is FlightMode.OFFBOARD
    # AND WHEN the setpoints stop (the caller times COM_OF_LOSS_T on the wall clock, a
    # link's liveness), position hold, with a reason
    step(c, t + 1.1, estimate_at(t + 1.1, (5.0, 0.0, 3.0)), streaming=False)
    assert c.mode is FlightMode.POSCTL
    assert "Offboard setpoints lost" in " ".join(text for _, text in c.status)
    assert c.nav.peek(t + 10.0).position_m == pytest.approx([5.0, 0.0, 3.0], abs=0.01)
