# test_sitl_battery.py - the simulated battery against hand calculations, and its messages
"""sitl/battery.py: open-circuit voltage, sag, current from rotor power, charge counting;
config validation; the simulator's BATTERY_STATUS and the autopilot's decoding of it."""
from __future__ import annotations

import math
import re

import pytest

from autopilot.config import CONFIG_DIR, ConfigError
from autopilot.links.mavlink import encoder, mavlink
from autopilot.links.sim_link import SimDecoder, battery_voltage_v
from autopilot.vehicle.params import load_vehicle
from sitl.battery import (Battery, BatteryConfig, cell_ocv_v, load_battery_config,
                          pack_current_a, rotor_power_w)
from sitl.sensors import load_sensor_config
from sitl.server import ARMED_FLAG, Simulation

VEHICLE_TOML = (CONFIG_DIR / "vehicle.toml").read_text()
CONFIG = load_battery_config()

# The paper's vehicle (config/vehicle.toml [paper]) and the pack ([battery]), by hand.
M, G, CT, CQ = 0.468, 9.8, 2.98e-6, 1.14e-7
CELLS, R, EFF, I_AV, CAPACITY_MAH = 3, 0.05, 0.7, 0.5, 2200.0
OMEGA_HOVER = math.sqrt(M * G / (4 * CT))          # 620.29 rad/s
P_HOVER = 4 * CQ * OMEGA_HOVER ** 3                # 108.83 W mechanical


def _hand_current(e_v: float, p_mech_w: float) -> float:
    """I = P / (eff (E - I R)) + I_av by fixed-point iteration (not the module's root)."""
    i = I_AV
    for _ in range(200):
        i = p_mech_w / (EFF * (e_v - i * R)) + I_AV
    return i


def test_shipped_battery_is_a_3s_2200_mah_lipo():
    c = CONFIG
    assert (c.capacity_mah, c.cells, c.internal_resistance_ohm, c.efficiency,
            c.avionics_current_a, c.initial_soc, c.rate_hz) == (
        CAPACITY_MAH, CELLS, R, EFF, I_AV, 1.0, 10.0)
    assert (c.ocv_cell_v[0], c.ocv_cell_v[-1]) == (3.30, 4.20)
    # ~3.7 V a cell at 20 % and ~3.8 V at 40 %: the usual LiPo curve
    assert 3.7 <= cell_ocv_v(c, 0.2) <= cell_ocv_v(c, 0.5) <= 3.85


def test_hover_current_and_sag_equal_the_hand_calculation():
    # GIVEN a full pack and the rotors at the hover speed (m g = 4 cT w^2)
    assert OMEGA_HOVER == pytest.approx(620.294, abs=1e-3)
    assert rotor_power_w([OMEGA_HOVER] * 4, CQ) == pytest.approx(P_HOVER, rel=1e-12)
    assert P_HOVER == pytest.approx(108.83, abs=0.01)
    battery = Battery(CONFIG)
    # WHEN it is read at that load
    r = battery.reading(P_HOVER)
    # THEN E = 3 x 4.2 V, the current solves I = P / (eff V) + 0.5 A with V = E - I R:
    # 13.54 A, and the pack sags by I R = 0.68 V to 11.92 V
    e = CELLS * 4.2
    i = _hand_current(e, P_HOVER)
    assert i == pytest.approx(13.5399, abs=1e-4)
    assert r.current_a == pytest.approx(i, rel=1e-12)
    assert r.voltage_v == pytest.approx(e - i * R, rel=1e-12)
    assert e - r.voltage_v == pytest.approx(0.677, abs=1e-3)
    assert r.current_a == pytest.approx(P_HOVER / (EFF * r.voltage_v) + I_AV, rel=1e-12)
    # AND a full pack lasts 2200 mAh / 13.54 A = 9.75 min at this current
    assert r.time_remaining_s == pytest.approx(CAPACITY_MAH * 3.6 / i, rel=1e-12)


def test_the_simulator_at_hover_speed_reports_the_same_current():
    # GIVEN the simulator's vehicle with its rotors held at the hover speed
    sim = Simulation(load_vehicle(), load_sensor_config("perfect"), battery=CONFIG)
    sim.omega = [OMEGA_HOVER] * 4
    # THEN its battery reads the hand calculation's current and voltage
    r = sim.battery_reading()
    i = _hand_current(CELLS * 4.2, P_HOVER)
    assert (r.current_a, r.voltage_v) == pytest.approx((i, CELLS * 4.2 - i * R), rel=1e-12)


def test_voltage_falls_monotonically_over_a_long_hover_and_remaining_follows_the_charge():
    # GIVEN a full pack
    battery = Battery(CONFIG)
    dt = 0.004
    volts, consumed, energy = [], 0.0, 0.0
    # WHEN it carries the hover for 8.5 minutes (it is empty at ~8.9), one frame at a time
    for k in range(int(510 / dt)):
        i, v = battery.load(P_HOVER)
        consumed += i * dt / 3.6
        energy += v * i * dt
        battery.step(P_HOVER, dt)
        if k % 250 == 0:
            volts.append(battery.reading(P_HOVER).voltage_v)
    # THEN the loaded voltage falls at every second, from 11.92 V to near empty
    assert all(b < a for a, b in zip(volts, volts[1:]))
    assert volts[0] == pytest.approx(11.92, abs=0.01) and volts[-1] < 10.5
    assert 0.0 < battery.remaining_frac < 0.1
    # AND the charge is the sum of I dt, the remaining share 1 - consumed / capacity
    r = battery.reading(P_HOVER)
    assert r.consumed_mah == pytest.approx(consumed, rel=1e-12)
    assert 13.5 * 510 / 3.6 < r.consumed_mah < 16 * 510 / 3.6     # the current rises as V falls
    assert r.remaining_frac == pytest.approx(1.0 - consumed / CAPACITY_MAH, rel=1e-12)
    # AND the energy is the sum of V I dt at the terminals: the hover's electrical power
    # (P / eff) plus the avionics' for 510 s
    assert r.energy_j == pytest.approx(energy, rel=1e-12)
    assert r.energy_j == pytest.approx((P_HOVER / EFF + 11 * I_AV) * 510, rel=0.01)


def test_disarmed_only_the_avionics_draw():
    # GIVEN a full pack and stopped rotors
    battery = Battery(CONFIG)
    # THEN the current is the avionics' 0.5 A and the voltage E - 0.5 R
    r = battery.reading(rotor_power_w([0.0] * 4, CQ))
    assert (r.current_a, r.voltage_v) == (I_AV, CELLS * 4.2 - I_AV * R)
    # AND an hour of it uses 500 mAh: 77.3 % left
    for _ in range(3600):
        battery.step(0.0, 1.0)
    assert battery.consumed_mah == pytest.approx(500.0, rel=1e-12)
    assert battery.remaining_frac == pytest.approx(1 - 500 / 2200, rel=1e-12)
    # AND a disarmed simulator (rotors stopped whatever it is told) draws the same
    sim = Simulation(load_vehicle(), load_sensor_config("perfect"), battery=CONFIG)
    for _ in range(250):
        sim.command([1.0] * 4, 0)
        sim.advance()
    assert sim.battery_reading().current_a == I_AV
    assert sim.battery.consumed_mah == pytest.approx(I_AV * 1.0 / 3.6, rel=1e-9)


def test_open_circuit_voltage_is_the_table_linear_in_between_and_held_at_the_ends():
    c = CONFIG
    assert [cell_ocv_v(c, s) for s in c.ocv_soc] == list(c.ocv_cell_v)
    assert cell_ocv_v(c, 0.9) == pytest.approx((4.02 + 4.20) / 2, rel=1e-12)
    assert cell_ocv_v(c, 0.025) == pytest.approx((3.30 + 3.60) / 2, rel=1e-12)
    assert cell_ocv_v(c, -0.2) == 3.30 and cell_ocv_v(c, 1.3) == 4.20
    socs = [k / 1000 for k in range(1001)]
    ocv = [cell_ocv_v(c, s) for s in socs]
    assert all(b > a for a, b in zip(ocv, ocv[1:]))


def test_pack_current_without_resistance_and_beyond_the_maximum_power():
    assert pack_current_a(12.0, 0.0, 120.0, 0.5) == pytest.approx(10.5)
    # the most a 12 V, 1 ohm source gives is 36 W at 6 A: asked for more, it gives that
    assert pack_current_a(12.0, 1.0, 100.0, 0.0) == pytest.approx(6.0)
    # a tiny resistance does not cancel: the small-R limit is the R = 0 answer
    assert pack_current_a(12.0, 1e-12, 120.0, 0.5) == pytest.approx(10.5, rel=1e-9)


def test_the_battery_does_not_change_the_flight():
    # GIVEN two simulators, with and without a battery, flown with the same commands
    a = Simulation(load_vehicle(), load_sensor_config("rtk"), seed=3, battery=CONFIG)
    b = Simulation(load_vehicle(), load_sensor_config("rtk"), seed=3)
    decoder = SimDecoder()
    seen = 0
    for k in range(500):
        da = [d for d in a.datagrams()]
        db = b.datagrams()
        # THEN the sensor messages are the same bytes but for the battery's datagram
        # (and the sequence number it takes)
        frames = [decoder.decode(d) for d in da]
        seen += frames[-1].battery is not None
        assert len(da) == len(db) + (1 if k % 25 == 0 else 0)
        cmd = [0.8 + 0.01 * math.sin(k / 20)] * 4
        a.command(cmd, ARMED_FLAG)
        b.command(cmd, ARMED_FLAG)
        a.advance()
        b.advance()
    assert a.x == b.x and a.omega == b.omega
    assert seen == 20


def test_battery_status_round_trip_through_the_autopilot_decoder():
    # GIVEN a simulator climbing on full throttle for 0.5 s
    sim = Simulation(load_vehicle(), load_sensor_config("perfect"), battery=CONFIG)
    decoder = SimDecoder()
    for _ in range(125):
        for d in sim.datagrams():
            decoder.decode(d)
        sim.command([0.9] * 4, ARMED_FLAG)
        sim.advance()
    # WHEN the next frame (125: a battery frame) is decoded
    truth = sim.battery_reading()
    frame = [decoder.decode(d) for d in sim.datagrams()][-1]
    # THEN the autopilot's sample is the reading in the message's units (mV, cA, mAh, %, hJ)
    b = frame.battery
    assert b.time_s == pytest.approx(0.5)
    assert b.voltage_v == pytest.approx(truth.voltage_v, abs=0.0005)
    assert b.current_a == pytest.approx(truth.current_a, abs=0.005)
    assert b.consumed_mah == round(truth.consumed_mah) and b.consumed_mah > 0
    assert b.remaining_frac == round(100 * truth.remaining_frac) / 100
    assert b.energy_j == round(truth.energy_j / 100) * 100
    # AND the next frame carries none
    sim.command([0.9] * 4, ARMED_FLAG)
    sim.advance()
    assert [decoder.decode(d) for d in sim.datagrams()][-1].battery is None


def test_pack_voltage_from_the_voltages_array_follows_the_spec():
    mav, rx = encoder(1), encoder(2)

    def decoded(voltages, ext=(0, 0, 0, 0)):
        m = mav.battery_status_encode(0, 1, 1, 32767, list(voltages), -1, -1, -1, -1, 0, 0,
                                      list(ext))
        return rx.decode(bytearray(m.pack(mav)))

    assert battery_voltage_v(decoded([11920] + [65535] * 9)) == pytest.approx(11.92)
    assert battery_voltage_v(decoded([65534, 4466] + [65535] * 8)) == pytest.approx(70.0)
    assert battery_voltage_v(decoded([4000] * 10, [4000, 4000, 0, 0])) == pytest.approx(48.0)
    assert math.isnan(battery_voltage_v(decoded([65535] * 10)))
    # and "not provided" (-1) becomes NaN
    frame_decoder = SimDecoder()
    frame_decoder.decode(decoded([11920] + [65535] * 9).pack(mav))
    sensor = mavlink.MAVLink_hil_sensor_message(8000, *([0.0] * 13), 0x3F)
    b = frame_decoder.decode(sensor.pack(mav)).battery
    assert b.time_s == pytest.approx(0.008) and b.voltage_v == pytest.approx(11.92)
    assert all(math.isnan(v) for v in (b.current_a, b.consumed_mah, b.remaining_frac, b.energy_j))


@pytest.mark.parametrize("old, new, message", [
    ("capacity_mah = 2200.0", "capacity_mah = 0.0", r"'battery.capacity_mah' = 0.0 is outside"),
    ("cells = 3 ", "cells = 3.5 ", r"'battery.cells' must be an integer"),
    ("cells = 3 ", "cells = 15 ", r"'battery.cells' = 15.0 is outside"),
    ("efficiency = 0.7", "efficiency = 1.2", r"'battery.efficiency' = 1.2 is outside"),
    ("internal_resistance_ohm = 0.05", "internal_resistance_ohm = -0.01",
     r"'battery.internal_resistance_ohm' = -0.01 is outside"),
    ("rate_hz = 10.0 ", "rate_hz = 7.0 ", r"'battery.rate_hz' = 7.0 Hz must divide"),
    ("initial_soc = 1.0", "initial_soc = 1.5", r"'battery.initial_soc' = 1.5 is outside"),
    ("ocv_soc = [0.0, 0.05,", "ocv_soc = [0.0, 0.5,", r"'battery.ocv_soc' must rise strictly"),
    ("ocv_cell_v = [3.30, 3.60,", "ocv_cell_v = [3.30, 3.20,",
     r"'battery.ocv_cell_v' must be positive and rise strictly"),
    ("ocv_cell_v = [3.30, 3.60,", "ocv_cell_v = [3.60,",
     r"must be lists of the same length"),
    ("ocv_cell_v = [3.30,", 'ocv_cell_v = ["3.3",', r"'battery.ocv_cell_v\[0\]' must be a number"),
    ("avionics_current_a = 0.5", "avionics_a = 0.5", r"missing key 'battery.avionics_current_a'"),
    ("[battery]", "[battery]\ncolour = 1", r"unknown key 'battery.colour'"),
])
def test_bad_battery_value_names_its_key(tmp_path, old, new, message):
    # GIVEN vehicle.toml with one bad [battery] value
    assert old in VEHICLE_TOML
    path = tmp_path / "vehicle.toml"
    path.write_text(VEHICLE_TOML.replace(old, new, 1))
    # THEN loading it names the file and the key
    with pytest.raises(ConfigError, match=message) as err:
        load_battery_config(path)
    assert str(path) in str(err.value)


def test_the_vehicle_file_loads_for_the_autopilot_with_the_battery_table_in_it():
    # The autopilot reads vehicle.toml too; the [battery] table does not disturb it.
    assert load_vehicle().mass_kg == M
    assert re.search(r"^\[battery\]$", VEHICLE_TOML, flags=re.M)
    assert isinstance(CONFIG, BatteryConfig)
