# gcs_link.py - the ground-station links: any pymavlink connection strings
"""Send telemetry to every ground-station link and collect what they send.

Each outgoing message is packed once (one sequence counter for the vehicle) and the
same bytes go to every link; a reply goes back only to the link its request came on.
A UDP input link is this process's alone (``open_connection``: no SO_REUSEADDR).
Messages are queued and ``flush()`` writes them as few datagrams as possible (up to
MAX_DATAGRAM_BYTES each), as PX4 does: on one machine every datagram wakes the
receiver, and in lockstep that costs more than the packing. Undecodable input is
dropped and counted.
"""
from __future__ import annotations

from autopilot.links.mavlink import encoder, mavlink, mavutil, open_connection

__all__ = ["GcsLinks", "default_gcs_urls", "MAX_DATAGRAM_BYTES"]

#: Below the usual 1500-byte Ethernet MTU, so a real network never fragments them.
MAX_DATAGRAM_BYTES = 1400


def default_gcs_urls(instance: int) -> list[str]:
    """PX4 SITL's scheme: ground stations on 14550, SDKs and scripts on 14540 + N."""
    return ["udpout:127.0.0.1:14550", f"udpout:127.0.0.1:{14540 + instance}"]


class GcsLinks:
    """A set of ground-station connections sharing one encoder."""

    def __init__(self, urls: list[str], system_id: int):
        self.system_id = system_id
        self.mav = encoder(system_id)
        self.links = []
        try:
            for url in urls:   # a UDP input taken by another process raises PortInUse
                self.links.append(open_connection(url, system_id, instance=system_id - 1))
        except BaseException:
            self.close()
            raise
        self.malformed = 0
        self._queue: list[bytes] = []          # for every link
        self._replies: dict[object, list[bytes]] = {}

    def close(self) -> None:
        for link in self.links:
            link.close()

    def send(self, msg) -> None:
        """To every link (queued until ``flush``)."""
        self._queue.append(msg.pack(self.mav))

    def reply(self, link, msg) -> None:
        """To the link a request came from (queued until ``flush``)."""
        self._replies.setdefault(link, []).append(msg.pack(self.mav))

    def flush(self) -> None:
        """Write what is queued, packed into as few datagrams as fit."""
        if self._queue:
            for chunk in _chunks(self._queue):
                for link in self.links:
                    link.write(chunk)
            self._queue = []
        if self._replies:
            for link, packets in self._replies.items():
                for chunk in _chunks(packets):
                    link.write(chunk)
            self._replies = {}

    def poll(self):
        """Yield (link, message) for everything that has arrived, draining each link."""
        for link in self.links:
            while True:
                msg = link.recv_msg()
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    self.malformed += 1
                    continue
                yield link, msg
            if _is_datagram_link(link) and link.mav.buf_len() > 0:
                # A datagram ended inside a MAVLink frame: junk or a truncated packet.
                # A frame never spans datagrams, so drop the rest rather than let the
                # parser eat the next datagrams (the next commands) as its tail.
                _reset_parser(link.mav)
                self.malformed += 1


def _chunks(packets: list[bytes]):
    """Concatenations of whole packets, each at most MAX_DATAGRAM_BYTES (or one packet)."""
    chunk = b""
    for p in packets:
        if chunk and len(chunk) + len(p) > MAX_DATAGRAM_BYTES:
            yield chunk
            chunk = b""
        chunk += p
    if chunk:
        yield chunk


def _is_datagram_link(link) -> bool:
    return isinstance(link, mavutil.mavudp)


def _reset_parser(mav) -> None:
    """Forget a partial frame (pymavlink has no public call for it)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
