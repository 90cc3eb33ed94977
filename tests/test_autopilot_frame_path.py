# test_autopilot_frame_path.py - the autopilot's frame path when the frames go wrong
"""A backlog (real-time mode on a busy computer): every new frame's samples go to the
estimator, the controller runs once on the newest frame and its command goes out at once;
the frames in between are counted as skipped, a cycle over its 4 ms budget as late,
SYS_STATUS.load reports the share of the budget, and a STATUSTEXT says it. (Working
through a backlog frame by frame sent each command one more frame late: the lag that
crashed a real-time flight on a loaded machine.) A frame with a NaN sample: refused,
counted, answered with the last command, nothing estimated on it. A bug on the frame
path: answered (once), counted, said; the process lives. The commander judges a frame
after its answer has gone out.

In-process: a real Autopilot on loopback sockets, fed frames made by the simulator's own
Simulation and decoded by SimDecoder, its outgoing link replaced by a recorder.
"""
from __future__ import annotations

import dataclasses
import math
import time

import pytest

import hilwire

from autopilot import app, parameters
from autopilot.app import FRAME_BUDGET_US, Autopilot, AutopilotConfig
from autopilot.config import CONFIG_DIR
from autopilot.control.config import load_controller
from autopilot.estimation.select import load_estimator_config
from autopilot.links.mavlink import encoder, mavlink as M
from autopilot.links.sim_link import SimDecoder
from autopilot.vehicle.params import load_vehicle
from sitl.server import Simulation
from sitl.sensors import load_sensor_config
from stack import free_udp_port


@pytest.fixture
def rig(monkeypatch):
    """(autopilot, frames(n) -> the next n decoded frames, sent: [(time_usec, command)])."""
    vehicle = load_vehicle()
    ap = Autopilot(AutopilotConfig(
        vehicle, load_controller(), load_estimator_config(),
        f"udp:127.0.0.1:{free_udp_port()}", [f"udpout:127.0.0.1:{free_udp_port()}"],
        param_defaults=parameters.defaults(CONFIG_DIR)))
    sim = Simulation(vehicle, load_sensor_config("perfect"), 0)
    decoder = SimDecoder()
    sent = []
    wire = hilwire.Decoder(accept=(hilwire.HIL_ACTUATOR_CONTROLS,))

    def capture(datagram):   # what would go to the simulator, decoded from its bytes
        # (every 10th answer carries a TIMESYNC request too, skipped here)
        (answer,) = [m for mid, m in wire.parse(datagram) if mid == hilwire.HIL_ACTUATOR_CONTROLS]
        sent.append((answer.time_usec, list(answer.controls[:4])))
    monkeypatch.setattr(ap.sim, "send_datagram", capture)

    def frames(n, received_ns=None):
        out = []
        for _ in range(n):
            out.append(decoder.decode(sim.frame_datagram(),
                                      received_ns or time.perf_counter_ns()))
            sim.advance()
        return out

    yield ap, frames, sent
    ap.close()


def test_a_backlog_is_estimated_in_full_and_answered_once_for_the_newest(rig):
    ap, frames, sent = rig
    # GIVEN an autopilot that has had 1 s of frames one at a time (one answer each; its
    # estimator initialised)
    for frame in frames(250):
        ap._on_frames([frame])
    assert [usec for usec, _ in sent] == [4000 * k for k in range(250)]
    assert ap.core.estimator.initialised
    # WHEN three new frames arrive at once
    backlog = frames(3)
    ap._on_frames(backlog)
    # THEN the estimator has taken every sample (its clock is the newest frame's), the
    # controller answered once, for the newest frame, and two frames count as skipped
    assert ap.core.estimator.estimate().time_s == pytest.approx(backlog[-1].imu.time_s)
    assert [usec for usec, _ in sent[250:]] == [backlog[-1].time_usec]
    assert ap.skipped_frames == 2 and ap.repeated_frames == 0


def test_a_resend_of_the_answered_frame_gets_the_same_answer_and_steps_nothing(rig):
    ap, frames, sent = rig
    (first,) = frames(1)
    ap._on_frames([first])
    t = ap.core.estimator.estimate().time_s
    # WHEN the simulator resends that frame (it lost our answer), alone or twice in a row
    ap._on_frames([first, first])
    # THEN each resend is answered with the same command, nothing is estimated again
    assert sent == [sent[0]] * 3
    assert ap.repeated_frames == 2 and ap.core.estimator.estimate().time_s == t
    # AND a new frame followed by its own resend in one batch is answered once
    (second,) = frames(1)
    ap._on_frames([second, second])
    assert [usec for usec, _ in sent[3:]] == [second.time_usec]


def test_a_cycle_over_its_budget_is_counted_loaded_and_said(rig):
    ap, frames, sent = rig
    # GIVEN frames answered (on a loaded machine some may already be late: counted from
    # here, and the warning's rate limit reset)
    for frame in frames(5):
        ap._on_frames([frame])
    assert 0 <= ap.load.permille <= 1000
    late_before = ap.load.overruns
    ap.core.commander.status.clear()
    ap._behind_said_wall = float("-inf")
    # WHEN a frame is answered 6 ms after its datagram arrived (1.5 frames late)
    (late,) = frames(1, received_ns=time.perf_counter_ns() - 6_000_000)
    before = ap.load.share
    ap._on_frames([late])
    # THEN it counts as late, the smoothed load moves by 1/250 of at least the 1.5
    # budgets (plus the cycle's own work), and a STATUSTEXT warns with the totals
    assert ap.load.overruns == late_before + 1
    assert ap.load.share - before >= (6000 / FRAME_BUDGET_US - before) / 250
    assert [(severity, text) for severity, text in ap.core.commander.status] == [
        (M.MAV_SEVERITY_WARNING,
         f"Cycle over budget: {late_before + 1} late, 0 frames skipped")]
    # AND SYS_STATUS carries the load in permille
    (msg,) = ap.publisher.build("SYS_STATUS", ap.core.snapshot())
    assert msg.load == ap.load.permille


def _hil_sensor(frame, **fields) -> bytes:
    imu = frame.imu
    values = dict(xacc=imu.accel_m_s2[0], yacc=-imu.accel_m_s2[1], zacc=-imu.accel_m_s2[2],
                  xgyro=imu.gyro_rad_s[0], ygyro=-imu.gyro_rad_s[1], zgyro=-imu.gyro_rad_s[2])
    values.update(fields)
    msg = M.MAVLink_hil_sensor_message(
        frame.time_usec, values["xacc"], values["yacc"], values["zacc"], values["xgyro"],
        values["ygyro"], values["zgyro"], 0.2, 0.0, 0.4, 955.0, 0.0, 488.0, 20.0,
        0x7 | 0x38 | 0x1C0 | 0x200 | 0x800, 0)
    return msg.pack(encoder(1))


def test_a_frame_with_a_nan_sample_is_refused_counted_and_answered_with_the_last_command(rig):
    ap, frames, sent = rig
    for frame in frames(250):
        ap._on_frames([frame])
    t = ap.core.estimator.estimate().time_s
    (good,) = frames(1)
    # GIVEN the next frame as the simulator sends it, but with a NaN roll rate
    decoder = SimDecoder()
    bad = decoder.decode(_hil_sensor(good, xgyro=math.nan), time.perf_counter_ns())
    finite = SimDecoder().decode(_hil_sensor(good), time.perf_counter_ns())
    # THEN the decoder refuses its samples (and counts it), not the same frame made finite
    assert bad.imu is None and bad.mag is None and bad.baro is None and decoder.non_finite == 1
    assert finite.imu is not None and finite.time_usec == bad.time_usec
    # AND the autopilot answers it with the last command and estimates nothing on it
    ap._on_frames([bad])
    assert sent[-1] == (bad.time_usec, sent[-2][1])
    assert ap.core.estimator.estimate().time_s == t
    assert all(math.isfinite(v) for v in ap.core.estimator.estimate().position_m)
    # AND a resend of it is a repeat; the next finite frame flies as before
    ap._on_frames([bad])
    assert ap.repeated_frames == 1
    (after,) = frames(1)
    ap._on_frames([after])
    assert sent[-1][0] == after.time_usec
    assert ap.core.estimator.estimate().time_s == pytest.approx(after.imu.time_s)


@pytest.mark.parametrize("stage", ["estimate", "supervise"])
def test_an_error_on_the_frame_path_is_answered_once_counted_and_said(rig, monkeypatch, stage):
    ap, frames, sent = rig
    (first, second) = frames(2)
    ap._on_frames([first])

    def boom(*_):
        raise RuntimeError("a bug")
    monkeypatch.setattr(ap.core, stage, boom)
    # WHEN handling a frame raises (the loop's try/except around _on_frames hands it on):
    # before its answer (the estimator) or after it (the commander's turn)
    try:
        ap._on_frames([second])
    except RuntimeError:
        ap._frame_failed(second)
    # THEN the frame is answered once (a second answer would reach a lockstep simulator
    # as stale): before the answer, with the last command; the error counted and said
    assert [usec for usec, _ in sent] == [first.time_usec, second.time_usec]
    if stage == "estimate":
        assert sent[-1][1] == sent[0][1]
    assert ap.frame_errors == 1
    assert any("Internal error #1 on a sensor frame" in t for _, t in ap.core.commander.status)


def test_the_answer_goes_out_before_the_commander_judges_the_frame(rig, monkeypatch):
    ap, frames, sent = rig
    for frame in frames(5):
        ap._on_frames([frame])
    supervise, seen = ap.core.supervise, []

    def recording(frame, wall_s):
        seen.append((frame.time_usec, list(sent)))   # what had gone out by then
        supervise(frame, wall_s)
    monkeypatch.setattr(ap.core, "supervise", recording)
    # WHEN a frame is handled
    (frame,) = frames(1)
    ap._on_frames([frame])
    # THEN the commander ran once, on it, after its answer had been handed to the link:
    # the path from a frame to its command holds no failsafe or mode logic
    assert [usec for usec, _ in seen] == [frame.time_usec]
    assert seen[0][1][-1][0] == frame.time_usec and sent[-1][0] == frame.time_usec


def test_a_decision_of_the_commanders_turn_is_heard_with_the_answer_that_flies_it(
        rig, monkeypatch):
    ap, frames, sent = rig
    core = ap.core
    # (the simulator counts as talking for an hour after an answer: no wall-clock race
    # on a loaded machine; its silence is made below by moving the last answer back)
    monkeypatch.setattr(app, "FLOWN_STATE_S", 3600.0)
    for frame in frames(250):
        ap._on_frames([frame])
    assert core.commander.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM,
                                         [1] + [math.nan] * 6, core.time_s) == M.MAV_RESULT_ACCEPTED
    (armed_frame,) = frames(1)
    ap._on_frames([armed_frame])
    assert ap._heartbeat_state()[0] is True
    supervise = core.supervise

    def disarming(frame, wall_s):
        supervise(frame, wall_s)
        core.commander.disarm(core.time_s, reason="test")
    monkeypatch.setattr(core, "supervise", disarming)
    # WHEN the commander disarms in its turn after a frame's (armed) answer
    (decided,) = frames(1)
    ap._on_frames([decided])
    monkeypatch.setattr(core, "supervise", supervise)
    # THEN the HEARTBEAT still tells the state that answer flew: armed (the simulator
    # has not yet been told; the flight's truth must end on the frame that is)
    assert not core.commander.armed and ap._heartbeat_state()[0] is True
    # AND the next answer flies the disarm (motors off), and from then on it is told
    (next_frame,) = frames(1)
    ap._on_frames([next_frame])
    assert sent[-1] == (next_frame.time_usec, [0.0] * 4)
    assert ap._heartbeat_state()[0] is False
    # AND with the simulator silent the commander's own state is told (a command's
    # effect is heard without frames)
    assert core.commander.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM,
                                         [1] + [math.nan] * 6, core.time_s) == M.MAV_RESULT_ACCEPTED
    assert ap._heartbeat_state()[0] is False
    ap._flown_wall_s -= 7200.0
    assert ap._heartbeat_state()[0] is True


def test_on_the_ground_a_horizontal_error_does_not_tilt_the_vehicle(rig):
    ap, frames, sent = rig
    for frame in frames(250):
        ap._on_frames([frame])
    t = ap.core.estimator.estimate().time_s
    # GIVEN an armed vehicle taking off (spooled up, still on the ground)
    assert ap.core.commander.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1] + [math.nan] * 6,
                                       t) == M.MAV_RESULT_ACCEPTED
    assert ap.core.commander.handle_command(M.MAV_CMD_NAV_TAKEOFF, [math.nan] * 7, t) == \
        M.MAV_RESULT_ACCEPTED
    t_climb = t + 0.1       # spooled up (the reference starts to climb), on the ground
    here = ap.core.estimator.estimate()
    away = dataclasses.replace(here, position_m=(here.position_m[0] + 0.3,
                                                 *here.position_m[1:]))
    resting = (0.0, 0.0, ap.core.vehicle.gravity_m_s2)   # the accelerometer on the ground
    torques = {}
    for name, est in (("here", here), ("away", away)):
        ap.core._rotor_command(t_climb, est, resting)
        torques[name] = ap.core._last_mix.wrench_achieved.tolist()
    # THEN 0.3 m off its reference it asks for the same torques as on it: no tilt
    assert torques["here"] is not None
    assert ap.core.commander.on_ground and not ap.core.commander.motors_idle(t_climb)
    assert torques["away"] == pytest.approx(torques["here"], abs=1e-12)
    # AND once airborne the same error is fed back (a roll/pitch torque appears)
    ap.core.commander.on_ground = False
    ap.core._rotor_command(t_climb, here, resting)
    airborne_here = ap.core._last_mix.wrench_achieved.tolist()
    ap.core._rotor_command(t_climb, away, resting)
    assert abs(ap.core._last_mix.wrench_achieved.tolist()[2] - airborne_here[2]) > 1e-3


def test_a_frame_hours_ahead_is_refused_and_the_true_frames_fly_on(rig):
    ap, frames, sent = rig
    for frame in frames(250):
        ap._on_frames([frame])
    (good,) = frames(1)
    # GIVEN a datagram claiming a time 3 hours ahead (a fuzzer's, or a corrupt one)
    bogus = dataclasses.replace(good, time_usec=good.time_usec + 3 * 3600 * 1_000_000)
    # WHEN it arrives, then the true frame
    ap._on_frames([bogus])
    ap._on_frames([good])
    # THEN the bogus one is refused and counted, unanswered; the true one flies
    assert ap.time_jumps == 1 and sent[-1][0] == good.time_usec
    assert ap.last_frame_usec == good.time_usec and ap.stale_frames == 0


def test_a_real_jump_of_the_clock_is_taken_after_three_frames_continue_it(rig):
    ap, frames, sent = rig
    for frame in frames(250):
        ap._on_frames([frame])
    # GIVEN 2 s of frames lost (a receive buffer overflowing in real time)
    frames(500)
    after = frames(4)
    # WHEN the frames after the gap come: the first two are held back, the third taken
    for frame in after:
        ap._on_frames([frame])
    assert ap.time_jumps == 2
    assert [t for t, _ in sent[-2:]] == [after[2].time_usec, after[3].time_usec]


def test_an_imu_gone_in_flight_terminates_after_imu_loss_s(rig):
    ap, frames, sent = rig
    core = ap.core
    for frame in frames(250):
        ap._on_frames([frame])
    t = core.estimator.estimate().time_s
    assert core.commander.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM,
                                         [1] + [math.nan] * 6, t) == M.MAV_RESULT_ACCEPTED
    for frame in frames(10):     # armed: the rotors at idle
        ap._on_frames([frame])
    # GIVEN an armed vehicle whose IMU samples turn NaN from now on
    decoder = SimDecoder()
    bad = [decoder.decode(_hil_sensor(f, xgyro=math.nan), time.perf_counter_ns())
           for f in frames(100)]
    # WHEN they come: answered with the last command (rotors turning) for 0.2 s ...
    for frame in bad[:49]:
        ap._on_frames([frame])
    assert core.commander.armed and max(sent[-1][1]) > 0.0
    # THEN ... and then the flight is terminated: motors off, disarmed, said
    for frame in bad[49:]:
        ap._on_frames([frame])
    assert not core.commander.armed and core.commander.terminated
    assert sent[-1][1] == [0.0] * 4
    assert any("no attitude" in text for _, text in core.commander.status)


def test_a_stray_frame_a_little_ahead_is_undone_by_the_simulators_resends(rig):
    ap, frames, sent = rig
    for frame in frames(250):
        ap._on_frames([frame])
    (good,) = frames(1)
    # GIVEN a datagram 8 ms ahead of the true frame (within the jump limit: it is flown)
    stray = dataclasses.replace(good, time_usec=good.time_usec + 8000)
    ap._on_frames([stray])
    # WHEN the lockstep simulator, still waiting for its frame, resends it (every 20 ms)
    for _ in range(3):
        ap._on_frames([good])
    # THEN the third resend is taken as the simulator's own and answered: the lockstep
    # moves on (before, every true frame was stale for ever), and the next frame flies
    assert ap.resyncs == 1 and ap.stale_frames == 2
    assert sent[-1][0] == good.time_usec
    (after,) = frames(1)
    ap._on_frames([after])
    assert sent[-1][0] == after.time_usec


@pytest.mark.parametrize("field, value", [("xgyro", 3.4e38), ("xgyro", 1000.0),
                                          ("zacc", 1e6), ("ygyro", -41.0)])
def test_a_reading_no_sensor_makes_is_refused_and_counted(rig, field, value):
    ap, frames, sent = rig
    for frame in frames(250):
        ap._on_frames([frame])
    (good,) = frames(1)
    decoder = SimDecoder()
    # GIVEN a frame with one finite reading beyond its sensor's range (+-40 rad/s gyro,
    # +-20 g accelerometer): the fuzz harness's 3.4e38 drove the EKF past float32
    bad = decoder.decode(_hil_sensor(good, **{field: value}), time.perf_counter_ns())
    # THEN it is refused (counted apart from NaN) and the estimate stays as it was
    assert bad.imu is None and decoder.implausible == 1 and decoder.non_finite == 0
    before = ap.core.estimator.estimate()
    ap._on_frames([bad])
    assert ap.core.estimator.estimate() == before
    # AND a reading at the edge of the range is a measurement
    edge = decoder.decode(_hil_sensor(good, xgyro=39.9), time.perf_counter_ns())
    assert edge.imu is not None


def test_a_frame_path_that_keeps_failing_ends_the_flight_after_0_2_s(rig, monkeypatch):
    ap, frames, sent = rig
    core = ap.core
    for frame in frames(250):
        ap._on_frames([frame])
    t = core.estimator.estimate().time_s
    assert core.commander.handle_command(M.MAV_CMD_COMPONENT_ARM_DISARM,
                                         [1] + [math.nan] * 6, t) == M.MAV_RESULT_ACCEPTED
    for frame in frames(10):     # armed: the rotors at idle
        ap._on_frames([frame])

    def boom(*_):
        raise RuntimeError("a bug")
    monkeypatch.setattr(core, "estimate", boom)
    # GIVEN every frame's handling raising from now on (each answered with the last
    # command: open loop)
    failing = frames(50)
    for frame in failing[:49]:
        try:
            ap._on_frames([frame])
        except RuntimeError:
            ap._frame_failed(frame)
    assert core.commander.armed and max(sent[-1][1]) > 0.0
    # WHEN the 50th in a row (0.2 s) fails too, THEN the flight is terminated: motors off
    try:
        ap._on_frames([failing[49]])
    except RuntimeError:
        ap._frame_failed(failing[49])
    assert core.commander.terminated and not core.commander.armed
    assert sent[-1][1] == [0.0] * 4
    assert any("Frame path failing" in text for _, text in core.commander.status)
