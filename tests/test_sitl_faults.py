# test_sitl_faults.py - the simulator's fault injection: --fault, --link-loss, --link-delay-ms
"""Each fault's effect on what the simulator puts on the wire, decoded with pymavlink.

Mostly in-process: a `Simulation` with faults flown beside the same seed without them,
so every difference is the fault's. Three tests go through ``python -m sitl`` (the log
lines and the lossy lockstep link, the delayed real-time link) and one through
``fly_circle`` (the pass-through flags and the report's record of them).
"""
from __future__ import annotations

import json
import math
import random
import re
import time

import pymap3d
import pytest
from pymavlink.dialects.v20 import common as mavlink

from autopilot.vehicle.params import load_vehicle
from sitl import __main__ as sitl_main
from sitl.battery import cell_ocv_v, load_battery_config
from sitl.dynamics import PlantConstants, hover_state, specific_force_body, state_derivative
from sitl.faults import (GLITCH_M, DelayLine, FaultSchedule, FaultSpecError, LinkDelay,
                         LinkModel, parse_fault, parse_link_delay, parse_link_loss)
from sitl.sensors import (FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, FIELDS_MAG,
                          load_sensor_config)
from sitl.server import ARMED_FLAG, FRAME_US, Simulation
from test_sitl_stage_times import derivative_specific_force
from test_sitl_wire import Answerer, SitlProcess, _messages  # noqa: F401
from test_gcs_spawn import (SLEEPER, _mission_file, fake_autopilot,  # noqa: F401 (fixtures)
                            keep_signal_handlers)
from gcs_scripts import fly_circle

VEHICLE = load_vehicle()
BATTERY = load_battery_config()
OMEGA_HOVER = VEHICLE.hover_rotor_speed_rad_s
HOVER_CMD = OMEGA_HOVER / VEHICLE.rotor_speed_max_rad_s
IMU = FIELDS_ACCEL | FIELDS_GYRO
Z_99_9 = 3.2905            # two-sided 99.9 % quantile of the standard normal


def _sim(*faults: str, seed: int = 3, profile: str = "rtk") -> Simulation:
    return Simulation(VEHICLE, load_sensor_config(profile), seed, battery=BATTERY,
                      faults=[parse_fault(f) for f in faults])


def _frames(sim: Simulation, n: int, rotors=0.0, armed=False, hover_at_m=None):
    """`n` frames as {message type: message}, the sim commanded `rotors` throughout;
    `hover_at_m`: start level at that height with every rotor at hover speed."""
    if hover_at_m is not None:
        sim.x = hover_state((0.0, 0.0, hover_at_m))
        sim.omega = [OMEGA_HOVER] * 4
    out = []
    for _ in range(n):
        out.append({m.get_type(): m for m in _messages(sim.frame_datagram())})
        sim.command([rotors] * 4, ARMED_FLAG if armed else 0)
        sim.advance()
    return out


def _gps(frame) -> tuple | None:
    m = frame.get("HIL_GPS")
    return None if m is None else (m.lat, m.lon, m.alt, m.vn, m.ve, m.vd, m.vel, m.cog,
                                   m.eph, m.epv, m.fix_type, m.satellites_visible)


def _sensor(frame) -> tuple:
    m = frame["HIL_SENSOR"]
    return (m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro, m.xmag, m.ymag, m.zmag,
            m.abs_pressure, m.pressure_alt, m.temperature, m.fields_updated)


# ------------------------------------------------------------------ parsing

@pytest.mark.parametrize("spec, kind, start, duration, extra", [
    ("gps-loss@10+5", "gps-loss", 10.0, 5.0, {}),
    ("gps-glitch@2.5", "gps-glitch", 2.5, None, {}),
    ("baro-loss@0+1e+2", "baro-loss", 0.0, 100.0, {}),     # an exponent's '+' is not DUR's
    ("mag-loss@1e1+0.5", "mag-loss", 10.0, 0.5, {}),
    ("imu-nan@3+0.004", "imu-nan", 3.0, 0.004, {}),
    ("motor:4:0@20", "motor", 20.0, None, {"rotor": 4, "efficiency": 0.0}),
    ("motor:1:0.65@7+3", "motor", 7.0, 3.0, {"rotor": 1, "efficiency": 0.65}),
    ("battery:12.5@60", "battery", 60.0, None, {"percent": 12.5}),
])
def test_a_fault_spec_is_parsed_into_its_kind_window_and_parameters(spec, kind, start,
                                                                      duration, extra):
    # WHEN a good spec is parsed
    f = parse_fault(spec)
    # THEN kind, window and parameters are the ones written
    assert (f.kind, f.start_s, f.duration_s, f.spec) == (kind, start, duration, spec)
    for name, value in extra.items():
        assert getattr(f, name) == value


@pytest.mark.parametrize("spec, why", [
    ("gps-lost@1", "unknown fault 'gps-lost'"),
    ("gps-loss", "expected KIND@T"),
    ("gps-loss@-1", "T must be >= 0"),
    ("gps-loss@1+0", "DUR must be > 0"),
    ("gps-loss@1+-2", "DUR must be > 0"),
    ("gps-loss@nan", "must be finite"),
    ("gps-loss@1+inf", "must be finite"),
    ("gps-loss@soon", "not a number"),
    ("motor:0:0.5@1", "rotor I must be 1..4"),
    ("motor:5:0.5@1", "rotor I must be 1..4"),
    ("motor:1:1.5@1", "EFF must be in [0, 1]"),
    ("motor:1:-0.1@1", "EFF must be in [0, 1]"),
    ("motor:1@1", "motor:I:EFF"),
    ("battery:101@1", "PCT must be in [0, 100]"),
    ("battery:-1@1", "PCT must be in [0, 100]"),
    ("battery:20@1+5", "takes no +DUR"),
    ("imu-nan:3@1", "takes no parameters"),
])
def test_a_bad_fault_spec_says_why(spec, why):
    with pytest.raises(FaultSpecError, match=re.escape(why)):
        parse_fault(spec)


@pytest.mark.parametrize("argv, why", [
    (["--fault", "motor:9:0.5@1"], "argument --fault: 'motor:9:0.5@1': rotor I must be 1..4"),
    (["--fault", "gps-loss@-3"], "argument --fault: 'gps-loss@-3': T must be >= 0"),
    (["--fault", "battery:20@1+5"], "argument --fault: 'battery:20@1+5': a battery fault"),
    (["--link-loss", "1"], "argument --link-loss: P must be in [0, 1)"),
    (["--link-loss", "nan"], "argument --link-loss: P must be finite"),
    (["--speed", "1", "--link-delay-ms", "10:20"], "argument --link-delay-ms: J must be in"),
    (["--speed", "1", "--link-delay-ms", "-5"], "argument --link-delay-ms: D must be >= 0"),
    (["--link-delay-ms", "20:10"], "--link-delay-ms needs real time (--speed X)"),
])
def test_a_bad_fault_flag_is_an_argparse_error_naming_the_flag(argv, why, capsys):
    # WHEN the simulator's command line holds a bad fault flag
    with pytest.raises(SystemExit) as info:
        sitl_main.parse_args(argv)
    # THEN it exits 2 (argparse's usage error), naming the flag and why
    assert info.value.code == 2
    assert why in capsys.readouterr().err


def test_the_fault_flags_are_in_help_and_reach_the_options(capsys, monkeypatch):
    # GIVEN --help (on a wide terminal: argparse would break "baro-loss" at its hyphen)
    monkeypatch.setenv("COLUMNS", "400")
    with pytest.raises(SystemExit) as info:
        sitl_main.parse_args(["--help"])
    text = capsys.readouterr().out
    assert info.value.code == 0
    for flag in ("--fault KIND@T[+DUR]", "--link-loss P", "--link-delay-ms D[:J]"):
        assert flag in text
    for kind in ("gps-loss", "gps-glitch", "baro-loss", "mag-loss", "imu-nan", "motor:I:EFF",
                 "battery:PCT"):
        assert kind in text
    # AND a good command line gives the options the server reads
    o = sitl_main.parse_args(["--speed", "1", "--fault", "gps-loss@2+1", "--fault",
                              "motor:2:0.5@3", "--link-loss", "0.05", "--link-delay-ms", "20:10"])
    assert [f.spec for f in o.faults] == ["gps-loss@2+1", "motor:2:0.5@3"]
    assert (o.link_loss, o.link_delay) == (0.05, LinkDelay(20.0, 10.0))
    assert parse_link_delay("15") == LinkDelay(15.0, 0.0) and parse_link_loss("0") == 0.0


# ------------------------------------------------------------------ seeding

def test_before_its_faults_start_a_flight_is_byte_for_byte_the_one_without_them():
    # GIVEN the same seed with every kind of fault scheduled from 1 s, and without any
    # (rtk noise, a climb on 0.8 of full speed)
    faulty = _sim("gps-glitch@1", "gps-loss@1.5", "baro-loss@1", "mag-loss@1", "imu-nan@1.2",
                  "motor:1:0.5@1", "battery:10@1")
    clean = _sim()
    for k in range(300):
        a, b = faulty.frame_datagram(), clean.frame_datagram()
        # THEN every frame before 1 s (frame 250) is the same bytes, truth included,
        # and the frame at 1 s is not (the faults start there)
        assert (a == b) == (k < 250), k
        for s in (faulty, clean):
            s.command([0.8] * 4, ARMED_FLAG)
            s.advance()


def test_the_glitch_bearing_comes_from_the_seed_and_its_own_generator():
    # GIVEN the same glitch under two seeds, and under one seed again
    b3 = FaultSchedule([parse_fault("gps-glitch@1")], 3).bearings_rad[0]
    b4 = FaultSchedule([parse_fault("gps-glitch@1")], 4).bearings_rad[0]
    again = FaultSchedule([parse_fault("gps-loss@0"), parse_fault("gps-glitch@1")], 3)
    # THEN a seed gives one bearing however the other faults are listed, and another
    # seed another bearing (1 deg apart at least: a 1-in-180 chance of a false alarm
    # for one pair of seeds, fixed here, so not flaky)
    assert again.bearings_rad[1] == b3
    assert abs(math.remainder(b3 - b4, 2 * math.pi)) > math.radians(1.0)


# ------------------------------------------------------------------ the sensors

def test_gps_loss_silences_the_receiver_exactly_in_its_window_and_fixes_resume_as_before():
    # GIVEN rtk sensors, GPS at 10 Hz (every 25th frame), lost from 1.0 s for 0.5 s
    lost = _frames(_sim("gps-loss@1+0.5"), 500)
    clean = _frames(_sim(), 500)
    for k, (a, b) in enumerate(zip(lost, clean)):
        t = k * FRAME_US / 1e6
        # THEN no HIL_GPS in [1.0, 1.5) s; a fix on every GPS frame outside it, the same
        # fields as without the fault (the receiver kept tracking while silent)
        if 1.0 <= t < 1.5:
            assert _gps(a) is None, k
        else:
            assert _gps(a) == _gps(b), k
        assert (_gps(b) is not None) == (k % 25 == 0)
    assert sum(_gps(f) is not None for f in lost) == 20 - 5


def test_a_gps_glitch_moves_the_fix_20_m_on_one_bearing_and_nothing_else():
    # GIVEN the same seed with a glitch from 0.5 s for 1 s, and without
    glitched = _frames(_sim("gps-glitch@0.5+1"), 500)
    clean = _frames(_sim(), 500)
    bearings = []
    for k in range(0, 500, 25):
        a, b = glitched[k]["HIL_GPS"], clean[k]["HIL_GPS"]
        # WHEN the glitched fix is put in the clean fix's local frame
        e, n, u = pymap3d.geodetic2enu(a.lat * 1e-7, a.lon * 1e-7, a.alt * 1e-3,
                                       b.lat * 1e-7, b.lon * 1e-7, b.alt * 1e-3)
        if 0.5 <= k * 0.004 < 1.5:
            # THEN it is 20.0 m off horizontally (1e-7 deg is 1.1 cm: 2 cm allowed), not
            # vertically, on one bearing throughout
            assert math.hypot(e, n) == pytest.approx(GLITCH_M, abs=0.02), k
            assert u == pytest.approx(0.0, abs=1e-3)
            bearings.append(math.atan2(e, n))
        else:
            assert (a.lat, a.lon) == (b.lat, b.lon), k
        # AND velocity, course, accuracy and the rest of the frame are untouched (the
        # same noise draws: the glitch's bearing has its own generator)
        assert (a.vn, a.ve, a.vd, a.vel, a.cog, a.eph, a.epv, a.alt) == (
            b.vn, b.ve, b.vd, b.vel, b.cog, b.eph, b.epv, b.alt)
        assert _sensor(glitched[k]) == _sensor(clean[k])
    assert len(bearings) == 10
    assert max(bearings) - min(bearings) < math.radians(0.2)
    assert bearings[0] == pytest.approx(math.remainder(
        FaultSchedule([parse_fault("gps-glitch@0.5+1")], 3).bearings_rad[0], 2 * math.pi),
        abs=math.radians(0.2))


def test_baro_and_mag_loss_clear_their_bits_exactly_in_their_windows_and_hold_stale_values():
    # GIVEN baro lost from 0.202 s (between frames: the first lost frame is 0.204 s) to
    # 0.6 s, mag from 0.3 s to 0.5 s; both sample every 5th frame (50 Hz)
    lost = _frames(_sim("baro-loss@0.202+0.398", "mag-loss@0.3+0.2"), 250)
    clean = _frames(_sim(), 250)
    for k, (a, b) in enumerate(zip(lost, clean)):
        t_us = k * FRAME_US
        baro_out = 202_000 <= t_us < 600_000
        mag_out = 300_000 <= t_us < 500_000
        s = lost[k]["HIL_SENSOR"]
        # THEN each sensor's bits are set on its update frames outside its window only
        want = IMU | ((FIELDS_BARO if not baro_out else 0) | (FIELDS_MAG if not mag_out else 0)
                      if k % 5 == 0 else 0)
        assert s.fields_updated == want, k
        # AND in the window its fields hold the last published reading (frame 50 for the
        # baro, 70 for the mag); outside they are the readings without the fault
        baro = (s.abs_pressure, s.pressure_alt, s.temperature)
        mag = (s.xmag, s.ymag, s.zmag)
        ref_b, ref_m = clean[50 if baro_out else k], clean[70 if mag_out else k]
        assert baro == (ref_b["HIL_SENSOR"].abs_pressure, ref_b["HIL_SENSOR"].pressure_alt,
                        ref_b["HIL_SENSOR"].temperature), k
        assert mag == (ref_m["HIL_SENSOR"].xmag, ref_m["HIL_SENSOR"].ymag,
                       ref_m["HIL_SENSOR"].zmag), k
    # (the rtk baro is noisy: a stale value is told apart from a fresh one)
    assert clean[50]["HIL_SENSOR"].pressure_alt != clean[55]["HIL_SENSOR"].pressure_alt


def test_imu_nan_makes_accel_and_gyro_nan_in_its_window_only():
    # GIVEN rtk noise, the IMU giving NaN from 0.1 s for 0.1 s (frames 25..49)
    bad = _frames(_sim("imu-nan@0.1+0.1"), 100)
    clean = _frames(_sim(), 100)
    for k, (a, b) in enumerate(zip(bad, clean)):
        imu = _sensor(a)[:6]
        if 25 <= k < 50:
            # THEN in the window all six are NaN, their bits still set
            assert all(math.isnan(v) for v in imu), k
            assert a["HIL_SENSOR"].fields_updated & IMU == IMU
            assert _sensor(a)[6:] == _sensor(b)[6:]
        else:
            # AND outside it the samples are the fault-free ones (same noise draws)
            assert _sensor(a) == _sensor(b), k


# ------------------------------------------------------------------ the plant

_HOVER_DERIVATIVE_SIGNS = {   # rotor -> (roll p', pitch q', yaw r') of losing some of it
    1: (0, +1, +1), 2: (-1, 0, -1), 3: (0, -1, +1), 4: (+1, 0, -1)}


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_a_weak_rotor_costs_its_share_of_thrust_and_torque_by_hand(rotor):
    # GIVEN a hover at 10 m, every rotor at hover speed, rotor I at 60 %
    eff, w = 0.6, OMEGA_HOVER
    c = PlantConstants(VEHICLE)
    c.set_rotor_efficiency([eff if i == rotor else 1.0 for i in (1, 2, 3, 4)])
    # WHEN the plant's derivative is taken
    d = state_derivative(hover_state((0.0, 0.0, 10.0)), [w] * 4, c)
    # THEN by hand: thrust cT w^2 (3 + EFF), so a = g (3 + EFF) / 4 - g; the lost
    # (1 - EFF) cT w^2 tilts it about the arm (d) and its lost reaction torque
    # (1 - EFF) cQ w^2 yaws it (signs: the paper's mixer)
    p = VEHICLE
    lost = (1.0 - eff) * w * w
    assert d[5] == pytest.approx(p.thrust_coeff * w * w * (3 + eff) / p.mass_kg
                                 - p.gravity_m_s2, rel=1e-12)
    assert d[5] == pytest.approx(-p.gravity_m_s2 * (1 - eff) / 4, rel=1e-9)
    sp, sq, sr = _HOVER_DERIVATIVE_SIGNS[rotor]
    arm = p.arm_length_m * p.thrust_coeff * lost
    assert d[10] == pytest.approx(sp * arm / p.ixx_kg_m2, abs=1e-12)
    assert d[11] == pytest.approx(sq * arm / p.iyy_kg_m2, abs=1e-12)
    assert d[12] == pytest.approx(sr * p.torque_coeff * lost / p.izz_kg_m2, rel=1e-12)
    assert d[3] == d[4] == 0.0


def test_the_accelerometer_agrees_with_the_derivative_under_a_motor_fault_bit_for_bit():
    # GIVEN random states (in the air and on the ground), rotor speeds and efficiencies
    rng = random.Random(11)
    c = PlantConstants(VEHICLE)
    for i in range(2000):
        q = [rng.gauss(0.0, 1.0) for _ in range(4)]
        norm = math.sqrt(sum(v * v for v in q))
        x = [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.choice([0.0, rng.uniform(0, 10)]),
             *(rng.uniform(-3, 3) for _ in range(3)), *(v / norm for v in q),
             *(rng.uniform(-4, 4) for _ in range(3))]
        w = [rng.uniform(0.0, 877.0) for _ in range(4)]
        c.set_rotor_efficiency([rng.choice([1.0, 0.0, rng.random()]) for _ in range(4)])
        # WHEN the specific force is taken directly and from the derivative, rotated
        # THEN they are the same doubles
        assert specific_force_body(x, w, c) == derivative_specific_force(x, w, c), i


def test_under_a_motor_fault_the_hover_command_no_longer_holds_height():
    # GIVEN a hover at 10 m on the hover command (perfect sensors), rotor 1 at 50 % from
    # 0.1 s for 0.04 s (frames 25..34), and the same without the fault
    eff, t_fault = 0.5, 0.04
    faulty = _sim("motor:1:0.5@0.1+0.04", profile="perfect")
    clean = _sim(profile="perfect")
    a = _frames(faulty, 35, HOVER_CMD, armed=True, hover_at_m=10.0)
    at_end = list(faulty.x)     # the state when the fault ends (frame 35)
    a += _frames(faulty, 25, HOVER_CMD, armed=True)
    b = _frames(clean, 60, HOVER_CMD, armed=True, hover_at_m=10.0)
    g = VEHICLE.gravity_m_s2
    for k in range(60):
        zacc = a[k]["HIL_SENSOR"].zacc
        # THEN the accelerometer feels (3 + EFF) / 4 of the thrust in the window (float32
        # on the wire; drag is 0) and all of it outside
        want = -g * (3 + eff) / 4 if 25 <= k < 35 else -g
        assert zacc == pytest.approx(want, abs=2e-4), k
        assert b[k]["HIL_SENSOR"].zacc == pytest.approx(-g, abs=2e-4)
    # AND the lost thrust and torque act as by hand over the 40 ms: constant
    # accelerations (the pitch it gives, 1.2 deg at the end, costs ~3e-4 of the sink;
    # Ixx = Iyy, so nothing couples into the yaw)
    a_z = -g * (1 - eff) / 4
    assert at_end[5] == pytest.approx(a_z * t_fault, rel=1e-3)
    assert clean.x[5] == pytest.approx(0.0, abs=1e-9) and clean.x[2] == pytest.approx(10.0)
    yaw_rate = VEHICLE.torque_coeff * (1 - eff) * OMEGA_HOVER ** 2 / VEHICLE.izz_kg_m2 * t_fault
    assert at_end[12] == pytest.approx(yaw_rate, rel=1e-3)
    assert faulty.x[2] < 10.0 - 0.5 * -a_z * t_fault ** 2   # it sank, and sinks on
    # (the gyro reads it, FRD: -r)
    assert a[40]["HIL_SENSOR"].zgyro == pytest.approx(-yaw_rate, rel=1e-3)
    # AND after the fault the rotors give all their thrust again
    assert faulty.consts.rotor_efficiency == (1.0, 1.0, 1.0, 1.0)


def test_a_weak_rotor_draws_its_share_of_power_from_the_battery():
    # GIVEN a hover with rotor 3 at 40 % (its reaction torque, so its power, is 40 %)
    sim = _sim("motor:3:0.4@0", profile="perfect")
    _frames(sim, 1, HOVER_CMD, armed=True, hover_at_m=10.0)
    # THEN the rotors' mechanical power is cQ w^3 (1 + 1 + 0.4 + 1)
    assert sim.rotor_power_w() == pytest.approx(
        VEHICLE.torque_coeff * OMEGA_HOVER ** 3 * 3.4, rel=1e-12)


# ------------------------------------------------------------------ the battery

def test_a_battery_fault_drops_the_remaining_charge_to_pct_at_t():
    # GIVEN a full pack on the ground, disarmed, its charge dropping to 30 % at 1 s and
    # a later fault "to 50 %" at 1.2 s (no fault charges a pack)
    sim = _sim("battery:30@1", "battery:50@1.2")
    frames = _frames(sim, 400)
    status = [(k, f["BATTERY_STATUS"]) for k, f in enumerate(frames) if "BATTERY_STATUS" in f]
    for k, m in status:
        # THEN BATTERY_STATUS says 100 % before 1 s and 30 % from the frame at 1 s on
        assert m.battery_remaining == (100 if k < 250 else 30), k
    # AND the pack's voltage follows its charge: 3 cells on the OCV table at 0.3, less
    # the avionics' 0.5 A through 0.05 ohm
    m = dict(status)[250]
    v = 3 * cell_ocv_v(BATTERY, 0.3) - 0.5 * 0.05
    assert m.voltages[0] / 1000 == pytest.approx(v, abs=2e-3)
    assert dict(status)[225].voltages[0] / 1000 > v + 0.5
    # AND the charge was lost, not drawn: consumed is the avionics' 0.5 A over 1.6 s
    assert sim.battery.consumed_mah == pytest.approx(0.5 * 1.6 / 3.6, rel=1e-3)


# ------------------------------------------------------------------ the link, in-process

def test_the_delay_line_keeps_the_order_and_never_delivers_early():
    # GIVEN datagrams 1 ms apart, each delayed 20 +- 10 ms (seeded): jitter 20x the
    # spacing, so without the order rule later ones would overtake
    model, line = LinkModel(0.0, LinkDelay(20.0, 10.0), seed=5), DelayLine()
    pushed = {}
    for i in range(2000):
        now = i * 1e-3
        pushed[i] = now
        line.push(now, model.delay_s("out"), i)
    # WHEN they are taken out as they fall due, every 0.1 ms
    got, t = [], 0.0
    while len(line):
        t += 1e-4
        for i in line.pop_due(t):
            got.append((i, t))
    # THEN all come out in order, none before 10 ms (D - J) after it went in, and the
    # delays spread over the jitter (a check that there is jitter to keep order against)
    assert [i for i, _ in got] == list(range(2000))
    delays = [t - pushed[i] for i, t in got]
    assert min(delays) >= 10e-3 - 1e-12
    raw = [model.delay_s("out") for _ in range(2000)]
    assert min(raw) == pytest.approx(10e-3, abs=0.1e-3)
    assert max(raw) == pytest.approx(30e-3, abs=0.1e-3)


# ------------------------------------------------------------------ through the process

def _counts(log: str) -> tuple[int, int, int, int]:
    m = re.search(r"link loss 10 % each way: dropped (\d+) of (\d+) datagrams sent, "
                  r"(\d+) of (\d+) received", log)
    assert m, log
    return tuple(int(v) for v in m.groups())


def _in_band(dropped: int, n: int, p: float) -> bool:
    """`dropped` of `n` inside the binomial's 99.9 % band (normal approximation:
    n p (1 - p) is ~30 here; 0.5 for the continuity)."""
    return abs(dropped - n * p) <= Z_99_9 * math.sqrt(n * p * (1 - p)) + 0.5


def test_a_lossy_lockstep_link_drops_its_share_each_way_and_the_resends_carry_it(
        tmp_path):
    # GIVEN a lockstep simulator dropping 10 % of the datagrams each way, and a GPS loss
    # from 0.4 s for 0.4 s (frames 100..199)
    sim = SitlProcess(tmp_path, "--sensors", "rtk", "--seed", "2", "--link-loss", "0.1",
                      "--fault", "gps-loss@0.4+0.4")
    ap = Answerer(sim.port)
    sent = received = 0
    orig_send = ap._send

    def counting_send(msg):
        nonlocal sent
        sent += 1
        orig_send(msg)
    ap._send = counting_send
    try:
        # WHEN an autopilot answers every frame it gets until frame 300
        frames = {}
        data = ap.connect()
        received += 1
        while True:
            msgs = _messages(data)
            t_us = msgs[-2].time_usec
            frames.setdefault(t_us // FRAME_US, [m.get_type() for m in msgs])
            if t_us == 300 * FRAME_US:
                break
            ap.answer(t_us, [0.0] * 4)
            data = ap.datagram(5.0)   # a lost frame or answer: the resend after 20 ms
            assert data is not None, "the lockstep pair stalled"
            received += 1
        # a resend of frame 300 shows every answer sent has been read (it comes only
        # after the socket stood empty for 20 ms), so the counts can be compared
        assert ap.datagram(5.0) is not None
        received += 1
        assert sim.stop() == 0
        while ap.datagram(0.2) is not None:   # resends sent before the stop
            received += 1
    finally:
        sim.close()
        ap.close()
    # THEN every frame came, in order (the resends carried the flight through)
    assert sorted(frames) == list(range(301))
    # AND the exit line counts the drops: within the binomial's 99.9 % band, and every
    # datagram not dropped arrived (loopback loses nothing itself)
    log = sim.log
    out_dropped, out_n, in_dropped, in_n = _counts(log)
    assert out_n - out_dropped == received
    assert in_n == sent
    # (one run: 29 of 362 sent and 31 of 332 received dropped, 60 resends; the band
    # for 362 is 36 +- 19)
    assert _in_band(out_dropped, out_n, 0.1), (out_dropped, out_n)
    assert _in_band(in_dropped, in_n, 0.1), (in_dropped, in_n)
    assert out_n > 300 and in_n > 300
    # AND the GPS fault is in the start line and logged where it starts and ends, and no
    # HIL_GPS came in its window
    assert "faults scheduled" in log and "gps-loss@0.4+0.4: gps-loss from t=0.400 s until " \
        "t=0.800 s" in log and "link loss 10 % each way" in log
    assert "fault gps-loss@0.4+0.4 starts at t=0.400 s (simulated)" in log
    assert "fault gps-loss@0.4+0.4 ends at t=0.800 s (simulated)" in log
    assert [k for k, types in frames.items() if "HIL_GPS" in types] == [
        k for k in range(0, 301, 25) if not 100 <= k < 200]


def test_a_delayed_real_time_link_never_delivers_early_and_keeps_the_order(tmp_path):
    # GIVEN a real-time simulator (x1: a frame every 4 ms) with each datagram held back
    # 30 +- 10 ms each way, and one HEARTBEAT sent at wall time h to start its clock
    sim = SitlProcess(tmp_path, "--speed", "1", "--link-delay-ms", "30:10")
    ap = Answerer(sim.port)
    try:
        ap.sock.settimeout(5.0)
        h = time.monotonic()
        ap._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                                   mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))
        # WHEN 150 frames come in (0.6 s)
        arrivals = []
        for _ in range(150):
            data = ap.sock.recv(65535)
            arrivals.append((time.monotonic(), _messages(data)[-2].time_usec))
        assert sim.stop() == 0
    finally:
        sim.close()
        ap.close()
    # THEN they come in order, none skipped (jitter 10 ms against 4 ms between frames:
    # without the order rule they would overtake each other)
    assert [t for _, t in arrivals] == [k * FRAME_US for k in range(150)]
    # AND none earlier than the two least delays, heartbeat in and frame out (20 ms
    # each), after the heartbeat plus its place on the paced clock: a lower bound only,
    # which a loaded machine can only make later
    # (measured: 58.0 ms least, 70.1 ms median, against 1.7 ms least without the delay;
    # a one-off script doing what this test does, on the loaded 2-core VM)
    early = min(wall - h - t_us * 1e-6 for wall, t_us in arrivals)
    assert early >= 2 * 20e-3, early
    assert "link delay 30 ± 10 ms each way" in sim.log


def test_fly_circle_passes_extra_arguments_to_its_children_and_records_them(
        tmp_path, fake_autopilot, keep_signal_handlers, capsys):
    # GIVEN --sim-args and --autopilot-args, split as a shell would
    argv = ["--out", str(tmp_path / "run"), "--sim-args", "--fault 'gps-loss@20+5' "
            "--link-loss 0.05", "--autopilot-args=--estimator complementary"]
    args = fly_circle.parse_args(argv)
    (_, sitl), (_, ap) = fly_circle.child_commands(args)
    # THEN they come last on the children's command lines
    assert sitl[-4:] == ["--fault", "gps-loss@20+5", "--link-loss", "0.05"]
    assert ap[-2:] == ["--estimator", "complementary"]
    # AND --connect (no children) or an unclosed quote is refused
    for bad in (["--connect", "udpin:127.0.0.1:1", "--sim-args", "--speed 1"],
                ["--sim-args", "--fault 'gps-loss@1"]):
        with pytest.raises(SystemExit):
            fly_circle.parse_args(bad)
    # AND WHEN a flight is spawned with them (children stand-ins, a fake autopilot)
    fake, url = fake_autopilot()
    code = fly_circle.main(argv + ["--laps", "1", "--no-hold", "--mission",
                                   str(_mission_file(tmp_path)), "--timeout", "60"],
                           commands=[("sitl", SLEEPER), ("autopilot", SLEEPER)], listen=url)
    assert code == 0, capsys.readouterr()
    # THEN report.json's config records what the children were given on top
    config = json.loads((tmp_path / "run" / "report.json").read_text())["config"]
    assert config["sim_args"] == ["--fault", "gps-loss@20+5", "--link-loss", "0.05"]
    assert config["autopilot_args"] == ["--estimator", "complementary"]
