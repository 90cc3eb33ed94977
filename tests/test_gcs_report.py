"""gcs_scripts.report and plot: the report's figures on synthetic flights with known answers."""
import json
import math

import numpy as np
import pymap3d
import pytest

from gcs_scripts import report as rpt

ORIGIN = (47.397742, 8.545594, 488.0)   # the autopilot's GPS_GLOBAL_ORIGIN
CENTRE = (3.0, -2.0)                    # circle centre, North / East [m]
RADIUS = 10.0
OMEGA = 2 * math.pi / 20.0              # the paper: one lap in 20 s
HEIGHT = 5.0
CLIMB = 0.001
T_CIRCLE, LAPS = 5.0, 3
T_END_CIRCLE = T_CIRCLE + LAPS * 20.0
T_END = T_END_CIRCLE + 5.0
LOITER_SEQ = 2


def reference_at(t):
    """The synthetic reference: a radial line from the centre to the entry point (0-5 s),
    three clockwise laps at constant rate with the paper's climb, then back to the centre.
    Returns (N, 3) NED."""
    t = np.asarray(t, dtype=float)
    p = np.zeros((len(t), 3))
    cn, ce = CENTRE
    approach, circling, leave = t < T_CIRCLE, (t >= T_CIRCLE) & (t <= T_END_CIRCLE), t > T_END_CIRCLE
    r = RADIUS * t[approach] / T_CIRCLE
    p[approach] = np.column_stack([cn + r, np.full(r.shape, ce), np.full(r.shape, -HEIGHT)])
    tc = t[circling] - T_CIRCLE
    # angle from North towards East: increasing = clockwise seen from above
    p[circling] = np.column_stack([cn + RADIUS * np.cos(OMEGA * tc), ce + RADIUS * np.sin(OMEGA * tc),
                                   -(HEIGHT + CLIMB * tc)])
    tl = t[leave] - T_END_CIRCLE
    r = RADIUS * (1 - tl / (T_END - T_END_CIRCLE))
    a = OMEGA * LAPS * 20.0
    p[leave] = np.column_stack([cn + r * math.cos(a), ce + r * math.sin(a),
                                np.full(r.shape, -(HEIGHT + CLIMB * LAPS * 20.0))])
    return p


def truth_from_ned(t, ned, origin=ORIGIN, armed=None, omega=620.0):
    """truth.csv columns for true NED positions about `origin`."""
    lat, lon, alt = pymap3d.ned2geodetic(ned[:, 0], ned[:, 1], ned[:, 2], *origin)
    n = len(t)
    cols = {"time_s": np.asarray(t, float), "east_m": ned[:, 1], "north_m": ned[:, 0],
            "up_m": -ned[:, 2], "lat_deg": lat, "lon_deg": lon, "alt_m": alt,
            "armed": np.ones(n) if armed is None else armed}
    for i in range(1, 5):
        cols[f"omega{i}_rad_s"] = np.full(n, float(omega))
    return cols


def telemetry(ref_times=None, estimate=None, events=None, named=None):
    t_ref = np.arange(0.0, T_END + 1e-9, 0.02) if ref_times is None else ref_times
    return rpt.Telemetry(
        reference=rpt.Series.from_samples(t_ref, reference_at(t_ref)),
        estimate=estimate if estimate is not None else rpt.Series.empty(),
        origin=ORIGIN,
        mission_current=[(0.0, 1), (T_CIRCLE, LOITER_SEQ), (T_END_CIRCLE, 3)] if events is None else events,
        named_values=named or {}, estimator="ekf", sim_start_s=0.0, sim_end_s=T_END,
        wall_start_s=100.0, wall_end_s=100.0 + T_END / 4)


CIRCLE = rpt.CircleSpec(LOITER_SEQ, CENTRE, RADIUS)
T_TRUTH = np.arange(0.0, T_END + 1e-9, 0.004)   # 250 Hz sensor frames


def on_circle(t):
    return (t >= T_CIRCLE) & (t <= T_END_CIRCLE)


# ------------------------------------------------------------------------ geodesy
def test_point_ten_metres_north_of_the_origin_is_ten_metres_north():
    # GIVEN a point 10 m north along the meridian: dlat = 10 m / (M + h), with M the
    # WGS84 meridional radius of curvature at the origin's latitude, h its altitude
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi = math.radians(ORIGIN[0])
    m = a * (1 - e2) / (1 - e2 * math.sin(phi) ** 2) ** 1.5
    lat = ORIGIN[0] + math.degrees(10.0 / (m + ORIGIN[2]))
    # WHEN it is put into NED about the origin (same altitude)
    ned = rpt.geodetic_to_ned([lat], [ORIGIN[1]], [ORIGIN[2]], ORIGIN)
    # THEN it is 10 m North, 0 East, and below the tangent plane by d^2 / 2R ~ 8 um
    assert ned.shape == (1, 3)
    assert ned[0, 0] == pytest.approx(10.0, abs=1e-4)
    assert ned[0, 1] == pytest.approx(0.0, abs=1e-9)
    assert 0.0 < ned[0, 2] < 2e-5


def test_truth_is_put_into_the_autopilots_frame_not_the_simulators():
    # GIVEN a truth file whose ENU columns are about a simulator home 1 m east of the
    # autopilot's origin
    ned = np.array([[4.0, 1.0, -2.0], [0.0, 0.0, 0.0]])
    truth = truth_from_ned(np.array([0.0, 1.0]), ned)
    truth["east_m"] = ned[:, 1] - 1.0
    # THEN the geodetic columns decide, about the autopilot's origin
    np.testing.assert_allclose(rpt.truth_ned(truth, ORIGIN), ned, atol=1e-6)


# ------------------------------------------------------------------------ series
def test_series_sorts_and_keeps_the_last_of_duplicate_times():
    s = rpt.Series.from_samples([0.02, 0.0, 0.02], [[2, 0, 0], [0, 0, 0], [3, 0, 0]])
    np.testing.assert_array_equal(s.time_s, [0.0, 0.02])
    np.testing.assert_array_equal(s.ned_m[:, 0], [0.0, 3.0])


def test_series_interpolates_only_inside_its_span():
    s = rpt.Series.from_samples([1.0, 2.0], [[0, 0, 0], [2, 4, -6]])
    values, inside = s.at(np.array([0.5, 1.5, 2.0, 2.5]))
    np.testing.assert_array_equal(inside, [False, True, True, False])
    np.testing.assert_allclose(values[1], [1, 2, -3])
    assert np.isnan(values[0]).all() and np.isnan(values[3]).all()


# ------------------------------------------------------------------- segment, laps
def test_item_interval_from_mission_current_changes():
    events = [(0.0, 0), (1.5, 1), (5.0, 2), (65.0, 3), (70.0, 2)]
    assert rpt.item_interval(events, 2) == (5.0, 65.0)
    assert rpt.item_interval(events, 3) == (65.0, 70.0)
    assert rpt.item_interval([(1.0, 2)], 2) == (1.0, math.inf)
    assert rpt.item_interval(events, 7) is None


def test_circle_segment_is_narrowed_to_where_the_reference_is_on_the_circle():
    tel = telemetry()
    # GIVEN MISSION_CURRENT says the loiter began at 3 s (coarse) while the reference
    # reaches the circle at 5 s and leaves it after 65 s
    span = rpt.circle_segment(tel.reference, CIRCLE, (3.0, 70.0))
    assert span == pytest.approx((T_CIRCLE, T_END_CIRCLE), abs=1e-9)
    # and inside the item interval only
    assert rpt.circle_segment(tel.reference, CIRCLE, (10.0, 30.0)) == pytest.approx((10.0, 30.0))


def test_laps_start_every_two_pi_turned():
    t = np.arange(T_CIRCLE, T_END_CIRCLE + 1e-9, 0.02)
    turned, start, direction = rpt.turned_angle(reference_at(t), CENTRE)
    assert direction == 1.0 and start == pytest.approx(0.0)
    assert turned[-1] == pytest.approx(LAPS * 2 * math.pi)
    starts = rpt.lap_start_times(t, turned)
    assert starts == pytest.approx([5.0, 25.0, 45.0], abs=1e-9)


def test_laps_counter_clockwise_count_the_same():
    t = np.arange(0.0, 30.0, 0.02)
    ned = np.column_stack([RADIUS * np.cos(-OMEGA * t), RADIUS * np.sin(-OMEGA * t), np.zeros_like(t)])
    turned, _, direction = rpt.turned_angle(ned, (0.0, 0.0))
    assert direction == -1.0
    assert rpt.lap_start_times(t, turned) == pytest.approx([0.0, 20.0], abs=1e-9)


# ------------------------------------------------------------------------ figures
def test_perfect_tracking_gives_zero_errors():
    truth = truth_from_ned(T_TRUTH, reference_at(T_TRUTH))
    a = rpt.analyse(truth, telemetry(), CIRCLE)
    f = a.figures
    # The 50 Hz reference interpolated linearly cuts the chord: R (w dt)^2 / 8 = 4.9e-5 m
    chord_floor = RADIUS * (OMEGA * 0.02) ** 2 / 8
    assert f["rms_error_m"]["xyz"] < chord_floor
    assert f["max_error_m"] < chord_floor * 1.01
    assert f["radial_rms_m"]["radial"] < 1e-6
    assert f["radial_rms_m"]["height"] < 1e-6
    assert a.circle.laps_flown == pytest.approx(3.0)
    assert a.circle.lap_start_s == pytest.approx([5.0, 25.0, 45.0])
    assert a.circle.segment_source == "mission+geometry"


def test_constant_radial_offset_gives_that_radial_rms():
    # GIVEN a vehicle flying 3 cm outside the circle, at the reference's angle and height
    off = 0.03
    ref = reference_at(T_TRUTH)
    cn, ce = CENTRE
    scale = np.where(on_circle(T_TRUTH), (RADIUS + off) / RADIUS, 1.0)
    truth_p = ref.copy()
    truth_p[:, 0] = cn + (ref[:, 0] - cn) * scale
    truth_p[:, 1] = ce + (ref[:, 1] - ce) * scale
    a = rpt.analyse(truth_from_ned(T_TRUTH, truth_p), telemetry(), CIRCLE)
    # THEN radial RMS = the offset, height RMS = 0, and the tracking error is the offset
    assert a.figures["radial_rms_m"]["radial"] == pytest.approx(off, abs=1e-6)
    assert a.figures["radial_rms_m"]["height"] == pytest.approx(0.0, abs=1e-6)
    assert a.figures["rms_error_m"]["xyz"] == pytest.approx(off, abs=1e-4)
    # over whole laps a constant radial offset splits equally into North and East
    assert a.figures["rms_error_m"]["x"] == pytest.approx(off / math.sqrt(2), abs=1e-4)
    assert a.figures["rms_error_m"]["y"] == pytest.approx(off / math.sqrt(2), abs=1e-4)


def test_time_lag_gives_the_chord_as_error_and_no_radial_error():
    # GIVEN a vehicle that is exactly on the reference's path but 0.2 s late
    lag = 0.2
    truth = truth_from_ned(T_TRUTH, reference_at(T_TRUTH - lag))
    a = rpt.analyse(truth, telemetry(), CIRCLE)
    f = a.figures
    # THEN on the circle its error is the chord 2 R sin(w lag / 2) (plus the climb's
    # 0.001 m/s * lag in z), split equally between North and East over whole laps ...
    chord = 2 * RADIUS * math.sin(OMEGA * lag / 2)
    expected_xyz = math.hypot(chord, CLIMB * lag)
    steady = f["rms_error_steady_m"]
    assert steady["xyz"] == pytest.approx(expected_xyz, rel=1e-4)
    assert steady["x"] == pytest.approx(chord / math.sqrt(2), rel=2e-3)
    assert steady["y"] == pytest.approx(chord / math.sqrt(2), rel=2e-3)
    assert steady["z"] == pytest.approx(CLIMB * lag, rel=1e-3)
    assert f["max_error_m"] == pytest.approx(expected_xyz, rel=1e-4)
    # ... while the timing-free figures see that it flies the circle exactly
    seg_late = (T_TRUTH >= T_CIRCLE + lag) & on_circle(T_TRUTH)
    assert seg_late.any()
    assert f["radial_rms_m"]["height"] < 1e-5
    # the radial figure only sees the first 0.2 s of the circle, when the late vehicle is
    # still on its approach line, 0.4 m to 0 m inside the circle
    approach = np.linspace(0, 2.0 * lag, 51)
    frac = np.count_nonzero(on_circle(T_TRUTH) & ~seg_late) / np.count_nonzero(on_circle(T_TRUTH))
    assert f["radial_rms_m"]["radial"] == pytest.approx(math.sqrt(frac * np.mean(approach ** 2)), rel=0.05)


def test_steady_figures_start_at_the_second_lap():
    # GIVEN 10 cm North error on lap 1 and 2 cm from lap 2 on
    err = np.where(T_TRUTH < 25.0, 0.10, 0.02)
    truth_p = reference_at(T_TRUTH)
    truth_p[:, 0] += err
    a = rpt.analyse(truth_from_ned(T_TRUTH, truth_p), telemetry(), CIRCLE)
    f = a.figures
    assert f["rms_error_steady_m"]["x"] == pytest.approx(0.02, abs=1e-5)
    assert f["rms_error_steady_m"]["y"] == pytest.approx(0.0, abs=1e-4)
    seg = on_circle(T_TRUTH)
    assert f["rms_error_m"]["x"] == pytest.approx(math.sqrt(np.mean(err[seg] ** 2)), abs=1e-5)
    assert f["max_error_m"] == pytest.approx(0.10, abs=1e-4)


def test_one_lap_has_no_steady_figures_and_says_so():
    t_ref = np.arange(0.0, T_CIRCLE + 20.0, 0.02)   # the reference ends after one lap
    events = [(0.0, 1), (T_CIRCLE, LOITER_SEQ)]
    truth = truth_from_ned(T_TRUTH, reference_at(T_TRUTH))
    a = rpt.analyse(truth, telemetry(ref_times=t_ref, events=events), CIRCLE)
    assert math.isnan(a.figures["rms_error_steady_m"]["xyz"])
    assert any("second lap" in n for n in a.notes)
    assert a.figures["rms_error_m"]["xyz"] < 1e-4


def test_without_mission_current_the_circle_is_found_from_geometry():
    truth = truth_from_ned(T_TRUTH, reference_at(T_TRUTH))
    a = rpt.analyse(truth, telemetry(events=[]), CIRCLE)
    assert a.circle.segment_source == "geometry only"
    assert (a.circle.start_s, a.circle.end_s) == pytest.approx((T_CIRCLE, T_END_CIRCLE))


def test_estimator_error_is_estimate_against_truth_while_armed():
    # GIVEN an estimate 5 cm East of the truth, and a wild estimate while disarmed
    truth_p = reference_at(T_TRUTH)
    armed = ((T_TRUTH >= 1.0) & (T_TRUTH <= 68.0)).astype(float)
    t_est = np.arange(0.0, T_END + 1e-9, 0.02)
    est = reference_at(t_est) + [0.0, 0.05, 0.0]
    est[(t_est < 1.0) | (t_est > 68.0)] += 100.0
    tel = telemetry(estimate=rpt.Series.from_samples(t_est, est))
    a = rpt.analyse(truth_from_ned(T_TRUTH, truth_p, armed=armed), tel, CIRCLE)
    e = a.figures["estimator_rms_error_m"]
    assert e["y"] == pytest.approx(0.05, abs=1e-4)
    assert e["x"] < 1e-4 and e["z"] < 1e-4


# ------------------------------------------------------------------------- report
def _report(named=None):
    truth = truth_from_ned(T_TRUTH, reference_at(T_TRUTH), omega=640.0)
    truth["omega3_rad_s"][100] = 700.0
    tel = telemetry(named=named)
    a = rpt.analyse(truth, tel, CIRCLE)
    controller = {"lqr": {"Q_diag": [10.0] * 12, "R_diag": [0.01, 0.1, 0.1, 0.1]},
                  "loop": {"rate_hz": 250.0}, "feedforward": {"attitude": True, "thrust": True}}
    return rpt.build_report(a, tel, seed=0, sensors="perfect", laps=3, controller_toml=controller,
                            config={"controller": controller, "sensors": None})


def test_report_holds_the_design_keys_and_is_strict_json():
    report = rpt.strict_json(_report({"SAT_FRAC": 0.01, "CYC_P50": 80.0, "CYC_P99": 150.0,
                                      "CYC_MAX": 900.0}))
    text = json.dumps(report, allow_nan=False)
    back = json.loads(text)
    for key in ("rms_error_m", "max_error_m", "rms_error_steady_m", "estimator_rms_error_m",
                "sim_time_s", "wall_time_s", "real_time_factor", "peak_rotor_speed_rad_s",
                "saturated_fraction", "autopilot_cycle_us", "controller", "estimator", "seed",
                "config", "radial_rms_m", "frame", "sensors", "laps"):
        assert key in back, key
    assert set(back["rms_error_m"]) == {"x", "y", "z", "xyz"}
    assert back["peak_rotor_speed_rad_s"] == 700.0
    assert back["real_time_factor"] == pytest.approx(4.0)
    assert back["autopilot_cycle_us"] == {"p50": 80.0, "p99": 150.0, "max": 900.0}
    assert back["saturated_fraction"] == 0.01
    assert back["controller"]["name"] == "lqr" and back["controller"]["rate_hz"] == 250.0
    assert back["estimator"] == "ekf"
    assert "North" in back["frame"]
    # no estimate was given: its figures are null, not NaN
    assert back["estimator_rms_error_m"]["xyz"] is None


def test_missing_named_values_are_null_and_noted():
    report = rpt.strict_json(_report())
    assert report["saturated_fraction"] is None
    assert report["autopilot_cycle_us"] == {"p50": None, "p99": None, "max": None}
    assert any("CYC_P99" in n for n in report["notes"])


def test_nan_and_inf_become_null():
    value = {"a": math.nan, "b": [math.inf, 1.5, np.float64(-math.inf)], "c": np.float32(2.0),
             "d": np.int64(3), "e": (np.bool_(True),), "f": np.array([1.0, np.nan])}
    out = rpt.strict_json(value)
    assert out == {"a": None, "b": [None, 1.5, None], "c": 2.0, "d": 3, "e": [True], "f": [1.0, None]}
    json.dumps(out, allow_nan=False)


def test_no_truth_gives_null_figures_with_a_note():
    a = rpt.analyse(None, telemetry(), CIRCLE)
    assert math.isnan(a.figures["rms_error_m"]["xyz"])
    assert a.notes and "truth" in a.notes[0]


def test_estimator_name_from_statustext():
    assert rpt.estimator_from_statustext("quadpilot: estimator complementary, LQR at 250 Hz") \
        == "complementary"
    assert rpt.estimator_from_statustext("estimator: ekf2 (15 states)") == "ekf2"
    assert rpt.estimator_from_statustext("Estimator=complementary\x00\x00") == "complementary"
    assert rpt.estimator_from_statustext("armed") is None


def test_controller_name_from_statustext():
    assert rpt.controller_from_statustext("quadpilot: estimator ekf, LQI at 250 Hz") == "lqi"
    assert rpt.controller_from_statustext("quadpilot: estimator ekf, LQR at 200 Hz") == "lqr"
    assert rpt.controller_from_statustext("Loop delay 24-56 ms: LQR for 40 ms") is None
    assert rpt.describe_controller({"controller": {"type": "lqi"}}, "lqr")["name"] == "lqr"
    assert rpt.describe_controller({"controller": {"type": "lqi"},
                                    "lqi": {"Q_integral_diag": [1, 2, 3]}})["Q_integral_diag"] \
        == [1, 2, 3]
    # the disturbance observer's feedforward: said at start-up, or on in the config
    assert rpt.disturbance_ff_from_statustext("Disturbance feedforward on\x00")
    assert not rpt.disturbance_ff_from_statustext("quadpilot: estimator ekf, LQR at 250 Hz")
    assert rpt.describe_controller({"controller": {"type": "lqi"},
                                    "feedforward": {"disturbance": True}})["name"] == "lqi+dob"
    assert rpt.describe_controller({"controller": {"type": "lqi"},
                                    "lqi": {"Q_integral_diag": [1, 2, 3]}},
                                   "lqi+dob")["Q_integral_diag"] == [1, 2, 3]


def test_truth_csv_is_read_by_column_name(tmp_path):
    header = ("time_s,east_m,north_m,up_m,v_east_m_s,v_north_m_s,v_up_m_s,qw,qx,qy,qz,p_rad_s,"
              "q_rad_s,r_rad_s,lat_deg,lon_deg,alt_m,omega1_rad_s,omega2_rad_s,omega3_rad_s,"
              "omega4_rad_s,armed")
    n = len(header.split(","))
    rows = [",".join(repr(float(i + k)) for k in range(n)) for i in range(3)]
    path = tmp_path / "truth.csv"
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    truth = rpt.read_truth_csv(path)
    np.testing.assert_array_equal(truth["time_s"], [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(truth["armed"], [21.0, 22.0, 23.0])
    (tmp_path / "empty.csv").write_text(header + "\n")
    assert len(rpt.read_truth_csv(tmp_path / "empty.csv")["time_s"]) == 0


def test_table_shows_the_figures_and_unknowns():
    table = rpt.format_table(rpt.strict_json(_report()))
    assert "RMS error, circle" in table and "n/a" in table and "note:" in table


# --------------------------------------------------------------------------- plot
def test_tracking_png_is_written(tmp_path):
    from gcs_scripts.plot import plot_tracking
    lag = 0.2
    truth = truth_from_ned(T_TRUTH, reference_at(T_TRUTH - lag))
    t_est = np.arange(0.0, T_END, 0.02)
    tel = telemetry(estimate=rpt.Series.from_samples(t_est, reference_at(t_est - lag) + 0.01))
    a = rpt.analyse(truth, tel, CIRCLE)
    path = plot_tracking(a, tmp_path / "tracking.png", title="synthetic 0.2 s lag")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000


def test_positions_with_velocities_interpolate_to_well_below_a_millimetre():
    # GIVEN the paper's circle sampled at 25 Hz with its velocity, as the autopilot sends it
    w, r = 2 * math.pi / 20.0, 10.0
    t = np.arange(0.0, 20.0, 0.04)
    pos = np.c_[r * np.cos(w * t), r * np.sin(w * t), np.zeros_like(t)]
    vel = np.c_[-r * w * np.sin(w * t), r * w * np.cos(w * t), np.zeros_like(t)]
    # WHEN it is read at 250 Hz
    tq = np.arange(0.0, 19.96, 0.004)
    hermite, inside = rpt.Series.from_samples(t, pos, vel).at(tq)
    linear, _ = rpt.Series.from_samples(t, pos).at(tq)
    exact = np.c_[r * np.cos(w * tq), r * np.sin(w * tq), np.zeros_like(tq)]
    # THEN Hermite is within R (w dt)^4 / 384 (~7e-10 m); linear cuts the chord by R (w dt)^2 / 8
    assert inside.all()
    assert np.abs(hermite - exact).max() < 1e-8
    assert 1.5e-4 < np.abs(linear - exact).max() < 2.5e-4  # 2e-4 m


def test_a_hair_past_one_turn_is_not_a_second_lap():
    # GIVEN a reference that turns 1.0000005 times (the angle read from positions)
    t = np.linspace(0.0, 20.0, 501)
    turned = np.linspace(0.0, 2 * math.pi * 1.0000005, 501)
    # THEN one lap begun, so no "steady" stretch of a few samples
    assert rpt.lap_start_times(t, turned) == [0.0]
    assert len(rpt.lap_start_times(t, np.linspace(0.0, 2 * math.pi * 1.01, 501))) == 2
