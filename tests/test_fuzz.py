# test_fuzz.py - 10 000 hostile datagrams on both links, and what the vehicle kept
"""The fuzz harness of bench/fuzz.py at suite size, through the real processes.

One run (`fuzzed`) throws 10 000 hostile datagrams at a healthy, disarmed vehicle with a
mission: 6 000 at its ground-station port, 4 000 mixed into its simulator link (what
bench/fuzz.py's docstring lists). The tests read its figures: the processes stayed up,
the HEARTBEAT kept its second, nothing armed, parameters and mission are as before, and
every refusal on the simulator link is counted exactly as the harness's own decoder
predicts.

The last tests are the smallest reproductions of the three product bugs the harness
found (each failed before its fix): a datagram ending in a partial frame swallowed the
next one; a sensor frame 8 ms ahead stalled the lockstep for ever; one absurd but finite
gyro sample (3.4e38 rad/s) broke the estimator and, with it, the telemetry.
"""
from __future__ import annotations

import math
import time

import pytest

from autopilot.parameters import PARAMS
from bench.fuzz import GCS_KINDS, HEARTBEAT_GAP_LIMIT_S, SIM_KINDS, Rig, run
from gcs_scripts.spawn import ChildExited
from pymavlink.dialects.v20 import common as M

PACKETS = 10_000
SEED = 11
WITHOUT = ()          # every kind: the bugs the first runs found are fixed


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    # ~20 s on 2 cores (setup 6 s, fuzz 9 s, checks 4 s: python -m bench.fuzz
    # --packets 10000 took 17-19 s, also with a second run beside it; 25 s at load 4)
    return run(PACKETS, seed=SEED, workdir=tmp_path_factory.mktemp("fuzz"), without=WITHOUT)


def test_every_kind_of_hostile_datagram_was_sent(fuzzed):
    # GIVEN the 10 000-packet run
    sent = fuzzed["packets_per_kind"]
    # THEN all of them went out, 60 % at the ground-station port, 40 % at the sim link
    assert fuzzed["packets_sent"] == {"gcs": 6000, "sim": 4000}
    # AND every kind (but the one left out) is there in numbers (the rarest,
    # PARAM_REQUEST_LIST, is 1 in 100 at the ground-station port: 44 of 6000 seen)
    kinds = (GCS_KINDS.keys() | SIM_KINDS.keys()) - set(WITHOUT)
    assert set(sent) == kinds
    assert min(sent.values()) >= 20, sent


def test_both_processes_survived_and_exited_cleanly(fuzzed):
    # THEN both were running after the checks, and exited with 0 when stopped
    assert fuzzed["alive_after"]
    assert fuzzed["exit_codes"] == {"autopilot": 0, "sitl": 0}
    # AND no handler and no frame raised (the exit line counts them)
    counters = fuzzed["autopilot_counters"]
    assert counters["handler errors"] == 0 and counters["frame errors"] == 0, counters
    assert fuzzed["tracebacks_in_autopilot_log"] == 0


def test_the_heartbeat_kept_its_second_and_never_said_armed(fuzzed):
    # THEN from the fuzz's start to the last check, no two HEARTBEATs (nor the window's
    # ends) were further apart than 2 s: 1 Hz on the wall clock, 2x for a loaded 2-core
    # machine (measured 1.00-1.01 s in 4 runs)
    assert fuzzed["heartbeat_gap_max_s"] <= HEARTBEAT_GAP_LIMIT_S
    # AND none of them, in the whole run, had the armed bit
    assert fuzzed["heartbeats"] > 0 and fuzzed["heartbeats_armed"] == 0
    # AND no rotor answer on the simulator link was armed
    assert fuzzed["rotor_answers"] > 1000 and fuzzed["rotor_answers_armed"] == 0


def test_no_rotor_command_and_no_estimate_went_non_finite(fuzzed):
    # THEN every answer's rotor commands were finite and in [0, 1] (4 000 hostile
    # frames, some 450 of them with NaN or inf samples)
    assert fuzzed["packets_per_kind"]["sim.sensor_non_finite"] > 300
    assert fuzzed["rotor_answers_bad"] == 0
    # AND no ATTITUDE or LOCAL_POSITION_NED carried a NaN or inf
    assert fuzzed["non_finite_estimates"] == 0


def test_the_parameters_and_the_mission_are_as_before(fuzzed):
    # GIVEN the harness held back only legitimate changes: an ARM, an in-range
    # PARAM_SET, the item that would complete an upload (so uploads did get that far),
    # a clear, a valid MISSION_SET_CURRENT
    skipped = {}
    for reasons in fuzzed["legitimate_skipped"].values():
        for reason, n in reasons.items():
            skipped[reason] = skipped.get(reason, 0) + n
    assert skipped["mission upload completion"] > 0 and skipped["param in range"] > 0
    # THEN every parameter reads back as the same float32
    assert fuzzed["params_checked"] == len(PARAMS)
    assert fuzzed["params_changed"] == []
    # AND the mission downloads item for item as it was uploaded
    assert fuzzed["mission_items_checked"] == 4 and fuzzed["mission_unchanged"]


def test_every_refusal_on_the_simulator_link_is_counted_as_predicted(fuzzed):
    # GIVEN no datagram was lost in the kernel (the prediction assumes each arrives)
    assert not any(fuzzed["socket_drops"].values()), fuzzed["socket_drops"]
    expected, counted = fuzzed["expected_sim_counters"], fuzzed["autopilot_counters"]
    # THEN the autopilot's exit line has each counter exactly as the harness's own
    # decoder and clock model predict: malformed, non-finite, repeated, stale, jumps
    for name, value in expected.items():
        if name != "resyncs":                   # a stray frame a little ahead: rare
            assert value > 100, (name, value)   # each was exercised
        assert counted[name] == value, (name, counted[name], value)
    assert fuzzed["sim_model_ambiguous_frames"] == 0


def test_malformed_ground_station_input_is_counted(fuzzed):
    # GIVEN the count pymavlink gives each datagram alone (BAD_DATA pieces, and a
    # partial frame at the end): the autopilot parses each datagram on its own
    expected = fuzzed["expected_gcs_malformed_alone"]
    assert fuzzed["expected_gcs_pieces"]["partial tails"] > 300
    # THEN its "gcs" counter is that count (equal in the runs measured since each
    # datagram is parsed alone). A refusal left uncounted would take 43 % (partial
    # tails) or 57 % (BAD_DATA) off it.
    assert fuzzed["autopilot_counters"]["gcs"] == expected


def test_the_vehicle_flies_its_loop_afterwards(fuzzed):
    # THEN the lockstep clock moved on after the fuzz (~4 s of wall time of checks)
    assert fuzzed["sim_clock_advanced_after_fuzz_s"] > 1.0
    # AND the estimate is healthy and its attitude finite
    assert fuzzed["after_estimate_healthy"]
    assert all(math.isfinite(v) for v in fuzzed["after_attitude_rpy"])


# ------------------------------------------------------------- the bugs it found
def _sim_clock_advance(rig: Rig, want_s: float, timeout_s: float) -> float:
    """How far the simulated clock moved [s] until it moved `want_s`, or `timeout_s` of
    wall time went by (the harness's GCS heartbeat kept going meanwhile)."""
    start = rig.relay.last_real_usec
    deadline = time.monotonic() + timeout_s
    while (rig.relay.last_real_usec - start) * 1e-6 < want_s and time.monotonic() < deadline:
        rig.checker.beat()
        time.sleep(0.01)
    return (rig.relay.last_real_usec - start) * 1e-6


@pytest.fixture(scope="module")
def provoked(tmp_path_factory):
    """One rig, two bugs provoked in turn: the first is on the ground-station link only,
    the second stops the lockstep."""
    out = {}
    with Rig(tmp_path_factory.mktemp("provoked")) as rig:
        mav = rig.checker.mav

        def interval_request(msg_id: int) -> bytes:
            return M.MAVLink_command_long_message(
                1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0).pack(mav)

        def answered(msg_id: int, since: float) -> bool:
            # an answer takes a few ms (the GCS is served every 2 ms): 1 s is ample
            return rig.checker.wait("MESSAGE_INTERVAL", 1.0, lambda m: m.message_id == msg_id,
                                    since) is not None

        # 1. a request alone; then, five times, a datagram holding a request and the
        # first 20 bytes of another, followed at once (one drain of the socket) by a
        # well-formed request
        probe = M.MAVLINK_MSG_ID_ATTITUDE
        since = time.monotonic()
        rig.send_gcs(interval_request(probe))
        out["probe_alone_answered"] = answered(probe, since)
        out["probes_after_partial_answered"] = []
        for _ in range(5):
            since = time.monotonic()
            head = interval_request(M.MAVLINK_MSG_ID_SYS_STATUS)
            rig.send_gcs(head + head[:20])
            rig.send_gcs(interval_request(probe))
            out["probes_after_partial_answered"].append(answered(probe, since))
        # 2. the lockstep clock moves (1 s of simulated time: ~0.15 s of wall); then one
        # HIL_SENSOR two frame periods ahead of the last one flown
        out["clock_before_jump_s"] = _sim_clock_advance(rig, 1.0, 10.0)
        rig.inject_sim(lambda relay: [relay.sensor(relay.model.last_usec
                                                   + 2 * relay.model.period_usec)])
        out["clock_after_jump_s"] = _sim_clock_advance(rig, 1.0, 5.0)
        rig.finish()
    return out


@pytest.fixture(scope="module")
def absurd_gyro(tmp_path_factory):
    """One HIL_SENSOR between two real frames reading xgyro = 3.4e38 (finite), then 1 s
    of simulated time (or 5 s of wall); the checks."""
    with Rig(tmp_path_factory.mktemp("gyro")) as rig:
        try:
            rig.inject_sim(lambda relay: [relay.sensor(relay.between(), xgyro=3.4e38)])
            _sim_clock_advance(rig, 1.0, 5.0)
        except ChildExited:
            pass      # the checks say it
        return rig.finish()


def test_a_datagram_ending_in_a_partial_frame_does_not_swallow_the_next(provoked):
    # (found by the harness: GcsLinks.poll used to reset the parser only after draining
    # the socket, so the next datagram of the same drain was eaten as the partial
    # frame's tail; each datagram is now parsed alone)
    # GIVEN a request alone is answered
    assert provoked["probe_alone_answered"]
    # THEN each well-formed request after a datagram ending in a partial frame is too
    assert provoked["probes_after_partial_answered"] == [True] * 5


def test_one_frame_a_little_ahead_does_not_stop_the_lockstep(provoked):
    # GIVEN the simulated clock moved before (1 s of it)
    assert provoked["clock_before_jump_s"] >= 1.0
    # THEN it moves on after the frame ahead (1 s of it within 5 s of wall time: ~0.15 s
    # at the lockstep's 6-8x)
    assert provoked["clock_after_jump_s"] >= 1.0


def test_one_absurd_gyro_sample_neither_ends_the_autopilot_nor_breaks_its_frames(absurd_gyro):
    # THEN the autopilot is still running, exits cleanly, no frame failed, and its
    # telemetry goes on
    assert absurd_gyro["alive_after"]
    assert absurd_gyro["exit_codes"]["autopilot"] == 0
    assert absurd_gyro["autopilot_counters"].get("frame errors") == 0
    assert absurd_gyro["problems"] == []
