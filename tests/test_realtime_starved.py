# test_realtime_starved.py - real time on a starved core: the vehicle degrades, it does not fall
"""The circle in real-time mode with the autopilot pinned to one core that a busy process
shares (os.sched_setaffinity; the competitor is bounded in time): the scheduler hands the
autopilot the core in slices, frames pile up behind it, and it must absorb them (every
sample estimated, the controller run once on the newest: autopilot/app.py _on_frames),
count them, and fly on. One lap at --speed 1 (real time: what a companion computer
sees, ~100 s of wall time) and at --speed 2 (the same flight in half the wall time: each
frame's budget halved, so the starvation is twice as deep).
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from stack import free_udp_port
from gcs_scripts import fly_circle
from test_e2e_flight import ONE_LAP

CORE = 0
# A busy competitor on CORE for at most this long [s wall] (it is also killed at the end).
COMPETITOR_S = 150.0
_PINNED = ("import os, sys; os.sched_setaffinity(0, {%d}); "
           "os.execv(sys.executable, [sys.executable] + sys.argv[1:])")
_BUSY = ("import os, time; os.sched_setaffinity(0, {%d}); end = time.monotonic() + %g\n"
         "while time.monotonic() < end: pass")

pytestmark = pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2,
                                reason="needs two cores: one starved, one for the rest")


def _starved_flight(out, speed: float):
    """fly_circle --spawn, one lap, perfect sensors, the simulator at `speed` real time,
    the autopilot pinned to CORE beside a busy loop; (code, report, autopilot log)."""
    sim_port, gcs_port = free_udp_port(), free_udp_port()
    argv = ["--laps", "1", "--sensors", "perfect", "--seed", "0", "--no-hold",
            "--out", str(out), "--timeout", str(4 * 60 / speed + 60)]
    args = fly_circle.parse_args(argv)
    (_, sitl), (_, autopilot) = fly_circle.child_commands(args)
    assert autopilot[0] == sys.executable
    pinned = [sys.executable, "-c", _PINNED % CORE, *autopilot[1:]]
    commands = [("sitl", sitl + ["--port", str(sim_port), "--speed", str(speed)]),
                ("autopilot", pinned + ["--sim", f"udp:127.0.0.1:{sim_port}",
                                        "--gcs", f"udpout:127.0.0.1:{gcs_port}"])]
    busy = subprocess.Popen([sys.executable, "-c", _BUSY % (CORE, COMPETITOR_S)])
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    try:
        code = fly_circle.main(argv, commands=commands, listen=f"udpin:127.0.0.1:{gcs_port}")
    finally:
        busy.kill()
        busy.wait()
        for s, h in saved.items():
            signal.signal(s, h)
    report = json.loads((out / "report.json").read_text()) \
        if (out / "report.json").exists() else None
    return code, report, (out / "autopilot.log").read_text()


def _counters(log: str) -> dict:
    """The autopilot exit line's backlog counters."""
    line = [l for l in log.splitlines() if "frames repeated" in l][-1]
    return {"skipped": int(re.search(r"skipped (\d+)", line).group(1)),
            "late": int(re.search(r"cycles over budget (\d+)", line).group(1))}


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_a_starved_autopilot_flies_the_circle_in_real_time(tmp_path, speed):
    # GIVEN the autopilot sharing its core with a busy loop, the simulator at `speed`
    started = time.monotonic()
    code, report, log = _starved_flight(tmp_path, speed)
    # THEN the mission completes and the vehicle stays in control: the circle's RMS error
    # is within 3x the unstarved (lockstep) flight's ONE_LAP figure
    assert code == 0, log[-3000:]
    unstarved = ONE_LAP["rms_error_m.xyz"]
    assert report["rms_error_m"]["xyz"] < 3 * unstarved, (report["rms_error_m"], unstarved)
    # AND at --speed 2 the starvation was real and is counted: frames arrived while the
    # autopilot was off its core and were estimated, not flown one by one (measured on
    # the flight core: 72 of ~15 000 frames skipped, 3.64 mm against 3.04 mm unstarved;
    # before it, 1731 skipped, 33 cycles late, 4.3 mm; with the EKF told its sensors,
    # 470 skipped, 1.08 mm against 1.46 mm). At --speed 1 the same share of the core
    # leaves twice the time per frame: 1-4 skipped (1.52 mm; 3.10 mm with the ADIS16448's
    # figures), too few to assert that a faster machine would skip any.
    counters = _counters(log)
    if speed >= 2.0:
        assert counters["skipped"] > 0, counters
    print(f"speed {speed}: rms xyz {report['rms_error_m']['xyz'] * 1e3:.2f} mm "
          f"(unstarved {unstarved * 1e3:.2f}), {counters}, "
          f"wall {time.monotonic() - started:.0f} s")
