# onboard_log.py - the autopilot's own tlog of every link, rotated, capped, flushed each second
"""A telemetry log (tlog) of every packet the autopilot sends and receives, on every link.

The format is pymavlink's and MAVProxy's tlog: each record is the wall-clock time in
microseconds since the epoch (8 bytes, big-endian) and one whole MAVLink packet, as on the
wire (signature included), so ``mavlogdump.py`` and ``mavutil.mavlink_connection(path)``
read it. The direction is in the timestamp's two low bits, MAVProxy's convention (pymavlink
gives them as ``msg._link``, ``mavlogdump.py --link N`` filters on them): 0 received, 3 sent
by the autopilot (``RECEIVED``, ``SENT``); the time loses 3 us to them.

One file per link (``sim``, ``gcs0``, ``gcs1``, ... in --gcs order), together a *set*: the
simulator link's packets and the ground stations' carry the same system and component ids
(1, 1) from two encoders with their own sequence numbers, which one file would interleave
into nonsense loss counts; two ground stations may use the same ids; and two bits cannot
name more than three links. Names, mavlink-router's scheme plus the link:
``NNNNN-YYYY-MM-DD_HH-MM-SS-LINK.tlog`` (the set's sequence number, one more than the
highest in the folder, then its UTC start). The sequence number, not the date, orders the
sets: a companion computer without a real-time clock may boot in 1970.

Rotation and the cap: before a write would take a file past ``file_bytes``, every link
begins the next set; before each write the oldest sets (lowest number, any session's, never
the current one) are deleted until the folder's sets, with what is coming, fit
``max_bytes``.

A power cut loses at most the last second: the frame path only appends records to memory
(a datagram of the simulator link holds several packets: one record each, split off the
frame path in ``service``); once a second (``FLUSH_PERIOD_S``, wall clock) they go to a
writer thread, which writes them whole (a write cut short is truncated back to the last
whole record) and fsyncs every file, so that an fsync's wait (0.8 ms here, tens of ms on an
SD card) never holds up a frame. A writer that falls ``MAX_BACKLOG_BYTES`` behind (a stalled
card) makes the log drop, and count, what comes meanwhile: the flight never waits for it.
Input that is not a packet (junk, a checksum that does not check, a datagram's truncated
tail) is not logged: the links count it.
"""
from __future__ import annotations

import errno
import os
import queue
import re
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Sequence

from autopilot.links.mavlink import mavlink
from autopilot.parameters.store import fsync_folder
from hilwire import crc16

__all__ = ["LogConfig", "OnboardLog", "OnboardLogError", "Framer", "LogSet", "scan_sets",
           "sets_to_delete", "set_file_name", "RECEIVED", "SENT", "FLUSH_PERIOD_S"]

RECEIVED, SENT = 0, 3          # the timestamp's two low bits (pymavlink's msg._link)
FLUSH_PERIOD_S = 1.0           # wall clock: what a power cut may lose
MAX_BACKLOG_BYTES = 32_000_000  # written behind by this much (~6 min of flight): drop

_TIMESTAMP = struct.Struct(">Q")
_NAME = re.compile(r"(\d{5,})-(\d{4}-\d\d-\d\d_\d\d-\d\d-\d\d)-([A-Za-z0-9]+)\.tlog")
_HEADER_BYTES = 10             # 0xFD .. message id: the length and flags are in it
_V2_SIGNED = 0x01              # incompat flag: 13 signature bytes follow the checksum
_SIGNATURE_LEN = 13
_CRC_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in mavlink.mavlink_map.items()}
_OPEN_RETRIES = 10             # sequence numbers tried when another process took one


class OnboardLogError(OSError):
    """The log folder cannot be written (said at start, not at the first write)."""


@dataclass(frozen=True)
class LogConfig:
    """Where to log, and the limits: a new set before a file would pass `file_bytes`; the
    oldest sets deleted while the folder's pass `max_bytes` (at least one file's)."""
    folder: Path
    file_bytes: int
    max_bytes: int

    def __post_init__(self):
        if not 0 < self.file_bytes <= self.max_bytes:
            raise ValueError("the onboard log needs a file size above 0 and a folder cap of "
                             f"at least one file (got {self.file_bytes} and {self.max_bytes} "
                             "bytes)")


def set_file_name(sequence: int, start: datetime, link: str) -> str:
    """'00042-2025-01-31_12-00-00-sim.tlog'."""
    return f"{sequence:05d}-{start:%Y-%m-%d_%H-%M-%S}-{link}.tlog"


# --- framing: whole packets out of the simulator link's datagrams and stream chunks -----
class Framer:
    """Whole MAVLink 2 packets (the simulator link speaks nothing else: ``hilwire``) out
    of the bytes a link carried, each as on the wire.

    A datagram (``stream=False``) is split alone: a packet never spans datagrams, and
    where no packet starts the datagram's framing is lost (the rest is dropped, as
    ``hilwire.Decoder`` drops it). A stream's chunk (a serial read) may end mid-packet: the
    tail waits for the next chunk, and bytes where no packet starts, or a start whose
    packet does not check (a 0xFD in line noise), are stepped over a byte at a time up to
    the next 0xFD, as pymavlink's robust parser resynchronises; there a message the
    common dialect does not know cannot be checked, so it is taken for a false start too
    (in noise, its length would swallow the true packets after it). ``dropped`` counts
    the bytes not logged. ``check=False`` trusts the checksums (for what the autopilot's
    own encoder framed). (``hilwire.stream.StreamDecoder`` finds the same boundaries but
    hands out decoded fields, not the packets' bytes.)
    """

    __slots__ = ("stream", "check", "dropped", "_tail")

    def __init__(self, stream: bool = False, check: bool = True):
        self.stream = stream
        self.check = check
        self.dropped = 0
        self._tail = b""

    def split(self, data: bytes) -> list[bytes]:
        """The whole packets `data` completes (with a stream's kept tail), in order."""
        buf = self._tail + data if self._tail else bytes(data)
        stream, check, extras, crc = self.stream, self.check, _CRC_EXTRA, crc16
        out = []
        i, n = 0, len(buf)
        while i < n:
            if buf[i] != 0xFD:                   # no MAVLink 2 packet starts here
                if not stream:
                    break
                found = buf.find(0xFD, i + 1)
                self.dropped += (n if found < 0 else found) - i
                i = n if found < 0 else found
                continue
            if n - i < _HEADER_BYTES:
                break                        # cut short: a stream's tail, a datagram's end
            length = buf[i + 1]
            end = i + 12 + length + (_SIGNATURE_LEN if buf[i + 2] & _V2_SIGNED else 0)
            if end > n:
                break
            if check:    # the checksum, with the message's crc_extra, over length .. payload
                extra = extras.get(buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16)
                crc_at = i + 10 + length
                good = (crc(extra, crc(buf[i + 1:crc_at], 0xFFFF))
                        == buf[crc_at] | buf[crc_at + 1] << 8) if extra else not stream
            else:
                good = True
            if good:
                out.append(buf[i:end])
                i = end
            elif stream:
                self.dropped += 1
                i += 1                       # a false start: look again from the next byte
            else:
                self.dropped += end - i
                i = end                      # a datagram's framing holds: skip the packet
        if stream:
            self._tail = buf[i:]
        else:
            self.dropped += n - i
        return out


# --- the folder: sets, their order, what the cap deletes (pure but for scan_sets) ---------
@dataclass
class LogSet:
    """One set's files and their total size [bytes]."""
    sequence: int
    paths: list[Path] = field(default_factory=list)
    size: int = 0


def scan_sets(folder: Path) -> dict[int, LogSet]:
    """The sets in `folder` by sequence number (only files named as this log names them:
    nothing else there is ever deleted)."""
    sets: dict[int, LogSet] = {}
    with os.scandir(folder) as entries:
        for entry in entries:
            match = _NAME.fullmatch(entry.name)
            try:
                if match is None or not entry.is_file(follow_symlinks=False):
                    continue
                size = entry.stat(follow_symlinks=False).st_size
            except FileNotFoundError:
                continue            # deleted meanwhile (a cap, of a log sharing the folder)
            one = sets.setdefault(int(match[1]), LogSet(int(match[1])))
            one.paths.append(Path(entry.path))
            one.size += size
    return sets


def sets_to_delete(sizes: dict[int, int], max_bytes: int, current: int) -> list[int]:
    """The oldest sets (lowest sequence first, never `current`) whose deletion brings the
    total of `sizes` (sequence -> bytes) to `max_bytes` or below."""
    total = sum(sizes.values())
    doomed = []
    for sequence in sorted(sizes):
        if total <= max_bytes:
            break
        if sequence != current:
            doomed.append(sequence)
            total -= sizes[sequence]
    return doomed


# --- the writer thread ------------------------------------------------------------------
class _Writer:
    """Owns the files: opens the sets, writes and fsyncs each batch, rotates, deletes.
    The first set is opened by the constructor (the caller's thread): a folder that
    cannot be written raises there."""

    def __init__(self, folder: Path, links: Sequence[str], file_bytes: int, max_bytes: int):
        self.folder, self.links = folder, list(links)
        self.file_bytes, self.max_bytes = file_bytes, max_bytes
        self.sets = scan_sets(folder)              # closed sets (and other sessions')
        # the current set: its number, start, files and their sizes
        self.sequence, self.start, self.fds = self._create_set(max(self.sets, default=-1) + 1)
        self.sizes = [0] * len(self.fds)
        self.written = 0            # bytes written
        self.settled = 0            # bytes taken from the queue: written or failed
        self.errors = 0             # writes, fsyncs, rotations or deletions that failed
        self.deleted = 0            # sets deleted for the cap
        self.last_error = ""
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._enforce_cap()
        self._thread = threading.Thread(target=self._run, name="onboard-log", daemon=True)
        self._thread.start()

    def put(self, batch: list[bytearray] | None) -> None:
        """A batch (one buffer per link, in link order) to write; None: stop."""
        self._queue.put(batch)

    def join(self, timeout_s: float) -> bool:
        self.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        while (batch := self._queue.get()) is not None:
            self._write(batch)
        self._close_set()

    def _create_set(self, sequence: int) -> tuple[int, datetime, list[int]]:
        """Create a set's files (O_EXCL: never another process's; a number taken moves
        to the next) and make their names durable (fsync of the folder, as mavlink-router
        does): (sequence, start, file descriptors)."""
        start = datetime.now(timezone.utc)
        for _ in range(_OPEN_RETRIES):
            fds: list[int] = []
            try:
                for link in self.links:
                    path = self.folder / set_file_name(sequence, start, link)
                    fds.append(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL
                                       | os.O_CLOEXEC, 0o644))
            except OSError as e:
                for fd in fds:
                    os.close(fd)
                if e.errno != errno.EEXIST:
                    raise
                sequence += 1
                continue
            fsync_folder(self.folder)
            return sequence, start, fds
        raise FileExistsError(errno.EEXIST, f"no free sequence number up to {sequence}")

    def _close_set(self) -> None:
        for fd in self.fds:
            os.close(fd)          # every write was fsynced
        self.sets[self.sequence] = LogSet(
            self.sequence, [self.folder / set_file_name(self.sequence, self.start, link)
                            for link in self.links], sum(self.sizes))
        self.fds = []

    def _rotate(self) -> None:
        """The next set; if it cannot be created, the current one goes on (and the next
        batch tries again)."""
        try:
            created = self._create_set(self.sequence + 1)
        except OSError as e:
            self._failed("cannot begin the next set", e)
            return
        self._close_set()
        self.sequence, self.start, self.fds = created
        self.sizes = [0] * len(self.fds)

    def _write(self, batch: list[bytearray]) -> None:
        if any(data and size and size + len(data) > self.file_bytes
               for data, size in zip(batch, self.sizes)):
            self._rotate()
        self._enforce_cap(sum(map(len, batch)))   # first: the folder never passes the cap
        for index, data in enumerate(batch):
            if data:
                self._write_whole(index, data)
                self.settled += len(data)

    def _write_whole(self, index: int, data: bytearray) -> None:
        """All of `data`, then fsync; on an error the file is cut back to what it held,
        so that it always ends on a whole record."""
        fd, before = self.fds[index], self.sizes[index]
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        except OSError as e:
            self._failed(f"cannot write {self.links[index]}'s log", e)
            try:
                os.ftruncate(fd, before)
                os.lseek(fd, before, os.SEEK_SET)
            except OSError:
                pass
            return
        self.sizes[index] = before + len(data)
        self.written += len(data)

    def _enforce_cap(self, coming: int = 0) -> None:
        """Delete the oldest sets until the folder's, with `coming` more bytes, fit."""
        sizes = {s: one.size for s, one in self.sets.items()}
        sizes[self.sequence] = sum(self.sizes) + coming
        for sequence in sets_to_delete(sizes, self.max_bytes, self.sequence):
            for path in self.sets.pop(sequence).paths:
                try:
                    path.unlink(missing_ok=True)
                except OSError as e:
                    self._failed(f"cannot delete {path.name}", e)
            self.deleted += 1

    def _failed(self, what: str, e: OSError) -> None:
        """Count it and say it (the first time, and then every 100th: a full card fails
        every second)."""
        self.errors += 1
        self.last_error = f"{what}: {e.strerror or e}"
        if self.errors % 100 == 1:
            print(f"autopilot: onboard log: {self.last_error} ({self.errors} errors)",
                  file=sys.stderr)


# --- the log ----------------------------------------------------------------------------
class OnboardLog:
    """The log of the links named `links` (in the order their indices give).

    ``record(index, packets, sent)`` takes whole packets (the ground-station links hand
    over what pymavlink framed); ``tap(index)`` gives the callable for a link that hands
    over raw bytes, ``tap(data, outgoing)`` (the simulator link: datagrams, or a serial
    link's chunks when `index` is in `streams`). Call ``service(now)`` from the loop, off
    the frame path; ``close()`` at exit. Raises OnboardLogError when the folder cannot be
    created or written.
    """

    def __init__(self, config: LogConfig, links: Sequence[str], streams: Sequence[int] = ()):
        self.folder = Path(config.folder)
        self.links = list(links)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._writer = _Writer(self.folder, self.links, config.file_bytes,
                                   config.max_bytes)
        except OSError as e:
            raise OnboardLogError(e.errno, f"cannot write the onboard log in {self.folder}: "
                                           f"{e.strerror or e}") from None
        self._buffers = [bytearray() for _ in self.links]
        self._raw: list[tuple[int, int, bytes, bool]] = []   # taps' (index, ns, data, sent)
        self._framers = {(index, sent): Framer(stream=index in streams, check=not sent)
                         for index in range(len(self.links)) for sent in (False, True)}
        self._next_flush = -1.0
        self.records = 0
        self.queued = 0                  # bytes handed to the writer
        self.dropped = 0                 # bytes dropped: the writer too far behind
        self.first = self._writer.sequence

    def describe(self) -> str:
        """Where it logs, for the start line."""
        names = set_file_name(self._writer.sequence, self._writer.start,
                              "{" + ",".join(self.links) + "}")
        return (f"{self.folder / names} "
                f"(new set at {self._writer.file_bytes / 1e6:g} MB a file, the folder's "
                f"sets kept under {self._writer.max_bytes / 1e6:g} MB)")

    def record(self, index: int, packets: Sequence[bytes], sent: bool) -> None:
        """Whole packets of link `index`, sent or received now (one time for them all)."""
        stamp = _TIMESTAMP.pack(time.time_ns() // 1000 & ~3 | (SENT if sent else RECEIVED))
        buf = self._buffers[index]
        buf += stamp
        buf += stamp.join(packets)
        self.records += len(packets)

    def tap(self, index: int) -> Callable[[bytes, bool], None]:
        """A raw-bytes tap for link `index`: it only notes the bytes and the time (it runs
        on the frame path); ``service`` splits them into records."""
        note, clock = self._raw.append, time.time_ns

        def tap(data: bytes, outgoing: bool) -> None:
            note((index, clock(), data, outgoing))
        return tap

    def service(self, now: float) -> None:
        """The taps' bytes into records; and once every FLUSH_PERIOD_S (`now`: the
        monotonic clock) the records to the writer."""
        if self._raw:
            self._drain()
        if now >= self._next_flush:
            self._next_flush = now + FLUSH_PERIOD_S
            self._flush()

    def _drain(self) -> None:
        raw = self._raw          # the taps hold its append: emptied, never replaced
        pack, framers, buffers = _TIMESTAMP.pack, self._framers, self._buffers
        for index, t_ns, data, sent in raw:
            packets = framers[index, sent].split(data)
            if packets:
                stamp = pack(t_ns // 1000 & ~3 | (SENT if sent else RECEIVED))
                buf = buffers[index]
                buf += stamp
                buf += stamp.join(packets)
                self.records += len(packets)
        raw.clear()

    def _flush(self) -> None:
        batch = self._buffers
        size = sum(map(len, batch))
        if not size:
            return
        self._buffers = [bytearray() for _ in self.links]
        if self.queued - self._writer.settled > MAX_BACKLOG_BYTES:
            self.dropped += size
            return
        self.queued += size
        self._writer.put(batch)

    @property
    def unframed(self) -> int:
        """Bytes the taps handed over that were no packet (not logged)."""
        return sum(f.dropped for f in self._framers.values())

    def close(self, timeout_s: float = 10.0) -> str:
        """Write what is left, stop the writer; a summary line for the exit."""
        if self._raw:
            self._drain()
        self._flush()
        finished = self._writer.join(timeout_s)
        w = self._writer
        return (f"onboard log {self.folder}: sets {self.first:05d}..{w.sequence:05d}, "
                f"{self.records} records, {w.written} bytes written, {self.dropped} "
                f"dropped, {self.unframed} unframed, sets deleted {w.deleted}, write "
                f"errors {w.errors}" + (f" (last: {w.last_error})" if w.errors else "")
                + ("" if finished else f"; the writer still busy after {timeout_s:g} s"))
