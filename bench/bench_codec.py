# bench_codec.py - hilwire against pymavlink: encode and decode of each hot HIL message
"""Time per message of the simulator link's codec, hilwire against pymavlink 2.4.50.

For each message, medians over repeated batches, taking turns (shared, noisy machines:
compare the ratios) of:
  encode   hilwire ``Encoder.<message>(...)`` against pymavlink building the message
           object and ``msg.pack(mav)`` (what sitl and the autopilot do per frame), and
           ``msg.pack(mav)`` of an object built once (pymavlink's packing alone)
  decode   hilwire ``Decoder.decode(packet)`` against ``mav.decode(bytearray(packet))``
           (what sim_link does) and ``mav.parse_buffer(packet)`` (pymavlink's parser)
plus one whole sensor frame (HIL_GPS + BATTERY_STATUS + HIL_SENSOR in one datagram),
encoded and parsed.

    python -m bench.bench_codec --out runs/bench_codec.json
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from bench.output import publish
from hilwire import (BATTERY_STATUS, HIL_ACTUATOR_CONTROLS, HIL_GPS, HIL_SENSOR,
                     HIL_STATE_QUATERNION, Decoder, Encoder)

REPEATS = 7
CALLS = 5000

# Field values as the simulator and the autopilot send them (hover near PX4's home).
VALUES = {
    HIL_SENSOR: (mavlink.MAVLink_hil_sensor_message, "hil_sensor", (
        12_345_678, 0.0123, -0.0456, -9.8071, 0.0012, -0.0008, 0.0003, 0.2151, 0.0071,
        0.4246, 955.52, 0.0, 488.03, 25.0, 0x1FFF, 0)),
    HIL_GPS: (mavlink.MAVLink_hil_gps_message, "hil_gps", (
        12_345_678, 3, 473977420, 85455940, 488020, 30, 50, 2, 1, -2, 0, 65535, 12)),
    BATTERY_STATUS: (mavlink.MAVLink_battery_status_message, "battery_status", (
        0, 0, 1, 32767, [16412] + [65535] * 9, 1523, 312, 1705, 87, 1620, 0, [0, 0, 0, 0],
        0, 0)),
    HIL_STATE_QUATERNION: (mavlink.MAVLink_hil_state_quaternion_message,
                           "hil_state_quaternion", (
        12_345_678, [0.99999, 0.0012, -0.0021, 0.0034], 0.0011, -0.0007, 0.0002, 473977420,
        85455940, 488020, 1, -2, 0, 2, 2, 1, -3, -1000)),
    HIL_ACTUATOR_CONTROLS: (mavlink.MAVLink_hil_actuator_controls_message,
                            "hil_actuator_controls", (
        12_345_678, [0.6123, 0.6098, 0.6131, 0.6087] + [0.0] * 12, 128, 0)),
}


def medians_us(fns: dict, calls: int, repeats: int) -> dict:
    """Median over `repeats` batches of the mean time of one call [us], per function.

    The batches take turns (one of each function per round), so that a load that comes
    and goes on a shared machine falls on all of them alike and the ratios hold.
    """
    samples = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            samples[name].append((time.perf_counter() - t0) / calls * 1e6)
    return {name: statistics.median(s) for name, s in samples.items()}


def bench_message(mid: int, calls: int, repeats: int) -> dict:
    cls, method, values = VALUES[mid]
    enc = getattr(Encoder(1, 51), method)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)
    msg = cls(*values)
    packet = enc(*values)
    assert packet == msg.pack(mav), "hilwire and pymavlink disagree: run the tests"
    dec, rx = Decoder(), mavlink.MAVLink(None)
    fig = {"payload_bytes": packet[1]}
    fig.update(medians_us({
        "encode_hilwire_us": lambda: enc(*values),
        "encode_pymavlink_us": lambda: cls(*values).pack(mav),
        "pack_pymavlink_us": lambda: msg.pack(mav),
        "decode_hilwire_us": lambda: dec.decode(packet),
        "decode_pymavlink_us": lambda: rx.decode(bytearray(packet)),
        "parse_buffer_pymavlink_us": lambda: rx.parse_buffer(packet),
    }, calls, repeats))
    assert dec.refused == 0 and rx.total_receive_errors == 0
    fig["encode_ratio"] = fig["encode_pymavlink_us"] / fig["encode_hilwire_us"]
    fig["decode_ratio"] = fig["decode_pymavlink_us"] / fig["decode_hilwire_us"]
    return fig


def bench_frame(calls: int, repeats: int) -> dict:
    """A GPS frame as sitl sends it: HIL_GPS, BATTERY_STATUS, HIL_SENSOR in one datagram."""
    order = (HIL_GPS, BATTERY_STATUS, HIL_SENSOR)
    enc = Encoder(1, 51)
    encoders = [(getattr(enc, VALUES[m][1]), VALUES[m][2]) for m in order]
    classes = [(VALUES[m][0], VALUES[m][2]) for m in order]
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)
    datagram = b"".join(e(*v) for e, v in encoders)
    dec, rx = Decoder(), mavlink.MAVLink(None)
    assert [m for m, _ in dec.parse(datagram)] == list(order)
    fig = medians_us({
        "encode_hilwire_us": lambda: b"".join(e(*v) for e, v in encoders),
        "encode_pymavlink_us": lambda: b"".join(c(*v).pack(mav) for c, v in classes),
        "parse_hilwire_us": lambda: dec.parse(datagram),
        "parse_buffer_pymavlink_us": lambda: rx.parse_buffer(datagram),
    }, calls, repeats)
    fig["encode_ratio"] = fig["encode_pymavlink_us"] / fig["encode_hilwire_us"]
    fig["parse_ratio"] = fig["parse_buffer_pymavlink_us"] / fig["parse_hilwire_us"]
    return fig


def run(calls: int = CALLS, repeats: int = REPEATS) -> dict:
    messages = {VALUES[mid][0].msgname: bench_message(mid, calls, repeats) for mid in VALUES}
    frame = bench_frame(calls, repeats)
    print(f"{'message':22s} {'bytes':>5s} | {'encode us: hilwire':>18s} {'pymavlink':>9s} "
          f"{'(pack)':>7s} {'x':>5s} | {'decode us: hilwire':>18s} {'pymavlink':>9s} "
          f"{'(parse)':>7s} {'x':>5s}")
    for name, f in messages.items():
        print(f"{name:22s} {f['payload_bytes']:5d} | {f['encode_hilwire_us']:18.2f} "
              f"{f['encode_pymavlink_us']:9.2f} {f['pack_pymavlink_us']:7.2f} "
              f"{f['encode_ratio']:5.1f} | {f['decode_hilwire_us']:18.2f} "
              f"{f['decode_pymavlink_us']:9.2f} {f['parse_buffer_pymavlink_us']:7.2f} "
              f"{f['decode_ratio']:5.1f}")
    print(f"{'GPS frame (3 msgs)':22s} {'':5s} | {frame['encode_hilwire_us']:18.2f} "
          f"{frame['encode_pymavlink_us']:9.2f} {'':7s} {frame['encode_ratio']:5.1f} | "
          f"{frame['parse_hilwire_us']:18.2f} {frame['parse_buffer_pymavlink_us']:9.2f} "
          f"{'':7s} {frame['parse_ratio']:5.1f}   (parse: hilwire parse vs parse_buffer)")
    sensor, act = messages["HIL_SENSOR"], messages["HIL_ACTUATOR_CONTROLS"]
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "repeats": repeats,
        "calls_per_batch": calls,
        "hil_sensor_encode_us": sensor["encode_hilwire_us"],
        "hil_sensor_encode_ratio": sensor["encode_ratio"],
        "hil_sensor_decode_us": sensor["decode_hilwire_us"],
        "hil_sensor_decode_ratio": sensor["decode_ratio"],
        "hil_actuator_controls_encode_us": act["encode_hilwire_us"],
        "hil_actuator_controls_decode_us": act["decode_hilwire_us"],
        "gps_frame_parse_us": frame["parse_hilwire_us"],
        "messages": messages,
        "gps_frame": frame,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench_codec.json"))
    parser.add_argument("--calls", type=int, default=CALLS, help="calls per batch")
    parser.add_argument("--repeats", type=int, default=REPEATS,
                        help="batches (the median is taken; at least 7)")
    args = parser.parse_args(argv)
    if args.repeats < 7 or args.calls < 1:
        parser.error("--repeats must be at least 7 and --calls at least 1")
    publish(run(args.calls, args.repeats), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
