# server.py - the SITL server: plant + sensors behind PX4's simulator MAVLink API, lockstep over UDP
"""The simulator process behind ``python -m sitl``.

Two parts:

- `Simulation` (no I/O): the plant, the motors, the sensors, the battery and the MAVLink
  encoding of one sensor frame. ``sense()`` samples the frame, ``encode()`` packs it
  as one datagram: HIL_GPS and BATTERY_STATUS when due, HIL_SENSOR (which closes the
  sensor part), then the ground truth HIL_STATE_QUATERNION, concatenated
  (``frame_datagram()`` does both; ``datagrams()`` and ``truth_datagram()`` give the
  same messages one by one, for in-process callers). ``command()`` takes an
  HIL_ACTUATOR_CONTROLS, ``advance()`` integrates one frame (4 ms: 4 RK4 steps of 1 ms
  with the command held).
- `serve` (the socket): the lockstep loop or the real-time loop, each one readable
  loop, exactly as docs/mavlink_interface.md pins them, one datagram per frame each
  way; `StageTimes` records where each frame's time goes (``--stage-times``).

Holding the clock while disarmed (lockstep, ``--hold-disarmed-after T``, simulated
seconds; off by default): from the first frame with ``time_usec >= T`` on, the clock
advances only on answers that carry the armed bit (HIL_ACTUATOR_CONTROLS.mode & 128).
A disarmed answer is not applied: the clock stands on that frame, which is resent
every 20 ms (counted as "held", not as resends) and answered by the autopilot with its
last command and its current armed flag. The first answer with the armed bit is
applied and the clock steps on. When the autopilot disarms again, its disarmed answer
holds the clock on the frame it disarmed on. So every ground-station command sent
while held takes effect on the held frame whatever the wall clock does, and truth.csv
ends with the disarm frame (its row was written before the autopilot answered it, so
the file is complete by the time anyone hears of the disarm, and its ``armed`` is still
1: the disarming answer is never applied): the same flight with the same seed gives
the same file, byte for byte, however late the simulator is stopped. One log line
each when the hold starts, when an armed answer releases it and when a disarm holds
it again.

Faults (``--fault``, ``--link-loss``, ``--link-delay-ms``; the model in `sitl.faults`):
`Simulation` applies the faults active at each frame's time to its sensors, its plant
(a motor fault's rotor efficiency) and its battery; `_Link` drops datagrams each way
with the link loss and, in real time, holds them back by the link delay, order kept.
One log line at start lists them, one says when each starts and ends (simulated time),
and the exit line counts the datagrams dropped each way.

The world (``--wind``, ``--turbulence``, ``--aero``, the mismatch flags; the model in
`sitl.wind`): `Simulation` flies the mismatched vehicle in place of the configured one,
and with wind, turbulence or ``--aero`` integrates the plant with the drag model of
``vehicle.toml [aero]`` (`sitl.dynamics.AeroConstants`) in the wind of each frame, drawn
once a frame from the state the frame is sampled from and held over its four physics
steps; the accelerometer feels the drag, HIL_STATE_QUATERNION's airspeeds are the
air-relative speed. Without any of these flags nothing of this runs: the plant is the
paper's, its kernels and results as before. One log line at start says what it flies.

Frame k (from 0) is sampled at ``time_usec = 4000 k`` from the state at that time; its
answer drives the plant from t_k to t_k+1. Speed: messages are packed and parsed by
``hilwire`` (the wire format shared with the autopilot, byte-equal to pymavlink's and
3-5x faster), frames go out with a plain ``sendto``, one datagram per frame (each one
wakes the autopilot), the state is plain floats, pymap3d runs only at the GPS rate
(`sitl.geodesy.GeodeticTrack`), and the truth row is written after the frame is sent,
while the autopilot computes its answer, so it stays off the critical path (the truth
message rides in the frame's datagram, after HIL_SENSOR: the autopilot skips it by its
header). pymavlink's dialect gives the constants.
"""
from __future__ import annotations

import json
import logging
import math
import os
import select
import signal
import socket
import time
import dataclasses
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.config import CONFIG_DIR
from autopilot.cycle_stats import StageTimes
from autopilot.vehicle.frames import (enu_to_ned, flu_to_frd, quat_enu_flu_to_ned_frd,
                                      quat_to_rotation)
from autopilot.vehicle.params import VehicleParams, load_vehicle
import hilwire
from hilwire import budget
from hilwire.hosts import is_loopback, resolve
from hilwire.serial_port import WRITE_TIMEOUT_S, SerialPort, SerialSpec
from hilwire.stream import StreamDecoder
from sitl.battery import Battery, BatteryConfig, BatteryReading, load_battery_config
from sitl.dynamics import (AeroConstants, PlantConstants, hover_state, rk4_steps,
                           rk4_steps_aero, specific_force_body, specific_force_body_aero)
from sitl.faults import (NO_FAULTS, DelayLine, Fault, FaultSchedule, LinkDelay, LinkModel,
                         describe_link)
from sitl.geodesy import GeodeticTrack, instance_home
from sitl.motors import MotorModel
from sitl.sensors import (FIELDS_BARO, FIELDS_MAG, GpsFix, SensorConfig, SensorSuite,
                          load_sensor_config)
from sitl.truth import TruthWriter
from sitl.wind import NOMINAL_WORLD, AeroConfig, World, load_aero_config
from autopilot.instance_lock import InstanceLocked, acquire

__all__ = ["ServerOptions", "Stats", "Simulation", "serve", "rotor_command", "BASE_PORT",
           "MAX_INSTANCE", "FRAME_US", "RESEND_TIMEOUT_S", "MOTOR_CUT_S", "IDLE_EXIT_S",
           "hold_frame_usec", "STAGES", "CPU_STAGES"]

log = logging.getLogger("sitl")

BASE_PORT = 4560                 # simulator port of instance 0 (PX4's)
MAX_INSTANCE = 254               # system id 1 + N must fit MAVLink's byte
FRAME_US = 4000                  # one sensor frame [us] (250 Hz)
PHYSICS_STEPS = 4                # RK4 steps per frame (1 kHz)
PHYSICS_DT_S = 0.001             # physics step [s] (FRAME_US / PHYSICS_STEPS)
RESEND_TIMEOUT_S = 0.020         # lockstep: resend an unanswered frame after this [s wall]
MOTOR_CUT_S = 0.5                # real time: cut the motors after this long with no command [s]
SLIP_FRAMES = 2                  # real time: this many frame periods late, the clock slips
PEER_SILENCE_S = 1.5             # another autopilot may take over after ours is this silent
                                 # [s wall]: longer than its 1 Hz HEARTBEAT's period
IDLE_EXIT_S = {"lockstep": 5.0, "realtime": 30.0}  # exit when the autopilot is this silent [s wall]
SIM_COMPONENT = 51
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # 128
# A touchdown's spike on the accelerometer, at most [m/s^2]: with the ground's 1 g under
# it the reading stays inside the simulated IMU's +-16 g (sensors.ACCEL_RANGE_M_S2)
IMPACT_MAX_M_S2 = 15 * 9.80665
# Message classes, compared by identity: cheaper than get_msgId(), and `msg.id` is not
# the message id for every message (HIL_SENSOR and HIL_GPS have a field named `id`).
HEARTBEAT = hilwire.Heartbeat             # the decoded messages' types (hilwire fields)
ACTUATORS = hilwire.HilActuatorControls
TIMESYNC = hilwire.Timesync
STANDARD_GRAVITY = 9.80665       # for milli-g [m/s^2]
FRAME_S = FRAME_US * 1e-6        # one sensor frame [s]
_INT16_MAX, _UINT16_MAX = 32767, 65535
_RECV_BYTES = 2048


_NEVER_US = 1 << 62              # hold time of "no hold": later than any frame


def hold_frame_usec(t_s: float) -> int:
    """time_usec of the frame ``--hold-disarmed-after t_s`` first holds on: the first
    frame at or after `t_s` (3.0 -> 3_000_000, 3.001 -> 3_004_000)."""
    us = round(t_s * 1e6)
    return -(-us // FRAME_US) * FRAME_US


def _clamp_int(v: float, lo: int, hi: int) -> int:
    i = int(round(v))
    return lo if i < lo else (hi if i > hi else i)


def _frames_per_update(rate_hz: float) -> int:
    """Frames between two updates at `rate_hz`, which must divide the frame rate."""
    ratio = 1e6 / FRAME_US / rate_hz
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9:
        raise ValueError(f"{rate_hz} Hz does not divide the {1e6 / FRAME_US:g} Hz frame rate")
    return n


def rotor_command(controls: Sequence[float], mode: int, omega_max_rad_s: float):
    """Rotor speed commands from one HIL_ACTUATOR_CONTROLS.

    Parameters
    ----------
    controls : sequence of float
        ``controls[0..3]`` = rotors 1..4 in [0, 1]; the rest is ignored.
    mode : int
        HIL_ACTUATOR_CONTROLS.mode; without MAV_MODE_FLAG_SAFETY_ARMED (128) the motors
        are commanded to 0 whatever `controls` say.
    omega_max_rad_s : float
        Rotor speed of a command of 1 [rad/s].

    Returns
    -------
    (list of 4 floats, bool, bool)
        Commanded rotor speeds [rad/s], armed, and whether any of controls[0..3] was NaN
        (a NaN is taken as 0; values are clamped into [0, 1]).
    """
    c0, c1, c2, c3 = controls[0], controls[1], controls[2], controls[3]
    has_nan = c0 != c0 or c1 != c1 or c2 != c2 or c3 != c3
    if not mode & ARMED_FLAG:
        return [0.0, 0.0, 0.0, 0.0], False, has_nan
    # "c > 0" is False for NaN, so a NaN becomes 0 here.
    return ([(omega_max_rad_s if c >= 1.0 else c * omega_max_rad_s) if c > 0.0 else 0.0
             for c in (c0, c1, c2, c3)], True, has_nan)


class Simulation:
    """Plant, motors and sensors, and the MAVLink encoding of their frames. No I/O.

    Parameters
    ----------
    vehicle : VehicleParams
        The simulated vehicle (may differ from the autopilot's model).
    sensors : SensorConfig
        Home, magnetic field and the sensor profile.
    seed : int
        Seed of the run's ``numpy.random.Generator`` (sensor noise).
    system_id : int
        MAVLink system id of the simulator's messages.
    battery : BatteryConfig or None
        The flight pack (``vehicle.toml [battery]``); None: no battery, no BATTERY_STATUS.
    faults : sequence of Fault
        ``--fault``s (`sitl.faults`), scheduled on the frames' simulated time; their
        randomness comes from generators of their own, derived from `seed`.
    world : World or None
        Wind, turbulence, drag and mismatch (`sitl.wind`); None: the nominal world.
        `vehicle` is flown with `world.mismatch` applied (`self.vehicle` is the flown
        one); its turbulence has a generator of its own, derived from `seed`.
    aero : AeroConfig or None
        The drag coefficients (``vehicle.toml [aero]``); needed when `world.drag`.

    Notes
    -----
    The vehicle starts resting on the ground at home, level, yaw 0 in the paper's ENU
    frame (facing East: NED yaw +90 deg), rotors stopped and disarmed. The battery is
    loaded by the rotor speeds at the start of each frame, held over the frame; it
    reports in frames k % (250 / rate_hz) == 0 and never changes the flight.

    Frame k takes the faults active at its time ``4000 k`` us: its sensors are sampled
    with them and the plant is integrated over the frame with them (a motor fault's
    efficiency held over the frame, like the command). `fault_events` lists, for the
    frame last sensed, the faults that started or ended on it (for the server's log).
    """

    def __init__(self, vehicle: VehicleParams, sensors: SensorConfig, seed: int = 0,
                 system_id: int = 1, battery: BatteryConfig | None = None,
                 faults: Sequence[Fault] = (), world: World | None = None,
                 aero: AeroConfig | None = None):
        world = NOMINAL_WORLD if world is None else world
        if world.drag and aero is None:
            raise ValueError("wind, turbulence or --aero need the drag coefficients "
                             "(vehicle.toml [aero])")
        vehicle = world.mismatch.apply(vehicle)
        self.world = world
        self.vehicle = vehicle
        self.consts = PlantConstants(vehicle)
        # The drag model and its wind (`AeroConstants`); None: the paper's plant.
        self.drag = AeroConstants.from_config(aero, vehicle.mass_kg) if world.drag else None
        self.wind = world.wind(FRAME_S, seed) if world.drag else None
        self._wind_frame = -1           # the frame whose wind is in `drag`
        self.motors = MotorModel(vehicle.motor_time_constant_s, vehicle.rotor_speed_max_rad_s,
                                 PHYSICS_DT_S)
        self.omega_max = vehicle.rotor_speed_max_rad_s
        self.suite = SensorSuite(sensors, np.random.default_rng(seed))
        self.track = GeodeticTrack(sensors.home)
        self.wire = hilwire.Encoder(system_id, SIM_COMPONENT)
        self.x: list[float] = hover_state()
        self.omega: list[float] = [0.0, 0.0, 0.0, 0.0]
        self.omega_cmd: list[float] = [0.0, 0.0, 0.0, 0.0]
        self.armed = False
        self._impact_m_s = None    # velocity the ground removed, not yet felt by the IMU [m/s]
        self.frame = 0
        self._truth_frame = -1
        self.geodetic = (sensors.home.lat_deg, sensors.home.lon_deg, sensors.home.alt_m)
        self.battery = Battery(battery) if battery is not None else None
        self.battery_every = _frames_per_update(battery.rate_hz) if battery else 0
        self._cq = vehicle.torque_coeff
        self.faults = FaultSchedule(faults, seed)
        if battery is None and any(f.kind == "battery" for f in self.faults.faults):
            raise ValueError("a battery fault needs a battery (vehicle.toml [battery])")
        self.fault_state = NO_FAULTS
        self.fault_events: list = []    # ("starts" | "ends", Fault) of the frame last sensed
        self._has_faults = bool(self.faults)
        self._faults_t_us = -1          # the frame time whose faults are applied [us]
        self._faults_next_us = 0        # the next time the faults may change [us]
        self._withheld = 0              # HIL_SENSOR bits of the sensors a fault silenced
        self.truth_on_link = True       # encode() packs the ground truth (serial: not)

    @property
    def time_usec(self) -> int:
        """Simulated time of the current frame [us]."""
        return self.frame * FRAME_US

    def sense(self) -> None:
        """Sample the current frame's sensors and its ground truth from the state now:
        what ``encode`` packs (the frame's noise is drawn here, once)."""
        if self._has_faults:
            self._apply_faults()
        k, x = self.frame, self.x
        suite, track = self.suite, self.track
        gps_due = suite.gps_due(k)
        geo = track.anchor(x[0], x[1], x[2]) if gps_due else track.at(x[0], x[1], x[2])
        self.geodetic = geo
        suite.record_truth(geo, (x[3], x[4], x[5]))  # the GPS reports from the past
        fix = suite.gps_sample(track) if gps_due else None
        fs = self.fault_state
        if fix is not None and fs is not NO_FAULTS:
            if fs.gps_lost:          # sampled all the same: the receiver keeps tracking
                fix = None
            elif fs.glitch_en_m is not None:
                lat, lon, _ = track.offset((fix.lat_deg, fix.lon_deg, fix.alt_m),
                                           fs.glitch_en_m[0], fs.glitch_en_m[1], 0.0)
                fix = dataclasses.replace(fix, lat_deg=lat, lon_deg=lon)
        reading = (self.battery_reading()
                   if self.battery_every and k % self.battery_every == 0 else None)
        w = self.omega
        rotor_ratio = (w[0] + w[1] + w[2] + w[3]) / (4.0 * self.omega_max)
        if self.drag is None:
            force_flu = specific_force_body(x, w, self.consts)
        else:   # this frame's wind, drawn from the state it is sampled from
            self._update_wind()
            force_flu = specific_force_body_aero(x, w, self.consts, self.drag)
        if self._impact_m_s is not None:
            force_flu = self._with_impact(force_flu)
        rates_flu = (x[10], x[11], x[12])
        t_us = k * FRAME_US
        self._truth_inputs = (t_us, geo, force_flu, rates_flu)
        self._sensed = (t_us, fix, reading, suite.hil_sensor(
            k, force_flu, rates_flu, (x[6], x[7], x[8], x[9]), geo[2], rotor_ratio,
            self._withheld, fs.imu_nan))

    def _apply_faults(self) -> None:
        """Bring the faults to the current frame's time (once a frame; cheap between
        the schedule's edges): the active state, the plant's rotor efficiencies, a
        battery drop, and `fault_events`."""
        t_us = self.frame * FRAME_US
        if t_us == self._faults_t_us:
            return
        after_us, self._faults_t_us = self._faults_t_us, t_us
        if t_us < self._faults_next_us:
            self.fault_events = []
            return
        schedule = self.faults
        self.fault_events = schedule.edges(after_us, t_us)
        for what, f in self.fault_events:
            if f.kind == "battery" and what == "starts":
                self.battery.drop_to(f.percent / 100.0)
        state = self.fault_state = schedule.state(t_us)
        self._faults_next_us = schedule.next_change_us(t_us)
        if state.rotor_efficiency != self.consts.rotor_efficiency:
            self.consts.set_rotor_efficiency(state.rotor_efficiency)
        self._withheld = (FIELDS_MAG if state.mag_lost else 0) | (
            FIELDS_BARO if state.baro_lost else 0)

    def _update_wind(self) -> None:
        """The wind of the current frame (drawn once a frame, from its state) into the
        drag model."""
        if self._wind_frame == self.frame:
            return
        self._wind_frame = self.frame
        x = self.x
        self.drag.set_wind_ned(*self.wind.step(x[2], (x[4], x[3], -x[5])))

    def _sensor_messages(self) -> list[bytes]:
        """The sensed frame's messages, packed in order: HIL_GPS (when due),
        BATTERY_STATUS (when due), HIL_SENSOR (which closes the frame)."""
        t_us, fix, reading, fields = self._sensed
        wire, out = self.wire, []
        if fix is not None:
            out.append(wire.hil_gps(*self._hil_gps(t_us, fix)))
        if reading is not None:
            out.append(wire.battery_status(*self._battery_status(reading)))
        out.append(wire.hil_sensor(t_us, *fields))
        return out

    def encode(self, timesync: Sequence[tuple[int, int]] = ()) -> bytes:
        """The sensed frame as one datagram: the TIMESYNC answers (tc1, ts1) [ns] given,
        its sensor messages (``datagrams``), then its HIL_STATE_QUATERNION (unless
        ``truth_on_link`` is False: a serial link), concatenated. The autopilot's decoder
        takes the frame at HIL_SENSOR and skips the truth by its header. Pack once per
        frame (each message takes the next sequence number): a resend sends these bytes
        again."""
        out = [self.wire.timesync(tc1, ts1) for tc1, ts1 in timesync]
        out += self._sensor_messages()
        if self.truth_on_link:
            out.append(self.truth_datagram())
        return b"".join(out)

    def frame_datagram(self) -> bytes:
        """``sense`` and ``encode``: the current frame, one datagram (what the server
        sends)."""
        self.sense()
        return self.encode()

    def datagrams(self) -> list[bytes]:
        """``sense``, then the frame's sensor messages packed one by one (HIL_GPS and
        BATTERY_STATUS when due, HIL_SENSOR), for in-process callers that feed a
        decoder message by message. ``truth_datagram`` gives the frame's
        HIL_STATE_QUATERNION; end to end, the two are the bytes ``frame_datagram`` would
        have given."""
        self.sense()
        return self._sensor_messages()

    def truth_datagram(self) -> bytes:
        """HIL_STATE_QUATERNION of the frame last sensed (ground truth), packed."""
        return self.wire.hil_state_quaternion(*self._hil_state(*self._truth_inputs))

    def _hil_state(self, t_us: int, geo, force_flu, rates_flu) -> tuple:
        """HIL_STATE_QUATERNION's fields (ground truth), in the message's order."""
        x = self.x
        vn, ve, vd = enu_to_ned((x[3], x[4], x[5]))
        p, q, r = flu_to_frd(rates_flu)
        ax, ay, az = flu_to_frd(force_flu)
        mg = 1000.0 / STANDARD_GRAVITY
        speed = round(100.0 * math.sqrt(vn * vn + ve * ve + vd * vd))
        airspeed = speed
        if self.drag is not None:   # the air-relative speed (the wind: this frame's)
            wn, we, wd = self.drag.wind_ned
            airspeed = round(100.0 * math.sqrt((vn - wn) ** 2 + (ve - we) ** 2
                                               + (vd - wd) ** 2))
            if airspeed > _UINT16_MAX:
                airspeed = _UINT16_MAX
        lat, lon, alt = round(geo[0] * 1e7), round(geo[1] * 1e7), round(geo[2] * 1000.0)
        vn, ve, vd = round(vn * 100.0), round(ve * 100.0), round(vd * 100.0)
        ax, ay, az = round(ax * mg), round(ay * mg), round(az * mg)
        # Clamped into the fields' ranges: a touchdown spike or a diverged flight would
        # not fit (the pack fails later, where it cannot be caught per field). Checked
        # at once, clamped only when needed: clamping every field cost ~8 us a frame.
        i16, i32 = _INT16_MAX, 2**31 - 1
        if not (-i16 <= vn <= i16 and -i16 <= ve <= i16 and -i16 <= vd <= i16
                and -i16 <= ax <= i16 and -i16 <= ay <= i16 and -i16 <= az <= i16):
            vn, ve, vd, ax, ay, az = (_clamp_int(v, -i16, i16)
                                      for v in (vn, ve, vd, ax, ay, az))
        if not (-i32 - 1 <= lat <= i32 and -i32 - 1 <= lon <= i32 and -i32 - 1 <= alt <= i32):
            lat, lon, alt = (_clamp_int(v, -i32 - 1, i32) for v in (lat, lon, alt))
        if speed > _UINT16_MAX:
            speed = _UINT16_MAX
        return (t_us, quat_enu_flu_to_ned_frd((x[6], x[7], x[8], x[9])), p, q, r, lat, lon,
                alt, vn, ve, vd, airspeed, airspeed, ax, ay, az)

    @staticmethod
    def _hil_gps(t_us: int, fix: GpsFix) -> tuple:
        """HIL_GPS's fields for a fix, in the message's order."""
        vn, ve, vd = fix.vel_ned_m_s
        cog = 65535 if fix.cog_deg is None else _clamp_int(fix.cog_deg * 100.0, 0, 35999)
        return (
            t_us, fix.fix_type, round(fix.lat_deg * 1e7), round(fix.lon_deg * 1e7),
            round(fix.alt_m * 1000.0), _clamp_int(fix.eph_m * 100.0, 1, 65534),
            _clamp_int(fix.epv_m * 100.0, 1, 65534),
            _clamp_int(fix.ground_speed_m_s * 100.0, 0, 65534),
            _clamp_int(vn * 100.0, -32767, 32767), _clamp_int(ve * 100.0, -32767, 32767),
            _clamp_int(vd * 100.0, -32767, 32767), cog, fix.satellites)

    def rotor_power_w(self) -> float:
        """Mechanical power of the rotors now [W]: cQ sum e_i |w_i|^3 (e_i a rotor's
        efficiency: a damaged propeller's reaction torque, so its power, is e_i of it)."""
        w0, w1, w2, w3 = self.omega
        e0, e1, e2, e3 = self.consts.rotor_efficiency
        return self._cq * (abs(w0) * w0 * w0 * e0 + abs(w1) * w1 * w1 * e1
                           + abs(w2) * w2 * w2 * e2 + abs(w3) * w3 * w3 * e3)

    def battery_reading(self) -> BatteryReading | None:
        """The battery's measurement at the current frame (None without a battery)."""
        return self.battery.reading(self.rotor_power_w()) if self.battery else None

    @staticmethod
    def _battery_status(r: BatteryReading) -> tuple:
        """BATTERY_STATUS's fields for a reading: id 0, all functions, LiPo, temperature
        unknown, the pack voltage in voltages[0] (cells not measured), the rest
        UINT16_MAX."""
        mv = _clamp_int(r.voltage_v * 1000.0, 0, 2 * (_UINT16_MAX - 1))
        first = min(mv, _UINT16_MAX - 1)
        voltages = [first] + [_UINT16_MAX] * 9
        if mv > first:   # above 65.534 V the rest goes into the next entry (the spec's rule)
            voltages[1] = mv - first
        t_left = r.time_remaining_s
        return (
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, _INT16_MAX,
            voltages, _clamp_int(r.current_a * 100.0, -1, _INT16_MAX),
            _clamp_int(r.consumed_mah, 0, 2**31 - 1), _clamp_int(r.energy_j * 0.01, 0, 2**31 - 1),
            _clamp_int(r.remaining_frac * 100.0, 0, 100),
            _clamp_int(t_left, 0, 2**31 - 1) if math.isfinite(t_left) else 0,
            mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED, [0, 0, 0, 0],
            mavlink.MAV_BATTERY_MODE_UNKNOWN, 0)

    def command(self, controls: Sequence[float], mode: int) -> bool:
        """Take an actuator command for the next frame; returns whether it held a NaN."""
        self.omega_cmd, self.armed, has_nan = rotor_command(controls, mode, self.omega_max)
        return has_nan

    def cut_motors(self) -> None:
        """Command the rotors to 0 (disarmed) until the next `command`."""
        self.omega_cmd, self.armed = [0.0, 0.0, 0.0, 0.0], False

    def _with_impact(self, force_flu):
        """Add the touchdown to the accelerometer reading, at most 16 g a frame.

        The plant stops a touching-down vehicle within one step (inelastic contact);
        an accelerometer feels that as a short spike, the velocity change over its
        sample period, spread over a few frames so that it stays inside a MEMS
        accelerometer's +-16 g range (landing gear gives that much). Without it the
        IMU would say the vehicle is still sinking.
        """
        dt = FRAME_US * 1e-6
        ve, vn, vu = self._impact_m_s
        dv = math.sqrt(ve * ve + vn * vn + vu * vu)
        share = min(1.0, IMPACT_MAX_M_S2 * dt / dv) if dv > 0.0 else 1.0
        self._impact_m_s = (ve * (1 - share), vn * (1 - share), vu * (1 - share))
        if share == 1.0:
            self._impact_m_s = None
        q = self.x[6:10]
        r = quat_to_rotation((q[0], -q[1], -q[2], -q[3]))    # world -> body
        k = share / dt
        return tuple(f + k * (ri[0] * ve + ri[1] * vn + ri[2] * vu)
                     for f, ri in zip(force_flu, r))

    def advance(self) -> None:
        """Integrate one frame (4 RK4 steps of 1 ms) with the command held, and the
        battery over it with the frame's starting rotor power."""
        if self._has_faults:
            self._apply_faults()   # a no-op when sense() ran on this frame
        if self.battery is not None:
            self.battery.step(self.rotor_power_w(), FRAME_S)
        if self.drag is None:
            self.x, self.omega, touchdown = rk4_steps(self.x, self.omega, self.omega_cmd,
                                                      PHYSICS_DT_S, self.consts, self.motors,
                                                      PHYSICS_STEPS)
        else:
            self._update_wind()   # a no-op when sense() ran on this frame
            self.x, self.omega, touchdown = rk4_steps_aero(
                self.x, self.omega, self.omega_cmd, PHYSICS_DT_S, self.consts, self.drag,
                self.motors, PHYSICS_STEPS)
        if touchdown is not None:
            # the ground took this velocity away (see _with_impact), added to what the
            # accelerometer has still to feel of an earlier touchdown: a hop on the
            # ground while it was felt had replaced it, and the IMU then missed 3 m/s
            # of a 4.8 m/s impact (the estimate went on falling through the ground)
            rest = self._impact_m_s or (0.0, 0.0, 0.0)
            self._impact_m_s = tuple(a + b for a, b in zip(rest, touchdown))
        self.frame += 1

    def write_truth(self, writer: TruthWriter) -> None:
        """Append the current frame's true state to the truth CSV, once per frame."""
        if self._truth_frame != self.frame:
            writer.write(self.frame * FRAME_US / 1e6, self.x, self.geodetic, self.omega,
                         self.armed)
            self._truth_frame = self.frame


@dataclass(frozen=True)
class ServerOptions:
    """What the command line chose (see ``python -m sitl --help``).

    Attributes
    ----------
    config_dir : Path
        Folder with vehicle.toml and sensors.toml.
    speed : float or None
        Real-time factor; None = lockstep.
    sensors : str
        Sensor profile name.
    seed : int
        Noise seed.
    instance : int
        Instance N: port 4560 + N, system id 1 + N.
    truth : Path or None
        Truth CSV to write.
    idle_exit_s : float or None
        Wall time of autopilot silence after which the simulator exits [s]; None = the
        mode's default (`IDLE_EXIT_S`).
    port_override : int or None
        Bind this port instead of 4560 + N (undocumented ``--port``, for tests).
    hold_disarmed_after_s : float or None
        Lockstep: from this simulated time on, hold the clock while the autopilot's
        answers are disarmed (see the module docstring) [s]; None = never.
    stage_times : Path or None
        Write the per-stage timings (`StageTimes.summary`) to this JSON file at exit.
    faults : tuple of Fault
        ``--fault``s (`sitl.faults`).
    link_loss : float
        ``--link-loss P``: each datagram dropped with probability P, each way.
    link_delay : LinkDelay or None
        ``--link-delay-ms D[:J]`` (real time only).
    world : World
        ``--wind``, ``--turbulence``, ``--aero`` and the mismatch flags (`sitl.wind`).
    bind : str
        The UDP link's local address (``--bind``); beyond loopback only with
        `allow_remote` (ValueError otherwise).
    allow_remote : bool
        ``--allow-remote``.
    serial : SerialSpec or None
        ``--link serial:DEVICE:BAUD``: the link is that serial port instead of UDP (no
        link faults then; the ground truth is not sent over it).
    """

    config_dir: Path = CONFIG_DIR
    speed: float | None = None
    sensors: str = "perfect"
    seed: int = 0
    instance: int = 0
    truth: Path | None = None
    idle_exit_s: float | None = None
    port_override: int | None = None
    hold_disarmed_after_s: float | None = None
    stage_times: Path | None = None
    faults: tuple[Fault, ...] = ()
    link_loss: float = 0.0
    link_delay: LinkDelay | None = None
    world: World = NOMINAL_WORLD
    bind: str = "127.0.0.1"
    allow_remote: bool = False
    serial: SerialSpec | None = None

    def __post_init__(self):
        if self.hold_disarmed_after_s is not None and self.speed is not None:
            raise ValueError("holding the clock while disarmed needs lockstep: in real time "
                             "the clock follows the wall clock")
        if self.link_delay is not None and self.speed is None:
            raise ValueError("a link delay needs real time: in lockstep the clock waits for "
                             "each answer, so a delay only slows the wall clock")
        if not 0.0 <= self.link_loss < 1.0:
            raise ValueError(f"link loss must be in [0, 1), got {self.link_loss}")
        if self.serial is not None and (self.link_loss or self.link_delay is not None):
            raise ValueError("--link-loss and --link-delay-ms act on UDP datagrams, not on "
                             "a serial link")
        if not (self.allow_remote or is_loopback(resolve(self.bind))):
            raise ValueError(f"--bind {self.bind} is not a loopback address, and the "
                             f"simulator link is never signed: anyone who reaches it could "
                             f"take the autopilot's place (its first HEARTBEAT connects); "
                             f"add --allow-remote to bind it anyway")

    @property
    def port(self) -> int:
        """UDP port the simulator binds on `bind`."""
        return self.port_override if self.port_override is not None else BASE_PORT + self.instance

    @property
    def mode(self) -> str:
        """``"lockstep"`` or ``"realtime"``."""
        return "lockstep" if self.speed is None else "realtime"


@dataclass
class Stats:
    """Counters reported at exit."""

    frames: int = 0                 # frames sent (resends not counted)
    resends: int = 0                # lockstep: frames resent after RESEND_TIMEOUT_S
    held: int = 0                   # lockstep: frames resent while the clock was held
    held_s: float = 0.0             # lockstep: wall time held before a release [s]
    stale: int = 0                  # lockstep: answers dropped, time_usec not the current frame's
    nan_commands: int = 0           # commands with a NaN in controls[0..3] (taken as 0)
    bad_datagrams: int = 0          # datagrams that were not a valid MAVLink message
    foreign: int = 0                # datagrams from another sender than the autopilot's
    motor_cuts: int = 0             # real time: motor cuts for lack of commands
    slips: int = 0                  # real time: the clock slipped (the process fell behind)
    slipped_s: float = 0.0          # real time: wall time the clock stood still so [s]
    sent: int = 0                   # datagrams the simulator sent or dropped (link faults)
    dropped_out: int = 0            # --link-loss: of those, dropped
    received: int = 0               # datagrams that came in (link faults)
    dropped_in: int = 0             # --link-loss: of those, discarded before decoding
    link_faults: str = ""           # describe_link(): '' without --link-loss/-delay
    busy_s: float = 0.0             # wall time spent not waiting for the socket [s]
    wall_start: float = field(default_factory=time.monotonic)  # clock start [s, monotonic]
    wall_end: float = 0.0           # last frame sent [s, monotonic]
    cpu_start: float = field(default_factory=time.process_time)  # process CPU time [s]
    cpu_end: float = 0.0            # at exit (includes any idle wait's resends: small)

    def summary(self, sim_time_s: float, battery: BatteryReading | None = None) -> str:
        """One line: frames, times, real-time factor, counters, microseconds per frame,
        and the battery at the last frame when there is one.

        The wall time runs from the clock start to the last frame (not to the exit, which
        may come after an idle wait or a final hold); holds released by an armed answer
        are in it, and said so.
        """
        wall = max(self.wall_end - self.wall_start, 0.0)
        n = max(self.frames, 1)
        held = f", {self.held_s:.2f} s of it held" if self.held_s > 0 else ""
        return (f"{self.frames} frames, {sim_time_s:.3f} s simulated in {wall:.2f} s wall "
                f"({sim_time_s / wall if wall > 0 else 0.0:.1f}x{held}); resends "
                f"{self.resends}, held {self.held}, "
                f"stale answers dropped {self.stale}, NaN commands {self.nan_commands}, "
                f"bad datagrams {self.bad_datagrams}, foreign {self.foreign}, "
                f"motor cuts {self.motor_cuts}, clock slips {self.slips} "
                f"({self.slipped_s:.3f} s); "
                f"sim {1e6 * (self.cpu_end - self.cpu_start) / n:.1f} us CPU/frame, "
                f"{1e6 * self.busy_s / n:.1f} us wall/frame outside socket waits"
                + ("" if not self.link_faults else
                   f"; {self.link_faults}: dropped {self.dropped_out} of {self.sent} "
                   f"datagrams sent, {self.dropped_in} of {self.received} received")
                + ("" if battery is None else
                   f"; battery {battery.voltage_v:.2f} V at {battery.current_a:.2f} A, "
                   f"{battery.consumed_mah:.1f} mAh used, {100 * battery.remaining_frac:.1f} % "
                   f"left"))


#: Where a frame's wall time goes (``--stage-times``, `autopilot.cycle_stats.StageTimes`):
#: dynamics (``advance``: 4 RK4 steps, motors, battery; and ``command`` in lockstep),
#: sensors (``sense``: the samples and their noise), encode (``encode``: the messages
#: built and packed), socket (the send, then in lockstep the wait for the answer and its
#: decoding, resends and holds included; in real time the sleep and the drain of the
#: commands), truth (the truth CSV row; 0 without ``--truth``).
STAGES = ("dynamics", "sensors", "encode", "socket", "truth")
CPU_STAGES = ("dynamics", "sensors", "encode")   # the simulator's own CPU per frame


class _Shutdown(BaseException):
    """Raised by the SIGTERM/SIGINT handler to unwind the loop.

    A BaseException, like KeyboardInterrupt: the handler may run inside any call, and an
    ``except Exception`` there (logging's emit, the receive's decode) must not swallow
    it (it did: the simulator then ran on until SIGKILL, its truth file unflushed).
    """


_STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def _on_signal(signum, _frame):
    # A second signal while shutting down takes the default action (terminate).
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    raise _Shutdown(signal.Signals(signum).name)


# What a receive raises when nothing came: socket.timeout (TimeoutError) on a socket with
# a timeout, BlockingIOError on a non-blocking one. (SO_RCVTIMEO would save the poll()
# that a Python timeout adds to each recvfrom, ~1 us, but Linux rounds it to scheduler
# ticks: a 20 ms timeout becomes 24 ms and 1 ms becomes 8 ms.)
_TIMEOUT = (BlockingIOError, socket.timeout)


_LINK_IDS = (hilwire.HEARTBEAT, hilwire.HIL_ACTUATOR_CONTROLS, hilwire.TIMESYNC)


class _LinkState:
    """What the simulator knows of the autopilot over any transport: when it was last
    heard, and its TIMESYNC requests and their answers (`stamp_timesync`)."""

    carries_truth = True         # whether frames carry the ground truth
    delayed = False              # whether a link delay holds datagrams back

    def __init__(self, stats: Stats):
        self._timesync_asked: list[int] = []     # requests' ts1 [ns], not yet stamped
        self._timesync_answers: list[tuple[int, int]] = []   # (tc1, ts1) [ns] to send
        self.stats = stats
        self.last_heard = time.monotonic()

    def stamp_timesync(self, time_usec: int) -> None:
        """The TIMESYNC requests taken in are answered with `time_usec`, the simulated
        time from which the command that came with them is applied: tc1 - ts1 is then the
        loop's delay in simulated time (0 in lockstep; what the link adds in real time)."""
        if self._timesync_asked:
            tc1 = max(1, time_usec * 1000)        # tc1 = 0 would be a request
            self._timesync_answers += [(tc1, ts1) for ts1 in self._timesync_asked]
            self._timesync_asked.clear()

    def take_timesync(self) -> list[tuple[int, int]]:
        """The answers (tc1, ts1) [ns] to send with the next frame."""
        answers, self._timesync_answers = self._timesync_answers, []
        return answers

    def forget_timesync(self) -> None:
        """The requests taken in since the last stamp came with a command that is not
        applied (a stale answer): they go unanswered."""
        self._timesync_asked.clear()


class _Link(_LinkState):
    """The simulator's UDP socket and what it knows about the autopilot.

    With link faults (`LinkModel`): each datagram sent may be dropped (counted, not
    sent), each received may be discarded before decoding (counted), and with a delay
    both ways go through a `DelayLine`: what is sent leaves when due (`flush`, `wait`),
    what arrives is decoded when due (`receive`). The socket is then non-blocking.
    ``settimeout``, ``setblocking`` and ``close`` are the socket's.
    """

    def __init__(self, host: str, port: int, stats: Stats, model: LinkModel | None = None):
        super().__init__(stats)
        self.address = (host, port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(self.address)
        except OSError:
            self.sock.close()
            raise
        self.settimeout, self.setblocking = self.sock.settimeout, self.sock.setblocking
        self.close = self.sock.close
        self.rx = hilwire.Decoder(accept=_LINK_IDS)
        self.peer_system = 0                 # the system id of the last message heard
        self.peer: tuple[str, int] | None = None
        faulty = model is not None and (model.loss > 0.0 or model.delay is not None)
        self.model = model if faulty else None
        self.delayed = faulty and model.delay is not None
        self._out = DelayLine() if self.delayed else None   # (datagram, peer), due [s]
        self._in = DelayLine() if self.delayed else None    # (datagram, addr), due [s]
        if self.delayed:
            self.sock.setblocking(False)

    def receive(self):
        """Next message, or None for a datagram that is not one MAVLink message (or that
        the link dropped).

        Raises socket.timeout (or BlockingIOError on a non-blocking socket, and with a
        delay when nothing is due yet) when nothing came.
        """
        model = self.model
        if model is None:
            data, addr = self.sock.recvfrom(_RECV_BYTES)
        elif self._in is None:
            data, addr = self.sock.recvfrom(_RECV_BYTES)
            self.stats.received += 1
            if model.drop("in"):
                self.stats.dropped_in += 1
                return None
        else:
            self._take_in()
            item = self._in.pop_one(time.monotonic())
            if item is None:
                raise BlockingIOError("nothing due")
            data, addr = item
        msg = None
        asked = ()
        for _, fields in self.rx.parse(data):   # one, normally; an answer before a heartbeat
            if fields is None:
                continue
            if type(fields) is TIMESYNC:        # asked with the answer: the loop's delay
                if fields.tc1 == 0:
                    asked += (fields.ts1,)
                if msg is not None:
                    continue
            if msg is None or type(fields) is ACTUATORS:
                msg = fields
        if msg is None:      # nothing of ours that checked (framing, CRC, signed, ...)
            self.stats.bad_datagrams += 1
            return None
        now = time.monotonic()
        if addr != self.peer and self.peer is not None:
            # Another sender. Only an autopilot announcing itself (HEARTBEAT) after ours
            # has been silent for PEER_SILENCE_S takes over (a restarted autopilot): a
            # second live one, or any stray process, never steers the vehicle.
            if type(msg) is ACTUATORS or now - self.last_heard < PEER_SILENCE_S:
                self.stats.foreign += 1
                return None
            log.info("autopilot now at %s:%d", *addr)
        self.peer = addr
        self.peer_system = data[5]
        self.last_heard = now
        if asked:
            self._timesync_asked.extend(asked)
        return msg

    def describe_peer(self) -> str:
        return f"from {self.peer[0]}:{self.peer[1]} (system {self.peer_system})"

    def send(self, datagram: bytes) -> None:
        model = self.model
        if model is None:
            self.sock.sendto(datagram, self.peer)
            return
        self.stats.sent += 1
        if model.drop("out"):
            self.stats.dropped_out += 1
            return
        if self._out is None:
            self.sock.sendto(datagram, self.peer)
            return
        self._out.push(time.monotonic(), model.delay_s("out"), (datagram, self.peer))
        self.flush()

    def _take_in(self) -> None:
        """Delay: queue every datagram waiting on the socket (or drop it), each stamped
        when read."""
        model, stats, line = self.model, self.stats, self._in
        while True:
            try:
                data, addr = self.sock.recvfrom(_RECV_BYTES)
            except BlockingIOError:
                return
            stats.received += 1
            if model.drop("in"):
                stats.dropped_in += 1
                continue
            line.push(time.monotonic(), model.delay_s("in"), (data, addr))

    def flush(self) -> None:
        """Delay: send what is due."""
        if self._out is not None:
            for datagram, peer in self._out.pop_due(time.monotonic()):
                self.sock.sendto(datagram, peer)

    def wait(self, until: float, inbound: bool = False) -> None:
        """Sleep until `until` (time.monotonic() [s]). With a delay, send what falls due
        and take in what arrives meanwhile; `inbound`: return early once a received
        datagram is due."""
        if self._out is None:
            remaining = until - time.monotonic()
            if remaining > 0.0:
                time.sleep(remaining)
            return
        out, line, sock = self._out, self._in, self.sock
        while True:
            self.flush()
            now = time.monotonic()
            head = line.next_due() if inbound else None
            if now >= until or (head is not None and head <= now):
                return
            end = until
            for due in (out.next_due(), head):
                if due is not None and due < end:
                    end = due
            ready, _, _ = select.select([sock], [], [], max(0.0, end - now))
            if ready:
                self._take_in()


class _SerialLink(_LinkState):
    """The link over a serial port (``--link serial:DEVICE:BAUD``, PX4's HITL): one byte
    stream, so a packet may be split over reads and several come in one (the decoder
    keeps a partial packet); each message is taken in on its own, in order. Nobody else
    is on the wire, so there are no foreign senders. The frames go without the ground
    truth (`hilwire.budget`: half the bytes; the autopilot skips it unread). Refused
    packets and skipped bytes count as bad datagrams. The same calls as `_Link`:
    ``receive`` raises TimeoutError (BlockingIOError when non-blocking) when nothing
    came in time."""

    carries_truth = False

    def __init__(self, spec: SerialSpec, stats: Stats):
        super().__init__(stats)
        self.port = SerialPort(spec)
        self.rx = StreamDecoder(accept=_LINK_IDS)
        self._messages: deque = deque()      # taken in, not yet received
        self._timeout_s: float | None = None  # None: block; 0: non-blocking
        self.close = self.port.close
        self.send = self.port.write

    def settimeout(self, timeout_s: float | None) -> None:
        self._timeout_s = timeout_s

    def setblocking(self, flag: bool) -> None:
        self._timeout_s = None if flag else 0.0

    def describe_peer(self) -> str:
        return f"on {self.port.spec.device}"

    def receive(self):
        """The next message from the autopilot (HEARTBEAT or HIL_ACTUATOR_CONTROLS)."""
        messages = self._messages
        if not messages:
            timeout = self._timeout_s
            deadline = None if timeout is None else time.monotonic() + timeout
            while not messages:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                if not self.port.wait(left):
                    raise BlockingIOError("nothing came") if timeout == 0.0 \
                        else TimeoutError("nothing came")
                self._take_in(self.port.read())
        return messages.popleft()

    def _take_in(self, chunk: bytes) -> None:
        rx = self.rx
        refused = rx.refused
        for _, fields in rx.feed(chunk):
            if fields is None:
                continue
            if type(fields) is TIMESYNC:     # a request rides with an answer
                if fields.tc1 == 0:
                    self._timesync_asked.append(fields.ts1)
            else:
                self._messages.append(fields)
            self.last_heard = time.monotonic()
        self.stats.bad_datagrams += rx.refused - refused

    def flush(self) -> None:
        """(no delay line on a serial link)"""

    def wait(self, until: float, inbound: bool = False) -> None:
        remaining = until - time.monotonic()
        if remaining > 0.0:
            time.sleep(remaining)


def _wait_for_heartbeat(link: _Link | _SerialLink) -> None:
    """Block until the first HEARTBEAT; give up if our parent process dies meanwhile."""
    parent = os.getppid()
    if not link.delayed:   # a delayed link's socket stays non-blocking: link.wait waits
        link.settimeout(1.0)
    while True:
        try:
            msg = link.receive()
        except _TIMEOUT:
            if os.getppid() != parent:
                raise _Shutdown("parent process exited before the autopilot connected")
            if link.delayed:
                link.wait(time.monotonic() + 1.0, inbound=True)
            continue
        if type(msg) is HEARTBEAT:
            log.info("autopilot connected %s: clock started", link.describe_peer())
            return


def _log_fault_events(sim: Simulation) -> None:
    """One line per fault that started or ended on the frame just sensed."""
    t_s = sim.time_usec / 1e6
    for what, fault in sim.fault_events:
        log.info("fault %s %s at t=%.3f s (simulated)", fault.spec, what, t_s)


def serve(options: ServerOptions) -> int:
    """Run the simulator until a signal, or until the autopilot falls silent.

    Returns
    -------
    int
        Process exit status: 0 after SIGTERM/SIGINT or the idle exit, 1 when the port
        cannot be bound (or the serial port opened) or the truth or stage-times file
        cannot be created, 2 for a serial baud that cannot carry the stream
        (`hilwire.budget`, checked before the port is opened).
    """
    vehicle = load_vehicle(options.config_dir / "vehicle.toml")
    battery = load_battery_config(options.config_dir / "vehicle.toml")
    sensors = load_sensor_config(options.sensors, options.config_dir / "sensors.toml")
    sensors = dataclasses.replace(sensors, home=instance_home(sensors.home, options.instance))
    world = options.world
    aero = load_aero_config(options.config_dir / "vehicle.toml") if world.drag else None
    sim = Simulation(vehicle, sensors, options.seed, system_id=1 + options.instance,
                     battery=battery, faults=options.faults, world=world, aero=aero)
    stats = Stats(link_faults=describe_link(options.link_loss, options.link_delay))
    model = (LinkModel(options.link_loss, options.link_delay, options.seed)
             if stats.link_faults else None)
    if options.serial is not None:   # lockstep must keep up with real time at least
        pace = max(1.0, options.speed or 1.0)
        to_autopilot = budget.to_autopilot(sensors.profile.gps.rate_hz,
                                           battery.rate_hz if battery else None, speed=pace)
        problem = budget.baud_problem(options.serial.baud, to_autopilot,
                                      budget.to_simulator(pace), pace)
        if problem:
            log.error("--link %s: %s", options.serial, problem)
            return 2
    try:   # one simulator per instance on its own UDP port, held for the process's life
        _lock = (acquire("sitl", options.instance)
                 if options.port_override is None and options.serial is None else None)
    except (InstanceLocked, OSError) as e:
        log.error("%s", e)
        return 1
    if options.serial is None and not is_loopback(resolve(options.bind)):
        log.warning("warning: udp %s:%d is beyond this machine's loopback (--allow-remote): "
                    "the simulator link is never signed, whoever reaches it first takes the "
                    "autopilot's place", options.bind, options.port)
    try:
        link = (_SerialLink(options.serial, stats) if options.serial is not None
                else _Link(options.bind, options.port, stats, model))
    except OSError as e:
        log.error("cannot %s: %s", f"open {options.serial}" if options.serial else
                  f"bind udp {options.bind}:{options.port}", e.strerror or e)
        return 1
    sim.truth_on_link = link.carries_truth
    try:
        truth = TruthWriter(options.truth) if options.truth is not None else None
    except OSError as e:
        link.close()
        log.error("cannot write the truth file %s: %s", options.truth, e.strerror or e)
        return 1
    try:   # opened now, so that a bad path fails before the flight, not after it
        times_file = (open(options.stage_times, "w") if options.stage_times is not None
                      else None)
    except OSError as e:
        link.close()
        if truth is not None:
            truth.close()
        log.error("cannot write the stage-times file %s: %s", options.stage_times,
                  e.strerror or e)
        return 1
    times = StageTimes(STAGES, CPU_STAGES)
    idle_s = options.idle_exit_s if options.idle_exit_s is not None else IDLE_EXIT_S[options.mode]
    mode = "lockstep" if options.speed is None else f"real time x{options.speed:g}"
    hold = options.hold_disarmed_after_s
    if hold is not None:
        mode += f", hold while disarmed from {hold:g} s"
    log.info("%s, %s, sensors %s, seed %d%s; waiting for the autopilot's HEARTBEAT",
             f"udp {options.bind}:{options.port}" if options.serial is None
             else f"{options.serial} (no ground truth on it)", mode, options.sensors,
             options.seed, f", truth {options.truth}" if truth else "")
    if world:
        log.info("%s", world.describe())
    if sim.faults or stats.link_faults:
        log.info("faults scheduled (simulated time from the clock start): %s",
                 "; ".join(p for p in (sim.faults.describe(), stats.link_faults) if p))
    previous = {s: signal.getsignal(s) for s in _STOP_SIGNALS}
    for s in previous:
        signal.signal(s, _on_signal)
    reason = "?"
    try:
        _wait_for_heartbeat(link)
        stats.wall_start = time.monotonic()
        stats.cpu_start = time.process_time()
        if options.speed is None:
            reason = _lockstep(sim, link, truth, stats, idle_s,
                               _NEVER_US if hold is None else hold_frame_usec(hold), times)
        else:
            reason = _realtime(sim, link, truth, stats, idle_s, options.speed, times)
    except _Shutdown as e:
        reason = str(e)
    except KeyboardInterrupt:
        reason = "SIGINT"
    finally:
        stats.cpu_end = time.process_time()
        for s, handler in previous.items():
            signal.signal(s, handler)
        if truth is not None:
            if stats.frames == sim.frame + 1:  # a signal may come between send and write
                sim.write_truth(truth)
            truth.close()
        link.close()
        summary = times.summary("sitl", options.mode)
        # the exit line's wall time (time.monotonic): from the clock start to the last
        # frame sent, measured apart from the stages
        summary["wall_s"] = max(stats.wall_end - stats.wall_start, 0.0)
        if times_file is not None:
            with times_file:
                json.dump(summary, times_file, indent=1)
                times_file.write("\n")
    log.info("exit (%s): %s", reason, stats.summary(sim.time_usec / 1e6, sim.battery_reading()))
    if options.serial is not None and (link.port.writes_dropped or link.port.failure):
        log.warning("%s: %d writes dropped (the line took nothing for %g s)%s",
                    options.serial, link.port.writes_dropped, WRITE_TIMEOUT_S,
                    f"; the port failed: {link.port.failure}" if link.port.failure else "")
    if times.frames:
        log.info("stage medians: %s us; dynamics + sensors + encode %.1f us a frame",
                 ", ".join(f"{name} {v['median_us']:.1f}"
                           for name, v in summary["stages"].items()),
                 summary["cpu_per_frame_us"])
    return 0


def _lockstep(sim: Simulation, link: _Link, truth: TruthWriter | None, stats: Stats,
              idle_s: float, hold_us: int = _NEVER_US, times: StageTimes | None = None
              ) -> str:
    """Lockstep: send a frame (one datagram), step only on its answer, resend it after
    20 ms of silence.

    From frame `hold_us` on, a disarmed answer holds the clock instead (the frame is
    resent every 20 ms, counted as held) until an armed one comes. Each frame's stages
    go to `times`.
    """
    times = times if times is not None else StageTimes(STAGES, CPU_STAGES)
    perf = time.perf_counter
    clock = time.perf_counter_ns
    add_times = times.add
    receive, settimeout = link.receive, link.settimeout
    resend_after = RESEND_TIMEOUT_S
    settimeout(resend_after)
    mark = perf()  # when the last datagram came in (the answer that led to this frame)
    held_since = None  # wall time the clock was held on the current frame, else None
    was_armed = False  # whether an armed answer was ever applied (for the log lines)

    def resend(lost: bool) -> None:
        """The frame again: its answer was lost (a resend), or the clock is held.

        SIGTERM/SIGINT wait while it runs, so that the count at exit is exactly the frames
        resent (a stop between the send and the count lost one; resends are rare: cheap).
        """
        signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            link.send(datagram)
            if lost:
                stats.resends += 1
            else:
                stats.held += 1
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)

    t_frame = clock()
    while True:
        t_us = sim.time_usec
        t_sense = clock()
        sim.sense()
        t_sensed = clock()
        if sim.fault_events:
            _log_fault_events(sim)
        datagram = sim.encode(link.take_timesync())   # the whole frame, truth last: resent
        # as it is
        t_encoded = clock()
        stats.frames += 1  # before sending: a frame the autopilot saw is always counted
        link.send(datagram)
        truth_ns = 0
        if truth is not None:  # written while the autopilot computes its answer
            t_truth = clock()
            sim.write_truth(truth)
            truth_ns = clock() - t_truth
        now = time.monotonic()
        stats.wall_end = now
        deadline = now + resend_after
        shortened = False  # whether a non-answer left a shorter timeout on the socket
        while True:
            stats.busy_s += perf() - mark
            try:
                msg = receive()
            except _TIMEOUT:
                now = time.monotonic()
                if now - link.last_heard > idle_s:
                    log.info("autopilot silent for %.1f s (wall): exiting, so that no "
                             "simulator outlives its autopilot", idle_s)
                    return "autopilot silent"
                resend(held_since is None)
                deadline = now + resend_after
                if shortened:
                    settimeout(resend_after)
                    shortened = False
                mark = perf()
                continue
            mark = perf()
            if type(msg) is ACTUATORS:
                if msg.time_usec == t_us:
                    # One compare when no hold is asked for (hold_us is then _NEVER_US).
                    if t_us < hold_us or msg.mode & ARMED_FLAG:
                        break
                    if held_since is None:  # a disarmed answer from T on: hold
                        held_since = time.monotonic()
                        if was_armed:
                            log.info("disarmed: clock held at t=%.3f s (the flight's truth "
                                     "ends here)", t_us / 1e6)
                        else:
                            log.info("clock held at t=%.3f s until an answer is armed "
                                     "(--hold-disarmed-after)", t_us / 1e6)
                else:
                    stats.stale += 1
                    # Its command is never applied: a TIMESYNC request with it is not
                    # answered (stamped with this frame's time it would say one frame of
                    # delay, and the autopilot would redesign its law in lockstep)
                    link.forget_timesync()
            # Not an answer that steps (rare, but every answer while held): keep this
            # frame's resend deadline.
            now = time.monotonic()
            if now >= deadline:
                resend(held_since is None)
                deadline = now + resend_after
            settimeout(deadline - now)
            shortened = True
        if shortened:
            settimeout(resend_after)
        if held_since is not None:
            now = time.monotonic()
            stats.held_s += now - held_since
            log.info("armed: clock released at t=%.3f s after %.2f s (wall) held",
                     t_us / 1e6, now - held_since)
            held_since = None
        t_answered = clock()
        link.stamp_timesync(t_us)
        if sim.command(msg.controls, msg.mode):
            stats.nan_commands += 1
        was_armed = was_armed or sim.armed
        sim.advance()
        t_next = clock()
        add_times(t_next - t_frame, t_next - t_answered, t_sensed - t_sense,
                  t_encoded - t_sensed, t_answered - t_encoded - truth_ns, truth_ns)
        t_frame = t_next


def _realtime(sim: Simulation, link: _Link, truth: TruthWriter | None, stats: Stats,
              idle_s: float, speed: float, times: StageTimes | None = None) -> str:
    """Real time x `speed`: send a frame (one datagram), sleep to the next frame's wall
    time, take the newest command that came in meanwhile (or hold the last one), step,
    repeat. Each frame's stages go to `times`. With a link delay the sleep sends the
    delayed frames as they fall due and takes in what arrives (decoded when due).

    Fallen behind by SLIP_FRAMES frames or more (this process was not scheduled: a busy
    machine), the simulated clock slips: it goes on from now, at the same pace, and the
    frames missed are not run in a burst. A burst would fly the vehicle open loop, its
    controller unable to answer frames that come faster than real time (a 0.2 s stall
    caught up so flipped one on a link 40 ms late); the vehicle's world, like Gazebo's
    at a real-time factor below 1, just stood still meanwhile. Counted at exit."""
    times = times if times is not None else StageTimes(STAGES, CPU_STAGES)
    period = FRAME_US * 1e-6 / speed
    perf = time.perf_counter
    clock = time.perf_counter_ns
    add_times = times.add
    link.setblocking(False)  # drained, never waited on: time.sleep paces (~50 us)
    next_t = time.monotonic()
    last_command = next_t
    commanded = False  # whether commands are arriving (for the cut/resume messages)
    slip_s = SLIP_FRAMES * period
    t_frame = clock()
    while True:
        mark = perf()
        t_sense = clock()
        sim.sense()
        t_sensed = clock()
        if sim.fault_events:
            _log_fault_events(sim)
        datagram = sim.encode(link.take_timesync())
        t_encoded = clock()
        stats.frames += 1
        link.send(datagram)
        truth_ns = 0
        if truth is not None:
            t_truth = clock()
            sim.write_truth(truth)
            truth_ns = clock() - t_truth
        stats.busy_s += perf() - mark
        next_t += period
        remaining = next_t - time.monotonic()
        if remaining > 0.0:
            link.wait(next_t)   # a sleep; with a link delay, sends what falls due meanwhile
        else:
            link.flush()
        if remaining < -slip_s:  # fell behind: slip, never catch up in a burst
            if not stats.slips:
                log.warning("fell %.1f ms behind x%g: the simulated clock slips (no burst "
                            "to catch up); counted at exit", -1e3 * remaining, speed)
            stats.slips += 1
            stats.slipped_s += -remaining
            next_t = time.monotonic()
        mark = perf()
        while True:  # drain the socket; the newest command wins
            try:
                msg = link.receive()
            except _TIMEOUT:
                break
            if type(msg) is ACTUATORS:
                if sim.command(msg.controls, msg.mode):
                    stats.nan_commands += 1
                last_command = time.monotonic()
                if not commanded:
                    log.info("actuator commands %s",
                             "resumed" if stats.motor_cuts else "arriving")
                    commanded = True
        now = time.monotonic()
        if commanded and now - last_command > MOTOR_CUT_S:
            log.warning("no actuator command for %.1f s (wall): motors cut", MOTOR_CUT_S)
            sim.cut_motors()
            stats.motor_cuts += 1
            commanded = False
        if now - link.last_heard > idle_s:
            log.info("autopilot silent for %.1f s (wall): exiting, so that no simulator "
                     "outlives its autopilot", idle_s)
            return "autopilot silent"
        link.stamp_timesync(sim.time_usec)
        t_drained = clock()
        sim.advance()
        t_next = clock()
        stats.busy_s += perf() - mark
        stats.wall_end = time.monotonic()
        add_times(t_next - t_frame, t_next - t_drained, t_sensed - t_sense,
                  t_encoded - t_sensed, t_drained - t_encoded - truth_ns, truth_ns)
        t_frame = t_next
