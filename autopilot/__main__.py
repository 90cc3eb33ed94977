# __main__.py - `python -m autopilot`: the autopilot process
"""Command line: python -m autopilot [--config DIR] [--sim URL] [--gcs URL ...] [--estimator NAME]
[--estimator-tuning NAME] [--controller lqr|lqi|pid] [--[no-]disturbance-ff] [--instance N] [--params FILE]
[--stage-times FILE] [--signing-key FILE]
[--log DIR [--log-file-mb MB] [--log-max-mb MB]] [--sim-bind HOST] [--allow-remote]

Parameters set from a ground station persist in --params (default: one file per instance
under $XDG_STATE_HOME/quadpilot, ~/.local/state/quadpilot when unset); the config files
give every value the file does not.

One autopilot per vehicle (`autopilot.instance_lock`), taken at the start before anything
is bound or sent: the process holds its parameter file's lock (``params.txt.lock`` beside
it), and on its instance's own simulator link (no --sim) the instance's lock as well
(``autopilot.lock`` in the instance's state folder, where the default parameter file is:
so a spawned flight's autopilot with its own --params still meets one left running). A
second one exits with status 1 naming the instance and the PID that holds it. A UDP input
(``--gcs udpin:...``) taken by another process is refused the same way.

MAVLink 2 signing on the ground-station links (``autopilot.links.signing``): with
--signing-key FILE, or without it when ``signing.key`` exists beside the parameter file,
every ground-station packet is signed and only signed ones are taken. The key file
(one line: 64 hex digits, or a passphrase) must be the owner's alone (``chmod 600``):
anything else stops the start with status 2, naming the file, never the key. A key set
by SETUP_SIGNING is kept in the same file.

--log DIR: a tlog of every packet sent and received on every link (``autopilot.onboard_log``,
docs/onboard_log.md), a new set of files at each start, rotated and capped; a folder that
cannot be written stops the start with status 2.

Links (docs/mavlink_interface.md, "Transports"): --sim udp:HOST:PORT or serial:DEVICE:BAUD
(a baud too slow for the stream stops the start with status 2); --sim-bind HOST, the
simulator link's local address (127.0.0.1 for a simulator on loopback). A link that binds
or sends beyond this machine's loopback needs --allow-remote (status 2 otherwise, before
anything is bound; with it a warning: the simulator link is never signed, the
ground-station links only with --signing-key). A serial port that cannot be opened, or
an address that cannot be bound, stops the start with status 1."""
from __future__ import annotations

import argparse
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

# Only what the lock needs is imported here: the flight code (numba, scipy, pymavlink:
# ~3 s) after it, so that a second autopilot refuses at once.
from autopilot.config import CONFIG_DIR
from autopilot.instance_lock import InstanceLocked, acquire, instance_state_dir


#: The onboard log's limits for a companion's SD card (docs/onboard_log.md): a flight logs
#: 80 kB per simulated second (measured), so in real time a 50 MB file is ~10 min and
#: 1000 MB ~3.5 h (ten 20-minute flights), an eighth of the smallest card shipped (8 GB).
DEFAULT_LOG_FILE_MB = 50.0
DEFAULT_LOG_MAX_MB = 1000.0


def default_params_path(instance: int) -> Path:
    """Where instance N keeps its parameters: a per-user state folder, as a tool does."""
    return instance_state_dir(instance) / "params.txt"


def lock_path(params_path: Path) -> Path:
    """The autopilot's lock: its parameter file's, beside it."""
    return params_path.with_name(params_path.name + ".lock")


def _with_disturbance_ff(controller, on: bool | None):
    """The controller config, with the observer's feedforward on or off as asked (None:
    as the file has it)."""
    return controller if on is None else replace(controller, disturbance_feedforward=on)


def main(argv=None) -> int:
    # the installed command (quadpilot-...) names itself; `python -m` runs show that form
    invoked = os.path.basename(sys.argv[0])
    parser = argparse.ArgumentParser(
        prog=invoked if invoked.startswith("quadpilot-") else "python -m autopilot",
        description=("quadpilot autopilot: estimator, LQR and mixer behind PX4's simulator "
                     "API, serving ground stations over MAVLink"))
    parser.add_argument("--config", type=Path, default=CONFIG_DIR,
                        help="folder with vehicle.toml, controller.toml, estimator.toml")
    parser.add_argument("--sim", default=None,
                        help="simulator link, udp:HOST:PORT or serial:DEVICE:BAUD (PX4's "
                             "HITL; a baud that cannot carry the 250 Hz stream is refused) "
                             "(default udp:127.0.0.1:4560+N)")
    parser.add_argument("--gcs", action="append", default=None, metavar="URL",
                        help="ground-station link, any pymavlink connection string or "
                             "serial:DEVICE:BAUD; repeatable (default udpout:127.0.0.1:14550 "
                             "and :14540+N)")
    parser.add_argument("--sim-bind", default=None, metavar="HOST",
                        help="local address of the UDP simulator link (default: 127.0.0.1 "
                             "when the simulator is on loopback; otherwise it must be given)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="let links bind or send beyond this machine's loopback (a "
                             "--sim-bind or --gcs host that is not 127.x): the simulator link "
                             "is never signed, the ground-station links only with "
                             "--signing-key")
    parser.add_argument("--estimator", default=None, metavar="NAME",
                        help="estimator to fly on, ekf or complementary (default: "
                             "estimator.toml's type)")
    parser.add_argument("--estimator-tuning", default=None, metavar="NAME",
                        help="fly the estimator with estimator.toml's [tuning.NAME] noise "
                             "figures, the sensors' own (default: the file's [ekf], the "
                             "simulator's default IMU); fly_circle --spawn --sensors NAME "
                             "passes it when the file has one")
    parser.add_argument("--controller", default=None, choices=("lqr", "lqi", "pid"),
                        help="the law: lqr, the paper's (redesigned for a late loop); "
                             "lqi, with integrators of the position error; pid, the "
                             "baseline cascade built as PX4 builds it (default: "
                             "controller.toml's type)")
    parser.add_argument("--disturbance-ff", action=argparse.BooleanOptionalAction,
                        default=None,
                        help="fly the law with (or without) the disturbance observer's "
                             "feedforward: the acceleration the accelerometer measures "
                             "beyond the model's (a wind's drag, a wrong mass) cancelled "
                             "(default: controller.toml's feedforward.disturbance)")
    parser.add_argument("--instance", type=int, default=0,
                        help="vehicle instance N: system id N+1, ports as PX4 SITL")
    parser.add_argument("--params", type=Path, default=None, metavar="FILE",
                        help="persisted parameters, NAME VALUE lines (default: "
                             "~/.local/state/quadpilot/instance_N/params.txt)")
    parser.add_argument("--stage-times", type=Path, default=None, metavar="FILE",
                        help="write where each control cycle's time went (JSON) at exit")
    parser.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                        help="MAVLink 2 signing key of the ground-station links: one line, "
                             "64 hex digits or a passphrase (its SHA-256, as MAVProxy's "
                             "'signing key'), mode 0600; SETUP_SIGNING writes it (default: "
                             "signing.key beside the parameter file, used if it exists)")
    parser.add_argument("--log", type=Path, default=None, metavar="DIR",
                        help="write a tlog of every packet sent and received on every link "
                             "into DIR: one file per link, a new set at each start")
    parser.add_argument("--log-file-mb", type=float, default=DEFAULT_LOG_FILE_MB, metavar="MB",
                        help="--log: begin the next set before a file would pass MB "
                             "(default %(default)g)")
    parser.add_argument("--log-max-mb", type=float, default=DEFAULT_LOG_MAX_MB, metavar="MB",
                        help="--log: delete the oldest sets while the folder's pass MB "
                             "(default %(default)g)")
    args = parser.parse_args(argv)
    if not 0 <= args.instance < 100:
        parser.error("--instance must be 0..99")
    if not 0 < args.log_file_mb <= args.log_max_mb:
        parser.error("--log-file-mb must be above 0 and at most --log-max-mb")
    params_path = args.params or default_params_path(args.instance)
    # First: a second autopilot of this vehicle must not bind, send or write anything.
    # The instance's lock only on its own simulator link: a process given --sim (a test,
    # a relay) is not the instance's vehicle, and must not meet a user's flight.
    paths = [lock_path(params_path)]
    if args.sim is None:
        paths.insert(0, instance_state_dir(args.instance) / "autopilot.lock")
    locks = []
    for path in paths:
        try:
            locks.append(acquire("autopilot", args.instance, path))
        except InstanceLocked as e:
            print(f"autopilot: {e}", file=sys.stderr)
            return 1
        except OSError as e:
            print(f"autopilot: cannot take the lock {path}: {e.strerror or e}",
                  file=sys.stderr)
            return 1

    # The key before the flight code too: a key file open to others stops the start now.
    from autopilot.links import signing
    key_path = args.signing_key or params_path.with_name(signing.KEY_FILE_NAME)
    signing_key = None
    if args.signing_key is not None or key_path.exists():
        try:
            signing_key = signing.load_key(key_path)
        except signing.SigningKeyError as e:
            print(f"autopilot: {e}", file=sys.stderr)
            return 2

    # pymavlink's mavutil loads the dialect this names at its import ("all" when unset:
    # 7 MB and 0.1 s of message classes); the autopilot speaks common (links/mavlink.py)
    os.environ.setdefault("MAVLINK_DIALECT", "common")
    from autopilot import parameters
    from autopilot.app import Autopilot, AutopilotConfig
    from autopilot.config import ConfigError
    from autopilot.control.config import load_controller
    from autopilot.control.lqr import UnstableLoopError
    from autopilot import native
    from autopilot.control import control_native
    from autopilot.estimation import ekf_native
    from autopilot.estimation.ekf import EkfConfig
    from autopilot.estimation.select import ESTIMATORS, load_estimator_config
    from autopilot.links.gcs_link import default_gcs_urls
    from autopilot.links.mavlink import (LinkRefused, LinkUnavailable, PortInUse,
                                         refuse_remote_gcs, remote_warning,
                                         serial_telemetry_warning)
    from autopilot.onboard_log import LogConfig, OnboardLogError
    from autopilot.vehicle.params import load_vehicle
    if args.estimator is not None and args.estimator not in ESTIMATORS:
        parser.error(f"argument --estimator: invalid choice: {args.estimator!r} "
                     f"(choose from {', '.join(map(repr, sorted(ESTIMATORS)))})")
    if args.allow_remote:   # said before anything is bound
        print(f"autopilot: {remote_warning(signing_key is not None)}", file=sys.stderr)
    persisted: dict[str, float] = {}
    if args.stage_times is not None:   # a path that cannot be written fails now, not at exit
        try:
            args.stage_times.touch()
        except OSError as e:
            print(f"autopilot: cannot write the stage-times file {args.stage_times}: "
                  f"{e.strerror or e}", file=sys.stderr)
            return 2
    try:
        defaults = parameters.defaults(args.config)
        persisted, warnings = parameters.load(params_path)
        for warning in warnings:
            print(f"autopilot: {warning}", file=sys.stderr)
        values = {**defaults, **persisted}
        cfg = AutopilotConfig(
            vehicle=parameters.vehicle_params(load_vehicle(args.config / "vehicle.toml"), values),
            controller=parameters.controller_config(_with_disturbance_ff(
                load_controller(args.config / "controller.toml", args.controller),
                args.disturbance_ff), values),
            estimator=load_estimator_config(args.config / "estimator.toml", args.estimator,
                                            args.estimator_tuning),
            sim_url=args.sim or f"udp:127.0.0.1:{4560 + args.instance}",
            gcs_urls=args.gcs or default_gcs_urls(args.instance),
            system_id=args.instance + 1,
            param_defaults=defaults, params_persisted=persisted, params_path=params_path,
            stage_times=args.stage_times, signing_key=signing_key, signing_key_path=key_path,
            log=None if args.log is None else LogConfig(
                args.log, int(args.log_file_mb * 1e6), int(args.log_max_mb * 1e6)),
            sim_bind=args.sim_bind, allow_remote=args.allow_remote)
        refuse_remote_gcs(cfg.gcs_urls, args.allow_remote)   # before any link is bound
        autopilot = Autopilot(cfg)
    except (PortInUse, LinkUnavailable) as e:
        print(f"autopilot: {e.strerror}", file=sys.stderr)
        return 1
    except LinkRefused as e:
        print(f"autopilot: {e}", file=sys.stderr)
        return 2
    except OnboardLogError as e:
        print(f"autopilot: {e.strerror}", file=sys.stderr)
        return 2
    except (ConfigError, UnstableLoopError, ValueError) as e:
        where = f" (with the parameters in {params_path})" if persisted else ""
        print(f"autopilot: {e}{where}", file=sys.stderr)
        return 2

    def stop(*_):
        autopilot.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    for url in cfg.gcs_urls:
        if url.startswith("serial:") and (warning := serial_telemetry_warning(url)):
            print(f"autopilot: warning: {warning}", file=sys.stderr)
    builds = {"control frame's": control_native.BUILD}
    if isinstance(cfg.estimator, EkfConfig):
        builds["EKF's"] = ekf_native.BUILD
    for whose, build in builds.items():
        if build != native.AHEAD_OF_TIME:
            # said because it costs the companion ~115 MB and 0.6 s of the start
            # (docs/companion.md)
            print(f"autopilot: warning: the {whose} kernels run on {build}", file=sys.stderr)
    print(f"autopilot: system {cfg.system_id}, simulator {cfg.sim_url}, "
          f"ground stations {', '.join(cfg.gcs_urls)}, parameters {params_path}, "
          + (f"estimator tuning {args.estimator_tuning}, " if args.estimator_tuning else "")
          + "signing "
          + (f"on (key file {key_path})" if signing_key else "off") + ", log "
          + (autopilot.log.describe() if autopilot.log else "off"), file=sys.stderr)
    try:
        autopilot.run()
    finally:
        autopilot.close()
        for lock in locks:   # after the sockets: the next autopilot finds them closed
            lock.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
