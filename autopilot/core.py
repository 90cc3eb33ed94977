# core.py - the flight core: a sensor frame in, a rotor command and a snapshot out (no I/O)
"""Everything that flies, as one pure object: estimator -> navigator (the reference,
evaluated once per frame: the one call that moves a mission's clock) -> flatness
setpoint (less what the disturbance observer measures the world adds) -> LQR
(redesigned for the loop's measured delay when there is one,
`autopilot.control.delay_lqr`) -> inverse mixer: the rotor command. Then, once the
command is out, the commander (failsafes, landed and crash detection, mode changes,
a mission's items reached) judges the frame just flown; what it decides is flown from
the next frame on, 4 ms later. PX4 splits it the same way: its commander is a task of
its own at 100 Hz, apart from the rate loop, and the controllers fly the last
vehicle_control_mode it published. No sockets, no clock of its own: the simulated time
comes with each frame, and the wall clock (offboard setpoint liveness, a link's
judgement) is passed in as data, so a lockstep flight is the same whatever the wall
clock does.

The process (``autopilot.app``), ``experiments.sensor_flight`` and the benchmarks all
fly this object, so an in-process figure is the same code without the sockets.

Inputs between frames (commands, offboard setpoints, a new mission, parameters) are
method calls; each answers with its result. What the core has to say (status texts)
waits in ``status`` for the caller to send.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

from autopilot import parameters
from autopilot.commander import Commander
from autopilot.config import ConfigError
from autopilot.control.config import ControllerConfig
from autopilot.control.delay_adaptation import DelayAdaptation
from autopilot.control.delay_lqr import (MAX_DELAY_FRAMES, DelayedLqrController,
                                         design_for_delay)
from autopilot.control.disturbance import DisturbanceObserver
from autopilot.control.flatness import setpoint_from_flat
from autopilot.control.law import MAX_TILT_ERROR_RAD, design_controller
from autopilot.control.lqr import UnstableLoopError
from autopilot.control.reset_blend import ResetBlend
from autopilot.estimation.select import EstimatorConfig, make_estimator
from autopilot.failsafe import Condition
from autopilot.links.mavlink import mavlink
from autopilot.messages import (MissionProgress, SensorFrame, Setpoint, Snapshot,
                                StateEstimate)
from autopilot.mission.executor import MissionExecutor
from autopilot.modes import FlightMode
from autopilot.navigator import Navigator
from autopilot.vehicle.mixer import InverseMixer
from autopilot.vehicle.params import VehicleParams

__all__ = ["FlightCore"]

_OFF = (0.0, 0.0, 0.0, 0.0)
LIFT_OFF_M = 0.15    # this far above where it stood, the vehicle is off the ground [m]
#: The tilt a horizontal error may ask for while taking off, off the ground but not yet
#: in the air by the landed detector [rad] (PX4's MPC_TILTMAX_LND, 12 deg: its
#: position control holds the tilt there until its takeoff state is "flight"), and how
#: fast the limit then rises to the law's own [rad/s] (PX4 slews it at 0.2 rad/s)
TAKEOFF_TILT_RAD = math.radians(12.0)
TILT_LIMIT_SLEW_RAD_S = 0.2
#: The tilt the reference's own attitude and an error's together may ask for [rad]
#: (PX4's MPC_TILTMAX_AIR): the disturbance observer's feedforward leans into a wind by
#: up to 35 deg, and an error's tilt on top of that took a heavy vehicle lifting off in
#: an 8 m/s wind to 62 deg at 1.6 m, where it lost its height and hit the ground
TOTAL_TILT_RAD = math.radians(45.0)
MIN_ERROR_TILT_RAD = math.radians(5.0)   # what an error may always ask for [rad]


class FlightCore:
    """One vehicle's flight software without its links.

    Per frame: ``estimate(frame)`` for every new frame, ``control(frame)`` on the
    newest, and once its command has gone out ``supervise(frame, wall_s)``;
    ``snapshot()`` says what happened.
    """

    def __init__(self, vehicle: VehicleParams, controller: ControllerConfig,
                 estimator: EstimatorConfig, values: Mapping[str, float]):
        self.vehicle = vehicle
        self.controller_cfg = controller
        self.controller, self.design = design_controller(vehicle, controller)
        pid = controller.type == "pid"
        if pid:   # its module only for it, not on the start path (tests/test_footprint.py)
            from autopilot.control.pid_cascade import (PidCascadeController, derive_gains,
                                                       gains_for_delay)
        self.delay = DelayAdaptation(vehicle, controller,
                                     gains_for_delay if pid else design_for_delay,
                                     "PID" if pid else "LQR")
        # The baseline cascade (--controller pid) flies instead of any LQR
        self.pid = PidCascadeController(vehicle, derive_gains(vehicle, controller.rate_hz)) \
            if pid else None
        # The discrete law flown instead of the paper's K: the LQI's, or the LQR's for a
        # late loop (None: the paper's K)
        self.delayed: DelayedLqrController | None = self._undelayed_law()
        self.mixer = InverseMixer(vehicle)
        # What the world adds, cancelled in the feedforward (None: not flown)
        self.disturbance = self._disturbance_observer(vehicle)
        self._disturbance_t_s: float | None = None
        self.estimator = make_estimator(estimator, vehicle.gravity_m_s2)
        self._values = dict(values)
        self.nav = Navigator(parameters.navigator_settings(values))
        self.commander = Commander(self.nav, self._make_executor, self.estimator.name,
                                   parameters.commander_settings(values))
        self.status = self.commander.status      # (MAV_SEVERITY, text) to send
        self.armed_cycles = 0
        self.saturated_cycles = 0
        self.command: tuple[float, ...] = _OFF   # the last rotor command [0..1 of max]
        self.saturated = False                   # the mixer desaturated it
        # Commands are shares of the maximum speed the simulator was started with.
        self._k_omega = 1.0 / vehicle.rotor_speed_max_rad_s
        self._idle = (vehicle.rotor_speed_min_rad_s * self._k_omega,) * 4
        self._last_mix = None                    # the mixer's last MixResult
        self._estimate = None
        self._reference = None
        self._gps = None
        self._battery = None
        self._reached: tuple = ()
        self._mission_complete = False           # the last mission flown ran to its end
        self._setpoint_wall_s = -math.inf        # when the last offboard setpoint came
        self._gcs_heard_wall_s: float | None = None   # a ground station's last HEARTBEAT
        self._frame_time_s = 0.0
        self._ground_z_m = math.nan              # the height it stood at [m, local ENU]
        self._lifted = False                     # off the ground since it spooled up
        self._reset_blend = ResetBlend()         # the reference across estimator resets
        self._tilt_limit_rad = TAKEOFF_TILT_RAD  # what an error may ask for now (LQR)

    def _undelayed_law(self) -> DelayedLqrController | None:
        """The law for a loop with no delay: the paper's K (None) for ``lqr``; for
        ``lqi`` its discrete design for 0 frames (milliseconds: designed here)."""
        if self.controller_cfg.type != "lqi":
            return None
        return DelayedLqrController(design_for_delay(self.vehicle, self.controller_cfg, 0, 0))

    def _disturbance_observer(self, vehicle: VehicleParams) -> DisturbanceObserver | None:
        if not self.controller_cfg.disturbance_feedforward:
            return None
        return DisturbanceObserver(vehicle.mass_kg, vehicle.drag_n_per_m_s,
                                   vehicle.motor_time_constant_s, vehicle.gravity_m_s2)

    def _make_executor(self, items, origin, home_m):
        return MissionExecutor(items, origin, home_m, parameters.mission_defaults(self._values))

    @property
    def time_s(self) -> float:
        """The simulated time of the newest frame controlled (or refused for its IMU) [s]
        (0 before the first)."""
        return self._frame_time_s

    # -- per frame ---------------------------------------------------------------------
    def estimate(self, frame: SensorFrame) -> None:
        """Feed the frame's samples to the estimator, in their order (every frame). Its
        covariance and fusion wait for `supervise` (or the next frame's `estimate`)."""
        est = self.estimator
        est.propagate(frame.imu)
        if frame.gps is not None:
            est.update_gps(frame.gps)
            self._gps = frame.gps
        if frame.battery is not None:
            self._battery = frame.battery
        if frame.baro is not None:
            est.update_baro(frame.baro)
        if frame.mag is not None:
            est.update_mag(frame.mag)

    def control(self, frame: SensorFrame,
                flown_on: StateEstimate | None = None) -> tuple[float, ...]:
        """Reference, LQR and mixer on the newest estimate, in the modes and with the
        decisions the commander took on the frame before: the rotor command.

        flown_on: a state to fly on instead of the estimator's (experiments that fly the
        estimator open loop give the true state: commander, navigator and LQR then see
        it); None: the estimate."""
        t = self._frame_time_s = frame.imu.time_s
        self._adapt_to_delay()
        estimate = self.estimator.estimate() if flown_on is None else flown_on
        self._estimate = estimate
        shift = self.estimator.take_reset_shift()
        if shift is not None and flown_on is None and self.commander.armed:
            self._reset_blend.start(t, shift)
        self.command = self._rotor_command(t, estimate, frame.imu.accel_m_s2)
        return self.command

    def supervise(self, frame: SensorFrame, wall_s: float) -> None:
        """The estimator's covariance and a queued fusion, the commander on the frame
        `control` just flew (its estimate, reference and mix), then the mission's items
        reached; flown from the next frame on. Off the path from a frame to its command:
        the caller sends that first.

        wall_s: the wall clock [s] now (monotonic), for offboard setpoint liveness."""
        t = self._frame_time_s
        self.estimator.settle()   # (the next frame's estimate holds its fusion)
        self._update_commander(t, self._estimate, wall_s, True, frame.imu.accel_m_s2)
        self._mission_events(t)

    def loop_delays(self, delays_s) -> None:
        """Loop delays measured on the simulator link [s, simulated]: the time from a
        frame to the moment its command is applied (TIMESYNC)."""
        self.delay.add(delays_s)
        self._judge_control()

    def _judge_control(self) -> None:
        """The pre-arm check of the law against the delays measured."""
        delayed, unfit = self.delayed, None
        if self.pid is not None:
            # Its procedure keeps every loop's margins at any delay (tests/
            # test_pid_cascade.py), but 100 ms late its position loop is 0.11 rad/s: no
            # law takes off beyond what the LQR's designs go to
            if self.delay.range_frames[1] > MAX_DELAY_FRAMES:
                unfit = "loop delay too long for the PID"
        elif delayed is not None and not delayed.design.robust:
            unfit = "no stable LQR for the loop delay"
        self.commander.control_fitness(self.delay.unfit(unfit))

    def _adapt_to_delay(self) -> None:
        """Fly a design that finished on the worker, and start one the delays ask for."""
        adaptation = self.delay
        was_designing = adaptation.designing
        try:
            design = adaptation.poll()
        except Exception as exc:        # noqa: BLE001 - the law flown now stays
            self.status.append((mavlink.MAV_SEVERITY_ERROR, f"Delay design failed: {exc}"))
            design = False
        if design is not False:
            self._fly_design(design)
        if design is not False or adaptation.designing != was_designing:
            self._judge_control()

    def _fly_design(self, design) -> None:
        """Fly `design` (None: the paper's K) from the next frame on, and say so."""
        lo, hi = self.delay.range_frames
        period_ms = 1e3 / self.controller_cfg.rate_hz
        if self.pid is not None:    # PID gains for the delay, or for none
            from autopilot.control.pid_cascade import PidCascadeController, derive_gains
            gains = derive_gains(self.vehicle, self.controller_cfg.rate_hz) \
                if design is None else design
            if gains == self.pid.gains:
                return              # (they depend on the longest delay only)
            old, self.pid = self.pid, PidCascadeController(self.vehicle, gains)
            # the integrators carry over: what they hold is the world's, not the gains'
            self.pid.vel_int, self.pid.rate_int = list(old.vel_int), list(old.rate_int)
            text = f"Loop delay {lo * period_ms:.0f}-{hi * period_ms:.0f} ms: "
            if hi <= MAX_DELAY_FRAMES:
                self.status.append((mavlink.MAV_SEVERITY_WARNING,
                                    text + f"PID for {hi * period_ms:.0f} ms"))
            else:   # (flown all the same, margins kept; arming is refused)
                self.status.append((mavlink.MAV_SEVERITY_CRITICAL,
                                    text + f"PID for {hi * period_ms:.0f} ms, too slow to fly"))
            return
        if design is None:
            self.delayed = self._undelayed_law()
            self.status.append((mavlink.MAV_SEVERITY_INFO, "Loop delay gone"))
            return
        self.delayed = DelayedLqrController(design, follows=self.delayed)
        text = f"Loop delay {lo * period_ms:.0f}-{hi * period_ms:.0f} ms: "
        if design.robust:
            self.status.append((mavlink.MAV_SEVERITY_WARNING, text + (
                f"LQR for {design.delay_frames * period_ms:.0f} ms, R x{design.r_scale:g}")))
        else:   # (flown all the same: the best there is; arming is refused)
            self.status.append((mavlink.MAV_SEVERITY_CRITICAL, text + "no stable LQR"))

    def no_imu(self, frame: SensorFrame, wall_s: float) -> tuple[float, ...]:
        """A frame whose IMU sample was refused (not finite): nothing is estimated or
        flown on it, but the failsafes see it (the attitude is lost after
        ``failsafe.IMU_LOSS_S``); the command stays the last one, or off once the flight
        is terminated."""
        self._frame_time_s = frame.time_usec * 1e-6
        self._update_commander(self._frame_time_s, self.estimator.estimate(), wall_s, False)
        if not self.commander.armed:
            self.command, self.saturated = _OFF, False
        return self.command

    def _update_commander(self, t: float, estimate: StateEstimate, wall_s: float,
                          imu_valid: bool, specific_force_flu=None) -> None:
        cmd = self.commander
        if cmd.origin is None and self.estimator.origin is not None:
            cmd.set_origin(self.estimator.origin)
        mix = self._last_mix
        streaming = wall_s - self._setpoint_wall_s <= cmd.settings.offboard_loss_s
        cmd.update(t, estimate, self._reference,
                   None if mix is None else
                   float(mix.wrench_achieved[0]) / self.vehicle.hover_thrust_n, streaming,
                   wall_s, self._gcs_heard_wall_s, imu_valid,
                   None if self._battery is None else self._battery.remaining_frac,
                   specific_force_flu, *self._rotors_at_max(mix))

    def _rotors_at_max(self, mix) -> tuple[int | None, bool]:
        """(the one rotor 1..4 `mix` holds at its maximum speed while the others are
        below it, else None: none is, or more, as a full-power climb pins them together;
        whether some are there and not all: the mixer out of torque)."""
        if mix is None:
            return None, False
        w_max = self.mixer.omega_max_rad_s - 1e-6
        at_max = [i for i, w in enumerate(mix.omega_rad_s.tolist()) if w >= w_max]
        return (at_max[0] + 1 if len(at_max) == 1 else None), 0 < len(at_max) < 4

    def _rotor_command(self, t: float, estimate: StateEstimate,
                       specific_force_flu) -> tuple[float, ...]:
        cmd = self.commander
        self.saturated = False
        delayed, pid = self.delayed, self.pid
        if not cmd.armed:
            self._reference = None
            self._reset_laws()
            self._ground_z_m, self._lifted = estimate.position_m[2], False
            self._reset_blend.clear()
            return _OFF
        self.armed_cycles += 1
        ref = self._reference = self._reset_blend.apply(
            t, self.nav.advance(t), not self.nav.follows_estimate_horizontally)
        if ref is None or cmd.motors_idle(t):
            self._reset_laws()
            self._ground_z_m, self._lifted = estimate.position_m[2], False
            self._reset_blend.clear()
            return self._idle
        x = estimate.state_vector()
        # Latched until it idles or disarms: a heavy vehicle in a gusty wind that dipped
        # back under LIFT_OFF_M lost its horizontal feedback and its attitude priority
        # there, and bounced at 0.1-0.6 m, tilted 30-57 deg, for 10 s
        lifted = self._lifted = (self._lifted or not cmd.on_ground
                                 or x[2] - self._ground_z_m > LIFT_OFF_M)
        disturbance = self._observe_disturbance(t, estimate, specific_force_flu,
                                                lifted and not cmd.on_ground)
        ff = self.controller_cfg
        sp = setpoint_from_flat(ref, self.vehicle, time_s=t,
                                attitude_ff=ff.attitude_feedforward,
                                thrust_ff=ff.thrust_feedforward,
                                disturbance_m_s2=disturbance)
        if not lifted:
            # Spooled up but not yet off the ground: horizontal position and velocity are
            # not fed back, as PX4 does until lift-off. The ground holds the vehicle, and
            # a horizontal error there only tilts it over its legs (0.3 m tipped one
            # over). Off it, they are, long before the landed state says "in the air"
            # (0.5 m): a 5 m/s wind had blown it 1.9 m away by then. And the mixer keeps
            # the thrust before the torques until then (mixer.py, step 1).
            x[0:2], x[3:5] = sp.x_ref[0:2], sp.x_ref[3:5]
        elif cmd.descending:
            # Landing without position (a failsafe): the dead-reckoned position drifts
            # and is not fed back; the velocity, integrated from the IMU, stays good
            # for the descent and brakes the vehicle (PX4's velocity-only control),
            # unless it is not finite either (the estimator failsafe's descent).
            x[0:2] = sp.x_ref[0:2]
            if not (math.isfinite(x[3]) and math.isfinite(x[4])):
                x[3:5] = sp.x_ref[3:5]
        if pid is not None:
            if cmd.on_ground:
                pid.reset()       # PX4 integrates nothing while landed
            ax, ay, az = ref.acceleration_m_s2.tolist()
            dx, dy, dz = disturbance
            mixed = self._last_mix = self.mixer.mix(
                pid.update(x, sp, (ax - dx, ay - dy, az - dz)), lifted)
            pid.sent(mixed.wrench_achieved, mixed.saturated)
        elif delayed is None:
            self.controller.max_tilt_error_rad = self._tilt_limit(cmd.on_ground, sp)
            mixed = self._last_mix = self.mixer.mix(self.controller.update(x, sp), lifted)
        else:   # frame numbers: the frames a burst skipped enter its model
            frame = round(t * self.controller_cfg.rate_hz)
            delayed.max_tilt_error_rad = self._tilt_limit(cmd.on_ground, sp)
            mixed = self._last_mix = self.mixer.mix(delayed.update(x, sp, frame), lifted)
            # (an LQI integrates only what the mixer delivered, and only in the air)
            delayed.sent(mixed.wrench_achieved, sp, not (mixed.saturated or cmd.on_ground))
        if mixed.saturated:
            self.saturated_cycles += 1
            self.saturated = True
        if self.disturbance is not None:
            self.disturbance.thrust_sent(float(mixed.wrench_achieved[0]),
                                         1.0 / self.controller_cfg.rate_hz)
        k = self._k_omega
        return tuple(w * k for w in mixed.omega_rad_s.tolist())

    def _tilt_limit(self, on_ground: bool, setpoint: Setpoint) -> float:
        """The tilt an error may ask for this frame [rad]: PX4's landing tilt until the
        landed detector says it flies (a heavy vehicle lifting off in an 8 m/s wind,
        its horizontal feedback on at 0.15 m, tilted 32 deg at 0.2 m, sank and tipped
        over), then rising to the law's own limit; and at most what the reference's
        own tilt leaves of ``TOTAL_TILT_RAD`` (never below ``MIN_ERROR_TILT_RAD``)."""
        if on_ground:
            limit = TAKEOFF_TILT_RAD
        else:
            limit = min(MAX_TILT_ERROR_RAD, self._tilt_limit_rad
                        + TILT_LIMIT_SLEW_RAD_S / self.controller_cfg.rate_hz)
        self._tilt_limit_rad = limit
        phi, theta = setpoint.x_ref[6], setpoint.x_ref[7]
        left = TOTAL_TILT_RAD - math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta))))
        return min(limit, max(MIN_ERROR_TILT_RAD, left))

    def _observe_disturbance(self, t: float, estimate: StateEstimate, specific_force_flu,
                             flying: bool) -> tuple[float, float, float]:
        """The disturbance to cancel this frame [m/s^2, ENU]; zero when not observed."""
        observer = self.disturbance
        if observer is None:
            return (0.0, 0.0, 0.0)
        last, self._disturbance_t_s = self._disturbance_t_s, t
        dt = 0.0 if last is None else t - last
        lo, hi = self.delay.range_frames   # (the law's: the delays measured)
        observer.delay_frames = (lo + hi) // 2
        mix = self._last_mix
        return observer.update(dt, specific_force_flu, self.estimator.accel_bias_m_s2,
                               estimate.quaternion, estimate.velocity_m_s, flying,
                               mix is not None and mix.saturated)

    def _reset_laws(self) -> None:
        """Nothing is flown (disarmed, spooling, no reference): no law keeps state."""
        if self.disturbance is not None:
            self.disturbance.reset()
            self._disturbance_t_s = None
        if self.delayed is not None:
            self.delayed.reset()
        if self.pid is not None:
            self.pid.reset()

    def _mission_events(self, t: float) -> None:
        """Items reached this frame; a finished mission that does not land is Hold."""
        mission = self.nav.mission
        if mission is None:
            self._reached = ()
            return
        self._reached = tuple(mission.pop_reached())
        self._mission_complete = mission.finished
        if mission.finished and not mission.ends_on_ground \
                and self.commander.mode is FlightMode.AUTO_MISSION:
            self.commander.set_mode(FlightMode.AUTO_LOITER, t)

    def mission_progress(self) -> MissionProgress:
        """The mission's events of the last frame (cheap: every frame's telemetry asks)."""
        mission = self.nav.mission
        return MissionProgress(self._reached, None if mission is None else mission.current_seq,
                               *self._mission_status())

    def snapshot(self, estimator_status: bool = True) -> Snapshot:
        """What happened (telemetry takes one when a stream is due). estimator_status:
        with the estimator's innovation status (about 8 us: telemetry asks for it when
        ESTIMATOR_STATUS is due, and the in-process experiments, which take one every
        frame for their log, leave it out)."""
        cmd, est, t = self.commander, self.estimator, self.time_s
        progress = self.mission_progress()
        return Snapshot(
            t, self._estimate, self._reference, cmd.armed, cmd.armable, cmd.mode,
            cmd.landed_state, cmd.home_set, self.nav.home_m, est.origin,
            est.sensor_health(t) if self._estimate is not None else None, self._gps,
            self._battery, sum(self.command) / 4.0,
            progress.seq, progress.reached, progress.state, progress.mode,
            self.saturated, self.saturated_cycles / self.armed_cycles if self.armed_cycles else 0.0,
            cmd.system_status, self._fence_status(),
            est.status() if estimator_status else None)

    def _fence_status(self) -> tuple[bool, bool]:
        """(the geofence has a limit, it is not breached)."""
        fs = self.commander.settings.failsafe
        return (fs.fence_horizontal_m > 0 or fs.fence_vertical_m > 0,
                Condition.GEOFENCE not in self.commander.failsafe.active)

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

    def close(self) -> None:
        """Stop what runs beside the core (the delay design's worker process)."""
        self.delay.close()

    # -- between frames ------------------------------------------------------------------
    def handle_command(self, command: int, params: list[float]) -> int:
        """A flight command (arm, takeoff, modes, ...): its MAV_RESULT."""
        return self.commander.handle_command(command, params, self.time_s)

    def gcs_heartbeat(self, wall_s: float) -> None:
        """A ground station's HEARTBEAT came at `wall_s` [s, wall clock] (the datalink's
        liveness, COM_DL_LOSS_T)."""
        self._gcs_heard_wall_s = wall_s

    def offboard_setpoint(self, setpoint, wall_s: float) -> None:
        """A parsed offboard setpoint, received at `wall_s` [s, wall clock]."""
        self._setpoint_wall_s = wall_s
        self.commander.offboard_setpoint(setpoint, self.time_s)

    def replace_mission(self, items: tuple, current_seq: int) -> None:
        """A new mission was uploaded: it replaces the old, in flight from `current_seq`."""
        self.commander.set_mission(items)
        self._mission_complete = False
        self._restart_mission(current_seq)

    def set_current_item(self, seq: int) -> None:
        """MISSION_SET_CURRENT: a mission in flight goes on from item `seq`."""
        self._restart_mission(seq)

    def _restart_mission(self, seq: int) -> None:
        if self.nav.mission is not None and self.commander.armed \
                and self.commander.mission_items:
            self.nav.restart_mission(self.time_s, seq)

    def apply_parameter(self, name: str, values: Mapping[str, float]) -> str | None:
        """Put `values` (with `name` changed) in force, or say why not (then nothing
        changes). Q, R and the idle speed rebuild the controller or mixer; a "reboot"
        parameter is checked the same way (a rate or rotor limit the vehicle cannot fly
        with would stop the next start) but takes effect only then."""
        try:
            vehicle = parameters.vehicle_params(self.vehicle, values)
            controller_cfg = parameters.controller_config(self.controller_cfg, values)
            design = design_controller(vehicle, controller_cfg) \
                if name.startswith("LQR_") else None
            lqi = design_for_delay(vehicle, controller_cfg, 0, 0) \
                if controller_cfg.type == "lqi" and (design is not None
                                                     or vehicle != self.vehicle) else None
        except UnstableLoopError:
            return "loop would be unstable"
        except ConfigError:
            return f"{values[name]:g} cannot fly (rotor limits)"
        except (ArithmeticError, ValueError):   # numpy's LinAlgError is a ValueError
            return "no LQR design for it"   # Riccati not solvable or not accurate
        if parameters.spec(name).applies == "reboot":
            return None
        if design is not None:
            self.controller, self.design = design
            self.controller_cfg = controller_cfg
        if lqi is not None and self.delay.range_frames == (0, 0):
            self.delayed = DelayedLqrController(lqi, follows=self.delayed)
        if self.pid is not None and vehicle != self.vehicle:
            from autopilot.control.pid_cascade import PidCascadeController, gains_for_delay
            self.pid = PidCascadeController(vehicle, gains_for_delay(
                vehicle, controller_cfg, *self.delay.range_frames))
        self.delay.configure(vehicle, self.controller_cfg)
        if vehicle != self.vehicle:
            self.vehicle = vehicle
            self.mixer = InverseMixer(vehicle)
            self.disturbance = self._disturbance_observer(vehicle)   # (fills in again)
            self._idle = (vehicle.rotor_speed_min_rad_s * self._k_omega,) * 4
        self._values = dict(values)
        self.nav.configure(parameters.navigator_settings(values))
        self.commander.configure(parameters.commander_settings(values))
        return None
