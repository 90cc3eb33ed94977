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
