# app.py - the autopilot process: one readable loop from sensor frame to rotor command
"""Wire the autopilot together and run it.

Per sensor frame (simulated clock): estimator -> commander -> navigator reference ->
flatness setpoint -> LQR -> inverse mixer -> HIL_ACTUATOR_CONTROLS. Then telemetry due
on the simulated clock, and whatever the ground stations sent. Link liveness
(heartbeats) runs on the wall clock. A repeated frame (same time_usec: the simulator
lost our answer) is answered with the last command without stepping anything again.
"""
from __future__ import annotations

import math
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from autopilot.commander import Commander, InvalidParam, command_integer, command_param
from autopilot.control.config import ControllerConfig
from autopilot.control.flatness import setpoint_from_flat
from autopilot.config import ConfigError
from autopilot.control.law import design_controller
from autopilot.control.lqr import UnstableLoopError
from autopilot.cycle_stats import CycleHistogram, CycleLoad
from autopilot.estimation.select import EstimatorConfig, make_estimator
from autopilot.links.gcs_link import GcsLinks
from autopilot.links.mavlink import mavlink
from autopilot.links.sim_link import SimFrame, SimLink
from autopilot.modes import FlightMode
from autopilot.mission.executor import MissionExecutor
from autopilot.mission.protocol import CurrentRequested, MissionReplaced, MissionServer
from autopilot.navigator import Navigator
from autopilot.offboard import Refusal, parse_position_target
from autopilot import parameters
from autopilot.parameters import ParamServer
from autopilot import telemetry
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import VehicleParams

__all__ = ["AutopilotConfig", "Autopilot"]

HEARTBEAT_PERIOD_S = 1.0        # wall clock
GCS_POLL_PERIOD_S = 0.002       # wall clock: ground stations are served at 500 Hz
SIM_SILENCE_S = 2.0             # wall clock: say so when the simulator stops talking
FRAME_BUDGET_US = 4000.0        # one simulator frame (250 Hz): a cycle's budget in real time
OVERRUN_WARN_S = 10.0           # wall clock: the longest a new overrun goes unsaid


@dataclass
class AutopilotConfig:
    vehicle: VehicleParams
    controller: ControllerConfig
    estimator: EstimatorConfig
    sim_url: str
    gcs_urls: list[str]
    system_id: int = 1
    param_defaults: dict[str, float] = field(default_factory=dict)   # every parameter's
    params_persisted: dict[str, float] = field(default_factory=dict)  # set ones, from the file
    params_path: Path | None = None          # where PARAM_SETs persist (None: nowhere)


#: Commands about messages, answered here (the commander flies; these only report).
_MESSAGE_COMMANDS = frozenset((
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES))
#: What MAV_CMD_REQUEST_MESSAGE can ask for: every stream, and the one-off messages.
_REQUESTABLE = {**telemetry.STREAM_IDS,
                mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "AUTOPILOT_VERSION",
                mavlink.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT"}
_WITHOUT_ESTIMATE = {"AUTOPILOT_VERSION", "HEARTBEAT", "MISSION_CURRENT",
                     "EXTENDED_SYS_STATE"}


class Autopilot:
    """The whole autopilot; ``run()`` until stopped."""

    def __init__(self, cfg: AutopilotConfig):
        self.cfg = cfg
        self.vehicle = cfg.vehicle
        self.controller, self.design = design_controller(cfg.vehicle, cfg.controller)
        self.mixer = InverseMixer(cfg.vehicle)
        self.estimator = make_estimator(cfg.estimator, cfg.vehicle.gravity_m_s2)
        self.sim = SimLink(cfg.sim_url, cfg.system_id)
        self.gcs = GcsLinks(cfg.gcs_urls, cfg.system_id)
        self.params = ParamServer(self.gcs.mav, cfg.param_defaults, cfg.params_persisted,
                                  save=cfg.params_path, is_armed=lambda: self.commander.armed)
        values = self.params.values
        self.nav = Navigator(parameters.navigator_settings(values))
        self.commander = Commander(self.nav, self._make_executor, self.estimator.name,
                                   parameters.commander_settings(values))
        self.missions = MissionServer(self.gcs.mav, system_id=cfg.system_id)
        self.schedule = telemetry.StreamSchedule(telemetry.DEFAULT_RATES_HZ)
        self.cycles = CycleHistogram()
        self.running = True
        # lockstep bookkeeping
        self.last_frame_usec = -1
        self.last_command = [0.0, 0.0, 0.0, 0.0]
        self.repeated_frames = 0
        self.stale_frames = 0
        self.skipped_frames = 0          # new frames estimated but not controlled (backlog)
        self.load = CycleLoad(FRAME_BUDGET_US)
        self._behind_said = (0, 0)       # (late cycles, skipped frames) last said
        self._behind_said_wall = -math.inf
        self.armed_cycles = 0
        self.saturated_cycles = 0
        self._omega_max = cfg.vehicle.rotor_speed_max_rad_s
        self._idle = [cfg.vehicle.rotor_speed_min_rad_s / self._omega_max] * 4
        self._mission_link = None
        self._last_seq = None
        self._last_mission_status = None
        self._mission_complete = False   # the last mission flown ran to its end
        self.refused_setpoints = 0
        self.handler_errors = 0          # ground-station messages whose handler raised
        self.frame_errors = 0            # sensor frames whose handling raised
        self._last_refusal = None        # (type_mask, frame) of the last refused setpoint
        self._setpoint_wall_s = -math.inf  # when the last offboard setpoint came [s, wall]
        self._gps = None                 # the last GPS fix (GPS_RAW_INT)
        self._battery = None             # the last battery measurement (BATTERY_STATUS)
        self._estimate = None
        self._reference = None
        self._last_mix = None            # the mixer's last MixResult (landed detection)
        self._announced_state = None
        self.commander.say(mavlink.MAV_SEVERITY_INFO,
                           f"quadpilot: estimator {self.estimator.name}, LQR at "
                           f"{cfg.controller.rate_hz:g} Hz")

    def _make_executor(self, items, origin, home_m):
        return MissionExecutor(items, origin, home_m,
                               parameters.mission_defaults(self.params.values))

    def _apply_param(self, name: str, value: float) -> str | None:
        """Put a new parameter value in force, or say why not (the server then keeps the
        old one and names the parameter). Q, R and the idle speed rebuild the controller
        or mixer; a "reboot" parameter is checked the same way (a rate or rotor limit the
        vehicle cannot fly with would stop the next start) but takes effect only then."""
        values = {**self.params.values, name: value}
        reboot = parameters.spec(name).applies == "reboot"
        try:
            vehicle = parameters.vehicle_params(self.vehicle, values)
            controller_cfg = parameters.controller_config(self.cfg.controller, values)
            design = design_controller(vehicle, controller_cfg) \
                if name.startswith("LQR_") else None
        except UnstableLoopError:
            return "loop would be unstable"
        except ConfigError:
            return f"{value:g} cannot fly (rotor limits)"
        except (ArithmeticError, ValueError):   # numpy's LinAlgError is a ValueError
            return "no LQR design for it"   # Riccati not solvable or not accurate
        if reboot:
            return None
        if design is not None:
            self.controller, self.design = design
            self.cfg.controller = controller_cfg
        if vehicle != self.vehicle:
            self.vehicle = self.cfg.vehicle = vehicle
            self.mixer = InverseMixer(vehicle)
            self._idle = [vehicle.rotor_speed_min_rad_s / self._omega_max] * 4
        self.nav.settings = parameters.navigator_settings(values)
        self.commander.settings = parameters.commander_settings(values)
        return None

    # -- the loop ------------------------------------------------------------------
    def run(self) -> None:
        next_heartbeat = next_poll = 0.0
        last_frame_wall = None
        silent_reported = False
        while self.running:
            now = time.monotonic()
            state = (self.commander.armed, self.commander.mode)
            if now >= next_heartbeat or state != self._announced_state:
                # 1 Hz on the wall clock, and at once when arming or mode change, so a
                # ground station sees it without waiting a second (many sim seconds).
                self._announced_state = state
                self.sim.send_heartbeat()
                self.gcs.send(telemetry.heartbeat(self.gcs.mav, self.commander.mode.custom_mode,
                                                  self.commander.armed))
                next_heartbeat = now + HEARTBEAT_PERIOD_S
            frames = self.sim.receive(0.05)
            if frames:
                try:
                    self._on_frames(frames)
                except Exception:          # noqa: BLE001 - the process is the controller
                    self._frame_failed(frames[-1])
            if frames:
                last_frame_wall, silent_reported = time.monotonic(), False
            elif last_frame_wall is not None and not silent_reported \
                    and time.monotonic() - last_frame_wall > SIM_SILENCE_S:
                silent_reported = True
                print("autopilot: simulator silent", file=sys.stderr)
            now = time.monotonic()
            if now >= next_poll:
                # Not every frame: in lockstep a frame lasts ~100 us of wall time, and
                # draining every link each time would cost more than the controller.
                next_poll = now + GCS_POLL_PERIOD_S
                self._serve_gcs(now)
            self._send_status_texts()
            self.gcs.flush()

    def _on_frames(self, frames: list[SimFrame]) -> None:
        """Every new frame's samples go to the estimator, in order; the commander, the
        reference and the controller run once, on the newest, and its command goes out
        at once. A backlog (real-time mode on a busy computer) is never worked through
        frame by frame: each command would leave one more frame late, and the lag is
        what loses control. In lockstep the simulator waits for each answer, so a batch
        holds one new frame (and perhaps resends of it)."""
        newest = None
        for frame in frames:
            if frame.time_usec == self.last_frame_usec:
                self.repeated_frames += 1
                if newest is None:   # the simulator lost our answer: the same again
                    self._answer_again(frame)
                continue
            if frame.time_usec < self.last_frame_usec:
                self.stale_frames += 1
                continue
            self.last_frame_usec = frame.time_usec
            if frame.imu is None:
                # Refused samples (not finite): answered with the last command so that a
                # lockstep simulator steps on; nothing is estimated or controlled on them.
                self._answer_again(frame)
                continue
            self._estimate_frame(frame)
            if newest is not None:
                self.skipped_frames += 1
            newest = frame
        if newest is not None:
            self._control_frame(newest)

    def _frame_failed(self, frame: SimFrame) -> None:
        """A bug on the frame path: say it, count it, and answer the frame with the last
        command, so that the simulator steps on and the motors are not cut."""
        self.frame_errors += 1
        print("autopilot: error on the frame path:", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        self.commander.say(mavlink.MAV_SEVERITY_CRITICAL,
                           f"Internal error #{self.frame_errors} on a sensor frame")
        self.last_frame_usec = max(self.last_frame_usec, frame.time_usec)
        self._answer_again(frame)

    def _answer_again(self, frame: SimFrame) -> None:
        """Answer `frame` with the last command, computing nothing new."""
        self.sim.send_actuators(frame.time_usec, self.last_command, self.commander.armed)

    def _estimate_frame(self, frame: SimFrame) -> None:
        est = self.estimator
        est.predict(frame.imu)
        if frame.gps is not None:
            est.update_gps(frame.gps)
            self._gps = frame.gps
        if frame.battery is not None:
            self._battery = frame.battery
        if frame.baro is not None:
            est.update_baro(frame.baro)
        if frame.mag is not None:
            est.update_mag(frame.mag)

    def _control_frame(self, frame: SimFrame) -> None:
        t = frame.imu.time_s
        est = self.estimator
        estimate = est.estimate()
        cmd = self.commander
        if cmd.origin is None and est.origin is not None:
            cmd.origin = est.origin
        # Offboard setpoints are a link: their loss is timed on the wall clock.
        cmd.setpoints_streaming = \
            time.monotonic() - self._setpoint_wall_s <= cmd.settings.offboard_loss_s
        mix = self._last_mix
        cmd.update(t, estimate, None if mix is None else
                   float(mix.wrench_achieved[0]) / self.vehicle.hover_thrust_n)
        command = self._control(t, estimate)
        self.sim.send_actuators(frame.time_usec, command, self.commander.armed)
        self.last_command = command
        cycle_us = (time.perf_counter_ns() - frame.received_ns) * 1e-3
        self.cycles.add(cycle_us)
        self.load.add(cycle_us)
        self._estimate = estimate
        self._telemetry(t, estimate)
        self._warn_if_behind()

    def _warn_if_behind(self) -> None:
        """Say so when cycles ran over their budget or frames had to be skipped, at
        once and then at most every OVERRUN_WARN_S (wall clock), with the totals."""
        behind = (self.load.overruns, self.skipped_frames)
        if behind == self._behind_said or behind == (0, 0):
            return
        now = time.monotonic()
        if now - self._behind_said_wall < OVERRUN_WARN_S:
            return
        self._behind_said, self._behind_said_wall = behind, now
        self.commander.say(mavlink.MAV_SEVERITY_WARNING,
                           f"Cycle over budget: {behind[0]} late, {behind[1]} frames skipped")

    def _control(self, t: float, estimate) -> list[float]:
        cmd = self.commander
        if not cmd.armed:
            return [0.0, 0.0, 0.0, 0.0]
        self.armed_cycles += 1
        ref = self.nav.flat(t)
        self._reference = ref
        if ref is None or cmd.motors_idle(t):
            return self._idle
        ff = self.cfg.controller
        sp = setpoint_from_flat(ref, self.vehicle, time_s=t,
                                attitude_ff=ff.attitude_feedforward,
                                thrust_ff=ff.thrust_feedforward)
        state = estimate.state_vector()
        if cmd.on_ground:
            # Spooled up but not yet airborne: horizontal position and velocity are not
            # fed back, as PX4 does until lift-off. The ground holds the vehicle, and a
            # horizontal error there only tilts it over its legs (0.3 m tipped one over).
            state = state.copy()
            state[0:2], state[3:5] = sp.x_ref[0:2], sp.x_ref[3:5]
        mixed = self._last_mix = self.mixer.mix(self.controller.update(state, sp))
        if mixed.saturated:
            self.saturated_cycles += 1
        k = 1.0 / self._omega_max
        return [w * k for w in mixed.omega_rad_s.tolist()]

    # -- telemetry on the simulated clock ------------------------------------------------
    def _telemetry(self, t: float, estimate) -> None:
        due = self.schedule.due(t)
        mission = self.nav.mission
        if mission is not None:
            for seq in mission.pop_reached():
                self.gcs.send(self.missions.item_reached(seq))
            if mission.current_seq != self._last_seq:
                self._last_seq = mission.current_seq
                self.missions.set_current(mission.current_seq)  # downloads see it too
                due.append("MISSION_CURRENT")
            self._mission_complete = mission.finished
            if mission.finished and not mission.ends_on_ground \
                    and self.commander.mode is FlightMode.AUTO_MISSION:
                self.commander.set_mode(FlightMode.AUTO_LOITER, t)
        status = self._mission_status()
        if status != self._last_mission_status:  # MISSION_CURRENT on change, too
            self._last_mission_status = status
            due.append("MISSION_CURRENT")
        for name in dict.fromkeys(due):
            if name == "NAMED_VALUE_FLOAT":
                self._send_cycle_stats(t)
                continue
            msg = self._message(name, t, estimate)
            if msg is not None:
                self.gcs.send(msg)

    def _message(self, name: str, t: float, estimate):
        """The telemetry message `name` now, or None when there is nothing to say yet."""
        mav, cmd = self.gcs.mav, self.commander
        origin = self.estimator.origin
        if name == "ATTITUDE":
            return telemetry.attitude(mav, estimate)
        if name == "ATTITUDE_QUATERNION":
            return telemetry.attitude_quaternion(mav, estimate)
        if name == "LOCAL_POSITION_NED":
            return telemetry.local_position(mav, estimate) if origin is not None else None
        if name == "POSITION_TARGET_LOCAL_NED":
            ref = self._reference
            return telemetry.position_target(mav, t, ref) if cmd.armed and ref is not None \
                else None
        if name == "GLOBAL_POSITION_INT":
            return None if origin is None else telemetry.global_position(
                mav, estimate, origin, float(self.nav.home_m[2]))
        if name == "GPS_RAW_INT":
            return telemetry.gps_raw_int(mav, self._gps) if self._gps is not None else None
        if name == "VFR_HUD":
            return None if origin is None else telemetry.vfr_hud(
                mav, estimate, origin, self._throttle())
        if name == "BATTERY_STATUS":
            return telemetry.battery_status(mav, self._battery) \
                if self._battery is not None else None
        if name == "SYS_STATUS":
            return telemetry.sys_status(mav, self.estimator.sensor_health(t), estimate.healthy,
                                        cmd.armed, self._battery, armable=cmd.armable,
                                        load_permille=self.load.permille)
        if name == "EXTENDED_SYS_STATE":
            return telemetry.extended_sys_state(mav, cmd.landed_state)
        if name == "HOME_POSITION":
            return telemetry.home_position(mav, origin, self.nav.home_m, t) \
                if cmd.home_set and origin is not None else None
        if name == "GPS_GLOBAL_ORIGIN":
            return telemetry.gps_global_origin(mav, origin, t) if origin is not None else None
        if name == "MISSION_CURRENT":
            return self._mission_current()
        if name == "HEARTBEAT":
            return telemetry.heartbeat(mav, cmd.mode.custom_mode, cmd.armed)
        if name == "AUTOPILOT_VERSION":
            return telemetry.autopilot_version(mav, self.cfg.system_id)
        return None

    def _throttle(self) -> float:
        """Mean rotor command [0..1] of the last answer (VFR_HUD's throttle)."""
        return sum(self.last_command) / 4.0

    def _mission_status(self) -> tuple[int, int]:
        """MISSION_CURRENT's (mission_state, mission_mode)."""
        mission, cmd = self.nav.mission, self.commander
        if mission is not None:
            state = mavlink.MISSION_STATE_COMPLETE if mission.finished else \
                mavlink.MISSION_STATE_ACTIVE
        elif not cmd.mission_items:
            state = mavlink.MISSION_STATE_NO_MISSION
        else:  # a finished mission stays COMPLETE after the switch to Hold, until replaced
            state = mavlink.MISSION_STATE_COMPLETE if self._mission_complete else \
                mavlink.MISSION_STATE_NOT_STARTED
        if not cmd.mission_items:
            return state, 0                          # mode unknown: no mission
        return state, 1 if cmd.mode is FlightMode.AUTO_MISSION else 2  # 2: not in mission mode

    def _mission_current(self):
        return self.missions.mission_current(*self._mission_status())

    def _send_cycle_stats(self, t: float) -> None:
        ms = int(t * 1000) & 0xFFFFFFFF
        c = self.cycles
        sat = self.saturated_cycles / self.armed_cycles if self.armed_cycles else 0.0
        for name, value in (("CYC_P50", c.percentile(50)), ("CYC_P99", c.percentile(99)),
                            ("CYC_MAX", c.max_us), ("SAT_FRAC", sat)):
            self.gcs.send(self.gcs.mav.named_value_float_encode(ms, name.encode(), value))

    def _send_status_texts(self) -> None:
        while self.commander.status:
            severity, text = self.commander.status.popleft()
            print(f"autopilot: {text}", file=sys.stderr)
            self.gcs.send(self.gcs.mav.statustext_encode(severity, text[:50].encode()))

    # -- ground stations -----------------------------------------------------------------
    def _serve_gcs(self, now: float) -> None:
        for link, msg in self.gcs.poll():
            try:
                self._gcs_message(link, msg, now)
            except Exception as error:     # noqa: BLE001 - no message may end the flight
                self._handler_failed(link, msg, error)
        if self._mission_link is not None:
            for reply in self.missions.tick(now):
                self.gcs.reply(self._mission_link, reply)

    def _handler_failed(self, link, msg, error: Exception) -> None:
        """A handler raised: answer the sender with the protocol's failure, say it,
        count it, and fly on (the process is the vehicle's only controller)."""
        self.handler_errors += 1
        kind = msg.get_type()
        print(f"autopilot: error handling {kind}: {error!r}", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        self.commander.say(mavlink.MAV_SEVERITY_CRITICAL,
                           f"Internal error #{self.handler_errors} on {kind}, refused")
        mav = self.gcs.mav
        try:
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                self.gcs.reply(link, mav.command_ack_encode(
                    msg.command, mavlink.MAV_RESULT_FAILED, 0, 0,
                    msg.get_srcSystem(), msg.get_srcComponent()))
            elif kind.startswith("MISSION_"):
                self.gcs.reply(link, mav.mission_ack_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ERROR,
                    getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)))
        except Exception:                   # noqa: BLE001 - the answer is best effort
            traceback.print_exc(file=sys.stderr)

    def _gcs_message(self, link, msg, now: float) -> None:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system in (0, self.cfg.system_id):
                self._command(link, msg)
        elif kind.startswith("PARAM_"):
            replies = self.params.handle(msg, self._apply_param)
            for name in self.params.pop_changes():
                print(f"autopilot: parameter {name} = {self.params.values[name]:g}",
                      file=sys.stderr)
            # A SET's answer goes to every link (the spec: other GCSs learn of it too).
            send = self.gcs.send if kind == "PARAM_SET" else \
                (lambda m, link=link: self.gcs.reply(link, m))
            for reply in replies:
                send(reply)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._offboard_setpoint(msg)
        elif kind.startswith("MISSION_"):
            replies = self.missions.handle(msg, now)
            if replies:
                self._mission_link = link
            for reply in replies:
                self.gcs.reply(link, reply)
            self._mission_events()

    def _offboard_setpoint(self, msg) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: to the commander, or refused with a reason (said
        once per kind of refusal: a companion streams them at 20 Hz or more)."""
        if msg.target_system not in (0, self.cfg.system_id):
            return
        t = self._estimate.time_s if self._estimate is not None else 0.0
        setpoint = parse_position_target(msg, t)
        if isinstance(setpoint, Refusal):
            self.refused_setpoints += 1
            key = (setpoint.type_mask, setpoint.coordinate_frame)
            if key != self._last_refusal:
                self._last_refusal = key
                self.commander.say(mavlink.MAV_SEVERITY_WARNING, setpoint.reason)
            return
        self._last_refusal = None
        self._setpoint_wall_s = time.monotonic()
        self.commander.offboard_setpoint(setpoint, t)

    def _mission_events(self) -> None:
        """A new mission or a new current item: re-plan a mission in flight from there."""
        t = self._estimate.time_s if self._estimate is not None else 0.0
        for event in self.missions.pop_events():
            if isinstance(event, MissionReplaced):
                self.commander.mission_items = event.items
                self._mission_complete = False
            flying = self.nav.mission is not None and self.commander.armed
            if flying and isinstance(event, (MissionReplaced, CurrentRequested)):
                if self.commander.mission_items:
                    self.nav.mission.start(t, self.nav.flat(t), seq=event.current_seq
                                           if isinstance(event, MissionReplaced) else event.seq)

    def _command(self, link, msg) -> None:
        if msg.get_type() == "COMMAND_LONG":
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7]
        else:  # COMMAND_INT: x, y are scaled integers, z a float
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7,
                      msg.y * 1e-7, msg.z]
        t = self._estimate.time_s if self._estimate is not None else 0.0
        replies = []
        if msg.command in _MESSAGE_COMMANDS:
            try:
                result = self._message_command(msg.command, params, t, replies)
            except InvalidParam as bad:
                self.commander.say(mavlink.MAV_SEVERITY_WARNING,
                                   f"Command {msg.command} denied: {bad}")
                result, replies = mavlink.MAV_RESULT_DENIED, []
        else:
            result = self.commander.handle_command(msg.command, params, t)
        # The ACK first, then what was asked for (MAVLink's message-request order).
        self.gcs.reply(link, self.gcs.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for reply in replies:
            self.gcs.reply(link, reply)

    def _message_command(self, command: int, params: list[float], t: float,
                         replies: list) -> int:
        """SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE and the legacy capabilities request.

        Intervals are on the simulated clock, like every stream. A message id this
        autopilot does not send is refused (DENIED: the command is known, its id is not).
        """
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            replies.append(self._message("AUTOPILOT_VERSION", t, self._estimate))
            return mavlink.MAV_RESULT_ACCEPTED
        msg_id = command_integer(params[0])
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:  # param2: whose interval
                return self._message_command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, params[1:],
                                             t, replies)
            name = _REQUESTABLE.get(msg_id)
            if name is None:
                return mavlink.MAV_RESULT_DENIED
            reply = self._message(name, t, self._estimate) if self._estimate is not None \
                or name in _WITHOUT_ESTIMATE else None
            if reply is None:  # known, but nothing to say yet (no fix, no home, ...)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            replies.append(reply)
            return mavlink.MAV_RESULT_ACCEPTED
        name = telemetry.STREAM_IDS.get(msg_id)
        if name is None:
            return mavlink.MAV_RESULT_DENIED
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            replies.append(telemetry.message_interval(
                self.gcs.mav, msg_id, self.schedule.interval_s(name)))
            return mavlink.MAV_RESULT_ACCEPTED
        interval_us = command_param(params[1])  # SET_MESSAGE_INTERVAL
        if interval_us is None:
            return mavlink.MAV_RESULT_DENIED
        # -1 disables, 0 restores the default rate, > 0 is the interval [us].
        self.schedule.set_interval(name, None if interval_us == 0 else
                                   (0.0 if interval_us < 0 else interval_us * 1e-6))
        return mavlink.MAV_RESULT_ACCEPTED

    def close(self) -> None:
        print(f"autopilot: frames repeated {self.repeated_frames}, stale {self.stale_frames}, "
              f"skipped {self.skipped_frames}, cycles over budget {self.load.overruns}, "
              f"malformed sim {self.sim.malformed}, non-finite sim {self.sim.decoder.non_finite}, "
              f"gcs {self.gcs.malformed}, offboard setpoints "
              f"refused {self.refused_setpoints}, handler errors {self.handler_errors}, "
              f"frame errors {self.frame_errors}; cycle p50 "
              f"{self.cycles.percentile(50):.0f} us, p99 {self.cycles.percentile(99):.0f} us",
              file=sys.stderr)
        self.sim.close()
        self.gcs.close()
