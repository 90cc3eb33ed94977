# test_sitl_server.py - python -m sitl over UDP against a fake autopilot: frames, lockstep, signs
"""End-to-end tests of the simulator process.

Each test starts its own ``python -m sitl`` on a free port (the undocumented ``--port``,
so that parallel test runs never share one) and talks to it with a fake autopilot built
on pymavlink's ``common`` dialect over a plain UDP socket on 127.0.0.1.
"""
from __future__ import annotations

import collections
import math
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.vehicle.frames import quat_to_euler
from sitl.sensors import isa_pressure_pa
from sitl.truth import HEADER, read_truth

ROOT = Path(__file__).resolve().parent.parent
HOME = (47.397742, 8.545594, 488.0)
G = 9.8
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


# ---------------------------------------------------------------- helpers

def _free_port() -> int:
    """A UDP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sim:
    """A ``python -m sitl`` child process with its stderr in a file."""

    def __init__(self, tmp_path: Path, *args: str, truth: str | None = "truth.csv"):
        self.port = _free_port()
        self.truth = tmp_path / truth if truth else None
        self.stderr_path = tmp_path / f"sitl-{self.port}.log"
        cmd = [sys.executable, "-m", "sitl", "--port", str(self.port), *args]
        if self.truth:
            cmd += ["--truth", str(self.truth)]
        self._stderr = open(self.stderr_path, "w")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stderr=self._stderr, stdout=subprocess.DEVNULL)

    @property
    def log(self) -> str:
        return self.stderr_path.read_text()

    def wait_for_log(self, text: str, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.log:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"sitl never logged {text!r}; log:\n{self.log}")
            time.sleep(0.02)

    def stop(self, sig=signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        code = self.proc.wait(timeout)
        self._stderr.close()
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._stderr.close()


@pytest.fixture
def sim_factory(tmp_path):
    sims = []

    def make(*args, **kw):
        s = Sim(tmp_path, *args, **kw)
        sims.append(s)
        s.wait_for_log("waiting for the autopilot")
        return s

    yield make
    for s in sims:
        s.kill()


@dataclass
class Frame:
    """One sensor frame as the autopilot sees it."""

    time_usec: int
    sensor: object
    state: object
    gps: object | None
    order: list[str] = field(default_factory=list)
    battery: object | None = None

    @property
    def euler_frd(self):
        return quat_to_euler(tuple(self.state.attitude_quaternion))


class FakeAutopilot:
    """The autopilot's side of the simulator link, as small as a test needs."""

    def __init__(self, port: int):
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink.MAVLink(None)
        self._queued = collections.deque()   # the rest of the last datagram's messages
        self.last_time = None
        self.last_answer = None
        self.answered_s = None

    def close(self):
        self.sock.close()

    def send(self, msg):
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) & 0xFF

    def heartbeat(self):
        self.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))

    def recv(self, timeout: float):
        """The next message, or None after `timeout` seconds. A datagram holds a whole
        frame (its messages concatenated): they come out one by one, in order."""
        if self._queued:
            return self._queued.popleft()
        self.sock.settimeout(timeout)
        try:
            data, _ = self.sock.recvfrom(2048)
        except socket.timeout:
            return None
        self._queued.extend(self.rx.parse_buffer(data) or ())
        return self._queued.popleft() if self._queued else None

    def frame(self, timeout: float = 5.0, new_only: bool = True) -> Frame:
        """The next frame (GPS?, BATTERY?, SENSOR, then its STATE). A resent frame already
        answered is answered again with the last command and skipped, as the real
        autopilot does."""
        gps = state = battery = None
        order = []
        deadline = time.monotonic() + timeout
        while True:
            msg = self.recv(max(deadline - time.monotonic(), 0.001))
            if msg is None:
                raise AssertionError("no frame from the simulator")
            name = msg.get_type()
            order.append(name)
            if name == "HIL_GPS":
                gps = msg
            elif name == "BATTERY_STATUS":
                battery = msg
            elif name == "HIL_STATE_QUATERNION":
                order.pop()  # the truth of a frame already returned or skipped
            elif name == "HIL_SENSOR":
                if new_only and msg.time_usec == self.last_time and self.last_answer:
                    self.send(self.last_answer)
                    gps = battery = None
                    order = []
                    continue
                self.last_time = msg.time_usec
                # The frame's ground truth follows its HIL_SENSOR (off the critical path).
                state = self.recv(max(deadline - time.monotonic(), 0.001))
                assert state is not None and state.get_type() == "HIL_STATE_QUATERNION"
                order.append("HIL_STATE_QUATERNION")
                return Frame(msg.time_usec, msg, state, gps, order, battery)

    def connect(self) -> Frame:
        """Heartbeat until the first frame comes (the simulator may still be starting)."""
        for _ in range(100):
            self.heartbeat()
            msg = self.recv(0.1)
            if msg is not None:
                assert msg.get_type() == "HIL_GPS", "frame 0 starts with HIL_GPS"
                self.last_time = None
                rest = self.frame()
                rest.gps = msg
                rest.order.insert(0, "HIL_GPS")
                return rest
        raise AssertionError("simulator never sent a frame")

    def answer(self, time_usec: int, rotors, armed: bool = True):
        self.last_answer = mavlink.MAVLink_hil_actuator_controls_message(
            time_usec, [float(c) for c in rotors] + [0.0] * 12, ARMED if armed else 0, 0)
        self.answered_s = time.monotonic()   # wall time, just before the send
        self.send(self.last_answer)

    def fly(self, first: Frame, policy, frames: int) -> list[Frame]:
        """Answer `frames` frames with ``policy(frame) -> (rotors, armed)``; returns every
        frame seen, `first` included (the last one is left unanswered)."""
        seen = [first]
        for _ in range(frames):
            rotors, armed = policy(seen[-1])
            self.answer(seen[-1].time_usec, rotors, armed)
            seen.append(self.frame())
        return seen


@pytest.fixture
def autopilot_factory():
    aps = []

    def make(port):
        ap = FakeAutopilot(port)
        aps.append(ap)
        return ap

    yield make
    for ap in aps:
        ap.close()


def _hold(rotors, armed=True):
    return lambda frame: (rotors, armed)


RESEND_S = 0.020   # sitl/server.py RESEND_TIMEOUT_S: a link timeout, on the wall clock


def _resend_count_bounds(window_s: float) -> tuple[float, float]:
    """How many repeats of one frame `window_s` of wall time may bring: one every 20 ms,
    widened 2x each way (every 10..40 ms) because both processes share 2 loaded cores: a
    starved simulator resends late, a stalled test reads a burst. Never resending, or
    resending on every poll, still fails."""
    return window_s / (2 * RESEND_S) - 1, window_s / (RESEND_S / 2) + 1


def _counter(log: str, name: str) -> int:
    line = [l for l in log.splitlines() if "exit (" in l]
    assert line, f"no exit line in:\n{log}"
    tail = line[-1].split(name + " ", 1)[1]
    return int(tail.split(",")[0].split(";")[0])


# ---------------------------------------------------------------- (a) at rest

def test_at_rest_on_the_ground_the_sensors_read_gravity_and_home(sim_factory, autopilot_factory):
    # GIVEN a fresh simulator and an autopilot that keeps the vehicle disarmed
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN the first frames come
    frames = ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 30)
    first, later = frames[0], frames[1]
    # THEN frames go GPS?, BATTERY?, SENSOR, STATE every 4 ms of simulated time from 0
    assert first.order == ["HIL_GPS", "BATTERY_STATUS", "HIL_SENSOR", "HIL_STATE_QUATERNION"]
    assert later.order == ["HIL_SENSOR", "HIL_STATE_QUATERNION"]
    assert [f.time_usec for f in frames[:4]] == [0, 4000, 8000, 12000]
    assert frames[25].gps is not None and frames[25].gps.time_usec == 100_000
    # AND BATTERY_STATUS comes at 10 Hz, in frames 0, 25, 50...
    assert [k for k, f in enumerate(frames) if f.battery is not None] == [0, 25]
    assert all(f.state.time_usec == f.time_usec for f in frames)
    # AND HIL_SENSOR reads -g on z (FRD), nothing on x/y, no rotation, and ISA pressure
    s = first.sensor
    assert s.zacc == pytest.approx(-G, abs=1e-5)
    assert (s.xacc, s.yacc, s.xgyro, s.ygyro, s.zgyro) == (0.0,) * 5
    assert s.pressure_alt == pytest.approx(HOME[2], abs=1e-3)
    assert s.abs_pressure == pytest.approx(isa_pressure_pa(HOME[2]) / 100.0, abs=1e-3)
    assert s.abs_pressure == pytest.approx(955.98, abs=0.02)
    assert s.fields_updated == 0x3F | 0x1C0 | 0x1A00
    assert later.sensor.fields_updated == 0x3F
    # AND the magnetometer sees north (body -y when facing east) and down, in gauss
    assert s.ymag < -0.2 and s.zmag > 0.4 and 0.0 < s.xmag < 0.02
    # AND HIL_GPS reports home, still, a 3D fix
    g = first.gps
    assert (g.lat, g.lon, g.alt) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7), 488_000)
    assert (g.vn, g.ve, g.vd, g.vel, g.cog) == (0, 0, 0, 0, 65535)
    assert (g.fix_type, g.satellites_visible, g.eph, g.epv) == (3, 10, 1, 1)
    # AND the true state faces East (NED yaw +90 deg), level, at home
    roll, pitch, yaw = first.euler_frd
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert math.degrees(yaw) == pytest.approx(90.0)
    # (milli-g of standard gravity: 9.8 / 9.80665 = 999.3 mG)
    assert first.state.zacc == -999 and (first.state.lat, first.state.alt) == (g.lat, 488_000)
    # AND the battery (vehicle.toml: 3S, full, 0.05 ohm, 0.5 A avionics) reads a full
    # pack under the avionics alone: 3 x 4.2 - 0.5 x 0.05 = 12.575 V, 0.5 A
    b = first.battery
    assert (b.id, b.battery_function, b.type) == (
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO)
    assert b.temperature == 32767 and b.voltages == [12575] + [65535] * 9
    assert (b.current_battery, b.current_consumed, b.energy_consumed, b.battery_remaining) == (
        50, 0, 0, 100)


# ---------------------------------------------------------------- (b) signs in flight

BASE = 0.8  # thrust 4 cT (0.8 * 877)^2 = 5.87 N against a weight of 4.59 N


def _manoeuvre(ap, first, rotors, frames=25):
    """Take off for 0.4 s, apply `rotors` for 0.1 s, then equal rotors for 0.2 s."""
    seen = ap.fly(first, _hold([BASE] * 4), 100)
    seen += ap.fly(seen.pop(), _hold(rotors), frames)[1:]
    seen += ap.fly(seen.pop(), _hold([BASE] * 4), 50)[1:]
    return seen


def test_full_throttle_climbs(sim_factory, autopilot_factory):
    # GIVEN the vehicle on the ground
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN all four rotors are commanded to 0.9 for 1 s
    frames = ap.fly(ap.connect(), _hold([0.9] * 4), 250)
    end = frames[-1]
    gps = [f.gps for f in frames if f.gps is not None][-1]
    # THEN GPS altitude and baro altitude rise, the GPS and the true state say vd < 0 (up),
    # and the accelerometer reads more than g (thrust 7.43 N / 0.468 kg = 15.9 m/s^2)
    assert gps.alt > HOME[2] * 1000 + 1000  # a = 6.1 m/s^2: > 2 m after 1 s
    assert end.sensor.pressure_alt > HOME[2] + 2.0
    assert end.sensor.abs_pressure < frames[0].sensor.abs_pressure - 0.2
    assert gps.vd < -300 and end.state.vz < -300
    assert end.sensor.zacc == pytest.approx(-4 * 2.98e-6 * (0.9 * 877) ** 2 / 0.468, rel=1e-3)
    assert gps.vn == 0 and gps.ve == 0
    # AND the battery carries the rotors: P = 4 cQ w^3 = 223.1 W mechanical, 318.8 W
    # electrical at 70 %; with E = 12.6 V (about 0.3 % used), R = 0.05 ohm, 0.5 A of
    # avionics, I = P_e / (E - I R) + 0.5 solves to 28.8 A and the pack sags to 11.16 V
    battery = [f.battery for f in frames if f.battery is not None][-1]
    w = 0.9 * 877
    p_e = 4 * 1.14e-7 * w ** 3 / 0.7
    e, r, ia = 12.6, 0.05, 0.5
    i = ((e + r * ia) - math.sqrt((e + r * ia) ** 2 - 4 * r * (ia * e + p_e))) / (2 * r)
    assert battery.current_battery / 100 == pytest.approx(i, rel=0.01)
    assert battery.voltages[0] / 1000 == pytest.approx(e - i * r, rel=0.01)
    assert 0 < battery.current_consumed < 10 and battery.battery_remaining == 100


def test_rotor_1_faster_than_3_pitches_the_nose_up_and_flies_west(sim_factory, autopilot_factory):
    # GIVEN the vehicle in the air, facing East
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN rotor 1 (front) runs faster than rotor 3 (back) for 0.1 s
    frames = _manoeuvre(ap, ap.connect(), [BASE + 0.02, BASE, BASE - 0.02, BASE])
    end = frames[-1]
    # THEN MAVLink pitch (FRD) is positive, and the thrust tilted back drives it West
    _, pitch, _ = end.euler_frd
    assert pitch > 0.05
    assert end.state.vy < -10  # NED vy = East [cm/s]
    gps = [f.gps for f in frames if f.gps is not None][-1]
    assert gps.ve < -5 and abs(gps.vn) <= 1


def test_rotor_3_faster_than_1_pitches_the_nose_down_and_flies_east(sim_factory, autopilot_factory):
    # GIVEN the vehicle in the air, facing East
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN rotor 3 (back) runs faster than rotor 1 (front)
    frames = _manoeuvre(ap, ap.connect(), [BASE - 0.02, BASE, BASE + 0.02, BASE])
    end = frames[-1]
    # THEN pitch is negative (nose down) and the vehicle accelerates East: ve rises
    _, pitch, _ = end.euler_frd
    assert pitch < -0.05
    gps = [f.gps for f in frames if f.gps is not None][-1]
    assert end.state.vy > 10 and gps.ve > 5 and abs(gps.vn) <= 1


@pytest.mark.parametrize("rotors, roll_sign, vn_sign", [
    # Rotor 2 (left) faster: left side up, right side down = positive roll; facing East
    # the thrust tilts to the right, i.e. South: vn falls.
    ([BASE, BASE + 0.02, BASE, BASE - 0.02], 1, -1),
    # Rotor 4 (right) faster: negative roll, thrust tilts left = North: vn rises.
    ([BASE, BASE - 0.02, BASE, BASE + 0.02], -1, 1),
])
def test_roll_moves_the_vehicle_north_or_south(sim_factory, autopilot_factory, rotors, roll_sign,
                                               vn_sign):
    # GIVEN the vehicle in the air, facing East
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN rotors 2 and 4 differ for 0.1 s
    frames = _manoeuvre(ap, ap.connect(), rotors)
    end = frames[-1]
    # THEN the MAVLink roll has the expected sign and vn follows
    roll, _, _ = end.euler_frd
    assert roll * roll_sign > 0.05
    gps = [f.gps for f in frames if f.gps is not None][-1]
    assert gps.vn * vn_sign > 5 and end.state.vx * vn_sign > 10 and abs(gps.ve) <= 1


# ---------------------------------------------------------------- (c) lockstep

def test_the_clock_waits_for_the_first_heartbeat(sim_factory, autopilot_factory):
    # GIVEN a started simulator
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN an actuator command (not a HEARTBEAT) is sent
    ap.answer(0, [1.0] * 4)
    # THEN no frame comes
    assert ap.recv(0.3) is None
    # AND WHEN the HEARTBEAT comes, frame 0 at time 0 does, and the log says so
    first = ap.connect()
    assert first.time_usec == 0
    assert "autopilot connected" in sim.log


def test_unanswered_frame_is_resent_and_a_stale_answer_dropped(sim_factory, autopilot_factory):
    # GIVEN a connected simulator, a few frames answered
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    frames = ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 5)
    current = frames[-1].time_usec
    # WHEN the current frame is not answered for 0.4 s (wall)
    resent = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.4:
        msg = ap.recv(0.05)
        if msg is not None and msg.get_type() == "HIL_SENSOR":
            resent.append(msg.time_usec)
    # THEN the same frame comes again with the same time_usec (no step), every ~20 ms:
    # ~19 times, 9..41 allowed (_resend_count_bounds). (Gaps between single receipts
    # are not checked: a stalled test reads two resends back to back.)
    assert set(resent) == {current}
    low, high = _resend_count_bounds(0.4)
    assert low <= len(resent) <= high, len(resent)
    # AND WHEN an answer for an old frame comes, the sim still does not step
    ap.answer(current - 4000, [0.0] * 4, armed=False)
    msg = None
    while msg is None or msg.get_type() != "HIL_SENSOR":
        msg = ap.recv(1.0)
    assert msg.time_usec == current
    # AND WHEN the right answer comes, the next frame follows
    ap.last_time = current
    ap.answer(current, [0.0] * 4, armed=False)
    assert ap.frame().time_usec == current + 4000
    # AND the exit log counts the resends and the one stale answer
    assert sim.stop() == 0
    assert _counter(sim.log, "resends") >= len(resent)
    assert _counter(sim.log, "stale answers dropped") == 1


def test_sigterm_flushes_the_truth_file_and_exits_cleanly(sim_factory, autopilot_factory):
    # GIVEN a simulator that has served 100 frames
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 100)
    # WHEN it gets SIGTERM
    code = sim.stop(signal.SIGTERM)
    # THEN it exits 0, says why with its counters, and the truth file has one row per frame
    assert code == 0
    assert "exit (SIGTERM): 101 frames" in sim.log
    # (and the battery at the last frame: 0.5 A of avionics for 0.4 s, 0.06 mAh)
    assert re.search(r"; battery 12\.5[78] V at 0\.50 A, 0\.1 mAh used, 100\.0 % left$",
                     [l for l in sim.log.splitlines() if "exit (" in l][-1])
    truth = read_truth(sim.truth)
    assert len(truth["time_s"]) == 101
    assert truth["time_s"][-1] == pytest.approx(0.4)
    assert sim.truth.read_text().startswith(HEADER)


def test_sigint_exits_cleanly_too(sim_factory, autopilot_factory):
    # GIVEN a connected simulator
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 3)
    # WHEN it gets SIGINT (Ctrl-C)
    # THEN it exits 0 with its exit line and the truth rows
    assert sim.stop(signal.SIGINT) == 0
    assert "exit (SIGINT): 4 frames" in sim.log
    assert len(read_truth(sim.truth)["time_s"]) == 4


def test_exits_by_itself_when_the_autopilot_falls_silent(sim_factory, autopilot_factory):
    # GIVEN a simulator with a short idle limit and a few frames served
    sim = sim_factory("--idle-exit", "0.5")
    ap = autopilot_factory(sim.port)
    ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 10)
    # WHEN the autopilot goes silent
    # THEN the simulator exits 0 on its own within a few seconds and says why
    assert sim.proc.wait(timeout=5.0) == 0
    assert "autopilot silent for 0.5 s (wall): exiting" in sim.log
    assert len(read_truth(sim.truth)["time_s"]) == 11


# ---------------------------------------------------------------- (d) determinism

def _closed_loop(frame):
    """A crude altitude hold on the baro and a rate damper on the gyro: the commands
    depend on the sensor noise, so the noise reaches the true state."""
    s = frame.sensor
    climb = 0.74 + 0.02 * (HOME[2] + 1.0 - s.pressure_alt)
    damp = 0.01 * s.ygyro
    return [climb - damp, climb, climb + damp, climb], True


def _flight(sim_factory, autopilot_factory, tmp_name, *args):
    sim = sim_factory(*args, truth=tmp_name)
    ap = autopilot_factory(sim.port)
    ap.fly(ap.connect(), _closed_loop, 500)
    assert sim.stop() == 0
    return sim.truth.read_bytes()


def test_same_seed_same_truth_byte_for_byte(sim_factory, autopilot_factory):
    # GIVEN two lockstep runs with the noisy profile, the same seed and the same autopilot
    a = _flight(sim_factory, autopilot_factory, "a.csv", "--sensors", "gps", "--seed", "3")
    b = _flight(sim_factory, autopilot_factory, "b.csv", "--sensors", "gps", "--seed", "3")
    # WHEN their truth files are compared
    # THEN they are identical, byte for byte, and the vehicle did fly
    assert a == b
    assert a.count(b"\n") == 502
    up = float(a.splitlines()[-1].split(b",")[3])
    assert up > 0.3


def test_another_seed_gives_another_flight(sim_factory, autopilot_factory):
    # GIVEN two lockstep runs with the noisy profile and different seeds
    a = _flight(sim_factory, autopilot_factory, "a.csv", "--sensors", "gps", "--seed", "3")
    b = _flight(sim_factory, autopilot_factory, "b.csv", "--sensors", "gps", "--seed", "4")
    # THEN the truth differs (same length, different state)
    assert a != b and a.count(b"\n") == b.count(b"\n")


# ---------------------------------------------------------------- (e) disarmed, bad commands

def test_disarmed_commands_keep_the_rotors_stopped(sim_factory, autopilot_factory):
    # GIVEN the vehicle on the ground
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN full controls come with the armed bit clear, then the same controls armed
    frames = ap.fly(ap.connect(), _hold([1.0] * 4, armed=False), 50)
    frames += ap.fly(frames.pop(), _hold([1.0] * 4, armed=True), 10)[1:]
    assert sim.stop() == 0
    truth = read_truth(sim.truth)
    # THEN while disarmed the rotors never turn and the vehicle stays put; armed, they spin up
    disarmed = slice(0, 51)
    for i in range(1, 5):
        assert max(truth[f"omega{i}_rad_s"][disarmed]) == 0.0
        assert truth[f"omega{i}_rad_s"][-1] > 300.0
    assert max(truth["up_m"][disarmed]) == 0.0 and max(truth["armed"][disarmed]) == 0.0
    assert truth["armed"][-1] == 1.0
    assert frames[50].sensor.zacc == pytest.approx(-G, abs=1e-5)
    # AND disarmed (full controls or not), the battery carries the avionics alone: 0.5 A
    assert [f.battery.current_battery for f in frames[:50] if f.battery is not None] == [50, 50]
    exit_line = [l for l in sim.log.splitlines() if "exit (" in l][-1]
    assert "; battery " in exit_line and "mAh used" in exit_line


def test_nan_and_out_of_range_controls_are_made_safe_and_counted(sim_factory, autopilot_factory):
    # GIVEN the vehicle on the ground
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN rotor 1 gets NaN, rotor 2 gets 1.5, rotor 3 gets -0.5 and rotor 4 gets 0.5, 40 times
    ap.fly(ap.connect(), _hold([math.nan, 1.5, -0.5, 0.5]), 40)
    assert sim.stop() == 0
    truth = read_truth(sim.truth)
    # THEN NaN and -0.5 stop their rotors, 1.5 is clamped to the top speed, 0.5 is half,
    # and the exit log counts 40 NaN commands. After 40 frames (0.16 s = 8 tau of the 20 ms
    # lag, from rest) a rotor is at 1 - e^-8 of its command: 1.5 clamped to 877 rad/s
    # gives 876.706 (unclamped, 1315.5 rad/s, it would be 1315.06), 0.5 gives 438.353.
    lag = 1.0 - math.exp(-0.16 / 0.02)
    assert truth["time_s"][-1] == pytest.approx(0.16)
    assert max(truth["omega1_rad_s"]) == 0.0 and max(truth["omega3_rad_s"]) == 0.0
    assert truth["omega2_rad_s"][-1] == pytest.approx(877.0 * lag, rel=1e-9)
    assert truth["omega4_rad_s"][-1] == pytest.approx(0.5 * 877.0 * lag, rel=1e-9)
    assert _counter(sim.log, "NaN commands") == 40


# ---------------------------------------------------------------- real time

def _pump(ap, seconds, command=None):
    """Read frames for `seconds` of wall time, answering each with `command` if given."""
    end = time.monotonic() + seconds
    return _pump_until(ap, lambda _: time.monotonic() >= end, command, seconds + 10.0)


def _pump_until(ap, done, command=None, timeout_s: float = 10.0, what: str = ""):
    """Read frames (answering each with `command` if given) until ``done(frames)``, the
    time_usec read so far; returns them."""
    frames = []
    deadline = time.monotonic() + timeout_s
    while not done(frames):
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s:g} s (wall): {what}")
        msg = ap.recv(0.05)
        if msg is not None and msg.get_type() == "HIL_SENSOR":
            frames.append(msg.time_usec)
            if command is not None:
                ap.answer(msg.time_usec, command)
    return frames


def _pump_sim(ap, after_usec: int, sim_s: float, command=None):
    """Read frames (answering each with `command` if given) until `sim_s` of simulated
    time has passed since frame `after_usec`; their time_usec."""
    end = after_usec + round(sim_s * 1e6)
    return _pump_until(ap, lambda f: bool(f) and f[-1] >= end, command,
                       timeout_s=10.0 + 20 * sim_s, what=f"{sim_s:g} s of simulated time")


# Below 1x so that a factor of 2 either side (the slack a loaded 2-core machine needs)
# still tells pacing from a simulator that ignores --speed (1x) and from one that runs
# unpaced: `--speed 1000` (unpaced in effect) made 2.7x, and `--speed 5` only 3.0x, when
# measured with this file's FakeAutopilot answering for 1 s while other test runs loaded
# the machine (so 5x could not be tested there); 0.4x measured 0.39-0.40x.
SLOW = 0.4


def test_real_time_mode_paces_frames_and_cuts_motors_without_commands(sim_factory,
                                                                      autopilot_factory):
    # GIVEN a simulator at 0.4x real time
    sim = sim_factory("--speed", str(SLOW))
    ap = autopilot_factory(sim.port)
    ap.connect()
    # WHEN the autopilot commands the rotors to 0.5 for 0.6 s of wall time
    t0 = time.monotonic()
    times = _pump(ap, 0.6, [0.5] * 4)
    wall = time.monotonic() - t0
    # THEN about 0.4 x 0.6 s = 0.24 s of simulated time went by: paced to the wall clock
    # (the point of the mode, so measured on it), within 2x either way
    sim_s = (times[-1] - times[0]) / 1e6
    assert SLOW / 2 * wall <= sim_s <= 2 * SLOW * wall, (sim_s, wall)
    # AND WHEN the commands stop, the simulator keeps running and cuts the motors 0.5 s
    # (wall) after the last command, and says so: never sooner (timed from just before
    # our last send), and within 2 s (4x)
    last_command_s = ap.answered_s
    quiet = _pump_until(ap, lambda f: "motors cut" in sim.log, timeout_s=2.0,
                        what="the motor cut")
    assert time.monotonic() - last_command_s >= 0.5
    # (the rotors run down: 0.2 s of simulated time is 10 tau)
    quiet += _pump_sim(ap, quiet[-1] if quiet else times[-1], 0.2)
    assert quiet[-1] > times[-1]
    # AND WHEN commands return, it says so (and they drive the rotors for 0.2 s simulated)
    resumed = _pump_until(ap, lambda f: "actuator commands resumed" in sim.log, [0.5] * 4,
                          what="commands resumed")
    _pump_sim(ap, resumed[-1] if resumed else quiet[-1], 0.2, [0.5] * 4)
    assert sim.stop() == 0
    truth = read_truth(sim.truth)
    # the rotors ran at 0.5 x 877 before the cut, stopped after it, and spun up again
    omega = truth["omega1_rad_s"]
    assert max(omega) == pytest.approx(0.5 * 877.0, rel=1e-3)
    armed = list(truth["armed"])
    cut = armed.index(0.0, armed.index(1.0))          # the first disarmed row after arming
    assert min(omega[cut:]) < 1.0
    assert omega[-1] == pytest.approx(0.5 * 877.0, rel=1e-3)
    assert _counter(sim.log, "motor cuts") == 1


def test_real_time_mode_holds_the_last_command(sim_factory, autopilot_factory):
    # GIVEN a real-time simulator whose autopilot commanded the rotors for 0.2 s
    # (simulated: 10 tau of the motor lag)
    sim = sim_factory("--speed", "1")
    ap = autopilot_factory(sim.port)
    first = ap.connect()
    commanded = _pump_sim(ap, first.time_usec, 0.2, [0.5] * 4)
    # WHEN no command comes for 0.15 s of simulated time (at 1x 0.15 s of wall time: a
    # third of the 0.5 s cut, so that this test may lag 0.35 s before the stop)
    _pump_sim(ap, commanded[-1], 0.15)
    assert sim.stop() == 0
    # THEN the rotors held their speed to the end and no cut was logged
    truth = read_truth(sim.truth)
    assert truth["time_s"][-1] >= commanded[-1] / 1e6 + 0.15 - 1e-9
    assert truth["omega1_rad_s"][-1] == pytest.approx(0.5 * 877.0, rel=1e-3)
    assert "motors cut" not in sim.log


# ---------------------------------------------------------------- command line

def test_bad_profile_and_busy_port_fail_with_a_message(sim_factory, tmp_path):
    # GIVEN a simulator bound to a port
    sim = sim_factory()
    # WHEN another starts on the same instance, and another with an unknown profile
    busy = subprocess.run([sys.executable, "-m", "sitl", "--port", str(sim.port)],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    bad = subprocess.run([sys.executable, "-m", "sitl", "--port", str(_free_port()),
                          "--sensors", "lidar"], cwd=ROOT, capture_output=True, text=True,
                         timeout=30)
    # THEN they exit non-zero and say why
    assert busy.returncode == 1 and f"cannot bind udp 127.0.0.1:{sim.port}" in busy.stderr
    assert bad.returncode == 2 and "no sensor profile 'lidar'" in bad.stderr


def test_start_line_names_port_mode_sensors_and_seed(sim_factory):
    # GIVEN a simulator started with options
    sim = sim_factory("--sensors", "rtk", "--seed", "12", "--speed", "2")
    # THEN its first log line says port, mode, sensors and seed
    first = sim.log.splitlines()[0]
    assert f"udp 127.0.0.1:{sim.port}" in first
    assert "real time x2" in first and "sensors rtk" in first and "seed 12" in first


# ---------------------------------------------------------------- --hold-disarmed-after

HOLD_S = 0.1          # the option's T: frame 25 (a GPS frame) is the first held one
HOLD_US = 100_000


def _while_held(ap, seconds):
    """Listen for `seconds` (wall) as the real autopilot does while the clock is held:
    answer every repeat of the current frame with the last command and armed flag.
    Returns the time_usec of every HIL_SENSOR seen."""
    seen = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        msg = ap.recv(0.05)
        if msg is not None and msg.get_type() == "HIL_SENSOR":
            seen.append(msg.time_usec)
            ap.send(ap.last_answer)
    return seen


def _drain_sensor_frames(ap) -> list[int]:
    """time_usec of every HIL_SENSOR still in the socket (the simulator has exited)."""
    out = []
    while (msg := ap.recv(0.05)) is not None:
        if msg.get_type() == "HIL_SENSOR":
            out.append(msg.time_usec)
    return out


class _CountingAutopilot(FakeAutopilot):
    """A FakeAutopilot that counts every repeated HIL_SENSOR it is sent."""

    repeats = 0

    def recv(self, timeout):
        msg = super().recv(timeout)
        if msg is not None and msg.get_type() == "HIL_SENSOR" and msg.time_usec == self.last_time:
            self.repeats += 1
        return msg


def test_hold_disarmed_after_stops_the_clock_until_armed_and_again_after_disarm(
        sim_factory, tmp_path):
    # GIVEN a lockstep simulator told to hold the clock while disarmed from 0.1 s on
    sim = sim_factory("--hold-disarmed-after", str(HOLD_S))
    ap = _CountingAutopilot(sim.port)
    try:
        # WHEN the autopilot answers every frame disarmed up to 0.1 s
        frames = ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 25)
        assert [f.time_usec for f in frames[-2:]] == [HOLD_US - 4000, HOLD_US]
        ap.answer(HOLD_US, [0.0] * 4, armed=False)
        # THEN the clock stands on the 0.1 s frame: for 0.4 s (wall) only it comes again,
        # every ~20 ms (_resend_count_bounds), answered (disarmed) each time
        first_hold = _while_held(ap, 0.4)
        low, high = _resend_count_bounds(0.4)
        assert set(first_hold) == {HOLD_US}
        assert low <= len(first_hold) <= high, first_hold
        sim.wait_for_log("clock held at t=0.100 s")
        # AND WHEN the answer to the held frame carries the armed bit, the clock steps on
        ap.answer(HOLD_US, [0.5] * 4, armed=True)
        armed = ap.fly(ap.frame(), _hold([0.5] * 4), 10)
        assert [f.time_usec for f in armed[:2]] == [HOLD_US + 4000, HOLD_US + 8000]
        sim.wait_for_log("armed: clock released at t=0.100 s")
        # AND WHEN the autopilot disarms (its answer to the 0.144 s frame), the clock
        # stands on that frame again: the disarming answer is not applied
        disarm_us = armed[-1].time_usec
        assert disarm_us == 144_000
        ap.answer(disarm_us, [0.0] * 4, armed=False)
        second_hold = _while_held(ap, 0.4)
        assert set(second_hold) == {disarm_us}
        assert low <= len(second_hold) <= high, second_hold
        sim.wait_for_log("disarmed: clock held at t=0.144 s")
        assert sim.stop() == 0
        ap.repeats += len(_drain_sensor_frames(ap))
    finally:
        ap.close()
    # AND the exit line counts the repeats while held as "held", not as resends
    # (every repeat the autopilot saw is one or the other). A repeat in a hold is a
    # resend only if it went out before the disarmed answer came in (this test stalled
    # over 20 ms after the frame); half of each 0.4 s hold (2x) is allowed for that, so
    # held repeats counted as resends (held 0) still fail.
    held, resends = _counter(sim.log, "held"), _counter(sim.log, "resends")
    assert held + resends == ap.repeats
    assert held >= (len(first_hold) + len(second_hold)) / 2, (held, resends)
    assert "s of it held" in sim.log
    # AND truth.csv has one row per frame, each frame once however long it was held,
    # disarmed up to the held 0.1 s frame and ending with the disarm frame (armed: the
    # command in force up to it; the disarming answer was never applied)
    truth = read_truth(sim.truth)
    assert truth["time_s"] == pytest.approx([0.004 * k for k in range(37)])
    armed_rows = list(truth["armed"])
    assert armed_rows == [0.0] * 26 + [1.0] * 11
    assert truth["omega1_rad_s"][-1] > 0.0


def test_hold_lets_an_armed_vehicle_fly_past_t_and_holds_at_its_disarm(
        sim_factory, autopilot_factory):
    # GIVEN a simulator holding from 0.1 s, and an autopilot armed from the first frame
    sim = sim_factory("--hold-disarmed-after", str(HOLD_S))
    ap = autopilot_factory(sim.port)
    # WHEN it answers armed to 0.2 s
    frames = ap.fly(ap.connect(), _hold([0.0] * 4, armed=True), 50)
    # THEN the clock never stood still
    assert frames[-1].time_usec == 200_000 and "clock held" not in sim.log
    # AND WHEN it disarms, the clock stands on that frame
    ap.answer(200_000, [0.0] * 4, armed=False)
    assert set(_while_held(ap, 0.2)) == {200_000}
    assert sim.stop() == 0
    assert "disarmed: clock held at t=0.200 s" in sim.log
    assert len(read_truth(sim.truth)["time_s"]) == 51


def test_without_hold_disarmed_answers_keep_the_clock_running(sim_factory, autopilot_factory):
    # GIVEN a lockstep simulator without --hold-disarmed-after
    sim = sim_factory()
    ap = autopilot_factory(sim.port)
    # WHEN the autopilot answers disarmed for 0.4 s of simulated time
    frames = ap.fly(ap.connect(), _hold([0.0] * 4, armed=False), 100)
    # THEN the clock ran to the end, nothing was held, and the exit line says held 0
    assert frames[-1].time_usec == 400_000
    assert sim.stop() == 0
    assert "clock held" not in sim.log and _counter(sim.log, "held") == 0


def test_hold_disarmed_after_is_refused_in_real_time():
    # GIVEN --speed (real time) and --hold-disarmed-after together
    run = subprocess.run([sys.executable, "-m", "sitl", "--port", str(_free_port()), "--speed",
                          "2", "--hold-disarmed-after", "3"], cwd=ROOT, capture_output=True,
                         text=True, timeout=30)
    # THEN the simulator refuses to start (status 2) and says why
    assert run.returncode == 2
    assert "--hold-disarmed-after needs lockstep" in run.stderr


# ------------------------------------------------------------------ touchdown on the IMU
def _dropped(height_m):
    """The simulator (exact sensors) with the vehicle at rest `height_m` above the
    ground, rotors off; a decoder for its frames; g [m/s^2]."""
    from autopilot.links.sim_link import SimDecoder
    from autopilot.vehicle.params import load_vehicle
    from sitl.dynamics import hover_state
    from sitl.sensors import load_sensor_config
    from sitl.server import Simulation
    vehicle = load_vehicle()
    sim = Simulation(vehicle, load_sensor_config("perfect"), seed=0)
    sim.x = hover_state((0.0, 0.0, height_m))
    return sim, SimDecoder(), vehicle.gravity_m_s2


def _vertical_force(sim, decoder):
    """This frame's accelerometer z [m/s^2, body FLU] as the autopilot decodes it."""
    frame = None
    for datagram in [*sim.datagrams(), sim.truth_datagram()]:
        frame = decoder.decode(datagram) or frame
    return frame.imu.accel_m_s2[2]


def test_the_accelerometer_feels_a_touchdown_within_its_range():
    # GIVEN the simulator (exact sensors), the vehicle dropped from 0.5 m, rotors off
    sim, decoder, g = _dropped(0.5)
    dt = 0.004
    vertical = []
    for _ in range(150):                       # 0.6 s: falls 0.32 s, then rests
        vertical.append(_vertical_force(sim, decoder))
        sim.advance()
    # THEN free fall reads ~0, rest reads g, and the integral of (f_z - g) over the
    # whole drop is ~0: the accelerometer says the vehicle stopped, as it did (without
    # the touchdown it would say -sqrt(2 g h) = -3.1 m/s, still sinking)
    assert abs(vertical[10]) < 1e-6 and vertical[-1] == pytest.approx(g)
    assert abs(sum((f - g) * dt for f in vertical)) < g * dt
    # AND the spike is spread so that, with the ground's g under it, it stays in the
    # simulated +-16 g accelerometer's range: the vehicle lands in the 1 ms step from
    # t = 0.319 s (0.5 - g t^2 / 2 crosses 0 at 0.3194 s) at g x 0.319 = 3.1262 m/s;
    # 15 g0 x 4 ms = 0.58840 m/s a frame takes frames 80..84 (the first after the landing
    # frame 79) to g + 15 g0 = 156.90 m/s^2 and the last 0.18420 m/s to frame 85:
    # g + 46.05. (Unspread, one frame would read 3.1262 / 0.004 + g = 791.4 m/s^2: 81 g.)
    g0, v_land = 9.80665, g * 0.319
    spike = [g + 15 * g0] * 5 + [g + (v_land - 5 * 15 * g0 * dt) / dt]
    assert vertical[79] == 0.0 and vertical[86] == pytest.approx(g)
    assert vertical[80:86] == pytest.approx(spike, rel=1e-6)          # float32 on the wire
    assert max(vertical) <= 16 * g0
    # AND every truth message packed (its int16 fields are clamped)
    assert decoder.malformed == 0


def test_a_hop_while_the_touchdown_is_felt_does_not_hide_it():
    # GIVEN the simulator (exact sensors), the vehicle dropped from 2 m onto the ground
    # (6.3 m/s: 11 frames of spike), and in the second frame of the spike the rotors
    # lift it 1 mm and it touches down again (a stopped rotor's vehicle pressing at full
    # thrust against the ground did so: the IMU then missed 3 of the 4.8 m/s)
    sim, decoder, g = _dropped(2.0)
    dt = 0.004
    vertical, hopped = [], False
    for _ in range(300):
        vertical.append(_vertical_force(sim, decoder))
        if not hopped and vertical[-1] > 10 * g:      # the spike's first frame
            x = list(sim.x)
            x[2], x[5] = 0.001, -0.3                   # 1 mm up, sinking 0.3 m/s
            sim.x, hopped = x, True
        sim.advance()
    # THEN the accelerometer's integral says "stopped", but for the hop's 0.3 m/s (set
    # by hand, so never felt going down, and felt stopping): +0.3 m/s. The hop's
    # touchdown is added to what was left of the impact, not put in its place (which
    # gave -5.35 m/s: the IMU said it still fell at 5 m/s)
    assert hopped and vertical[-1] == pytest.approx(g)
    assert abs(sum((f - g) * dt for f in vertical) - 0.3) < g * dt
