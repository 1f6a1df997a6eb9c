"""The Tello's UDP link as both ends use it: the edge (client) and the simulator's emulator (drone).

The SDK fixes three ports (``../shared/docs/facts-tello.md``): commands and their replies on 8889
(the drone's side), state datagrams to the client's 8890, H.264 video to the client's 11111. The
edge and the emulator default to them; a rig that runs both on one machine (tests, benchmarks,
``gcs eval-sitl``) takes three free ones instead and passes the same three flags to each.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

#: The drone's address on its own Wi-Fi.
TELLO_IP = "192.168.10.1"
#: SDK commands and replies (the drone listens here).
TELLO_CMD_PORT = 8889
#: State datagrams (the client listens here).
TELLO_STATE_PORT = 8890
#: H.264 video (the client listens here).
TELLO_VIDEO_PORT = 11111


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class TelloPorts:
    """The three UDP ports of one Tello link."""

    cmd: int = TELLO_CMD_PORT
    state: int = TELLO_STATE_PORT
    video: int = TELLO_VIDEO_PORT

    @classmethod
    def free(cls) -> TelloPorts:
        """Three ports free on loopback now (a local rig; another process may still take one)."""
        return cls(_free_udp_port(), _free_udp_port(), _free_udp_port())

    def flags(self, cmd: int | None = None) -> list[str]:
        """``--tello-cmd-port ... --tello-state-port ... --tello-video-port ...``, the flags both
        ``python -m edge`` and ``python -m sim --tello`` take; ``cmd`` replaces the command port
        (an edge talking to the emulator through a UDP proxy)."""
        return [
            "--tello-cmd-port",
            str(self.cmd if cmd is None else cmd),
            "--tello-state-port",
            str(self.state),
            "--tello-video-port",
            str(self.video),
        ]
