"""MissionServer: the MAVLink mission protocol, driven by pymavlink-made messages.

Every message goes through bytes (pack, then parse) in both directions, as on a link:
float fields become float32, and the sender's ids come from the packet header.
"""
import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as M

from autopilot.mission.items import MissionItem, read_wpl
from autopilot.mission.protocol import (CurrentRequested, MissionReplaced, MissionServer)

CIRCLE_FILE = Path(__file__).resolve().parents[1] / "config" / "missions" / "circle.waypoints"
NAN = float("nan")
HOME = (47.397742, 8.545594)
REL_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
VEHICLE_ID = (1, 1)


class Gcs:
    """A ground station talking to one MissionServer through packed bytes."""

    def __init__(self, server, system_id=255, component_id=190):
        self.server = server
        self.mav = M.MAVLink(None, system_id, component_id)
        self._vehicle_tx = M.MAVLink(None, *VEHICLE_ID)
        self._vehicle_rx = M.MAVLink(None, 0, 0)
        self._rx = M.MAVLink(None, 0, 0)
        self.now = 0.0

    def send(self, msg):
        """Send `msg` to the vehicle; returns the vehicle's answers, parsed."""
        parsed = self._vehicle_rx.parse_char(msg.pack(self.mav))
        return self._receive(self.server.handle(parsed, self.now))

    def tick(self, now):
        self.now = now
        return self._receive(self.server.tick(now))

    def _receive(self, out):
        return [self._rx.parse_char(m.pack(self._vehicle_tx)) for m in out]

    # the usual exchanges ----------------------------------------------------------
    def item_msg(self, item, legacy=False, seq=None):
        item = item if seq is None else item.with_seq(seq)
        if legacy:
            return item.to_mission_item(self.mav, *VEHICLE_ID)
        return item.to_mission_item_int(self.mav, *VEHICLE_ID)

    def upload(self, items, legacy=False, mission_type=M.MAV_MISSION_TYPE_MISSION):
        """The GCS side of an upload: answer every request; returns (ACK, request types)."""
        replies = self.send(self.mav.mission_count_encode(*VEHICLE_ID, len(items),
                                                          mission_type))
        kinds = []
        while True:
            assert len(replies) == 1, [r.get_type() for r in replies]
            reply = replies[0]
            if reply.get_type() == "MISSION_ACK":
                return reply, kinds
            kinds.append(reply.get_type())
            assert reply.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")
            assert (reply.target_system, reply.target_component) == (255, 190)
            replies = self.send(self.item_msg(items[reply.seq], legacy))

    def download(self, legacy=False):
        """The GCS side of a download: returns the items and their `current` flags."""
        (count,) = self.send(self.mav.mission_request_list_encode(*VEHICLE_ID))
        assert count.get_type() == "MISSION_COUNT"
        items = []
        for seq in range(count.count):
            request = (self.mav.mission_request_encode if legacy
                       else self.mav.mission_request_int_encode)
            (reply,) = self.send(request(*VEHICLE_ID, seq))
            assert reply.get_type() == ("MISSION_ITEM" if legacy else "MISSION_ITEM_INT")
            items.append(MissionItem.from_message(reply))
        assert self.send(self.mav.mission_ack_encode(*VEHICLE_ID,
                                                     M.MAV_MISSION_ACCEPTED)) == []
        return items


def make_server():
    return MissionServer(M.MAVLink(None, *VEHICLE_ID))


def wp(seq=0, north_deg=0.0, alt=10.0, **kw):
    return MissionItem.from_degrees(seq, M.MAV_CMD_NAV_WAYPOINT, HOME[0] + north_deg, HOME[1],
                                    alt, frame=REL_INT, **kw)


def mixed_mission():
    """The paper's circle plus a LOCAL_NED waypoint, a QGC-style waypoint and an RTL."""
    items = list(read_wpl(CIRCLE_FILE).items)
    items.insert(4, MissionItem(0, M.MAV_FRAME_LOCAL_NED, M.MAV_CMD_NAV_WAYPOINT,
                                x=12.3456, y=-7.25, z=-6.5))
    items.insert(5, wp(param2=NAN, param3=NAN, param4=NAN))
    items.append(MissionItem(0, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
                             param1=NAN, param2=NAN, param3=NAN, param4=NAN, z=NAN))
    return [i.with_seq(n) for n, i in enumerate(items)]


def same(a, b, tol=1e-6):
    return (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=tol, abs=tol)


def assert_items_match(got, want, global_tol_e7=0, ignore_current=True):
    """Field by field: float32 rounding allowed; x/y of global items within tol [1e-7 deg]."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        ints = ("seq", "frame", "command", "autocontinue", "mission_type") + (
            () if ignore_current else ("current",))
        assert [getattr(g, f) for f in ints] == [getattr(w, f) for f in ints]
        for f in ("param1", "param2", "param3", "param4", "z"):
            assert same(getattr(g, f), getattr(w, f)), (g.seq, f, getattr(g, f), getattr(w, f))
        if w.is_global:
            assert abs(g.x - w.x) <= global_tol_e7 and abs(g.y - w.y) <= global_tol_e7, g.seq
        else:
            assert same(g.x, w.x, 1e-4) and same(g.y, w.y, 1e-4), (g.seq, g.x, w.x)


def uploaded(items=None):
    """A server holding `items` (default: a 3-waypoint mission), its GCS, the items."""
    server = make_server()
    gcs = Gcs(server)
    items = items or [wp(0), wp(1, 1e-4), wp(2, 2e-4)]
    ack, _ = gcs.upload(items)
    assert ack.type == M.MAV_MISSION_ACCEPTED
    server.pop_events()
    return server, gcs, items


# --- round trips ------------------------------------------------------------------------------

def test_upload_and_download_round_trip_with_mission_item_int():
    # GIVEN an empty vehicle and a mission of every supported kind
    server = make_server()
    gcs = Gcs(server)
    mission = mixed_mission()
    # WHEN the GCS uploads it with MISSION_ITEM_INT
    ack, kinds = gcs.upload(mission)
    # THEN every item was asked for with MISSION_REQUEST_INT, in order, and accepted
    assert ack.type == M.MAV_MISSION_ACCEPTED and ack.mission_type == 0
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert kinds == ["MISSION_REQUEST_INT"] * len(mission)
    # AND the stored mission is the uploaded one (exact 1e7 lat/lon, float32 params)
    assert_items_match(server.items, mission)
    (event,) = server.pop_events()
    assert isinstance(event, MissionReplaced) and event.version == 1 == server.version
    assert event.items == server.items
    # WHEN it is downloaded again with MISSION_REQUEST_INT
    down = gcs.download()
    # THEN the GCS gets exactly what is stored, seq 0 marked current
    assert_items_match(down, server.items)
    assert [i.current for i in down] == [1] + [0] * (len(mission) - 1)
    assert down[4].frame == M.MAV_FRAME_LOCAL_NED and down[4].x == pytest.approx(12.3456)


def test_upload_and_download_round_trip_with_legacy_mission_item():
    # GIVEN a GCS that only speaks the legacy float MISSION_ITEM
    server = make_server()
    gcs = Gcs(server)
    mission = mixed_mission()
    # WHEN it uploads: it answers the first MISSION_REQUEST_INT with a MISSION_ITEM
    ack, kinds = gcs.upload(mission, legacy=True)
    # THEN it is accepted, and after that first reply the vehicle asks in kind (PX4)
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert kinds == ["MISSION_REQUEST_INT"] + ["MISSION_REQUEST"] * (len(mission) - 1)
    # AND lat/lon are kept to float32 precision (~4e-6 deg at 47 deg)
    assert_items_match(server.items, mission, global_tol_e7=50)
    # WHEN downloaded with MISSION_REQUEST  THEN MISSION_ITEMs with the same values
    down = gcs.download(legacy=True)
    assert_items_match(down, server.items, global_tol_e7=50)


def test_int_upload_downloads_as_legacy_degrees():
    # GIVEN a mission uploaded with MISSION_ITEM_INT
    server, gcs, items = uploaded()
    # WHEN a legacy client asks for item 1 with MISSION_REQUEST
    (reply,) = gcs.send(gcs.mav.mission_request_encode(*VEHICLE_ID, 1))
    # THEN it gets a MISSION_ITEM in float degrees
    assert reply.get_type() == "MISSION_ITEM"
    assert reply.x == pytest.approx(HOME[0] + 1e-4, abs=5e-6)


def test_uploaded_current_flag_sets_the_current_item():
    items = [wp(0), wp(1, 1e-4, current=1), wp(2)]
    server, _, _ = uploaded(items)
    assert server.current_seq == 1


# --- refusals: the old mission stays ------------------------------------------------------------

BAD = [
    # (what, bad item at seq 1, legacy message?, expected result)
    ("NaN altitude", wp(1, alt=NAN), False, M.MAV_MISSION_INVALID_PARAM7),
    ("NaN hold time", wp(1, param1=NAN), False, M.MAV_MISSION_INVALID_PARAM1),
    ("NaN latitude (legacy)", MissionItem.from_degrees(
        1, M.MAV_CMD_NAV_WAYPOINT, NAN, HOME[1], 5.0, frame=REL_INT), True,
     M.MAV_MISSION_INVALID_PARAM5_X),
    ("unsupported command", MissionItem(1, REL_INT, M.MAV_CMD_NAV_LOITER_UNLIM, z=5.0), False,
     M.MAV_MISSION_UNSUPPORTED),
    ("unsupported frame", MissionItem(1, M.MAV_FRAME_BODY_FRD, M.MAV_CMD_NAV_WAYPOINT), False,
     M.MAV_MISSION_UNSUPPORTED_FRAME),
    ("latitude 91", MissionItem(1, REL_INT, M.MAV_CMD_NAV_WAYPOINT, x=910000000, y=0, z=5.0),
     False, M.MAV_MISSION_INVALID_PARAM5_X),
    ("zero radius", MissionItem.from_degrees(1, M.MAV_CMD_NAV_LOITER_TURNS, *HOME, 5.0,
                                             param1=2.0, param3=0.0), False,
     M.MAV_MISSION_INVALID_PARAM3),
    ("zero speed", MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=1,
                               param2=0.0), False, M.MAV_MISSION_INVALID_PARAM2),
]


@pytest.mark.parametrize("what, bad, legacy, expected", BAD, ids=[b[0] for b in BAD])
def test_a_bad_item_ends_the_upload_and_keeps_the_old_mission(what, bad, legacy, expected):
    # GIVEN a vehicle holding a good mission
    server, gcs, old = uploaded()
    # WHEN a new mission whose item 1 is bad is uploaded
    new = [wp(0, 5e-4), bad, wp(2, 6e-4)]
    ack, kinds = gcs.upload(new, legacy=legacy)
    # THEN the vehicle stops at item 1 with that item's MAV_MISSION_RESULT
    assert len(kinds) == 2
    assert ack.type == expected, M.enums["MAV_MISSION_RESULT"][ack.type].name
    # AND the old mission is intact, unchanged in version, and no change is reported
    assert server.items == tuple(old)
    assert server.version == 1 and server.pop_events() == []
    assert not server.upload_in_progress


def test_nan_in_unused_params_is_accepted_on_upload():
    # GIVEN QGC/MAVSDK-style items with NaN in every parameter they do not use
    mission = [
        MissionItem(0, REL_INT, M.MAV_CMD_NAV_TAKEOFF, param1=NAN, param2=NAN, param3=NAN,
                    param4=NAN, z=5.0),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=1, param2=2,
                    param3=NAN, param4=NAN, z=NAN),
        wp(2, param2=NAN, param3=NAN, param4=NAN),
        MissionItem.from_degrees(3, M.MAV_CMD_NAV_LOITER_TURNS, *HOME, 5.0, param1=1,
                                 param2=NAN, param3=-5.0, param4=NAN),
        MissionItem(4, REL_INT, M.MAV_CMD_NAV_LAND, param1=NAN, param2=NAN, param3=NAN,
                    param4=NAN, z=NAN),
    ]
    server = make_server()
    ack, _ = Gcs(server).upload(mission)
    # THEN accepted, NaN kept where it was sent
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert math.isnan(server.items[2].param4) and math.isnan(server.items[4].z)


# --- sequence errors ------------------------------------------------------------------------------

def test_an_item_ahead_of_sequence_is_dropped_and_the_expected_one_re_requested():
    # GIVEN an upload of 3 items, item 0 received
    server, gcs, old = uploaded()
    new = [wp(0, 1e-3), wp(1, 2e-3), wp(2, 3e-3)]
    gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 3))
    (req,) = gcs.send(gcs.item_msg(new[0]))
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 1)
    # WHEN item 2 arrives instead of item 1
    (req,) = gcs.send(gcs.item_msg(new[2]))
    # THEN item 1 is asked for again (no error: the spec makes it recoverable)
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 1)
    assert server.upload_in_progress and server.items == tuple(old)
    # AND the upload completes normally once the GCS follows
    gcs.send(gcs.item_msg(new[1]))
    (ack,) = gcs.send(gcs.item_msg(new[2]))
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert_items_match(server.items, new)


def test_a_duplicate_item_is_dropped_silently_and_the_timer_re_requests():
    # GIVEN an upload where item 0 was received and item 1 requested at t = 0
    server, gcs, _ = uploaded()
    gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 2))
    gcs.send(gcs.item_msg(wp(0)))
    # WHEN item 0 arrives again (the GCS answered a resent request twice)
    # THEN nothing is sent back (no storm of duplicate requests) ...
    assert gcs.send(gcs.item_msg(wp(0))) == []
    # ... and item 1 is re-requested when its timeout expires
    (req,) = gcs.tick(0.25)
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 1)


def test_items_persistently_out_of_sequence_end_with_invalid_sequence():
    # GIVEN a vehicle with a mission, and a broken GCS that always sends item 2 first
    server, gcs, old = uploaded()
    gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 3))
    # WHEN it keeps sending item 2 while item 0 is expected
    replies = [gcs.send(gcs.item_msg(wp(2))) for _ in range(6)]
    # THEN item 0 is re-requested 5 times (MAX_RETRIES), then the upload is abandoned
    assert [(r[0].get_type(), r[0].seq) for r in replies[:5]] == [("MISSION_REQUEST_INT", 0)] * 5
    assert replies[5][0].get_type() == "MISSION_ACK"
    assert replies[5][0].type == M.MAV_MISSION_INVALID_SEQUENCE
    assert server.items == tuple(old) and not server.upload_in_progress


# --- timeouts ------------------------------------------------------------------------------------

def test_timeout_re_requests_five_times_then_cancels_and_keeps_the_old_mission():
    # GIVEN a vehicle with a mission, and an upload of 2 items started at t = 0
    server, gcs, old = uploaded()
    (req,) = gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 2))
    assert req.seq == 0
    # WHEN the GCS goes silent
    # THEN nothing happens before the 0.25 s item timeout
    assert gcs.tick(0.2) == []
    # AND item 0 is requested again every 0.25 s, five times
    for k in range(1, 6):
        assert gcs.tick(0.25 * k - 0.01) == []
        (req,) = gcs.tick(0.25 * k)
        assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    # AND at the sixth timeout (1.5 s, the spec's default timeout) the upload is cancelled
    ack, text = gcs.tick(1.5)
    assert ack.get_type() == "MISSION_ACK" and ack.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert text.get_type() == "STATUSTEXT" and "abandoned" in text.text
    assert not server.upload_in_progress and gcs.tick(10.0) == []
    assert server.items == tuple(old) and server.version == 1
    # AND an item arriving late gets the same answer; a new upload then works
    (late,) = gcs.send(gcs.item_msg(wp(0)))
    assert late.type == M.MAV_MISSION_OPERATION_CANCELLED
    ack, _ = gcs.upload([wp(0), wp(1)])
    assert ack.type == M.MAV_MISSION_ACCEPTED


def test_lost_requests_are_resent_and_each_item_gets_its_own_retries():
    # GIVEN a lossy link: each request is lost four times before the GCS answers
    server = make_server()
    gcs = Gcs(server)
    mission = [wp(0), wp(1, 1e-4)]
    gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 2))
    t = 0.0
    for seq, item in enumerate(mission):
        for _ in range(4):
            t += 0.25
            (req,) = gcs.tick(t)
            assert req.seq == seq
        replies = gcs.send(item.to_mission_item_int(gcs.mav, *VEHICLE_ID))
    # THEN the upload still completes (the retry count restarts with every good item)
    assert replies[0].type == M.MAV_MISSION_ACCEPTED
    assert len(server.items) == 2


def test_a_lost_final_ack_is_repeated_when_the_gcs_resends_the_last_item():
    # GIVEN a finished upload
    server, gcs, items = uploaded()
    # WHEN the GCS, not having seen the ACK, sends its last item again
    (ack,) = gcs.send(gcs.item_msg(items[-1]))
    # THEN it gets ACCEPTED again and nothing changes
    assert ack.type == M.MAV_MISSION_ACCEPTED
    assert server.version == 1 and server.pop_events() == []


def test_an_item_with_no_upload_going_on_is_an_error():
    server, gcs, _ = uploaded()
    (ack,) = gcs.send(gcs.item_msg(wp(0)))
    assert ack.type == M.MAV_MISSION_ERROR


# --- clear, count 0, restart, other GCSs -------------------------------------------------------

def test_clear_all_empties_the_mission_and_acks():
    server, gcs, _ = uploaded()
    (ack,) = gcs.send(gcs.mav.mission_clear_all_encode(*VEHICLE_ID))
    assert ack.get_type() == "MISSION_ACK" and ack.type == M.MAV_MISSION_ACCEPTED
    assert server.items == () and server.version == 2
    assert server.pop_events() == [MissionReplaced((), 2, 0)]
    (count,) = gcs.send(gcs.mav.mission_request_list_encode(*VEHICLE_ID))
    assert count.count == 0


def test_an_upload_of_zero_items_clears():
    server, gcs, _ = uploaded()
    ack, kinds = gcs.upload([])
    assert ack.type == M.MAV_MISSION_ACCEPTED and kinds == []
    assert server.items == () and server.version == 2


def test_a_new_count_from_the_same_gcs_restarts_the_upload():
    # GIVEN an upload of 3 items with item 0 received
    server, gcs, _ = uploaded()
    gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 3))
    gcs.send(gcs.item_msg(wp(0, 9e-4)))
    # WHEN the same GCS starts again with 2 items  THEN item 0 is asked for again
    ack, kinds = gcs.upload([wp(0, 7e-4), wp(1, 8e-4)])
    assert ack.type == M.MAV_MISSION_ACCEPTED and len(kinds) == 2
    assert len(server.items) == 2 and server.version == 2


def test_a_second_gcs_is_denied_while_an_upload_is_going_on():
    # GIVEN GCS A uploading
    server, gcs_a, _ = uploaded()
    gcs_b = Gcs(server, system_id=254, component_id=191)
    gcs_a.send(gcs_a.mav.mission_count_encode(*VEHICLE_ID, 2))
    # WHEN GCS B starts an upload, or sends an item
    (ack_b,) = gcs_b.send(gcs_b.mav.mission_count_encode(*VEHICLE_ID, 1))
    (ack_b2,) = gcs_b.send(gcs_b.item_msg(wp(0)))
    # THEN B is told DENIED, and A's upload goes on to completion
    assert ack_b.type == ack_b2.type == M.MAV_MISSION_DENIED
    assert (ack_b.target_system, ack_b.target_component) == (254, 191)
    gcs_a.send(gcs_a.item_msg(wp(0, 3e-4)))
    (ack_a,) = gcs_a.send(gcs_a.item_msg(wp(1, 4e-4)))
    assert ack_a.type == M.MAV_MISSION_ACCEPTED and ack_a.target_system == 255


def test_the_gcs_can_cancel_an_upload():
    server, gcs, old = uploaded()
    gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 3))
    gcs.send(gcs.item_msg(wp(0)))
    assert gcs.send(gcs.mav.mission_ack_encode(
        *VEHICLE_ID, M.MAV_MISSION_OPERATION_CANCELLED)) == []
    assert not server.upload_in_progress and server.items == tuple(old)
    assert gcs.tick(5.0) == []


def test_a_gcs_ack_unsupported_swaps_the_request_message():
    # GIVEN a GCS that answers MISSION_REQUEST_INT with MISSION_ACK UNSUPPORTED (PX4 case)
    server = make_server()
    gcs = Gcs(server)
    (req,) = gcs.send(gcs.mav.mission_count_encode(*VEHICLE_ID, 1))
    assert req.get_type() == "MISSION_REQUEST_INT"
    # WHEN it says so  THEN the vehicle asks again with the legacy MISSION_REQUEST
    (req,) = gcs.send(gcs.mav.mission_ack_encode(*VEHICLE_ID, M.MAV_MISSION_UNSUPPORTED))
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST", 0)


def test_too_many_items_is_no_space():
    server = make_server()
    (ack,) = Gcs(server).send(Gcs(server).mav.mission_count_encode(*VEHICLE_ID, 5000))
    assert ack.type == M.MAV_MISSION_NO_SPACE and not server.upload_in_progress


# --- addressing ---------------------------------------------------------------------------

def test_messages_for_another_system_or_component_are_ignored():
    # GIVEN a vehicle (system 1, component 1) holding a mission
    server, gcs, old = uploaded()
    m = gcs.mav
    # WHEN messages addressed to system 2, or to component 50 of system 1, arrive
    for msg in (m.mission_count_encode(2, 1, 3), m.mission_clear_all_encode(2, 1),
                m.mission_request_list_encode(2, 0), m.mission_clear_all_encode(1, 50),
                m.mission_set_current_encode(2, 1, 1), m.mission_request_int_encode(1, 50, 0)):
        # THEN nothing is answered and nothing changes
        assert gcs.send(msg) == []
    assert server.items == tuple(old) and not server.upload_in_progress
    # AND broadcast (0) and the mission-planner component (190) are ours
    assert gcs.send(m.mission_request_list_encode(0, 0))[0].count == 3
    assert gcs.send(m.mission_request_list_encode(1, 190))[0].count == 3


def test_other_message_types_are_ignored():
    server = make_server()
    gcs = Gcs(server)
    assert gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0)) == []


# --- fence and rally (QGC asks for them) -------------------------------------------------------

def test_fence_and_rally_download_empty_and_refuse_uploads():
    server, gcs, old = uploaded()
    m = gcs.mav
    for mtype in (M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
        # WHEN QGC asks for the fence/rally list  THEN MISSION_COUNT 0 of that type
        (count,) = gcs.send(m.mission_request_list_encode(*VEHICLE_ID, mtype))
        assert (count.get_type(), count.count, count.mission_type) == ("MISSION_COUNT", 0, mtype)
        # WHEN it uploads points  THEN UNSUPPORTED, for that type
        (ack,) = gcs.send(m.mission_count_encode(*VEHICLE_ID, 4, mtype))
        assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED, mtype)
        # AND an empty upload or a clear is simply accepted
        (ack,) = gcs.send(m.mission_count_encode(*VEHICLE_ID, 0, mtype))
        assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, mtype)
        (ack,) = gcs.send(m.mission_clear_all_encode(*VEHICLE_ID, mtype))
        assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, mtype)
    # THEN the mission itself is untouched
    assert server.items == tuple(old) and server.version == 1


# --- current item, download details ----------------------------------------------------------

def test_set_current_answers_mission_current_and_reports_the_request():
    server, gcs, items = uploaded()
    # WHEN a GCS sets item 2 current
    (cur,) = gcs.send(gcs.mav.mission_set_current_encode(*VEHICLE_ID, 2))
    # THEN MISSION_CURRENT says so, the app is told, and a download marks it
    assert (cur.get_type(), cur.seq, cur.total) == ("MISSION_CURRENT", 2, 3)
    assert server.current_seq == 2 and server.pop_events() == [CurrentRequested(2)]
    assert [i.current for i in gcs.download()] == [0, 0, 1]
    # WHEN it asks for an item that does not exist  THEN a STATUSTEXT, nothing changes
    (text,) = gcs.send(gcs.mav.mission_set_current_encode(*VEHICLE_ID, 9))
    assert text.get_type() == "STATUSTEXT" and server.current_seq == 2
    assert server.pop_events() == []


def test_the_app_moves_the_current_item():
    server, _, _ = uploaded()
    (msg,) = server.set_current(1)
    assert msg.get_type() == "MISSION_CURRENT" and msg.seq == 1
    assert server.set_current(1) == []
    assert server.mission_current().total == 3
    assert make_server().mission_current().total == 65535     # no mission (spec)
    assert server.item_reached(1).seq == 1


def test_download_beyond_the_end_and_the_final_ack():
    server, gcs, _ = uploaded()
    (ack,) = gcs.send(gcs.mav.mission_request_int_encode(*VEHICLE_ID, 3))
    assert ack.get_type() == "MISSION_ACK" and ack.type == M.MAV_MISSION_INVALID_SEQUENCE
    gcs.send(gcs.mav.mission_request_list_encode(*VEHICLE_ID))
    assert server.download_in_progress
    gcs.send(gcs.mav.mission_ack_encode(*VEHICLE_ID, M.MAV_MISSION_ACCEPTED))
    assert not server.download_in_progress
