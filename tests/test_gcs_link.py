"""The autopilot's ground-station links: loopback binding, datagram packing, bad input."""
import socket
import time

from autopilot.links.gcs_link import MAX_DATAGRAM_BYTES, GcsLinks
from autopilot.links.mavlink import mavlink as M
from tests.stack import free_udp_port


def _listener():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def test_a_udpout_link_to_this_machine_listens_on_loopback_only():
    # GIVEN a link that sends to a ground station on this machine
    links = GcsLinks([f"udpout:127.0.0.1:{free_udp_port()}"], system_id=1)
    try:
        # THEN its socket is bound to 127.0.0.1 before anything is sent (unbound, the
        # kernel would bind it to every interface on the first send)
        assert links.links[0].port.getsockname()[0] == "127.0.0.1"
    finally:
        links.close()


def test_telemetry_is_packed_into_whole_packets_below_the_mtu_and_junk_is_counted():
    # GIVEN a ground station listening, and 100 queued HEARTBEATs (21 bytes each in v2)
    gcs = _listener()
    links = GcsLinks([f"udpout:127.0.0.1:{gcs.getsockname()[1]}"], system_id=7)
    try:
        msg = links.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0)
        for _ in range(100):
            links.send(msg)
        links.flush()
        # THEN they come in as few datagrams as fit under MAX_DATAGRAM_BYTES, each
        # holding whole MAVLink frames from system 7
        parser, got, sizes = M.MAVLink(None), [], []
        while len(got) < 100:
            data, peer = gcs.recvfrom(65536)
            sizes.append(len(data))
            got += parser.parse_buffer(data) or []
        assert len(sizes) == -(-100 * len(msg.pack(links.mav)) // MAX_DATAGRAM_BYTES)
        assert max(sizes) <= MAX_DATAGRAM_BYTES
        assert {m.get_srcSystem() for m in got} == {7} and parser.buf_len() == 0
        # AND WHEN the ground station sends junk and a truncated frame, then a command
        cmd = M.MAVLink(None, srcSystem=255).command_long_encode(
            7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        packed = cmd.pack(M.MAVLink(None, srcSystem=255))
        gcs.sendto(b"\x00junk\xff" * 3, peer)
        gcs.sendto(packed[:10], peer)
        gcs.sendto(packed, peer)
        received, deadline = [], time.monotonic() + 2.0
        while not received and time.monotonic() < deadline:
            received += [m for _, m in links.poll()]
            time.sleep(0.01)
        # THEN the command arrives whole, and the bad datagrams are counted, not parsed on
        assert [m.get_type() for m in received] == ["COMMAND_LONG"]
        assert links.malformed >= 2
    finally:
        links.close()
        gcs.close()


def _interval_request(msg_id: int) -> bytes:
    """A GCS's COMMAND_LONG GET_MESSAGE_INTERVAL to system 7, packed (45 bytes in v2)."""
    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)
    return M.MAVLink_command_long_message(
        7, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0).pack(gcs)


def _poll_until(links, want: int, timeout_s: float = 2.0) -> list:
    """What `links` yield until `want` messages came or `timeout_s` (wall clock; the
    datagrams are in the socket before the first poll, the window is only a bound)."""
    got, deadline = [], time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        got += [m for _, m in links.poll()]
        time.sleep(0.005)
    return got


def test_a_datagram_ending_in_a_partial_frame_does_not_eat_the_next_datagram():
    # GIVEN a link that a ground station has heard from
    gcs = _listener()
    links = GcsLinks([f"udpout:127.0.0.1:{gcs.getsockname()[1]}"], system_id=7)
    try:
        links.send(links.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                                              0, 0, 0))
        links.flush()
        _, peer = gcs.recvfrom(65536)
        first, second = _interval_request(30), _interval_request(31)
        good = _interval_request(32)
        # WHEN one datagram holds two whole requests and the first 20 bytes of another,
        # and the next datagram a well-formed request, both queued before one poll drains
        # the socket (the 25 bytes the partial frame lacks would come from the next one)
        gcs.sendto(first + second + first[:20], peer)
        gcs.sendto(good, peer)
        got = _poll_until(links, 3)
        # THEN all three requests come out whole, in order
        assert [(m.get_type(), m.param1) for m in got] == [
            ("COMMAND_LONG", 30.0), ("COMMAND_LONG", 31.0), ("COMMAND_LONG", 32.0)]
        # AND the partial frame is counted once, as malformed, and nothing else is
        assert (links.malformed, links.unsigned_refused, links.bad_signatures,
                links.replayed) == (1, 0, 0, 0)
        assert links.links[0].mav.buf_len() == 0
    finally:
        links.close()
        gcs.close()


def test_a_stream_link_keeps_a_frame_split_across_reads():
    # GIVEN a TCP link (a byte stream: a frame may arrive in pieces)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(2.0)
    links = GcsLinks([f"tcp:127.0.0.1:{server.getsockname()[1]}"], system_id=7)
    conn = None
    try:
        conn, _ = server.accept()
        packet = _interval_request(33)
        # WHEN the first 20 bytes of a request come and are read into the parser, and
        # then the rest
        conn.sendall(packet[:20])
        parser, early, deadline = links.links[0].mav, [], time.monotonic() + 2.0
        while parser.buf_len() < 20 and time.monotonic() < deadline:
            early += [m for _, m in links.poll()]
            time.sleep(0.005)
        assert parser.buf_len() == 20 and early == []
        conn.sendall(packet[20:])
        got = _poll_until(links, 1)
        # THEN the request comes out whole, and nothing is counted malformed
        assert [(m.get_type(), m.param1) for m in got] == [("COMMAND_LONG", 33.0)]
        assert links.malformed == 0
    finally:
        links.close()
        if conn is not None:
            conn.close()
        server.close()


def test_a_serial_line_nobody_reads_never_blocks_the_flush():
    # GIVEN a ground-station link on a serial line (a pseudo-terminal) whose far end reads
    # nothing: a radio out of range, a full line
    import os
    import threading
    far, near = os.openpty()
    try:
        links = GcsLinks([f"serial:{os.ttyname(near)}:57600"], 1)
        hb = links.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0,
                                        M.MAV_STATE_ACTIVE)
        # WHEN far more is sent than the line and its queue hold (5000 HEARTBEATs, 105 kB)
        logged = []                           # what the onboard log is told was sent
        links.log = lambda index, packets, sent: logged.extend(packets)
        done = threading.Event()

        def flood():
            for _ in range(5000):
                links.send(hb)
                links.flush()
            done.set()
        threading.Thread(target=flood, daemon=True).start()
        # THEN every flush returns (a blocking write would hang here for good) ...
        assert done.wait(60.0), "flush blocked on the full serial line"
        # ... what did not fit was dropped whole and counted, and the far end, reading
        # now, gets whole HEARTBEATs only, never a packet cut short
        assert links.tx_dropped > 0
        # AND a dropped one is not logged as sent: each HEARTBEAT is one or the other
        assert len(logged) + links.tx_dropped == 5000
        os.set_blocking(far, False)
        got = bytearray()
        while True:
            try:
                got += os.read(far, 65536)
            except BlockingIOError:
                break
        parser = M.MAVLink(None)
        messages = parser.parse_buffer(bytes(got)) or []
        assert messages and all(m.get_type() == "HEARTBEAT" for m in messages)
        assert len(got) == 21 * len(messages)
        links.close()
    finally:
        os.close(far)
