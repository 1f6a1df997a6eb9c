"""Who may command a vehicle, and in what order: one implementation for the edge and the simulator.

- :class:`CommandGate` admits or refuses one decoded command: the ``source`` field (if any) must
  match the key it came on; a motion command older than its ``ttl_ms`` on arrival is stale (a
  ``stop``, ``land`` or ``emergency`` never is: obeying one late only makes the vehicle safer,
  and refusing it because the sender's clock runs behind would leave it flying); ``seq`` must
  rise within the sender's *session* (a new session counts afresh, so a restarted pilot or a bogus
  high seq never locks a sender out; a replay within a session is dropped); an operator command
  latches the pilot out until the operator's ``release``; ``emergency`` is obeyed from anyone.
- :class:`CommandLanes` queues admitted-to-be commands per source with priority (emergency, then
  operator, then pilot); a full lane drops its own oldest and counts it, so garbage or a flood on
  one source never displaces another's commands.

Age uses the sender's stamp (or Zenoh's timestamp) against this host's clock: meaningful on one
host or with synchronised clocks only, and a negative age (skew) never drops anything. Only the
secure profile (``docs/deployment.md``) stops a forger who copies a live session id.
"""

from __future__ import annotations

import threading
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from shared.events import Cause, Note
from shared.keys import SOURCES
from shared.messages import Command, EmergencyCmd, LandCmd, ReleaseCmd, StopCmd

#: Commands that only make the vehicle safer: never refused as stale (module docstring).
SAFER = (StopCmd, LandCmd, EmergencyCmd)

__all__ = ["Admission", "CommandGate", "CommandLanes", "Lane", "lane_of"]


@dataclass
class Admission:
    """The gate's verdict on one command, and the situation events it caused (to announce)."""

    ok: bool
    cause: Cause | None = None
    text: str = ""
    notes: list[Note] = field(default_factory=list)
    #: The operator handed control back with this command (the pilot-loss rule restarts its count).
    released: bool = False


class CommandGate:
    """Freshness, seq-by-session and the operator latch for one vehicle (thread-safe)."""

    def __init__(self, sessions_per_source: int = 8) -> None:
        self.sessions_per_source = sessions_per_source
        self.operator_latched = False
        self._last_seq: dict[str, OrderedDict[str, int]] = {s: OrderedDict() for s in SOURCES}
        self._lock = threading.Lock()

    def admit(self, cmd: Command, source: str, arrival_ns: int, sent_ns: int | None = None) -> Admission:
        """Admit ``cmd`` that arrived on ``cmd/<source>`` at ``arrival_ns`` (wall clock)."""
        if source not in SOURCES:
            return Admission(False, "unknown_source", f"{cmd.KIND} on unknown source key cmd/{source}")
        if cmd.source is not None and cmd.source != source:
            return Admission(
                False, "wrong_source", f"{cmd.KIND} says source {cmd.source} but came on cmd/{source}"
            )
        sent = sent_ns if sent_ns is not None else cmd.stamp_ns
        if cmd.ttl_ms is not None and sent > 0 and not isinstance(cmd, SAFER):
            age_ms = (arrival_ns - sent) / 1e6
            if age_ms > cmd.ttl_ms:
                return Admission(
                    False, "stale", f"{cmd.KIND} {age_ms:.0f} ms old on arrival, ttl {cmd.ttl_ms} ms"
                )
        with self._lock:
            seen = self._last_seq[source]
            last = seen.get(cmd.session)
            notes: list[Note] = []
            if last is not None and cmd.seq <= last:
                return Admission(
                    False,
                    "replayed",
                    f"{cmd.KIND} seq {cmd.seq} <= last applied {last} in {source} session {cmd.session!r}",
                )
            if last is None:
                notes.append(
                    Note("sender_session", f"{source} session {cmd.session!r} begins at seq {cmd.seq}")
                )
            seen[cmd.session] = cmd.seq
            seen.move_to_end(cmd.session)
            while len(seen) > self.sessions_per_source:
                seen.popitem(last=False)
            return self._arbitrate(cmd, source, notes)

    def _arbitrate(self, cmd: Command, source: str, notes: list[Note]) -> Admission:
        if source == "operator":
            if isinstance(cmd, ReleaseCmd):
                was = self.operator_latched
                self.operator_latched = False
                if was:
                    notes.append(Note("operator_released", "the operator released control to the pilot"))
                return Admission(True, notes=notes, released=was)
            if not self.operator_latched:
                self.operator_latched = True
                notes.append(
                    Note("operator_latched", f"the operator took control ({cmd.KIND}): pilot latched out")
                )
            return Admission(True, notes=notes)
        if isinstance(cmd, ReleaseCmd):
            return Admission(False, "not_operator", "release is an operator command", notes)
        if self.operator_latched and not isinstance(cmd, EmergencyCmd):
            return Admission(False, "latched", f"pilot {cmd.KIND} refused: the operator has control", notes)
        return Admission(True, notes=notes)


Lane = str
LANES: tuple[Lane, ...] = ("emergency", "operator", "pilot")
T = TypeVar("T")


def lane_of(cmd: Command, source: str) -> Lane:
    """The lane a command waits in: any ``emergency`` first, then the operator's, then the pilot's."""
    if isinstance(cmd, EmergencyCmd):
        return "emergency"
    return "operator" if source == "operator" else "pilot"


class CommandLanes(Generic[T]):
    """Bounded queues per lane, popped by priority (thread-safe; producers never block)."""

    def __init__(self, per_lane: int = 64) -> None:
        self._lanes: dict[Lane, deque[T]] = {lane: deque() for lane in LANES}
        self.per_lane = per_lane
        self.dropped: Counter[Lane] = Counter()
        self._lock = threading.Lock()

    def put(self, lane: Lane, item: T) -> bool:
        """Queue ``item``; False when the lane was full and its oldest item was dropped for it."""
        with self._lock:
            q = self._lanes[lane]
            full = len(q) >= self.per_lane
            if full:
                q.popleft()
                self.dropped[lane] += 1
            q.append(item)
            return not full

    def pop(self) -> T | None:
        with self._lock:
            for lane in LANES:
                q = self._lanes[lane]
                if q:
                    return q.popleft()
            return None

    def __len__(self) -> int:
        with self._lock:
            return sum(len(q) for q in self._lanes.values())
