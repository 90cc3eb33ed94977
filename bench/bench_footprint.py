# bench_footprint.py - the autopilot's footprint: start-up, memory, CPU share, imports
"""What the autopilot costs a companion computer, measured through the real processes.

Each run starts ``python -m sitl --speed 1`` (real time, perfect sensors), waits until
it listens, then starts ``python -m autopilot`` (as `gcs_scripts.spawn.Children` starts
them), with two ground-station links: this script's and the one
``gcs_scripts.fly_circle --connect`` flies the one-lap circle mission on. Per run:

  first_heartbeat_s     wall time from the autopilot's exec to its first HEARTBEAT on a
                        ground-station link (its imports, the start-up LQR design, the
                        links opened); `first_heartbeat_cpu_s` the CPU time it had used
                        then (utime + stime: what a busy machine inflates less)
  estimate_healthy_s    wall time from the exec to the first SYS_STATUS with
                        MAV_SYS_STATUS_AHRS healthy (the estimator converged)
  ready_to_arm_s        ... with MAV_SYS_STATUS_PREARM_CHECK healthy: the bit is the
                        commander's ``armable``, the same checks ``arm()`` makes (estimate
                        healthy, on the ground, no failsafe refusal, a law fit for the
                        loop delay), so "an arm sent now is accepted", without arming.
                        SYS_STATUS is asked at 50 Hz (SET_MESSAGE_INTERVAL) until then,
                        then reset. In real time simulated time is wall time (less what
                        the simulator slips): `*_sim_s` (time_boot_ms, from the
                        simulator's clock start at the autopilot's first answer) is the
                        part spent converging or waiting, `worker_before_ready` whether a
                        late loop had started the delay design worker by then (arming
                        waits for its design)
  rss_mb, hwm_mb        VmRSS and VmHWM (/proc/PID/status) of the autopilot at ready to
                        arm, and of each process at the end of the circle: the
                        autopilot, its LQR design worker and the multiprocessing
                        resource tracker the worker's pool starts (both children of the
                        autopilot, `autopilot.control.delay_adaptation`), the simulator
  cpu_share             utime + stime over wall time (/proc/PID/stat) while the circle
                        (the LOITER_TURNS item, MISSION_CURRENT) is flown, per process, as
                        a fraction of one core

and, from child interpreters, what importing the autopilot's start modules costs
(``python -X importtime``): the self time summed per top-level package [ms], and the
resident memory each package adds when its modules are imported in the order they
finished importing (dependencies first) [MB].

    python -m bench.bench_footprint --out runs/bench_footprint.json [--runs N]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.output import publish
from gcs_scripts.fly_circle import DEFAULT_MISSION, prepare_circle_mission
from gcs_scripts.link import GcsLink, LinkError, mavlink
from gcs_scripts.spawn import Children
from gcs_scripts.upload_mission import load_mission

__all__ = ["START_MODULES", "import_costs", "fly_once", "run", "main"]

RUNS = 3
#: What `python -m autopilot` imports before its first HEARTBEAT (its __main__ imports
#: the rest of the flight code from autopilot.app after taking its lock).
START_MODULES = ("autopilot.__main__", "autopilot.app")
#: The command measured (replaced, it measures a prototype of the autopilot the same way)
AUTOPILOT = (sys.executable, "-m", "autopilot")
SYS_STATUS_FAST_US = 20_000       # SYS_STATUS every 20 ms until ready: the bit's resolution
START_TIMEOUT_S = 60.0            # wall, for each of the start's steps
FLIGHT_TIMEOUT_S = 300.0          # wall: the one-lap mission takes about 80 s in real time
_CLK_TCK = os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------- /proc readings
def memory_mb(pid: int) -> dict[str, float]:
    """{"rss_mb": VmRSS, "hwm_mb": VmHWM} of process `pid` [MiB]."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, value = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            fields[name] = int(value.split()[0]) / 1024.0   # kB
    return {"rss_mb": fields["VmRSS"], "hwm_mb": fields["VmHWM"]}


def _stat_fields(pid: int) -> list[str]:
    """/proc/PID/stat from field 3 (state) on: the name in field 2 may hold spaces."""
    text = Path(f"/proc/{pid}/stat").read_text()
    return text[text.rindex(")") + 2:].split()


def cpu_s(pid: int) -> float:
    """utime + stime of process `pid` [s] (fields 14 and 15)."""
    fields = _stat_fields(pid)
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def children_of(pid: int) -> dict[str, int]:
    """{role: pid} of the autopilot's child processes: the LQR design worker and the
    resource tracker its (spawn) process pool starts."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if int(_stat_fields(int(entry.name))[1]) != pid:
                continue
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue   # gone meanwhile
        role = ("resource_tracker" if "resource_tracker" in cmdline
                else "lqr_worker" if "multiprocessing" in cmdline else "other")
        found[role] = int(entry.name)
    return found


def _kernel_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------- one flight
def _wait_log(path: Path, text: str, timeout_s: float, children: Children) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in (path.read_text(errors="replace") if path.exists() else ""):
        children.check()
        if time.monotonic() > deadline:
            raise RuntimeError(f"no {text!r} in {path} within {timeout_s:g} s")
        time.sleep(0.01)


class _SimClock:
    """The newest simulated time heard (time_boot_ms [ms]): the simulator's clock, which
    starts at the autopilot's first answer."""

    def __init__(self):
        self.ms = 0

    def __call__(self, msg) -> None:
        self.ms = max(self.ms, getattr(msg, "time_boot_ms", 0))


def _set_interval(link: GcsLink, msg_id: int, interval_us: float) -> None:
    result = link.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us])
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise LinkError(f"SET_MESSAGE_INTERVAL({msg_id}, {interval_us}) refused: {result}")


def fly_once(folder: Path) -> dict:
    """One real-time start and circle; the figures of this run (see the module's doc)."""
    loiter_seq = prepare_circle_mission(load_mission(DEFAULT_MISSION), 1).loiter_seq
    sim_port, fly_port = _kernel_udp_port(), _kernel_udp_port()
    figures: dict = {}
    with Children(stop_timeout_s=5.0) as children:
        link = GcsLink("udpin:127.0.0.1:0", source_system=250)
        link.idle_hooks.append(children.check)
        sim_clock = _SimClock()
        link.observers.append(sim_clock)
        try:
            children.start("sitl", [sys.executable, "-m", "sitl", "--speed", "1", "--port",
                                    str(sim_port), "--sensors", "perfect",
                                    "--truth", str(folder / "truth.csv")],
                           folder / "sitl.log")
            _wait_log(folder / "sitl.log", "waiting for the autopilot", START_TIMEOUT_S,
                      children)
            t_exec = time.monotonic()
            autopilot = children.start("autopilot", [
                *AUTOPILOT, "--sim", f"udp:127.0.0.1:{sim_port}",
                "--gcs", f"udpout:127.0.0.1:{link.conn.port.getsockname()[1]}",
                "--gcs", f"udpout:127.0.0.1:{fly_port}", "--params", str(folder / "params.txt")],
                folder / "autopilot.log").pid
            link.wait_heartbeat(START_TIMEOUT_S)
            figures["first_heartbeat_s"] = time.monotonic() - t_exec
            figures["first_heartbeat_cpu_s"] = cpu_s(autopilot)
            _set_interval(link, mavlink.MAVLINK_MSG_ID_SYS_STATUS, SYS_STATUS_FAST_US)
            figures.update(_until_ready(link, sim_clock, t_exec))
            figures["autopilot_at_ready"] = memory_mb(autopilot)
            figures["worker_before_ready"] = "lqr_worker" in children_of(autopilot)
            _set_interval(link, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 0)   # the default again
            figures.update(_fly_circle(link, folder, fly_port, loiter_seq,
                                       {"autopilot": autopilot,
                                        "sitl": children.pids["sitl"]}))
        finally:
            link.close()
    return figures


def _until_ready(link: GcsLink, sim_clock: _SimClock, t_exec: float) -> dict:
    """Wall [s from the exec] and simulated [s] times of the first SYS_STATUS with the
    estimate healthy (MAV_SYS_STATUS_AHRS) and of the first ready to arm (PREARM_CHECK):
    in between, the other pre-arm checks (in real time, a design for the loop delay)."""
    figures = {}
    deadline = time.monotonic() + START_TIMEOUT_S
    while "ready_to_arm_s" not in figures:
        msg = link.wait_for("SYS_STATUS", deadline - time.monotonic())
        if msg is None:
            raise LinkError(f"not ready to arm within {START_TIMEOUT_S:g} s")
        health = msg.onboard_control_sensors_health
        for bit, name in ((mavlink.MAV_SYS_STATUS_AHRS, "estimate_healthy"),
                          (mavlink.MAV_SYS_STATUS_PREARM_CHECK, "ready_to_arm")):
            if health & bit and f"{name}_s" not in figures:
                figures[f"{name}_s"] = time.monotonic() - t_exec
                figures[f"{name}_sim_s"] = sim_clock.ms / 1e3
    return figures


def _fly_circle(link: GcsLink, folder: Path, fly_port: int, loiter_seq: int,
                pids: dict[str, int]) -> dict:
    """Fly the one-lap mission with fly_circle --connect; CPU and memory over the circle."""
    errors = folder / "fly_circle.err"
    with open(errors, "wb") as err:
        flight = subprocess.Popen(
            [sys.executable, "-m", "gcs_scripts.fly_circle", "--connect",
             f"udpin:127.0.0.1:{fly_port}", "--laps", "1", "--out", str(folder / "flight"),
             "--truth", str(folder / "truth.csv"), "--timeout", str(FLIGHT_TIMEOUT_S)],
            stdout=subprocess.DEVNULL, stderr=err)
    try:
        start = end = None
        deadline = time.monotonic() + FLIGHT_TIMEOUT_S
        while end is None:
            if time.monotonic() > deadline or flight.poll() not in (None, 0):
                raise RuntimeError(f"the circle was not flown (fly_circle: {flight.poll()}): "
                                   + errors.read_text()[-500:])
            msg = link.recv(0.05)
            if msg is None or msg.get_type() != "MISSION_CURRENT":
                continue
            if start is None and msg.seq == loiter_seq:
                pids.update(children_of(pids["autopilot"]))
                start = time.monotonic(), {name: cpu_s(pid) for name, pid in pids.items()}
            elif start is not None and msg.seq != loiter_seq:
                end = time.monotonic(), {name: cpu_s(pid) for name, pid in pids.items()}
                memory = {name: memory_mb(pid) for name, pid in pids.items()}
        wall = end[0] - start[0]
        figures = {"circle_wall_s": wall,
                   "cpu_share": {name: (end[1][name] - start[1][name]) / wall for name in pids},
                   "memory_at_circle_end": memory}
        while flight.poll() is None:   # the landing: read on, so that nothing queues up
            link.recv(0.1)
            if time.monotonic() > deadline:
                raise RuntimeError("fly_circle did not finish")
        if flight.returncode != 0:
            raise RuntimeError(f"fly_circle failed ({flight.returncode}): "
                               + errors.read_text()[-500:])
        report = json.loads((folder / "flight" / "report.json").read_text())
        figures["rms_error_xyz_m"] = report["rms_error_m"]["xyz"]
        return figures
    finally:
        if flight.poll() is None:
            flight.kill()
            flight.wait()


# ------------------------------------------------------------------- the imports
_STDLIB = "python (stdlib)"
MIN_SHOWN_MS, MIN_SHOWN_MB = 5.0, 1.0   # smaller packages are summed as "others"
_IMPORTTIME = re.compile(r"import time:\s+(\d+) \|\s+(\d+) \| (\s*)(\S+)")

_RSS_BY_GROUP = r"""
import importlib, json, sys
def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
groups = json.loads(sys.argv[1])
out = {"interpreter": rss_mb()}
for name, modules in groups:
    before = rss_mb()
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception:   # failed in the measured import too: an optional one tried
            pass
    out[name] = rss_mb() - before
print(json.dumps(out))
"""


def _package(module: str) -> str:
    top = module.split(".")[0]
    return _STDLIB if top in sys.stdlib_module_names else top


def _importtime(modules: tuple[str, ...]) -> list[tuple[str, int]]:
    """(module, self time [us]) in the order each finished importing."""
    done = subprocess.run([sys.executable, "-X", "importtime", "-c",
                           "import " + ", ".join(modules)],
                          capture_output=True, text=True, check=True)
    return [(m[4], int(m[1])) for m in map(_IMPORTTIME.match, done.stderr.splitlines()) if m]


def import_costs(modules: tuple[str, ...] = START_MODULES, runs: int = RUNS) -> dict:
    """Per top-level package: median self time [ms] and resident memory added [MB]."""
    times: dict[str, list[float]] = {}
    memory: dict[str, list[float]] = {}
    totals_ms, totals_mb = [], []
    for _ in range(runs):
        timed = _importtime(modules)
        per_package: dict[str, float] = {}
        groups: dict[str, list[str]] = {}
        finished: dict[str, int] = {}
        for k, (module, self_us) in enumerate(timed):
            package = _package(module)
            per_package[package] = per_package.get(package, 0.0) + self_us / 1e3
            groups.setdefault(package, []).append(module)
            if module == package or package not in finished:
                finished[package] = k
        # Dependencies first: the standard library, then each package when its own
        # __init__ finished (after what it imports eagerly), the autopilot last.
        order = sorted(groups, key=lambda p: (p != _STDLIB, p == "autopilot", finished[p]))
        for package, ms in per_package.items():
            times.setdefault(package, []).append(ms)
        totals_ms.append(sum(per_package.values()))
        done = subprocess.run([sys.executable, "-c", _RSS_BY_GROUP,
                               json.dumps([(p, groups[p]) for p in order])],
                              capture_output=True, text=True, check=True)
        added = json.loads(done.stdout)
        for package, mb in added.items():
            memory.setdefault(package, []).append(mb)
        totals_mb.append(sum(added.values()))
    ms = {p: statistics.median(v) for p, v in times.items()}
    mb = {p: statistics.median(v) for p, v in memory.items()}
    shown = sorted((p for p in ms if ms[p] >= MIN_SHOWN_MS or mb.get(p, 0.0) >= MIN_SHOWN_MB),
                   key=lambda p: -ms[p])
    others = set(ms) - set(shown)
    return {"import_ms_median": statistics.median(totals_ms),
            "import_rss_mb_median": statistics.median(totals_mb),
            "import_ms_by_package": {**{p: ms[p] for p in shown},
                                     "others": sum(ms[p] for p in others)},
            "import_mb_by_package": {"interpreter": mb["interpreter"],
                                     **{p: mb.get(p, 0.0) for p in shown},
                                     "others": sum(mb.get(p, 0.0) for p in others)}}


# ------------------------------------------------------------------------ summary
def _median_of(runs: list[dict], *keys: str) -> float | None:
    values = []
    for r in runs:
        value = r
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        if value is not None:
            values.append(value)
    return statistics.median(values) if values else None


def run(runs: int = RUNS) -> dict:
    flights = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(runs):
            folder = Path(tmp) / f"run{k}"
            folder.mkdir()
            flights.append(fly_once(folder))
    processes = sorted({name for f in flights for name in f["cpu_share"]})
    figures = {
        "runs": runs,
        "first_heartbeat_s_median": _median_of(flights, "first_heartbeat_s"),
        "first_heartbeat_s_runs": [f["first_heartbeat_s"] for f in flights],
        "first_heartbeat_cpu_s_median": _median_of(flights, "first_heartbeat_cpu_s"),
        "estimate_healthy_s_median": _median_of(flights, "estimate_healthy_s"),
        "estimate_healthy_sim_s_median": _median_of(flights, "estimate_healthy_sim_s"),
        "ready_to_arm_s_median": _median_of(flights, "ready_to_arm_s"),
        "ready_to_arm_s_runs": [f["ready_to_arm_s"] for f in flights],
        "ready_to_arm_sim_s_runs": [f["ready_to_arm_sim_s"] for f in flights],
        "worker_before_ready_runs": [f["worker_before_ready"] for f in flights],
        "autopilot_rss_at_ready_mb_median": _median_of(flights, "autopilot_at_ready", "rss_mb"),
        "rss_at_circle_end_mb_median": {
            p: _median_of(flights, "memory_at_circle_end", p, "rss_mb") for p in processes},
        "hwm_at_circle_end_mb_median": {
            p: _median_of(flights, "memory_at_circle_end", p, "hwm_mb") for p in processes},
        "cpu_share_on_circle_median": {p: _median_of(flights, "cpu_share", p)
                                       for p in processes},
        "processes_seen_runs": [sorted(f["cpu_share"]) for f in flights],
        "circle_wall_s_runs": [f["circle_wall_s"] for f in flights],
        "rms_error_xyz_m_runs": [f["rms_error_xyz_m"] for f in flights],
    }
    figures.update(import_costs(runs=runs))
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Measure the autopilot's footprint.")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_footprint.json"),
                        help="the figures as JSON (default runs/bench_footprint.json)")
    parser.add_argument("--runs", type=int, default=RUNS,
                        help=f"real-time starts and circles, and import measurements "
                             f"(default {RUNS}); medians over them")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    publish(run(args.runs), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
