# gcs_link.py - the ground-station links: any pymavlink connection strings
"""Send telemetry to every ground-station link and collect what they send.

Each outgoing message is packed once (one sequence counter for the vehicle) and the
same bytes go to every link; a reply goes back only to the link its request came on.
A UDP input link is this process's alone (``open_connection``: no SO_REUSEADDR).
Messages are packed when queued (a message that cannot be packed raises in the
handler that made it) and ``flush()`` writes them as few datagrams as possible (up to
MAX_DATAGRAM_BYTES each), as PX4 does: on one machine every datagram wakes the
receiver, and in lockstep that costs more than the packing. They are written in the
order they were packed (runs for every link and runs of replies to one link), so
sequence numbers and signing timestamps rise in the order a ground station receives
them: written out of order, a reply packed before a STATUSTEXT would come after it with
the older timestamp, and a signing receiver refuses it as a replay. Undecodable input is
dropped and counted; on a UDP link each datagram is parsed alone (a frame never spans
datagrams), so a truncated frame at the end of one cannot eat the next.

MAVLink 2 signing (``enable_signing``; the key and the rules: ``links/signing.py``) is
pymavlink's: the shared encoder signs every outgoing packet (one link id, 0, and one
timestamp for all links: the same bytes go to each), and each link's parser checks what
comes in, with one table of stream timestamps (link id, system, component) for all
links, as PX4 shares its ``mavlink_signing_streams`` between instances: a packet
replayed on another link is as old there as on its own. What the parser refuses comes
out as BAD_DATA "Invalid signature" and is counted apart from malformed input:
``unsigned_refused``, ``bad_signatures`` (wrong key or altered), ``replayed`` (a
timestamp not newer than its stream's last one, or a new stream over a minute behind).

The onboard log (``log``, ``autopilot.onboard_log``): when set, every packet written to a
link and every one taken from it (BAD_DATA, refused input, is not a packet) is handed to
``log(link index, packets, sent)``; a udpin link that has heard no client yet writes
nothing, so nothing is logged as sent on it.
"""
from __future__ import annotations

import os
import select
from typing import Callable

from autopilot.links import signing
from autopilot.links.mavlink import encoder, mavlink, mavutil, open_connection

__all__ = ["GcsLinks", "default_gcs_urls", "MAX_DATAGRAM_BYTES", "SERIAL_TX_QUEUE_BYTES"]

#: Below the usual 1500-byte Ethernet MTU, so a real network never fragments them.
MAX_DATAGRAM_BYTES = 1400
#: A serial link's bytes waiting for the line, beyond what the kernel took: a write that
#: would pass this is dropped whole and counted (``tx_dropped``), as PX4 drops a message
#: its UART has no room for. pymavlink's serial write blocks until the line takes it all,
#: and a slow radio then held up the frame loop. 4096 bytes: 0.7 s at 57 600 baud.
SERIAL_TX_QUEUE_BYTES = 4096


def default_gcs_urls(instance: int) -> list[str]:
    """PX4 SITL's scheme: ground stations on 14550, SDKs and scripts on 14540 + N."""
    return ["udpout:127.0.0.1:14550", f"udpout:127.0.0.1:{14540 + instance}"]


class GcsLinks:
    """A set of ground-station connections sharing one encoder."""

    def __init__(self, urls: list[str], system_id: int, signing_key: bytes | None = None):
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
        self.tx_dropped = 0            # writes a serial line had no room for
        # serial links' bytes not yet taken by the line (written without blocking)
        self._tx = {link: bytearray() for link in self.links
                    if isinstance(link, mavutil.mavserial)}
        self.unsigned_refused = 0      # signing on: unsigned, and not allowed unsigned
        self.bad_signatures = 0        # signed, but not with our key (or altered)
        self.replayed = 0              # signed, but not newer than its stream's last
        # (link, packet) in the order packed; link None: for every link
        self._outbox: list[tuple[object, bytes]] = []
        # (link id, system, component) -> newest timestamp taken, for every link
        self._streams: dict[tuple[int, int, int], int] = {}
        self._failed_check: str | None = None   # why the last signature check failed
        # log(link index, packets, sent): the onboard log (None: off)
        self.log: Callable[[int, list[bytes], bool], None] | None = None
        for link in self.links:
            _guard_stream_timestamps(link.mav, self)
        if signing_key is not None:
            self.enable_signing(signing_key)

    def close(self) -> None:
        for link in self.links:
            link.close()

    # -- signing ---------------------------------------------------------------------
    @property
    def signing(self) -> bool:
        """Whether outgoing packets are signed and incoming ones must be."""
        return self.mav.signing.secret_key is not None

    def signing_timestamp(self) -> int:
        """The newest signing timestamp known: sent, taken in, or the wall clock's."""
        return max([signing.timestamp_now(), self.mav.signing.timestamp,
                    *(link.mav.signing.timestamp for link in self.links)])

    def enable_signing(self, key: bytes, initial_timestamp: int = 0) -> None:
        """Sign from the next packet on, and refuse what is not signed with `key`
        (except ``signing.ALLOWED_UNSIGNED``), on every link. The timestamp goes on from
        the largest of ours and `initial_timestamp` (SETUP_SIGNING's)."""
        if len(key) != signing.KEY_BYTES:
            raise ValueError(f"a signing key has {signing.KEY_BYTES} bytes, not {len(key)}")
        if not 0 <= initial_timestamp <= signing.MAX_TIMESTAMP:
            raise ValueError("a signing timestamp beyond 48 bits")
        timestamp = max(self.signing_timestamp(), int(initial_timestamp))
        key = bytes(key)
        for mav, sign in ((self.mav, True), *((link.mav, False) for link in self.links)):
            mav.signing.secret_key = key
            mav.signing.sign_outgoing = sign       # the links' own packers are unused
            mav.signing.link_id = 0
            mav.signing.timestamp = timestamp
            mav.signing.allow_unsigned_callback = signing.allow_unsigned
            mav.signing.stream_timestamps = self._streams

    def disable_signing(self) -> None:
        """Send unsigned and take everything again (the stream table is kept: a later
        key still refuses what was already taken)."""
        for mav in (self.mav, *(link.mav for link in self.links)):
            mav.signing.secret_key = None
            mav.signing.sign_outgoing = False
            mav.signing.allow_unsigned_callback = None

    def _sync_timestamps(self) -> None:
        """One timestamp for the vehicle: at least the wall clock's (an idle link must
        not fall a minute behind a ground station's clock: its new-stream check would
        refuse us; MAVProxy's signing module keeps up with its clock the same way) and
        at least the newest one taken in (the spec)."""
        timestamp = self.signing_timestamp()
        self.mav.signing.timestamp = timestamp
        for link in self.links:
            link.mav.signing.timestamp = timestamp

    def send(self, msg) -> None:
        """To every link (queued until ``flush``)."""
        self._outbox.append((None, msg.pack(self.mav)))

    def reply(self, link, msg) -> None:
        """To the link a request came from (queued until ``flush``)."""
        self._outbox.append((link, msg.pack(self.mav)))

    def flush(self) -> None:
        """Write what is queued, in the order it was packed, each run of packets for
        the same links in as few datagrams as fit."""
        outbox, self._outbox = self._outbox, []
        tx = self._tx
        start = 0
        for i in range(1, len(outbox) + 1):
            if i < len(outbox) and outbox[i][0] is outbox[start][0]:
                continue
            target = outbox[start][0]
            packets = [packet for _, packet in outbox[start:i]]
            links = self.links if target is None else (target,)
            for chunk, chunk_packets in _chunks(packets):
                for link in links:
                    if link in tx:
                        if not self._queue_serial(link, chunk):
                            continue      # dropped: not sent, so not logged as sent
                    else:
                        link.write(chunk)
                    if self.log is not None:
                        self._log_sent(link, chunk_packets)
            start = i
        for link in tx:
            self._drain_serial(link)
        if self.signing:
            self._sync_timestamps()   # for the packets packed from now on

    def _queue_serial(self, link, chunk: bytes) -> bool:
        """Queue `chunk` for the line; False when it was dropped for want of room."""
        pending = self._tx[link]
        if len(pending) + len(chunk) > SERIAL_TX_QUEUE_BYTES:
            self.tx_dropped += 1      # whole: a packet cut short would spoil the next
            return False
        pending += chunk
        return True

    def _drain_serial(self, link) -> None:
        """Write what the line takes now, without waiting (the rest stays queued)."""
        pending = self._tx[link]
        if not pending or link.portdead:
            return
        fd = link.port.fd
        if not select.select((), (fd,), (), 0.0)[1]:
            return
        try:
            written = os.write(fd, pending)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            link.portdead = True      # pymavlink's flag: it reopens the port on reads
            pending.clear()
            return
        del pending[:written]

    def _log_sent(self, link, packets: list[bytes]) -> None:
        if isinstance(link, mavutil.mavudp) and link.udp_server and not link.clients:
            return              # pymavlink's udpin writes nowhere before a client is heard
        self.log(self.links.index(link), packets, True)

    def discard_queued(self) -> None:
        """Drop what is queued and not yet written (``flush`` takes the queue before it
        writes, so a write that raises loses only its own turn's packets)."""
        self._outbox = []

    def poll(self):
        """Yield (link, message) for everything that has arrived, draining each link."""
        for index, link in enumerate(self.links):
            if _is_datagram_link(link):
                yield from self._poll_datagrams(index, link)
            else:
                yield from self._poll_stream(index, link)

    def _poll_stream(self, index: int, link):
        """A byte stream (serial, TCP): a frame may span reads, so the parser keeps a
        partial frame for the bytes still to come."""
        while True:
            msg = link.recv_msg()
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA":
                self._count_bad(msg)
                continue
            if self.log is not None:
                self.log(index, [msg.get_msgbuf()], False)
            yield link, msg

    def _poll_datagrams(self, index: int, link):
        """A datagram link (UDP): a MAVLink frame never spans datagrams, so each one is
        parsed alone and what is left of it when it ends (junk, a truncated frame) is
        dropped and counted once. pymavlink's ``mavudp.recv_msg`` reads the next
        datagram before it parses what the last one left, so a partial frame there
        would take the next datagram (the next command) as its tail. This is its
        recv_msg otherwise: ``pre_message``, ``auto_mavlink_version``, the parser's
        signing checks, and ``post_message`` for every message (BAD_DATA too)."""
        while True:
            # first what is left of the datagram being parsed (also when a consumer
            # left this generator between two of its messages)
            msg = link.mav.parse_char(b"")
            if msg is None:
                if link.mav.buf_len() > 0:
                    _reset_parser(link.mav)
                    self.malformed += 1
                data = link.recv()
                if not data:
                    return
                link.pre_message()
                if link.first_byte:
                    link.auto_mavlink_version(data)   # may replace link.mav
                msg = link.mav.parse_char(data)
                if msg is None:
                    continue        # a datagram shorter than one frame: counted above
            link.post_message(msg)
            if msg.get_type() == "BAD_DATA":
                self._count_bad(msg)
                continue
            if self.log is not None:
                self.log(index, [msg.get_msgbuf()], False)
            yield link, msg

    def _count_bad(self, msg) -> None:
        if msg.reason != "Invalid signature":     # pymavlink's MAVError for a refusal
            self.malformed += 1
        elif not _signed(msg.data):
            self.unsigned_refused += 1
        elif self._failed_check == "replayed":
            self.replayed += 1
        else:
            self.bad_signatures += 1
        self._failed_check = None


def _signed(packet) -> bool:
    """Whether a packet's header says it is signed (MAVLink 2, incompat flag 0x01)."""
    return len(packet) > 2 and packet[0] == mavlink.PROTOCOL_MARKER_V2 \
        and bool(packet[2] & mavlink.MAVLINK_IFLAG_SIGNED)


def _guard_stream_timestamps(mav, links: GcsLinks) -> None:
    """Wrap pymavlink's ``check_signature`` on `mav` (a link's parser) so that a packet
    whose signature does not check leaves its stream's timestamp as it was, and say why
    a check failed (``links._failed_check``).

    pymavlink 2.4.50 stores the packet's timestamp for its stream BEFORE it compares
    the signature (the fix of pymavlink issue #961, PR #1087, moved the update there),
    so one forged packet with the timestamp of a ground station's stream (link id,
    system and component are plain text) set far ahead would make every true packet of
    that stream "old" from then on: the ground station locked out. The C library's
    ``mavlink_signature_check`` (mavlink_helpers.h) compares the signature first and
    only then checks and updates the stream's timestamp."""
    check = mav.check_signature

    def check_signature(msgbuf, src_system, src_component):
        stream = (msgbuf[-13], src_system, src_component)
        streams = mav.signing.stream_timestamps
        before = streams.get(stream)
        ok = check(msgbuf, src_system, src_component)
        if not ok:
            sent = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
            if before is not None and sent <= before:
                links._failed_check = "replayed"       # refused before the signature
            elif before is None and sent + 6_000_000 < mav.signing.timestamp:
                links._failed_check = "replayed"       # a new stream over a minute old
            else:
                links._failed_check = "bad signature"
            if before is None:
                streams.pop(stream, None)
            else:
                streams[stream] = before
        return ok

    mav.check_signature = check_signature


def _chunks(packets: list[bytes]):
    """(concatenation, its packets): runs of whole packets, each at most
    MAX_DATAGRAM_BYTES (or one packet)."""
    chunk, run = b"", []
    for p in packets:
        if chunk and len(chunk) + len(p) > MAX_DATAGRAM_BYTES:
            yield chunk, run
            chunk, run = b"", []
        chunk += p
        run.append(p)
    if chunk:
        yield chunk, run


def _is_datagram_link(link) -> bool:
    """UDP (udpin, udpout, udpbcast) and multicast: each ``recv()`` is one datagram."""
    return isinstance(link, (mavutil.mavudp, mavutil.mavmcast))


def _reset_parser(mav) -> None:
    """Forget a partial frame (pymavlink has no public call for it)."""
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
