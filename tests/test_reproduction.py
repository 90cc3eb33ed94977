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


def test_paper_start_ten_metres_off_its_reference_flips(results):
    # The paper starts hovering at the origin while its reference starts at (0, 10, 0):
    # the LQR asks for a huge roll and the vehicle turns over within a fraction of a second.
    for case in ("paper_as_written", "paper_with_motor_limits"):
        r = results[case]
        assert r["diverged"] and r["diverged_at_s"] < 1.0
        assert r["peak_tilt_deg"] > 90.0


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
    q, c = results["quadpilot"], results["paper_on_trajectory"]
    assert not q["diverged"]
    for axis in "xyz":
        assert q["rms_steady_m"][axis] < 0.001
    assert q["rms_steady_m"]["xyz"] < c["rms_steady_m"]["xyz"] / 100
    # it flew from the ground within the motors' limits
    assert 0.0 <= q["rotor_speed_rad_s"]["min"]
    assert q["rotor_speed_rad_s"]["max"] <= load_vehicle().rotor_speed_max_rad_s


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
