"""A lossy, jittery UDP proxy for the Tello command link (edge <-> drone), and the independent
record of what really crossed it: the test's observer of what reached the drone."""

from __future__ import annotations

import contextlib
import heapq
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

#: ``(direction, text, last command sent up)`` -> drop this datagram? ``direction``: "up" (edge ->
#: drone) or "down" (drone -> edge).
DropRule = Callable[[str, str, str], bool]


@dataclass
class Crossing:
    direction: str
    text: str
    delivered: bool
    at: float = field(default_factory=time.monotonic)


class LossyProxy:
    """Listens for the edge on ``port``; forwards to ``target`` and its replies back to the edge.

    ``loss`` (0..1) drops datagrams at random where ``lossy(text)`` says so (default: all);
    ``drop`` drops chosen ones; every datagram is delayed by a uniform 0..``jitter_s`` (so they may
    be reordered). Seeded: the same datagrams meet the same fate.
    """

    def __init__(
        self,
        target: tuple[str, int],
        loss: float = 0.0,
        jitter_s: float = 0.0,
        seed: int = 0,
        drop: DropRule | None = None,
        lossy: Callable[[str], bool] = lambda _t: True,
    ) -> None:
        self.target = target
        self.loss, self.jitter_s, self.drop, self.lossy = loss, jitter_s, drop, lossy
        self._rng = random.Random(seed)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        for s in (self.front, self.back):
            s.settimeout(0.1)
        self.client: tuple[str, int] | None = None
        self.crossings: list[Crossing] = []
        self.last_up = ""
        self._lock = threading.Condition()
        self._queue: list[tuple[float, int, socket.socket, bytes, tuple[str, int]]] = []
        self._n = 0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._read, args=(self.front, "up"), daemon=True),
            threading.Thread(target=self._read, args=(self.back, "down"), daemon=True),
            threading.Thread(target=self._deliver, daemon=True),
        ]
        for t in self._threads:
            t.start()

    @property
    def port(self) -> int:
        return int(self.front.getsockname()[1])

    def up_texts(self) -> list[str]:
        """Every datagram the edge sent towards the drone, in order (whatever became of it)."""
        with self._lock:
            return [c.text for c in self.crossings if c.direction == "up"]

    def sent_up(self, text: str) -> int:
        """How many times the edge sent ``text`` (whatever became of it)."""
        with self._lock:
            return sum(1 for c in self.crossings if c.direction == "up" and c.text == text)

    def delivered_up(self, text: str) -> int:
        """How many times ``text`` reached the drone."""
        with self._lock:
            return sum(1 for c in self.crossings if c.direction == "up" and c.text == text and c.delivered)

    def _read(self, sock: socket.socket, direction: str) -> None:
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            text = data.decode("utf-8", errors="replace").strip()
            with self._lock:
                if direction == "up":
                    self.client = addr
                    dest, out = self.target, self.back
                else:
                    if self.client is None:
                        continue
                    dest, out = self.client, self.front
                dropped = (self.drop is not None and self.drop(direction, text, self.last_up)) or (
                    self.lossy(text) and self._rng.random() < self.loss
                )
                if direction == "up":
                    self.last_up = text
                self.crossings.append(Crossing(direction, text, not dropped))
                if dropped:
                    continue
                due = time.monotonic() + self._rng.uniform(0.0, self.jitter_s)
                self._n += 1
                heapq.heappush(self._queue, (due, self._n, out, data, dest))
                self._lock.notify()

    def _deliver(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                if not self._queue:
                    self._lock.wait(0.1)
                    continue
                due = self._queue[0][0]
                now = time.monotonic()
                if due > now:
                    self._lock.wait(due - now)
                    continue
                _, _, out, data, dest = heapq.heappop(self._queue)
            with contextlib.suppress(OSError):
                out.sendto(data, dest)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        for t in self._threads:
            t.join(1.0)
        self.front.close()
        self.back.close()
