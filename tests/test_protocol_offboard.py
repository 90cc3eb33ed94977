# test_protocol_offboard.py - offboard control and ALTCTL, flown through the real processes
"""SET_POSITION_TARGET_LOCAL_NED as a companion computer (or MAVSDK's Offboard plugin)
sends it, against common.xml, PX4's offboard rules and autopilot/offboard.py:

- Offboard is entered with DO_SET_MODE (param1 CUSTOM_MODE_ENABLED, param2 PX4 main
  mode 6, param3 0): only while setpoints are streaming (PX4 too), else
  TEMPORARILY_REJECTED; the HEARTBEAT then says custom_mode 6 << 16.
- Setpoints are MAV_FRAME_LOCAL_NED (x North, y East, z Down about the local origin, the
  frame of LOCAL_POSITION_NED); type_mask bits set = field ignored: 0x09F8 position +
  yaw, 0x09C7 velocity + yaw (MAVSDK's set_position_ned / set_velocity_ned).
- No setpoint for COM_OF_LOSS_T (1 s) is a setpoint loss: the vehicle holds position
  (POSCTL, 3 << 16) and a STATUSTEXT says "Offboard setpoints lost". The autopilot
  times this on the WALL clock (app.py ``_setpoint_wall_s``; the parameter table:
  "wall clock: it is the link's liveness"; docs/mavlink_interface.md), so it is
  measured here in wall time.
- A setpoint the autopilot cannot follow (an acceleration setpoint, a body frame) is
  refused with a STATUSTEXT once per kind, and is not a setpoint (it does not keep
  offboard alive); a setpoint for another system is not for us at all.
- ALTCTL (main mode 2), sticks centred: the height is held.

The simulator runs in lockstep (several times faster than the wall clock). Setpoints
are paced by the SIMULATED clock (the newest time_boot_ms heard): 10 Hz of simulated
time, i.e. ~50-80 Hz of wall time, from the ground station's receive loop. The loss is
timed on the wall clock, so a test process that lags a little does not lose offboard.
The tests share one flight and run in file order (pytest's): each leaves the vehicle
hovering.
"""
from __future__ import annotations

import math
import statistics
import time

import pytest

from stack import Stack, mavlink as M

CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
SET_MODE = M.MAV_CMD_DO_SET_MODE
PX4_ALTCTL, PX4_POSCTL, PX4_OFFBOARD = 2, 3, 6
LOCAL_NED, BODY_NED = M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED
POSITION_MASK = 0x09F8          # x, y, z and yaw used (MAVSDK set_position_ned)
VELOCITY_MASK = 0x09C7          # vx, vy, vz and yaw used (MAVSDK set_velocity_ned)
ACCELERATION_MASK = 0x0C3F      # afx, afy, afz used (MAVSDK set_acceleration_ned)
EAST = math.pi / 2              # MAVLink yaw of the vehicle's heading (it faces East)
SETPOINT_PERIOD_MS = 100        # 10 Hz of simulated time
LOSS_S = 1.0                    # COM_OF_LOSS_T [s, wall clock]
# The loss is a wall-clock timeout (the point of it), measured here from just before our
# last valid send to our receipt of the STATUSTEXT: it cannot come sooner than LOSS_S,
# and it may come up to 2x LOSS_S (frames, the 2 ms GCS poll, both processes on 2 loaded
# cores); a loss that never comes, or comes on the first missing setpoint, still fails.
LOSS_MAX_S = 2 * LOSS_S
SIM_ARGS: list[str] = []        # lockstep


class Streamer:
    """Sends SET_POSITION_TARGET_LOCAL_NED every SETPOINT_PERIOD_MS of simulated time
    (the newest time_boot_ms the client heard), from the client's idle hook, so that it
    streams during every wait of the test. ``streams`` maps a name to a message factory
    (``setpoint(...)``); each is sent in turn; ``sent`` logs (sim ms, wall s, name)."""

    def __init__(self, gcs):
        self.gcs = gcs
        self.streams: dict[str, dict] = {}
        self.sent: list[tuple[int, float, str]] = []
        self._last_ms = -math.inf
        gcs.idle_hooks.append(self._tick)

    def _tick(self) -> None:
        now = self.gcs.sim_ms
        if not self.streams or now < 0 or now - self._last_ms < SETPOINT_PERIOD_MS:
            return
        self._last_ms = now
        for name, fields in self.streams.items():
            wall = time.monotonic()          # before the send: the loss is timed from it
            self.gcs.mav.set_position_target_local_ned_send(now, **fields)
            self.sent.append((now, wall, name))

    def last_sent_s(self, name: str) -> float:
        """Wall time the last setpoint of `name` was sent."""
        return max(wall for _, wall, n in self.sent if n == name)

    def count(self, name: str, since_s: float = -math.inf) -> int:
        return sum(1 for _, wall, n in self.sent if n == name and wall >= since_s)


def setpoint(mask: int, frame: int = LOCAL_NED, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0,
             vz=0.0, afx=0.0, afy=0.0, afz=0.0, yaw=EAST, yaw_rate=0.0,
             target=(1, 1)) -> dict:
    """The fields of one SET_POSITION_TARGET_LOCAL_NED (besides time_boot_ms)."""
    return dict(target_system=target[0], target_component=target[1], coordinate_frame=frame,
                type_mask=mask, x=x, y=y, z=z, vx=vx, vy=vy, vz=vz, afx=afx, afy=afy,
                afz=afz, yaw=yaw, yaw_rate=yaw_rate)


def heartbeat_after(gcs, since: float, condition, timeout_s: float = 2.0):
    """The first vehicle HEARTBEAT from wall time `since` meeting `condition` (the
    autopilot sends one at once on a mode change)."""
    return gcs.seen_or_wait("HEARTBEAT", since, timeout_s,
                            lambda m: m.type == M.MAV_TYPE_QUADROTOR and condition(m))


def sim_wait(gcs, duration_ms: int) -> list:
    """Let `duration_ms` of simulated time pass; the LOCAL_POSITION_NED that came."""
    mark = len(gcs.received)
    end = gcs.sim_ms + duration_ms
    gcs.wait("LOCAL_POSITION_NED", 30 + duration_ms / 1000, lambda m: m.time_boot_ms >= end)
    return [m for _, m in gcs.received[mark:] if m.get_type() == "LOCAL_POSITION_NED"]


def position(m) -> tuple[float, float, float]:
    return m.x, m.y, m.z


def enter_offboard(gcs, streamer: Streamer, **streams: dict) -> None:
    """Stream `streams` (name: setpoint fields) for 0.5 s of simulated time, then
    DO_SET_MODE offboard: ACCEPTED, and the heartbeat says OFFBOARD."""
    streamer.streams = streams
    sim_wait(gcs, 500)
    since = time.monotonic()
    assert gcs.command_once(SET_MODE, [CUSTOM, PX4_OFFBOARD, 0]) == M.MAV_RESULT_ACCEPTED
    heartbeat_after(gcs, since, lambda m: m.custom_mode == PX4_OFFBOARD << 16)


def wait_for_loss(gcs, streamer: Streamer, last_valid: str, timeout_s: float = 10.0):
    """The "Offboard setpoints lost" STATUSTEXT, and the wall time [s] from sending the
    last valid setpoint to receiving it."""
    text = gcs.wait("STATUSTEXT", timeout_s, lambda m: "Offboard setpoints lost" in m.text)
    return text, gcs.received[-1][0] - streamer.last_sent_s(last_valid)


# ------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def flying(tmp_path_factory):
    """sitl + autopilot; armed, taken off to 2.5 m, hovering; no setpoint sent yet.
    Yields (stack, streamer)."""
    with Stack(tmp_path_factory.mktemp("offboard"), truth=False, sim_args=SIM_ARGS) as stack:
        gcs = stack.gcs
        stack.take_off_and_hover()
        streamer = Streamer(gcs)
        yield stack, streamer
        assert stack.exit_codes is None, "the stack stopped early"
    assert stack.exit_codes == {"autopilot": 0, "sitl": 0}, stack.log("autopilot")


@pytest.fixture
def vehicle(flying):
    stack, streamer = flying
    stack.gcs.collect(0.02)
    return stack.gcs, streamer


# -------------------------------------------------------------------------- tests
def test_offboard_before_any_setpoint_is_temporarily_rejected(vehicle):
    gcs, streamer = vehicle
    # GIVEN the vehicle hovering after a takeoff, and no setpoint ever sent
    assert not streamer.sent
    before = gcs.wait("HEARTBEAT", 3, lambda m: m.type == M.MAV_TYPE_QUADROTOR).custom_mode
    since = time.monotonic()
    # WHEN offboard is asked for
    # THEN one ACK, TEMPORARILY_REJECTED (stream setpoints first, then retry), with a
    # STATUSTEXT saying why, and the mode is unchanged
    assert gcs.command_once(SET_MODE, [CUSTOM, PX4_OFFBOARD, 0]) == \
        M.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Offboard denied: no setpoints streaming" in gcs.statustexts(since)
    beats = gcs.collect(1.2, "HEARTBEAT")
    assert beats and {m.custom_mode for m in beats} == {before}


def test_position_setpoints_fly_the_vehicle_to_the_local_ned_point(vehicle):
    gcs, streamer = vehicle
    here = gcs.wait("LOCAL_POSITION_NED", 3)
    target = (here.x + 2.0, here.y + 1.0, -3.0)     # 2 m North, 1 m East, 3 m up
    # GIVEN position setpoints streaming at 10 Hz (sim) in MAV_FRAME_LOCAL_NED, and, at
    # the same time, setpoints for another system (42) to somewhere else
    # WHEN DO_SET_MODE (CUSTOM, 6, 0) comes after 0.5 s of them
    enter_offboard(gcs, streamer,
                   position=setpoint(POSITION_MASK, x=target[0], y=target[1], z=target[2]),
                   other_system=setpoint(POSITION_MASK, x=-5.0, y=-5.0, z=-6.0,
                                         target=(42, 1)))
    in_offboard = time.monotonic()
    # THEN (ACCEPTED, heartbeat OFFBOARD) the vehicle goes there: LOCAL_POSITION_NED
    # within 0.2 m of the setpoint, and stays there (perfect sensors)
    gcs.wait("LOCAL_POSITION_NED", 30, lambda m: math.dist(position(m), target) < 0.2)
    settled = sim_wait(gcs, 3000)[-25:]            # the last second of the 3 s
    assert all(math.dist(position(m), target) < 0.2 for m in settled), \
        [position(m) for m in settled]
    assert math.dist(position(settled[-1]), target) < 0.05
    # AND the controller's reference is the setpoint itself by now
    ref = gcs.wait("POSITION_TARGET_LOCAL_NED", 3)
    assert math.dist((ref.x, ref.y, ref.z), target) < 0.05
    assert abs(ref.yaw - EAST) < 0.01
    # AND it stayed in offboard all along (the other system's setpoints changed nothing)
    gcs.wait("HEARTBEAT", 2, lambda m: m.type == M.MAV_TYPE_QUADROTOR)
    beats = [m for m in gcs.messages("HEARTBEAT", in_offboard) if m.type == M.MAV_TYPE_QUADROTOR]
    assert {m.custom_mode for m in beats} == {PX4_OFFBOARD << 16}


def test_velocity_setpoints_fly_the_vehicle_at_that_velocity(vehicle):
    gcs, streamer = vehicle
    velocity = (1.0, -0.5, 0.0)               # 1 m/s North, 0.5 m/s West, level
    # GIVEN offboard, hovering; WHEN velocity setpoints stream (0x09C7)
    streamer.streams = {"velocity": setpoint(VELOCITY_MASK, vx=velocity[0], vy=velocity[1],
                                             vz=velocity[2])}
    sim_wait(gcs, 3000)                       # the tracker's acceleration, then steady
    steady = sim_wait(gcs, 1000)
    # THEN LOCAL_POSITION_NED's velocity is the setpoint's, within 5 cm/s per axis
    for axis, want in zip(("vx", "vy", "vz"), velocity):
        got = statistics.mean(getattr(m, axis) for m in steady)
        assert got == pytest.approx(want, abs=0.05), axis
    # AND the position moves accordingly over that second, at the same height
    first, last = steady[0], steady[-1]
    dt = (last.time_boot_ms - first.time_boot_ms) / 1000
    assert (last.x - first.x) / dt == pytest.approx(velocity[0], abs=0.05)
    assert (last.y - first.y) / dt == pytest.approx(velocity[1], abs=0.05)
    assert all(abs(m.z + 3.0) < 0.05 for m in steady)


def test_losing_the_setpoints_holds_position_after_com_of_loss_t(vehicle):
    gcs, streamer = vehicle
    # GIVEN offboard flying on velocity setpoints; WHEN they stop (only setpoints for
    # another system go on)
    streamer.streams = {"other_system": setpoint(POSITION_MASK, x=-5.0, y=-5.0, z=-6.0,
                                                 target=(42, 1))}
    since = time.monotonic()
    text, delay_s = wait_for_loss(gcs, streamer, "velocity")
    # THEN after COM_OF_LOSS_T (1 s, wall clock) a WARNING STATUSTEXT says the
    # setpoints were lost (the other system's setpoints did not keep offboard alive)
    assert LOSS_S <= delay_s <= LOSS_MAX_S, delay_s
    assert text.severity == M.MAV_SEVERITY_WARNING
    # AND the mode is POSCTL (3 << 16), still armed
    hb = heartbeat_after(gcs, since, lambda m: m.custom_mode != PX4_OFFBOARD << 16)
    assert hb.custom_mode == PX4_POSCTL << 16 and hb.base_mode & ARMED
    # AND the vehicle brakes (from 1.1 m/s, at most 1 m/s^2: about 0.9 m) and holds
    # there, not going to the other system's point
    at_loss = gcs.messages("LOCAL_POSITION_NED")[-1]
    after = sim_wait(gcs, 3000)
    assert math.dist(position(after[-1]), position(at_loss)) < 1.5
    assert math.hypot(after[-1].vx, after[-1].vy, after[-1].vz) < 0.05
    assert all(abs(m.z + 3.0) < 0.1 for m in after)
    # AND offboard cannot be entered again until setpoints stream again
    assert gcs.command_once(SET_MODE, [CUSTOM, PX4_OFFBOARD, 0]) == \
        M.MAV_RESULT_TEMPORARILY_REJECTED


REFUSED = {
    # name: (setpoint, what the STATUSTEXT must say)
    "acceleration": (setpoint(ACCELERATION_MASK, afx=1.0, afy=1.0),
                     "acceleration setpoints are not supported"),
    "BODY_NED frame": (setpoint(POSITION_MASK, BODY_NED, x=3.0, y=3.0, z=0.0),
                       "MAV_FRAME_BODY_NED"),
}


@pytest.mark.parametrize("kind", list(REFUSED))
def test_a_refused_setpoint_is_said_once_and_is_not_a_setpoint(vehicle, kind):
    gcs, streamer = vehicle
    refused, reason = REFUSED[kind]
    # GIVEN offboard entered again, holding where the vehicle is
    here = gcs.wait("LOCAL_POSITION_NED", 3)
    hold = (here.x, here.y, here.z)
    enter_offboard(gcs, streamer,
                   hold=setpoint(POSITION_MASK, x=hold[0], y=hold[1], z=hold[2]))
    # WHEN only setpoints it cannot follow stream (an acceleration setpoint, or a
    # position in MAV_FRAME_BODY_NED), at 10 Hz
    since, mark = time.monotonic(), len(gcs.received)
    streamer.streams = {"refused": refused}
    text, delay_s = wait_for_loss(gcs, streamer, "hold")
    # THEN they are not setpoints: offboard is lost COM_OF_LOSS_T after the last valid one
    assert LOSS_S <= delay_s <= LOSS_MAX_S, delay_s
    assert streamer.count("refused", streamer.last_sent_s("hold")) >= 8
    # AND one STATUSTEXT (a WARNING) says why, once for the whole stream
    why = [m for m in gcs.messages("STATUSTEXT", since) if reason in m.text]
    assert len(why) == 1, [m.text for m in gcs.messages("STATUSTEXT", since)]
    assert why[0].severity == M.MAV_SEVERITY_WARNING
    # AND the vehicle never went for them
    moved = [position(m) for _, m in gcs.received[mark:] if m.get_type() == "LOCAL_POSITION_NED"]
    assert all(math.dist(p, hold) < 0.1 for p in moved)
    streamer.streams = {}


def test_altctl_is_accepted_and_holds_the_height(vehicle):
    gcs, streamer = vehicle
    # GIVEN the vehicle hovering (position hold after the last loss)
    streamer.streams = {}
    start = gcs.wait("LOCAL_POSITION_NED", 3)
    since = time.monotonic()
    # WHEN DO_SET_MODE (CUSTOM, 2, 0) asks for ALTCTL
    assert gcs.command_once(SET_MODE, [CUSTOM, PX4_ALTCTL, 0]) == M.MAV_RESULT_ACCEPTED
    # THEN the heartbeat says ALTCTL (2 << 16), armed
    hb = heartbeat_after(gcs, since, lambda m: m.custom_mode == PX4_ALTCTL << 16)
    assert hb.base_mode & ARMED
    # AND for 3 s (simulated) the height stays where it was, within 5 cm, and the
    # vehicle does not climb or sink
    held = sim_wait(gcs, 3000)
    assert all(abs(m.z - start.z) < 0.05 for m in held), [m.z for m in held]
    assert all(abs(m.vz) < 0.05 for m in held)
    beats = gcs.collect(0.5, "HEARTBEAT") or [gcs.wait("HEARTBEAT", 2)]
    assert {m.custom_mode for m in beats if m.type == M.MAV_TYPE_QUADROTOR} == \
        {PX4_ALTCTL << 16}
