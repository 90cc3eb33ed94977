"""experiments.robustness: a tiny study on a Dask LocalCluster of worker processes gives
the rows the same runs give one by one in this process (each run is a pure function of
its controller, case and seed), and the summary is the statistics of those rows; the
GPS's own bias, which every row carries, is what the estimator takes for position."""
from __future__ import annotations

import pytest

from experiments.metrics import rms_by_axis
from experiments.robustness import main, run_study, summarise
from experiments.sensor_flight import fly_with_sensors, summary


def strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.fixture(scope="module")
def rows():
    # GIVEN two runs (the paper's LQR and the LQI, a 20 % heavier vehicle, seed 3)
    # flown on a LocalCluster of two worker processes and, again, serially here
    args = (["lqr", "lqi"], ["mass+20"], [3])
    on_cluster = run_study(*args, workers=2, progress=False)
    here = run_study(*args, serial=True)
    return on_cluster, here


def test_the_cluster_gives_the_rows_of_the_serial_runs(rows):
    on_cluster, here = rows
    # THEN the rows are the same, figure for figure, in the same order
    assert strip(on_cluster) == strip(here)
    assert [(r["controller"], r["case"], r["seed"]) for r in here] == \
        [("lqr", "mass+20", 3), ("lqi", "mass+20", 3)]
    for r in here:
        assert not r["diverged"] and 0.0 < r["rms_error_steady_m"]["xyz"] < r["max_error_m"]
    # AND both flew the same GPS (the floor is the seed's, not the law's)
    assert here[0]["gps_bias_rms_steady_m"] == here[1]["gps_bias_rms_steady_m"]
    assert here[0]["gps_bias_rms_steady_m"]["xyz"] > 0.0


def test_the_summary_is_the_rows_statistics(rows):
    _, here = rows
    table = summarise(here + [dict(here[0], seed=4, diverged=True)])
    lqr = next(s for s in table if s["controller"] == "lqr")
    assert lqr["runs"] == 2 and lqr["diverged"] == 1
    assert lqr["rms_xyz_mean_m"] == here[0]["rms_error_steady_m"]["xyz"]   # the one left
    assert lqr["gps_bias_rms_mean_m"] == lqr["gps_bias_rms_p95_m"] == \
        here[0]["gps_bias_rms_steady_m"]["xyz"]


def test_the_gps_bias_is_the_floor_the_estimator_cannot_see_below():
    # GIVEN the rtk circle in-process, seed 1 (the paper's LQR, nominal vehicle)
    log, _, _ = fly_with_sensors("rtk", seed=1, laps=2)
    steady = (log.time_s >= log.circle_from_s) & (log.time_s <= log.circle_to_s)
    error = log.est_position_m[steady] - log.true_position_m[steady]
    bias = log.gps_bias_m[steady]
    beyond = rms_by_axis(error - bias)["xyz"]
    floor = summary(log)["gps_bias_rms_m"]["xyz"]
    print(f"rtk seed 1, lap 2 on: GPS bias RMS {1e3 * floor:.1f} mm, estimator error "
          f"{1e3 * rms_by_axis(error)['xyz']:.1f} mm, beyond the bias {1e3 * beyond:.1f} mm")
    # THEN the estimator's error is the GPS's bias, taken for position: what is left
    # beyond it (measured 14.8 mm; 11-16 mm on seeds 0, 1, 3, 19) is under 25 mm,
    # a small part of the bias (64 mm on this seed)
    assert beyond < 0.025 and floor > 2.5 * beyond


def test_the_command_line_refuses_what_it_does_not_know(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--out", str(tmp_path), "--cases", "hurricane"])
    assert e.value.code == 2 and "unknown case 'hurricane'" in capsys.readouterr().err
