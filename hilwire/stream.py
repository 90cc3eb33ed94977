# stream.py - the HIL codec over a byte stream (a serial port): packets split over reads
"""A `Decoder` for a byte stream, where a packet may be split over reads and several come
in one read.

``StreamDecoder.feed(chunk)`` returns the packets the chunk completes, as
``Decoder.parse`` returns a datagram's, and keeps a partial packet (at most one, under
280 bytes) for the next read. It finds the packets' boundaries from their headers and
hands each run of whole packets to ``Decoder.parse`` (the datagram path, unchanged), so
checksums, refusals and counters are the datagram's. What differs is losing the framing:
a datagram drops the rest of itself, a stream cannot, so bytes where no packet starts
(line noise, a port opened in the middle of a packet) are skipped up to the next 0xFD
and counted once per run as ``malformed``. A packet refused by its checksum is skipped by
its length, as the MAVLink C library's parser does; if that length was the corrupted
byte, the next packet is lost with it and the framing found again after it.

    dec = StreamDecoder(accept=(HIL_SENSOR, HIL_GPS))
    for msg_id, fields in dec.feed(port.read(4096)):    # whole packets, in order
        ...
"""
from __future__ import annotations

from hilwire.codec import _MIN_FRAME, IFLAG_SIGNED, MAGIC, SIGNATURE_LEN, Decoder

__all__ = ["StreamDecoder"]

_MAGIC_BYTE = bytes((MAGIC,))


class StreamDecoder(Decoder):
    """A `Decoder` that also takes a byte stream in chunks (``feed``)."""

    __slots__ = ("_tail", "_in_noise")

    def __init__(self, accept=None):
        super().__init__(accept)
        self._tail = b""         # the start of a packet whose bytes have not all come yet
        self._in_noise = False   # the last chunk ended in bytes where no packet starts

    @property
    def pending_bytes(self) -> int:
        """Bytes kept for the next chunk: a packet not complete yet."""
        return len(self._tail)

    def feed(self, chunk: bytes | bytearray) -> list[tuple[int, tuple | None]]:
        """The packets `chunk` completes (with the bytes kept before it), in order, as
        (msg_id, fields); see `Decoder.parse`."""
        data = self._tail + chunk if self._tail else bytes(chunk)
        size = len(data)
        out = []
        whole = offset = 0      # data[whole:offset] is a run of whole packets
        continued = self._in_noise          # (a run of noise counts once, over chunks)
        self._in_noise = False
        while offset < size:
            if data[offset] != MAGIC:          # framing lost: find the next packet
                if whole < offset:
                    out += self.parse(data[whole:offset])
                if not (continued and offset == 0):
                    self.malformed += 1
                found = data.find(_MAGIC_BYTE, offset + 1)
                if found < 0:
                    self._in_noise = True
                    found = size
                whole = offset = found
                continue
            if size - offset < _MIN_FRAME:
                break
            end = offset + _MIN_FRAME + data[offset + 1] + (
                SIGNATURE_LEN if data[offset + 2] & IFLAG_SIGNED else 0)
            if end > size:
                break
            offset = end
        if whole < offset:
            out += self.parse(data[whole:offset])
        self._tail = data[offset:]
        return out
