# fly_circle.py - fly the paper's circle through the autopilot's GCS link and report on it
"""Upload the circle mission, arm, fly it, land, and measure how well it was tracked.

    python -m gcs_scripts.fly_circle [--connect URL | --spawn] [--laps N] [--sensors NAME]
                                     [--seed N] [--out DIR] [--mission FILE] [--timeout S]
                                     [--truth FILE] [--config DIR] [--instance N]
                                     [--hold-disarmed-after T | --no-hold]
                                     [--sim-args "ARGS"] [--autopilot-args "ARGS"]

With --spawn (the default) the script starts the simulator and the autopilot itself
(``python -m sitl --sensors S --seed N --truth OUT/truth.csv --stage-times
OUT/sitl_stages.json --hold-disarmed-after 3`` and ``python -m autopilot --params
OUT/params.txt --stage-times OUT/autopilot_stages.json --log OUT/onboard``, their output in
OUT/sitl.log and OUT/autopilot.log, the autopilot's own tlog of every link in OUT/onboard/,
beside the script's flight.tlog) and always stops them again. The simulator's clock stands still from 3 s simulated on
while the vehicle is disarmed (``--hold-disarmed-after T`` changes T, ``--no-hold``
runs the clock freely): the script sets the flight up while it stands, so that its
commands take effect on that frame and not on whatever frame the wall clock gives them,
and the clock stops again on the frame the vehicle disarms on after landing. So the same flight
with the same seed gives the same truth.csv, byte for byte; report.json says whether
the flight was held so (``deterministic``). It listens where the autopilot sends (udpin:127.0.0.1:14540) and records every
message it receives to OUT/flight.tlog. It first checks that the simulator's and the
script's UDP ports are free: two flights on one machine would otherwise talk to each
other's autopilot; run the second with --instance N (ports 4560+N and 14540+N, system
id N+1, passed on to both children). ``--sim-args "ARGS"`` and ``--autopilot-args "ARGS"``
(shell-split) are appended to the spawned simulator's and autopilot's command lines (how
a study or a test flies a flag: ``--sim-args "--fault gps-loss@20+5"``); report.json's
``config`` records them (``sim_args``, ``autopilot_args``). With --connect it flies
whatever autopilot sends to URL; the truth file is then --truth (the figures that need
it are null without).
Then:

1. wait for the autopilot's HEARTBEAT (quadrotor, PX4);
2. read the mission (QGC WPL 110), set the LOITER_TURNS item's turns to --laps and, if
   the next item is a WAYPOINT in the same frame, put its altitude at the loiter's plus
   the paper's climb, 0.001 m/s * 20 s = 0.02 m per lap (the autopilot's climb rate on
   the circle comes from that altitude), and upload rows 1.. (row 0 is home);
3. arm (retried while TEMPORARILY_REJECTED or DENIED: the estimator may be starting),
   start the mission (MISSION_START, else DO_SET_MODE AUTO/MISSION). When held: first
   wait until the simulated clock stands at T, upload there, start the mission while
   still disarmed (the autopilot takes AUTO.MISSION and enters it on arming, as PX4
   does) and arm last, since arming releases the clock; an arm refused for 3 s (wall)
   while SYS_STATUS says the estimate is unhealthy fails (the hold began too early:
   nothing changes while held);
4. print one line per mission item change and a periodic line (sim time, height, lap);
5. wait until the vehicle has landed (EXTENDED_SYS_STATE ON_GROUND) and disarmed;
6. stop the children and write OUT/report.json (see `gcs_scripts.report`; plus
   ``deterministic``: whether the arming landed on the held frame, checked in the truth
   file, and ``hold_disarmed_after_s``), OUT/tracking.png, and print the report as a
   table.

Exit code 0 when the flight completed; otherwise 1 (130 on Ctrl-C) and one line on
stderr saying what failed.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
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
from gcs_scripts.link import (DEFAULT_CONNECT, HEARTBEAT_TIMEOUT_S, GcsLink,  # noqa: E402
                              LinkError, mavlink, result_name)
from gcs_scripts.upload_mission import (MissionUploadError, load_mission,  # noqa: E402
                                        rows_to_upload, upload_mission)
from sitl.server import FRAME_US, hold_frame_usec  # noqa: E402

__all__ = ["CLIMB_PER_LAP_M", "STAGE_TIMES", "ONBOARD_LOG", "PreparedMission", "prepare_circle_mission", "circle_spec",
           "FlightRecorder", "child_commands", "read_configs", "stopped", "parse_args", "main"]

PROJECT_DIR = Path(__file__).resolve().parent.parent
CONFIG_DIR = PROJECT_DIR / "config"
DEFAULT_MISSION = CONFIG_DIR / "missions" / "circle.waypoints"
#: --spawn: where each child writes its stage times (in OUT) when it exits.
STAGE_TIMES = {"sitl": "sitl_stages.json", "autopilot": "autopilot_stages.json"}
#: --spawn: the autopilot's onboard log (python -m autopilot --log), a folder in OUT.
ONBOARD_LOG = "onboard"
#: The paper's climb, P_z = 0.001 t, over one 20 s lap [m].
CLIMB_PER_LAP_M = 0.001 * 20.0
ARM_RETRY_S = 15.0        # keep retrying a temporarily refused arm this long (wall)
#: --spawn: the simulator holds its clock from this simulated time on while disarmed
#: (python -m sitl --hold-disarmed-after). The estimator is healthy at ~1 s (first GPS
#: fix at 0 s, then its start-up checks); arming is refused until then, and while the
#: clock is held the estimator cannot get there, so the hold must begin after it. 3 s
#: leaves 2 s for a noisier profile or a slower estimator configuration, and costs
#: ~0.3 s of wall time in lockstep.
HOLD_DISARMED_AFTER_S = 3.0
HELD_UNHEALTHY_S = 3.0    # held: an arm refused this long (wall) while unhealthy fails
HOLD_QUIET_S = 0.3        # no new simulated time for this long (wall) near T: held
HOLD_WAIT_S = 60.0        # wall time allowed for the simulated clock to reach T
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
#: SYS_STATUS sensor bits that make a healthy estimate (as the autopilot reports them)
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS)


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
        self.controller: str | None = None
        self.last_statustext = ""
        self.healthy: bool | None = None   # the last SYS_STATUS: sensors/estimate healthy
        self.boot_ms: int | None = None
        self.boot_wall_s = math.nan        # wall time boot_ms last grew [s, monotonic]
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
            if self.boot_ms is None or boot > self.boot_ms:
                self.boot_ms, self.boot_wall_s = boot, time.monotonic()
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

    def set_loiter(self, item) -> None:
        """The LOITER_TURNS item flown (its laps are counted about its centre)."""
        self.loiter_item = item
        if self.origin is not None:
            self._circle = circle_spec(item, self.loiter_seq, self.origin)

    def _on_GPS_GLOBAL_ORIGIN(self, m) -> None:
        origin = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        if origin != self.origin:
            if self.origin is not None:
                self.say(f"GPS_GLOBAL_ORIGIN moved to {origin}: the report uses the last one")
            self.origin = origin
            if self.loiter_item is not None:
                self.set_loiter(self.loiter_item)

    def _on_NAMED_VALUE_FLOAT(self, m) -> None:
        name = m.name.rstrip("\x00") if isinstance(m.name, str) else m.name.decode().rstrip("\x00")
        self.named[name] = float(m.value)

    def _on_SYS_STATUS(self, m) -> None:
        used = m.onboard_control_sensors_present & m.onboard_control_sensors_enabled & _SENSORS
        self.healthy = bool(used) and m.onboard_control_sensors_health & used == used

    def _on_STATUSTEXT(self, m) -> None:
        text = m.text.rstrip("\x00") if isinstance(m.text, str) else m.text.decode(errors="replace")
        self.last_statustext = text
        name = rpt.estimator_from_statustext(text)
        if name is not None:
            self.estimator = name
        law = rpt.controller_from_statustext(text)
        if law is not None:
            self.controller = law
        if rpt.disturbance_ff_from_statustext(text) and self.controller is not None:
            self.controller = self.controller.removesuffix("+dob") + "+dob"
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
            controller=self.controller,
            sim_start_s=self.sim_start_s, sim_end_s=sim_end,
            wall_start_s=self.wall_start_s, wall_end_s=wall_end)


# ----------------------------------------------------------------------- the flight
def arm(link: GcsLink, recorder: FlightRecorder, retry_s: float = ARM_RETRY_S,
        hold_s: float | None = None) -> None:
    """Arm; retry while the autopilot answers TEMPORARILY_REJECTED or DENIED.

    With `hold_s` (the simulator's clock is held at that time while disarmed) a refusal
    cannot go away by waiting if the estimate is unhealthy, since the estimator does not
    run while the clock stands: TEMPORARILY_REJECTED for HELD_UNHEALTHY_S (wall) while
    the last SYS_STATUS says unhealthy raises LinkError naming --hold-disarmed-after.
    """
    deadline = time.monotonic() + retry_s
    refused_since = None
    while True:
        result = link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0])
        if result == mavlink.MAV_RESULT_ACCEPTED:
            return
        now = time.monotonic()
        if hold_s is not None and result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED:
            refused_since = now if refused_since is None else refused_since
            if recorder.healthy is not True and now - refused_since >= HELD_UNHEALTHY_S:
                why = f" ({recorder.last_statustext})" if recorder.last_statustext else ""
                raise LinkError(
                    f"arming refused for {now - refused_since:.1f} s (wall){why} while the "
                    f"simulated clock is held at {hold_s:g} s and SYS_STATUS says the estimate "
                    f"is not healthy: the hold began before the estimator was ready, and "
                    f"it cannot get ready while the clock stands. Use a later "
                    f"--hold-disarmed-after (now {hold_s:g} s), or --no-hold")
        retry = (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED)
        if result not in retry or time.monotonic() > deadline:
            why = f" ({recorder.last_statustext})" if recorder.last_statustext else ""
            raise LinkError(f"arming refused: {result_name('MAV_RESULT', result)}{why}")
        link.wait_for((), 0.5)


def wait_for_hold(link: GcsLink, recorder: FlightRecorder, hold_s: float,
                  timeout_s: float = HOLD_WAIT_S) -> None:
    """Until the simulator's clock stands at `hold_s` (``--hold-disarmed-after``).

    The disarmed vehicle's clock stops at the first frame at or after `hold_s`, so a
    message stamped there (time_boot_ms) means it stands; and since the streams are not
    all due on that frame, so does no newer simulated time for HOLD_QUIET_S (wall) once
    within 0.1 s of it (in lockstep the clock runs ~10x the wall clock: 25 Hz streams
    would come every few ms). The truth file tells afterwards whether the arming did
    land on the held frame (`held_flight`).
    """
    hold_ms = hold_frame_usec(hold_s) // 1000
    deadline = time.monotonic() + timeout_s
    while True:
        link.recv(0.05)
        boot = recorder.boot_ms
        if boot is not None and (boot >= hold_ms or (
                boot >= hold_ms - 100 and time.monotonic() - recorder.boot_wall_s >= HOLD_QUIET_S)):
            return
        if time.monotonic() > deadline:
            at = "no simulated time yet" if boot is None else f"at {boot / 1000:g} s"
            raise LinkError(f"the simulated clock did not stop at {hold_s:g} s within "
                            f"{timeout_s:g} s (wall; {at}): is the simulator running with "
                            f"--hold-disarmed-after {hold_s:g}?")


def held_flight(truth: dict | None, hold_s: float | None) -> tuple[bool, str | None]:
    """Whether the flight in `truth` (`rpt.read_truth_csv`) was held as `hold_s` asks:
    armed first in the row after the held frame (the end needs no check: the simulator
    holds the disarm frame, whose row is written before anyone hears of the disarm).
    Returns (deterministic, a note when it was not)."""
    if hold_s is None:
        return False, None
    if truth is None or not len(truth.get("armed", ())):
        return False, "not known whether the flight was held: no truth file"
    armed = truth["armed"]
    expected = (hold_frame_usec(hold_s) + FRAME_US) / 1e6
    rows = [i for i, a in enumerate(armed) if a == 1.0]
    if not rows:
        return False, "the flight was not held: it never armed"
    first = float(truth["time_s"][rows[0]])
    if abs(first - expected) > 1e-9:
        return False, (f"the flight was not held: it armed at {first:.3f} s, not on the held "
                       f"frame ({expected:.3f} s); the same seed may give another truth.csv")
    return True, None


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
    """The simulator's and the autopilot's command lines for --spawn.

    The autopilot keeps its parameters in the output folder: a spawned flight starts
    from the config files alone (reproducible), whatever an earlier session set. It is
    told what its sensors are (`--estimator-tuning`) when its estimator.toml has a
    [tuning.NAME] of the simulator's profile and --autopilot-args names none.
    """
    common = ["--config", str(args.config)] if args.config is not None else []
    if args.instance:
        common += ["--instance", str(args.instance)]
    hold = [] if args.hold is None else ["--hold-disarmed-after", f"{args.hold:g}"]
    return [("sitl", [sys.executable, "-m", "sitl", *common, "--sensors", args.sensors,
                      "--seed", str(args.seed), "--truth", str(args.out / "truth.csv"),
                      "--stage-times", str(args.out / STAGE_TIMES["sitl"]), *hold,
                      *args.sim_args]),
            ("autopilot", [sys.executable, "-m", "autopilot", *common,
                           "--params", str(args.out / "params.txt"),
                           "--stage-times", str(args.out / STAGE_TIMES["autopilot"]),
                           "--log", str(args.out / ONBOARD_LOG), *spawned_autopilot_args(args)])]


def spawned_autopilot_args(args: argparse.Namespace) -> list[str]:
    """--autopilot-args, after `--estimator-tuning SENSORS` when the autopilot's
    estimator.toml has a [tuning.SENSORS] and those args name no tuning."""
    if (any(a.split("=", 1)[0] == "--estimator-tuning" for a in args.autopilot_args)
            or args.sensors not in estimator_tunings(args.config or CONFIG_DIR)):
        return list(args.autopilot_args)
    return ["--estimator-tuning", args.sensors, *args.autopilot_args]


def estimator_tunings(config_dir: Path) -> set[str]:
    """The [tuning.NAME] names of `config_dir`'s estimator.toml (none if it is unreadable:
    the autopilot then says why itself)."""
    try:
        with open(config_dir / "estimator.toml", "rb") as f:
            tunings = tomllib.load(f).get("tuning", {})
    except (OSError, tomllib.TOMLDecodeError):
        return set()
    return set(tunings) if isinstance(tunings, dict) else set()


def ports_in_use(instance: int) -> list[int]:
    """The UDP ports instance `instance` needs (simulator, script) that are taken."""
    return [p for p in (SIM_PORT + instance, SCRIPT_PORT + instance) if not udp_port_free(p)]


def read_configs(config_dir: Path) -> tuple[dict, list[str]]:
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
def stopped(e: BaseException, url: str) -> int:
    """Say why a flight stopped early (on stderr) and return the exit code for it."""
    if isinstance(e, KeyboardInterrupt):
        print("interrupted", file=sys.stderr)
        return 130
    if isinstance(e, SystemExit):   # SIGTERM / SIGHUP, see raise_on_termination
        print(f"stopped by signal {e.code - 128}", file=sys.stderr)
        return e.code
    if isinstance(e, OSError):
        print(f"cannot use {url}: {e}", file=sys.stderr)   # e.g. a port another GCS holds
        return 1
    print(e, file=sys.stderr)
    return 1


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    # the installed command (quadpilot-...) names itself; `python -m` runs show that form
    invoked = os.path.basename(sys.argv[0])
    p = argparse.ArgumentParser(
        prog=invoked if invoked.startswith("quadpilot-") else "python -m gcs_scripts.fly_circle",
        description="Fly the paper's circle mission through the autopilot's GCS link and "
                    "write report.json, flight.tlog, truth.csv and tracking.png (with "
                    "--spawn also onboard/, the autopilot's own log).")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--connect", metavar="URL",
                     help=f"fly an autopilot that is already running (pymavlink connection "
                          f"string, e.g. {DEFAULT_CONNECT})")
    how.add_argument("--spawn", action="store_true",
                     help="start the simulator and the autopilot here (the default)")
    p.add_argument("--laps", type=int, default=3, help="turns of the circle (default 3)")
    p.add_argument("--sensors", choices=SENSORS, default="rtk",
                   help="the simulator's sensor set (--spawn; default rtk)")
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
    hold = p.add_mutually_exclusive_group()
    hold.add_argument("--hold-disarmed-after", type=float, metavar="T", dest="hold",
                      help=f"--spawn: the simulator holds its clock from simulated time T on "
                           f"while the vehicle is disarmed, and the flight is set up while it "
                           f"stands, so the same seed gives the same truth.csv (default "
                           f"{HOLD_DISARMED_AFTER_S:g}). --connect: the running simulator "
                           f"was started with this option; wait for its hold (default: none)")
    hold.add_argument("--no-hold", action="store_true",
                      help="--spawn: let the simulated clock run freely (commands then take "
                           "effect on whatever frame is current: not reproducible)")
    p.add_argument("--sim-args", default="", metavar='"ARGS"',
                   help='--spawn: extra arguments for the simulator, split as a shell would '
                        '(e.g. --sim-args "--fault gps-loss@20+5 --link-loss 0.05"; one flag '
                        'alone, which argparse would take for an option, as '
                        '--sim-args=--lockstep)')
    p.add_argument("--autopilot-args", default="", metavar='"ARGS"',
                   help="--spawn: extra arguments for the autopilot, split as a shell would "
                        "(one flag alone: --autopilot-args=FLAG)")
    args = p.parse_args(argv)
    for name in ("sim_args", "autopilot_args"):
        try:
            setattr(args, name, shlex.split(getattr(args, name)))
        except ValueError as e:   # an unclosed quote
            p.error(f"--{name.replace('_', '-')}: {e}")
        if getattr(args, name) and args.connect is not None:
            p.error(f"--{name.replace('_', '-')} needs --spawn: with --connect the "
                    f"processes are already running")
    if args.laps < 1:
        p.error("--laps must be at least 1")
    if args.instance < 0:
        p.error("--instance must be 0 or more")
    args.spawn = args.connect is None
    if args.hold is not None and not (math.isfinite(args.hold) and args.hold >= 0):
        p.error("--hold-disarmed-after must be a finite number >= 0")
    if args.no_hold:
        args.hold = None
    elif args.hold is None and args.spawn:
        args.hold = HOLD_DISARMED_AFTER_S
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
    if args.spawn:   # decided once: the report records what the autopilot was given
        args.autopilot_args = spawned_autopilot_args(args)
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
        if args.hold is not None:
            wait_for_hold(link, recorder, args.hold)
            print(f"simulated clock held at {recorder.sim_s:g} s: setting the flight up",
                  flush=True)
        result = upload_mission(link, mission.items)
        print(f"mission uploaded: {len(mission.items)} items, {result}; circle = item "
              f"{mission.loiter_seq}, {args.laps} laps", flush=True)
        if args.hold is not None:
            # Arming releases the held clock, so the mode goes first (set while disarmed,
            # entered on arming): both then take effect on the held frame.
            start_mission(link)
            arm(link, recorder, hold_s=args.hold)
        else:
            arm(link, recorder)
            start_mission(link)
        failure = wait_for_landing(link, recorder, args.timeout)
    except (LinkError, ChildExited, OSError, KeyboardInterrupt, SystemExit) as e:
        return stopped(e, args.connect or listen)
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
    configs, config_notes = read_configs(args.config or CONFIG_DIR)
    configs["sim_args"] = list(args.sim_args)          # what the children were given on top
    configs["autopilot_args"] = list(args.autopilot_args)
    if not args.spawn:
        notes.append("--connect: seed and sensors are the running simulator's, not known here")
    report = rpt.build_report(
        analysis, telemetry, seed=args.seed if args.spawn else None,
        sensors=args.sensors if args.spawn else None, laps=args.laps,
        controller_toml=configs.get("controller"), config=configs, mission=str(args.mission),
        notes=mission.notes + notes + config_notes + ([failure] if failure else []))
    deterministic, held_note = held_flight(truth, args.hold)
    report["deterministic"] = deterministic
    report["hold_disarmed_after_s"] = args.hold
    if held_note:
        report["notes"].append(held_note)
    elif args.hold is None:
        report["notes"].append("the simulated clock was not held (--no-hold or --connect): "
                               "the commands took effect on wall-clock-dependent frames")
    report = rpt.strict_json(report)
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    if len(analysis.time_s):
        from gcs_scripts.plot import plot_tracking   # matplotlib only when there is a plot
        how = f"sensors {args.sensors}, seed {args.seed}" if args.spawn else args.connect
        plot_tracking(analysis, out / "tracking.png", title=f"{args.laps} laps, {how}:")
    print()
    print(rpt.format_table(report))
    print(f"\nwritten to {out}/: report.json, flight.tlog"
          + (", truth.csv" if args.spawn else "") + (", tracking.png" if len(analysis.time_s) else "")
          + (f", {ONBOARD_LOG}/ (the autopilot's log)" if (out / ONBOARD_LOG).is_dir() else ""))
    if failure:
        print(failure, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
