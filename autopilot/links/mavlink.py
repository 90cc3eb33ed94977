# mavlink.py - the autopilot's pymavlink set-up (MAVLink 2, common dialect, encoder, links)
"""The autopilot's pymavlink set-up: MAVLink 2, the common dialect, an encoder, a link.

Why it exists: pymavlink's ``mavutil`` chooses MAVLink 1 or 2 from the MAVLINK20
environment variable each time its ``set_dialect`` runs (at mavutil's import, and
again here). This module sets the variable and then ``set_dialect("common")``, so every
mavutil connection in the process speaks MAVLink 2 with the common dialect, whichever
was imported first (the setting is process-wide). It also holds what the autopilot's
links share: ``encoder`` (a file-less MAVLink 2 packer with robust parsing) and
``open_connection`` (a connection string, with a loopback udpout bound to 127.0.0.1).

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
