# telemetry_publisher.py - which telemetry goes out when: a table of streams over a Snapshot
"""The streams a ground station sees, built from the flight core's Snapshot.

`STREAMS` maps each stream (named after its message) to a builder
``(mav, snapshot, publisher) -> message | messages | None`` (None: nothing to say yet,
e.g. no position before the estimator has an origin). The publisher reads the
snapshot and never calls back into the core; the few figures that belong to the
process (cycle load and times, the mission server's count) it holds itself.
`StreamSchedule` (in ``telemetry``) says which streams are due on the simulated clock.
"""
from __future__ import annotations

from collections.abc import Callable

from autopilot import telemetry
from autopilot.cycle_stats import CycleHistogram, CycleLoad
from autopilot.links.mavlink import mavlink
from autopilot.messages import MissionProgress, Snapshot

__all__ = ["STREAMS", "REQUESTABLE", "TelemetryPublisher"]


def _with_origin(build):
    """A builder that needs the estimator's geodetic origin (None before it has one)."""
    return lambda mav, s, p: None if s.origin is None or s.estimate is None \
        else build(mav, s, p)


def _with_estimate(build):
    return lambda mav, s, p: None if s.estimate is None else build(mav, s, p)


def _cycle_stats(mav, s: Snapshot, p: "TelemetryPublisher"):
    """NAMED_VALUE_FLOAT: cycle time p50/p99/max [us] and the saturated share."""
    ms = int(s.time_s * 1000) & 0xFFFFFFFF
    c = p.cycles
    return [mav.named_value_float_encode(ms, name.encode(), value)
            for name, value in (("CYC_P50", c.percentile(50)), ("CYC_P99", c.percentile(99)),
                                ("CYC_MAX", c.max_us), ("SAT_FRAC", s.saturated_fraction))]


STREAMS = {
    "HEARTBEAT": lambda mav, s, p: telemetry.heartbeat(mav, s.mode.custom_mode, s.armed,
                                                       s.system_status),
    "ATTITUDE": _with_estimate(lambda mav, s, p: telemetry.attitude(mav, s.estimate)),
    "ATTITUDE_QUATERNION": _with_estimate(
        lambda mav, s, p: telemetry.attitude_quaternion(mav, s.estimate)),
    "LOCAL_POSITION_NED": _with_origin(
        lambda mav, s, p: telemetry.local_position(mav, s.estimate)),
    "POSITION_TARGET_LOCAL_NED": lambda mav, s, p: None if not s.armed or s.reference is None
        else telemetry.position_target(mav, s.time_s, s.reference),
    "GLOBAL_POSITION_INT": _with_origin(lambda mav, s, p: telemetry.global_position(
        mav, s.estimate, s.origin, float(s.home_m[2]))),
    "GPS_RAW_INT": lambda mav, s, p: None if s.gps is None
        else telemetry.gps_raw_int(mav, s.gps),
    "VFR_HUD": _with_origin(
        lambda mav, s, p: telemetry.vfr_hud(mav, s.estimate, s.origin, s.throttle)),
    "BATTERY_STATUS": lambda mav, s, p: None if s.battery is None
        else telemetry.battery_status(mav, s.battery),
    "SYS_STATUS": _with_estimate(lambda mav, s, p: telemetry.sys_status(
        mav, s.sensors, s.estimate.healthy, s.armed, s.battery, armable=s.armable,
        load_permille=p.load.permille, fence=s.fence)),
    "EXTENDED_SYS_STATE": lambda mav, s, p: telemetry.extended_sys_state(mav, s.landed_state),
    "HOME_POSITION": lambda mav, s, p: None if not s.home_set or s.origin is None
        else telemetry.home_position(mav, s.origin, s.home_m, s.time_s),
    "GPS_GLOBAL_ORIGIN": lambda mav, s, p: None if s.origin is None
        else telemetry.gps_global_origin(mav, s.origin, s.time_s),
    "MISSION_CURRENT": lambda mav, s, p: p.missions.mission_current(s.mission_state,
                                                                   s.mission_mode),
    "NAMED_VALUE_FLOAT": _cycle_stats,
    "ESTIMATOR_STATUS": lambda mav, s, p: None if s.estimator_status is None
        else telemetry.estimator_status(mav, s.estimator_status),
    "AUTOPILOT_VERSION": lambda mav, s, p: telemetry.autopilot_version(mav, p.system_id),
}

#: What MAV_CMD_REQUEST_MESSAGE can ask for: every stream, and the one-off messages.
REQUESTABLE = {**telemetry.STREAM_IDS,
               mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "AUTOPILOT_VERSION",
               mavlink.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT"}


class TelemetryPublisher:
    """Builds the messages due at a snapshot's time; the caller sends them."""

    def __init__(self, mav, system_id: int, missions, load: CycleLoad,
                 cycles: CycleHistogram):
        self.mav = mav
        self.system_id = system_id
        self.missions = missions
        self.load = load
        self.cycles = cycles
        self.schedule = telemetry.StreamSchedule(telemetry.DEFAULT_RATES_HZ)
        self._last_seq = None
        self._last_mission_status = None

    def build(self, name: str, snap: Snapshot) -> list:
        """Stream `name` now (MAV_CMD_REQUEST_MESSAGE too): its messages, maybe none."""
        msg = STREAMS[name](self.mav, snap, self)
        if msg is None:
            return []
        return msg if isinstance(msg, list) else [msg]

    def publish(self, time_s: float, progress: MissionProgress,
                snapshot: Callable[..., Snapshot]) -> list:
        """The messages due at `time_s` [s, simulated]: the streams due on the simulated
        clock, each mission item reached, and MISSION_CURRENT whenever its item or state
        changes. `snapshot(estimator_status=...)` is taken only when a stream is due (at
        25 Hz and less, most frames have none: it costs about 20 us), and with the
        estimator's status only when ESTIMATOR_STATUS is (0.5 Hz: about 8 us more)."""
        out = [self.missions.item_reached(seq) for seq in progress.reached]
        due = self.schedule.due(time_s)
        if progress.seq is not None and progress.seq != self._last_seq:
            self._last_seq = progress.seq
            self.missions.set_current(progress.seq)   # downloads see it too
            due.append("MISSION_CURRENT")
        status = (progress.state, progress.mode)
        if status != self._last_mission_status:
            self._last_mission_status = status
            due.append("MISSION_CURRENT")
        if due:
            snap = snapshot(estimator_status="ESTIMATOR_STATUS" in due)
            for name in dict.fromkeys(due):
                out += self.build(name, snap)
        return out
