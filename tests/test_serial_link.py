# test_serial_link.py - the simulator and ground-station links over a serial line (a pty cable)
"""The simulator link over a serial line, through the processes (issue 13, "Serial links").

The line is a null-modem cable the test makes: two pseudo-terminal pairs whose slave ends
the processes open as their serial ports (``serial:/dev/pts/N:BAUD``) and whose master
ends a relay process joins, each direction paced at the baud (8N1: 10 bits a byte) in
64-byte pieces, each delivered when its last byte would have arrived, as a USB serial
port would: a pseudo terminal alone moves bytes at memory speed whatever the baud, in
whatever lumps were written. The circle mission flies
over it in real time with the figures of the same flight over UDP, and in lockstep with
the UDP flight's truth, byte for byte; a baud the stream does not fit in is refused by
both processes; a ground station on a serial line gets the HEARTBEAT and its parameter
answered (pymavlink at the test's end).
"""
from __future__ import annotations

import fcntl
import functools
import json
import math
import multiprocessing
import os
import re
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
import tty

import pytest

from stack import PROJECT, Stack, free_udp_port, mavlink, mavutil
from test_lossy_link import fly
from gcs_scripts import fly_circle
from autopilot import parameters
from autopilot.config import CONFIG_DIR
from autopilot.links.mavlink import serial_telemetry_warning
from hilwire import HIL_SENSOR, TIMESYNC, Encoder, StreamDecoder, budget
from hilwire.serial_port import SerialPort, SerialSpec

#: The baud flown: what PX4's HITL over a USB serial port or a fast UART commonly uses.
BAUD = 921600
#: The cable delivers at most this much at a time: a USB full-speed packet (CDC-ACM, a
#: flight controller's USB port), so that frames and answers arrive split over reads
PIECE_BYTES = 64
#: The real-time flight: one lap of the circle in real time (~75 s of wall time). At
#: --speed 2 (~45 s) the same flight skipped a third of its frames once on this 2-core
#: machine under load 4 (6.6 mm): twice the CPU a wall second, and the cable's process.
SPEED = 1.0
#: The same flight over UDP (fly_circle --spawn --laps 1 --sensors perfect --seed 0
#: --no-hold, the simulator --speed 1; the EKF told its sensors, [tuning.perfect]),
#: measured twice here while a test run shared the machine: RMS xyz 1.52, 1.62 mm,
#: radial RMS 1.26, 1.39 mm; over this cable 1.49 mm, radial 1.25 mm. Lockstep: 1.46 mm
#: (test_e2e_flight ONE_LAP). (With the ADIS16448's figures: UDP 2.77-3.37 mm, the cable
#: 3.47-3.53 mm, the line's ~2 ms round trip half a frame later on average.)
UDP_REALTIME = {"rms_error_m.xyz": 1.57e-3, "radial_rms_m.radial": 1.33e-3}
#: A serial flight may be this much worse than UDP's figure: measured 1.13x (xyz) and
#: 1.06x (radial); at --speed 2 the worst of 8 ordinary flights was 1.32x its median, a
#: lost loop (a stall, frames skipped by the thousand) 1.8x to 5x
FIGURE_FACTOR = 1.5


class NullModem:
    """Two serial ports joined by a cable: ``a`` and ``b`` are device paths for the
    processes; bytes written to one come out of the other after their time on a line of
    `baud` (8N1), in order. The relay runs in a process of its own (a thread here would
    wait for this process's GIL, up to its 5 ms switch interval, and bunch frames). The
    test keeps each slave end open, so a process may close and reopen its port without
    the cable seeing a hang-up."""

    def __init__(self, baud: int):
        self._masters, self._slaves, self.paths = [], [], []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)          # no echo or line editing before a process opens it
            self._masters.append(master)
            self._slaves.append(slave)
            self.paths.append(os.ttyname(slave))
        self.a, self.b = self.paths
        context = multiprocessing.get_context("fork")
        self._moved = context.Array("q", 2)     # bytes moved a -> b, b -> a
        self._taken = context.Array("q", 2)     # bytes the relay has read, each way
        self._relay = context.Process(target=_relay_both, name="null-modem", daemon=True,
                                      args=(self._masters, 10.0 / baud, self._moved,
                                            self._taken))
        self._relay.start()

    @property
    def bytes_moved(self) -> tuple[int, int]:
        """Bytes carried a -> b and b -> a so far."""
        return tuple(self._moved)

    def in_transit(self, direction: int = 0) -> int:
        """Bytes written at one end (0: a, 1: b) that the process at the other end has
        not read yet: in the sender's pty, on the line, or waiting in the receiver's."""
        src, dst = self._masters[direction], self._slaves[1 - direction]
        return (_readable(src) + self._taken[direction] - self._moved[direction]
                + _readable(dst))

    def close(self) -> None:
        self._relay.kill()
        self._relay.join(5.0)
        for fd in self._masters + self._slaves:
            os.close(fd)

    def __enter__(self) -> "NullModem":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _readable(fd: int) -> int:
    """Bytes waiting to be read from `fd` (FIONREAD)."""
    return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]


def _relay_both(masters: list[int], seconds_per_byte: float, moved, taken) -> None:
    """The cable's process: one thread each way, until the test's process is gone."""
    parent = os.getppid()
    threads = [threading.Thread(target=_relay, daemon=True,
                                args=(masters[i], masters[1 - i], seconds_per_byte, moved,
                                      taken, i))
               for i in (0, 1)]
    for t in threads:
        t.start()
    while os.getppid() == parent:     # (killed by close(); this if the test dies first)
        time.sleep(1.0)


def _relay(src: int, dst: int, seconds_per_byte: float, moved, taken,
           direction: int) -> None:
    """Bytes from `src` to `dst` in pieces of at most PIECE_BYTES, each delivered when its
    last byte would have crossed the line (which carries one piece after the other)."""
    line_free = time.monotonic()     # when the line has sent what it was given
    while True:
        chunk = memoryview(os.read(src, 4096))
        taken[direction] += len(chunk)
        for start in range(0, len(chunk), PIECE_BYTES):
            piece = chunk[start:start + PIECE_BYTES]
            now = time.monotonic()
            line_free = max(line_free, now) + len(piece) * seconds_per_byte
            if line_free > now:
                time.sleep(line_free - now)
            while piece:
                piece = piece[os.write(dst, piece):]
        moved[direction] += len(chunk)


# ---------------------------------------------------------------- the budget

def test_the_budget_is_the_messages_sizes_at_their_rates():
    # GIVEN the packet sizes by hand from common.xml (payload + 12 bytes of MAVLink 2
    # framing: magic, len, 2 flags, seq, sys, comp, 3-byte id, 2-byte CRC):
    # HIL_ACTUATOR_CONTROLS uint64 + float[16] + uint8 + uint64 = 81; TIMESYNC 2 int64 =
    # 16; HEARTBEAT uint32 + 5 uint8 = 9; HIL_SENSOR uint64 + 13 float + uint32 + uint8 =
    # 65; HIL_GPS 39; BATTERY_STATUS 54
    to_simulator = (81 + 12) * 250 + (16 + 12) * 25 + (9 + 12) * 1
    to_autopilot = (65 + 12) * 250 + (39 + 12) * 10 + (54 + 12) * 10 + (16 + 12) * 25
    # THEN the budget says the same, each way (the truth, 64 + 12 bytes a frame, only
    # on UDP)
    assert budget.bytes_per_s(budget.to_simulator()) == to_simulator == 23971
    assert budget.bytes_per_s(budget.to_autopilot()) == to_autopilot == 21120
    assert budget.bytes_per_s(budget.to_autopilot(truth=True)) == to_autopilot + 76 * 250
    # AND the lowest baud is the larger direction's bits at 80 % of the line (8N1)
    assert budget.lowest_baud(budget.to_autopilot(), budget.to_simulator()) == \
        math.ceil(to_simulator * 10 / 0.8) == 299638
    # AND at --speed 2 twice the stream (the heartbeat stays 1 Hz, wall clock)
    assert budget.bytes_per_s(budget.to_simulator(2.0)) == 2 * to_simulator - 21


def _run_all(argvs: list[list[str]], timeout_s: float = 90.0) -> list[tuple[int, str]]:
    """The processes run side by side (each start imports for seconds): (exit code,
    stderr) of each."""
    children = [subprocess.Popen([sys.executable, *argv], cwd=PROJECT, text=True,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                for argv in argvs]
    errs = [c.communicate(timeout=timeout_s)[1] for c in children]
    return [(c.returncode, err) for c, err in zip(children, errs)]


def test_a_baud_too_slow_for_the_stream_is_refused_by_both_processes(tmp_path):
    def autopilot(url: str, name: str) -> list[str]:
        return ["-m", "autopilot", "--params", str(tmp_path / f"{name}.txt"), "--sim", url]

    # GIVEN a cable at 230 400 baud: 23 040 bytes/s, under the 23 971 the autopilot's
    # answers need (and far under 23 971 / 0.8)
    with NullModem(230400) as cable:
        # WHEN either process is started on it; and (control) each on 460 800 baud, at
        # a device that does not exist
        results = _run_all([
            ["-m", "sitl", "--speed", "1", "--link", f"serial:{cable.a}:230400"],
            autopilot(f"serial:{cable.b}:230400", "slow"),
            ["-m", "sitl", "--link", "serial:/nonexistent/tty:460800"],
            autopilot("serial:/nonexistent/tty:460800", "fast")])
        # AND nothing was sent on the line: the baud is refused before the port opens
        assert cable.bytes_moved == (0, 0)
    # THEN each exits 2 with one line naming the rates and the lowest baud
    for code, err in results[:2]:
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, (code, err)
        assert all(f in lines[0] for f in ("230400 baud", "21120 bytes/s to the autopilot",
                                           "23971 bytes/s to the simulator",
                                           "299638 baud or more (e.g. 460800)")), lines
    # AND the lowest standard baud above it is taken: the port is then opened, and a
    # device that does not exist fails there (exit 1)
    for code, err in results[2:]:
        assert code == 1 and "cannot open serial:/nonexistent/tty:460800" in err, (code, err)


def test_a_ground_station_on_a_serial_line_gets_heartbeats_and_parameter_answers(tmp_path):
    # GIVEN the autopilot with its ground-station link on a 57 600 baud line (a
    # telemetry radio's), pymavlink on the other end, no simulator
    with NullModem(57600) as cable:
        autopilot = subprocess.Popen(
            [sys.executable, "-m", "autopilot", "--params", str(tmp_path / "params.txt"),
             "--sim", f"udp:127.0.0.1:{free_udp_port()}", "--gcs", f"serial:{cable.a}:57600"],
            cwd=PROJECT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        gcs = mavutil.mavserial(cable.b, baud=57600, source_system=255,
                                source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER)
        try:
            # WHEN a HEARTBEAT is awaited THEN the vehicle's comes: a PX4 quadrotor
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
            assert hb is not None and hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.get_srcSystem() == 1
            # WHEN a parameter is asked for by name
            gcs.mav.param_request_read_send(1, 1, b"MPC_XY_CRUISE", -1)
            value = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=10)
            # THEN it is answered over the line: its name, REAL32, its default
            assert value is not None and value.param_id == "MPC_XY_CRUISE"
            assert value.param_type == mavlink.MAV_PARAM_TYPE_REAL32
            assert value.param_value == pytest.approx(
                parameters.defaults(CONFIG_DIR)["MPC_XY_CRUISE"], rel=1e-6)
            assert value.param_count > 1 and 0 <= value.param_index < value.param_count
        finally:
            gcs.close()
            autopilot.terminate()
            _, err = autopilot.communicate(timeout=30)
    # AND the start warned that 57 600 baud (5760 bytes/s) cannot carry the default
    # telemetry within 80 % of the line; 115 200 baud can
    found = re.search(r"--gcs serial:\S+:57600: the default telemetry is (\d+) bytes/s", err)
    assert found and int(found.group(1)) > 0.8 * 5760, err
    assert serial_telemetry_warning(f"serial:{cable.a}:115200") is None
    assert autopilot.returncode == 0, err


# ---------------------------------------------------------------- the flights

def _real_time_flight(out, monkeypatch, sim_link: list[str], autopilot_link: list[str]):
    """fly_circle --spawn in-process, one lap, perfect sensors, the simulator at SPEED
    real time on `sim_link`, the autopilot on `autopilot_link`: (exit code, report,
    simulator log, autopilot log)."""
    gcs_port = free_udp_port()
    argv = ["--laps", "1", "--sensors", "perfect", "--seed", "0", "--no-hold",
            "--out", str(out), "--timeout", str(4 * 60 / SPEED + 60)]
    (_, sitl), (_, autopilot) = fly_circle.child_commands(fly_circle.parse_args(argv))
    commands = [("sitl", sitl + sim_link + ["--speed", str(SPEED)]),
                ("autopilot", autopilot + autopilot_link
                 + ["--gcs", f"udpout:127.0.0.1:{gcs_port}"])]
    # Arming waits for the loop-delay design, made in a worker process that starts with
    # the first TIMESYNC answers: on a loaded machine over fly_circle's 15 s (measured:
    # 2 arming refusals in 10 flights at load 5, UDP and serial alike)
    monkeypatch.setattr(fly_circle, "arm", functools.partial(fly_circle.arm, retry_s=60.0))
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    try:
        code = fly_circle.main(argv, commands=commands, listen=f"udpin:127.0.0.1:{gcs_port}")
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    report = json.loads((out / "report.json").read_text()) \
        if (out / "report.json").exists() else None
    return code, report, (out / "sitl.log").read_text(), (out / "autopilot.log").read_text()


def _figure(report: dict, key: str) -> float:
    group, name = key.split(".")
    return report[group][name]


def test_the_circle_flies_over_a_serial_line_in_real_time_with_the_udp_figures(
        tmp_path, monkeypatch):
    # GIVEN the simulator and the autopilot joined by a 921 600 baud line, nothing else
    started = time.monotonic()
    with NullModem(BAUD) as cable:
        # WHEN the circle mission is flown in real time
        code, report, sitl_log, autopilot_log = _real_time_flight(
            tmp_path, monkeypatch, ["--link", f"serial:{cable.a}:{BAUD}"],
            ["--sim", f"serial:{cable.b}:{BAUD}"])
        moved = cable.bytes_moved
    # THEN it completes, over the line, without the ground truth, nothing refused on it
    assert code == 0, autopilot_log[-3000:]
    assert f"serial:{cable.a}:{BAUD} (no ground truth on it), real time x{SPEED:g}" \
        in sitl_log
    assert "bad datagrams 0" in sitl_log and "malformed sim 0" in autopilot_log
    # AND the bytes on the line stayed within the budget (hilwire.budget: packets at
    # most their full size), frame by frame, each way (before the clock started only
    # the autopilot's 1 Hz HEARTBEAT went: 21 bytes a second of start-up, < 1 kB)
    frames = int(re.search(r"exit \(\w+\): (\d+) frames", sitl_log).group(1))
    per_frame = {name: budget.bytes_per_s(flows) / budget.FRAME_RATE_HZ
                 for name, flows in (("to autopilot", budget.to_autopilot()),
                                     ("to simulator", budget.to_simulator()))}
    assert moved[0] / frames <= per_frame["to autopilot"], (moved, frames, per_frame)
    assert (moved[1] - 1000) / frames <= per_frame["to simulator"], (moved, frames, per_frame)
    # AND the tracking is UDP's: within FIGURE_FACTOR of the UDP real-time figures
    measured = {key: _figure(report, key) for key in UDP_REALTIME}
    figures = ", ".join(f"{k} {v * 1e3:.2f} mm" for k, v in measured.items())
    print(f"serial x{SPEED:g}: {figures} (UDP "
          f"{', '.join(f'{v * 1e3:.2f}' for v in UDP_REALTIME.values())} mm); "
          f"{moved[0] / frames:.1f} and {moved[1] / frames:.1f} bytes a frame each way; "
          f"wall {time.monotonic() - started:.0f} s")
    off = {k: v for k, v in measured.items() if v > FIGURE_FACTOR * UDP_REALTIME[k]}
    assert not off, (off, UDP_REALTIME)


def test_lockstep_over_a_serial_line_flies_the_udp_flight_byte_for_byte(tmp_path):
    # GIVEN the lossy-link test's short mission (take off to 3 m, 10 m north, land) in
    # lockstep, the clock held while disarmed from 8 s: a deterministic flight
    hold = ["--hold-disarmed-after", "8"]
    with NullModem(BAUD) as cable:
        # WHEN it is flown over the serial line (Stack's --port and --sim give way to
        # the later --link and --sim)
        with Stack(tmp_path / "serial", sim_args=hold + ["--link", f"serial:{cable.a}:{BAUD}"],
                   autopilot_args=["--sim", f"serial:{cable.b}:{BAUD}"]) as stack:
            fly(stack, 300.0, held=True)
            serial_truth = stack.truth_path.read_bytes()
            log = stack.log("sitl")
    # AND over UDP
    with Stack(tmp_path / "udp", sim_args=hold) as stack:
        fly(stack, 120.0, held=True)
        udp_truth = stack.truth_path.read_bytes()
    # THEN the line carried it, nothing refused on it, and the truth is the same, byte
    # for byte: lockstep works over serial too (a resend after 20 ms without an answer,
    # a loaded machine's, changes nothing: the frame is the same bytes)
    assert "lockstep" in log and "bad datagrams 0" in log, log
    assert serial_truth == udp_truth
    rate = re.search(r"simulated in [\d.]+ s wall \(([\d.]+)x", log).group(1)
    rows = len(serial_truth.splitlines()) - 1
    print(f"lockstep over {BAUD} baud: {rows} truth rows, identical to UDP's, at {rate}x "
          f"real time")


class _FakeAutopilot:
    """The autopilot's end of the line, by hand: hilwire's encoder and stream decoder
    on a serial port, so that a test can answer frames as it likes."""

    def __init__(self, device: str):
        self.port = SerialPort(SerialSpec(device, BAUD))
        self.wire = Encoder(1, 1)
        self.rx = StreamDecoder(accept=(HIL_SENSOR, TIMESYNC))
        self._packets: list = []       # taken in, not yet looked at

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def _read(self, timeout_s: float) -> None:
        if self.port.wait(timeout_s):
            self._packets += self.rx.feed(self.port.read())

    def connect(self, timeout_s: float = 60.0) -> None:
        """HEARTBEATs until the simulator sends frames (it opens its port some time after
        it starts, and opening a port flushes what was waiting on it)."""
        deadline = time.monotonic() + timeout_s
        while not self._packets:
            assert time.monotonic() < deadline, "the simulator sent no frame"
            self.send(self.wire.heartbeat(2, 12, 0, 0, 4))
            self._read(0.5)

    def frame_after(self, time_usec: int, timeout_s: float = 10.0):
        """The next frame later than `time_usec` (resends of older ones skipped):
        (its time_usec, the TIMESYNC answers (tc1, ts1) in its datagram)."""
        deadline = time.monotonic() + timeout_s
        timesync = []
        while time.monotonic() < deadline:
            while self._packets:
                mid, fields = self._packets.pop(0)
                if mid == TIMESYNC:
                    timesync.append((fields.tc1, fields.ts1))
                elif mid == HIL_SENSOR:
                    if fields.time_usec > time_usec:
                        return fields.time_usec, timesync
                    timesync = []
            self._read(0.1)
        raise AssertionError(f"no frame after {time_usec} us from the simulator")

    def answer(self, time_usec: int, timesync: bool = False) -> None:
        """Answer frame `time_usec` (rotors off); `timesync`: with a request, stamped
        with the frame's time, before it (as the autopilot sends it)."""
        request = self.wire.timesync(0, time_usec * 1000) if timesync else b""
        self.send(request + self.wire.hil_actuator_controls(time_usec, [0.0] * 4, 0, 0))


def test_lockstep_leaves_the_timesync_of_a_stale_answer_unanswered():
    # GIVEN a lockstep simulator on a line, an autopilot's end by hand, connected
    with NullModem(BAUD) as cable:
        sim = subprocess.Popen([sys.executable, "-m", "sitl", "--link",
                                f"serial:{cable.a}:{BAUD}", "--idle-exit", "2"],
                               cwd=PROJECT, stderr=subprocess.PIPE, text=True)
        ap = _FakeAutopilot(cable.b)
        try:
            ap.connect()
            t0, _ = ap.frame_after(-1)
            ap.answer(t0)
            t1, _ = ap.frame_after(t0)
            ap.answer(t1)
            t2, _ = ap.frame_after(t1)
            # WHEN frame t1 is answered again, with a TIMESYNC request, after the first
            # answer stepped the clock (so it is stale: its command is never applied),
            # as when an answer crosses the resend of its frame; then t2 is answered
            ap.answer(t1, timesync=True)
            ap.answer(t2)
            t3, after_stale = ap.frame_after(t2)
            # AND (control) t3 is answered with a request
            ap.answer(t3, timesync=True)
            t4, after_applied = ap.frame_after(t3)
        finally:
            ap.port.close()
            sim.terminate()
            _, log = sim.communicate(timeout=30)
    # THEN the stale answer's request goes unanswered (stamped with t2's applied command
    # it would read 4 ms of delay in lockstep); the applied one's says 0
    assert [t1, t2, t3, t4] == [t0 + 4000 * k for k in (1, 2, 3, 4)]
    assert after_stale == [], after_stale
    assert after_applied == [(t3 * 1000, t3 * 1000)], after_applied
    assert "stale answers dropped 1" in log, log
