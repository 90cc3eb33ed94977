# fly_circle.py - fly the paper's circle through the autopilot's GCS link and report on it
"""Upload the circle mission, arm, fly it, land, and measure how well it was tracked.

    python -m gcs_scripts.fly_circle [--connect URL | --spawn] [--laps N] [--sensors NAME]
                                     [--seed N] [--out DIR] [--mission FILE] [--timeout S]
                                     [--truth FILE] [--config DIR] [--instance N]

With --spawn (the default) the script starts the simulator and the autopilot itself
(``python -m sitl --sensors S --seed N --truth OUT/truth.csv`` and ``python -m
autopilot``, their output in OUT/sitl.log and OUT/autopilot.log) and always stops them
again. It listens where the autopilot sends (udpin:127.0.0.1:14540) and records every
message it receives to OUT/flight.tlog. It first checks that the simulator's and the
script's UDP ports are free: two flights on one machine would otherwise talk to each
other's autopilot; run the second with --instance N (ports 4560+N and 14540+N, system
id N+1, passed on to both children). With --connect it flies whatever autopilot sends
to URL; the truth file is then --truth (the figures that need it are null without).
Then:

1. wait for the autopilot's HEARTBEAT (quadrotor, PX4);
2. read the mission (QGC WPL 110), set the LOITER_TURNS item's turns to --laps and, if
   the next item is a WAYPOINT in the same frame, put its altitude at the loiter's plus
   the paper's climb, 0.001 m/s * 20 s = 0.02 m per lap (the autopilot's climb rate on
   the circle comes from that altitude), and upload rows 1.. (row 0 is home);
3. arm (retried while TEMPORARILY_REJECTED or DENIED: the estimator may be starting),
   start the mission (MISSION_START, else DO_SET_MODE AUTO/MISSION);
4. print one line per mission item change and a periodic line (sim time, height, lap);
5. wait until the vehicle has landed (EXTENDED_SYS_STATE ON_GROUND) and disarmed;
6. stop the children and write OUT/report.json (see `gcs_scripts.report`),
   OUT/tracking.png, and print the report as a table.

Exit code 0 when the flight completed; otherwise 1 (130 on Ctrl-C) and one line on
stderr saying what failed.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

os.environ.setdefault("MAVLINK20", "1")
from gcs_scripts import report as rpt  # noqa: E402
from gcs_scripts.spawn import ChildExited, Children, raise_on_termination, udp_port_free  # noqa: E402
from gcs_scripts.upload_mission import (DEFAULT_CONNECT, HEARTBEAT_TIMEOUT_S, GcsLink,  # noqa: E402
                                        LinkError, MissionUploadError, load_mission, mavlink,
                                        result_name, rows_to_upload, upload_mission)

__all__ = ["CLIMB_PER_LAP_M", "PreparedMission", "prepare_circle_mission", "circle_spec",
           "FlightRecorder", "child_commands", "parse_args", "main"]

PROJECT_DIR = Path(__file__).resolve().parent.parent
CONFIG_DIR = PROJECT_DIR / "config"
DEFAULT_MISSION = CONFIG_DIR / "missions" / "circle.waypoints"
#: The paper's climb, P_z = 0.001 t, over one 20 s lap [m].
CLIMB_PER_LAP_M = 0.001 * 20.0
ARM_RETRY_S = 15.0        # keep retrying a temporarily refused arm this long (wall)
PROGRESS_PERIOD_S = 2.0   # wall seconds between progress lines
SENSORS = ("perfect", "rtk", "gps")
SIM_PORT, SCRIPT_PORT = 4560, 14540   # + instance (PX4 SITL's scheme)


# --------------------------------------------------------------------- the mission
@dataclass
class PreparedMission:
    """The items to upload (seq 0..), the LOITER_TURNS item's seq, and what was changed."""

    items: list
    loiter_seq: int
    notes: list[str] = field(default_factory=list)


def prepare_circle_mission(rows: Sequence, laps: float) -> PreparedMission:
    """Rows 1.. of the mission file with the circle set to `laps` turns.

    The LOITER_TURNS item's param1 becomes `laps`; a WAYPOINT right after it in the same
    frame gets the loiter's altitude + CLIMB_PER_LAP_M * laps (the paper's climb).
    """
    items = rows_to_upload(rows)
    loiters = [i for i, it in enumerate(items) if it.command == mavlink.MAV_CMD_NAV_LOITER_TURNS]
    if len(loiters) != 1:
        raise MissionUploadError(f"the mission must hold one LOITER_TURNS item, it holds "
                                 f"{len(loiters)}")
    seq = loiters[0]
    loiter = items[seq]
    loiter.param1 = float(laps)
    notes = []
    if seq + 1 < len(items) and items[seq + 1].command == mavlink.MAV_CMD_NAV_WAYPOINT:
        nxt = items[seq + 1]
        if nxt.frame == loiter.frame:
            nxt.z = loiter.z + CLIMB_PER_LAP_M * laps
        else:
            notes.append(f"item {seq + 1} (WAYPOINT) is in frame {nxt.frame}, the loiter in "
                         f"{loiter.frame}: its altitude was left as it is")
    return PreparedMission(items, seq, notes)


def circle_spec(item, seq: int, origin: tuple[float, float, float]) -> rpt.CircleSpec:
    """The LOITER_TURNS item's centre in the autopilot's local NED frame, and radius."""
    if item.frame in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
        centre = (float(item.x), float(item.y))
    else:
        ned = rpt.geodetic_to_ned(item.x, item.y, origin[2], origin)[0]
        centre = (float(ned[0]), float(ned[1]))
    return rpt.CircleSpec(seq, centre, abs(float(item.param3)))


# ------------------------------------------------------------------- the recorder
def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class FlightRecorder:
    """Observer of every message from the vehicle: records the streams the report
    needs, tracks armed / landed state, and prints progress to `out`."""

    def __init__(self, loiter_item=None, loiter_seq: int | None = None, out=None,
                 items: Sequence = ()):
        self.out = out
        self.loiter_item, self.loiter_seq = loiter_item, loiter_seq
        self.item_names = {it.seq: result_name("MAV_CMD", it.command).removeprefix("MAV_CMD_")
                           for it in items}
        self.ref_t, self.ref_p, self.ref_v = [], [], []
        self.est_t, self.est_p, self.est_v = [], [], []
        self.origin: tuple[float, float, float] | None = None
        self.mission_current: list[tuple[float, int]] = []
        self.named: dict[str, float] = {}
        self.estimator: str | None = None
        self.last_statustext = ""
        self.boot_ms: int | None = None
        self.sim_start_s = self.wall_start_s = math.nan
        self.sim_end_s = self.wall_end_s = math.nan
        self.armed = False
        self.was_armed = False
        self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self.was_in_air = False
        self.disarmed_landed_state: int | None = None   # set when disarmed after the flight
        self._circle = None
        self._turned = 0.0
        self._last_angle: float | None = None
        self._next_progress = 0.0

    @property
    def sim_s(self) -> float:
        return math.nan if self.boot_ms is None else self.boot_ms / 1000.0

    @property
    def finished(self) -> bool:
        return self.disarmed_landed_state is not None

    def say(self, text: str) -> None:
        when = "sim    ?    " if self.boot_ms is None else f"sim {self.sim_s:7.2f} s"
        print(f"[{when}] {text}", file=self.out or sys.stdout, flush=True)

    def __call__(self, msg) -> None:
        kind = msg.get_type()
        boot = getattr(msg, "time_boot_ms", None)
        if boot is not None and kind != "SYSTEM_TIME":
            if self.boot_ms is None:
                self.sim_start_s, self.wall_start_s = boot / 1000.0, time.monotonic()
            self.boot_ms = boot if self.boot_ms is None else max(self.boot_ms, boot)
        handler = getattr(self, "_on_" + kind, None)
        if handler is not None:
            handler(msg)
        now = time.monotonic()
        if now >= self._next_progress and self.est_p:
            self._next_progress = now + PROGRESS_PERIOD_S
            self._progress()

    # -- streams -----------------------------------------------------------------------
    def _on_POSITION_TARGET_LOCAL_NED(self, m) -> None:
        self.ref_t.append(m.time_boot_ms / 1000.0)
        self.ref_p.append((m.x, m.y, m.z))
        self.ref_v.append((m.vx, m.vy, m.vz))
        self._count_turns(m.x, m.y)

    def _on_LOCAL_POSITION_NED(self, m) -> None:
        self.est_t.append(m.time_boot_ms / 1000.0)
        self.est_p.append((m.x, m.y, m.z))
        self.est_v.append((m.vx, m.vy, m.vz))

    def _on_GPS_GLOBAL_ORIGIN(self, m) -> None:
        origin = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        if origin != self.origin:
            if self.origin is not None:
                self.say(f"GPS_GLOBAL_ORIGIN moved to {origin}: the report uses the last one")
            self.origin = origin
            if self.loiter_item is not None:
                self._circle = circle_spec(self.loiter_item, self.loiter_seq, origin)

    def _on_NAMED_VALUE_FLOAT(self, m) -> None:
        name = m.name.rstrip("\x00") if isinstance(m.name, str) else m.name.decode().rstrip("\x00")
        self.named[name] = float(m.value)

    def _on_STATUSTEXT(self, m) -> None:
        text = m.text.rstrip("\x00") if isinstance(m.text, str) else m.text.decode(errors="replace")
        self.last_statustext = text
        name = rpt.estimator_from_statustext(text)
        if name is not None:
            self.estimator = name
        self.say(f"autopilot: {text}")

    # -- mission progress --------------------------------------------------------------
    def _on_MISSION_CURRENT(self, m) -> None:
        if self.mission_current and self.mission_current[-1][1] == m.seq:
            return
        self.mission_current.append((self.sim_s, int(m.seq)))
        name = self.item_names.get(m.seq, "?")
        self.say(f"mission item {m.seq}: {name}")

    def _on_MISSION_ITEM_REACHED(self, m) -> None:
        self.say(f"reached mission item {m.seq}")

    def _count_turns(self, x: float, y: float) -> None:
        in_loiter = bool(self.mission_current) and self.mission_current[-1][1] == self.loiter_seq
        if self._circle is None or not in_loiter:
            self._last_angle = None
            return
        cn, ce = self._circle.centre_ne_m
        angle = math.atan2(y - ce, x - cn)
        if self._last_angle is not None:
            self._turned += abs(_wrap(angle - self._last_angle))
        self._last_angle = angle

    def _progress(self) -> None:
        parts = []
        if self.est_p:
            parts.append(f"height {-self.est_p[-1][2]:6.2f} m")
        if self.mission_current:
            parts.append(f"item {self.mission_current[-1][1]}")
        if self._turned > 0:
            turns = self._turned / (2 * math.pi)
            laps = max(1, math.ceil(self.loiter_item.param1)) if self.loiter_item else math.inf
            parts.append(f"lap {min(int(turns) + 1, laps)} ({turns:.2f} turns)")
        parts.append("armed" if self.armed else "disarmed")
        self.say("  ".join(parts))

    # -- vehicle state -----------------------------------------------------------------
    def _on_EXTENDED_SYS_STATE(self, m) -> None:
        if m.landed_state != self.landed_state:
            self.landed_state = m.landed_state
            self.say(result_name("MAV_LANDED_STATE", m.landed_state).removeprefix("MAV_LANDED_STATE_"))
        if m.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                              mavlink.MAV_LANDED_STATE_LANDING):
            self.was_in_air = True

    def _on_HEARTBEAT(self, m) -> None:
        if m.type != mavlink.MAV_TYPE_QUADROTOR:   # a GCS, a camera, ... of the same system
            return
        armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed != self.armed:
            self.say("armed" if armed else "disarmed")
        self.armed = armed
        if armed:
            self.was_armed = True
        elif self.was_armed and not self.finished:
            self.disarmed_landed_state = self.landed_state
            self.sim_end_s, self.wall_end_s = self.sim_s, time.monotonic()

    # -- result --------------------------------------------------------------------------
    def telemetry(self) -> rpt.Telemetry:
        sim_end, wall_end = self.sim_end_s, self.wall_end_s
        if math.isnan(sim_end):   # not disarmed (a failed flight): up to the last message
            sim_end, wall_end = self.sim_s, time.monotonic()
        return rpt.Telemetry(
            reference=(rpt.Series.from_samples(self.ref_t, self.ref_p, self.ref_v)
                       if self.ref_t else rpt.Series.empty()),
            estimate=(rpt.Series.from_samples(self.est_t, self.est_p, self.est_v)
                      if self.est_t else rpt.Series.empty()),
            origin=self.origin, mission_current=list(self.mission_current),
            named_values=dict(self.named), estimator=self.estimator,
            sim_start_s=self.sim_start_s, sim_end_s=sim_end,
            wall_start_s=self.wall_start_s, wall_end_s=wall_end)


# ----------------------------------------------------------------------- the flight
def arm(link: GcsLink, recorder: FlightRecorder, retry_s: float = ARM_RETRY_S) -> None:
    """Arm; retry while the autopilot answers TEMPORARILY_REJECTED or DENIED."""
    deadline = time.monotonic() + retry_s
    while True:
        result = link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0])
        if result == mavlink.MAV_RESULT_ACCEPTED:
            return
        retry = (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED)
        if result not in retry or time.monotonic() > deadline:
            why = f" ({recorder.last_statustext})" if recorder.last_statustext else ""
            raise LinkError(f"arming refused: {result_name('MAV_RESULT', result)}{why}")
        link.wait_for((), 0.5)


def start_mission(link: GcsLink) -> None:
    """MISSION_START; if unsupported, DO_SET_MODE to PX4's AUTO (4) / MISSION (4)."""
    result = link.command_long(mavlink.MAV_CMD_MISSION_START, [0.0, 0.0])
    if result == mavlink.MAV_RESULT_UNSUPPORTED:
        result = link.command_long(mavlink.MAV_CMD_DO_SET_MODE,
                                   [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4.0, 4.0])
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise LinkError(f"mission start refused: {result_name('MAV_RESULT', result)}")


def wait_for_landing(link: GcsLink, recorder: FlightRecorder, timeout_s: float) -> str | None:
    """Run until the vehicle disarms; None if it had landed, else what went wrong."""
    deadline = time.monotonic() + timeout_s
    while not recorder.finished:
        if time.monotonic() > deadline:
            raise LinkError(f"flight not finished within {timeout_s:g} s (wall)")
        link.recv(0.1)
    if not recorder.was_in_air:
        return "the vehicle disarmed without having taken off"
    if recorder.disarmed_landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND:
        state = result_name("MAV_LANDED_STATE", recorder.disarmed_landed_state)
        return f"the vehicle disarmed while not on the ground ({state})"
    return None


def child_commands(args: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """The simulator's and the autopilot's command lines for --spawn."""
    common = ["--config", str(args.config)] if args.config is not None else []
    if args.instance:
        common += ["--instance", str(args.instance)]
    return [("sitl", [sys.executable, "-m", "sitl", *common, "--sensors", args.sensors,
                      "--seed", str(args.seed), "--truth", str(args.out / "truth.csv")]),
            ("autopilot", [sys.executable, "-m", "autopilot", *common])]


def ports_in_use(instance: int) -> list[int]:
    """The UDP ports instance `instance` needs (simulator, script) that are taken."""
    return [p for p in (SIM_PORT + instance, SCRIPT_PORT + instance) if not udp_port_free(p)]


def _read_configs(config_dir: Path) -> tuple[dict, list[str]]:
    configs, notes = {}, []
    for name in ("vehicle", "controller", "estimator", "sensors"):
        path = config_dir / f"{name}.toml"
        try:
            with open(path, "rb") as f:
                configs[name] = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as e:
            configs[name] = None
            notes.append(f"config {path} not read: {e}")
    return configs, notes


# -------------------------------------------------------------------- command line
def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m gcs_scripts.fly_circle",
        description="Fly the paper's circle mission through the autopilot's GCS link and "
                    "write report.json, flight.tlog, truth.csv and tracking.png.")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--connect", metavar="URL",
                     help=f"fly an autopilot that is already running (pymavlink connection "
                          f"string, e.g. {DEFAULT_CONNECT})")
    how.add_argument("--spawn", action="store_true",
                     help="start the simulator and the autopilot here (the default)")
    p.add_argument("--laps", type=int, default=3, help="turns of the circle (default 3)")
    p.add_argument("--sensors", choices=SENSORS, default="perfect",
                   help="the simulator's sensor set (--spawn; default perfect)")
    p.add_argument("--seed", type=int, default=0, help="the simulator's seed (--spawn; default 0)")
    p.add_argument("--out", type=Path, help="output folder (default runs/<UTC time>/)")
    p.add_argument("--mission", type=Path, default=DEFAULT_MISSION,
                   help="mission file, QGC WPL 110 (default config/missions/circle.waypoints)")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="wall seconds allowed for the flight (default 600)")
    p.add_argument("--truth", type=Path,
                   help="the simulator's truth.csv (--connect; with --spawn it is OUT/truth.csv)")
    p.add_argument("--instance", type=int, default=0,
                   help="--spawn: run instance N of both children (PX4 SITL's scheme: simulator "
                        "port 4560+N, script port 14540+N, system id N+1; default 0)")
    p.add_argument("--config", type=Path,
                   help="config folder given to both children and read for the report "
                        "(default: the project's config/)")
    args = p.parse_args(argv)
    if args.laps < 1:
        p.error("--laps must be at least 1")
    if args.instance < 0:
        p.error("--instance must be 0 or more")
    args.spawn = args.connect is None
    if args.out is None:
        args.out = Path("runs") / datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return args


def main(argv: Sequence[str] | None = None,
         commands: Sequence[tuple[str, list[str]]] | None = None,
         listen: str | None = None) -> int:
    """Run the whole flight and return the exit code.

    For tests: `commands` replaces the children's command lines (and skips the port
    check), `listen` the address listened on with --spawn.
    """
    args = parse_args(argv)
    if args.spawn and commands is None:
        busy = ports_in_use(args.instance)
        if busy:
            print(f"UDP port {', '.join(map(str, busy))} already in use (another simulator, "
                  f"autopilot or ground station of instance {args.instance}?): stop it or "
                  f"use --instance N", file=sys.stderr)
            return 1
    if listen is None:
        listen = f"udpin:127.0.0.1:{SCRIPT_PORT + args.instance}"
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    try:
        rows = load_mission(args.mission)
        mission = prepare_circle_mission(rows, args.laps)
    except MissionUploadError as e:
        print(f"{args.mission}: {e}", file=sys.stderr)
        return 1
    for note in mission.notes:
        print(f"note: {note}")
    raise_on_termination()
    children = Children()
    link = None
    failure = None
    try:
        # Listen before the autopilot starts so that no message is missed.
        link = GcsLink(args.connect or listen, out / "flight.tlog")
        recorder = FlightRecorder(mission.items[mission.loiter_seq], mission.loiter_seq,
                                  items=mission.items)
        link.observers.append(recorder)
        if args.spawn:
            for name, argv_child in (commands if commands is not None else child_commands(args)):
                children.start(name, argv_child, out / f"{name}.log")
            link.idle_hooks.append(children.check)
        hb = link.wait_heartbeat(HEARTBEAT_TIMEOUT_S,
                                 system_id=args.instance + 1 if args.spawn else None)
        print(f"connected to system {hb.get_srcSystem()} (PX4 quadrotor)", flush=True)
        result = upload_mission(link, mission.items)
        print(f"mission uploaded: {len(mission.items)} items, {result}; circle = item "
              f"{mission.loiter_seq}, {args.laps} laps", flush=True)
        arm(link, recorder)
        start_mission(link)
        failure = wait_for_landing(link, recorder, args.timeout)
    except (LinkError, ChildExited) as e:
        print(e, file=sys.stderr)
        return 1
    except OSError as e:   # e.g. the port is taken by another ground station
        print(f"cannot use {args.connect or listen}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except SystemExit as e:   # SIGTERM / SIGHUP, see raise_on_termination
        print(f"stopped by signal {e.code - 128}", file=sys.stderr)
        return e.code
    finally:
        children.stop()
        if link is not None:
            link.close()

    truth_path = out / "truth.csv" if args.spawn else args.truth
    truth, notes = None, []
    if truth_path is not None:
        try:
            truth = rpt.read_truth_csv(truth_path)
        except (OSError, ValueError) as e:
            notes.append(f"truth file not read: {e}")
    telemetry = recorder.telemetry()
    circle = None
    if telemetry.origin is not None:
        circle = circle_spec(mission.items[mission.loiter_seq], mission.loiter_seq, telemetry.origin)
    analysis = rpt.analyse(truth, telemetry, circle)
    configs, config_notes = _read_configs(args.config or CONFIG_DIR)
    if not args.spawn:
        notes.append("--connect: seed and sensors are the running simulator's, not known here")
    report = rpt.build_report(
        analysis, telemetry, seed=args.seed if args.spawn else None,
        sensors=args.sensors if args.spawn else None, laps=args.laps,
        controller_toml=configs.get("controller"), config=configs, mission=str(args.mission),
        notes=mission.notes + notes + config_notes + ([failure] if failure else []))
    report = rpt.strict_json(report)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    if len(analysis.time_s):
        from gcs_scripts.plot import plot_tracking   # matplotlib only when there is a plot
        how = f"sensors {args.sensors}, seed {args.seed}" if args.spawn else args.connect
        plot_tracking(analysis, out / "tracking.png", title=f"{args.laps} laps, {how}:")
    print()
    print(rpt.format_table(report))
    print(f"\nwritten to {out}/: report.json, flight.tlog"
          + (", truth.csv" if args.spawn else "") + (", tracking.png" if len(analysis.time_s) else ""))
    if failure:
        print(failure, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
