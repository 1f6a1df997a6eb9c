"""The closed set of event codes, refusal causes, and the Tello's error replies mapped onto them.

An event's meaning is its ``code`` (and, for a refusal, its ``cause``); its ``text`` is for people
and no program parses it. An event that answers a command names that command by ``cmd_source``,
``cmd_session``, ``cmd_seq`` and ``cmd_kind``, so a sender waits for *its* command's answer by seq,
never by matching words. The edge and the simulator emit the same codes for the same situations.

Answers to a command:

- ``accepted``: it passed validation and arbitration and was handed to the vehicle (not said for
  ``rc``, which arrives at 10-20 Hz and is answered only when refused);
- ``completed``: the vehicle finished it (the Tello says ``ok`` only when a take-off, landing,
  move, turn or go ends; ``stop``, ``emergency`` and ``release`` complete at once);
- ``refused``: not executed, ``cause`` says why (one of :data:`CAUSES`);
- ``interrupted``: started, then ended early (an urgent command, a collision, a timeout).

Situations: ``took_off``, ``landed``, ``collision``, ``hover`` (commanded motion stopped: rc ttl,
a failsafe; ``cause`` names the rule), ``land`` (a failsafe landing begins, with its cause),
``emergency`` (motors stopped), ``operator_latched``, ``operator_released``, ``sender_session``
(a new session of a source: its seq counts afresh), ``pilot_back``, ``operator_back``,
``link_lost``, ``link_up``, ``airborne`` (flying without our take-off), ``video_restart`` (no
video while state arrives: the edge rebuilt its video receiver and re-sent ``streamon``),
``video_back`` (frames again after a ``video_restart``), ``rc_scaled``, ``error`` and ``info``;
the pilot's own ``pilot_hold``, ``pilot_resume``, ``pilot_start`` and ``pilot_exit``.
"""

from __future__ import annotations

import threading
import time
from typing import Literal, NamedTuple, get_args

EventCode = Literal[
    "accepted",
    "completed",
    "refused",
    "interrupted",
    "took_off",
    "landed",
    "collision",
    "hover",
    "land",
    "emergency",
    "operator_latched",
    "operator_released",
    "sender_session",
    "pilot_back",
    "operator_back",
    "link_lost",
    "link_up",
    "airborne",
    "video_restart",
    "video_back",
    "rc_scaled",
    "error",
    "info",
    "pilot_hold",
    "pilot_resume",
    "pilot_start",
    "pilot_exit",
]
EVENT_CODES: tuple[str, ...] = get_args(EventCode)

#: Why a command was refused, a move interrupted or a rule fired. The first group are the codec's own labels
#: (``shared.messages.MessageError.kind``), so a decode failure is reported with its own cause.
Cause = Literal[
    # the codec
    "too_large",
    "too_deep",
    "malformed",
    "version",
    "missing_field",
    "out_of_range",
    "bad_value",
    "bad_type",
    "invalid",
    # the link and arbitration
    "wrong_source",
    "unknown_source",
    "stale",
    "replayed",
    "latched",
    "not_operator",
    "link_down",
    "overflow",
    "superseded",
    "send_failed",
    "timeout",
    # the vehicle (the Tello's error replies, and the simulator's same situations)
    "not_flying",
    "already_flying",
    "busy",
    "envelope",
    "battery",
    "preflight",
    "not_joystick",
    "no_valid_imu",
    "motor_stop",
    "collision",
    "vehicle_error",
    # failsafe rules
    "pilot_lost",
    "operator_lost",
    "rc_ttl",
    "flight_time",
    "auto_land",
    "shutdown",
]
CAUSES: tuple[str, ...] = get_args(Cause)

#: Why the pilot holds (its ``pilot_hold`` events carry one in ``hold``; ``text`` says it in words):
#: ``no_frame``, ``bad_frames``, ``device_error``, ``collision``, ``vehicle_gone`` (no sim/edge
#: liveliness), ``operator`` (latched until release), and ``not_flying``: the vehicle is on the
#: ground and the pilot waits for a take-off it will not command itself (the text says which
#: command to run; ``landed while the link was down`` after a link loss).
HoldReason = Literal[
    "no_frame", "bad_frames", "device_error", "collision", "vehicle_gone", "operator", "not_flying"
]
HOLD_REASONS: tuple[str, ...] = get_args(HoldReason)

#: The Tello SDK's error replies (lower-cased, after ``error``) and what they mean. Firmware words
#: them loosely (``error Not joystick``, ``error No valid imu``, ``error Motor stop``, ``error``),
#: so the match is on a prefix of the reply's text; anything else is ``vehicle_error``.
_TELLO_ERRORS: tuple[tuple[str, Cause], ...] = (
    ("not joystick", "not_joystick"),
    ("no valid imu", "no_valid_imu"),
    ("busy", "busy"),
    ("not flying", "not_flying"),
    ("motor stop", "motor_stop"),
    ("already flying", "already_flying"),
    ("out of range", "out_of_range"),
    ("auto land", "auto_land"),
)


class Note(NamedTuple):
    """An event to announce, before it is stamped and sent: what rules and vehicles return."""

    code: EventCode
    text: str
    cause: Cause | None = None


def tello_cause(reply: str) -> Cause:
    """The cause a Tello error reply means (``"error Not joystick"`` -> ``not_joystick``)."""
    text = reply.strip().lower()
    if text.startswith("error"):
        text = text[len("error") :].strip(" :")
    for prefix, cause in _TELLO_ERRORS:
        if text.startswith(prefix):
            return cause
    return "vehicle_error"


class RateLimit:
    """A token bucket: at most ``rate_hz`` per second on average, bursts up to ``burst``.

    The one rate limit for reports a flood could otherwise multiply (refusals of garbage commands,
    decode drops): the edge and the simulator both use it. Thread-safe; clock: monotonic.
    """

    def __init__(self, rate_hz: float, burst: float | None = None) -> None:
        self.rate_hz = float(rate_hz)
        self.burst = float(burst if burst is not None else max(rate_hz, 1.0))
        self._tokens = self.burst
        self._t = time.monotonic()
        self._lock = threading.Lock()
        self.suppressed = 0

    def allow(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate_hz)
            self._t = now
            if self._tokens >= 1.0:
                self._tokens -= 1.0
                return True
            self.suppressed += 1
            return False
