"""What the pilot knows about the vehicle: telemetry, collisions, presence, operator take-over.

Everything here is fed by Zenoh callbacks and read by the fly loop under one lock. Staleness and
hold decisions use this machine's monotonic clock (time since arrival), never the sender's.

Move completion (``step`` mode), first signal wins:

1. the vehicle's answer to this very command, matched by session and ``seq`` (typed events,
   ``shared.events``): ``completed`` (the Tello's ``ok`` when a move, turn or go ends) ends it
   done; ``refused`` or ``interrupted`` ends it failed. Once a vehicle has completed one
   move, only answers end moves (state-based guesses could end one early and make the
   next command arrive while the vehicle is still busy);
2. otherwise the state stream, so the rule also works where no acknowledgement is published
   (the edge relays the Tello's ``ok`` only as the absence of an error): among the states that arrived
   after the command was sent, the vehicle was seen moving (any body velocity above
   ``still_cm_s``, a yaw change above ``still_deg``, or a pose change above 1 cm between two
   states) and then ``still_states`` consecutive states show it still; or, if it never seemed to
   move, ``no_motion_s`` passed with it still (a refused or clipped move);
3. the move's timeout (the pilot then sends ``stop``).

Collisions: the simulator's ``collided`` flag is sticky (set until the next take-off), so a
collision is its rising edge or a ``collision`` event; the hold lasts ``clear_s`` after the latest.

The operator latch is read from the vehicle's ``operator_latched`` / ``operator_released`` codes,
a refusal of ours with cause ``latched`` (an operator who took control before this pilot started;
the vehicle's events are ordered, so its ``operator_released`` follows any such refusal), and the
operator's own commands on ``cmd/operator``: never from an event's text.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import NamedTuple

import zenoh

from shared.keys import Keyspace, payload_limit
from shared.messages import (
    ArenaOutline,
    Command,
    DropCounter,
    Event,
    MessageError,
    State,
    decode,
    decode_command,
)
from shared.msf import FlightAccount
from shared.transport import Presence, safe_callback

log = logging.getLogger(__name__)

VEHICLE_ROLES = ("sim", "edge")


@dataclass
class StateRecord:
    index: int
    arrival: float
    state: State


class Answer(NamedTuple):
    """The vehicle's answer to one pilot command."""

    ok: bool
    text: str
    #: The typed cause of a refusal (e.g. ``preflight``: trying again may help), if it named one.
    cause: str | None = None


@dataclass
class VehicleWatch:
    """Subscriptions on state, the vehicle's events, the operator's commands and liveliness."""

    session: zenoh.Session
    keys: Keyspace
    history: int = 64
    drops: DropCounter = field(default_factory=lambda: DropCounter("pilot input", log))

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._states: deque[StateRecord] = deque(maxlen=self.history)
        self._state_index = 0
        self.account = FlightAccount()
        self.total_m = 0.0
        #: The whole flown path (flying poses, world m), past collisions too; the account stops there.
        self.path: list[tuple[float, float, float]] = []
        self._last_xy: tuple[float, float] | None = None
        self.collisions = 0
        self.collision_xy: list[tuple[float, float]] = []
        self._collided_now = False
        self._last_collision_at: float | None = None
        self.operator_latched = False
        self.operator_reason = ""
        #: The vehicle's answers to pilot commands, by (session, seq, kind).
        self._answers: OrderedDict[tuple[str, int, str], Answer] = OrderedDict()
        self._takeoffs: deque[float] = deque(maxlen=8)
        #: The simulator's arena outline (``sim/map``), for the flight plot; None on the drone.
        self.outline: ArenaOutline | None = None
        self._acks_seen = 0
        # safe_callback: each key's size limit before decoding, and nothing raises into Zenoh.
        self._subs = [
            self.session.declare_subscriber(
                self.keys.state(), safe_callback(self._on_state, self.drops, "state_")
            ),
            self.session.declare_subscriber(
                self.keys.event_any(), safe_callback(self._on_event, self.drops, "event_")
            ),
            self.session.declare_subscriber(
                self.keys.cmd("operator"), safe_callback(self._on_cmd, self.drops, "cmd_")
            ),
            self.session.declare_subscriber(
                self.keys.arena_map(), safe_callback(self._on_map, self.drops, "map_")
            ),
        ]
        self.presence = Presence(self.session, self.keys.alive_any())
        self._ever_alive = False

    # ------------------------------------------------------------------ callbacks (Zenoh threads)

    def _on_state(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            st = decode(sample.payload.to_bytes(), State)
        except MessageError as e:
            self.drops.drop(f"state_{e.kind}", e.reason)
            return
        with self._lock:
            self._state_index += 1
            self._states.append(StateRecord(self._state_index, now, st))
            if st.collided and not self._collided_now:
                self._register_collision(now, st)
                self._last_collision_at = now
            self._collided_now = bool(st.collided)
            if st.pose_m is not None and st.flying:
                x, y, z = (float(v) for v in st.pose_m)
                if self._last_xy is not None:
                    self.total_m += math.hypot(x - self._last_xy[0], y - self._last_xy[1])
                self._last_xy = (x, y)
                if not self.path or math.dist(self.path[-1], (x, y, z)) > 0.01:
                    self.path.append((x, y, z))
                self.account.add(x, y, z)

    def _register_collision(self, now: float, st: State | None) -> None:
        # Called under the lock: one collision per rising edge (state flag or event, whichever first).
        if self._last_collision_at is not None and now - self._last_collision_at < 1.0:
            return
        self.collisions += 1
        pose = st.pose_m if st is not None else None
        if pose is None and self._states:
            pose = self._states[-1].state.pose_m
        if pose is not None:
            self.collision_xy.append((float(pose[0]), float(pose[1])))
        self.account.collide()

    def _on_event(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            ev = decode(sample.payload.to_bytes(), Event)
        except MessageError as e:
            self.drops.drop(f"event_{e.kind}", e.reason)
            return
        origin = self.keys.event_origin(str(sample.key_expr))
        if origin not in VEHICLE_ROLES:
            return  # the pilot's own, an operator's or a viewer's: not the vehicle speaking
        with self._lock:
            code = ev.code
            if code == "collision":
                self._register_collision(now, None)
                self._last_collision_at = now
            elif code == "took_off":
                self._takeoffs.append(now)
            elif code == "operator_latched":
                # Covers an operator who took control before this pilot started.
                if not self.operator_latched:
                    self.operator_reason = f"the vehicle says: {ev.text}"
                self.operator_latched = True
            elif code == "operator_released":
                self.operator_latched = False
            elif code == "refused" and ev.cause == "latched" and not self.operator_latched:
                # An operator who took control before this pilot started: we learn of it from
                # the refusal of our own command (its operator_released will follow it in order).
                self.operator_reason = f"the vehicle says: {ev.text}"
                self.operator_latched = True
            if code in ("completed", "refused", "interrupted") and ev.cmd_source == "pilot":
                if ev.cmd_seq is not None and ev.cmd_kind is not None:
                    key = (ev.cmd_session or "", ev.cmd_seq, ev.cmd_kind)
                    self._answers[key] = Answer(code == "completed", ev.text, ev.cause)
                    while len(self._answers) > 256:
                        self._answers.popitem(last=False)
                if code == "completed":
                    self._acks_seen += 1
        if code in ("refused", "interrupted", "hover", "land", "emergency", "error"):
            log.warning("vehicle %s (%s): %s [%s]", code, ev.cause or "-", ev.text, origin)

    def _on_map(self, sample: zenoh.Sample) -> None:
        # For the flight plot's walls only: never a flight decision.
        self.outline = decode(sample.payload.to_bytes(), ArenaOutline, payload_limit(self.keys.arena_map()))

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except MessageError as e:
            self.drops.drop(f"cmd_{e.kind}", e.reason)
            return
        # Subscribed to cmd/operator only: the key says who sent it.
        with self._lock:
            if cmd.KIND == "release":
                self.operator_latched = False
            else:
                self.operator_latched = True
                self.operator_reason = f"operator sent {cmd.KIND}"

    # ------------------------------------------------------------------ queries (fly loop)

    def latest(self) -> StateRecord | None:
        with self._lock:
            return self._states[-1] if self._states else None

    def states_after(self, index: int) -> list[StateRecord]:
        with self._lock:
            return [r for r in self._states if r.index > index]

    @property
    def state_index(self) -> int:
        with self._lock:
            return self._state_index

    @property
    def acknowledges(self) -> bool:
        """This vehicle answers ``completed`` (then answers, not the states, end a move)."""
        with self._lock:
            return self._acks_seen > 0

    def outcome(self, cmd: Command) -> Answer | None:
        """The vehicle's answer to this pilot command (``ok`` when ``completed``; not when
        ``refused`` or ``interrupted``), None while none came. Matched by session, seq and kind:
        a late answer to the previous move, or somebody else's, never ends this one."""
        with self._lock:
            return self._answers.get((cmd.session, cmd.seq, cmd.KIND))

    def took_off_since(self, t: float) -> bool:
        """The vehicle announced a completed take-off (event ``takeoff``) after ``t``."""
        with self._lock:
            return any(at >= t for at in self._takeoffs)

    def in_collision(self, now: float, clear_s: float) -> bool:
        """A collision (rising edge of ``collided`` or a ``collision`` event) less than ``clear_s`` ago."""
        with self._lock:
            return self._last_collision_at is not None and now - self._last_collision_at < clear_s

    def vehicle_alive(self) -> bool:
        alive = self.presence.alive()
        ok = any(self.keys.alive(r) in alive for r in VEHICLE_ROLES)  # type: ignore[arg-type]
        if ok:
            self._ever_alive = True
        return ok

    def other_pilot(self) -> bool:
        return self.keys.alive("pilot") in self.presence.alive()

    def flying(self) -> bool:
        rec = self.latest()
        return rec is not None and rec.state.flying

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.presence.close()


def _yaw_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@dataclass
class MoveTracker:
    """Decides when one step-mode move has finished, from the states after it was sent."""

    sent_at: float
    after_index: int
    still_cm_s: float = 5.0
    still_deg: float = 0.5
    still_states: int = 2
    no_motion_s: float = 1.0
    started: bool = False
    still_run: int = 0
    _prev: State | None = None

    def moving(self, st: State) -> bool:
        if max(abs(v) for v in st.vel_cm_s) > self.still_cm_s:
            return True
        prev = self._prev
        if prev is None:
            return False
        if _yaw_diff(st.yaw_deg, prev.yaw_deg) > self.still_deg:
            return True
        if st.pose_m is not None and prev.pose_m is not None:
            return math.dist(st.pose_m, prev.pose_m) > 0.01
        return False

    def feed(self, records: list[StateRecord], now: float) -> bool:
        """Consume new state records; True when the move is complete."""
        for r in records:
            if r.index <= self.after_index:
                continue
            self.after_index = r.index
            if self.moving(r.state):
                self.started = True
                self.still_run = 0
            else:
                self.still_run += 1
            self._prev = r.state
        if self.started:
            return self.still_run >= self.still_states
        return now - self.sent_at >= self.no_motion_s and self.still_run >= self.still_states
