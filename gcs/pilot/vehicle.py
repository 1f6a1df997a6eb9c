"""What the pilot knows about the vehicle: telemetry, collisions, presence, operator take-over.

Everything here is fed by Zenoh callbacks and read by the fly loop under one lock. Staleness and
hold decisions use this machine's monotonic clock (time since arrival), never the sender's.

Move completion (``step`` mode), first signal wins:

1. the vehicle's acknowledgement: an ``info`` event ``ok <command>`` naming this command (the
   simulator publishes the Tello's ``ok`` when a move, turn or go ends); an ``error`` or
   ``rejected`` event naming it ends the move as failed. Once a vehicle has acknowledged one
   move, only acknowledgements end moves (state-based guesses could end one early and make the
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
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import zenoh

from shared.keys import Keyspace
from shared.messages import (
    Command,
    DropCounter,
    Event,
    GoCmd,
    MessageError,
    MoveCmd,
    State,
    acked_sdk,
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


@dataclass
class VehicleWatch:
    """Subscriptions on state, event, cmd and liveliness for one vehicle."""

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
        self._released_at = -math.inf
        #: Move acknowledgements and refusals: (arrival, ok, reason).
        self._outcomes: deque[tuple[float, bool, str]] = deque(maxlen=64)
        self._takeoffs: deque[float] = deque(maxlen=8)
        self._acks_seen = 0
        # safe_callback: each key's size limit before decoding, and nothing raises into Zenoh.
        self._subs = [
            self.session.declare_subscriber(
                self.keys.state(), safe_callback(self._on_state, self.drops, "state_")
            ),
            self.session.declare_subscriber(
                self.keys.event(), safe_callback(self._on_event, self.drops, "event_")
            ),
            self.session.declare_subscriber(self.keys.cmd(), safe_callback(self._on_cmd, self.drops, "cmd_")),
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
        if ev.origin == "pilot":
            return  # our own announcements
        self._mirror_latch(ev, now)
        with self._lock:
            if ev.kind == "collision":
                self._register_collision(now, None)
                self._last_collision_at = now
            elif ev.kind == "takeoff":
                self._takeoffs.append(now)
            elif ev.kind in ("rejected", "error") or (ev.kind == "info" and ev.reason.startswith("error ")):
                self._outcomes.append((now, False, ev.reason))
            elif ev.kind == "info" and acked_sdk(ev.reason) is not None:
                self._outcomes.append((now, True, ev.reason))
                self._acks_seen += 1
        if ev.kind in ("rejected", "failsafe", "error"):
            log.warning("vehicle %s: %s (%s)", ev.kind, ev.reason, ev.origin or "?")

    def _mirror_latch(self, ev: Event, now: float) -> None:
        """Follow the vehicle's own operator latch, as its events word it (simulator and edge).

        Covers an operator who took control before this pilot started (the pilot never saw that
        command). A latch is not taken from an event within a second of a release: a refusal of a
        command sent just before the release must not latch the pilot out for good.
        """
        text = ev.reason
        with self._lock:
            if "released control" in text:
                self.operator_latched = False
                self._released_at = now
            elif ("operator has control" in text or "operator took control" in text) and (
                now - self._released_at > 1.0
            ):
                if not self.operator_latched:
                    self.operator_reason = f"the vehicle says: {text}"
                self.operator_latched = True

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except MessageError as e:
            self.drops.drop(f"cmd_{e.kind}", e.reason)
            return
        if cmd.source != "operator":
            return
        with self._lock:
            if cmd.KIND == "release":
                self.operator_latched = False
                self._released_at = time.monotonic()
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
        """This vehicle publishes ``ok <command>`` events (then they, not the states, end a move)."""
        with self._lock:
            return self._acks_seen > 0

    def outcome_since(self, t: float, cmd: Command) -> tuple[bool, str] | None:
        """The vehicle's acknowledgement (True, reason) or refusal (False, reason) of ``cmd``,
        arrived after ``t``. Only events naming the command count: a late ``ok`` of the previous
        move, or a refusal of somebody else's command, must not end this one."""
        sdk = cmd.sdk() if isinstance(cmd, MoveCmd | GoCmd) else cmd.KIND
        with self._lock:
            for at, ok, reason in self._outcomes:
                if at < t:
                    continue
                if ok and acked_sdk(reason) == sdk:
                    return True, reason
                if not ok and (reason.startswith(f"{cmd.KIND}:") or sdk in reason):
                    return False, reason
        return None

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
