# protocol.py - the MAVLink mission micro-service (upload, download, clear, set current)
"""MissionServer: the vehicle side of https://mavlink.io/en/services/mission.html.

Pure: ``handle(msg, now_s)`` and ``tick(now_s)`` return the pymavlink messages to send
(made with the encoder given to the constructor, addressed to the sender); nothing is
sent and no clock is read here. ``now_s`` is for the retry timers and should be the
WALL (monotonic) clock: these are link timeouts, and in lockstep the simulated clock
runs far faster than a ground station can answer.

Upload (GCS -> vehicle): MISSION_COUNT -> MISSION_REQUEST_INT(0) -> MISSION_ITEM_INT(0)
-> ... -> MISSION_ACK. As in PX4 (mavlink_mission.cpp) the items are requested with
MISSION_REQUEST_INT until the GCS answers with a legacy MISSION_ITEM, after which the
rest is requested with MISSION_REQUEST (and a MISSION_ACK UNSUPPORTED from the GCS swaps
the request type); both item messages are accepted at any time. Every item is checked
with ``validate``; the first bad one ends the upload with a MISSION_ACK carrying its
MAV_MISSION_RESULT. The new mission replaces the old one only when the last item has
been accepted ("Mission update must be robust!"); any failure leaves the old mission
intact. MISSION_COUNT 0 clears. A MISSION_COUNT from the same GCS during an upload
restarts it; one from another GCS is answered MAV_MISSION_DENIED.

Out-of-sequence items are dropped (spec: "the expected item should be re-requested").
An item ahead of the expected one (a gap) makes the expected one re-requested at once;
a repeat of an item already received (a duplicate after a resend) is dropped silently
and the item timer re-requests if need be, so duplicates do not multiply.

Timeouts follow the spec's "Timeouts and Retries": an unanswered request is resent
after ``item_timeout_s`` (0.25 s, the spec's mission-item timeout) up to
``max_retries`` (5) times; after that the upload is abandoned with MISSION_ACK
MAV_MISSION_OPERATION_CANCELLED (the spec's cancel; PX4 gives up silently with a
"Operation timeout" text, also sent here), or MAV_MISSION_INVALID_SEQUENCE if the
resends were caused by out-of-sequence items. So a dead GCS is dropped after 1.5 s,
the spec's default timeout. If the GCS repeats the item it last sent after the upload
ended (it missed our final ACK), the same ACK is sent again, as PX4 does.

Download (vehicle -> GCS): MISSION_REQUEST_LIST -> MISSION_COUNT; each MISSION_REQUEST_INT
is answered with MISSION_ITEM_INT and each legacy MISSION_REQUEST with MISSION_ITEM (PX4
answers in kind; the spec's newer text would answer MISSION_ITEM_INT to both, which
legacy clients cannot read). Requests are served statelessly (any seq, any order); a
seq past the end gets MISSION_ACK MAV_MISSION_INVALID_SEQUENCE. The GCS's final
MISSION_ACK ends it. The vehicle keeps no download timer (the GCS drives a download).

Mission types: only MAV_MISSION_TYPE_MISSION is stored. FENCE and RALLY (QGC asks for
them on connect) download as MISSION_COUNT 0; uploading them is refused with MISSION_ACK
MAV_MISSION_UNSUPPORTED, except an empty upload or a clear, which is ACCEPTED (there is
nothing stored, so the requested state already holds). MISSION_CLEAR_ALL for MISSION
or ALL clears the mission.

MISSION_SET_CURRENT sets the current item and answers with MISSION_CURRENT; a seq outside
the mission gets a STATUSTEXT (spec). The app learns of changes by ``pop_events()``:
MissionReplaced (upload accepted, clear) and CurrentRequested (a GCS set the current
item). Only messages whose target_system is ours or 0 and whose target_component is
ours, 0 or MAV_COMP_ID_MISSIONPLANNER are handled (PX4's check).

pymavlink's common dialect here has no opaque_id fields, so no mission id is sent; the
``version`` counter serves the same purpose inside the autopilot.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from autopilot.mission.items import MissionItem, validate

__all__ = ["MissionServer", "MissionReplaced", "CurrentRequested",
           "ITEM_TIMEOUT_S", "MAX_RETRIES", "MAX_ITEMS"]

M = mavlink

ITEM_TIMEOUT_S = 0.25   # mavlink.io mission protocol: "Timeout (mission items): 250 ms"
MAX_RETRIES = 5         # ... "Retries (max): 5"
MAX_ITEMS = 1000        # more than this: MAV_MISSION_NO_SPACE

_MISSION = M.MAV_MISSION_TYPE_MISSION
_ALL = M.MAV_MISSION_TYPE_ALL
_UINT16_MAX = 65535


@dataclass(frozen=True)
class MissionReplaced:
    """A new mission is in place (an upload was accepted, or the mission was cleared)."""

    items: tuple[MissionItem, ...]
    version: int
    current_seq: int


@dataclass(frozen=True)
class CurrentRequested:
    """A ground station asked for item `seq` to become the current one."""

    seq: int


@dataclass
class _Upload:
    partner: tuple[int, int]
    mission_type: int
    count: int
    sent_at_s: float
    items: list[MissionItem] = field(default_factory=list)
    use_int: bool = True
    retries: int = 0
    give_up_result: int = M.MAV_MISSION_OPERATION_CANCELLED

    @property
    def expected(self) -> int:
        return len(self.items)


@dataclass(frozen=True)
class _FinalAck:
    """How the last upload ended, to repeat the ACK if the GCS repeats its last item."""

    partner: tuple[int, int]
    seq: int
    result: int
    mission_type: int


class MissionServer:
    """The vehicle's mission store and protocol state machine.

    Parameters
    ----------
    mav : pymavlink ``MAVLink`` encoder used to build the outgoing messages (its
        srcSystem/srcComponent are our ids unless given).
    system_id, component_id : our ids, for the target check.
    item_timeout_s : resend an unanswered MISSION_REQUEST(_INT) after this long [s].
    max_retries : resends before the upload is abandoned.
    max_items : the largest mission accepted.
    feasibility : items -> (seq, MAV_MISSION_RESULT, status text) of the first item the
        vehicle cannot fly (below home's ground, outside the geofence), or None. A
        complete upload it objects to is refused with that result and the text, and the
        old mission stays.
    """

    #: The message types ``handle`` acts on (others give []).
    MESSAGE_TYPES = frozenset({
        "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_INT",
        "MISSION_REQUEST", "MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT", "MISSION_ACK"})

    def __init__(self, mav, *, system_id: int | None = None, component_id: int | None = None,
                 item_timeout_s: float = ITEM_TIMEOUT_S, max_retries: int = MAX_RETRIES,
                 max_items: int = MAX_ITEMS, feasibility=None):
        self._mav = mav
        self.system_id = int(mav.srcSystem if system_id is None else system_id)
        self.component_id = int(mav.srcComponent if component_id is None else component_id)
        self.item_timeout_s = float(item_timeout_s)
        self.max_retries = int(max_retries)
        self.max_items = int(max_items)
        self._items: tuple[MissionItem, ...] = ()
        self._version = 0
        self._current = 0
        self._upload: _Upload | None = None
        self._final: _FinalAck | None = None
        self._download_partner: tuple[int, int] | None = None
        self._events: list = []
        # items -> (seq, MAV_MISSION_RESULT, text) of the first that cannot be flown, or
        # None (the vehicle's check: home's ground, the geofence); None: no check
        self._feasibility = feasibility

    # -- state the app reads ----------------------------------------------------------
    @property
    def items(self) -> tuple[MissionItem, ...]:
        """The stored mission (seq 0 .. n-1)."""
        return self._items

    @property
    def version(self) -> int:
        """Increments each time the stored mission is replaced or cleared."""
        return self._version

    @property
    def current_seq(self) -> int:
        return self._current

    @property
    def upload_in_progress(self) -> bool:
        return self._upload is not None

    @property
    def download_in_progress(self) -> bool:
        """A GCS asked for the list and has not sent its final MISSION_ACK yet."""
        return self._download_partner is not None

    def pop_events(self) -> list:
        """MissionReplaced / CurrentRequested events since the last call, oldest first."""
        events, self._events = self._events, []
        return events

    # -- the app tells us / asks us -------------------------------------------------------
    def set_current(self, seq: int) -> list:
        """The executor moved on to item `seq`: [MISSION_CURRENT] if it changed, else []."""
        seq = int(seq)
        if seq == self._current:
            return []
        self._current = seq
        return [self.mission_current()]

    def request_current(self, seq: int) -> tuple[bool, list]:
        """A GCS asks for item `seq` (MISSION_SET_CURRENT, or DO_SET_MISSION_CURRENT).

        Returns (accepted, messages): MISSION_CURRENT and a CurrentRequested event when
        seq is in the mission, else a STATUSTEXT saying why not.
        """
        seq = int(seq)
        if not 0 <= seq < len(self._items):
            return False, [self._text(M.MAV_SEVERITY_WARNING,
                                      f"Set current: no item {seq} (mission has "
                                      f"{len(self._items)})")]
        self._current = seq
        self._events.append(CurrentRequested(seq))
        return True, [self.mission_current()]

    def mission_current(self, mission_state: int | None = None, mission_mode: int = 0):
        """MISSION_CURRENT (the app streams it at 1 Hz). total = UINT16_MAX: no mission."""
        if mission_state is None:
            mission_state = (M.MISSION_STATE_NO_MISSION if not self._items
                             else M.MISSION_STATE_NOT_STARTED)
        total = len(self._items) if self._items else _UINT16_MAX
        return self._mav.mission_current_encode(self._current, total, mission_state,
                                                mission_mode)

    def item_reached(self, seq: int):
        """MISSION_ITEM_REACHED for item `seq` (broadcast)."""
        return self._mav.mission_item_reached_encode(int(seq))

    # -- messages in ----------------------------------------------------------------------
    def handle(self, msg, now_s: float) -> list:
        """Act on one received message; returns the messages to send (maybe none)."""
        kind = msg.get_type()
        if kind not in self.MESSAGE_TYPES or not self._for_us(msg):
            return []
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        return getattr(self, "_on_" + kind.lower())(msg, sender, float(now_s))

    def tick(self, now_s: float) -> list:
        """Resend an unanswered item request, or give the upload up; call every cycle."""
        up = self._upload
        if up is None or now_s - up.sent_at_s < self.item_timeout_s:
            return []
        return self._resend(up, now_s, None)

    # -- upload ---------------------------------------------------------------------------
    def _on_mission_count(self, msg, sender, now_s):
        mission_type, count = int(msg.mission_type), int(msg.count)
        if self._upload is not None and self._upload.partner != sender:
            return [self._ack(sender, M.MAV_MISSION_DENIED, mission_type)]
        self._upload, self._final = None, None     # same partner: start again
        if mission_type != _MISSION:
            result = M.MAV_MISSION_ACCEPTED if count == 0 else M.MAV_MISSION_UNSUPPORTED
            return [self._ack(sender, result, mission_type)]
        if count == 0:
            self._replace(())
            return [self._ack(sender, M.MAV_MISSION_ACCEPTED, mission_type)]
        if count > self.max_items:
            return [self._ack(sender, M.MAV_MISSION_NO_SPACE, mission_type)]
        self._upload = _Upload(sender, mission_type, count, now_s)
        return [self._request(self._upload, now_s)]

    def _on_mission_item_int(self, msg, sender, now_s):
        return self._on_item(msg, sender, now_s)

    def _on_mission_item(self, msg, sender, now_s):
        return self._on_item(msg, sender, now_s)

    def _on_item(self, msg, sender, now_s):
        up, seq, mission_type = self._upload, int(msg.seq), int(msg.mission_type)
        if up is None:
            final = self._final
            if final is not None and (final.partner, final.seq, final.mission_type) == (
                    sender, seq, mission_type):
                return [self._ack(sender, final.result, mission_type)]
            return [self._ack(sender, M.MAV_MISSION_ERROR, mission_type)]
        if up.partner != sender:
            return [self._ack(sender, M.MAV_MISSION_DENIED, mission_type)]
        if mission_type != up.mission_type:
            return [self._finish(up, seq, M.MAV_MISSION_ERROR)]
        up.use_int = msg.get_type() == "MISSION_ITEM_INT"
        if seq < up.expected:
            return []          # a duplicate: the item timer re-requests if need be
        if seq > up.expected:
            return self._resend(up, now_s, M.MAV_MISSION_INVALID_SEQUENCE)
        item = MissionItem.from_message(msg)
        result = validate(item)
        if result != M.MAV_MISSION_ACCEPTED:
            return [self._finish(up, seq, result)]
        up.items.append(item)
        up.retries, up.give_up_result = 0, M.MAV_MISSION_OPERATION_CANCELLED
        if up.expected < up.count:
            return [self._request(up, now_s)]
        problem = self._feasibility(tuple(up.items)) if self._feasibility else None
        if problem is not None:     # the old mission stays
            bad_seq, result, text = problem
            return [self._finish(up, seq, result), self._text(M.MAV_SEVERITY_CRITICAL, text)]
        self._replace(tuple(up.items))
        return [self._finish(up, seq, M.MAV_MISSION_ACCEPTED)]

    def _resend(self, up: _Upload, now_s: float, cause: int | None) -> list:
        """Request the expected item again, or abandon the upload after max_retries."""
        up.retries += 1
        up.give_up_result = cause or M.MAV_MISSION_OPERATION_CANCELLED
        if up.retries > self.max_retries:
            return [self._finish(up, up.expected, up.give_up_result),
                    self._text(M.MAV_SEVERITY_WARNING,
                               f"Mission upload abandoned: no item {up.expected} of "
                               f"{up.count}")]
        return [self._request(up, now_s)]

    def _request(self, up: _Upload, now_s: float):
        up.sent_at_s = now_s
        ts, tc = up.partner
        if up.use_int:
            return self._mav.mission_request_int_encode(ts, tc, up.expected, up.mission_type)
        return self._mav.mission_request_encode(ts, tc, up.expected, up.mission_type)

    def _finish(self, up: _Upload, seq: int, result: int):
        self._upload = None
        self._final = _FinalAck(up.partner, seq, result, up.mission_type)
        return self._ack(up.partner, result, up.mission_type)

    def _replace(self, items: tuple[MissionItem, ...]) -> None:
        self._items = items
        self._version += 1
        self._current = next((i.seq for i in items if i.current), 0)
        self._events.append(MissionReplaced(items, self._version, self._current))

    # -- download ---------------------------------------------------------------------------
    def _on_mission_request_list(self, msg, sender, now_s):
        mission_type = int(msg.mission_type)
        self._download_partner = sender
        ts, tc = sender
        return [self._mav.mission_count_encode(ts, tc, len(self._stored(mission_type)),
                                               mission_type)]

    def _on_mission_request_int(self, msg, sender, now_s):
        return self._send_item(msg, sender, as_int=True)

    def _on_mission_request(self, msg, sender, now_s):
        return self._send_item(msg, sender, as_int=False)

    def _send_item(self, msg, sender, as_int: bool):
        mission_type, seq = int(msg.mission_type), int(msg.seq)
        items = self._stored(mission_type)
        if not 0 <= seq < len(items):
            return [self._ack(sender, M.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        item, current = items[seq], int(seq == self._current)
        if as_int:
            return [item.to_mission_item_int(self._mav, *sender, current=current)]
        return [item.to_mission_item(self._mav, *sender, current=current)]

    def _stored(self, mission_type: int) -> tuple[MissionItem, ...]:
        return self._items if mission_type == _MISSION else ()

    # -- the rest ------------------------------------------------------------------------------
    def _on_mission_ack(self, msg, sender, now_s):
        up = self._upload
        if up is not None and up.partner == sender and int(msg.mission_type) == up.mission_type:
            if msg.type == M.MAV_MISSION_UNSUPPORTED:      # PX4: swap INT <-> legacy requests
                up.use_int = not up.use_int
                return self._resend(up, now_s, None)
            if msg.type != M.MAV_MISSION_ACCEPTED:         # the GCS cancels (or failed)
                self._upload = None
            return []
        if self._download_partner == sender:
            self._download_partner = None
        return []

    def _on_mission_clear_all(self, msg, sender, now_s):
        mission_type = int(msg.mission_type)
        if mission_type in (_MISSION, _ALL):
            if self._upload is not None and self._upload.partner == sender:
                self._upload = None
            self._replace(())
        return [self._ack(sender, M.MAV_MISSION_ACCEPTED, mission_type)]

    def _on_mission_set_current(self, msg, sender, now_s):
        return self.request_current(int(msg.seq))[1]

    # -- helpers -----------------------------------------------------------------------------
    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (
            0, self.component_id, M.MAV_COMP_ID_MISSIONPLANNER)

    def _ack(self, target: tuple[int, int], result: int, mission_type: int):
        return self._mav.mission_ack_encode(target[0], target[1], result, mission_type)

    def _text(self, severity: int, text: str):
        return self._mav.statustext_encode(severity, text.encode("ascii", "replace")[:50])
