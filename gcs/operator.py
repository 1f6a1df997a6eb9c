"""The operator's one code path to a vehicle, shared by ``gcs op`` and ``gcs console``.

An :class:`OperatorLink` publishes on ``cmd/operator`` in its own session (random id, seq from 1),
collects the vehicle's typed answers naming its commands (``shared.events``: matched by source,
session and seq, never by text) and, for a console, holds the operator's liveliness token
(``alive/operator``: while an operator holds the latch, the vehicle's operator-loss rule counts it).
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from shared.keys import Keyspace
from shared.messages import (
    Command,
    Event,
    MessageError,
    RcCmd,
    ReleaseCmd,
    Sequencer,
    decode,
    encode,
    new_session_id,
    now_ns,
)
from shared.transport import declare_alive, declare_control_publisher

log = logging.getLogger(__name__)

#: Answers that end a wait: the one asked for, or a refusal or interruption.
FINAL = ("refused", "interrupted")


class OperatorLink:
    """Commands from one operator to one vehicle, and the vehicle's answers to them."""

    def __init__(self, session: zenoh.Session, keys: Keyspace, liveliness: bool = False) -> None:
        self.keys = keys
        self.session_id = new_session_id()
        self.seq = Sequencer()
        self._answers: dict[int, list[tuple[float, Event]]] = {}
        self._cond = threading.Condition()
        # The answers' subscriber first: declared in order, so once the vehicle's routes to us
        # carry anything declared after it, they carry the answers too.
        self._sub = session.declare_subscriber(keys.event_any(), self._on_event)
        self.pub = declare_control_publisher(session, keys.cmd("operator"))
        self.token = declare_alive(session, keys, "operator") if liveliness else None
        #: The last sticks sent (a console zeroes them when its page goes).
        self.sticks = (0, 0, 0, 0)

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = decode(sample.payload.to_bytes(), Event)
        except MessageError:
            return
        if ev.cmd_source != "operator" or ev.cmd_session != self.session_id or ev.cmd_seq is None:
            return
        with self._cond:
            self._answers.setdefault(ev.cmd_seq, []).append((time.monotonic(), ev))
            # Keep the answers of the last 256 commands only (rc is answered only when refused).
            while len(self._answers) > 256:
                self._answers.pop(next(iter(self._answers)))
            self._cond.notify_all()

    def send(self, cmd: Command) -> Command:
        """Publish ``cmd`` in this link's session (stamped: seq, stamp_ns); returns it."""
        cmd.session = self.session_id
        self.seq.stamp(cmd)
        self.pub.put(encode(cmd))
        if isinstance(cmd, RcCmd):
            self.sticks = (cmd.lr, cmd.fb, cmd.ud, cmd.yaw)
        elif not isinstance(cmd, ReleaseCmd):
            self.sticks = (0, 0, 0, 0)
        return cmd

    def answers(self, cmd: Command) -> list[tuple[float, Event]]:
        """The vehicle's answers to ``cmd`` so far: (arrival on our monotonic clock, event)."""
        with self._cond:
            return [(t, e) for t, e in self._answers.get(cmd.seq, []) if e.answers(cmd, "operator")]

    def wait(self, cmd: Command, want: str, timeout_s: float) -> Event | None:
        """Block until ``cmd`` gets ``want`` (``accepted``, ``completed``), a refusal or an
        interruption; that event, or None when the time ran out."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                final = next((e for _, e in self.answers(cmd) if e.code == want or e.code in FINAL), None)
                left = deadline - time.monotonic()
                if final is not None or left <= 0:
                    return final
                self._cond.wait(left)

    def send_and_wait(self, cmd: Command, want: str, timeout_s: float) -> tuple[Event | None, float]:
        """Send ``cmd`` and wait as :meth:`wait`; also the seconds from the put to the answer."""
        cmd.stamp_ns = now_ns()
        t0 = time.monotonic()
        self.send(cmd)
        ev = self.wait(cmd, want, timeout_s)
        at = next((t for t, e in self.answers(cmd) if e is ev), time.monotonic())
        return ev, at - t0

    def close(self) -> None:
        for ent in (self._sub, self.pub, self.token):
            if ent is None:
                continue
            try:
                ent.undeclare()
            except Exception:  # best effort at shutdown
                log.debug("undeclare failed", exc_info=True)
