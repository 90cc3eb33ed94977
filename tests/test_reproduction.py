"""The paper's study, reproduced: figures against hand calculations and each other."""
import json
import math

import pytest

from autopilot.control.config import load_controller
from autopilot.control.law import design_controller
from autopilot.vehicle.params import load_vehicle
from experiments import reproduce_paper


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    # One run of the command line for every test here: two laps, as other tools read it.
    out = tmp_path_factory.mktemp("paper")
    assert reproduce_paper.main(["--out", str(out), "--laps", "2"]) == 0
    return out


@pytest.fixture(scope="module")
def results(out_dir):
    return json.loads((out_dir / "paper.json").read_text())


# Pinned figures: deterministic in-process runs (no noise, true state), measured with
# `python -m experiments.reproduce_paper --laps 2` (the fixture's two laps). The README's
# table is 3 laps: its divergence times, tilts and rotor speeds are these; its lap-2-on
# RMS is over laps 2 and 3, ours over lap 2 alone. Headroom rel 0.2.
PINNED_REL = 0.2


@pytest.mark.parametrize("case, diverged_at_s, peak_tilt_deg", [
    ("paper_as_written", 0.022, 179.65),          # measured 0.022 s, 179.65 deg
    ("paper_with_motor_limits", 0.191, 179.58),   # measured 0.191 s, 179.58 deg
])
def test_paper_start_ten_metres_off_its_reference_flips(results, case, diverged_at_s,
                                                         peak_tilt_deg):
    # GIVEN the paper's start: hovering at the origin, its reference at (0, 10, 0)
    r = results[case]
    # THEN the LQR asks for a huge roll and the vehicle turns over (tilt near 180 deg)
    # within 22 ms with ideal actuators, 191 ms through the motor limits and lag
    assert r["diverged"]
    assert r["diverged_at_s"] == pytest.approx(diverged_at_s, rel=PINNED_REL)
    assert r["peak_tilt_deg"] == pytest.approx(peak_tilt_deg, rel=PINNED_REL)


def test_paper_controller_on_trajectory_lags_as_its_gain_ratio_predicts(results):
    # GIVEN the paper's controller started on its circle, angle reference zero
    # THEN in steady state the tilt the circle needs, atan(w^2 R / g), is held by a
    # position error of (K_theta / K_x) times that tilt: the controller trades one for
    # the other. RMS of a sinusoid = amplitude / sqrt(2).
    k = design_controller(load_vehicle(), load_controller())[1].K
    w = 2 * math.pi / 20.0
    tilt = math.atan(w * w * 10.0 / 9.8)
    amplitude = k[2, 7] / k[2, 0] * tilt
    r = results["paper_on_trajectory"]
    assert not r["diverged"]
    assert r["rms_steady_m"]["x"] == pytest.approx(amplitude / math.sqrt(2), rel=0.03)
    assert r["rms_steady_m"]["y"] == pytest.approx(amplitude / math.sqrt(2), rel=0.03)
    assert r["max_error_m"] == pytest.approx(amplitude, rel=0.05)
    # and so the paper's "below 0.05 m" does not hold for its own controller
    assert r["rms_steady_m"]["x"] > 0.05


def test_quadpilot_steady_tracking_is_far_below_the_papers(results):
    # GIVEN quadpilot's controller (feedforward, takeoff, smooth entry, limits, lag, 250 Hz)
    q, c = results["quadpilot"], results["paper_on_trajectory"]
    # THEN it tracks lap 2 to the measured 1.46e-5 / 8.85e-6 / 3.57e-6 m RMS
    # (xyz 1.74e-5 m, 7600x below the paper's controller on its own circle)
    assert not q["diverged"]
    measured = {"x": 1.46e-5, "y": 8.85e-6, "z": 3.57e-6, "xyz": 1.74e-5}
    for axis, rms in measured.items():
        assert q["rms_steady_m"][axis] == pytest.approx(rms, rel=PINNED_REL), axis
    ratio = c["rms_steady_m"]["xyz"] / q["rms_steady_m"]["xyz"]
    assert ratio == pytest.approx(7600, rel=PINNED_REL)
    # AND it never saturates the mixer (measured 0 cycles)
    assert q["saturated_fraction"] == 0.0
    # AND the rotors span the measured 0 .. 651.2 rad/s: 0 is the rotors at rest on the
    # ground before takeoff, 651 the takeoff's climb at t = 0.94 s (hover is 620.3 rad/s)
    assert q["rotor_speed_rad_s"]["min"] == 0.0
    assert q["rotor_speed_rad_s"]["max"] == pytest.approx(651.2, rel=PINNED_REL)
    # AND its peak tilt is the README's 7.0 deg (measured 7.03 at t = 58 s, the circle's
    # ramp-down: braking adds to the turn's own atan(w^2 R / g) = 5.75 deg)
    circle_tilt = math.degrees(math.atan((2 * math.pi / 20.0) ** 2 * 10.0 / 9.8))
    assert q["peak_tilt_deg"] == pytest.approx(7.0, rel=PINNED_REL)
    assert q["peak_tilt_deg"] >= circle_tilt


def test_cli_writes_json_of_the_agreed_shape(out_dir, results):
    assert set(results) == set(reproduce_paper.CASES)
    for case in results.values():
        for key in ("rms_whole_m", "rms_steady_m"):
            assert set(case[key]) == {"x", "y", "z", "xyz"}
        assert set(case["rotor_speed_rad_s"]) == {"min", "max"}
        assert isinstance(case["diverged"], bool)
        assert (case["diverged_at_s"] is None) == (not case["diverged"])
        assert {"max_error_m", "peak_tilt_deg"} <= set(case)
    assert (out_dir / "paper.png").stat().st_size > 10_000
