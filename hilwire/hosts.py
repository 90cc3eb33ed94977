# hosts.py - which addresses stay on this machine: the rule both processes bind by
"""Loopback or not, for the rule both processes follow: a link binds only where it is
told to, and beyond this machine's loopback (127.0.0.0/8, ::1) only with
``--allow-remote``, since neither the simulator link nor an unsigned ground-station link
checks who sends to it. 0.0.0.0 (every interface) is not loopback.
"""
from __future__ import annotations

import ipaddress
import socket

__all__ = ["resolve", "is_loopback"]


def resolve(host: str) -> str:
    """The IPv4 address of `host` ('localhost' -> '127.0.0.1'); ValueError if none."""
    try:
        return socket.gethostbyname(host)
    except OSError as e:
        raise ValueError(f"cannot resolve {host!r}: {e.strerror or e}") from None


def is_loopback(address: str) -> bool:
    """Whether `address` (an IP address, not a name) is this machine's loopback."""
    try:
        return ipaddress.ip_address(address).is_loopback
    except ValueError:
        return False
