# test_e2e_flight.py - whole flights: fly_circle --spawn-equivalent, and lockstep determinism
"""End-to-end: the real simulator and autopilot as child processes, on free ports.

1. One lap of the paper's circle flown by ``gcs_scripts.fly_circle.main`` exactly as
   ``--spawn`` does it, but with the children's command lines pointed at free ports
   (``main(commands=..., listen=...)``; instance 0's 4560/14540 are never touched), and
   the report checked against DESIGN.md.
2. Determinism through the product: fly_circle --spawn passes ``--hold-disarmed-after
   3`` to the simulator, which then stands still at 3 s simulated until the autopilot
   answers armed; the script uploads, sets AUTO.MISSION and arms meanwhile, so its
   commands take effect on that frame whatever the wall clock does, and the clock stops
   again one frame after the disarm. Two such flights with the same seed and the noisy
   `gps` profile give byte-identical truth.csv; another seed gives another one. (Without
   the hold the arming landed on a wall-clock-dependent frame: measured at 5.42 / 5.76 /
   6.46 s sim in three flights, truth.csv different from the first armed row on.)
3. Determinism of the autopilot itself, under a chatty ground station: a ClockGate
   (tests/stack.py) relays the simulator link and stops the clock while a test's
   commands are sent, then the same flight with GCS traffic all flight long gives the
   same truth as a quiet one.
"""
from __future__ import annotations

import json
import math
import signal
import time
import tomllib
from pathlib import Path

import pytest

from stack import PROJECT, ClockGate, Item, Stack, free_udp_port, mavlink as M, read_truth
from gcs_scripts import fly_circle
from autopilot.commander import LANDED_HEIGHT_M, LANDED_TIME_S
from autopilot.links.mavlink import mavutil

# ONE lap, --sensors perfect, seed 0, EKF, flown by this file's `one_lap` procedure. The
# flight is deterministic (fly_circle holds the clock for its setup): three flights gave
# the same truth.csv byte for byte and these figures to every digit. Checked two-sided,
# +-FIGURE_REL: a figure 20 % worse, or suddenly much better, is a change to look at.
# After a change to the estimator, controller or config, re-measure with
#   .venv/bin/python -m pytest tests/test_e2e_flight.py -k tight_tracking -rP -q
# (it prints the measured table, and so does its failure message) and paste it here.
ONE_LAP = {                                  # report.json key: measured [m]
    "rms_error_m.xyz": 0.001459,         # the default law, the paper's LQR with the
    "max_error_m": 0.003172,             # disturbance observer, the EKF told its sensors
    "radial_rms_m.radial": 0.001147,     # ([tuning.perfect]: 3.17 mm, 7.12 mm max with
    "radial_rms_m.height": 0.0001264,    # the ADIS16448's figures)
    "estimator_rms_error_m.xyz": 0.00275,
}
FIGURE_REL = 0.2
# Peak rotor speed: hover is sqrt(m g / (4 cT)) = 620.3 rad/s (vehicle.toml), the
# reference asks at most 1 m/s^2 up (trajectory.DEFAULT_ACCEL_M_S2): 651 rad/s; measured
# 670.05 rad/s (the feedback on top). Saturated fraction: measured 0 (no rotor at a limit).
PEAK_ROTOR_MAX_RAD_S = 700.0

REPORT_KEYS = {  # DESIGN.md, "report.json holds at least"
    "rms_error_m", "max_error_m", "rms_error_steady_m", "estimator_rms_error_m",
    "sim_time_s", "wall_time_s", "real_time_factor", "peak_rotor_speed_rad_s",
    "saturated_fraction", "autopilot_cycle_us", "controller", "estimator", "seed", "config",
    "radial_rms_m"}
XYZ = {"x", "y", "z", "xyz"}


def _tlog(path: Path) -> list:
    """Every message in a fly_circle flight.tlog."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (m := log.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            out.append(m)
    log.close()
    return out


def _fly_circle(out: Path, *options: str) -> tuple[int, dict | None, float]:
    """`python -m gcs_scripts.fly_circle --spawn --out OUT --timeout 120 OPTIONS`, the
    children on free ports; (exit code, report or None, wall seconds)."""
    sim_port, gcs_port = free_udp_port(), free_udp_port()
    argv = [*options, "--out", str(out), "--timeout", "120"]
    args = fly_circle.parse_args(argv)
    # fly_circle.child_commands(args), with the ports made explicit
    (_, sitl), (_, autopilot) = fly_circle.child_commands(args)
    commands = [("sitl", sitl + ["--port", str(sim_port)]),
                ("autopilot", autopilot + ["--sim", f"udp:127.0.0.1:{sim_port}",
                                           "--gcs", f"udpout:127.0.0.1:{gcs_port}"])]
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)}
    started = time.monotonic()
    try:
        code = fly_circle.main(argv, commands=commands, listen=f"udpin:127.0.0.1:{gcs_port}")
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
    wall = time.monotonic() - started
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else None
    return code, report, wall


@pytest.fixture(scope="module")
def one_lap(tmp_path_factory):
    """`python -m gcs_scripts.fly_circle --spawn --laps 1 --sensors perfect --seed 0`,
    children on free ports; (exit code, out dir, report, wall seconds)."""
    out = tmp_path_factory.mktemp("one_lap")
    code, report, wall = _fly_circle(out, "--laps", "1", "--sensors", "perfect", "--seed", "0")
    return code, out, report, wall


def test_one_lap_completes_and_writes_every_output(one_lap):
    code, out, _, _ = one_lap
    # GIVEN fly_circle's --spawn flight of one lap (perfect sensors)
    # THEN it exits 0 (so within its --timeout 120 s wall, the only wall-clock bound: the
    # speed is make bench's to measure) and writes report.json, flight.tlog, truth.csv, ...
    assert code == 0, (out / "autopilot.log").read_text()[-2000:]
    for name in ("report.json", "flight.tlog", "truth.csv", "tracking.png", "sitl.log",
                 "autopilot.log"):
        assert (out / name).stat().st_size > 0, name
    # AND the children exited cleanly (SIGINT from Children.stop: status 0, exit lines)
    assert "exit (SIGINT)" in (out / "sitl.log").read_text()
    assert "frames repeated" in (out / "autopilot.log").read_text()
    # AND the autopilot says at its start which noise figures its estimator flies (the
    # ones fly_circle told it for the perfect sensors)
    start = next(line for line in (out / "autopilot.log").read_text().splitlines()
                 if line.startswith("autopilot: system"))
    assert "estimator tuning perfect, signing off" in start, start
    # AND the report records the arguments the autopilot was given, that one among them
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["autopilot_args"] == ["--estimator-tuning", "perfect"]


def test_one_lap_report_has_design_keys_and_tight_tracking(one_lap):
    _, _, r, _ = one_lap
    # GIVEN the report of one lap
    # THEN it has every key DESIGN.md lists, strict JSON (no NaN)
    assert REPORT_KEYS <= set(r), REPORT_KEYS - set(r)
    for key in ("rms_error_m", "rms_error_steady_m", "estimator_rms_error_m"):
        assert set(r[key]) == XYZ, key
    assert set(r["radial_rms_m"]) == {"radial", "height"}
    assert set(r["autopilot_cycle_us"]) == {"p50", "p99", "max"}
    assert set(r["config"]) >= {"vehicle", "controller", "estimator", "sensors"}
    # AND one lap has no "second lap on": the steady figures are null, and a note says so
    assert all(v is None for v in r["rms_error_steady_m"].values())
    assert any("second lap" in n for n in r["notes"])
    # AND the tracking over the circle segment is the measured one (ONE_LAP), +-20 %
    measured = {key: _figure(r, key) for key in ONE_LAP}
    table = "\n".join(f'    "{key}": {value:.4g},' for key, value in measured.items())
    print(f"measured (paste into ONE_LAP):\n{table}")
    off = [key for key, value in measured.items()
           if value != pytest.approx(ONE_LAP[key], rel=FIGURE_REL)]
    assert not off, f"{off} off ONE_LAP by more than {FIGURE_REL:.0%}; measured:\n{table}"
    # AND the circle is the mission's (centre at home, 10 m), flown once
    assert r["circle"]["radius_m"] == 10.0
    assert r["circle"]["centre_north_east_m"] == pytest.approx([0.0, 0.0], abs=1e-6)
    assert r["circle"]["laps_flown"] == pytest.approx(1.0, abs=0.01)
    # AND the rest is plausible: one lap is 20 s, the mission ~60 s simulated
    assert 50 < r["sim_time_s"] < 90
    # AND the rotors worked harder than hover, but not near their limit: none saturated
    with open(PROJECT / "config" / "vehicle.toml", "rb") as f:
        paper = tomllib.load(f)["paper"]
    hover = math.sqrt(paper["m"] * paper["g"] / (4 * paper["cT"]))
    assert hover == pytest.approx(620.3, abs=0.05)
    assert hover < r["peak_rotor_speed_rad_s"] < PEAK_ROTOR_MAX_RAD_S
    assert r["saturated_fraction"] == 0.0
    assert (r["controller"]["name"], r["estimator"], r["seed"], r["sensors"], r["laps"]) == (
        "lqr+dob", "ekf", 0, "perfect", 1)
    # AND the flight was held for its setup (fly_circle's default): reproducible
    assert (r["deterministic"], r["hold_disarmed_after_s"]) == (True, 3.0)


def _figure(report: dict, key: str) -> float:
    """report["a"]["b"] for key "a.b"."""
    value = report
    for part in key.split("."):
        value = value[part]
    return value


def test_one_lap_reaches_every_item_and_ends_disarmed_on_the_ground(one_lap):
    _, out, _, _ = one_lap
    msgs = _tlog(out / "flight.tlog")
    vehicle = [m for m in msgs if m.get_srcSystem() == 1]
    # GIVEN the flight's telemetry log and truth
    # THEN every mission item (rows 1..5 of circle.waypoints: seq 0..4) was reached, in order
    reached = [m.seq for m in vehicle if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2, 3, 4]
    # AND the vehicle ended disarmed and on the ground
    beats = [m for m in vehicle if m.get_type() == "HEARTBEAT" and m.type == M.MAV_TYPE_QUADROTOR]
    assert any(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED for m in beats)
    assert not beats[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    landed = [m.landed_state for m in vehicle if m.get_type() == "EXTENDED_SYS_STATE"]
    assert M.MAV_LANDED_STATE_IN_AIR in landed and landed[-1] == M.MAV_LANDED_STATE_ON_GROUND
    # AND the truth agrees: it ends with the frame the vehicle disarmed on (the simulator
    # holds the clock there; `armed` is still 1 in that row, the disarming answer is never
    # applied), at rest on the ground 10 m north of home (the LAND item)
    header, rows = read_truth(out / "truth.csv")
    last = dict(zip(header, rows[-1]))
    sitl_log = (out / "sitl.log").read_text()
    assert f"disarmed: clock held at t={last['time_s']:.3f} s" in sitl_log
    assert last["armed"] == 1
    assert last["up_m"] == pytest.approx(0.0, abs=0.02)
    assert (last["north_m"], last["east_m"]) == pytest.approx((10.0, 0.0), abs=0.1)
    assert max(dict(zip(header, r))["up_m"] for r in rows) == pytest.approx(5.0, abs=0.1)


# ------------------------------------------------ determinism through fly_circle
HOLD_FRAME = 750   # fly_circle's --hold-disarmed-after 3: frame 750 (3.000 s) is held


@pytest.fixture(scope="module")
def circle_flights(tmp_path_factory):
    """One lap with the `gps` profile, as `fly_circle --spawn --laps 1 --sensors gps
    --seed N` flies it: seed 7 twice, seed 8 once. {name: (code, report, truth, wall)}."""
    out = tmp_path_factory.mktemp("circle_flights")
    flights = {}
    for name, seed in (("a", 7), ("b", 7), ("other_seed", 8)):
        code, report, wall = _fly_circle(out / name, "--laps", "1", "--sensors", "gps",
                                         "--seed", str(seed))
        truth = (out / name / "truth.csv").read_bytes()
        flights[name] = (code, report, truth, wall)
    flights["dir"] = out
    return flights


def test_fly_circle_same_seed_gives_the_same_truth_byte_for_byte(circle_flights):
    # GIVEN two fly_circle --spawn flights of one lap, noisy sensors (gps), seed 7
    (code_a, rep_a, a, _), (code_b, rep_b, b, _) = circle_flights["a"], circle_flights["b"]
    # THEN both completed (within fly_circle's --timeout 120 s wall), held for their
    # setup, and say they are reproducible
    assert code_a == code_b == 0
    assert rep_a["deterministic"] is True and rep_b["deterministic"] is True
    # AND their truth files are identical, byte for byte (their wall times are not)
    assert a == b
    # AND the file is the whole flight, frames 0 .. the disarm frame: disarmed up to the
    # held 3 s frame, armed from the next one to the end, ~58 s
    rows = a.decode().splitlines()[1:]
    armed = [line.rsplit(",", 1)[1] for line in rows]
    assert armed == ["0"] * (HOLD_FRAME + 1) + ["1"] * (len(rows) - HOLD_FRAME - 1)
    assert 40 < len(rows) * 0.004 < 90
    last_t = float(rows[-1].split(",", 1)[0])
    for name in ("a", "b"):
        log = (circle_flights["dir"] / name / "sitl.log").read_text()
        assert f"disarmed: clock held at t={last_t:.3f} s" in log
        assert "exit (SIGINT)" in log   # stopped cleanly, truth flushed


def test_fly_circle_another_seed_gives_another_truth(circle_flights):
    # GIVEN the same flight with seed 8 instead of 7
    _, _, a, _ = circle_flights["a"]
    code, report, other, _ = circle_flights["other_seed"]
    assert code == 0 and report["deterministic"] is True
    rows_a, rows_o = a.decode().splitlines(), other.decode().splitlines()
    # THEN the files differ; on the ground, disarmed, the truth has no noise in it, so
    # they agree (header and frames 0..750) up to the arming and part from there on
    assert a != other
    first_diff = next(i for i, (x, y) in enumerate(zip(rows_a, rows_o)) if x != y)
    assert HOLD_FRAME + 1 < first_diff < HOLD_FRAME + 1 + 250   # within 1 s of arming


@pytest.mark.parametrize("name", ["a", "other_seed"])
def test_a_gps_flight_lands_once_and_disarms_soon_after_its_landing(circle_flights, name):
    # GIVEN one lap with the gps profile (seeds 7 and 8); in seed 8 the estimate's height
    # improves during the flight by 0.8 m, so the ground ends up 0.8 m above home: the
    # vehicle sat there pushing down at idle (34-75 % of its cycles saturated, Landed
    # said 23 times, 80-200 s simulated) until the landed detector also read the thrust.
    # THEN each says Landed once, few cycles saturate (measured 2.3 % and 7.5 %), and the
    # flight ends (on the disarm frame) within landed detection (1 s) + COM_DISARM_LAND
    # (2 s) + 2.5 s for the thrust filter and settling of the true touchdown (measured
    # 1.9 s and 4.8 s; seed 7's estimate says Landed 7 cm up, then the vehicle drops)
    _, report, truth, _ = circle_flights[name]
    log = (circle_flights["dir"] / name / "autopilot.log").read_text()
    assert log.count("autopilot: Landed") == 1, log[-2000:]
    assert report["saturated_fraction"] < 0.10
    rows = [line.split(",") for line in truth.decode().splitlines()[1:]]
    header = truth.decode().split("\n", 1)[0].split(",")
    up, t = header.index("up_m"), header.index("time_s")
    on_ground = next(float(r[t]) for r in reversed(rows) if float(r[up]) > 0.01)
    assert float(rows[-1][t]) - on_ground < 2.0 + LANDED_TIME_S + 2.5


def test_fly_circle_without_hold_does_not_claim_determinism(tmp_path):
    # GIVEN fly_circle's command lines with and without --no-hold
    held = fly_circle.parse_args(["--out", str(tmp_path)])
    free = fly_circle.parse_args(["--out", str(tmp_path), "--no-hold"])
    connect = fly_circle.parse_args(["--connect", "udpin:127.0.0.1:14599"])
    # THEN only the held one passes --hold-disarmed-after (3 s by default) to the simulator
    assert fly_circle.child_commands(held)[0][1][-2:] == ["--hold-disarmed-after", "3"]
    assert "--hold-disarmed-after" not in fly_circle.child_commands(free)[0][1]
    assert (held.hold, free.hold, connect.hold) == (3.0, None, None)
    # AND the report's verdict: not held -> false; held -> only if the truth shows it
    truth = {"time_s": [0.004 * k for k in range(800)], "armed": [0.0] * 751 + [1.0] * 48 + [0.0]}
    assert fly_circle.held_flight(truth, None) == (False, None)
    assert fly_circle.held_flight(truth, 3.0) == (True, None)
    early = {"time_s": truth["time_s"], "armed": [0.0] * 700 + [1.0] * 99 + [0.0]}
    ok, note = fly_circle.held_flight(early, 3.0)
    assert not ok and "armed at 2.800 s, not on the held frame (3.004 s)" in note
    with pytest.raises(SystemExit):
        fly_circle.parse_args(["--no-hold", "--hold-disarmed-after", "2"])


def test_fly_circle_fails_clearly_when_the_hold_comes_before_the_estimator_is_ready(
        tmp_path, monkeypatch, capsys):
    # GIVEN a simulator that holds its clock from 0 s on: the estimator (healthy at ~1 s)
    # never gets there, so arming is refused for ever
    monkeypatch.setattr(fly_circle, "HELD_UNHEALTHY_S", 1.0)
    arm, arming = fly_circle.arm, []

    def timed_arm(*args, **kwargs):   # the wall time fly_circle spends arming, alone
        started = time.monotonic()
        try:
            return arm(*args, **kwargs)
        finally:
            arming.append(time.monotonic() - started)
    monkeypatch.setattr(fly_circle, "arm", timed_arm)
    code, report, _ = _fly_circle(tmp_path, "--laps", "1", "--hold-disarmed-after", "0")
    # THEN fly_circle gives up soon, exit 1, with a message that names the option. Soon:
    # HELD_UNHEALTHY_S (1 s here) plus one 0.5 s retry is ~1.5 s; the window is half the
    # 15 s arm retry it must beat, 5x that, so a loaded machine does not fail it. The
    # children's start-up (load-dependent) is left out by timing arm() alone.
    assert code == 1
    assert len(arming) == 1 and arming[0] < fly_circle.ARM_RETRY_S / 2, arming
    err = capsys.readouterr().err
    assert "arming refused" in err and "not healthy" in err
    assert "later --hold-disarmed-after (now 0 s)" in err and "--no-hold" in err
    assert "clock held at t=0.000 s" in (tmp_path / "sitl.log").read_text()


# ------------------------------------------------------- determinism, gated clock
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
SHORT_MISSION = [Item(M.MAV_CMD_NAV_TAKEOFF, REL, 0, 0, 3.0),
                 Item(M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_FRAME_MISSION, p1=1.0, p2=2.0, p3=-1.0),
                 Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_LOCAL_NED, 4.0, 5.0, -3.0),
                 Item(M.MAV_CMD_NAV_LAND, REL, 0, 0, 0.0)]
ARM_AT_S, END_AT_S = 2.0, 33.0
FRAME_S = 0.004           # the simulator's 250 Hz frame
STREAM_S = 1 / 25.0       # ATTITUDE, LOCAL_POSITION_NED: 25 Hz on the simulated clock


def _gated_flight(tmp_path: Path, name: str, chatter: bool) -> dict:
    """A --sensors gps seed 7 flight whose commands land at ARM_AT_S (simulated);
    stopped at END_AT_S. With `chatter` the GCS also sends traffic all flight long."""
    gate = ClockGate()
    with Stack(tmp_path, sensors="gps", seed=7, name=name, sim_via=gate) as stack:
        gcs = stack.gcs
        gate.hold_at(ARM_AT_S)
        gate.wait_held(30.0, poll=lambda: gcs.recv(0.01))
        # while the simulated clock stands still: upload, AUTO.MISSION, arm
        assert gcs.upload(SHORT_MISSION) == M.MAV_MISSION_ACCEPTED
        assert gcs.command_once(M.MAV_CMD_DO_SET_MODE,
                                [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4]) == M.MAV_RESULT_ACCEPTED
        assert gcs.command_once(M.MAV_CMD_COMPONENT_ARM_DISARM, [1]) == M.MAV_RESULT_ACCEPTED
        gate.release(hold_next_at=END_AT_S)
        deadline, next_chat = time.monotonic() + 60.0, 0.0
        while not gate.holding:
            assert time.monotonic() < deadline, "the flight did not reach END_AT_S"
            gcs.recv(0.005)
            if chatter and time.monotonic() >= next_chat:
                # a busy ground station: heartbeats, an unknown command, mission downloads
                next_chat = time.monotonic() + 0.02
                gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                       M.MAV_STATE_ACTIVE)
                gcs.send_command_long(M.MAV_CMD_DO_SET_SERVO, [1, 1500])
                gcs.mav.mission_request_list_send(*gcs.target, M.MAV_MISSION_TYPE_MISSION)
                gcs.mav.mission_request_int_send(*gcs.target, 2, M.MAV_MISSION_TYPE_MISSION)
        gcs.collect(0.2)
    landed = [i for i, (_, m) in enumerate(gcs.received)
              if m.get_type() == "STATUSTEXT" and m.text == "Landed"]
    return {"codes": stack.exit_codes, "truth": stack.truth_path.read_bytes(),
            "truth_path": stack.truth_path, "log": stack.log("autopilot"),
            "messages": [m for _, m in gcs.received],
            "landed_sim_s": [gcs.sim_ms_at(i) / 1000 for i in landed]}


@pytest.fixture(scope="module")
def gated(tmp_path_factory):
    """Two gated flights, same seed: "a" with a chatty ground station, "b" quiet."""
    out = tmp_path_factory.mktemp("gated")
    return _gated_flight(out, "a", chatter=True), _gated_flight(out, "b", chatter=False)


def test_same_seed_same_truth_byte_for_byte_when_commands_land_on_the_same_frame(gated):
    # GIVEN two spawned sitl + autopilot flights, noisy sensors (gps), the same seed, the
    # same commands at the same simulated instant, one with a chatty ground station
    a, b = gated
    assert a["codes"] == b["codes"] == {"autopilot": 0, "sitl": 0}
    # THEN their truth files are byte-identical: nothing on the wall clock (GCS polling,
    # heartbeats, lockstep resends, mission traffic) changes the flight
    assert a["truth"].count(b"\n") == 1 + round(END_AT_S / 0.004) + 1
    assert a["truth"] == b["truth"]


def test_the_gated_flight_flew_its_mission(gated):
    a, _ = gated
    # GIVEN the gated flight; THEN it armed at ARM_AT_S, reached every item (LAND when
    # its reference touched the ground), went 3 m up, 5 m east and 4 m north, and
    # ended on the ground (east/north within 1.5 m: LOCAL_NED items are about the
    # autopilot's origin, its first GPS fix, 0.5 m noise per axis in this profile)
    header, rows = read_truth(a["truth_path"])
    col = {name: i for i, name in enumerate(header)}
    first_armed = next(r for r in rows if r[col["armed"]] == 1)
    assert first_armed[col["time_s"]] == pytest.approx(ARM_AT_S, abs=0.01)
    reached = [m.seq for m in a["messages"] if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2, 3]
    # The top is the LOCAL_NED waypoint, 3 m above the autopilot's origin: tight in the
    # estimate (LOCAL_POSITION_NED, the same frame). The truth is above the true ground,
    # and the origin is the first GPS fix: off by its vertical error (0.5 m white + 0.8 m
    # slow in this profile) less what the filter learnt since; seed 7 measured 3.50 m
    # true (3.20 m before issue 9's EKF retune), so the truth is held to the receiver's
    # stated 0.94 m vertical sigma.
    top = max(-m.z for m in a["messages"] if m.get_type() == "LOCAL_POSITION_NED")
    assert top == pytest.approx(3.0, abs=0.15)
    assert max(r[col["up_m"]] for r in rows) == pytest.approx(3.0, abs=0.94)
    assert rows[-1][col["east_m"]] == pytest.approx(5.0, abs=1.5)
    assert rows[-1][col["north_m"]] == pytest.approx(4.0, abs=1.5)
    assert rows[-1][col["up_m"]] < 0.05


def test_with_gps_noise_the_vehicle_disarms_2_s_after_it_detects_its_landing(gated):
    a, _ = gated
    header, rows = read_truth(a["truth_path"])
    col = {name: i for i, name in enumerate(header)}
    # GIVEN the gated flight with the gps profile, landing on its last item
    # WHEN its land detector fires once (commander.py: reference on the ground, estimate
    # still for LANDED_TIME_S): "Landed" is sent after the telemetry of the frame it
    # fired on, so that frame is within one stream period after the newest time_boot_ms
    assert len(a["landed_sim_s"]) == 1, a["landed_sim_s"]
    landed_s = a["landed_sim_s"][0]
    # THEN the first disarmed truth row comes COM_DISARM_LAND (PX4's default 2 s) later,
    # plus one frame (a row is written before its frame's answer applies). Measured:
    # "Landed" after the 22.400 s telemetry, first disarmed row 24.428 s (2.028 s).
    first = next((i for i, r in enumerate(rows)
                  if r[col["time_s"]] > ARM_AT_S and r[col["armed"]] == 0), None)
    assert first is not None, "never disarmed"
    delay = rows[first][col["time_s"]] - landed_s
    assert 2.0 <= delay <= 2.0 + STREAM_S + 2 * FRAME_S, delay
    assert "Disarmed (landed)" in a["log"]
    # AND the detector fired near the ground in truth too (below its own 0.3 m on the
    # estimate; measured 0.067 m: the GPS-noisy height holds the vehicle a few cm up
    # until the motors idle), and the vehicle is at rest on the ground, disarmed, to the end
    at_landed = min(rows, key=lambda r: abs(r[col["time_s"]] - landed_s))
    assert at_landed[col["up_m"]] < LANDED_HEIGHT_M
    assert all(r[col["armed"]] == 0 for r in rows[first:])
    assert rows[first][col["up_m"]] == pytest.approx(0.0, abs=0.005)
    assert rows[first][col["v_up_m_s"]] == pytest.approx(0.0, abs=0.01)


@pytest.mark.parametrize("argv, tuning", [
    (["--sensors", "perfect"], ["--estimator-tuning", "perfect"]),
    (["--sensors", "rtk"], []),   # estimator.toml has no [tuning.rtk]: its [ekf] is rtk's
    # the user's own choice is kept, whichever form it takes, and not doubled
    (["--sensors", "perfect", "--autopilot-args", "--estimator-tuning perfect"],
     ["--estimator-tuning", "perfect"]),
    (["--sensors", "perfect", "--autopilot-args=--estimator-tuning=perfect"],
     ["--estimator-tuning=perfect"]),
])
def test_a_spawned_autopilot_is_told_the_sensors_its_estimator_has(tmp_path, argv, tuning):
    # GIVEN fly_circle's command lines for a simulator with these sensors
    args = fly_circle.parse_args(["--out", str(tmp_path), *argv])
    (_, sitl), (_, autopilot) = fly_circle.child_commands(args)
    # THEN the autopilot gets estimator.toml's [tuning.SENSORS] when there is one, once
    assert [a for a in autopilot if a.split("=")[0] == "--estimator-tuning" or
            a in ("perfect", "rtk")] == tuning
    assert sitl[sitl.index("--sensors") + 1] == args.sensors
