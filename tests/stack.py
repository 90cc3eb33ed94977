# stack.py - the real sitl and autopilot as child processes, and a pymavlink GCS client
"""Test helpers: start ``python -m sitl`` and ``python -m autopilot`` on free ports,
talk to the autopilot like a ground station would, and always stop both again.

Ports: every stack takes its own. The GCS client binds ``udpin:127.0.0.1:0`` first (the
kernel picks a free port, so there is no race for it) and the autopilot is told to send
there (``--gcs udpout:127.0.0.1:Q``); the simulator gets a free port through its
undocumented ``--port P`` and the autopilot ``--sim udp:127.0.0.1:P``. The PX4 SITL ports
(4560.., 14540.., 14550) are never used, so a developer's own flight on this machine
is not disturbed, and several test runs can share the machine.

Children are started and stopped with ``gcs_scripts.spawn.Children`` (own process group,
SIGINT -> SIGTERM -> SIGKILL, PR_SET_PDEATHSIG), so nothing outlives a test.

Usage::

    with Stack(tmp_path) as stack:          # sitl + autopilot running, heartbeat seen
        gcs = stack.gcs
        assert gcs.command(MAV_CMD_..., [..]) == [MAV_RESULT_ACCEPTED]

``ClockGate`` (``Stack(..., sim_via=ClockGate())``) relays the simulator link and can
stop the simulated clock, so that ground-station commands land on a chosen frame (a
deterministic flight); see test_e2e_flight.py.
"""
from __future__ import annotations

import math
import os
import selectors
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

os.environ.setdefault("MAVLINK20", "1")
from autopilot.links.mavlink import mavlink, mavutil  # noqa: E402  (sets MAVLINK20 too)
from gcs_scripts.spawn import Children  # noqa: E402

__all__ = ["PROJECT", "HOME", "free_udp_port", "GcsClient", "Stack", "Item", "ClockGate",
           "wait_until", "read_truth", "healthy_vehicle"]

PROJECT = Path(__file__).resolve().parent.parent
#: config/sensors.toml [home]: lat, lon [deg], alt [m AMSL]
HOME = (47.397742, 8.545594, 488.0)
#: Ports a developer's PX4-style SITL uses: never taken by a test.
_RESERVED = set(range(4560, 4660)) | set(range(14540, 14640)) | {14550, 14555, 14580}

GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now (kernel's pick, never a reserved one)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _RESERVED:
            return port


def wait_until(condition: Callable[[], bool], timeout_s: float, what: str,
               poll: Callable[[], None] | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        if poll is not None:
            poll()
        else:
            time.sleep(0.01)


# ------------------------------------------------------------------------- items
class Item:
    """A mission item as a test writes it (x, y: degrees for global frames, metres else)."""

    def __init__(self, command: int, frame: int, x: float = 0.0, y: float = 0.0, z: float = 0.0,
                 p1: float = 0.0, p2: float = 0.0, p3: float = 0.0, p4: float = 0.0,
                 autocontinue: int = 1):
        self.command, self.frame = int(command), int(frame)
        self.x, self.y, self.z = x, y, z
        self.params = [p1, p2, p3, p4]
        self.autocontinue = autocontinue

    @property
    def is_global(self) -> bool:
        return self.frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                              mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                              mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)

    def xy_int(self) -> tuple[int, int]:
        """x, y as MISSION_ITEM_INT carries them (deg * 1e7, metres * 1e4, or as is)."""
        if self.is_global:
            return round(self.x * 1e7), round(self.y * 1e7)
        if self.frame == mavlink.MAV_FRAME_MISSION:
            return round(self.x), round(self.y)
        return round(self.x * 1e4), round(self.y * 1e4)

    def message_int(self, seq: int, target: tuple[int, int]):
        x, y = self.xy_int()
        return mavlink.MAVLink_mission_item_int_message(
            target[0], target[1], seq, self.frame, self.command, 0, self.autocontinue,
            *self.params, x, y, self.z, mavlink.MAV_MISSION_TYPE_MISSION)

    def message_float(self, seq: int, target: tuple[int, int]):
        return mavlink.MAVLink_mission_item_message(
            target[0], target[1], seq, self.frame, self.command, 0, self.autocontinue,
            *self.params, float(self.x), float(self.y), self.z, mavlink.MAV_MISSION_TYPE_MISSION)


# ---------------------------------------------------------------------- the client
class GcsClient:
    """A ground station on ``udpin:127.0.0.1:<free port>``: every message it receives is
    kept in ``self.received`` (wall time, message); helpers wait for and pick from them."""

    def __init__(self, source_system: int = GCS_SYSID, source_component: int = GCS_COMPID):
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=source_system,
                                               source_component=source_component)
        self.port = self.conn.port.getsockname()[1]
        self.received: list[tuple[float, object]] = []
        self.bad_data = 0
        self.target = (1, 1)
        self.idle_hooks: list[Callable[[], None]] = []
        self.last_command_s = -math.inf   # wall time the last command was sent
        self.sim_ms = -1                  # newest time_boot_ms heard (the simulated clock)

    @property
    def mav(self):
        return self.conn.mav

    def close(self) -> None:
        self.conn.close()

    @property
    def vehicle_address(self):
        """(host, port) the autopilot sends from (known after its first message)."""
        clients = sorted(self.conn.clients)
        assert len(clients) == 1, f"expected one vehicle address, heard from {clients}"
        return clients[0]

    def recv(self, timeout_s: float = 0.05):
        """The next message from the vehicle (recorded), or None after `timeout_s`."""
        for hook in self.idle_hooks:
            hook()
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None:
            return None
        if msg.get_type() == "BAD_DATA":
            self.bad_data += 1
            return None
        self.received.append((time.monotonic(), msg))
        sim_ms = getattr(msg, "time_boot_ms", None)
        if sim_ms is not None and sim_ms > self.sim_ms:
            self.sim_ms = sim_ms
        return msg

    def wait(self, types: str | Iterable[str], timeout_s: float = 5.0,
             condition: Callable | None = None, required: bool = True):
        """The next message of `types` meeting `condition` within `timeout_s` (wall)."""
        types = {types} if isinstance(types, str) else set(types)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv(min(left, 0.05))
            if msg is not None and msg.get_type() in types and (condition is None or condition(msg)):
                return msg
        if required:
            raise AssertionError(f"no {'/'.join(sorted(types))} within {timeout_s:g} s")
        return None

    def seen_or_wait(self, types: str | Iterable[str], since: float, timeout_s: float = 5.0,
                     condition: Callable | None = None):
        """The first message of `types` (meeting `condition`) received at or after wall
        time `since`, already received or still to come within `timeout_s`."""
        types = {types} if isinstance(types, str) else set(types)
        for t, m in self.received:
            if t >= since and m.get_type() in types and (condition is None or condition(m)):
                return m
        return self.wait(types, timeout_s, condition)

    def collect(self, duration_s: float, types: str | Iterable[str] | None = None) -> list:
        """Every message (of `types`) received during the next `duration_s` (wall)."""
        types = None if types is None else ({types} if isinstance(types, str) else set(types))
        out, deadline = [], time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv(min(left, 0.05))
            if msg is not None and (types is None or msg.get_type() in types):
                out.append(msg)
        return out

    def wait_heartbeat(self, timeout_s: float = 20.0):
        hb = self.wait("HEARTBEAT", timeout_s, lambda m: m.type != mavlink.MAV_TYPE_GCS)
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())
        return hb

    def send(self, msg) -> None:
        self.conn.mav.send(msg)

    # -- commands ---------------------------------------------------------------------
    def send_command_long(self, command: int, params: Sequence[float] = (),
                          confirmation: int = 0) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.last_command_s = time.monotonic()
        self.mav.command_long_send(*self.target, command, confirmation, *p)

    def send_command_int(self, command: int, params: Sequence[float] = (),
                         frame: int = mavlink.MAV_FRAME_GLOBAL_INT, x: int = 0, y: int = 0,
                         z: float = 0.0) -> None:
        p = list(params) + [0.0] * (4 - len(params))
        self.last_command_s = time.monotonic()
        self.mav.command_int_send(*self.target, frame, command, 0, 0, *p, x, y, z)

    def acks_for(self, command: int, settle_s: float = 0.2, timeout_s: float = 3.0) -> list[int]:
        """Every COMMAND_ACK result for `command`: wait for the first, then `settle_s`
        more to catch duplicates. (Send the command once before calling this.)"""
        first = self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == command)
        more = [m for m in self.collect(settle_s, "COMMAND_ACK") if m.command == command]
        for m in [first, *more]:
            assert (m.target_system, m.target_component) == (GCS_SYSID, GCS_COMPID), m
        return [int(m.result) for m in [first, *more]]

    def command(self, command: int, params: Sequence[float] = (), *, as_int: bool = False,
                settle_s: float = 0.2, **int_fields) -> list[int]:
        """Send one COMMAND_LONG (or COMMAND_INT) once; every COMMAND_ACK result it got."""
        if as_int:
            self.send_command_int(command, params, **int_fields)
        else:
            self.send_command_long(command, params)
        return self.acks_for(command, settle_s)

    def command_once(self, command: int, params: Sequence[float] = (), **kw) -> int:
        """The single COMMAND_ACK result of one command (asserts there is exactly one)."""
        results = self.command(command, params, **kw)
        assert len(results) == 1, f"{len(results)} COMMAND_ACKs for command {command}: {results}"
        return results[0]

    # -- missions ---------------------------------------------------------------------
    def mission_message(self, types, timeout_s: float = 3.0, required: bool = True):
        return self.wait(types, timeout_s, lambda m: getattr(m, "mission_type", 0)
                         == mavlink.MAV_MISSION_TYPE_MISSION
                         and (m.get_type() not in ("MISSION_REQUEST", "MISSION_REQUEST_INT",
                                                   "MISSION_ACK", "MISSION_COUNT",
                                                   "MISSION_ITEM", "MISSION_ITEM_INT")
                              or (m.target_system, m.target_component)
                              == (GCS_SYSID, GCS_COMPID)), required)

    def upload(self, items: Sequence[Item], legacy: bool = False) -> int:
        """Upload `items` the way the spec says (no resends needed on localhost);
        returns the MISSION_ACK type. Each request must ask for the next item in order."""
        self.mav.mission_count_send(*self.target, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
        expected = 0
        while True:
            msg = self.mission_message(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
            if msg.get_type() == "MISSION_ACK":
                return int(msg.type)
            assert msg.seq == expected, f"asked for item {msg.seq}, expected {expected}"
            item = items[msg.seq]
            self.send(item.message_float(msg.seq, self.target) if legacy
                      else item.message_int(msg.seq, self.target))
            expected += 1

    def download(self, legacy: bool = False) -> list:
        """MISSION_REQUEST_LIST, then each item (MISSION_REQUEST_INT, or legacy
        MISSION_REQUEST); the final MISSION_ACK. Returns the item messages."""
        self.mav.mission_request_list_send(*self.target, mavlink.MAV_MISSION_TYPE_MISSION)
        count = self.mission_message("MISSION_COUNT").count
        items = []
        want = "MISSION_ITEM" if legacy else "MISSION_ITEM_INT"
        for seq in range(count):
            if legacy:
                self.mav.mission_request_send(*self.target, seq, mavlink.MAV_MISSION_TYPE_MISSION)
            else:
                self.mav.mission_request_int_send(*self.target, seq,
                                                  mavlink.MAV_MISSION_TYPE_MISSION)
            msg = self.mission_message(("MISSION_ITEM", "MISSION_ITEM_INT"))
            assert msg.get_type() == want, f"asked with {'MISSION_REQUEST' if legacy else 'MISSION_REQUEST_INT'}, got {msg.get_type()}"
            assert msg.seq == seq
            items.append(msg)
        self.mav.mission_ack_send(*self.target, mavlink.MAV_MISSION_ACCEPTED,
                                  mavlink.MAV_MISSION_TYPE_MISSION)
        return items

    # -- telemetry --------------------------------------------------------------------
    def messages(self, kind: str, since: float = -math.inf) -> list:
        return [m for t, m in self.received if m.get_type() == kind and t >= since]

    def sim_ms_at(self, index: int) -> int:
        """The simulated clock [ms] when ``received[index]`` was sent: the time_boot_ms of
        the newest timestamped message up to it (the autopilot sends a frame's telemetry
        before anything else that frame produced), -1 if none."""
        for _, m in reversed(self.received[:index + 1]):
            sim_ms = getattr(m, "time_boot_ms", None)
            if sim_ms is not None:
                return sim_ms
        return -1

    def statustexts(self, since: float = -math.inf) -> list[str]:
        """The text of every STATUSTEXT received at or after wall time `since`."""
        return [m.text for m in self.messages("STATUSTEXT", since)]

    def command_replies(self, command: int, params: Sequence[float] = (),
                        reply_types: str | Iterable[str] = (), settle_s: float = 0.2) -> list:
        """Send one COMMAND_LONG; every COMMAND_ACK for it and every message of
        `reply_types` received from the send until `settle_s` after the first ACK, in
        arrival order (so a test can check that the ACK came first)."""
        reply_types = {reply_types} if isinstance(reply_types, str) else set(reply_types)
        mark = len(self.received)
        self.send_command_long(command, params)
        self.acks_for(command, settle_s)
        return [m for _, m in self.received[mark:]
                if (m.get_type() == "COMMAND_ACK" and m.command == command)
                or m.get_type() in reply_types]

    def request_message(self, msg_id: int, *params: float, reply_types=(),
                        settle_s: float = 0.2) -> list:
        """MAV_CMD_REQUEST_MESSAGE(msg_id, params...) once: as ``command_replies``."""
        return self.command_replies(mavlink.MAV_CMD_REQUEST_MESSAGE, [msg_id, *params],
                                    reply_types, settle_s)

    # -- parameters -------------------------------------------------------------------
    def param_list(self, timeout_s: float = 3.0, settle_s: float = 0.2) -> list:
        """PARAM_REQUEST_LIST once; every PARAM_VALUE that came, in arrival order, until
        param_count of them came (then `settle_s` more, to catch duplicates) or `timeout_s`."""
        self.mav.param_request_list_send(*self.target)
        values = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.wait("PARAM_VALUE", deadline - time.monotonic(), required=False)
            if msg is None:
                break
            values.append(msg)
            if len(values) >= msg.param_count:
                values += self.collect(settle_s, "PARAM_VALUE")
                break
        return values

    def param_read(self, name: str = "", index: int = -1, timeout_s: float = 1.0,
                   required: bool = True):
        """PARAM_REQUEST_READ by `name` (index -1) or by `index`; the PARAM_VALUE that
        answers it (by index: that index; by name: that name), or None."""
        self.mav.param_request_read_send(*self.target, name.encode(), index)
        if index >= 0:
            return self.wait("PARAM_VALUE", timeout_s, lambda m: m.param_index == index, required)
        return self.wait("PARAM_VALUE", timeout_s, lambda m: m.param_id == name, required)

    def param_set(self, name: str, value: float,
                  param_type: int = mavlink.MAV_PARAM_TYPE_REAL32, timeout_s: float = 1.0,
                  required: bool = True):
        """PARAM_SET once; the PARAM_VALUE of `name` that answers it (or None)."""
        self.mav.param_set_send(*self.target, name.encode(), value, param_type)
        return self.wait("PARAM_VALUE", timeout_s, lambda m: m.param_id == name, required)


# -------------------------------------------------------------------- clock gate
_FRAME_MSG_IDS = {mavlink.MAVLINK_MSG_ID_HIL_SENSOR, mavlink.MAVLINK_MSG_ID_HIL_GPS,
                  mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION}


def _frame_time_usec(datagram: bytes) -> tuple[int, int] | None:
    """(msgid, time_usec) of the first timed message of a MAVLink 2 sensor-frame
    datagram, else None.

    A frame is one datagram (HIL_GPS?, BATTERY_STATUS?, HIL_SENSOR, HIL_STATE_QUATERNION,
    concatenated); BATTERY_STATUS has no time_usec and is stepped over. time_usec is the
    first payload field of HIL_SENSOR, HIL_GPS and HIL_STATE_QUATERNION (uint64, offset
    10 after the MAVLink 2 header; trailing zeros may be trimmed).
    """
    offset = 0
    while offset + 12 <= len(datagram) and datagram[offset] == 0xFD:
        size = datagram[offset + 1]
        msgid = datagram[offset + 7] | datagram[offset + 8] << 8 | datagram[offset + 9] << 16
        if msgid in _FRAME_MSG_IDS:
            payload = datagram[offset + 10:offset + 10 + size] + bytes(8)
            return msgid, struct.unpack_from("<Q", payload)[0]
        offset += 12 + size + (13 if datagram[offset + 2] & 1 else 0)
    return None


class ClockGate:
    """A UDP relay between the autopilot and the simulator that can stop the simulated
    clock, so that a test's ground-station commands land on a chosen simulated instant.

    In lockstep the simulator sends frame k only after the autopilot answered frame k-1.
    ``hold_at(t)`` keeps every frame from time t on away from the autopilot: it then sits
    after frame t - 4 ms, serving its ground-station links on the wall clock, and every
    command it accepts takes effect at that simulated time. ``release()`` lets the held
    frame through (once: the simulator's resends of it are dropped here).
    """

    def __init__(self):
        self._ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)    # the autopilot's side
        self._ap.bind(("127.0.0.1", 0))
        self._sim = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # the simulator's side
        self._sim.bind(("127.0.0.1", 0))
        self.port = self._ap.getsockname()[1]
        self._sim_addr = None
        self._ap_addr = None
        self._lock = threading.Lock()
        self._hold_usec: int | None = None
        self._held: list[bytes] = []
        self._held_keys: set = set()
        self.last_forwarded_usec = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, sim_port: int) -> int:
        """Relay to the simulator on `sim_port`; returns the port the autopilot should use."""
        self._sim_addr = ("127.0.0.1", sim_port)
        self._thread = threading.Thread(target=self._run, name="clock-gate", daemon=True)
        self._thread.start()
        return self.port

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self._ap.close()
        self._sim.close()

    def hold_at(self, t_s: float) -> None:
        with self._lock:
            self._hold_usec = round(t_s * 1e6)

    @property
    def holding(self) -> bool:
        """True once the frame at the hold time has arrived and is being kept back."""
        with self._lock:
            return bool(self._held)

    def wait_held(self, timeout_s: float = 60.0, poll: Callable[[], None] | None = None) -> None:
        wait_until(lambda: self.holding, timeout_s, "the simulated clock to reach the hold",
                   poll=poll)

    def release(self, hold_next_at: float | None = None) -> None:
        """Let the held frame through; with `hold_next_at` [s], hold again from then on."""
        with self._lock:
            self._hold_usec = None if hold_next_at is None else round(hold_next_at * 1e6)
            held, self._held, self._held_keys = self._held, [], set()
            for datagram in held:
                self._ap.sendto(datagram, self._ap_addr)

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._ap, selectors.EVENT_READ, "ap")
        sel.register(self._sim, selectors.EVENT_READ, "sim")
        while not self._stop.is_set():
            for key, _ in sel.select(0.1):
                try:
                    data, addr = key.fileobj.recvfrom(65535)
                except OSError:
                    continue
                try:
                    if key.data == "ap":
                        self._ap_addr = addr
                        self._sim.sendto(data, self._sim_addr)
                    elif self._ap_addr is not None:
                        self._from_sim(data)
                except OSError:
                    pass   # the simulator is not up yet, or gone
        sel.close()

    def _from_sim(self, data: bytes) -> None:
        frame = _frame_time_usec(data)
        with self._lock:
            if frame is not None and self._hold_usec is not None and frame[1] >= self._hold_usec:
                if frame not in self._held_keys:     # a resend of a held frame: drop it
                    self._held_keys.add(frame)
                    self._held.append(data)
                return
            if frame is not None:
                self.last_forwarded_usec = frame[1]
        self._ap.sendto(data, self._ap_addr)


# ----------------------------------------------------------------------- the stack
class Stack:
    """``python -m sitl`` + ``python -m autopilot`` on free ports, and a GcsClient.

    Parameters
    ----------
    tmp_path : folder for the children's logs and the truth file.
    sensors, seed : the simulator's profile and seed.
    truth : write OUT/truth.csv (``self.truth_path``).
    start_sim : False starts only the autopilot (``start_sim()`` later): a vehicle whose
        estimator has no data yet.
    extra_gcs_urls : more ``--gcs`` links for the autopilot, after the test's own
        GcsClient (e.g. ``["udpout:127.0.0.1:P"]`` for MAVProxy or MAVSDK listening on P).
    autopilot_args, sim_args : extra command-line arguments for the two children.

    The autopilot keeps its parameters in ``self.params_path`` (in `tmp_path`).
    """

    def __init__(self, tmp_path: Path, sensors: str = "perfect", seed: int = 0,
                 truth: bool = True, start_sim: bool = True, name: str = "",
                 instance: int | None = None, sim_via: "ClockGate | None" = None,
                 extra_gcs_urls: Sequence[str] = (), autopilot_args: Sequence[str] = (),
                 sim_args: Sequence[str] = ()):
        self.dir = Path(tmp_path)
        self.sensors, self.seed = sensors, seed
        self.name = name
        self.truth_path = self.dir / f"truth{name}.csv" if truth else None
        self.params_path = self.dir / f"params{name}.txt"   # never the user's own file
        self._start_sim_now = start_sim
        self.instance = instance
        self.gate = sim_via
        self.extra_gcs_urls = list(extra_gcs_urls)
        self.autopilot_args = list(autopilot_args)
        self.sim_args = list(sim_args)
        self.children = Children(stop_timeout_s=5.0)
        self.gcs: GcsClient | None = None
        self.sim_port: int | None = None
        self.exit_codes: dict[str, int] | None = None

    # -- start / stop -------------------------------------------------------------------
    def __enter__(self) -> "Stack":
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def log(self, child: str) -> str:
        path = self.dir / f"{child}{self.name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def start(self) -> None:
        self.gcs = GcsClient()
        self.gcs.idle_hooks.append(self.children.check)
        self.sim_port = free_udp_port()
        instance = [] if self.instance is None else ["--instance", str(self.instance)]
        # The autopilot talks to the simulator directly, or through the clock gate.
        sim_port = self.sim_port if self.gate is None else self.gate.start(self.sim_port)
        self.children.start("autopilot", [
            sys.executable, "-m", "autopilot", *instance, "--sim", f"udp:127.0.0.1:{sim_port}",
            "--gcs", f"udpout:127.0.0.1:{self.gcs.port}", "--params", str(self.params_path),
            *(arg for url in self.extra_gcs_urls for arg in ("--gcs", url)),
            *self.autopilot_args], self.dir / f"autopilot{self.name}.log")
        self.gcs.wait_heartbeat()
        if self._start_sim_now:
            self.start_sim()

    def start_sim(self) -> None:
        """Start the simulator on `self.sim_port` (the autopilot already sends there)."""
        argv = [sys.executable, "-m", "sitl", "--port", str(self.sim_port), "--sensors",
                self.sensors, "--seed", str(self.seed)]
        if self.instance is not None:
            argv += ["--instance", str(self.instance)]
        if self.truth_path is not None:
            argv += ["--truth", str(self.truth_path)]
        argv += self.sim_args
        self.children.start("sitl", argv, self.dir / f"sitl{self.name}.log")
        wait_until(lambda: "clock started" in self.log("sitl"), 20.0,
                   "the simulator to see the autopilot", poll=lambda: self.gcs.recv(0.05))

    def stop(self) -> dict[str, int]:
        if self.exit_codes is None:
            self.exit_codes = self.children.stop()
            if self.gcs is not None:
                self.gcs.close()
            if self.gate is not None:
                self.gate.close()
        return self.exit_codes

    # -- vehicle helpers ----------------------------------------------------------------
    def wait_healthy(self, timeout_s: float = 20.0) -> None:
        """Until SYS_STATUS says the sensors are healthy (the estimator has a fix)."""
        gps = mavlink.MAV_SYS_STATUS_SENSOR_GPS
        self.gcs.wait("SYS_STATUS", timeout_s, lambda m: m.onboard_control_sensors_health & gps)
        self.gcs.wait("GPS_GLOBAL_ORIGIN", timeout_s)

    def take_off_and_hover(self) -> None:
        """Healthy, armed, NAV_TAKEOFF to the default 2.5 m, and settled there."""
        self.wait_healthy()
        self.arm()
        nan = math.nan
        assert self.gcs.command_once(mavlink.MAV_CMD_NAV_TAKEOFF,
                                     [0, 0, 0, nan, nan, nan, nan]) == mavlink.MAV_RESULT_ACCEPTED
        self.gcs.wait("LOCAL_POSITION_NED", 30,
                      lambda m: abs(m.z + 2.5) < 0.02 and abs(m.vz) < 0.02)

    def arm(self, timeout_s: float = 20.0) -> None:
        """Arm, retrying (as a GCS would) while the estimator is not ready."""
        deadline = time.monotonic() + timeout_s
        while True:
            result = self.gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], settle_s=0.0)[0]
            if result == mavlink.MAV_RESULT_ACCEPTED:
                return
            assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED, result
            assert time.monotonic() < deadline, "arming refused for too long"
            self.gcs.collect(0.2)


def read_truth(path: Path) -> tuple[list[str], list[list[float]]]:
    """(header, rows) of a truth CSV."""
    lines = Path(path).read_text().splitlines()
    return lines[0].split(","), [[float(v) for v in line.split(",")] for line in lines[1:]]


def healthy_vehicle(folder: Path, **stack_options):
    """A generator for a module-scoped fixture: a Stack in `folder` with the estimator
    healthy and the vehicle disarmed; afterwards both children must have exited cleanly
    (a stack that stopped during the module fails it)."""
    with Stack(folder, truth=False, **stack_options) as stack:
        stack.wait_healthy()
        yield stack
        assert stack.exit_codes is None, "the stack stopped early"
    assert stack.exit_codes == {"autopilot": 0, "sitl": 0}, stack.log("autopilot")
