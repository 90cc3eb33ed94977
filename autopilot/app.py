# app.py - the autopilot process: one readable loop from sensor frame to rotor command
"""Wire the autopilot together and run it.

Per sensor frame (simulated clock): estimator -> commander -> navigator reference ->
flatness setpoint -> LQR -> inverse mixer -> HIL_ACTUATOR_CONTROLS. Then telemetry due
on the simulated clock, and whatever the ground stations sent. Link liveness
(heartbeats) runs on the wall clock. A repeated frame (same time_usec: the simulator
lost our answer) is answered with the last command without stepping anything again.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

from autopilot.commander import Commander
from autopilot.control.config import ControllerConfig
from autopilot.control.flatness import setpoint_from_flat
from autopilot.control.law import design_controller
from autopilot.cycle_stats import CycleHistogram
from autopilot.estimation.select import EstimatorConfig, make_estimator
from autopilot.links.gcs_link import GcsLinks
from autopilot.links.mavlink import mavlink
from autopilot.links.sim_link import SimFrame, SimLink
from autopilot.modes import FlightMode
from autopilot.mission.executor import MissionDefaults, MissionExecutor
from autopilot.mission.protocol import CurrentRequested, MissionReplaced, MissionServer
from autopilot.navigator import Navigator, NavigatorSettings
from autopilot import telemetry
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import VehicleParams

__all__ = ["AutopilotConfig", "Autopilot"]

HEARTBEAT_PERIOD_S = 1.0        # wall clock
GCS_POLL_PERIOD_S = 0.002       # wall clock: ground stations are served at 500 Hz
SIM_SILENCE_S = 2.0             # wall clock: say so when the simulator stops talking


@dataclass
class AutopilotConfig:
    vehicle: VehicleParams
    controller: ControllerConfig
    estimator: EstimatorConfig
    sim_url: str
    gcs_urls: list[str]
    system_id: int = 1
    navigator: NavigatorSettings = field(default_factory=NavigatorSettings)


class Autopilot:
    """The whole autopilot; ``run()`` until stopped."""

    def __init__(self, cfg: AutopilotConfig):
        self.cfg = cfg
        self.vehicle = cfg.vehicle
        self.controller, self.design = design_controller(cfg.vehicle, cfg.controller)
        self.mixer = InverseMixer(cfg.vehicle)
        self.estimator = make_estimator(cfg.estimator, cfg.vehicle.gravity_m_s2)
        self.nav = Navigator(cfg.navigator)
        self.commander = Commander(self.nav, self._make_executor, self.estimator.name)
        self.sim = SimLink(cfg.sim_url, cfg.system_id)
        self.gcs = GcsLinks(cfg.gcs_urls, cfg.system_id)
        self.missions = MissionServer(self.gcs.mav, system_id=cfg.system_id)
        self.schedule = telemetry.StreamSchedule(telemetry.DEFAULT_RATES_HZ)
        self.cycles = CycleHistogram()
        self.running = True
        # lockstep bookkeeping
        self.last_frame_usec = -1
        self.last_command = [0.0, 0.0, 0.0, 0.0]
        self.repeated_frames = 0
        self.stale_frames = 0
        self.armed_cycles = 0
        self.saturated_cycles = 0
        self._omega_max = cfg.vehicle.rotor_speed_max_rad_s
        self._idle = [cfg.vehicle.rotor_speed_min_rad_s / self._omega_max] * 4
        self._mission_link = None
        self._last_seq = None
        self._estimate = None
        self._reference = None
        self._announced_state = None
        self.commander.say(mavlink.MAV_SEVERITY_INFO,
                           f"quadpilot: estimator {self.estimator.name}, LQR at "
                           f"{cfg.controller.rate_hz:g} Hz")

    def _make_executor(self, items, origin, home_m):
        return MissionExecutor(items, origin, home_m, MissionDefaults())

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
            for frame in frames:
                self._on_frame(frame)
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

    def _on_frame(self, frame: SimFrame) -> None:
        if frame.time_usec == self.last_frame_usec:
            self.repeated_frames += 1
            self.sim.send_actuators(frame.time_usec, self.last_command, self.commander.armed)
            return
        if frame.time_usec < self.last_frame_usec:
            self.stale_frames += 1
            return
        self.last_frame_usec = frame.time_usec
        t = frame.imu.time_s
        est = self.estimator
        est.predict(frame.imu)
        if frame.gps is not None:
            est.update_gps(frame.gps)
        if frame.baro is not None:
            est.update_baro(frame.baro)
        if frame.mag is not None:
            est.update_mag(frame.mag)
        estimate = est.estimate()
        if self.commander.origin is None and est.origin is not None:
            self.commander.origin = est.origin
        self.commander.update(t, estimate)
        command = self._control(t, estimate)
        self.sim.send_actuators(frame.time_usec, command, self.commander.armed)
        self.last_command = command
        self.cycles.add((time.perf_counter_ns() - frame.received_ns) * 1e-3)
        self._estimate = estimate
        self._telemetry(t, estimate)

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
        mixed = self.mixer.mix(self.controller.update(estimate.state_vector(), sp))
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
            if mission.finished and not mission.ends_on_ground \
                    and self.commander.mode is FlightMode.AUTO_MISSION:
                self.commander.set_mode(FlightMode.AUTO_LOITER, t)
        if not due:
            return
        mav, gcs, cmd = self.gcs.mav, self.gcs, self.commander
        origin = self.estimator.origin
        for name in dict.fromkeys(due):
            if name == "ATTITUDE":
                gcs.send(telemetry.attitude(mav, estimate))
            elif name == "LOCAL_POSITION_NED" and origin is not None:
                gcs.send(telemetry.local_position(mav, estimate))
            elif name == "POSITION_TARGET_LOCAL_NED" and cmd.armed and self._reference is not None:
                gcs.send(telemetry.position_target(mav, t, self._reference))
            elif name == "GLOBAL_POSITION_INT" and origin is not None:
                gcs.send(telemetry.global_position(mav, estimate, origin, float(self.nav.home_m[2])))
            elif name == "SYS_STATUS":
                gcs.send(telemetry.sys_status(mav, estimate.healthy, cmd.armed))
            elif name == "EXTENDED_SYS_STATE":
                gcs.send(telemetry.extended_sys_state(mav, cmd.landed_state))
            elif name == "HOME_POSITION" and cmd.home_set and origin is not None:
                gcs.send(telemetry.home_position(mav, origin, self.nav.home_m, t))
            elif name == "GPS_GLOBAL_ORIGIN" and origin is not None:
                gcs.send(telemetry.gps_global_origin(mav, origin, t))
            elif name == "MISSION_CURRENT":
                gcs.send(self._mission_current())
            elif name == "NAMED_VALUE_FLOAT":
                self._send_cycle_stats(t)

    def _mission_current(self):
        mission = self.nav.mission
        if mission is None:
            state = mavlink.MISSION_STATE_NO_MISSION if not self.commander.mission_items \
                else mavlink.MISSION_STATE_NOT_STARTED
        else:
            state = mavlink.MISSION_STATE_COMPLETE if mission.finished else \
                mavlink.MISSION_STATE_ACTIVE
        return self.missions.mission_current(state)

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
        sysid = self.cfg.system_id
        for link, msg in self.gcs.poll():
            kind = msg.get_type()
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                if msg.target_system not in (0, sysid):
                    continue
                self._command(link, msg)
            elif kind.startswith("MISSION_"):
                replies = self.missions.handle(msg, now)
                if replies:
                    self._mission_link = link
                for reply in replies:
                    self.gcs.reply(link, reply)
                self._mission_events()
        if self._mission_link is not None:
            for reply in self.missions.tick(now):
                self.gcs.reply(self._mission_link, reply)

    def _mission_events(self) -> None:
        """A new mission or a new current item: re-plan a mission in flight from there."""
        t = self._estimate.time_s if self._estimate is not None else 0.0
        for event in self.missions.pop_events():
            if isinstance(event, MissionReplaced):
                self.commander.mission_items = event.items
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
        result = self.commander.handle_command(msg.command, params, t)
        self.gcs.reply(link, self.gcs.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def close(self) -> None:
        print(f"autopilot: frames repeated {self.repeated_frames}, stale {self.stale_frames}, "
              f"malformed sim {self.sim.malformed}, gcs {self.gcs.malformed}; cycle p50 "
              f"{self.cycles.percentile(50):.0f} us, p99 {self.cycles.percentile(99):.0f} us",
              file=sys.stderr)
        self.sim.close()
        self.gcs.close()
