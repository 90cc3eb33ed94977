# mavlink.py - the autopilot's pymavlink set-up (MAVLink 2, common dialect, encoder, links)
"""The autopilot's pymavlink set-up: MAVLink 2, the common dialect, an encoder, a link.

Why it exists: pymavlink's ``mavutil`` chooses MAVLink 1 or 2 from the MAVLINK20
environment variable each time its ``set_dialect`` runs (at mavutil's import, and
again here). This module sets the variable and then ``set_dialect("common")``, so every
mavutil connection in the process speaks MAVLink 2 with the common dialect, whichever
was imported first (the setting is process-wide). It also holds what the autopilot's
links share: ``encoder`` (a file-less MAVLink 2 packer with robust parsing) and
``open_connection`` (a connection string, with a loopback udpout bound to 127.0.0.1 and
a UDP input bound for this process alone).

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

mavutil.set_dialect("common")

__all__ = ["mavlink", "mavutil", "encoder", "open_connection", "PortInUse",
           "AUTOPILOT_COMPONENT_ID", "LOOPBACK_HOSTS"]

AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")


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

    A UDP input (udpin:, udp:) is bound here without SO_REUSEADDR, which pymavlink sets:
    with it a second process binds the same port silently and the kernel then gives every
    datagram to the newest socket, so a command meant for one process reaches another.
    Raises PortInUse (naming the holder; `instance` gives the --instance hint).
    """
    server = _udp_server_address(url)
    if server is None:
        conn = mavutil.mavlink_connection(url, source_system=system_id,
                                          source_component=component_id, autoreconnect=True)
        if isinstance(conn, mavutil.mavudp) and not conn.udp_server \
                and conn.destination_addr[0] in LOOPBACK_HOSTS:
            conn.port.bind(("127.0.0.1", 0))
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
