# upload_mission.py - upload a QGC WPL 110 mission file with the MAVLink mission protocol
"""Upload a mission file to the autopilot and print the result.

    python -m gcs_scripts.upload_mission FILE [--connect URL] [--timeout S]

The file's row 0 is the home position (QGC / mavwp convention) and, as QGroundControl
does with PX4, it is not uploaded: rows 1.. are sent renumbered from seq 0. The
protocol: MISSION_COUNT, then each MISSION_REQUEST_INT (or legacy MISSION_REQUEST) is
answered with that MISSION_ITEM_INT, until MISSION_ACK. A request that does not come
is asked for again by resending the last message. Exit code 0 on MAV_MISSION_ACCEPTED,
1 on refusal or silence, with a one-line message.
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
from pathlib import Path
from typing import Sequence

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil, mavwp  # noqa: E402

from gcs_scripts.link import (DEFAULT_CONNECT, HEARTBEAT_TIMEOUT_S, GcsLink,  # noqa: E402
                              LinkError, result_name)

__all__ = ["MissionUploadError", "load_mission", "rows_to_upload", "mission_item_int",
           "upload_mission", "main"]

mavlink = mavutil.mavlink
_GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                  mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
                  mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                  mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
_MISSION_FRAME = mavlink.MAV_FRAME_MISSION


class MissionUploadError(LinkError):
    """The mission upload was refused or not completed."""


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
