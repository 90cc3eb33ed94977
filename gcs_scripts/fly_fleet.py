# fly_fleet.py - several vehicles fly the circle side by side, from one script
"""Start N simulator + autopilot pairs (PX4 SITL's instance scheme) and fly each the
circle mission about its own start, all from this one pymavlink script.

    python -m gcs_scripts.fly_fleet [--vehicles 2] [--laps 1] [--sensors perfect] [--out DIR]

Vehicle i is instance i: simulator port 4560+i, the script listens on 14540+i (the
autopilot's SDK port), system id i+1; every autopilot also sends to 14550, where one
ground station (QGroundControl, MAVProxy) sees them all and tells them apart by system
id. The simulator starts instance i 25 m x i East of home, so the mission file (drawn
about its row-0 home) is moved to each vehicle's own start, the local origin it
publishes as GPS_GLOBAL_ORIGIN: the same circle, side by side. Each vehicle's clock is
its own (lockstep): the vehicles fly the same flight, not in step with each other.

Writes OUT/vehicle_i/ (report.json, flight.tlog, truth.csv, tracking.png, the children's
logs) and prints one line a vehicle. Exit 0 when every vehicle landed, 1 otherwise.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

import pymap3d

from gcs_scripts import fly_circle
from gcs_scripts import report as rpt
from gcs_scripts.link import HEARTBEAT_TIMEOUT_S, GcsLink, LinkError, mavlink
from gcs_scripts.spawn import ChildExited, Children, raise_on_termination
from gcs_scripts.upload_mission import MissionUploadError, load_mission, upload_mission

__all__ = ["move_mission", "parse_args", "main"]

GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                 mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


def move_mission(items: Sequence, home: tuple[float, float, float],
                 start: tuple[float, float, float]) -> list:
    """The items with every global position moved from about `home` to about `start`
    (lat, lon [deg], alt [m AMSL]): the same East/North offsets, now from `start`.

    Altitudes are kept: relative ones are above home either way, and a mission's absolute
    ones are kept absolute (the vehicles stand on the same ground).
    """
    moved = []
    for item in items:
        item = copy.copy(item)
        if item.frame in GLOBAL_FRAMES and (item.x, item.y) != (0.0, 0.0):
            e, n, _ = pymap3d.geodetic2enu(item.x, item.y, home[2], *home)
            lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, *start)
            item.x, item.y = float(lat), float(lon)
        moved.append(item)
    return moved


@dataclass
class Vehicle:
    """One instance: its link, recorder, folder and mission."""

    index: int
    out: Path
    link: GcsLink
    recorder: fly_circle.FlightRecorder
    items: list | None = None


def child_commands(args: argparse.Namespace, i: int, out: Path) -> list[tuple[str, list[str]]]:
    """Instance i's simulator and autopilot (fly_circle's, with this vehicle's folder)."""
    one = argparse.Namespace(**{"sim_args": [], "autopilot_args": [], **vars(args),
                                "instance": i, "seed": args.seed + i, "out": out})
    return fly_circle.child_commands(one)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m gcs_scripts.fly_fleet", description=(
        "Start N simulator + autopilot pairs and fly each the circle mission about its own "
        "start, side by side, from one script."))
    p.add_argument("--vehicles", type=int, default=2, help="how many (default 2)")
    p.add_argument("--laps", type=int, default=1, help="turns of the circle (default 1)")
    p.add_argument("--sensors", choices=fly_circle.SENSORS, default="perfect",
                   help="every simulator's sensor set (default perfect)")
    p.add_argument("--seed", type=int, default=0, help="vehicle i's seed is SEED + i")
    p.add_argument("--mission", type=Path, default=fly_circle.DEFAULT_MISSION)
    p.add_argument("--out", type=Path, help="output folder (default runs/fleet-<UTC time>/)")
    p.add_argument("--timeout", type=float, default=600.0, help="wall seconds (default 600)")
    p.add_argument("--config", type=Path, help="config folder for every child")
    args = p.parse_args(argv)
    if not 1 <= args.vehicles <= 10:
        p.error("--vehicles must be 1..10")
    if args.laps < 1:
        p.error("--laps must be at least 1")
    args.hold = fly_circle.HOLD_DISARMED_AFTER_S
    if args.out is None:
        args.out = Path("runs") / datetime.now(timezone.utc).strftime("fleet-%Y%m%dT%H%M%SZ")
    return args


def main(argv: Sequence[str] | None = None,
         commands: Sequence[Sequence[tuple[str, list[str]]]] | None = None,
         listen: Sequence[str] | None = None) -> int:
    """Fly the fleet; returns the exit code. For tests: `commands[i]` and `listen[i]`
    replace vehicle i's children's command lines and the address listened on."""
    args = parse_args(argv)
    try:
        rows = load_mission(args.mission)
        mission = fly_circle.prepare_circle_mission(rows, args.laps)
    except MissionUploadError as e:
        print(f"{args.mission}: {e}", file=sys.stderr)
        return 1
    file_home = (float(rows[0].x), float(rows[0].y), float(rows[0].z))
    raise_on_termination()
    children = Children()
    fleet: list[Vehicle] = []
    try:
        for i in range(args.vehicles):
            out = args.out / f"vehicle_{i}"
            out.mkdir(parents=True, exist_ok=True)
            url = listen[i] if listen else f"udpin:127.0.0.1:{fly_circle.SCRIPT_PORT + i}"
            link = GcsLink(url, out / "flight.tlog")
            recorder = fly_circle.FlightRecorder(mission.items[mission.loiter_seq],
                                                 mission.loiter_seq, items=mission.items,
                                                 out=_Prefixed(i))
            link.observers.append(recorder)
            link.idle_hooks.append(children.check)
            fleet.append(Vehicle(i, out, link, recorder))
            for name, argv_child in (commands[i] if commands else child_commands(args, i, out)):
                children.start(f"{name}{i}", argv_child, out / f"{name}.log")
        for v in fleet:   # set each up while its clock stands, then arm: it flies off
            v.link.wait_heartbeat(HEARTBEAT_TIMEOUT_S, system_id=v.index + 1)
            fly_circle.wait_for_hold(v.link, v.recorder, args.hold)
            if v.recorder.origin is None:
                raise LinkError(f"vehicle {v.index}: no GPS_GLOBAL_ORIGIN yet")
            v.items = move_mission(mission.items, file_home, v.recorder.origin)
            v.recorder.set_loiter(v.items[mission.loiter_seq])
            upload_mission(v.link, v.items)
            fly_circle.start_mission(v.link)
            fly_circle.arm(v.link, v.recorder, hold_s=args.hold)
            v.recorder.say(f"vehicle {v.index} (system {v.index + 1}) flying from "
                           f"{v.recorder.origin[0]:.7f}, {v.recorder.origin[1]:.7f}")
        deadline = time.monotonic() + args.timeout
        while not all(v.recorder.finished for v in fleet):
            if time.monotonic() > deadline:
                raise LinkError(f"fleet not landed within {args.timeout:g} s (wall)")
            for v in fleet:
                if not v.recorder.finished:
                    v.link.recv(0.005)
    except (LinkError, ChildExited, OSError, KeyboardInterrupt, SystemExit) as e:
        return fly_circle.stopped(e, ", ".join(listen or ()) or "the script ports")
    finally:
        children.stop()
        for v in fleet:
            v.link.close()
    return _report(args, mission, fleet)


def _report(args, mission, fleet: list[Vehicle]) -> int:
    """report.json and tracking.png per vehicle, one summary line each."""
    from gcs_scripts.plot import plot_tracking   # matplotlib only when there is a plot
    failed = False
    configs, config_notes = fly_circle.read_configs(args.config or fly_circle.CONFIG_DIR)
    print()
    for v in fleet:
        telemetry = v.recorder.telemetry()
        notes = [f"vehicle {v.index} of {len(fleet)}: the mission moved to its start"]
        try:
            truth = rpt.read_truth_csv(v.out / "truth.csv")
        except (OSError, ValueError) as e:
            truth = None
            notes.append(f"truth file not read: {e}")
        item = v.items[mission.loiter_seq]
        circle = fly_circle.circle_spec(item, mission.loiter_seq, telemetry.origin)
        analysis = rpt.analyse(truth, telemetry, circle)
        report = rpt.strict_json(rpt.build_report(
            analysis, telemetry, seed=args.seed + v.index, sensors=args.sensors,
            laps=args.laps, controller_toml=configs.get("controller"), config=configs,
            mission=str(args.mission), notes=notes + config_notes))
        (v.out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
        if len(analysis.time_s):
            plot_tracking(analysis, v.out / "tracking.png", title=f"vehicle {v.index}:")
        landed = v.recorder.was_in_air and \
            v.recorder.disarmed_landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        failed = failed or not landed
        print(f"vehicle {v.index} (system {v.index + 1}): {'landed' if landed else 'NOT landed'}"
              f", circle RMS xyz {_fmt(report['rms_error_m']['xyz'])} m, radial "
              f"{_fmt(report['radial_rms_m']['radial'])} m, {_fmt(report['sim_time_s'])} s "
              f"simulated; written to {v.out}/")
    return 1 if failed else 0


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.4g}"


class _Prefixed:
    """A text stream that marks each vehicle's progress lines with its number."""

    def __init__(self, index: int):
        self.prefix = f"v{index} "

    def write(self, text: str) -> None:
        sys.stdout.write(self.prefix + text if text.strip() else text)

    def flush(self) -> None:
        sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
