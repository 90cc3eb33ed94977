# serial_port.py - the simulator link over a serial port (pyserial): serial:DEVICE:BAUD
"""A serial port for the simulator link, as PX4's HITL runs it over USB or a UART.

``serial:DEVICE:BAUD`` names the port (the last colon splits the baud off, so a
``/dev/serial/by-path/...`` name with colons in it works). `SerialPort` opens it with
pyserial: raw, 8N1, no flow control, this process's alone (``exclusive``: a second
simulator or autopilot on the same port is refused), reads never block (they return
what has arrived), a write waits at most WRITE_TIMEOUT_S for the line (a line that
takes nothing for that long, a peer gone, drops the write and counts it rather than
stopping the loop). pyserial is imported when a port is opened, not before.
"""
from __future__ import annotations

import select
import time
from dataclasses import dataclass

__all__ = ["SERIAL_PREFIX", "WRITE_TIMEOUT_S", "SerialSpec", "is_serial_url", "parse_serial_url",
           "SerialPort"]

SERIAL_PREFIX = "serial:"
READ_BYTES = 4096            # at most this much a read (a backlog is taken in a few)
WRITE_TIMEOUT_S = 1.0        # a write the line does not take within this is dropped


@dataclass(frozen=True)
class SerialSpec:
    """A serial port and its baud rate."""

    device: str
    baud: int

    def __str__(self) -> str:
        return f"{SERIAL_PREFIX}{self.device}:{self.baud}"


def is_serial_url(url: str) -> bool:
    return url.startswith(SERIAL_PREFIX)


def parse_serial_url(url: str) -> SerialSpec:
    """'serial:/dev/ttyUSB0:921600' -> SerialSpec('/dev/ttyUSB0', 921600); ValueError
    for anything else."""
    device, sep, baud = url[len(SERIAL_PREFIX):].rpartition(":")
    if not (is_serial_url(url) and sep and device and baud.isdigit() and int(baud) > 0):
        raise ValueError(f"a serial link must look like serial:DEVICE:BAUD "
                         f"(e.g. serial:/dev/ttyUSB0:921600), got {url!r}")
    return SerialSpec(device, int(baud))


class SerialPort:
    """An open serial port: ``wait`` for bytes, ``read`` what has arrived, ``write``.

    Raises OSError (pyserial's SerialException) when the port cannot be opened or set to
    the baud. A read that fails (the device unplugged, a pseudo-terminal's other end
    closed) marks the port failed (``failure`` says why): reads then return nothing and
    ``wait`` sleeps its timeout, so that a dead port never spins the caller's loop.
    """

    def __init__(self, spec: SerialSpec):
        import serial   # pyserial
        self.spec = spec
        self.port = serial.Serial(spec.device, spec.baud, timeout=0,
                                  write_timeout=WRITE_TIMEOUT_S, exclusive=True)
        self._fd = self.port.fileno()
        self._timeout_error = serial.SerialTimeoutException
        self.failure: str | None = None     # why the port failed (None: it works)
        self.writes_dropped = 0             # writes the line did not take in time

    def fileno(self) -> int:
        return self._fd

    def wait(self, timeout_s: float | None) -> bool:
        """Whether bytes arrived within `timeout_s` [s] (0: just look; None: until some
        do)."""
        if self.failure is not None:   # a sleep (None: 1 s): nothing will come
            time.sleep(1.0 if timeout_s is None else timeout_s)
            return False
        return bool(select.select([self._fd], [], [], timeout_s)[0])

    def read(self) -> bytes:
        """What has arrived (b"" when nothing has, or the port failed)."""
        if self.failure is not None:
            return b""
        try:
            return self.port.read(READ_BYTES)
        except OSError as e:
            self.failure = str(e)
            return b""

    def write(self, data: bytes) -> None:
        """Send `data` (nothing once the port failed)."""
        if self.failure is not None:
            return
        try:
            self.port.write(data)
        except self._timeout_error:
            self.writes_dropped += 1
        except OSError as e:
            self.failure = str(e)

    def close(self) -> None:
        self.port.close()
