# app.py - the autopilot process: bytes in, the flight core, bytes out
"""Wire the autopilot together and run it.

The loop moves bytes: sensor frames from the simulator go to the flight core
(``autopilot.core``), its rotor command goes back at once, its snapshot to the
telemetry publisher; what the ground stations sent goes to the ground-station service,
every GCS_POLL_PERIOD_S. The wall clock is read here and nowhere else: link liveness
(heartbeats, simulator silence), the cycle's time, and offboard setpoint liveness
(handed to the core as data). A repeated frame (same time_usec: the simulator lost our
answer) is answered with the last command without stepping anything again.
"""
from __future__ import annotations

import gc
import json
import math
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from autopilot.control.config import ControllerConfig
from autopilot.core import FlightCore
from autopilot.cycle_stats import CycleHistogram, CycleLoad, StageTimes
from autopilot.estimation.select import EstimatorConfig
from autopilot.gcs_service import GcsService
from autopilot.links.gcs_link import GcsLinks
from autopilot.links.mavlink import mavlink
from autopilot.links.sim_link import open_sim_link
from autopilot.messages import SensorFrame
from autopilot.mission.protocol import MissionServer
from autopilot.onboard_log import LogConfig, OnboardLog
from autopilot.parameters import ParamServer
from autopilot import telemetry
from autopilot.telemetry_publisher import TelemetryPublisher
from autopilot.vehicle.params import VehicleParams
from hilwire.serial_port import is_serial_url

__all__ = ["AutopilotConfig", "Autopilot"]

HEARTBEAT_PERIOD_S = 1.0        # wall clock
GCS_POLL_PERIOD_S = 0.002       # wall clock: ground stations are served at 500 Hz
SIM_SILENCE_S = 2.0             # wall clock: say so when the simulator stops talking
#: wall clock: the HEARTBEAT tells the state the last answer flew for this long after it
#: (a lockstep simulator held disarmed resends its frame every 20 ms)
FLOWN_STATE_S = 0.1
FRAME_BUDGET_US = 4000.0        # one simulator frame (250 Hz): a cycle's budget in real time
OVERRUN_WARN_S = 10.0           # wall clock: the longest a new overrun goes unsaid
#: Said at start-up after the law's text when the disturbance observer's feedforward flies
#: (gcs_scripts/report.py reads it)
DISTURBANCE_FF_TEXT = "Disturbance feedforward on"
FAILING_FRAMES_LIMIT = 50       # frame-path errors in a row (0.2 s) that end the flight
MAX_FRAME_JUMP_US = 1_000_000   # a sensor frame this far ahead of the last is suspect ...
JUMP_CONFIRM_FRAMES = 3         # ... until this many in a row continue it
#: Where a control cycle's wall time goes (``--stage-times``): waiting for the frame,
#: decoding it, the estimator (prediction and fusions), the control (reference, LQR,
#: mixer), encoding the answer, sending it (the system call; in lockstep it may include
#: the simulator's turn on this core), then, the answer out, telemetry (snapshot, build,
#: send), the commander's judgement of the frame (failsafes, landed detection, modes),
#: and the ground stations served since the last frame.
STAGES = ("wait", "decode", "estimate", "control", "encode", "send", "publish", "supervise",
          "gcs")
#: The autopilot's own work in a cycle (cpu_per_frame_us): all but the waits.
CPU_STAGES = ("decode", "estimate", "control", "encode", "publish", "supervise", "gcs")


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
    stage_times: Path | None = None          # write StageTimes' summary here at exit
    signing_key: bytes | None = field(default=None, repr=False)   # MAVLink 2 signing on
    signing_key_path: Path | None = None     # where SETUP_SIGNING's key is kept
    log: LogConfig | None = None             # the onboard log of every link (None: off)
    sim_bind: str | None = None              # the simulator link's local host (None: loopback)
    allow_remote: bool = False               # may a link bind beyond loopback


class Autopilot:
    """The whole autopilot process; ``run()`` until stopped."""

    def __init__(self, cfg: AutopilotConfig):
        self.cfg = cfg
        self.sim = open_sim_link(cfg.sim_url, cfg.system_id, cfg.sim_bind, cfg.allow_remote)
        self.gcs = GcsLinks(cfg.gcs_urls, cfg.system_id, signing_key=cfg.signing_key)
        self.params = ParamServer(self.gcs.mav, cfg.param_defaults, cfg.params_persisted,
                                  save=cfg.params_path, is_armed=lambda: self.core.commander.armed)
        self.core = FlightCore(cfg.vehicle, cfg.controller, cfg.estimator, self.params.values)
        self.missions = MissionServer(self.gcs.mav, system_id=cfg.system_id,
                                      feasibility=self.core.commander.mission_problem)
        self.cycles = CycleHistogram()
        self.load = CycleLoad(FRAME_BUDGET_US)
        self.publisher = TelemetryPublisher(self.gcs.mav, cfg.system_id, self.missions,
                                            self.load, self.cycles)
        self.service = GcsService(self.core, self.gcs, self.params, self.missions,
                                  self.publisher, cfg.system_id,
                                  signing_key_path=cfg.signing_key_path)
        self.running = True
        # lockstep bookkeeping
        self.last_frame_usec = -1
        self.repeated_frames = 0
        self.stale_frames = 0
        self.time_jumps = 0          # frames refused for jumping ahead (see _jumps_ahead)
        self._jump_usec: int | None = None   # a jump ahead not yet confirmed
        self._jump_seen = 0
        self.resyncs = 0             # times the simulator's resends set the clock back
        self.link_errors = 0         # ground-station sends that raised
        self._stale_usec: int | None = None  # the stale frame seen last, and how often
        self._stale_seen = 0
        self.skipped_frames = 0          # new frames estimated but not controlled (backlog)
        self.frame_errors = 0            # sensor frames whose handling raised
        self._failing_frames = 0         # ... in a row (a frame flown resets it)
        self._behind_said = (0, 0)       # (late cycles, skipped frames) last said
        self._behind_said_wall = -math.inf
        self._announced_state = None
        self.times = StageTimes(STAGES, cpu_stages=CPU_STAGES)
        self._idle_from_ns = self._gcs_ns = self._estimate_ns = 0
        self._answered_usec = -1     # the frame last answered [us, simulated]
        self._flown_state: tuple | None = None   # (armed, mode, system status) it flew
        self._flown_wall_s = -math.inf           # when [s, wall clock]
        self.core.status.append((mavlink.MAV_SEVERITY_INFO,
                                 f"quadpilot: estimator {self.core.estimator.name}, "
                                 f"{cfg.controller.type.upper()} at "
                                 f"{cfg.controller.rate_hz:g} Hz"))
        if cfg.controller.disturbance_feedforward:
            self.core.status.append((mavlink.MAV_SEVERITY_INFO, DISTURBANCE_FF_TEXT))
        # Last: a failure above leaves no log files behind
        self.log = None if cfg.log is None else self._open_log(cfg.log)

    def _open_log(self, config: LogConfig) -> OnboardLog:
        """The onboard log: files gcs0, gcs1, ... (the ground-station links in their
        order) and sim; every link hands it what it sends and receives."""
        names = [f"gcs{i}" for i in range(len(self.gcs.links))] + ["sim"]
        sim = len(names) - 1
        log = OnboardLog(config, names, streams=[sim] if is_serial_url(self.cfg.sim_url) else [])
        self.gcs.log = log.record
        self.sim.tap = log.tap(sim)
        return log

    # -- the loop ------------------------------------------------------------------
    def run(self) -> None:
        # The garbage collector runs where the loop chooses, after a cycle's answer has
        # gone out, not at whichever allocation crosses its threshold (a generation-1
        # pass, ~0.7 ms here, landed inside a control cycle every ~1400 frames). What exists
        # at start is frozen out of its scans.
        gc.freeze()
        gc.disable()
        try:
            self._loop()
        finally:
            gc.enable()

    def _loop(self) -> None:
        next_heartbeat = next_poll = 0.0
        last_frame_wall = None
        silent_reported = False
        while self.running:
            now = time.monotonic()
            state = self._heartbeat_state()
            if now >= next_heartbeat or state != self._announced_state:
                # 1 Hz on the wall clock, and at once when arming, mode or system status
                # change (a failsafe), so a ground station sees it without waiting a
                # second (many sim seconds).
                self._announced_state = state
                armed, mode, system_status = state
                self.sim.send_heartbeat()
                self.gcs.send(telemetry.heartbeat(self.gcs.mav, mode.custom_mode, armed,
                                                  system_status))
                next_heartbeat = now + HEARTBEAT_PERIOD_S
            self._idle_from_ns = time.perf_counter_ns()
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
            end_ns = time.perf_counter_ns()
            now = time.monotonic()
            if now >= next_poll:
                # Not every frame: in lockstep a frame lasts ~100 us of wall time, and
                # draining every link each time would cost more than the controller.
                next_poll = now + GCS_POLL_PERIOD_S
                self.service.serve(now)
                if self.log is not None:   # the frames since the last poll at once: in
                    self.log.service(now)  # lockstep half the cost of once a frame
            try:
                self._send_status_texts()
                self.gcs.flush()
            except Exception:          # noqa: BLE001 - a link must not end the flight
                self._link_failed()
            _collect_garbage()
            self._gcs_ns += time.perf_counter_ns() - end_ns

    def _on_frames(self, frames: list[SensorFrame]) -> None:
        """Every new frame's samples go to the estimator, in order; the commander, the
        reference and the controller run once, on the newest, and its command goes out
        at once. A backlog (real-time mode on a busy computer) is never worked through
        frame by frame: each command would leave one more frame late, and the lag is
        what loses control. In lockstep the simulator waits for each answer, so a batch
        holds one new frame (and perhaps resends of it)."""
        newest = None
        skipped = 0
        self._estimate_ns = 0
        delays = self.sim.decoder.loop_delays_s
        if delays:
            self.core.loop_delays(delays)
            delays.clear()
        for frame in frames:
            if frame.time_usec == self.last_frame_usec:
                self.repeated_frames += 1
                self._stale_usec = None
                if newest is None:   # the simulator lost our answer: the same again
                    self._answer_again(frame)
                continue
            if frame.time_usec < self.last_frame_usec and not self._resync(frame.time_usec):
                self.stale_frames += 1
                continue
            if self._jumps_ahead(frame.time_usec):
                self.time_jumps += 1
                continue
            self.last_frame_usec = frame.time_usec
            self._stale_usec = None      # a resync needs the older frame's resends in a row
            if frame.imu is None:
                # Refused samples (not finite): answered with the last command so that a
                # lockstep simulator steps on; nothing is estimated or controlled on them,
                # but the failsafes see the IMU gone (core.no_imu).
                self.core.no_imu(frame, time.monotonic())
                self._answer_again(frame)
                continue
            t0 = time.perf_counter_ns()
            self.core.estimate(frame)
            self._estimate_ns += time.perf_counter_ns() - t0
            if newest is not None:
                self.skipped_frames += 1
                skipped += 1
            newest = frame
        if skipped:
            # A burst: the command before held over the frames not flown, as late as a
            # delay of that many frames for the law (TIMESYNC sees only the newest
            # answer's, on time: a starved x2 loop flew the paper's K so for 24 s)
            self.core.loop_delays([skipped / self.cfg.controller.rate_hz])
        if newest is not None:
            self._control_frame(newest)
            self._failing_frames = 0

    def _resync(self, time_usec: int) -> bool:
        """Whether an older frame than the last flown is the simulator's own after all:
        a lockstep simulator resends the frame it waits for, so the same older frame
        JUMP_CONFIRM_FRAMES times in a row (no other frame between) means the newer one
        we flew was not its (a
        stray or corrupt datagram, a few ms ahead: within the jump limit). Answering it
        again unstalls the lockstep; the estimator takes the step back in time as a gap."""
        if time_usec != self._stale_usec:
            self._stale_usec, self._stale_seen = time_usec, 0
        self._stale_seen += 1
        if self._stale_seen < JUMP_CONFIRM_FRAMES:
            return False
        self._stale_usec, self._stale_seen = None, 0
        self.resyncs += 1
        self.last_frame_usec = time_usec - 1
        return True

    def _link_failed(self) -> None:
        """Sending to the ground stations raised (a bug, or a link that cannot take
        what is queued): say it on stderr, count it, and fly on. What was queued is
        lost, not sent again next time (it would raise again)."""
        self.link_errors += 1
        print("autopilot: error sending to the ground stations:", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        self.gcs.discard_queued()

    def _jumps_ahead(self, time_usec: int) -> bool:
        """A frame more than MAX_FRAME_JUMP_US ahead of the last one flown is refused: one
        such datagram taken would make every true frame after it stale (and the vehicle
        uncontrolled). Unless it is the clock really moving on (frames lost in a full
        receive buffer): JUMP_CONFIRM_FRAMES frames in a row, each continuing the one
        before, are taken from then on."""
        last = max(self.last_frame_usec, 0)     # a simulator's clock starts at 0
        if time_usec - last <= MAX_FRAME_JUMP_US:
            self._jump_usec, self._jump_seen = None, 0
            return False
        candidate = self._jump_usec   # a resend (lockstep, held) continues it too
        if candidate is not None and 0 <= time_usec - candidate <= MAX_FRAME_JUMP_US:
            self._jump_seen += 1
        else:
            self._jump_seen = 1
        self._jump_usec = time_usec
        return self._jump_seen < JUMP_CONFIRM_FRAMES

    def _frame_failed(self, frame: SensorFrame) -> None:
        """A bug on the frame path: say it, count it, and answer the frame with the last
        command, so that the simulator steps on and the motors are not cut."""
        self.frame_errors += 1
        self._failing_frames += 1
        print("autopilot: error on the frame path:", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        self.core.status.append((mavlink.MAV_SEVERITY_CRITICAL,
                                 f"Internal error #{self.frame_errors} on a sensor frame"))
        if self._failing_frames >= FAILING_FRAMES_LIMIT and self.core.commander.armed:
            # Every answer since was the last command, open loop: nothing flies the
            # vehicle any more. As with no attitude, the motors go off.
            self.core.commander.terminate(self.core.time_s,
                                          "Frame path failing: terminating")
            self.core.command = (0.0, 0.0, 0.0, 0.0)
        self.last_frame_usec = max(self.last_frame_usec, frame.time_usec)
        if self._answered_usec != frame.time_usec:   # (the commander's turn raised)
            self._answer_again(frame)

    def _answer_again(self, frame: SensorFrame) -> None:
        """Answer `frame` with the last command, computing nothing new."""
        self.sim.send_actuators(frame.time_usec, self.core.command, self.core.commander.armed)
        self._answered(frame)

    def _answered(self, frame: SensorFrame) -> None:
        """`frame`'s answer has gone out, flying the commander's state as it is now."""
        cmd = self.core.commander
        self._answered_usec = frame.time_usec
        self._flown_state = (cmd.armed, cmd.mode, cmd.system_status)
        self._flown_wall_s = time.monotonic()

    def _heartbeat_state(self) -> tuple:
        """(armed, mode, system status) for the HEARTBEAT: as the last answer flew it while
        the simulator talks, so that a decision the commander took after an answer is
        heard with the next, which flies it (the flight's truth then ends on the disarm
        frame, written before anyone hears of the disarm); else as the commander holds
        it (no frames: a command's effect is heard at once)."""
        if time.monotonic() - self._flown_wall_s <= FLOWN_STATE_S:
            return self._flown_state
        cmd = self.core.commander
        return cmd.armed, cmd.mode, cmd.system_status

    def _control_frame(self, frame: SensorFrame) -> None:
        core, clock = self.core, time.perf_counter_ns
        t_control = clock()
        command = core.control(frame)
        t_encode = clock()
        answer = self.sim.actuators(frame.time_usec, command, core.commander.armed)
        t_send = clock()
        # The cycle ends just before the answer goes to the system call: in lockstep the
        # send wakes the simulator, which may run on this core before the call returns
        # (its frame, not ours: "send" in the stage times).
        cycle_us = (t_send - frame.received_ns) * 1e-3
        self.sim.send_datagram(answer)
        self._answered(frame)
        t_sent = clock()
        # Telemetry first: it tells the state this answer flies, not what the commander
        # decides next (that is flown, and told, with the next answer)
        for msg in self.publisher.publish(core.time_s, core.mission_progress(),
                                          core.snapshot):
            self.gcs.send(msg)
        t_published = clock()
        core.supervise(frame, time.monotonic())
        t_supervised = clock()
        self.cycles.add(cycle_us)
        # The budget holds the frame's own work: the answer's latency and the commander's
        self.load.add(cycle_us + (t_supervised - t_published) * 1e-3)
        self._warn_if_behind()
        wait = max(0, frame.received_ns - self._idle_from_ns)
        stages = (wait, t_control - self._estimate_ns - frame.received_ns, self._estimate_ns,
                  t_encode - t_control, t_send - t_encode, t_sent - t_send,
                  t_published - t_sent, t_supervised - t_published, self._gcs_ns)
        self.times.add(sum(stages), *stages)
        self._gcs_ns = 0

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
        self.core.status.append((mavlink.MAV_SEVERITY_WARNING,
                                 f"Cycle over budget: {behind[0]} late, {behind[1]} "
                                 "frames skipped"))

    def _send_status_texts(self) -> None:
        status = self.core.status
        while status:
            severity, text = status.popleft()
            # With the simulated time (a flight log's timestamps)
            print(f"autopilot: {text} [t={self.core.time_s:.3f} s]", file=sys.stderr)
            self.gcs.send(self.gcs.mav.statustext_encode(severity, text[:50].encode()))

    def close(self) -> None:
        if self.cfg.stage_times is not None:
            try:   # the simulator knows the mode (lockstep or real time); this side not
                self.cfg.stage_times.write_text(json.dumps(
                    self.times.summary("autopilot", None), indent=1) + "\n")
            except OSError as e:
                print(f"autopilot: cannot write {self.cfg.stage_times}: {e}", file=sys.stderr)
        print(f"autopilot: frames repeated {self.repeated_frames}, stale {self.stale_frames}, "
              f"jumps ahead {self.time_jumps}, resyncs {self.resyncs}, "
              f"skipped {self.skipped_frames}, cycles over budget {self.load.overruns}, "
              f"malformed sim {self.sim.malformed}, non-finite sim {self.sim.decoder.non_finite}, "
              f"implausible sim {self.sim.decoder.implausible}, foreign sim {self.sim.foreign}, "
              f"gcs {self.gcs.malformed}, unsigned refused {self.gcs.unsigned_refused}, "
              f"bad signatures {self.gcs.bad_signatures}, replayed {self.gcs.replayed}, "
              f"gcs writes dropped {self.gcs.tx_dropped}, "
              f"offboard setpoints "
              f"refused {self.service.refused_setpoints}, handler errors {self.service.handler_errors}, "
              f"frame errors {self.frame_errors}, link errors {self.link_errors}; cycle p50 "
              f"{self.cycles.percentile(50):.0f} us, p99 {self.cycles.percentile(99):.0f} us",
              file=sys.stderr)
        self.core.close()
        self.sim.close()
        self.gcs.close()
        if self.log is not None:   # last: everything sent is in it
            print(f"autopilot: {self.log.close()}", file=sys.stderr)


def _collect_garbage() -> None:
    """What the collector would do at its default thresholds (700 allocations, then
    every 10th pass one generation up), done here: between cycles."""
    young, middle, old = gc.get_count()
    if young >= 700:
        gc.collect(2 if old >= 10 else 1 if middle >= 10 else 0)
