# gcs_service.py - the ground stations' side: commands, parameters, missions, intervals
"""Serve what ground stations send: one handler per message type, each answered.

Flight commands go to the flight core (its MAV_RESULT is ACKed); the message commands
(SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE, capabilities) are answered here from the
telemetry publisher; PARAM_* by the parameter server, its values put in force by the
core; MISSION_* by the mission server, whose events become core calls; offboard
setpoints are parsed and handed over, or refused with a reason. A handler that raises
is answered with the protocol's failure (COMMAND_ACK FAILED, MISSION_ACK ERROR), said,
counted, and the flight goes on: no message may end the process. SETUP_SIGNING sets or
clears the links' signing key (``_setup_signing``).

With signing on, the links' parsers refuse unsigned and replayed messages before any
handler here sees them (``GcsLinks.poll`` yields only what checked), so everything
below, the datalink's HEARTBEAT (COM_DL_LOSS_T) included, hears signed messages only.
"""
from __future__ import annotations

import sys
import traceback
from pathlib import Path

from autopilot import telemetry
from autopilot.commander import InvalidParam, command_integer, command_param
from autopilot.core import FlightCore
from autopilot.links import signing
from autopilot.links.gcs_link import GcsLinks
from autopilot.links.mavlink import AUTOPILOT_COMPONENT_ID, mavlink
from autopilot.mission.protocol import CurrentRequested, MissionReplaced, MissionServer
from autopilot.offboard import Refusal, parse_position_target
from autopilot.parameters import ParamServer
from autopilot.telemetry_publisher import REQUESTABLE, TelemetryPublisher

__all__ = ["GcsService"]

#: Commands about messages, answered here (the core flies; these only report).
_MESSAGE_COMMANDS = frozenset((
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
    mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES))


class GcsService:
    """Ground-station messages in, answers out (through `links`)."""

    def __init__(self, core: FlightCore, links: GcsLinks, params: ParamServer,
                 missions: MissionServer, publisher: TelemetryPublisher, system_id: int,
                 signing_key_path: Path | None = None):
        self.core = core
        self.links = links
        self.params = params
        self.missions = missions
        self.publisher = publisher
        self.system_id = system_id
        self.signing_key_path = signing_key_path   # where SETUP_SIGNING's key is kept
        self.handler_errors = 0          # messages whose handler raised
        self.refused_setpoints = 0
        self._last_refusal = None        # (type_mask, frame) of the last refused setpoint
        self._mission_link = None        # the link a mission transfer runs on
        self._handlers = {
            "COMMAND_LONG": self._command, "COMMAND_INT": self._command,
            "SET_POSITION_TARGET_LOCAL_NED": self._offboard_setpoint,
            "HEARTBEAT": self._heartbeat,
            "SETUP_SIGNING": self._setup_signing,
        }

    def serve(self, wall_s: float) -> None:
        """Everything the ground stations sent since the last call [wall clock s]."""
        for link, msg in self.links.poll():
            try:
                self._handle(link, msg, wall_s)
            except Exception as error:     # noqa: BLE001 - no message may end the flight
                self._handler_failed(link, msg, error)
        if self._mission_link is not None:
            for reply in self.missions.tick(wall_s):
                self.links.reply(self._mission_link, reply)

    def _say(self, severity: int, text: str) -> None:
        self.core.status.append((severity, text))

    def _handle(self, link, msg, wall_s: float) -> None:
        kind = msg.get_type()
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(link, msg, wall_s)
        elif kind.startswith("PARAM_"):
            self._parameter(link, msg)
        elif kind.startswith("MISSION_"):
            self._mission(link, msg, wall_s)

    def _handler_failed(self, link, msg, error: Exception) -> None:
        """A handler raised: answer the sender with the protocol's failure, say it,
        count it, and fly on (the process is the vehicle's only controller)."""
        self.handler_errors += 1
        kind = msg.get_type()
        print(f"autopilot: error handling {kind}: {error!r}", file=sys.stderr)
        traceback.print_exc(file=sys.stderr)
        self._say(mavlink.MAV_SEVERITY_CRITICAL,
                  f"Internal error #{self.handler_errors} on {kind}, refused")
        mav = self.links.mav
        try:
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                self.links.reply(link, mav.command_ack_encode(
                    msg.command, mavlink.MAV_RESULT_FAILED, 0, 0,
                    msg.get_srcSystem(), msg.get_srcComponent()))
            elif kind.startswith("MISSION_"):
                self.links.reply(link, mav.mission_ack_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ERROR,
                    getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)))
        except Exception:                   # noqa: BLE001 - the answer is best effort
            traceback.print_exc(file=sys.stderr)

    # -- parameters ----------------------------------------------------------------------
    def _parameter(self, link, msg) -> None:
        params = self.params
        replies = params.handle(msg, lambda name, value: self.core.apply_parameter(
            name, {**params.values, name: value}))
        for name in params.pop_changes():
            print(f"autopilot: parameter {name} = {params.values[name]:g}", file=sys.stderr)
        # A SET's answer goes to every link (the spec: other GCSs learn of it too).
        send = self.links.send if msg.get_type() == "PARAM_SET" else \
            (lambda m: self.links.reply(link, m))
        for reply in replies:
            send(reply)

    # -- missions ------------------------------------------------------------------------
    def _mission(self, link, msg, wall_s: float) -> None:
        replies = self.missions.handle(msg, wall_s)
        if replies:
            self._mission_link = link
        for reply in replies:
            self.links.reply(link, reply)
        for event in self.missions.pop_events():
            if isinstance(event, MissionReplaced):
                self.core.replace_mission(event.items, event.current_seq)
            elif isinstance(event, CurrentRequested):
                self.core.set_current_item(event.seq)

    def _heartbeat(self, link, msg, wall_s: float) -> None:
        """A ground station's HEARTBEAT keeps the datalink alive (COM_DL_LOSS_T). As PX4
        counts it: only from MAV_TYPE_GCS (a vehicle's or a camera's says nothing about
        the operator's link)."""
        if msg.type == mavlink.MAV_TYPE_GCS:
            self.core.gcs_heartbeat(wall_s)

    # -- signing -------------------------------------------------------------------------
    def _setup_signing(self, link, msg, wall_s: float) -> None:
        """SETUP_SIGNING addressed to this autopilot, from a trusted link: with signing
        on, a correctly signed one (an unsigned one never gets here: the parser refused
        it); with signing off, any (no key, no trust to keep: MAVProxy's ``signing
        setup`` sends it unsigned). A key: taken at once on every link, the timestamp
        the larger of ours and initial_timestamp, the key file written (0600, 64 hex
        digits). An all-zero key with timestamp 0: signing off, the key file removed
        (common.xml). Said in a STATUSTEXT; the key never is."""
        if msg.target_system != self.system_id \
                or msg.target_component not in (0, AUTOPILOT_COMPONENT_ID):
            return
        if self.links.signing and not msg.get_signed():
            return     # never while only RADIO_STATUS may come unsigned; kept so that
            #            widening signing.ALLOWED_UNSIGNED cannot let a key in unsigned
        key = bytes(msg.secret_key)
        path = self.signing_key_path
        if signing.is_disable_request(key, msg.initial_timestamp):
            self.links.disable_signing()
            try:
                if path is not None:
                    signing.remove_key(path)
            except OSError as e:
                print(f"autopilot: cannot remove the signing key file {path}: "
                      f"{e.strerror or e}", file=sys.stderr)
                self._say(mavlink.MAV_SEVERITY_WARNING, "Signing key file not removed")
            self._say(mavlink.MAV_SEVERITY_NOTICE, "Signing disabled")
            return
        if not any(key):    # a zero key with a timestamp: no secret at all
            self._say(mavlink.MAV_SEVERITY_WARNING, "Signing setup refused: zero key")
            return
        if msg.initial_timestamp > signing.MAX_TIMESTAMP:
            self._say(mavlink.MAV_SEVERITY_WARNING, "Signing setup refused: timestamp")
            return
        # On at once (the STATUSTEXT below goes out signed), saved after: a key that
        # cannot be saved still protects this run, and says so.
        self.links.enable_signing(key, msg.initial_timestamp)
        self._say(mavlink.MAV_SEVERITY_NOTICE, "Signing enabled")
        if path is None:
            self._say(mavlink.MAV_SEVERITY_WARNING, "Signing key not saved (no key file)")
            return
        try:
            signing.save_key(path, key)
        except OSError as e:
            print(f"autopilot: cannot write the signing key file {path}: "
                  f"{e.strerror or e}", file=sys.stderr)
            self._say(mavlink.MAV_SEVERITY_WARNING, "Signing key not saved: until restart")

    # -- offboard ------------------------------------------------------------------------
    def _offboard_setpoint(self, link, msg, wall_s: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: to the core, or refused with a reason (said
        once per kind of refusal: a companion streams them at 20 Hz or more)."""
        if msg.target_system not in (0, self.system_id):
            return
        setpoint = parse_position_target(msg, self.core.time_s)
        if isinstance(setpoint, Refusal):
            self.refused_setpoints += 1
            key = (setpoint.type_mask, setpoint.coordinate_frame)
            if key != self._last_refusal:
                self._last_refusal = key
                self._say(mavlink.MAV_SEVERITY_WARNING, setpoint.reason)
            return
        self._last_refusal = None
        self.core.offboard_setpoint(setpoint, wall_s)

    # -- commands ------------------------------------------------------------------------
    def _command(self, link, msg, wall_s: float) -> None:
        if msg.target_system not in (0, self.system_id):
            return
        if msg.get_type() == "COMMAND_LONG":
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7]
        else:  # COMMAND_INT: x, y are scaled integers, z a float
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7,
                      msg.y * 1e-7, msg.z]
        replies = []
        if msg.command in _MESSAGE_COMMANDS:
            try:
                result = self._message_command(msg.command, params, replies)
            except InvalidParam as bad:
                self._say(mavlink.MAV_SEVERITY_WARNING, f"Command {msg.command} denied: {bad}")
                result, replies = mavlink.MAV_RESULT_DENIED, []
        else:
            result = self.core.handle_command(msg.command, params)
        # The ACK first, then what was asked for (MAVLink's message-request order).
        self.links.reply(link, self.links.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        for reply in replies:
            self.links.reply(link, reply)

    def _message_command(self, command: int, params: list[float], replies: list) -> int:
        """SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE and the legacy capabilities request.

        Intervals are on the simulated clock, like every stream. A message id this
        autopilot does not send is refused (DENIED: the command is known, its id is not).
        """
        publisher = self.publisher
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            replies += publisher.build("AUTOPILOT_VERSION", self.core.snapshot())
            return mavlink.MAV_RESULT_ACCEPTED
        msg_id = command_integer(params[0])
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:  # param2: whose interval
                return self._message_command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                                             params[1:], replies)
            name = REQUESTABLE.get(msg_id)
            if name is None:
                return mavlink.MAV_RESULT_DENIED
            reply = publisher.build(name, self.core.snapshot())
            if not reply:  # known, but nothing to say yet (no fix, no home, ...)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            replies += reply
            return mavlink.MAV_RESULT_ACCEPTED
        name = telemetry.STREAM_IDS.get(msg_id)
        if name is None:
            return mavlink.MAV_RESULT_DENIED
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            replies.append(telemetry.message_interval(
                self.links.mav, msg_id, publisher.schedule.interval_s(name)))
            return mavlink.MAV_RESULT_ACCEPTED
        interval_us = command_param(params[1])  # SET_MESSAGE_INTERVAL
        if interval_us is None:
            return mavlink.MAV_RESULT_DENIED
        # -1 disables, 0 restores the default rate, > 0 is the interval [us].
        publisher.schedule.set_interval(name, None if interval_us == 0 else
                                        (0.0 if interval_us < 0 else interval_us * 1e-6))
        return mavlink.MAV_RESULT_ACCEPTED
