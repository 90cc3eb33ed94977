# __main__.py - command line of the simulator: python -m sitl
"""``python -m sitl [--config DIR] [--speed X|--lockstep] [--sensors perfect|rtk|gps]
[--seed N] [--instance N] [--truth FILE] [--hold-disarmed-after T] [--stage-times FILE]
[--fault KIND@T[+DUR] ...] [--link-loss P] [--link-delay-ms D[:J]] [--wind N,E,D]
[--turbulence none|light|moderate|severe] [--aero] [--mass-scale K] [--inertia-scale K]
[--thrust-scale K] [--motor-tau-s T] [--bind HOST [--allow-remote] | --link
serial:DEVICE:BAUD]``

Binds UDP 127.0.0.1:(4560 + N) (``--bind HOST``: another address; beyond loopback
only with ``--allow-remote``), or opens ``--link serial:DEVICE:BAUD`` (PX4's HITL over
USB or a UART; a baud that cannot carry the stream exits 2), waits for the autopilot's
HEARTBEAT, then serves sensor frames, one datagram each (HIL_GPS, BATTERY_STATUS,
HIL_SENSOR, HIL_STATE_QUATERNION, the last not over a serial link:
docs/mavlink_interface.md, "Simulator link"). With
``--stage-times FILE`` it writes at exit where each frame's time went (dynamics, sensors,
encode, socket, truth: medians and p99 in microseconds, `sitl.server.StageTimes`). The
vehicle and its battery come from
``DIR/vehicle.toml`` ([paper], [motors], [airframe], [battery]; [aero] only with wind,
turbulence or ``--aero``), the sensors from
``DIR/sensors.toml``. With
``--hold-disarmed-after T`` (lockstep only) the clock stands still from simulated time
T on while the autopilot is disarmed (see `sitl.server`). ``--fault``, ``--link-loss`` and
``--link-delay-ms`` inject faults, seeded by ``--seed``, in simulated time (`sitl.faults`
says what each does). ``--wind``, ``--turbulence`` and ``--aero`` fly the plant with the
drag model of ``DIR/vehicle.toml [aero]``; the mismatch flags fly a vehicle other than the
configured one (`sitl.wind`); the autopilot, reading the config unchanged, never knows.
Without any of them the plant is the paper's. Logs go to stderr.
Exit status: 0 after SIGTERM/SIGINT or when the autopilot has fallen silent, 1 when
the port is taken (or the serial port cannot be opened) or the truth or stage-times file
cannot be created, 2 for a bad command line or config file (a mismatch the rotors cannot
hover is one, a non-loopback --bind without --allow-remote another, a serial baud too
slow for the stream a third).
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from pathlib import Path

from autopilot.config import CONFIG_DIR, ConfigError
from hilwire.serial_port import parse_serial_url
from sitl.faults import FaultSpecError, parse_fault, parse_link_delay, parse_link_loss
from sitl.server import MAX_INSTANCE, ServerOptions, serve
from sitl.wind import (TURBULENCE_LEVELS, Mismatch, World, WorldSpecError, parse_motor_tau,
                       parse_scale, parse_wind)

__all__ = ["main", "parse_args"]


def _checked(cast, ok, requirement: str):
    """An argparse type: `cast` the text, then insist on ``ok(value)``."""
    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and ok(value)):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
        return value
    return parse


_positive = _checked(float, lambda v: v > 0.0, "a positive finite number")
_non_negative = _checked(float, lambda v: v >= 0.0, "a finite number >= 0")
_instance = _checked(int, lambda v: 0 <= v <= MAX_INSTANCE,
                     f"in 0..{MAX_INSTANCE} (system id N+1 is one byte)")
_port = _checked(int, lambda v: 1 <= v <= 65535, "a UDP port in 1..65535")


def _serial_link(text: str):
    """--link: serial:DEVICE:BAUD (the only other link than the UDP default)."""
    try:
        return parse_serial_url(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _spec(parse):
    """An argparse type from a `sitl.faults` or `sitl.wind` parser (its FaultSpecError or
    WorldSpecError says why)."""
    def typed(text: str):
        try:
            return parse(text)
        except (FaultSpecError, WorldSpecError) as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    typed.__name__ = parse.__name__   # argparse names the type in some messages
    return typed


_FAULT_HELP = (
    "inject a fault, repeatable. T, DUR: simulated seconds from the clock start; active "
    "on the frames with T <= t < T+DUR (without +DUR: to the end). KIND: gps-loss (no "
    "HIL_GPS), gps-glitch (the GPS position jumps 20 m horizontally, on a bearing drawn "
    "from --seed), baro-loss, mag-loss (the sensor's fields_updated bits cleared, its "
    "fields stale), imu-nan (accel and gyro NaN), motor:I:EFF (rotor I = 1 front, 2 left, "
    "3 back, 4 right gives EFF in [0, 1] of its thrust and reaction torque), battery:PCT "
    "(at T the remaining charge drops to PCT %% in [0, 100]; no +DUR). E.g. "
    "--fault gps-loss@20+5 --fault motor:1:0.6@30")


def parse_args(argv: list[str] | None = None) -> ServerOptions:
    """The command line as `ServerOptions` (argparse exits with status 2 on errors)."""
    # the installed command (quadpilot-...) names itself; `python -m` runs show that form
    invoked = os.path.basename(sys.argv[0])
    parser = argparse.ArgumentParser(
        prog=invoked if invoked.startswith("quadpilot-") else "python -m sitl",
        description="quadpilot simulator: the paper's quadrotor plant and sensors behind "
                    "PX4's simulator MAVLink API (UDP 127.0.0.1:4560+N, or a serial "
                    "port).")
    parser.add_argument("--config", type=Path, default=CONFIG_DIR, metavar="DIR",
                        help="folder with vehicle.toml and sensors.toml (default: %(default)s)")
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument("--speed", type=_positive, metavar="X",
                        help="real-time mode: pace the simulation to X times the wall clock")
    timing.add_argument("--lockstep", action="store_true",
                        help="step only on the autopilot's answers (the default)")
    parser.add_argument("--sensors", default="perfect", metavar="perfect|rtk|gps",
                        help="sensor profile, a [profiles.NAME] of sensors.toml "
                             "(default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="N",
                        help="sensor-noise seed (default: 0)")
    parser.add_argument("--instance", type=_instance, default=0, metavar="N",
                        help="instance N: port 4560+N, system id N+1 (default: 0)")
    parser.add_argument("--truth", type=Path, metavar="FILE",
                        help="write the true state to this CSV, one row per sensor frame")
    parser.add_argument("--hold-disarmed-after", type=_non_negative, metavar="T",
                        help="lockstep only: from simulated time T [s] on, advance the clock "
                             "only while the autopilot's answers carry the armed bit; while "
                             "held, resend the current frame every 20 ms. Ground-station "
                             "commands sent meanwhile (arm, mission start) then take effect "
                             "on the held frame, and the clock stops again on the frame the "
                             "autopilot disarms on, so a flight with the same seed gives the "
                             "same truth file, byte for byte (default: off)")
    parser.add_argument("--stage-times", type=Path, metavar="FILE",
                        help="at exit, write per-stage timings of the frames (dynamics, "
                             "sensors, encode, socket, truth: median, p99 [us], counts) "
                             "and the simulator's CPU per frame to this JSON file")
    parser.add_argument("--fault", type=_spec(parse_fault), action="append", default=[],
                        metavar="KIND@T[+DUR]", help=_FAULT_HELP)
    parser.add_argument("--link-loss", type=_spec(parse_link_loss), default=0.0, metavar="P",
                        help="drop each datagram on the simulator link, each way, with "
                             "probability P in [0, 1) (seeded by --seed; counted in the exit "
                             "line). In lockstep the resend after 20 ms carries the flight "
                             "through (default: 0)")
    parser.add_argument("--link-delay-ms", type=_spec(parse_link_delay), metavar="D[:J]",
                        help="real time only (--speed): hold back each datagram on the "
                             "simulator link, each way, by D +- J ms (uniform, seeded by "
                             "--seed, 0 <= J <= D), order kept: a later datagram never "
                             "overtakes an earlier one (default: none)")
    world = parser.add_argument_group(
        "the world and model mismatch",
        "The simulator's alone: the autopilot reads config/ unchanged and learns of these "
        "only through its sensors. With --wind, --turbulence (other than none) or --aero "
        "the plant carries an aerodynamic drag model on the air-relative velocity (rotor "
        "drag and airframe drag, the coefficients of vehicle.toml [aero]); without any of "
        "the three it is the paper's plant, unchanged (no drag), so every existing figure "
        "and truth file stays the same.")
    world.add_argument("--wind", type=_spec(parse_wind), metavar="N,E,D",
                       help="mean wind: the air's velocity over ground [m/s, NED], constant "
                            "in time and height, e.g. --wind 5,0,0 (air moving north). Turns "
                            "the drag model on (also with 0,0,0). A negative first component "
                            "needs the = form: --wind=-5,0,0")
    world.add_argument("--turbulence", choices=TURBULENCE_LEVELS, default="none",
                       help="Dryden turbulence on top of the mean wind, MIL-F-8785C "
                            "low-altitude intensities and scales at the vehicle's height "
                            "(W20 15, 30, 45 kt), seeded by --seed; other than none it turns "
                            "the drag model on (default: %(default)s)")
    world.add_argument("--aero", action="store_true",
                       help="the drag model in still air (what --wind 0,0,0 also gives)")
    world.add_argument("--mass-scale", type=_spec(parse_scale), default=1.0, metavar="K",
                       help="fly a vehicle of K times the configured mass, K > 0 "
                            "(default: 1)")
    world.add_argument("--inertia-scale", type=_spec(parse_scale), default=1.0, metavar="K",
                       help="K times all three principal moments of inertia, K > 0 "
                            "(default: 1)")
    world.add_argument("--thrust-scale", type=_spec(parse_scale), default=1.0, metavar="K",
                       help="K times every rotor's thrust coefficient cT (cQ unchanged), "
                            "K > 0 (default: 1)")
    world.add_argument("--motor-tau-s", type=_spec(parse_motor_tau), metavar="T",
                       help="the motors' time constant T in (0, 1] s instead of "
                            "vehicle.toml's (default: as configured)")
    link = parser.add_argument_group(
        "the link",
        "UDP on 127.0.0.1 by default. The simulator link is never signed: an address beyond "
        "this machine's loopback lets whoever reaches it take the autopilot's place.")
    link.add_argument("--bind", metavar="HOST",
                      help="the UDP address to bind (port 4560+N); one that is not "
                           "loopback (127.x) needs --allow-remote (default: 127.0.0.1)")
    link.add_argument("--allow-remote", action="store_true",
                      help="let --bind take an address other machines can reach")
    link.add_argument("--link", type=_serial_link, metavar="serial:DEVICE:BAUD",
                      help="serve the autopilot over this serial port instead of UDP "
                           "(raw 8N1, e.g. serial:/dev/ttyACM0:921600): one byte stream, "
                           "the ground truth not sent; a baud that cannot carry the 250 Hz "
                           "stream (x --speed) with 20 %% to spare is refused")
    # Undocumented, for tests: a port instead of 4560 + N (parallel test runs each take a
    # free one), and the wall seconds of autopilot silence before the idle exit.
    parser.add_argument("--port", type=_port, help=argparse.SUPPRESS)
    parser.add_argument("--idle-exit", type=_positive, help=argparse.SUPPRESS)
    a = parser.parse_args(argv)
    if a.hold_disarmed_after is not None and a.speed is not None:
        parser.error("--hold-disarmed-after needs lockstep: with --speed the clock follows "
                     "the wall clock and cannot be held")
    if a.link_delay_ms is not None and a.speed is None:
        parser.error("--link-delay-ms needs real time (--speed X): in lockstep the clock "
                     "waits for each answer, so a delay would only slow the wall clock and "
                     "change nothing the autopilot sees")
    if a.seed < 0:
        parser.error(f"--seed must be >= 0 (numpy seeds are non-negative), got {a.seed}")
    if a.link is not None and a.bind is not None:
        parser.error("--bind is for the UDP link, not --link serial:...")
    try:
        return _options(a)
    except ValueError as e:    # what ServerOptions refuses (--bind beyond loopback, ...)
        parser.error(str(e))


def _options(a: argparse.Namespace) -> ServerOptions:
    return ServerOptions(config_dir=a.config, speed=a.speed, sensors=a.sensors, seed=a.seed,
                         instance=a.instance, truth=a.truth, idle_exit_s=a.idle_exit,
                         port_override=a.port, hold_disarmed_after_s=a.hold_disarmed_after,
                         stage_times=a.stage_times, faults=tuple(a.fault),
                         link_loss=a.link_loss, link_delay=a.link_delay_ms,
                         world=World(wind_ned_m_s=a.wind, turbulence=a.turbulence,
                                     aero=a.aero,
                                     mismatch=Mismatch(a.mass_scale, a.inertia_scale,
                                                       a.thrust_scale, a.motor_tau_s)),
                         bind=a.bind or "127.0.0.1", allow_remote=a.allow_remote,
                         serial=a.link)


def main(argv: list[str] | None = None) -> int:
    """Run the simulator; returns the process exit status."""
    logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="sitl: %(message)s")
    options = parse_args(argv)
    try:
        return serve(options)
    except ConfigError as e:
        logging.getLogger("sitl").error("%s", e)
        return 2


if __name__ == "__main__":
    sys.exit(main())
