# link.py - a ground station's pymavlink connection to one autopilot
"""`GcsLink`, the small adapter over a pymavlink connection that the scripts here share.

Every received message passes through `GcsLink.recv`, which hands it to the observers
(recorders), sends the ground station's own 1 Hz HEARTBEAT, and runs the idle hooks
(e.g. checking the child processes).
"""
from __future__ import annotations

import os
import struct
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

__all__ = ["DEFAULT_CONNECT", "HEARTBEAT_TIMEOUT_S", "GcsLink", "LinkError", "result_name",
           "mavlink"]

mavlink = mavutil.mavlink
DEFAULT_CONNECT = "udpin:127.0.0.1:14540"   # the SDK/script port the autopilot sends to
# An autopilot's start (imports, the compiled kernels' cache) takes 3-4 s here, and twice
# that on a core it shares with a busy process (tests/test_realtime_starved.py): 10 s
# was once not enough.
HEARTBEAT_TIMEOUT_S = 30.0


class LinkError(RuntimeError):
    """The autopilot did not answer as the protocol says (the message says how)."""


def result_name(enum: str, value: int) -> str:
    """Name of `value` in MAVLink enum `enum`, e.g. MAV_MISSION_INVALID_PARAM3."""
    entry = mavlink.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum}({value})"


# ---------------------------------------------------------------------------- link
class GcsLink:
    """A ground station's connection to one autopilot.

    Parameters
    ----------
    url : str
        pymavlink connection string, e.g. ``udpin:127.0.0.1:14540``.
    tlog_path : Path, optional
        Record every received message there (telemetry log, .tlog: mavlogdump.py and
        MAVExplorer read it).
    """

    def __init__(self, url: str = DEFAULT_CONNECT, tlog_path: Path | None = None,
                 source_system: int = 255, source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER):
        self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                               source_component=source_component)
        # pymavlink's setup_logfile() is not honoured by its UDP links (mavudp.recv_msg
        # skips it), so the tlog is written here, in the same format: per message a
        # big-endian uint64 wall time [us], then the message's bytes.
        self._tlog = open(tlog_path, "wb") if tlog_path is not None else None
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.observers: list[Callable] = []    # called with every message from the vehicle
        self.idle_hooks: list[Callable] = []   # called on every poll (may raise)
        self._next_heartbeat = 0.0

    @property
    def mav(self):
        """The pymavlink sender (``link.mav.command_long_send(...)``)."""
        return self.conn.mav

    def close(self) -> None:
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        self.conn.close()

    def recv(self, timeout_s: float = 0.1):
        """The next message from the vehicle, or None within `timeout_s` (wall)."""
        for hook in self.idle_hooks:
            hook()
        now = time.monotonic()
        if now >= self._next_heartbeat:
            # Like any ground station: the autopilot may time its GCS-loss failsafe on it.
            # (A udpin link sends to every address it has heard from; none yet: no-op.)
            self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                    mavlink.MAV_STATE_ACTIVE)
            self._next_heartbeat = now + 1.0
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        if self._tlog is not None:
            self._tlog.write(struct.pack(">Q", int(time.time() * 1e6) & ~3) + msg.get_msgbuf())
        if msg.get_srcSystem() == self.conn.mav.srcSystem:
            return None   # our own echo, or another ground station
        if self.target_system is not None and msg.get_srcSystem() != self.target_system:
            return None
        for observer in self.observers:
            observer(msg)
        return msg

    def wait_for(self, types: str | Iterable[str], timeout_s: float,
                 condition: Callable | None = None):
        """The first message of one of `types` (meeting `condition`) within `timeout_s`, else None."""
        types = {types} if isinstance(types, str) else set(types)
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv(min(left, 0.1))
            if msg is not None and msg.get_type() in types and (condition is None or condition(msg)):
                return msg
        return None

    def wait_heartbeat(self, timeout_s: float = HEARTBEAT_TIMEOUT_S, system_id: int | None = None):
        """Wait for the autopilot's HEARTBEAT (quadrotor, PX4) and make it the target.

        With `system_id`, heartbeats from other systems are ignored.
        """
        seen = []

        def is_vehicle(m):
            if m.type == mavlink.MAV_TYPE_GCS:
                return False
            if system_id is not None and m.get_srcSystem() != system_id:
                return False
            seen.append(m)
            return m.type == mavlink.MAV_TYPE_QUADROTOR and m.autopilot == mavlink.MAV_AUTOPILOT_PX4

        hb = self.wait_for("HEARTBEAT", timeout_s, is_vehicle)
        if hb is None:
            if seen:
                m = seen[-1]
                raise LinkError(
                    f"heartbeat from system {m.get_srcSystem()} is type "
                    f"{result_name('MAV_TYPE', m.type)}, autopilot "
                    f"{result_name('MAV_AUTOPILOT', m.autopilot)}; expected a PX4 quadrotor")
            raise LinkError(f"no heartbeat within {timeout_s:g} s")
        self.target_system, self.target_component = hb.get_srcSystem(), hb.get_srcComponent()
        return hb

    def command_long(self, command: int, params: Sequence[float] = (), *,
                     timeout_s: float = 1.0, retries: int = 3) -> int:
        """Send COMMAND_LONG and return the MAV_RESULT of its COMMAND_ACK.

        Resent (confirmation counting up) when no ACK comes within `timeout_s`;
        LinkError after `retries` resends.
        """
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(retries + 1):
            self.mav.command_long_send(self.target_system, self.target_component, command,
                                       confirmation, *p)
            ack = self.wait_for("COMMAND_ACK", timeout_s, lambda m: m.command == command)
            if ack is not None:
                return int(ack.result)
        raise LinkError(f"no COMMAND_ACK for {result_name('MAV_CMD', command)} "
                        f"within {(retries + 1) * timeout_s:g} s")
