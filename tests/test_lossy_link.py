"""A lossy and a late simulator link (issue 11, "A lossy link"), through the processes.

Lockstep with ``--link-loss 0.05``: 5 % of the datagrams each way are dropped and the
lockstep resend (20 ms, wall) carries every frame, so the flight is the loss-free one:
the same truth file, byte for byte (the ground station's commands land on a held frame,
``--hold-disarmed-after``, so the timing is the simulator's), and the autopilot
measures no loop delay (TIMESYNC: the paper's K flies it). Real time with
``--link-delay-ms 5:2`` (3..7 ms late each way) and the issue's 20:10 (10..30 ms each
way, 24..60 ms measured round trip) the mission flies and lands, level: the autopilot
measures the delay and flies an LQR designed for it (`autopilot.control.delay_lqr`; the
paper's K lost the vehicle 1 s after takeoff at 20:10 and 10:5). With a link later than
any design can fly, the failure detector must end it: motors off, not a flyaway under
power.
"""
from __future__ import annotations

import math
import re
import time

import pytest

from stack import Item, Stack, read_truth, wait_until, mavlink as M

REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
LAT, LON = 47.397742, 8.545594
NORTH_10_M = 10.0 / 111_194.9
MISSION = [
    Item(M.MAV_CMD_NAV_TAKEOFF, REL, LAT, LON, 3.0),
    Item(M.MAV_CMD_NAV_WAYPOINT, REL, LAT + NORTH_10_M, LON, 3.0),
    Item(M.MAV_CMD_NAV_LAND, REL, LAT + NORTH_10_M, LON, 0.0),
]
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


def fly(stack: Stack, timeout_s: float, held: bool = False) -> None:
    """Upload the mission, pick Mission mode, arm (the mission starts with the arming),
    and wait until it has landed and disarmed. held: first wait until the simulator holds
    its clock (--hold-disarmed-after), so that everything lands on the held frame."""
    gcs = stack.gcs
    stack.wait_healthy(60.0)
    if held:
        wait_until(lambda: "clock held at" in stack.log("sitl"), 60.0, "the clock held",
                   poll=lambda: gcs.recv(0.05))
    assert gcs.upload(MISSION) == M.MAV_MISSION_ACCEPTED
    assert gcs.command(M.MAV_CMD_DO_SET_MODE, [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4]) \
        == [M.MAV_RESULT_ACCEPTED]
    stack.arm(60.0)
    gcs.wait("HEARTBEAT", 10.0, lambda m: m.type == M.MAV_TYPE_QUADROTOR and m.base_mode & ARMED)
    gcs.wait("HEARTBEAT", timeout_s,
             lambda m: m.type == M.MAV_TYPE_QUADROTOR and not m.base_mode & ARMED)
    stack.stop()


def tilt_deg(row: dict) -> float:
    """The angle between body up and world up [deg]."""
    qx, qy = row["qx"], row["qy"]
    return math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy)))))


def test_a_lossy_lockstep_link_flies_the_loss_free_flight_byte_for_byte(tmp_path):
    truths = {}
    for loss in ("0", "0.05"):
        hold = ["--hold-disarmed-after", "8"]
        extra = [] if loss == "0" else ["--link-loss", loss]
        with Stack(tmp_path / f"loss{loss}", sim_args=hold + extra) as stack:
            fly(stack, 120.0, held=True)
            truths[loss] = stack.truth_path.read_bytes()
            log = stack.log("sitl")
            # (lockstep: every TIMESYNC answer says 0 delay, and no redesign is said)
            assert "Loop delay" not in stack.log("autopilot")
    # THEN 5 % of the datagrams were dropped each way (a 99.9 % binomial band for the
    # counts), every frame was resent until answered, and the truth is the same bytes
    found = re.search(r"dropped (\d+) of (\d+) datagrams sent, (\d+) of (\d+) received", log)
    assert found, log[-2000:]
    for dropped, total in ((int(found.group(1)), int(found.group(2))),
                           (int(found.group(3)), int(found.group(4)))):
        sd = math.sqrt(total * 0.05 * 0.95)
        assert abs(dropped - 0.05 * total) < 3.3 * sd, (dropped, total)
    assert truths["0"] == truths["0.05"]
    rows = truths["0"].decode().count("\n") - 1
    print(f"lossy lockstep: {found.group(0)}; {rows} truth rows, identical")


@pytest.mark.parametrize("delay, law", [("5:2", "lqr"), ("20:10", "lqr"), ("20:10", "pid")])
def test_a_late_real_time_link_flies_the_mission_level_and_lands(tmp_path, delay, law):
    with Stack(tmp_path, sim_args=["--speed", "1", "--link-delay-ms", delay],
               autopilot_args=["--controller", law]) as stack:
        fly(stack, 120.0)
        header, rows = read_truth(stack.truth_path)
        log = stack.log("autopilot")
    # THEN the autopilot measured the round trip: at least 2 (D - J) ms seen, never more
    # than 2 (D + J) ms and a 4 ms frame (the simulator takes commands in at frame
    # boundaries), and one frame more: an answer this shared 2-core VM scheduled late
    # misses its boundary and counts a whole frame (measured 24 ms once in a full suite
    # against 2 (5 + 2) + 4 + 2 = 20; the lockstep test above holds the phantom frame
    # of a stale answer to 0); the shortest can be less: frames a burst skipped count
    # as a delay of that many frames
    d, j = (float(v) for v in delay.split(":"))
    ranges = [(int(a), int(b)) for a, b in re.findall(
        rf"Loop delay (\d+)-(\d+) ms: {law.upper()}", log)]
    assert ranges, log[-2000:]
    assert max(b for _, b in ranges) >= 2 * (d - j), ranges
    assert all(a <= b <= 2 * (d + j) + 4 + 4 + 2 for a, b in ranges), ranges
    table = [dict(zip(header, r)) for r in rows]
    worst = max(tilt_deg(r) for r in table)
    last = table[-1]
    off = math.hypot(last["east_m"], last["north_m"] - 10.0)
    print(f"late link ({delay} ms each way, real time, {law}): loop delays measured "
          f"{min(a for a, _ in ranges)}-{max(b for _, b in ranges)} ms; largest tilt "
          f"{worst:.1f} deg, landed {off:.2f} m from the land point")
    # Level flight leans ~5 deg at this speed; lost control is tens of degrees
    assert worst < 20.0
    assert off < 1.0 and last["up_m"] == 0.0


@pytest.mark.parametrize("law, reason, seen", [
    ("lqr", "no stable LQR for the loop delay", "Loop delay 200-200 ms: no stable LQR"),
    # the PID's tune keeps its margins this late, but its position loop is 0.06 rad/s
    # (flown before the refusal: 30 m off the circle, the rotors saturated 80 % of the time)
    ("pid", "loop delay too long for the PID",
     "Loop delay 200-200 ms: PID for 200 ms, too slow to fly")])
def test_a_link_too_late_for_any_design_is_refused_at_arming(tmp_path, law, reason, seen):
    # GIVEN a real-time link 100 ms late each way: 200 ms round trip, beyond the 100 ms
    # (25 frames) the delay designs go to, and the paper's LQR or the PID cascade
    with Stack(tmp_path, sim_args=["--speed", "1", "--link-delay-ms", "100"],
               autopilot_args=["--controller", law]) as stack:
        gcs = stack.gcs
        stack.wait_healthy(60.0)
        assert gcs.upload(MISSION) == M.MAV_MISSION_ACCEPTED
        assert gcs.command(M.MAV_CMD_DO_SET_MODE,
                           [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4]) == [M.MAV_RESULT_ACCEPTED]
        # WHEN arming is asked, again and again, for 10 s (wall)
        results, deadline = [], time.monotonic() + 10.0
        while time.monotonic() < deadline:
            results += gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], settle_s=0.0)
            gcs.collect(0.5)
        texts = gcs.statustexts()
        stack.stop()
        header, rows = read_truth(stack.truth_path)
        log = stack.log("autopilot")
    # THEN every time it is refused, for now (TEMPORARILY_REJECTED), and the reason said
    assert results and set(results) == {M.MAV_RESULT_TEMPORARILY_REJECTED}, results
    assert f"Arming denied: {reason}" in texts, texts
    assert seen in log, log[-2000:]
    # AND the vehicle never left the ground, its rotors never turned
    up, omegas = header.index("up_m"), [header.index(f"omega{i}_rad_s") for i in range(1, 5)]
    assert all(r[up] == 0.0 and max(r[i] for i in omegas) == 0.0 for r in rows)
    print(f"link 100 ms each way, {law}: arming refused {len(results)} times in 10 s")
