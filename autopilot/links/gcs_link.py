# gcs_link.py - the ground-station links: any pymavlink connection strings
"""Send telemetry to every ground-station link and collect what they send.

Each outgoing message is packed once (one sequence counter for the vehicle) and the
same bytes go to every link; a reply goes back only to the link its request came on.
Undecodable input is dropped and counted.
"""
from __future__ import annotations

from autopilot.links.mavlink import encoder, open_connection

__all__ = ["GcsLinks", "default_gcs_urls"]


def default_gcs_urls(instance: int) -> list[str]:
    """PX4 SITL's scheme: ground stations on 14550, SDKs and scripts on 14540 + N."""
    return ["udpout:127.0.0.1:14550", f"udpout:127.0.0.1:{14540 + instance}"]


class GcsLinks:
    """A set of ground-station connections sharing one encoder."""

    def __init__(self, urls: list[str], system_id: int):
        self.system_id = system_id
        self.mav = encoder(system_id)
        self.links = [open_connection(url, system_id) for url in urls]
        self.malformed = 0

    def close(self) -> None:
        for link in self.links:
            link.close()

    def send(self, msg) -> None:
        """To every link."""
        buf = msg.pack(self.mav)
        for link in self.links:
            link.write(buf)

    def reply(self, link, msg) -> None:
        """To the link a request came from."""
        link.write(msg.pack(self.mav))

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
