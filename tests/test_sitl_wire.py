# test_sitl_wire.py - the simulator's frames on the wire: one datagram per frame
"""Each sensor frame leaves the simulator as one UDP datagram: HIL_GPS and BATTERY_STATUS
when due, HIL_SENSOR (which closes the sensor part), then the ground truth
HIL_STATE_QUATERNION, concatenated (issue 10: one datagram per direction per frame).
Checked against the MAVLink 2 framing (pymavlink's parser checks each CRC), against the
autopilot's own decoder (`SimDecoder`), and through the ``python -m sitl`` process.

`SitlProcess` and `Answerer` (a minimal lockstep autopilot) are shared with
test_sitl_stage_times.py.
"""
from __future__ import annotations

import math
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.links.sim_link import SimDecoder
from autopilot.vehicle.params import load_vehicle
from sitl.battery import load_battery_config
from sitl.sensors import load_sensor_config
from sitl.server import ARMED_FLAG, FRAME_US, Simulation

ROOT = Path(__file__).resolve().parent.parent
MTU_SAFE_BYTES = 1400          # below Ethernet's 1500 with IP/UDP headers and tunnels
GPS, BATTERY, SENSOR, TRUTH = ("HIL_GPS", "BATTERY_STATUS", "HIL_SENSOR",
                               "HIL_STATE_QUATERNION")
FRAME_MESSAGES = (mavlink.MAVLink_hil_gps_message, mavlink.MAVLink_battery_status_message,
                  mavlink.MAVLink_hil_sensor_message,
                  mavlink.MAVLink_hil_state_quaternion_message)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _messages(datagram: bytes) -> list:
    """Every message of one datagram, in order, with a fresh parser (so nothing of an
    earlier datagram is carried over); pymavlink raises on a bad CRC or length."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = False
    return parser.parse_buffer(datagram) or []


def _flying_sim(seed: int = 3) -> Simulation:
    return Simulation(load_vehicle(), load_sensor_config("rtk"), seed,
                      battery=load_battery_config())


class SitlProcess:
    """``python -m sitl`` on a free port, its stderr in a file; killed by `close`."""

    def __init__(self, tmp_path: Path, *args: str):
        self.port = _free_port()
        self.log_path = tmp_path / f"sitl-{self.port}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", "--port", str(self.port), *args],
            cwd=ROOT, stderr=self._log, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + 20.0
        while "waiting for the autopilot" not in self.log:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"sitl did not start; log:\n{self.log}")
            time.sleep(0.02)

    @property
    def log(self) -> str:
        return self.log_path.read_text()

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout_s)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


class Answerer:
    """The autopilot's side of the simulator link, reduced to datagrams: a HEARTBEAT to
    start the clock, then each frame's datagram as it came and an answer to it."""

    def __init__(self, port: int):
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def close(self) -> None:
        self.sock.close()

    def _send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) & 0xFF

    def datagram(self, timeout_s: float) -> bytes | None:
        self.sock.settimeout(timeout_s)
        try:
            return self.sock.recv(65535)
        except socket.timeout:
            return None

    def connect(self) -> bytes:
        """Heartbeats until the first frame's datagram comes; returns it."""
        for _ in range(100):
            self._send(mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))
            data = self.datagram(0.1)
            if data is not None:
                return data
        raise AssertionError("the simulator never sent a frame")

    def answer(self, time_usec: int, rotors=(0.0, 0.0, 0.0, 0.0), armed: bool = False):
        self._send(mavlink.MAVLink_hil_actuator_controls_message(
            time_usec, [float(c) for c in rotors] + [0.0] * 12, ARMED_FLAG if armed else 0, 0))

    def answer_asking_timesync(self, time_usec: int) -> None:
        """An answer (disarmed) and a TIMESYNC request stamped with its frame, in one
        datagram (as the autopilot sends them)."""
        data = b""
        for msg in (mavlink.MAVLink_hil_actuator_controls_message(time_usec, [0.0] * 16, 0, 0),
                    mavlink.MAVLink_timesync_message(0, time_usec * 1000)):
            data += msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(data, self.addr)

    def fly(self, frames: int, rotors=(0.0, 0.0, 0.0, 0.0), armed: bool = False
            ) -> list[bytes]:
        """Connect, then answer `frames` frames; every datagram received, in order (the
        last frame's one unanswered)."""
        got = [self.connect()]
        for _ in range(frames):
            self.answer(_messages(got[-1])[-2].time_usec, rotors, armed)
            data = self.datagram(5.0)
            assert data is not None, "no frame after an answer"
            got.append(data)
        return got


@pytest.fixture
def sitl(tmp_path):
    started = []

    def start(*args):
        s = SitlProcess(tmp_path, *args)
        started.append(s)
        return s

    yield start
    for s in started:
        s.close()


@pytest.fixture
def answerer():
    made = []

    def make(port):
        a = Answerer(port)
        made.append(a)
        return a

    yield make
    for a in made:
        a.close()


# ------------------------------------------------------------------ in-process

def test_a_frame_is_its_messages_concatenated_sensor_part_then_truth():
    # GIVEN two simulators with the same seed, one packing its frames message by message
    # (datagrams() + truth_datagram()) and one as a single datagram (frame_datagram()),
    # flown with the same commands through a climb (rtk noise, battery)
    parts_sim, whole_sim = _flying_sim(), _flying_sim()
    seqs = []
    for k in range(300):
        parts = [*parts_sim.datagrams(), parts_sim.truth_datagram()]
        whole = whole_sim.frame_datagram()
        # THEN the one datagram is the same bytes as the messages end to end
        assert whole == b"".join(parts)
        # AND it holds, in order, HIL_GPS and BATTERY_STATUS on their frames (10 Hz:
        # every 25th), HIL_SENSOR, then the truth, all stamped with the frame's time
        msgs = _messages(whole)
        due = [GPS, BATTERY] if k % 25 == 0 else []
        assert [m.get_type() for m in msgs] == [*due, SENSOR, TRUTH]
        assert {m.time_usec for m in msgs if hasattr(m, "time_usec")} == {k * FRAME_US}
        seqs += [m.get_seq() for m in msgs]
        for sim in (parts_sim, whole_sim):
            sim.command([0.8, 0.8, 0.8, 0.8], ARMED_FLAG)
            sim.advance()
    # AND every message took the next sequence number (none packed twice, none skipped)
    assert seqs == [i % 256 for i in range(len(seqs))]


def test_the_autopilot_decoder_takes_the_frame_and_skips_the_truth():
    # GIVEN a frame datagram with GPS and battery (frame 0) and one without (frame 1)
    sim, twin = _flying_sim(), _flying_sim()
    by_parts = SimDecoder()
    for k in range(2):
        bundle = sim.frame_datagram()
        # WHEN the autopilot's decoder reads the datagram
        decoder = SimDecoder()
        frame = decoder.decode(bundle, received_ns=7)
        # THEN it gives the frame that closes at HIL_SENSOR, GPS and battery attached on
        # frame 0, nothing malformed (the truth is skipped by its header, not decoded)
        expected = None
        for part in twin.datagrams():
            expected = by_parts.decode(part, received_ns=7) or expected
        twin.truth_datagram()   # keeps the twin's sequence numbers in step
        assert frame == expected and frame.time_usec == k * FRAME_US
        assert (frame.gps is not None, frame.battery is not None) == (k == 0, k == 0)
        assert decoder.malformed == 0 and decoder.non_finite == 0
        for s in (sim, twin):
            s.advance()


def test_the_largest_frame_fits_a_datagram_that_is_never_fragmented():
    # GIVEN every message a frame can carry at its full MAVLink 2 size (10 header bytes,
    # the whole payload with extensions: no trailing zeros trimmed, 2 CRC bytes; the
    # simulator does not sign)
    largest = sum(10 + cls.unpacker.size + 2 for cls in FRAME_MESSAGES)
    # THEN even that frame stays under the MTU-safe size
    assert largest <= MTU_SAFE_BYTES, largest
    # AND the frames of a flight (rtk, battery: 2000 frames, 8 s) are no larger
    sim = _flying_sim()
    sizes = []
    for k in range(2000):
        sizes.append(len(sim.frame_datagram()))
        sim.command([0.8 if k < 400 else 0.7] * 4, ARMED_FLAG)
        sim.advance()
    assert max(sizes) <= largest


# ------------------------------------------------------------------ through the process

def test_each_lockstep_frame_comes_as_one_datagram_and_a_resend_repeats_its_bytes(
        sitl, answerer):
    # GIVEN a lockstep simulator (rtk noise: the GPS and battery frames carry data)
    sim = sitl("--sensors", "rtk")
    ap = answerer(sim.port)
    # WHEN 60 frames are answered (0.24 s simulated)
    got = ap.fly(60, rotors=[0.8] * 4, armed=True)
    # THEN each datagram is one whole frame, 4 ms after the one before: GPS and battery
    # (every 25th frame) before HIL_SENSOR, the truth last, sequence numbers running on
    for k, data in enumerate(got):
        msgs = _messages(data)
        due = [GPS, BATTERY] if k % 25 == 0 else []
        assert [m.get_type() for m in msgs] == [*due, SENSOR, TRUTH], k
        assert {m.time_usec for m in msgs if hasattr(m, "time_usec")} == {k * FRAME_US}
        assert len(data) <= MTU_SAFE_BYTES
    seqs = [m.get_seq() for data in got for m in _messages(data)]
    assert seqs == [(seqs[0] + i) % 256 for i in range(len(seqs))]
    # AND WHEN the last frame is left unanswered, it comes again byte for byte
    # (resent after 20 ms; 5 s allowed on a loaded machine)
    again = ap.datagram(5.0)
    assert again == got[-1]
    assert sim.stop() == 0


def test_each_real_time_frame_comes_as_one_datagram(sitl, answerer):
    # GIVEN a simulator in real time (x2: a frame every 2 ms of wall time)
    sim = sitl("--speed", "2")
    ap = answerer(sim.port)
    # WHEN the autopilot takes 40 datagrams, answering each
    got = [ap.connect()]
    while len(got) < 40:
        msgs = _messages(got[-1])
        ap.answer(msgs[-2].time_usec)
        data = ap.datagram(5.0)
        assert data is not None
        got.append(data)
    # THEN each is one whole frame, and the frames follow each other 4 ms (simulated)
    # apart: none split over two datagrams, none sent twice
    times = []
    for data in got:
        msgs = _messages(data)
        assert [m.get_type() for m in msgs][-2:] == [SENSOR, TRUTH]
        assert [m.get_type() for m in msgs].count(SENSOR) == 1
        times.append(msgs[-2].time_usec)
    assert times == [FRAME_US * k for k in range(40)]
    assert sim.stop() == 0


def _timesync_answers(data: bytes) -> list:
    return [m for m in _messages(data) if m.get_type() == "TIMESYNC"]


def test_a_timesync_request_is_answered_with_the_time_its_command_applies_from(
        sitl, answerer):
    # GIVEN a lockstep simulator, answered frame by frame
    sim = sitl()
    ap = answerer(sim.port)
    got = ap.fly(5)
    t_us = _messages(got[-1])[-2].time_usec
    # WHEN an answer asks TIMESYNC (tc1 = 0, ts1 = its frame's time [ns])
    ap.answer_asking_timesync(t_us)
    data = ap.datagram(5.0)
    # THEN the next frame opens with the answer: tc1 the simulated time the command is
    # applied from [ns], ts1 echoed; in lockstep that is the answered frame: no delay
    (reply,) = _timesync_answers(data)
    assert _messages(data)[0].get_type() == "TIMESYNC"
    assert (reply.tc1, reply.ts1) == (t_us * 1000, t_us * 1000)
    assert _messages(data)[-2].time_usec == t_us + FRAME_US
    assert sim.stop() == 0


def test_in_real_time_the_timesync_answer_is_the_links_round_trip(sitl, answerer):
    # GIVEN a real-time simulator whose link holds each datagram 10 ms each way
    sim = sitl("--speed", "1", "--link-delay-ms", "10")
    ap = answerer(sim.port)
    delays_ms = []
    data = ap.connect()
    deadline = time.monotonic() + 20.0
    while len(delays_ms) < 20 and time.monotonic() < deadline:
        # WHEN each frame is answered at once, asking TIMESYNC
        ap.answer_asking_timesync(_messages(data)[-2].time_usec)
        delays_ms += [(m.tc1 - m.ts1) * 1e-6 for m in _timesync_answers(data)]
        data = ap.datagram(5.0)
        assert data is not None
    assert sim.stop() == 0
    # THEN each measured delay is the 20 ms round trip, waited to the frame on which the
    # simulator next takes commands in, whole frames: typically 20 or 24 ms (one 4 ms
    # frame more); a loaded machine makes some answers later (40 ms allowed: 2x). One
    # frame less, 16 ms, is a race of the loop (sitl.server._realtime): frame k goes
    # out at its wall time plus c (sensing, encoding), so the answer is due at that
    # + 20 ms; commands are taken in after each sleep, at frame k+5's wall time plus
    # the sleep's overshoot o, for the step out of frame k+4. When o > c the answer is
    # taken in there, at frame k+4's sim time: 16 ms (measured with no clock slip,
    # 2026-12-18). A round trip across a slipped clock (it stands still, never bursts)
    # measures that much shorter again.
    slipped = re.search(r"clock slips \d+ \(([0-9.]+) s\)", sim.log)
    assert slipped, sim.log[-1000:]
    shortest = 16.0 - 4.0 * math.ceil(float(slipped.group(1)) * 1e3 / 4.0 - 1e-9)
    assert len(delays_ms) == 20
    assert all(shortest <= d <= 40.0 and d % 4.0 == 0.0 for d in delays_ms), \
        (delays_ms, slipped.group(0))
    assert sorted(delays_ms)[10] <= 24.0, delays_ms


def test_a_stalled_real_time_simulator_slips_its_clock_rather_than_bursting(sitl, answerer):
    # GIVEN a real-time simulator (x1) answered frame by frame
    sim = sitl("--speed", "1")
    ap = answerer(sim.port)
    data = ap.connect()
    for _ in range(25):
        ap.answer(_messages(data)[-2].time_usec)
        data = ap.datagram(5.0)
    # WHEN its process is stopped for 0.2 s (a busy machine), then runs on for 0.3 s
    t_before, wall_before = _messages(data)[-2].time_usec, time.monotonic()
    sim.proc.send_signal(signal.SIGSTOP)
    time.sleep(0.2)
    sim.proc.send_signal(signal.SIGCONT)
    while time.monotonic() - wall_before < 0.5:
        got = ap.datagram(1.0)
        assert got is not None
        t_after = _messages(got)[-2].time_usec
        ap.answer(t_after)
    elapsed_s = time.monotonic() - wall_before
    # THEN the simulated clock stood still while it was stopped: it moved on by the
    # wall time less the stop (~0.3 s), not by all of it (the 0.2 s missed run as a
    # burst of 50 frames that no autopilot could have answered)
    moved_s = (t_after - t_before) * 1e-6
    assert moved_s <= elapsed_s - 0.15, (moved_s, elapsed_s)
    # AND the slip is said and counted
    assert sim.stop() == 0
    assert "the simulated clock slips" in sim.log
    line = next(l for l in sim.log.splitlines() if "exit (" in l)
    assert int(line.split("clock slips ")[1].split(" ")[0]) >= 1


def test_a_second_sender_never_steers_the_simulator_while_its_autopilot_lives(
        sitl, answerer):
    # GIVEN a lockstep simulator flying with its autopilot (answers armed, rotors up)
    sim = sitl()
    ours, stray = answerer(sim.port), answerer(sim.port)
    got = ours.fly(10, rotors=[0.8] * 4, armed=True)
    t_us = _messages(got[-1])[-2].time_usec
    # WHEN another process sends a valid answer for the current frame (rotors off) and a
    # HEARTBEAT, while ours is alive
    stray.answer(t_us, rotors=[0.0] * 4, armed=False)
    stray._send(mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))
    # THEN nothing goes to it, and the frame still waits for our answer (resent to us)
    assert stray.datagram(0.3) is None
    assert _messages(ours.datagram(5.0))[-2].time_usec == t_us
    ours.answer(t_us, rotors=[0.8] * 4, armed=True)
    times = []
    while not times or times[-1] == t_us:   # the resends queued meanwhile, then the next
        times.append(_messages(ours.datagram(5.0))[-2].time_usec)
    assert times[-1] == t_us + FRAME_US
    # AND WHEN ours falls silent for longer than PEER_SILENCE_S (1.5 s), a HEARTBEAT
    # from the other takes the link over (a restarted autopilot)
    time.sleep(1.6)
    stray.connect()
    assert sim.stop() == 0
    log = sim.log
    assert "autopilot now at" in log and "foreign 2" in log, log


def test_the_autopilot_takes_frames_from_its_simulator_only():
    from autopilot.links.sim_link import SimLink
    # GIVEN the autopilot's simulator link to a "simulator" socket, and a stray socket
    simulator = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    simulator.bind(("127.0.0.1", 0))
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    link = SimLink(f"udp:127.0.0.1:{simulator.getsockname()[1]}", 1)
    try:
        link.send_heartbeat()                      # the simulator learns our address
        _, ours = simulator.recvfrom(2048)
        frame = _flying_sim().frame_datagram()
        # WHEN both send a valid frame
        stray.sendto(frame, ours)
        simulator.sendto(frame, ours)
        got = []
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            got = link.receive(0.1)
        # THEN only the simulator's is decoded; the other is counted
        assert len(got) == 1 and link.foreign == 1
    finally:
        link.close()
        simulator.close()
        stray.close()
