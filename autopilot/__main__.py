# __main__.py - `python -m autopilot`: the autopilot process
"""Command line: python -m autopilot [--config DIR] [--sim URL] [--gcs URL ...] [--estimator NAME]
[--instance N] [--params FILE] [--stage-times FILE]

Parameters set from a ground station persist in --params (default: one file per instance
under $XDG_STATE_HOME/quadpilot, ~/.local/state/quadpilot when unset); the config files
give every value the file does not."""
from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from autopilot.app import Autopilot, AutopilotConfig
from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.control.config import load_controller
from autopilot.control.lqr import UnstableLoopError
from autopilot.estimation.select import ESTIMATORS, load_estimator_config
from autopilot.links.gcs_link import default_gcs_urls
from autopilot import parameters
from autopilot.vehicle.params import load_vehicle


def default_params_path(instance: int) -> Path:
    """Where instance N keeps its parameters: a per-user state folder, as a tool does."""
    state = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(state) / "quadpilot" / f"instance_{instance}" / "params.txt"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autopilot", description=(
        "quadpilot autopilot: estimator, LQR and mixer behind PX4's simulator API, "
        "serving ground stations over MAVLink"))
    parser.add_argument("--config", type=Path, default=CONFIG_DIR,
                        help="folder with vehicle.toml, controller.toml, estimator.toml")
    parser.add_argument("--sim", default=None,
                        help="simulator link, udp:HOST:PORT (default udp:127.0.0.1:4560+N)")
    parser.add_argument("--gcs", action="append", default=None, metavar="URL",
                        help="ground-station link, any pymavlink connection string; "
                             "repeatable (default udpout:127.0.0.1:14550 and :14540+N)")
    parser.add_argument("--estimator", choices=sorted(ESTIMATORS), default=None,
                        help="estimator to fly on (default: estimator.toml's type)")
    parser.add_argument("--instance", type=int, default=0,
                        help="vehicle instance N: system id N+1, ports as PX4 SITL")
    parser.add_argument("--params", type=Path, default=None, metavar="FILE",
                        help="persisted parameters, NAME VALUE lines (default: "
                             "~/.local/state/quadpilot/instance_N/params.txt)")
    parser.add_argument("--stage-times", type=Path, default=None, metavar="FILE",
                        help="write where each control cycle's time went (JSON) at exit")
    args = parser.parse_args(argv)
    if not 0 <= args.instance < 100:
        parser.error("--instance must be 0..99")
    params_path = args.params or default_params_path(args.instance)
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
            controller=parameters.controller_config(
                load_controller(args.config / "controller.toml"), values),
            estimator=load_estimator_config(args.config / "estimator.toml", args.estimator),
            sim_url=args.sim or f"udp:127.0.0.1:{4560 + args.instance}",
            gcs_urls=args.gcs or default_gcs_urls(args.instance),
            system_id=args.instance + 1,
            param_defaults=defaults, params_persisted=persisted, params_path=params_path,
            stage_times=args.stage_times)
        autopilot = Autopilot(cfg)
    except (ConfigError, UnstableLoopError, ValueError) as e:
        where = f" (with the parameters in {params_path})" if persisted else ""
        print(f"autopilot: {e}{where}", file=sys.stderr)
        return 2

    def stop(*_):
        autopilot.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(f"autopilot: system {cfg.system_id}, simulator {cfg.sim_url}, "
          f"ground stations {', '.join(cfg.gcs_urls)}, parameters {params_path}", file=sys.stderr)
    try:
        autopilot.run()
    finally:
        autopilot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
