# mavlink.py - the autopilot's pymavlink set-up (MAVLink 2, common dialect, encoder, links)
"""The autopilot's pymavlink set-up: MAVLink 2, the common dialect, an encoder, a link.

Why it exists: pymavlink's ``mavutil`` chooses MAVLink 1 or 2 from the MAVLINK20
environment variable each time its ``set_dialect`` runs (at mavutil's import, and
again here). This module sets the variable and then ``set_dialect("common")``, so every
mavutil connection in the process speaks MAVLink 2 with the common dialect, whichever
was imported first (the setting is process-wide). It also holds what the autopilot's
links share: ``encoder`` (a file-less MAVLink 2 packer with robust parsing) and
``open_connection`` (a connection string, with a loopback udpout bound to 127.0.0.1, a
UDP input bound for this process alone, and ``serial:DEVICE:BAUD`` opened as pymavlink's
serial link), and the rule every link binds by: beyond this machine's loopback only with
``--allow-remote`` (``remote_links``; `LinkRefused` otherwise).

Who takes pymavlink from here: the ground-station link (``links/gcs_link.py``) and the
modules that name messages or constants (``app.py``, ``gcs_service.py``,
``commander.py``, ``telemetry.py``, ``offboard.py``, ``parameters/server.py``;
``links/sim_link.py`` for constants only: the simulator link's bytes are ``hilwire``'s),
and some tests. Who imports pymavlink itself: the mission modules (``mission/items.py``,
``protocol.py``, ``executor.py``: the v20 dialect, for MAV_* constants; they build
messages with the encoder they are handed); the simulator (``sitl/server.py``: the v20
dialect for constants, ``hilwire`` for the wire, never mavutil: sitl imports nothing
from ``autopilot.links``); the ground-station scripts (``gcs_scripts/``: they set
MAVLINK20 themselves and import mavutil, as a user's script does); and several tests.
Importing ``pymavlink.dialects.v20`` directly is safe: that module is MAVLink 2 whatever
the variable says; only mavutil depends on it.
"""
from __future__ import annotations

import errno
import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402  (must follow the environment set-up)
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from autopilot.instance_lock import (another_vehicle_hint, describe_pid,  # noqa: E402
                                     udp_port_holders)
from hilwire.hosts import is_loopback, resolve  # noqa: E402
from hilwire.serial_port import is_serial_url, parse_serial_url  # noqa: E402

mavutil.set_dialect("common")

__all__ = ["mavlink", "mavutil", "encoder", "open_connection", "PortInUse", "LinkRefused",
           "LinkUnavailable", "remote_links", "refuse_remote_gcs", "remote_warning",
           "serial_telemetry_warning",
           "AUTOPILOT_COMPONENT_ID", "LOOPBACK"]

AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
LOOPBACK = "127.0.0.1"      # where a link to this machine binds
#: pymavlink forms that never leave this machine (sockets in the file system)
_LOCAL_PREFIXES = ("uds:", "unix:")
#: ... and those that always may (they bind every interface or broadcast)
_REMOTE_PREFIXES = ("udpbcast:", "mcast:", "ws:", "wss:", "wsserver:")
_HOST_PREFIXES = ("udpin:", "udpout:", "udp:", "tcpin:", "tcp:")
#: Of a serial line's bytes per second, the share default telemetry may take before the
#: start warns (the rest: replies, parameter and mission transfers, STATUSTEXT)
TELEMETRY_LINE_SHARE = 0.8
#: Streams that send several messages a period (telemetry_publisher: CYC_P50, CYC_P99,
#: CYC_MAX, SAT_FRAC)
_PER_PERIOD = {"NAMED_VALUE_FLOAT": 4}


class LinkRefused(ValueError):
    """A link the command line asks for that this process will not open (exit 2)."""


class LinkUnavailable(OSError):
    """A link that cannot be opened: a serial port missing or taken, an address this
    machine does not have (exit 1)."""


def encoder(system_id: int, component_id: int = AUTOPILOT_COMPONENT_ID) -> mavlink.MAVLink:
    """A MAVLink 2 packer/parser that writes to no file: ``msg.pack(enc)`` gives bytes."""
    enc = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    enc.robust_parsing = True
    return enc


class PortInUse(OSError):
    """A UDP port this process would listen on is bound by another process."""

    def __init__(self, url: str, host: str, port: int, instance: int | None = None):
        self.url, self.host, self.port = url, host, port
        self.holders = [p for p in udp_port_holders(port) if p != os.getpid()]
        who = ", ".join(f"PID {p}{describe_pid(p)}" for p in self.holders) or \
            "another process (not one of this user's, or gone since)"
        hint = "stop it first, or give this link another port"
        if instance is not None:   # a vehicle's default ports follow its instance
            hint = another_vehicle_hint(instance) + ", and give each its own ports"
        super().__init__(errno.EADDRINUSE,
                         f"cannot bind udp {host}:{port} for {url}: it is in use by {who}; "
                         f"{hint}")


def _udp_server_address(url: str) -> tuple[str, int] | None:
    """(host, port) of a connection string that pymavlink opens as a UDP input (udpin:,
    udp:, a bare HOST:PORT), else None."""
    for prefix in ("udpout:", "udpbcast:", "tcp:", "tcpin:", "uds:", "unix:", "mcast:",
                   "ws:", "wss:", "wsserver:", "csv:"):
        if url.startswith(prefix):
            return None
    rest = url[6:] if url.startswith("udpin:") else url[4:] if url.startswith("udp:") else url
    host, sep, port = rest.rpartition(":")
    return (host, int(port)) if sep and host and port.isdigit() else None


def open_connection(url: str, system_id: int, component_id: int = AUTOPILOT_COMPONENT_ID,
                    instance: int | None = None):
    """A pymavlink connection from any connection string (udpout:, udpin:, tcp:, serial).

    A udpout link to this machine is bound to 127.0.0.1: pymavlink leaves it unbound, and
    the kernel then binds it to every interface on the first send, where anyone who can
    reach the machine could send it commands.

    ``serial:DEVICE:BAUD`` is opened as pymavlink's ``mavserial(DEVICE, baud=BAUD)``:
    pymavlink's own string for it is ``DEVICE,BAUD`` (or ``DEVICE`` at 115200), and it
    takes any string with a colon for UDP, so the ``serial:`` form (the simulator link's,
    and a ``/dev/serial/by-path/...`` name with colons) is given to it already split.
    LinkUnavailable when the port cannot be opened.

    A UDP input (udpin:, udp:) is bound here without SO_REUSEADDR, which pymavlink sets:
    with it a second process binds the same port silently and the kernel then gives every
    datagram to the newest socket, so a command meant for one process reaches another.
    Raises PortInUse (naming the holder; `instance` gives the --instance hint).
    """
    if is_serial_url(url):
        return _open_serial(url, system_id, component_id)
    server = _udp_server_address(url)
    if server is None:
        conn = mavutil.mavlink_connection(url, source_system=system_id,
                                          source_component=component_id, autoreconnect=True)
        if isinstance(conn, mavutil.mavudp) and not conn.udp_server \
                and is_loopback(conn.destination_addr[0]):
            conn.port.bind((LOOPBACK, 0))
        return conn
    # pymavlink's client form (input=False: no bind, no SO_REUSEADDR), bound here and
    # turned into its server form: udp_server is the flag its recv and write follow.
    conn = mavutil.mavlink_connection(f"udp:{server[0]}:{server[1]}", input=False,
                                      source_system=system_id,
                                      source_component=component_id, autoreconnect=True)
    try:
        conn.port.bind(server)
    except OSError as e:
        conn.close()
        if e.errno == errno.EADDRINUSE:
            raise PortInUse(url, *server, instance=instance) from None
        raise
    conn.udp_server = True
    return conn


def _open_serial(url: str, system_id: int, component_id: int):
    """pymavlink's serial link on serial:DEVICE:BAUD."""
    spec = parse_serial_url(url)
    try:
        return mavutil.mavserial(spec.device, baud=spec.baud, source_system=system_id,
                                 source_component=component_id, autoreconnect=True)
    except OSError as e:
        raise LinkUnavailable(e.errno or errno.EIO,
                              f"cannot open {url}: {e.strerror or e}") from None


def _link_host(url: str) -> str | None:
    """The host a connection string binds or sends to, None for a local device or
    socket file; '' for a form that reaches beyond this machine whatever its host."""
    if is_serial_url(url) or url.startswith(_LOCAL_PREFIXES):
        return None
    if url.startswith(_REMOTE_PREFIXES):
        return ""
    rest = next((url[len(p):] for p in _HOST_PREFIXES if url.startswith(p)), url)
    host, sep, port = rest.rpartition(":")
    if not (sep and host and port.isdigit()):
        return None          # a serial device (DEVICE or DEVICE,BAUD) or a log file
    return host


def remote_links(urls) -> list[str]:
    """The connection strings that bind or send beyond this machine's loopback: a host
    that is not 127.0.0.0/8 (an unbound udpout to it is bound to every interface by the
    kernel), broadcast, multicast, websockets. Names are resolved (ValueError if not)."""
    remote = []
    for url in urls:
        host = _link_host(url)
        if host is not None and (host == "" or not is_loopback(resolve(host))):
            remote.append(url)
    return remote


def refuse_remote_gcs(urls, allow_remote: bool) -> None:
    """LinkRefused for the first ground-station link beyond loopback (`remote_links`)
    unless `allow_remote`."""
    remote = remote_links(urls)
    if remote and not allow_remote:
        raise LinkRefused(f"--gcs {remote[0]} reaches beyond this machine (anyone who "
                          f"reaches it may send commands, unsigned without --signing-key): "
                          f"add --allow-remote to open it anyway")


def remote_warning(signing_on: bool) -> str:
    """What --allow-remote leaves open, said at start."""
    return ("warning: --allow-remote: links may be reached from other machines; the "
            "simulator link is never signed (whoever reaches it can send sensor frames), "
            "and the ground-station links are "
            + ("signed (--signing-key)" if signing_on else
               "unsigned: give --signing-key FILE to refuse unsigned commands"))


def serial_telemetry_warning(url: str) -> str | None:
    """For a serial ground-station link: a line saying its baud cannot carry the default
    telemetry (``telemetry.DEFAULT_RATES_HZ`` at 1x, packets at their full size, signed
    or not), else None. pymavlink's serial writes block while the line is full, so a
    stream beyond it would hold up the control loop."""
    from autopilot import telemetry   # (it imports this module)
    spec = parse_serial_url(url)
    sizes = {name: mavlink.mavlink_map[mid].unpacker.size + mavlink.HEADER_LEN_V2 + 2
             for mid, name in telemetry.STREAM_IDS.items()}
    sizes["HEARTBEAT"] = (mavlink.MAVLink_heartbeat_message.unpacker.size
                          + mavlink.HEADER_LEN_V2 + 2)
    rates = {**telemetry.DEFAULT_RATES_HZ, "HEARTBEAT": 1.0}
    need = sum(sizes[name] * rate * _PER_PERIOD.get(name, 1) for name, rate in rates.items())
    line = spec.baud / 10      # 8N1
    if need <= TELEMETRY_LINE_SHARE * line:
        return None
    return (f"--gcs {url}: the default telemetry is {need:.0f} bytes/s, "
            f"{need / line:.0%} of {spec.baud} baud ({line:.0f} bytes/s, 8N1): lower "
            f"stream rates with SET_MESSAGE_INTERVAL or use a faster line (at least "
            f"{need * 10 / TELEMETRY_LINE_SHARE:.0f} baud)")
