# budget.py - the simulator link's bandwidth: bytes per second each way, against a baud rate
"""What the HIL stream sends each way, and whether a serial line carries it.

A packet's size is its message's full payload plus MAVLink 2's 12 bytes of framing: the
codec cuts only trailing zero bytes, so that is the most a packet takes (an armed
HIL_ACTUATOR_CONTROLS ends in its mode byte, 128: it is never cut). The rates are the
link's as built at 250 frames a second: HIL_SENSOR every frame, HIL_GPS and
BATTERY_STATUS at their configured rates (10 Hz shipped), a TIMESYNC request with every
``TIMESYNC_EVERY``-th answer and its answer in the next frame, the autopilot's HEARTBEAT
at 1 Hz (wall clock), and the ground truth (HIL_STATE_QUATERNION) every frame on UDP
only: over a serial line it is not sent (the autopilot skips it unread; the simulator's
``--truth`` file keeps it). A serial line at B baud, 8N1, moves B / 10 bytes a second;
the stream may fill at most ``MAX_LINE_SHARE`` of it each way (the rest: the jitter of
a frame's bytes behind the one before, lockstep resends). In real time at ``--speed X``
everything but the heartbeat comes X times as often.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hilwire.codec import (_HEADER_LEN, _SPECS, BATTERY_STATUS, HEARTBEAT,
                           HIL_ACTUATOR_CONTROLS, HIL_GPS, HIL_SENSOR, HIL_STATE_QUATERNION,
                           TIMESYNC)

__all__ = ["FRAME_RATE_HZ", "BITS_PER_BYTE", "MAX_LINE_SHARE", "TIMESYNC_EVERY", "Flow",
           "packet_bytes", "to_autopilot", "to_simulator", "bytes_per_s", "lowest_baud",
           "baud_problem", "STANDARD_BAUDS"]

FRAME_RATE_HZ = 250.0        # sensor frames a second (sitl.server FRAME_US = 4000)
BITS_PER_BYTE = 10           # 8N1: a start bit, 8 data bits, a stop bit
MAX_LINE_SHARE = 0.8         # of a line's bytes per second the stream may use, each way
TIMESYNC_EVERY = 10          # answers per TIMESYNC request (25 Hz at 250 Hz)
HEARTBEAT_HZ = 1.0           # the autopilot's HEARTBEAT on the link (wall clock)
#: Rates a serial port commonly takes (termios' B... constants), for the refusal's hint.
STANDARD_BAUDS = (57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000,
                  1500000, 2000000, 3000000, 4000000)

_NAMES = {HEARTBEAT: "HEARTBEAT", HIL_ACTUATOR_CONTROLS: "HIL_ACTUATOR_CONTROLS",
          HIL_SENSOR: "HIL_SENSOR", HIL_GPS: "HIL_GPS",
          HIL_STATE_QUATERNION: "HIL_STATE_QUATERNION", BATTERY_STATUS: "BATTERY_STATUS",
          TIMESYNC: "TIMESYNC"}


def packet_bytes(msg_id: int) -> int:
    """The most a packet of `msg_id` takes on the wire [bytes]: full payload + framing."""
    return _SPECS[msg_id][1] + _HEADER_LEN + 2


@dataclass(frozen=True)
class Flow:
    """One message's share of one direction."""

    message: str
    packet_bytes: int
    rate_hz: float

    @property
    def bytes_per_s(self) -> float:
        return self.packet_bytes * self.rate_hz


def _flow(msg_id: int, rate_hz: float) -> Flow:
    return Flow(_NAMES[msg_id], packet_bytes(msg_id), rate_hz)


def to_autopilot(gps_hz: float = 10.0, battery_hz: float | None = 10.0,
                 truth: bool = False, speed: float = 1.0) -> tuple[Flow, ...]:
    """The simulator's stream: `battery_hz` None without a battery; `truth`: with the
    ground truth (UDP)."""
    flows = [_flow(HIL_SENSOR, FRAME_RATE_HZ * speed), _flow(HIL_GPS, gps_hz * speed)]
    if battery_hz:
        flows.append(_flow(BATTERY_STATUS, battery_hz * speed))
    flows.append(_flow(TIMESYNC, FRAME_RATE_HZ / TIMESYNC_EVERY * speed))
    if truth:
        flows.append(_flow(HIL_STATE_QUATERNION, FRAME_RATE_HZ * speed))
    return tuple(flows)


def to_simulator(speed: float = 1.0) -> tuple[Flow, ...]:
    """The autopilot's stream: one answer a frame, its TIMESYNC requests, its HEARTBEAT."""
    return (_flow(HIL_ACTUATOR_CONTROLS, FRAME_RATE_HZ * speed),
            _flow(TIMESYNC, FRAME_RATE_HZ / TIMESYNC_EVERY * speed),
            _flow(HEARTBEAT, HEARTBEAT_HZ))


def bytes_per_s(flows) -> float:
    return sum(f.bytes_per_s for f in flows)


def lowest_baud(*directions) -> int:
    """The lowest baud whose line carries every direction (tuples of flows) within
    MAX_LINE_SHARE."""
    return math.ceil(max(bytes_per_s(d) for d in directions) * BITS_PER_BYTE
                     / MAX_LINE_SHARE)


def baud_problem(baud: int, autopilot_bound, simulator_bound, speed: float = 1.0) -> str | None:
    """None when `baud` carries both directions; else one line saying why not, naming
    the rates (`autopilot_bound`, `simulator_bound`: the flows each way)."""
    need = lowest_baud(autopilot_bound, simulator_bound)
    if baud >= need:
        return None
    hint = next((b for b in STANDARD_BAUDS if b >= need), None)
    pace = f"{FRAME_RATE_HZ * speed:g} Hz" + (f" (x{speed:g})" if speed != 1.0 else "")
    return (f"{baud} baud (8N1: {baud / BITS_PER_BYTE:.0f} bytes/s) cannot carry the "
            f"simulator link: at {pace} it sends {bytes_per_s(autopilot_bound):.0f} "
            f"bytes/s to the autopilot and {bytes_per_s(simulator_bound):.0f} bytes/s to "
            f"the simulator, which may fill at most {MAX_LINE_SHARE:.0%} of the line: "
            f"{need} baud or more" + (f" (e.g. {hint})" if hint else ""))
