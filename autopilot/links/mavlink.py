# mavlink.py - the one place that sets pymavlink up (MAVLink 2, common dialect)
"""pymavlink behind a small adapter.

pymavlink's ``mavutil`` picks its wire version from the MAVLINK20 environment variable
at import; it is set here, once, before anything imports mavutil. Everything that opens
a link or packs messages takes ``mavlink`` (the generated common dialect) and
``mavutil`` from here. The pure modules that only read MAV_* constants (the mission
items, protocol and executor) import the dialect module directly: it has no wire
version to choose.
"""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402  (must follow the environment set-up)
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

mavutil.set_dialect("common")

__all__ = ["mavlink", "mavutil", "encoder", "open_connection", "AUTOPILOT_COMPONENT_ID",
           "LOOPBACK_HOSTS"]

AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")


def encoder(system_id: int, component_id: int = AUTOPILOT_COMPONENT_ID) -> mavlink.MAVLink:
    """A MAVLink 2 packer/parser that writes to no file: ``msg.pack(enc)`` gives bytes."""
    enc = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    enc.robust_parsing = True
    return enc


def open_connection(url: str, system_id: int, component_id: int = AUTOPILOT_COMPONENT_ID):
    """A pymavlink connection from any connection string (udpout:, udpin:, tcp:, serial).

    A udpout link to this machine is bound to 127.0.0.1: pymavlink leaves it unbound, and
    the kernel then binds it to every interface on the first send, where anyone who can
    reach the machine could send it commands.
    """
    conn = mavutil.mavlink_connection(url, source_system=system_id,
                                      source_component=component_id, autoreconnect=True)
    if isinstance(conn, mavutil.mavudp) and not conn.udp_server \
            and conn.destination_addr[0] in LOOPBACK_HOSTS:
        conn.port.bind(("127.0.0.1", 0))
    return conn
