# sim_link.py - the simulator link: PX4's HIL messages in, HIL_ACTUATOR_CONTROLS out
"""The link to a simulator that speaks PX4's simulator MAVLink API: UDP, or a serial port.

The boundary: HIL_SENSOR, HIL_GPS and BATTERY_STATUS become ImuSample, MagSample,
BaroSample, GpsFix and BatterySample in the paper's frames (body FLU, world ENU) here
and nowhere else. HIL_GPS and BATTERY_STATUS come before the HIL_SENSOR that closes
their frame and are attached to it. Datagrams that do not decode are dropped and
counted. HIL_STATE_QUATERNION (ground truth) is ignored.

``open_sim_link`` opens what ``--sim`` names: ``udp:HOST:PORT`` (`SimLink`: one datagram
a frame; it binds the loopback address for a simulator on loopback, else only where
``--sim-bind`` says, and beyond loopback only with ``--allow-remote``) or
``serial:DEVICE:BAUD`` (`SerialSimLink`: a byte stream, PX4's HITL; a baud that cannot
carry the stream, ``hilwire.budget``, is refused before the port is opened).

Every ``TIMESYNC_EVERY`` answers carry a TIMESYNC request stamped with the answered
frame's time; the simulator answers with the simulated time from which that answer's
command is applied, so tc1 - ts1 is the loop's delay (`SimDecoder.loop_delays_s`): what
the controller must expect (0 in lockstep).
"""
from __future__ import annotations

import errno
import math
import socket
import sys
import time
from collections import deque

from autopilot.links.mavlink import (AUTOPILOT_COMPONENT_ID, LOOPBACK, LinkRefused,
                                     LinkUnavailable, mavlink)
from autopilot.messages import (BaroSample, BatterySample, GpsFix, ImuSample, MagSample,
                                 SensorFrame)
from autopilot.vehicle.frames import frd_to_flu, ned_to_enu
from hilwire import BATTERY_STATUS, HIL_GPS, HIL_SENSOR, TIMESYNC, Decoder, Encoder, budget
from hilwire.budget import TIMESYNC_EVERY
from hilwire.hosts import is_loopback, resolve
from hilwire.serial_port import (WRITE_TIMEOUT_S, SerialPort, SerialSpec, is_serial_url,
                                 parse_serial_url)
from hilwire.stream import StreamDecoder

__all__ = ["SimDecoder", "SimLink", "SerialSimLink", "open_sim_link", "parse_sim_url",
           "battery_voltage_v", "TIMESYNC_EVERY"]

_ACCEL_BITS = 0x7
_MAG_BITS = 0x1C0
_BARO_BITS = 0x200 | 0x800  # abs_pressure and pressure_alt
_UINT16_MAX = 65535
MAX_LOOP_DELAY_S = 1.0        # a longer measured delay is no link's: ignored


def parse_sim_url(url: str) -> tuple[str, int]:
    """'udp:127.0.0.1:4560' (or 'host:port') -> ('127.0.0.1', 4560)."""
    parts = url.split(":")
    if parts[0] in ("udp", "udpout"):
        parts = parts[1:]
    if len(parts) != 2 or not parts[1].isdigit():
        raise ValueError(f"simulator URL must look like udp:HOST:PORT or "
                         f"serial:DEVICE:BAUD, got {url!r}")
    return parts[0], int(parts[1])


def _imu(m, t: float) -> ImuSample:
    return ImuSample(t, frd_to_flu((m.xacc, m.yacc, m.zacc)),
                     frd_to_flu((m.xgyro, m.ygyro, m.zgyro)))


def _gps(m, t: float) -> GpsFix:
    return GpsFix(t, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3,
                  ned_to_enu((m.vn * 0.01, m.ve * 0.01, m.vd * 0.01)),
                  m.eph * 0.01, m.epv * 0.01, m.fix_type, m.satellites_visible)


def battery_voltage_v(m) -> float:
    """Pack voltage [V] of a BATTERY_STATUS: the sum of its cell entries (voltages[0..9]
    but UINT16_MAX, voltages_ext but 0), so the pack voltage alone in voltages[0], the
    same split over more entries above 65.534 V, or per-cell voltages all read right;
    NaN when no entry is set."""
    cells = [v for v in m.voltages if v != _UINT16_MAX]
    cells += [v for v in (getattr(m, "voltages_ext", None) or ()) if v]
    return sum(cells) * 1e-3 if cells else math.nan


def _battery(m) -> tuple[float, float, float, float, float]:
    """(voltage [V], current [A], consumed [mAh], remaining [0..1], energy [J]) of a
    BATTERY_STATUS; NaN for each "not provided" (-1)."""
    nan = math.nan
    return (battery_voltage_v(m),
            m.current_battery * 0.01 if m.current_battery != -1 else nan,
            float(m.current_consumed) if m.current_consumed != -1 else nan,
            m.battery_remaining * 0.01 if m.battery_remaining != -1 else nan,
            m.energy_consumed * 100.0 if m.energy_consumed != -1 else nan)


# What a real sensor can read at all (its full-scale range, with a margin): a finite
# value beyond it is no measurement, and one such sample taken drives the estimator's
# state past float32 (the fuzz harness's 3.4e38 gyro; 1000 rad/s left it at 114 deg roll).
ACCEL_LIMIT_M_S2 = 20 * 9.80665     # MEMS accelerometers: +-16 g (the impact spike: 16 g)
GYRO_LIMIT_RAD_S = 40.0             # MEMS gyroscopes: +-2000 deg/s = 34.9 rad/s
MAG_LIMIT_GAUSS = 4.0               # the Earth's field 0.25-0.65 gauss; MEMS +-4..16
PRESSURE_RANGE_HPA = (10.0, 1200.0) # the barometer's (HIL_SENSOR abs_pressure, hPa)
ALTITUDE_RANGE_M = (-1000.0, 30000.0)  # its pressure altitude


def _sensor_check(m, bits: int) -> int:
    """0 when every HIL_SENSOR field the estimator will read (the IMU always, mag and
    baro when `bits` say they are new) is a finite number a sensor can read; 1 when one
    is not finite, 2 when one is finite but beyond its sensor's range."""
    a, g = ACCEL_LIMIT_M_S2, GYRO_LIMIT_RAD_S
    imu = (m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro)
    if not all(map(math.isfinite, imu)):
        return 1
    if not (-a <= m.xacc <= a and -a <= m.yacc <= a and -a <= m.zacc <= a
            and -g <= m.xgyro <= g and -g <= m.ygyro <= g and -g <= m.zgyro <= g):
        return 2
    if bits & _MAG_BITS:
        mag = (m.xmag, m.ymag, m.zmag)
        if not all(map(math.isfinite, mag)):
            return 1
        if max(map(abs, mag)) > MAG_LIMIT_GAUSS:
            return 2
    if bits & _BARO_BITS:
        if not (math.isfinite(m.pressure_alt) and math.isfinite(m.abs_pressure)):
            return 1
        lo, hi = PRESSURE_RANGE_HPA
        low, high = ALTITUDE_RANGE_M
        if not (lo <= m.abs_pressure <= hi and low <= m.pressure_alt <= high):
            return 2
    return 0


class _HilLink:
    """What the simulator link is over any transport: our HEARTBEAT and answers packed
    with one sequence, the frames decoded; ``send_datagram`` and ``receive`` are the
    transport's."""

    foreign = 0               # (a serial line has no other sender)

    def __init__(self, system_id: int, stream: bool):
        self.wire = Encoder(system_id, AUTOPILOT_COMPONENT_ID)
        self.decoder = SimDecoder(stream=stream)
        self._answers = 0
        # tap(data, outgoing): called with every datagram (serial: every chunk read or
        # written) to and from the simulator, as on the wire (the onboard log); None: off
        self.tap = None

    @property
    def malformed(self) -> int:
        """Datagrams (or their tails) that did not decode."""
        return self.decoder.malformed

    def send_heartbeat(self) -> None:
        self.send_datagram(self.wire.heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                       0, 0, mavlink.MAV_STATE_ACTIVE))

    def actuators(self, time_usec: int, commands, armed: bool) -> bytes:
        """The datagram answering frame `time_usec`: rotor commands in [0, 1] (and, every
        TIMESYNC_EVERY answers, before them a TIMESYNC request stamped with the frame's
        time: over a byte stream the request is then in when the command it rides with
        is, never a read later, where the simulator would stamp it a frame late)."""
        wire = self.wire
        mode = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        self._answers += 1
        if self._answers % TIMESYNC_EVERY:
            return wire.hil_actuator_controls(time_usec, commands, mode, 0)
        ts1 = time_usec * 1000
        self.decoder.expect_timesync(ts1)
        request = wire.timesync(0, ts1)
        return request + wire.hil_actuator_controls(time_usec, commands, mode, 0)

    def send_actuators(self, time_usec: int, commands, armed: bool) -> None:
        self.send_datagram(self.actuators(time_usec, commands, armed))


class SimLink(_HilLink):
    """Receive sensor frames from, and send rotor commands to, the simulator over UDP.

    `bind` is the local address [host]; None: the loopback address when the simulator is
    on loopback, and a refusal otherwise (bind only where told). A local address beyond
    loopback needs `allow_remote`: the simulator link is never signed.
    """

    def __init__(self, url: str, system_id: int, bind: str | None = None,
                 allow_remote: bool = False):
        host, port = parse_sim_url(url)
        # Resolved once: only datagrams from this address are the simulator's.
        self.address = (resolve(host), port)
        self.local_host = _local_host(self.address[0], bind, allow_remote)
        super().__init__(system_id, stream=False)
        self.foreign = 0          # datagrams from any other sender, dropped unread
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((self.local_host, 0))
        except OSError as e:
            self.sock.close()
            raise LinkUnavailable(e.errno, f"cannot bind udp {self.local_host} for the "
                                           f"simulator link: {e.strerror or e}") from None

    def close(self) -> None:
        self.sock.close()

    def send_datagram(self, datagram: bytes) -> None:
        if self.tap is not None:
            self.tap(datagram, True)
        try:
            self.sock.sendto(datagram, self.address)
        except OSError:
            pass  # the simulator is not up yet (ICMP refused); lockstep resends

    def receive(self, timeout_s: float) -> list[SensorFrame]:
        """Frames that arrived; waits up to `timeout_s` for the first datagram."""
        frames = []
        sock, simulator = self.sock, self.address
        sock.settimeout(timeout_s)
        try:
            data, sender = sock.recvfrom(2048)
        except (socket.timeout, ConnectionRefusedError):
            return frames
        sock.setblocking(False)
        while True:
            if sender == simulator:
                if self.tap is not None:
                    self.tap(data, False)
                frame = self.decoder.decode(data, time.perf_counter_ns())
                if frame is not None:
                    frames.append(frame)
            else:   # anyone can send to our port: only the simulator flies the vehicle
                self.foreign += 1
            try:
                data, sender = sock.recvfrom(2048)
            except (BlockingIOError, ConnectionRefusedError):
                return frames


class SerialSimLink(_HilLink):
    """The simulator link over a serial port (PX4's HITL shape): one byte stream, so a
    frame may be split over reads and several may come in one; the decoder keeps a
    partial packet for the next read. Nobody else is on the wire (no foreign senders)."""

    def __init__(self, spec: SerialSpec, system_id: int):
        super().__init__(system_id, stream=True)
        try:
            self.port = SerialPort(spec)
        except OSError as e:
            raise LinkUnavailable(e.errno or errno.EIO, f"cannot open {spec} for the "
                                  f"simulator link: {e.strerror or e}") from None
        self._failure_said = False

    def close(self) -> None:
        if self.port.writes_dropped:
            print(f"autopilot: simulator link {self.port.spec}: {self.port.writes_dropped} "
                  f"writes dropped (the line took nothing for "
                  f"{WRITE_TIMEOUT_S:g} s)", file=sys.stderr)
        self.port.close()

    def send_datagram(self, datagram: bytes) -> None:
        if self.tap is not None:
            self.tap(datagram, True)
        self.port.write(datagram)

    def receive(self, timeout_s: float) -> list[SensorFrame]:
        """Frames completed within `timeout_s` (as soon as one is, with what else has
        arrived by then)."""
        frames = []
        port, decode = self.port, self.decoder.decode_stream
        deadline = time.monotonic() + timeout_s
        wait = timeout_s
        while port.wait(wait):
            chunk = port.read()
            if chunk:
                if self.tap is not None:
                    self.tap(chunk, False)
                decode(chunk, time.perf_counter_ns(), frames)
            wait = 0.0 if frames else max(0.0, deadline - time.monotonic())
        if port.failure is not None and not self._failure_said:
            self._failure_said = True
            print(f"autopilot: simulator link {port.spec}: {port.failure}", file=sys.stderr)
        return frames


def _local_host(simulator: str, bind: str | None, allow_remote: bool) -> str:
    """The address the simulator link binds: `bind`, else loopback for a simulator on
    loopback. LinkRefused for a simulator elsewhere without `bind`, and for a `bind`
    beyond loopback without `allow_remote`."""
    if bind is None:
        if not is_loopback(simulator):
            raise LinkRefused(
                f"the simulator ({simulator}) is not on this machine: give --sim-bind "
                f"ADDRESS, the address of this machine it reaches (and --allow-remote)")
        return LOOPBACK
    local = resolve(bind)
    if not (is_loopback(local) or allow_remote):
        raise LinkRefused(
            f"--sim-bind {bind}: {local} is not a loopback address, and the simulator link "
            f"is never signed: anyone who reaches it could send the vehicle sensor frames; "
            f"add --allow-remote to bind it anyway")
    return local


def open_sim_link(url: str, system_id: int, bind: str | None = None,
                  allow_remote: bool = False) -> SimLink | SerialSimLink:
    """The simulator link `url` names: udp:HOST:PORT (`bind`, `allow_remote`: see
    `SimLink`) or serial:DEVICE:BAUD. LinkRefused for a baud that cannot carry the HIL
    stream (`hilwire.budget`, checked before the port is opened) or an address refused;
    LinkUnavailable when the port cannot be opened or bound."""
    if not is_serial_url(url):
        return SimLink(url, system_id, bind, allow_remote)
    spec = parse_serial_url(url)
    if bind is not None:
        raise LinkRefused(f"--sim-bind is for a UDP simulator link, not {url}")
    problem = budget.baud_problem(spec.baud, budget.to_autopilot(), budget.to_simulator())
    if problem:
        raise LinkRefused(f"--sim {url}: {problem}")
    return SerialSimLink(spec, system_id)


class SimDecoder:
    """HIL datagrams -> SensorFrame, no I/O: what SimLink reads, and what an in-process
    harness feeds the estimator with. Framing, checksums and fields are hilwire's (the
    simulator packs with the same codec); ground truth (HIL_STATE_QUATERNION) and any
    other message are skipped by their header, unchecked and undecoded. `stream`: a
    byte stream's chunks come in (``decode_stream``), a partial packet kept between them."""

    def __init__(self, stream: bool = False):
        self.wire = (StreamDecoder if stream else Decoder)(
            accept=(HIL_SENSOR, HIL_GPS, BATTERY_STATUS, TIMESYNC))
        self.non_finite = 0     # sensor frames refused for a NaN or infinite value
        self.implausible = 0    # sensor frames or fixes refused for a value beyond its
                                # sensor's range (a latitude beyond 90 deg, 1e38 m/s^2)
        self._pending_gps: GpsFix | None = None
        self._pending_battery: tuple | None = None
        self._timesync_asked: deque = deque(maxlen=8)   # requests' ts1 [ns] unanswered
        self.loop_delays_s: list[float] = []   # measured loop delays, for the caller to take

    @property
    def malformed(self) -> int:
        """Packets (or datagram tails) refused: framing, checksum, signed, unknown flags."""
        return self.wire.refused

    def decode(self, data: bytes, received_ns: int = 0) -> SensorFrame | None:
        """The frame a datagram closes, if any (a datagram may hold several messages)."""
        return self._take(self.wire.parse(data), received_ns, None)

    def decode_stream(self, chunk: bytes, received_ns: int, frames: list) -> None:
        """Every frame a chunk of the stream closes, appended to `frames` (stream=True)."""
        self._take(self.wire.feed(chunk), received_ns, frames)

    def _take(self, packets, received_ns: int, frames: list | None) -> SensorFrame | None:
        """The packets' messages in order; the last frame closed (each one appended to
        `frames` unless None)."""
        frame = None
        for mid, m in packets:
            if mid == HIL_SENSOR:
                frame = self._frame(m, received_ns)
                if frames is not None:
                    frames.append(frame)
            elif mid == HIL_GPS:
                if abs(m.lat) <= 900_000_000 and abs(m.lon) <= 1_800_000_000:
                    self._pending_gps = _gps(m, m.time_usec * 1e-6)
                else:
                    self.implausible += 1
            elif mid == BATTERY_STATUS:
                self._pending_battery = _battery(m)
            elif mid == TIMESYNC:
                self._timesync(m)
        return frame

    def expect_timesync(self, ts1_ns: int) -> None:
        """A TIMESYNC request stamped `ts1_ns` went out; its answer will be taken."""
        self._timesync_asked.append(ts1_ns)

    def _timesync(self, m) -> None:
        """An answer to one of our requests gives a loop delay tc1 - ts1. Anything else
        is ignored: a request, an answer to nobody, and a delay below 0 or above
        MAX_LOOP_DELAY_S (the answered frame was not the simulator's: a stray frame taken
        just ahead of it; no link is that late)."""
        if m.tc1 == 0 or m.ts1 not in self._timesync_asked:
            return
        self._timesync_asked.remove(m.ts1)
        delay_s = (m.tc1 - m.ts1) * 1e-9
        if 0.0 <= delay_s <= MAX_LOOP_DELAY_S:
            self.loop_delays_s.append(delay_s)

    def _frame(self, m, received_ns: int) -> SensorFrame:
        """HIL_SENSOR closes the frame: the GPS fix and battery reading before it join."""
        t = m.time_usec * 1e-6
        bits = m.fields_updated
        gps, self._pending_gps = self._pending_gps, None
        battery = self._pending_battery
        if battery is not None:
            self._pending_battery = None
            battery = BatterySample(t, *battery)
        check = _sensor_check(m, bits)
        if check:
            # A NaN, or a reading no sensor makes, never reaches the estimator: the whole
            # frame's samples are refused
            if check == 1:
                self.non_finite += 1
            else:
                self.implausible += 1
            return SensorFrame(m.time_usec, received_ns, None, None, None, None, None)
        return SensorFrame(
            m.time_usec, received_ns, _imu(m, t),
            MagSample(t, frd_to_flu((m.xmag, m.ymag, m.zmag))) if bits & _MAG_BITS else None,
            BaroSample(t, m.pressure_alt, m.abs_pressure) if bits & _BARO_BITS else None,
            gps, battery)
