# test_sitl_stage_times.py - where the simulator's frame time goes, and that the fast path is exact
"""``python -m sitl --stage-times FILE``: per-stage timings of the frames (dynamics,
sensors, encode, socket, truth) as JSON at exit, and the simulator's CPU per frame
(issue 10's target: <= 60 us). Timings are wall time and are not held to figures here
(a loaded 2-core machine): the file's shape, its counts on the simulated clock, and that
the stages account for the frames' wall time are.

The speed work must not change the physics: the compiled RK4 is held bit for bit to
the textbook step built from ``state_derivative`` and the motor model's lag.
"""
from __future__ import annotations

import json
import math
import random
import subprocess
import sys

import pytest

from autopilot.cycle_stats import StageTimes
from autopilot.vehicle.params import load_vehicle
from sitl.dynamics import (PlantConstants, hover_state, rk4_step, rk4_steps,
                           specific_force_body, state_derivative)
from sitl.motors import MotorModel
from sitl.server import CPU_STAGES, STAGES
from test_sitl_wire import ROOT, Answerer, _free_port, _messages, sitl  # noqa: F401 (fixture)


def _check_shape(report: dict, mode: str, frames: int) -> None:
    assert report["process"] == "sitl" and report["mode"] == mode
    assert report["frames"] == frames
    assert set(report["stages"]) == set(STAGES)
    for name, stage in [*report["stages"].items(), ("frame", report["frame"])]:
        assert stage["count"] == frames, name
        assert 0.0 <= stage["median_us"] <= stage["p99_us"], name
        assert stage["total_s"] >= 0.0, name
    # the median of a per-frame sum is at least the median of each of its terms
    cpu = report["cpu_per_frame_us"]
    assert all(cpu >= report["stages"][s]["median_us"] for s in CPU_STAGES)
    assert all(report["stages"][s]["median_us"] > 0.0 for s in CPU_STAGES + ("socket",))


# ------------------------------------------------------------------ through the process

def test_stage_times_of_a_lockstep_run_add_up_to_its_frames(sitl, tmp_path):
    # GIVEN a lockstep simulator writing its truth and its stage times
    out = tmp_path / "stages.json"
    sim = sitl("--sensors", "rtk", "--truth", str(tmp_path / "truth.csv"),
               "--stage-times", str(out))
    ap = Answerer(sim.port)
    try:
        # WHEN 500 frames (2 s simulated) are answered and the simulator is stopped
        # (once it resends the 501st: it is waiting then, its frame fully sent)
        got = ap.fly(500, rotors=[0.8] * 4, armed=True)
        assert ap.datagram(5.0) == got[-1]
        assert sim.stop() == 0
    finally:
        ap.close()
    # THEN the file has every stage for each of the 500 frames stepped (the 501st was
    # sent, never answered), all of them sampled (fewer than the reservoir holds)
    report = json.loads(out.read_text())
    _check_shape(report, "lockstep", 500)
    assert len(got) == 501 and report["samples"] == 500 and report["sample_every"] == 1
    # AND the truth rows were timed (one row a frame)
    assert report["stages"]["truth"]["median_us"] > 0.0
    # AND the stages account for the frames' wall time: only the loop's bookkeeping
    # between two frames (~1 us of a few hundred) is outside them; 0.9 leaves room for a
    # preemption landing there on a loaded machine
    stage_sum = sum(s["total_s"] for s in report["stages"].values())
    assert 0.9 * report["frame"]["total_s"] <= stage_sum <= report["frame"]["total_s"]
    # AND the frames' wall time is the run's, as the exit line measures it apart (clock
    # start to the last frame sent): the frames miss only the unanswered 501st frame's
    # sensing and packing (~100 us of ~0.3 s); 0.9 as above
    assert 0.9 * report["wall_s"] <= report["frame"]["total_s"] <= report["wall_s"]
    # AND the exit log says the medians too
    assert "stage medians: dynamics " in sim.log


def test_stage_times_of_a_real_time_run_show_the_pacing_in_the_socket_stage(sitl, tmp_path):
    # GIVEN a simulator at x2 real time (a frame every 2 ms of wall time), no truth file
    out = tmp_path / "stages.json"
    sim = sitl("--speed", "2", "--stage-times", str(out))
    ap = Answerer(sim.port)
    try:
        # WHEN 200 frames are read and answered, then the simulator stopped
        data = ap.connect()
        for _ in range(200):
            ap.answer(_messages(data)[-2].time_usec)
            data = ap.datagram(5.0)
            assert data is not None
        assert sim.stop() == 0
    finally:
        ap.close()
    report = json.loads(out.read_text())
    # THEN (it may have stepped a few frames more than were read before the stop)
    frames = report["frames"]
    assert frames >= 200
    _check_shape(report, "realtime", frames)
    assert report["stages"]["truth"]["total_s"] == 0.0
    # AND a frame's median wall time is the pacing period, 2 ms: the wall clock is the
    # point of this mode, so it is measured on it, within 2x either way
    assert 1000.0 <= report["frame"]["median_us"] <= 4000.0, report["frame"]
    # AND the sleep is in the socket stage, most of the frame
    assert report["stages"]["socket"]["median_us"] > report["cpu_per_frame_us"]


def test_a_stage_times_file_that_cannot_be_written_fails_at_start(tmp_path):
    # GIVEN a stage-times path in a folder that does not exist
    # WHEN the simulator starts with it
    run = subprocess.run([sys.executable, "-m", "sitl", "--port", str(_free_port()),
                          "--stage-times",
                          str(tmp_path / "missing" / "stages.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    # THEN it exits 1 at once, naming the file, before waiting for any autopilot
    assert run.returncode == 1
    assert "cannot write the stage-times file" in run.stderr
    assert "waiting for the autopilot" not in run.stderr


# ------------------------------------------------------------------ the reservoir

def test_the_reservoir_spreads_its_samples_over_the_whole_run():
    # GIVEN 10 000 frames whose dynamics stage took i us in frame i (0..9999) and whose
    # other stages took a constant 3 us
    times = StageTimes(STAGES, CPU_STAGES)
    for i in range(10_000):
        times.add(1000 * i + 12_000, 1000 * i, 3000, 3000, 3000, 3000)
    report = times.summary("sitl", "lockstep")
    # THEN the counts and totals cover every frame: sum(i) = 49 995 000 us
    dyn = report["stages"]["dynamics"]
    assert dyn["count"] == 10_000 and report["frames"] == 10_000
    assert dyn["total_s"] == pytest.approx(49.995)
    # AND the samples are bounded and spread over the whole run (every 4th frame once
    # 8192 would not fit), so median and p99 are those of all frames: 4999.5 us and
    # 9899 us by hand, within the 4-frame spacing (a ring of the newest 4096 frames
    # would say 7952 and 9958)
    assert report["samples"] <= StageTimes.SAMPLES and report["sample_every"] == 4
    assert dyn["median_us"] == pytest.approx(4999.5, abs=4.0)
    assert dyn["p99_us"] == pytest.approx(9899.0, abs=4.0)
    assert report["stages"]["sensors"]["median_us"] == 3.0
    # AND the CPU per frame is dynamics + sensors + encode of the same frames: i + 6 us
    assert report["cpu_per_frame_us"] == pytest.approx(4999.5 + 6.0, abs=4.0)


# ------------------------------------------------------------------ the RK4 is exact

def _textbook_rk4(x, omega, omega_cmd, dt, c, motors):
    """The textbook step: four derivatives, the motors' exact lag at each stage."""
    lo, hi = motors.omega_min_rad_s, motors.omega_max_rad_s
    cmd = [min(max(w, lo), hi) for w in omega_cmd]
    if motors.decay_full == 0.0:    # instantaneous motors: at the command all step long
        w_start = w_half = w_full = cmd
    else:                           # the exact first-order lag at 0, dt/2 and dt
        w_start = omega
        w_half = [c + (w - c) * motors.decay_half for w, c in zip(omega, cmd)]
        w_full = [c + (w - c) * motors.decay_full for w, c in zip(omega, cmd)]

    def deriv_at(k, h, w):
        return state_derivative([xi + h * ki for xi, ki in zip(x, k)], w, c)

    k1 = state_derivative(x, w_start, c)
    k2 = deriv_at(k1, 0.5 * dt, w_half)
    k3 = deriv_at(k2, 0.5 * dt, w_half)
    k4 = deriv_at(k3, dt, w_full)
    h6 = dt / 6.0
    xn = [xi + h6 * (a + 2.0 * (b + d) + e) for xi, a, b, d, e in zip(x, k1, k2, k3, k4)]
    n = 1.0 / math.sqrt(xn[6] * xn[6] + xn[7] * xn[7] + xn[8] * xn[8] + xn[9] * xn[9])
    xn[6:10] = [q * n for q in xn[6:10]]
    if xn[2] < 0.0:
        xn[2] = 0.0
        xn[3] = xn[4] = xn[5] = xn[10] = xn[11] = xn[12] = 0.0
    return xn, list(w_full)


def _random_cases(n: int, seed: int = 11):
    """(state, rotor speeds, command): flying, tumbling, on the ground (one in five at
    rest on it), pressed into it, commands beyond the limits."""
    rng = random.Random(seed)
    for i in range(n):
        q = [rng.gauss(0.0, 1.0) for _ in range(4)]
        norm = math.sqrt(sum(v * v for v in q))
        x = [rng.uniform(-5, 5), rng.uniform(-5, 5),
             rng.choice([0.0, -1e-3, rng.uniform(0.0, 10.0)]),
             *(rng.uniform(-3, 3) for _ in range(3)), *(v / norm for v in q),
             *(rng.uniform(-4, 4) for _ in range(3))]
        if i % 5 == 0:
            x = hover_state((0.0, 0.0, 0.0))
        yield (x, [rng.uniform(0.0, 877.0) for _ in range(4)],
               [rng.uniform(-300.0, 1200.0) for _ in range(4)])


def _motors(kind: str) -> MotorModel:
    p = load_vehicle()
    return {"lagged": MotorModel(p.motor_time_constant_s, p.rotor_speed_max_rad_s, 1e-3),
            "instant": MotorModel(0.0, p.rotor_speed_max_rad_s, 1e-3),
            "reversible": MotorModel(0.0, math.inf, 1e-3, omega_min_rad_s=-math.inf)}[kind]


@pytest.mark.parametrize("motor_kind", ["lagged", "instant", "reversible"])
def test_the_compiled_rk4_step_is_the_textbook_step_bit_for_bit(motor_kind):
    # GIVEN the paper's vehicle, motors with lag, without, and reversible (the paper's
    # idealised actuators), and 5000 random cases (5000: a one-ulp slip in a small term
    # is often absorbed by the sum it joins, so many states are needed to see one)
    c, motors = PlantConstants(load_vehicle()), _motors(motor_kind)
    for i, (x, omega, cmd) in enumerate(_random_cases(5000)):
        # WHEN both take one 1 ms step
        got = rk4_step(x, omega, cmd, 1e-3, c, motors)
        want = _textbook_rk4(x, omega, cmd, 1e-3, c, motors)
        # THEN state and rotor speeds are the same doubles
        assert got == want, (i, x, omega, cmd)


@pytest.mark.parametrize("motor_kind", ["lagged", "instant"])
def test_four_steps_at_once_are_four_textbook_steps_and_say_when_it_landed(motor_kind):
    # GIVEN random cases as above (a frame is 4 steps of 1 ms with the command held)
    c, motors = PlantConstants(load_vehicle()), _motors(motor_kind)
    landed = 0
    for i, (x, omega, cmd) in enumerate(_random_cases(1000, seed=5)):
        # WHEN rk4_steps takes the four steps in one call, and the textbook one by one
        got_x, got_w, touchdown = rk4_steps(x, omega, cmd, 1e-3, c, motors, 4)
        want_x, want_w, want_touchdown = x, omega, None
        for _ in range(4):
            before = want_x
            want_x, want_w = _textbook_rk4(want_x, want_w, cmd, 1e-3, c, motors)
            if (want_x[2] == 0.0 and want_x[3:6] == [0.0, 0.0, 0.0]
                    and (before[2] > 0.0 or before[5] != 0.0)):
                t = want_touchdown or (0.0, 0.0, 0.0)
                want_touchdown = (t[0] - before[3], t[1] - before[4], t[2] - before[5])
        # THEN they end on the same doubles, and the velocity the ground took away in
        # the landing steps (if one landed; summed over a hop) is reported
        assert (got_x, got_w, touchdown) == (want_x, want_w, want_touchdown), i
        landed += touchdown is not None
    assert landed > 50    # the cases do land


def test_the_specific_force_is_the_derivative_s_acceleration_bit_for_bit():
    # GIVEN random cases, on the ground and off it
    c = PlantConstants(load_vehicle())
    for i, (x, omega, _) in enumerate(_random_cases(2000, seed=3)):
        # WHEN the accelerometer's specific force is taken from the written-out formula
        # and from state_derivative's acceleration plus gravity, rotated into the body
        # THEN they are the same doubles
        assert specific_force_body(x, omega, c) == derivative_specific_force(x, omega, c), i


def derivative_specific_force(x, omega, c):
    """The accelerometer's reading built from ``state_derivative``: its acceleration plus
    gravity, rotated world -> body with the transpose of the attitude's rotation."""
    d = state_derivative(x, omega, c)
    fx, fy, fz = d[3], d[4], d[5] + c.g
    qw, qx, qy, qz = x[6:10]
    return ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy + qw * qz) * fy
            + 2 * (qx * qz - qw * qy) * fz,
            2 * (qx * qy - qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy
            + 2 * (qy * qz + qw * qx) * fz,
            2 * (qx * qz + qw * qy) * fx + 2 * (qy * qz - qw * qx) * fy
            + (1 - 2 * (qx * qx + qy * qy)) * fz)
