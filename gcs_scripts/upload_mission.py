# upload_mission.py - upload a QGC WPL 110 mission file with the MAVLink mission protocol
"""Upload a mission file to the autopilot and print the result.

    python -m gcs_scripts.upload_mission FILE [--connect URL] [--timeout S]

The file's row 0 is the home position (QGC / mavwp convention) and, as QGroundControl
does with PX4, it is not uploaded: rows 1.. are sent renumbered from seq 0. The
protocol: MISSION_COUNT, then each MISSION_REQUEST_INT (or legacy MISSION_REQUEST) is
answered with that MISSION_ITEM_INT, until MISSION_ACK. A request that does not come
is asked for again by resending the last message. Exit code 0 on MAV_MISSION_ACCEPTED,
1 on refusal or silence, with a one-line message.

Also home of `GcsLink`, the small adapter over a pymavlink connection that the other
scripts here share: every received message passes through `GcsLink.recv`, which hands
it to the observers (recorders), sends the ground station's own 1 Hz HEARTBEAT, and
runs the idle hooks (e.g. checking the child processes).
"""
from __future__ import annotations

import argparse
import copy
import os
import struct
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil, mavwp  # noqa: E402

__all__ = ["DEFAULT_CONNECT", "GcsLink", "LinkError", "MissionUploadError", "load_mission",
           "rows_to_upload", "mission_item_int", "upload_mission", "result_name", "main"]

mavlink = mavutil.mavlink
DEFAULT_CONNECT = "udpin:127.0.0.1:14540"   # the SDK/script port the autopilot sends to
HEARTBEAT_TIMEOUT_S = 10.0

_GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                  mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
                  mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                  mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
_MISSION_FRAME = mavlink.MAV_FRAME_MISSION


class LinkError(RuntimeError):
    """The autopilot did not answer as the protocol says (the message says how)."""


class MissionUploadError(LinkError):
    """The mission upload was refused or not completed."""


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


# ------------------------------------------------------------------------- mission
def load_mission(path: Path) -> list:
    """The rows of a QGC WPL 110 file (MISSION_ITEM messages; row 0 is home)."""
    loader = mavwp.MAVWPLoader()
    try:
        loader.load(str(path))
    except (OSError, mavwp.MAVWPError, ValueError) as e:
        raise MissionUploadError(f"cannot read mission {path}: {e}") from None
    return [loader.wp(i) for i in range(loader.count())]


def rows_to_upload(rows: Sequence) -> list:
    """Rows 1.. of a WPL file (row 0, home, is not uploaded), renumbered from seq 0."""
    items = [copy.copy(r) for r in rows[1:]]
    for seq, item in enumerate(items):
        item.seq = seq
    return items


def _scaled(value: float, frame: int) -> int:
    # MISSION_ITEM_INT x/y: degrees * 1e7 in global frames, metres * 1e4 in local ones,
    # the plain (integer) parameter 5/6 in MAV_FRAME_MISSION.
    if frame in _GLOBAL_FRAMES:
        return int(round(value * 1e7))
    if frame == _MISSION_FRAME:
        return int(round(value))
    return int(round(value * 1e4))


def mission_item_int(item, target_system: int, target_component: int):
    """The MISSION_ITEM_INT that carries mission row `item` (seq as renumbered)."""
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command,
        1 if item.seq == 0 else 0, item.autocontinue, item.param1, item.param2, item.param3,
        item.param4, _scaled(item.x, item.frame), _scaled(item.y, item.frame), item.z,
        mavlink.MAV_MISSION_TYPE_MISSION)


def upload_mission(link: GcsLink, items: Sequence, *, timeout_s: float = 1.5,
                   retries: int = 5) -> str:
    """Upload `items` (seq 0..n-1) and return the ACK's result name (MAV_MISSION_ACCEPTED).

    Raises MissionUploadError naming the refusal ("mission upload refused:
    MAV_MISSION_INVALID_PARAM3") or the request that did not come.
    """
    ts, tc = link.target_system, link.target_component
    count = len(items)
    sent_max = -1

    def send_count():
        link.mav.mission_count_send(ts, tc, count, mavlink.MAV_MISSION_TYPE_MISSION)

    last_send = send_count
    last_send()
    misses = 0
    while True:
        msg = link.wait_for(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), timeout_s,
                            lambda m: getattr(m, "mission_type", 0) == mavlink.MAV_MISSION_TYPE_MISSION)
        if msg is None:
            misses += 1
            if misses > retries:
                what = "MISSION_ACK" if sent_max == count - 1 else f"a request for item {sent_max + 1}"
                raise MissionUploadError(f"mission upload: no {what} within "
                                         f"{(retries + 1) * timeout_s:g} s")
            last_send()
            continue
        misses = 0
        if msg.get_type() == "MISSION_ACK":
            name = result_name("MAV_MISSION_RESULT", msg.type)
            if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                raise MissionUploadError(f"mission upload refused: {name}")
            if sent_max == count - 1:
                return name
            continue   # a stale ACK from an earlier transfer
        seq = int(msg.seq)
        if not 0 <= seq < count:
            raise MissionUploadError(f"mission upload: autopilot asked for item {seq} of {count}")
        item = mission_item_int(items[seq], ts, tc)

        def send_item(item=item):
            link.mav.send(item)

        last_send = send_item
        last_send()
        sent_max = max(sent_max, seq)


# ---------------------------------------------------------------------- command line
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m gcs_scripts.upload_mission",
                                description="Upload a QGC WPL 110 mission (row 0, home, is "
                                            "not uploaded) and print the autopilot's answer.")
    p.add_argument("file", type=Path, help="mission file (QGC WPL 110)")
    p.add_argument("--connect", default=DEFAULT_CONNECT,
                   help=f"pymavlink connection string (default {DEFAULT_CONNECT})")
    p.add_argument("--timeout", type=float, default=HEARTBEAT_TIMEOUT_S,
                   help="seconds to wait for the autopilot's heartbeat (default %(default)s)")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    link = None
    try:
        items = rows_to_upload(load_mission(args.file))
        link = GcsLink(args.connect)
        link.wait_heartbeat(args.timeout)
        result = upload_mission(link, items)
    except LinkError as e:
        print(e, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if link is not None:
            link.close()
    print(f"mission upload: {result} ({len(items)} items, file rows 1..{len(items)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
