"""The pilot-loss rule, shared by the edge (real drone) and the simulator node so both obey it alike.

Plain logic on the receiver's own monotonic clock (no I/O, stdlib only): the caller feeds in the
pilot's heartbeat arrivals and liveliness changes, ticks the rule, and carries out the action that
comes back (hover, land), announcing each event.

The rule: while flying with the pilot in command (no operator holding the latch), no pilot
heartbeat OR no pilot liveliness for ``hover_s`` -> hover; still missing at ``land_s`` (counted from
the same moment) -> land. A threshold of 0 (or less) switches that step off.

When the rule starts counting differs by receiver, and is one explicit switch, ``require_seen``:

- the edge (``require_seen=False``) counts from take-off: a drone flying with no pilot at all (an
  edge restarted under a flying drone, nobody there) is landed;
- the simulator (``require_seen=True``) arms in a flight only once a pilot is seen (present at
  take-off, or a heartbeat or liveliness token during the flight) and counts from that moment, so
  a plain script that flies the simulator without being a pilot is not landed under it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from shared.events import Cause, EventCode, Note

__all__ = [
    "OPERATOR_HOVER_S",
    "OPERATOR_LAND_S",
    "PILOT_HOVER_S",
    "PILOT_LAND_S",
    "Action",
    "OperatorLoss",
    "PilotLoss",
    "PilotWatch",
    "Stage",
    "Verdict",
]

#: The contract's times (design.md), the defaults of the edge and of the simulator alike:
#: the pilot silent 1 s -> hover, 5 s -> land; a latched operator gone 1 s -> hover, 10 s -> land.
PILOT_HOVER_S = 1.0
PILOT_LAND_S = 5.0
OPERATOR_HOVER_S = 1.0
OPERATOR_LAND_S = 10.0


class Action(Enum):
    HOVER = "hover"
    LAND = "land"


@dataclass
class Verdict:
    """What to do now (at most one action) and the events to announce (``shared.events.Note``):
    a rule that hovers says ``hover`` and one that lands says ``land``, with its ``cause``."""

    action: Action | None = None
    events: list[Note] = field(default_factory=list)

    def add(self, code: EventCode, text: str, cause: Cause | None = None) -> None:
        self.events.append(Note(code, text, cause))

    def has(self, code: EventCode) -> bool:
        return any(n.code == code for n in self.events)

    def cause_of(self, code: EventCode) -> Cause | None:
        """The cause of the first ``code`` event (a landing's: ``cause_of("land")``), if any."""
        return next((n.cause for n in self.events if n.code == code), None)

    def escalate(self, action: Action) -> None:
        # Landing outranks hovering.
        if self.action is None or action is Action.LAND:
            self.action = action


@dataclass
class PilotWatch:
    """The pilot's pulse: heartbeat arrivals and its liveliness token (times on our clock)."""

    last_heartbeat: float | None = None
    alive: bool = False
    lost_alive_at: float | None = None

    def heartbeat(self, now: float) -> None:
        self.last_heartbeat = now

    def set_alive(self, alive: bool, now: float) -> None:
        if self.alive and not alive:
            self.lost_alive_at = now
        if alive:
            self.lost_alive_at = None
        self.alive = alive

    def silent_for(
        self, now: float, since: float, who: str = "pilot", needs_heartbeat: bool = True
    ) -> tuple[float, str]:
        """How long the pilot has been missing (0 when present), measured from no earlier than ``since``.

        Missing = no heartbeat OR no liveliness; the longer of the two counts (liveliness alone
        where ``needs_heartbeat`` is off: an operator's console beats nothing but its token).
        """
        hb_ref = self.last_heartbeat if self.last_heartbeat is not None else since
        hb_gap = now - max(hb_ref, since) if needs_heartbeat else 0.0
        if self.alive:
            alive_gap = 0.0
        else:
            ref = self.lost_alive_at if self.lost_alive_at is not None else since
            alive_gap = now - max(ref, since)
        if alive_gap >= hb_gap:
            return alive_gap, f"no {who} liveliness"
        return hb_gap, f"no {who} heartbeat"


class Stage(Enum):
    OK = 0
    HOVERED = 1
    LANDING = 2


class PilotLoss:
    """The pilot-loss rule for one vehicle. Call :meth:`takeoff` and :meth:`landed` on those
    transitions and :meth:`tick` periodically (every 50 ms or so); feed :attr:`watch` with the
    pilot's heartbeats and liveliness."""

    def __init__(
        self,
        hover_s: float = PILOT_HOVER_S,
        land_s: float = PILOT_LAND_S,
        require_seen: bool = False,
        who: str = "pilot",
        needs_heartbeat: bool = True,
    ) -> None:
        self.hover_s = hover_s
        self.land_s = land_s
        self.require_seen = require_seen
        #: Whose absence this rule watches (``pilot``; ``operator`` for :class:`OperatorLoss`).
        self.who = who
        self.needs_heartbeat = needs_heartbeat
        self.cause: Cause = "operator_lost" if who == "operator" else "pilot_lost"
        #: The single input: callers feed heartbeats and liveliness changes into it directly.
        self.watch = PilotWatch()
        self.stage = Stage.OK
        self.flying = False
        self.takeoff_at = 0.0
        #: When this flight's counting started (take-off, or the first sight of a pilot); None: unarmed.
        self.armed_at: float | None = None

    @property
    def enabled(self) -> bool:
        return self.hover_s > 0 or self.land_s > 0

    # ------------------------------------------------------------ transitions

    def takeoff(self, now: float) -> None:
        self.flying = True
        self.takeoff_at = now
        self.stage = Stage.OK
        self.armed_at = now if not self.require_seen or self._present_at(now) else None

    def landed(self) -> None:
        self.flying = False
        self.armed_at = None

    def released(self, now: float) -> None:
        """An operator handed control back: the pilot takes over from now, and its silence before
        this does not count (while it is alive; an absent pilot stays absent)."""
        if self.watch.alive:
            self.watch.heartbeat(now)

    def _present_at(self, now: float) -> bool:
        """A pilot there at take-off: its token is up, or it beat within the hover time (>= 1 s)."""
        hb = self.watch.last_heartbeat
        return self.watch.alive or (hb is not None and now - hb < max(self.hover_s, 1.0))

    def _arm(self, now: float) -> bool:
        """Armed for this flight? With ``require_seen``, arms (from now) at the first tick that
        finds a pilot seen since take-off."""
        if self.armed_at is None:
            hb = self.watch.last_heartbeat
            if not (self.watch.alive or (hb is not None and hb >= self.takeoff_at)):
                return False
            self.armed_at = now
        return True

    # ------------------------------------------------------------ the rule

    def tick(self, now: float, in_command: bool, verdict: Verdict | None = None) -> Verdict:
        """Add this moment's action and events to ``verdict`` (a new one when None) and return it.

        ``in_command`` is false while an operator holds the latch: then the pilot's absence is not
        a reason to stop the operator.
        """
        v = verdict if verdict is not None else Verdict()
        if not self.flying or not in_command or not self.enabled or not self._arm(now):
            return v
        assert self.armed_at is not None
        gap, why = self.watch.silent_for(now, self.armed_at, self.who, self.needs_heartbeat)
        if self.land_s > 0 and gap >= self.land_s and self.stage is not Stage.LANDING:
            self.stage = Stage.LANDING
            v.escalate(Action.LAND)
            v.add("land", f"{why} for {gap:.1f} s -> land", self.cause)
        elif self.hover_s > 0 and gap >= self.hover_s and self.stage is Stage.OK:
            self.stage = Stage.HOVERED
            v.escalate(Action.HOVER)
            v.add("hover", f"{why} for {gap:.1f} s -> hover", self.cause)
        elif gap < max(self.hover_s, 0.2) / 2 and self.stage is Stage.HOVERED:
            self.stage = Stage.OK
            if self.who == "operator":
                v.add("operator_back", "operator back: its liveliness is present")
            else:
                v.add("pilot_back", "pilot back: heartbeat and liveliness present")
        return v

    def missing(self, now: float) -> bool:
        """True when the pilot is past the hover threshold (on the ground: measured from now)."""
        since = self.armed_at if self.flying and self.armed_at is not None else now
        gap, _ = self.watch.silent_for(now, since, self.who, self.needs_heartbeat)
        return gap >= self.hover_s > 0


class OperatorLoss(PilotLoss):
    """The operator-loss rule: while an operator holds the latch (and the pilot-loss rule is
    suspended), its liveliness token (``alive/operator``: the console declares one) gone for
    ``hover_s`` -> hover, for ``land_s`` -> land. Without it a closed console would leave the drone
    hovering on the edge's keep-alive until the battery rule.

    It counts only once an operator token was seen during the latch (``require_seen``): a one-shot
    ``gcs op`` command holds no token, and its latch is not a reason to land. Feed
    :attr:`watch` with the operator's liveliness and call :meth:`follow` every tick.
    """

    def __init__(self, hover_s: float = OPERATOR_HOVER_S, land_s: float = OPERATOR_LAND_S) -> None:
        super().__init__(hover_s, land_s, require_seen=True, who="operator", needs_heartbeat=False)
        self._held = False

    def follow(self, now: float, flying: bool, latched: bool) -> None:
        """Track the period "flying with the operator in control" (the rule's "flight")."""
        held = flying and latched
        if held and not self._held:
            self.takeoff(now)
        elif not held and self._held:
            self.landed()
        self._held = held
