"""Process-level fixtures: a Zenoh router made of a Python session, UDP ports, and helpers that
watch a vehicle from a real Zenoh session."""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
import zenoh

from shared.camera import decode_jpeg
from shared.keys import Keyspace
from shared.messages import CameraHeader, decode
from shared.transport import ZenohOptions, attachment_json, open_session
from tests.conftest import free_port


def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


@dataclass
class Router:
    session: zenoh.Session
    endpoint: str

    def flags(self) -> list[str]:
        """A child's flags: peer mode, scouting off, connect to this router."""
        return ["--no-multicast", "--connect", self.endpoint]


@pytest.fixture
def router() -> Iterator[Router]:
    """A Zenoh router (a Python session in router mode, as zenohd would be) on a free port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(ZenohOptions(mode="router", listen=[ep], multicast=False))
    try:
        yield Router(s, ep)
    finally:
        s.close()


class FrameCounter:
    """Counts camera frames that decode at the size their header says."""

    def __init__(self, session: zenoh.Session, keys: Keyspace) -> None:
        self.count = 0
        self.sizes: set[tuple[int, int]] = set()
        self.bad = 0
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.camera(), self._on)

    def _on(self, s: zenoh.Sample) -> None:
        try:
            head = attachment_json(s)
            header = decode(json.dumps(head), CameraHeader) if head else None
            img = decode_jpeg(s.payload.to_bytes(), header)
        except Exception:
            with self._lock:
                self.bad += 1
            return
        with self._lock:
            self.count += 1
            self.sizes.add((img.shape[1], img.shape[0]))

    def close(self) -> None:
        self._sub.undeclare()
