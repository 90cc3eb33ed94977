"""experiments.stack_sweep: fly_circle --spawn once per seed, and the distribution across them.

Two one-lap rtk flights through the processes (~10 s each): each seed's report is its own
flight (the seed and sensors it names, different noise, different figures), and the
summary is the distribution of exactly those reports' figures.
"""
import json
import math

import pytest

from experiments import stack_sweep
from experiments.seed_sweep import distribution

SEEDS = (0, 1)


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("stack_sweep")
    # instance 7: ports of their own, beside any stack another test left
    code = stack_sweep.main(["--sensors", "rtk", "--seeds", "0,1", "--laps", "1",
                             "--instance", "7", "--out", str(out)])
    return code, out, json.loads((out / "stack_sweep.json").read_text())


def test_each_seed_is_its_own_flight_through_the_processes(swept):
    code, out, result = swept
    assert code == 0
    reports = [json.loads((out / f"seed_{s}" / "report.json").read_text()) for s in SEEDS]
    # THEN each flight is the seed it names, on the rtk sensors, flown in lockstep
    assert [(r["seed"], r["sensors"], r["laps"], r["deterministic"]) for r in reports] == \
        [(s, "rtk", 1, True) for s in SEEDS]
    # AND different noise flies a different flight (the figures' bounds are other
    # files': test_e2e_flight, test_flight_statistics)
    circle = [r["rms_error_m"]["xyz"] for r in reports]
    assert circle[0] != circle[1] and all(c > 0.0 for c in circle), circle
    # AND the rows are those reports' figures, in seed order
    assert [row["seed"] for row in result["rows"]] == list(SEEDS)
    assert [row["circle_rms_xyz_m"] for row in result["rows"]] == circle


def test_the_summary_is_the_distribution_of_those_flights(swept):
    _, out, result = swept
    reports = [json.loads((out / f"seed_{s}" / "report.json").read_text()) for s in SEEDS]
    for name, (key, axis) in stack_sweep.FIGURES.items():
        expected = distribution([math.nan if r[key][axis] is None else r[key][axis]
                                 for r in reports])
        got = result["distribution"][name]
        for stat in ("mean", "max", "p95", "std"):
            if expected[stat] is None or math.isnan(expected[stat]):
                # one lap has no lap 2: NaN, written as null (strict JSON)
                assert got[stat] is None, (name, stat)
            else:
                assert got[stat] == pytest.approx(expected[stat], rel=1e-12), (name, stat)
    # AND one lap's "lap 2 on" is absent, not zero
    assert result["distribution"]["steady_rms_xyz_m"]["mean"] is None
