# test_protocol_streams.py - telemetry streams, their rates, and one-off messages, end to end
"""What a ground station receives from ``python -m autopilot`` (``python -m sitl`` behind
it, lockstep, perfect sensors), checked against MAVLink's common.xml and
https://mavlink.io/en/guide/message_rates.html, and docs/mavlink_interface.md:

- MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval [us]; -1 disables the
  stream, 0 restores its default rate), MAV_CMD_GET_MESSAGE_INTERVAL and
  MAV_CMD_REQUEST_MESSAGE(244 = MESSAGE_INTERVAL, param2 = message id): "the receiver
  should ACK the command and then emit its response in a MESSAGE_INTERVAL message",
  interval_us -1 when the stream is disabled. Streams run on the SIMULATED clock, so
  rates are measured from the messages' time_boot_ms, never from wall time (lockstep
  runs several times faster than real time).
- MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) and the legacy
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: ACK, then AUTOPILOT_VERSION.
- The fields of GPS_RAW_INT, ATTITUDE_QUATERNION, VFR_HUD, BATTERY_STATUS, ESTIMATOR_STATUS,
  SYS_STATUS and MISSION_CURRENT (1 Hz, and at once on a change of the mission state).

The tests at rest come first; the module ends with one mission flight (a fixture) whose
recording the last tests read. Every stack runs on its own free loopback ports.
"""
from __future__ import annotations

import math
import statistics
import time
import tomllib

import numpy as np
import pytest
from pymavlink.quaternion import Quaternion

from stack import HOME, PROJECT, Item, healthy_vehicle, mavlink as M

CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
SET_INTERVAL = M.MAV_CMD_SET_MESSAGE_INTERVAL
GET_INTERVAL = M.MAV_CMD_GET_MESSAGE_INTERVAL
ATTITUDE = M.MAVLINK_MSG_ID_ATTITUDE
NOT_SENT = M.MAVLINK_MSG_ID_SCALED_IMU      # a message this autopilot never sends
REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
EARTH_M_PER_DEG_LAT = 111_194.9             # [m/deg] near 47.4 N (rounded)
SENSORS = {"gyro": M.MAV_SYS_STATUS_SENSOR_3D_GYRO, "accel": M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
           "mag": M.MAV_SYS_STATUS_SENSOR_3D_MAG,
           "baro": M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE, "gps": M.MAV_SYS_STATUS_SENSOR_GPS}
CONTROL = (M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


def _battery_config() -> dict:
    with open(PROJECT / "config" / "vehicle.toml", "rb") as f:
        return tomllib.load(f)["battery"]


BATTERY = _battery_config()
#: Pack voltage at rest, full, drawing only the avionics: cells x 4.2 V - I R [V]
REST_V = BATTERY["cells"] * max(BATTERY["ocv_cell_v"]) \
    - BATTERY["avionics_current_a"] * BATTERY["internal_resistance_ohm"]


def ack_then(replies: list, reply_type: str, result: int = M.MAV_RESULT_ACCEPTED):
    """The one `reply_type` message of `replies`, after exactly one COMMAND_ACK `result`."""
    kinds = [m.get_type() for m in replies]
    assert kinds == ["COMMAND_ACK", reply_type], kinds
    assert replies[0].result == result, replies[0]
    return replies[1]


def intervals(gcs, msg_id: int) -> tuple[int, int]:
    """interval_us of `msg_id` as GET_MESSAGE_INTERVAL and as REQUEST_MESSAGE(244) say."""
    answers = []
    for replies in (gcs.command_replies(GET_INTERVAL, [msg_id], "MESSAGE_INTERVAL", 0.05),
                    gcs.request_message(M.MAVLINK_MSG_ID_MESSAGE_INTERVAL, msg_id,
                                        reply_types="MESSAGE_INTERVAL", settle_s=0.05)):
        m = ack_then(replies, "MESSAGE_INTERVAL")
        assert m.message_id == msg_id
        answers.append(m.interval_us)
    return answers[0], answers[1]


def set_interval(gcs, msg_id: int, interval_us: float) -> int:
    """SET_MESSAGE_INTERVAL once; its single ACK result; returns the index in
    ``gcs.received`` after which everything comes from later frames."""
    assert gcs.command_once(SET_INTERVAL, [msg_id, interval_us]) == M.MAV_RESULT_ACCEPTED
    return max(i for i, (_, m) in enumerate(gcs.received)
               if m.get_type() == "COMMAND_ACK" and m.command == SET_INTERVAL)


def after(gcs, mark: int, kind: str, count: int, timeout_s: float = 10.0) -> list:
    """The first `count` messages of `kind` received after index `mark`."""
    def have():
        return [m for _, m in gcs.received[mark + 1:] if m.get_type() == kind]
    while len(have()) < count:
        gcs.wait(kind, timeout_s)
    return have()[:count]


def spacings_ms(msgs: list) -> list[int]:
    return [b.time_boot_ms - a.time_boot_ms for a, b in zip(msgs, msgs[1:])]


def assert_period(msgs: list, period_ms: int) -> None:
    """Every spacing is the period within one 4 ms frame (each stream is on its own grid
    of multiples of its period), and on average exactly it."""
    gaps = spacings_ms(msgs[1:])             # the first one comes at the change
    assert all(abs(g - period_ms) <= 4 for g in gaps), gaps
    assert statistics.mean(gaps) == pytest.approx(period_ms, abs=0.5), gaps


# ------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """One sitl + autopilot pair for the module; estimator healthy, disarmed."""
    yield from healthy_vehicle(tmp_path_factory.mktemp("streams"))


@pytest.fixture
def gcs(vehicle):
    g = vehicle.gcs
    g.collect(0.05)
    yield g
    g.command(SET_INTERVAL, [ATTITUDE, 0], settle_s=0.0)     # ATTITUDE back to default


# ----------------------------------------------------------- message intervals
def test_default_intervals_are_the_documented_rates(gcs):
    # GIVEN streams nobody has changed; WHEN their intervals are asked for, both ways
    # THEN each is 1 / its documented rate (docs/mavlink_interface.md), in microseconds
    for msg_id, hz in ((ATTITUDE, 25), (M.MAVLINK_MSG_ID_GPS_RAW_INT, 5),
                       (M.MAVLINK_MSG_ID_VFR_HUD, 4), (M.MAVLINK_MSG_ID_BATTERY_STATUS, 1),
                       (M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 0.5)):
        assert intervals(gcs, msg_id) == (int(1_000_000 / hz),) * 2, msg_id
    # AND the default rate is what arrives: ATTITUDE every 40 ms of simulated time
    assert_period(after(gcs, len(gcs.received) - 1, "ATTITUDE", 12), 40)


def test_set_message_interval_sets_the_attitude_period_on_the_simulated_clock(gcs):
    # WHEN ATTITUDE is asked for every 100 ms (100 000 us)
    mark = set_interval(gcs, ATTITUDE, 100_000)
    # THEN (one ACK, ACCEPTED) it comes every 100 ms of time_boot_ms from then on
    assert_period(after(gcs, mark, "ATTITUDE", 12), 100)
    # AND both ways of asking report the interval in force
    assert intervals(gcs, ATTITUDE) == (100_000, 100_000)


def test_interval_minus_one_disables_the_stream_and_zero_restores_its_default(gcs):
    # WHEN ATTITUDE's interval is set to -1
    mark = set_interval(gcs, ATTITUDE, -1)
    # THEN no ATTITUDE comes after the ACK, while 2 s of simulated time pass
    t_ack = gcs.sim_ms_at(mark)
    gcs.wait("LOCAL_POSITION_NED", 10, lambda m: m.time_boot_ms >= t_ack + 2000)
    assert not [m for _, m in gcs.received[mark + 1:] if m.get_type() == "ATTITUDE"]
    # AND its interval reads -1 ("disabled"), both ways
    assert intervals(gcs, ATTITUDE) == (-1, -1)
    # WHEN the interval is set to 0 THEN the default 25 Hz (40 ms) is back
    mark = set_interval(gcs, ATTITUDE, 0)
    assert_period(after(gcs, mark, "ATTITUDE", 12), 40)
    assert intervals(gcs, ATTITUDE) == (40_000, 40_000)


@pytest.mark.parametrize("command, params", [
    (SET_INTERVAL, [NOT_SENT, 100_000]), (GET_INTERVAL, [NOT_SENT]),
    (M.MAV_CMD_REQUEST_MESSAGE, [M.MAVLINK_MSG_ID_MESSAGE_INTERVAL, NOT_SENT]),
    (M.MAV_CMD_REQUEST_MESSAGE, [NOT_SENT]),
    (SET_INTERVAL, [60_000, 100_000]),       # not a message of the dialect at all
], ids=["SET", "GET", "REQUEST_MESSAGE 244", "REQUEST_MESSAGE", "SET unknown id"])
def test_a_message_this_autopilot_does_not_send_is_denied_with_one_ack(gcs, command, params):
    # WHEN a message interval (or the message) is asked for a message id that is not
    # one of the autopilot's streams (SCALED_IMU, id 26; or no message at all)
    replies = gcs.command_replies(command, params, ("MESSAGE_INTERVAL", "SCALED_IMU"))
    # THEN exactly one COMMAND_ACK, DENIED, and nothing else
    assert [(m.get_type(), m.result) for m in replies] == [("COMMAND_ACK", M.MAV_RESULT_DENIED)]
    # AND no SCALED_IMU starts coming
    assert not gcs.collect(0.2, "SCALED_IMU")


def test_streams_are_sent_on_the_grid_of_their_period(gcs):
    # GIVEN streams at their default rates; WHEN 2 s of simulated time pass
    mark = len(gcs.received)
    gcs.wait("LOCAL_POSITION_NED", 10, lambda m: m.time_boot_ms >= gcs.sim_ms_at(mark) + 2000)
    # THEN each message's time_boot_ms is a multiple of its stream's period
    for kind, period_ms in (("ATTITUDE", 40), ("LOCAL_POSITION_NED", 40),
                            ("ATTITUDE_QUATERNION", 100), ("GLOBAL_POSITION_INT", 100)):
        late = [m.time_boot_ms for _, m in gcs.received[mark:]
                if m.get_type() == kind and m.time_boot_ms % period_ms]
        assert not late, (kind, late[:5])


# ----------------------------------------------------------- AUTOPILOT_VERSION
@pytest.mark.parametrize("how", ["REQUEST_MESSAGE", "REQUEST_AUTOPILOT_CAPABILITIES"])
def test_autopilot_version_claims_exactly_what_is_supported(gcs, how):
    # WHEN AUTOPILOT_VERSION is asked for, the current way or the legacy one
    if how == "REQUEST_MESSAGE":
        replies = gcs.request_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                      reply_types="AUTOPILOT_VERSION")
    else:
        replies = gcs.command_replies(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, [1],
                                      "AUTOPILOT_VERSION")
    # THEN one ACK ACCEPTED, then one AUTOPILOT_VERSION
    version = ack_then(replies, "AUTOPILOT_VERSION")
    # AND its capabilities are exactly these six (no FTP, terrain, fence, rally, ...)
    assert version.capabilities == (
        M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2) == 8349
    # AND flight_sw_version decodes (PX4's major.minor.patch.type bytes) to 0.1.0 dev
    v = version.flight_sw_version
    assert (v >> 24 & 0xFF, v >> 16 & 0xFF, v >> 8 & 0xFF) == (0, 1, 0)
    assert v & 0xFF == M.FIRMWARE_VERSION_TYPE_DEV
    # AND it has a uid (nonzero: "use uid2 if not set" would send a GCS elsewhere)
    assert version.uid != 0 and list(version.uid2) == [0] * 18


# ----------------------------------------------------------- fields at rest
def test_gps_raw_int_is_a_3d_fix_at_home_with_accuracy_in_mm(gcs):
    # GIVEN the vehicle at rest at home, perfect sensors; WHEN GPS_RAW_INT comes
    fixes = [gcs.wait("GPS_RAW_INT", 5) for _ in range(4)]
    for m in fixes:
        # THEN a 3D fix, within a metre of home (47.397742, 8.545594, 488 m AMSL)
        assert m.fix_type == M.GPS_FIX_TYPE_3D_FIX
        north = (m.lat * 1e-7 - HOME[0]) * EARTH_M_PER_DEG_LAT
        east = (m.lon * 1e-7 - HOME[1]) * EARTH_M_PER_DEG_LAT * math.cos(math.radians(HOME[0]))
        assert math.hypot(north, east) < 1.0, (north, east)
        assert abs(m.alt - HOME[2] * 1000) < 1000, m.alt
        # AND the receiver's stated accuracy in millimetres: the perfect profile's
        # 1 cm is 10 mm (HDOP/VDOP, eph/epv, are not known: UINT16_MAX)
        assert (m.h_acc, m.v_acc) == (10, 10), (m.h_acc, m.v_acc)
        assert (m.eph, m.epv) == (65535, 65535)
        # AND at rest: no speed, no course, and some satellites
        assert m.vel == 0 and m.cog == 65535 and m.satellites_visible >= 4
    # AND on the simulated clock, 5 Hz: fixes 200 ms apart
    assert all(b.time_usec - a.time_usec == 200_000 for a, b in zip(fixes, fixes[1:])), \
        [m.time_usec for m in fixes]


def pairs_by_time(gcs, start: int = 0, end: int | None = None) -> list:
    """(ATTITUDE, ATTITUDE_QUATERNION, dt [s]) among ``gcs.received[start:end]``: each
    quaternion with the ATTITUDE nearest in simulated time, at most one 4 ms frame away
    (the two streams do not always land on the same frame: see
    test_streams_are_sent_on_the_grid_of_their_period)."""
    window = [m for _, m in gcs.received[start:end]]
    att = {m.time_boot_ms: m for m in window if m.get_type() == "ATTITUDE"}
    out = []
    for q in window:
        if q.get_type() == "ATTITUDE_QUATERNION":
            near = [t for t in (q.time_boot_ms, q.time_boot_ms - 4, q.time_boot_ms + 4) if t in att]
            if near:
                out.append((att[near[0]], q, abs(near[0] - q.time_boot_ms) * 1e-3))
    return out


def assert_quaternion_agrees(a, q, dt: float = 0.0) -> None:
    """`q` is a unit quaternion whose Euler angles (pymavlink's conversion) are `a`'s,
    allowing for the turn at the body rates over `dt` [s] when they are `dt` apart."""
    w, x, y, z = q.q1, q.q2, q.q3, q.q4
    assert math.sqrt(w * w + x * x + y * y + z * z) == pytest.approx(1.0, abs=1e-6)
    roll, pitch, yaw = Quaternion([w, x, y, z]).euler
    d_yaw = (yaw - a.yaw + math.pi) % (2 * math.pi) - math.pi
    tol = 1e-5 + 1.5 * dt * max(abs(a.rollspeed), abs(a.pitchspeed), abs(a.yawspeed),
                                abs(q.rollspeed), abs(q.pitchspeed), abs(q.yawspeed))
    assert (roll, pitch, d_yaw) == pytest.approx((a.roll, a.pitch, 0.0), abs=tol), (a, q, dt)
    if dt == 0.0:
        assert (q.rollspeed, q.pitchspeed, q.yawspeed) == (a.rollspeed, a.pitchspeed,
                                                           a.yawspeed)


def test_attitude_quaternion_is_unit_and_agrees_with_attitude(gcs):
    mark = len(gcs.received)
    gcs.collect(0.3)
    pairs = pairs_by_time(gcs, mark)
    assert len(pairs) >= 3
    for a, q, dt in pairs:
        # THEN each ATTITUDE_QUATERNION is a unit quaternion whose Euler angles (pymavlink's
        # conversion) are ATTITUDE's roll, pitch, yaw at the same instant
        assert_quaternion_agrees(a, q, dt)
        # AND at rest facing East: yaw +90 deg, q = (cos 45, 0, 0, sin 45) body FRD -> NED
        assert (q.q1, q.q2, q.q3, q.q4) == pytest.approx(
            (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)), abs=1e-4)


def test_vfr_hud_at_rest(gcs):
    hud = gcs.wait("VFR_HUD", 5)
    hud_index = len(gcs.received) - 1           # wait() returns the newest received
    att = [m for _, m in gcs.received[:hud_index] if m.get_type() == "ATTITUDE"][-1]
    # THEN heading is ATTITUDE's yaw in degrees, 0..359 clockwise from North (East: 90)
    assert hud.heading == round(math.degrees(att.yaw)) % 360 == 90
    # AND alt is the height AMSL of the ground at home, 488 m; nothing moves; throttle 0
    assert hud.alt == pytest.approx(HOME[2], abs=0.05)
    assert abs(hud.groundspeed) < 0.01 and abs(hud.airspeed) < 0.01 and abs(hud.climb) < 0.01
    assert hud.throttle == 0


def test_estimator_status_at_rest_is_a_full_solution_every_2_s(gcs):
    first = gcs.wait("ESTIMATOR_STATUS", 10)
    second = gcs.wait("ESTIMATOR_STATUS", 10)
    # THEN (PX4's 0.5 Hz) two of them 2 s apart on the simulated clock
    assert second.time_usec - first.time_usec == 2_000_000
    # AND the solution is whole: attitude, vertical and horizontal, nothing refused
    full = (M.ESTIMATOR_ATTITUDE | M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_VELOCITY_VERT
            | M.ESTIMATOR_POS_HORIZ_REL | M.ESTIMATOR_POS_HORIZ_ABS | M.ESTIMATOR_POS_VERT_ABS
            | M.ESTIMATOR_PRED_POS_HORIZ_REL | M.ESTIMATOR_PRED_POS_HORIZ_ABS)
    assert second.flags == full
    # AND every innovation test ratio is below 1 (fused), none for sensors it lacks, and
    # the position known to well under a metre
    assert all(0.0 <= r < 1.0 for r in (second.vel_ratio, second.pos_horiz_ratio,
                                        second.pos_vert_ratio, second.mag_ratio))
    assert (second.hagl_ratio, second.tas_ratio) == (0.0, 0.0)
    assert 0.0 < second.pos_horiz_accuracy < 0.5 and 0.0 < second.pos_vert_accuracy < 0.5


def test_battery_status_at_rest_is_a_full_pack_drawing_the_avionics(gcs):
    m = gcs.wait("BATTERY_STATUS", 5)
    # THEN the simulator's pack: id 0, all functions, LiPo, temperature unknown
    assert (m.id, m.battery_function, m.type, m.temperature) == (
        0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767)
    # AND voltage: the open-circuit voltage at the charge left (the avionics have drawn
    # 0.5 A since the clock started: 15 mV of the curve's 2.7 V per unit of charge near
    # full in 90 s simulated), less the avionics' 0.5 A through 0.05 ohm, in mV; full is
    # 3 x 4.2 V less that drop
    soc = 1.0 - m.current_consumed / BATTERY["capacity_mah"]
    rest_v = BATTERY["cells"] * float(np.interp(soc, BATTERY["ocv_soc"], BATTERY["ocv_cell_v"])) \
        - BATTERY["avionics_current_a"] * BATTERY["internal_resistance_ohm"]
    assert 0 <= m.current_consumed < 0.01 * BATTERY["capacity_mah"] and rest_v <= REST_V
    assert m.voltages[0] == pytest.approx(rest_v * 1000, abs=15), (m.voltages[0], rest_v)
    assert list(m.voltages[1:]) == [65535] * 9            # cells not measured
    # AND current: the avionics only (the rotors are stopped), in cA
    assert m.current_battery == pytest.approx(BATTERY["avionics_current_a"] * 100, abs=1)
    assert m.battery_remaining >= 99 and m.charge_state == M.MAV_BATTERY_CHARGE_STATE_OK


def test_sys_status_has_every_sensor_healthy_and_the_battery_of_battery_status(gcs):
    # GIVEN the estimator up (the fixture waited for it)
    s = gcs.wait("SYS_STATUS", 5)
    status_index = len(gcs.received) - 1        # wait() returns the newest received
    # THEN gyro, accel, mag, baro and GPS are each present, enabled and healthy
    for name, bit in SENSORS.items():
        assert s.onboard_control_sensors_present & bit, name
        assert s.onboard_control_sensors_enabled & bit, name
        assert s.onboard_control_sensors_health & bit, name
    # AND so are the AHRS and the battery
    for bit in (M.MAV_SYS_STATUS_AHRS, M.MAV_SYS_STATUS_SENSOR_BATTERY):
        assert s.onboard_control_sensors_present & s.onboard_control_sensors_enabled \
            & s.onboard_control_sensors_health & bit, bit
    # AND the controllers are present but not enabled while disarmed
    assert s.onboard_control_sensors_present & CONTROL == CONTROL
    assert not s.onboard_control_sensors_enabled & CONTROL
    # AND voltage, current and charge are those of the BATTERY_STATUS nearest to it
    gcs.wait("BATTERY_STATUS", 5)               # (both are sent at 1 Hz, the same frames)
    nearest = min((i for i, (_, m) in enumerate(gcs.received) if m.get_type() == "BATTERY_STATUS"),
                  key=lambda i: abs(i - status_index))
    battery = gcs.received[nearest][1]
    assert abs(s.voltage_battery - battery.voltages[0]) <= 5
    assert abs(s.current_battery - battery.current_battery) <= 1
    assert s.battery_remaining == battery.battery_remaining


def test_mission_current_comes_at_1_hz_of_simulated_time(gcs):
    mark = len(gcs.received)
    after(gcs, mark - 1, "MISSION_CURRENT", 4)
    times = [gcs.sim_ms_at(i) for i, (_, m) in enumerate(gcs.received)
             if i >= mark and m.get_type() == "MISSION_CURRENT"]
    # THEN one a second of simulated time (nothing changes while the vehicle sits)
    assert all(abs(b - a - 1000) <= 4 for a, b in zip(times, times[1:])), times
    # AND with no mission on board: NO_MISSION, total UINT16_MAX
    cur = gcs.messages("MISSION_CURRENT")[-1]
    assert (cur.mission_state, cur.total) == (M.MISSION_STATE_NO_MISSION, 65535)


# ------------------------------------------------------------------- the flight
#: "At once" [ms, simulated]: the next frame or two, seen through the 40 ms resolution of
#: ``sim_ms_at`` (the newest ATTITUDE / LOCAL_POSITION_NED before a message).
AT_ONCE_MS = 52
MISSION = [Item(M.MAV_CMD_NAV_TAKEOFF, REL, HOME[0], HOME[1], 3.0),
           Item(M.MAV_CMD_NAV_WAYPOINT, M.MAV_FRAME_LOCAL_NED, 4.0, 0.0, -3.0)]


def _index_of(gcs, kind: str, condition, start: int, timeout_s: float = 20.0) -> int:
    """Index in ``gcs.received`` of the first `kind` from `start` meeting `condition`,
    waiting (up to `timeout_s` wall) for it if it has not come yet."""
    deadline = time.monotonic() + timeout_s
    while True:
        for i in range(start, len(gcs.received)):
            m = gcs.received[i][1]
            if m.get_type() == kind and condition(m):
                return i
        start = len(gcs.received)
        assert time.monotonic() < deadline, f"no {kind} as wanted within {timeout_s:g} s"
        gcs.recv(0.05)


@pytest.fixture(scope="module")
def flight(vehicle):
    """With MISSION_CURRENT's periodic stream slowed to every 10 s (so that what comes at
    once is the on-change message, not a periodic one by chance): upload a 2-item
    mission, arm, start it, fly it to its end and hover. The indices (into gcs.received)
    of the events."""
    gcs, at = vehicle.gcs, {}
    gcs.collect(0.05)
    # ATTITUDE and ATTITUDE_QUATERNION both every 40 ms, set together: one grid, so that
    # each quaternion has the ATTITUDE of its own frame to be compared with
    for msg_id in (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, ATTITUDE):
        assert gcs.command_once(SET_INTERVAL, [msg_id, 40_000]) == M.MAV_RESULT_ACCEPTED
    assert gcs.command_once(SET_INTERVAL, [M.MAVLINK_MSG_ID_MISSION_CURRENT, 10_000_000]) == \
        M.MAV_RESULT_ACCEPTED
    at["slowed"] = _index_of(gcs, "MISSION_CURRENT", lambda m: True, len(gcs.received) - 1)
    assert gcs.upload(MISSION) == M.MAV_MISSION_ACCEPTED
    at["uploaded"] = _index_of(gcs, "MISSION_ACK", lambda m: True, at["slowed"])
    at["not_started"] = _index_of(gcs, "MISSION_CURRENT", lambda m: m.total == len(MISSION),
                                  at["uploaded"])
    vehicle.arm()
    assert gcs.command_once(M.MAV_CMD_MISSION_START, [0, 0]) == M.MAV_RESULT_ACCEPTED
    at["started"] = max(i for i, (_, m) in enumerate(gcs.received)
                        if m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_MISSION_START)
    at["active"] = _index_of(gcs, "MISSION_CURRENT",
                             lambda m: m.mission_state != M.MISSION_STATE_NOT_STARTED,
                             at["started"])
    at["reached_last"] = _index_of(gcs, "MISSION_ITEM_REACHED",
                                   lambda m: m.seq == len(MISSION) - 1, at["active"])
    at["after_last"] = _index_of(gcs, "MISSION_CURRENT", lambda m: True, at["reached_last"])
    # hover on the last waypoint for 3 s of simulated time
    t = gcs.sim_ms_at(at["reached_last"])
    gcs.wait("LOCAL_POSITION_NED", 20, lambda m: m.time_boot_ms >= t + 3000)
    at["end"] = len(gcs.received) - 1
    for msg_id in (M.MAVLINK_MSG_ID_MISSION_CURRENT, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                   ATTITUDE):
        assert gcs.command_once(SET_INTERVAL, [msg_id, 0]) == M.MAV_RESULT_ACCEPTED
    return gcs, at


def test_mission_current_is_sent_at_once_when_the_mission_state_changes(flight):
    gcs, at = flight
    msg = {k: gcs.received[i][1] for k, i in at.items()}
    t = {k: gcs.sim_ms_at(i) for k, i in at.items()}
    # GIVEN MISSION_CURRENT's periodic stream slowed to one every 10 s
    # WHEN an upload is done THEN MISSION_CURRENT says NOT_STARTED, item 0 of 2, at once
    # (within a frame or two of the MISSION_ACK, not at the next periodic one; the
    # simulated time of a message is known to the 40 ms of the timestamped streams)
    assert (msg["not_started"].mission_state, msg["not_started"].seq,
            msg["not_started"].total) == (M.MISSION_STATE_NOT_STARTED, 0, len(MISSION))
    assert t["not_started"] - t["uploaded"] <= AT_ONCE_MS, t
    # WHEN the mission is started (armed) THEN ACTIVE at once
    assert msg["active"].mission_state == M.MISSION_STATE_ACTIVE
    assert t["active"] - t["started"] <= AT_ONCE_MS, t
    # AND when its last item is reached (the vehicle then hovers there in AUTO.LOITER)
    # the state changes and MISSION_CURRENT says so at once, on the item reached
    assert msg["after_last"].seq == len(MISSION) - 1
    assert msg["after_last"].mission_state != M.MISSION_STATE_ACTIVE
    assert t["after_last"] - t["reached_last"] <= AT_ONCE_MS, t


def test_a_finished_mission_is_reported_complete(flight):
    gcs, at = flight
    # GIVEN the mission flown to its last item; THEN MISSION_CURRENT says COMPLETE, and
    # keeps saying it while the vehicle hovers there
    states = [m.mission_state for _, m in gcs.received[at["after_last"]:]
              if m.get_type() == "MISSION_CURRENT"]
    assert states and set(states) == {M.MISSION_STATE_COMPLETE}, states


def _window(gcs, at, kind: str, start: str = "reached_last") -> list:
    return [m for _, m in gcs.received[at[start]:at["end"] + 1] if m.get_type() == kind]


def test_battery_current_rises_when_armed_and_hovering(flight):
    gcs, at = flight
    # GIVEN the vehicle hovering on the mission's last waypoint
    hover = _window(gcs, at, "BATTERY_STATUS")[-2:]
    assert hover
    for m in hover:
        # THEN the current is the hover's (13.5 A on a full pack) and the voltage sags
        assert 1200 <= m.current_battery <= 1500, m.current_battery
        assert m.voltages[0] < (REST_V - 0.5) * 1000, m.voltages[0]
        assert m.current_consumed > 0
    # AND SYS_STATUS agrees, and has the controllers enabled now (armed)
    status = _window(gcs, at, "SYS_STATUS")[-1]
    assert 1200 <= status.current_battery <= 1500
    assert status.onboard_control_sensors_enabled & CONTROL == CONTROL


def test_vfr_hud_in_hover_reports_the_throttle_and_height(flight):
    gcs, at = flight
    hud = _window(gcs, at, "VFR_HUD")[-4:]
    assert hud
    for m in hud:
        # THEN throttle ~ hover / maximum rotor speed = 620.3 / 877 = 71 %
        assert 66 <= m.throttle <= 76, m.throttle
        # AND alt = home 488 m + 3 m, heading still East
        assert m.alt == pytest.approx(HOME[2] + 3.0, abs=0.05)
        assert m.heading == 90


def test_attitude_quaternion_agrees_with_attitude_in_flight(flight):
    gcs, at = flight
    # (the pairs of one frame: the fixture put both streams on one grid)
    pairs = [p for p in pairs_by_time(gcs, at["started"], at["end"] + 1) if p[2] == 0.0]
    # GIVEN the flight, with real tilts (the 4 m leg North is a roll for a vehicle
    # facing East)
    assert len(pairs) >= 10, len(pairs)
    assert max(max(abs(a.roll), abs(a.pitch)) for a, _, _ in pairs) > math.radians(1)
    # THEN every ATTITUDE_QUATERNION agrees with the ATTITUDE of its instant
    for a, q, dt in pairs:
        assert_quaternion_agrees(a, q, dt)
