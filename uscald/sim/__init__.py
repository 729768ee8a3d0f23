"""The emulated cell. This package's own module holds what the daemon needs of it without
the emulators (their endpoints, a free bus port): the embedded cell is built in a child
process (uscald.service.embedded), and the emulators' physics (scipy) stay there."""

from __future__ import annotations

import socket
from dataclasses import dataclass
from typing import Any

# python-can's udp_multicast between processes on one machine: its IPv4 group, and the
# port that keeps one emulated cell's bus apart from another's.
UDP_MULTICAST_GROUP = "239.74.163.2"
UDP_MULTICAST_PORT = 43113


@dataclass
class Endpoints:
    host: str
    motion_port: int
    state_port: int
    pulser_url: str
    can_interface: str
    can_channel: str
    can_port: int | None = None  # udp_multicast only
    can_node: int = 1  # the digitizer's node (DIGITIZER.md): the client must be told it

    def as_dict(self) -> dict[str, Any]:
        dig: dict[str, Any] = {"interface": self.can_interface, "channel": self.can_channel,
                               "node": self.can_node}
        if self.can_port is not None:
            dig["port"] = self.can_port
        return {
            "controller": {"host": self.host, "motion_port": self.motion_port,
                           "state_port": self.state_port},
            "pulser": {"url": self.pulser_url},
            "digitizer": dig,
        }


def free_udp_port() -> int:
    """A UDP port nothing on this machine has bound right now: an emulated cell's
    udp_multicast bus apart from any other cell's (the embedded cell's, `uscald sim`'s
    unless told one): two cells on one group and port take each other's frames."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        return int(s.getsockname()[1])
