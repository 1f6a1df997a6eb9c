"""The fly loop: newest frame -> decision -> commands, with the hover rules and the exit routine.

Safe by construction: the pilot commands motion only while every hold condition is clear, and
the moment one appears it sends a ``stop`` (and, in ``rc`` mode, a zero ``rc``) and announces it
in an event (code ``pilot_hold``) with the reason; it resumes when all clear (``pilot_resume``).
Hold conditions, all judged on this machine's monotonic clock:

- ``no_frame``: no camera sample arrived for ``frame_timeout_s`` (0.5 s);
- ``bad_frames``: samples arrive but none was usable (corrupt, wrong size, no depth) for 0.5 s;
- ``device_error``: depth or policy failed on the device (a CUDA error, out of memory) on the
  latest frame, at once (no 0.5 s wait): the frame is dropped, the vehicle told to stop, and the
  next frames are tried; the first one that goes through clears it. A CUDA error that does not
  clear keeps the vehicle hovering (stop repeated every ``keepalive_s``) until the operator or
  Ctrl-C lands it: never a crash mid-air;
- ``collision``: the vehicle reports a collision (the rising edge of the state's ``collided``, or
  a ``collision`` event), for ``collision_clear_s`` after the latest report, then the policy
  steers away (``--end-on-collision`` lands instead);
- ``vehicle_gone``: neither the ``sim`` nor the ``edge`` liveliness token is alive;
- ``operator``: an operator command was seen on ``cmd/operator``, or the vehicle said
  ``operator_latched``; until the operator's ``release``. The pilot sends nothing then (the
  operator is flying; the vehicle ignores the pilot anyway);
- ``not_flying``: in the flight phase, the vehicle reports that it is on the ground, or that it is
  descending in a landing it began itself (``State.landing_cause``: a failsafe such as the
  edge's ``pilot_lost``, a low battery; the pilot sends no move, and this hold no stop, into
  that descent). The text says why and what the pilot waits for: ``vehicle landed while the
  link was down (its own rule: pilot_lost): waiting for take-off (`gcs op takeoff` then `gcs op
  release`, or restart with --takeoff)`` after a link hold (``no_frame``/``vehicle_gone``)
  during which the edge landed it (after 5 s without a pilot), ``vehicle is landing ...`` when
  the link came back during the descent, the same hint when it landed otherwise or never took
  off; the hold's event and the flight summary carry the landing cause typed (``cause``); also
  one warning log line.

After a link loss (a router down, a cable out) the holds clear when frames and the vehicle's
liveliness are back: if the vehicle still flies, the pilot resumes on its own (``pilot_resume``),
no restart. It never takes off again by itself, ``--takeoff`` or not: ``--takeoff`` is one
take-off at start. A vehicle that landed by a failsafe landed because nobody was in control,
and people may have walked up to it since; lifting it again is a person's decision (``gcs op
takeoff``, then ``gcs op release`` hands control back to this pilot, which then flies on).

Publishes (keys from :class:`shared.keys.Keyspace`; every message stamped by one ``Sequencer``;
commands carry this run's random ``session``, so a restarted pilot's seq counts afresh and is
never taken for a replay of the previous run's):

- ``cmd/pilot``: commands (the key is the source); moves and ``stop`` carry ``ttl_ms = 1000``;
  this and every JSON key below with the encoding ``application/json``;
- ``decision``: :class:`shared.messages.Decision` per decision: ``action``, the 49 ``probs``,
  ``latency_ms`` with ``wait`` (frame arrival to processing start), ``decode``, ``depth``,
  ``view``, ``policy``, ``publish`` and ``total`` (frame arrival to command ``put``), ``mode``,
  ``frame_seq`` (the camera header's ``seq``), ``policy`` (its name) and, with the reflex
  (:mod:`gcs.pilot.reflex`), ``reflex``, ``policy_action``, ``turn_deg`` and ``clearance_m``;
- ``depth``: the 128x128 uint8 policy view as a grayscale PNG (encoding ``image/png``, 255 =
  nearest), attachment JSON ``{"v": 1, "width": 128, "height": 128, "frame_seq": n}``;
- ``heartbeat`` at ``heartbeat_hz`` (10 Hz) from its own thread, withheld when the fly loop has
  not ticked for ``loop_stall_s`` (a hung pilot must look absent to the edge's failsafe);
- ``event/pilot``: ``pilot_hold`` with the hold reason, ``pilot_resume``, ``pilot_start`` (take-off),
  ``pilot_exit``;
- the liveliness token ``alive/pilot`` (declared only after checking that no other pilot is alive).

Commands, heartbeats and events leave from one sender thread (:class:`shared.transport.EventSender`,
in order), so neither the fly loop nor the heartbeat waits on Zenoh. A heartbeat still queued one
period after it was made, or a command past its ttl (``land``, which has none: 3 s), is dropped
and counted (the summary's ``send_stale``), never delivered late: after a stall the vehicle sees
what is current, not a burst of old heartbeats that would say a hung pilot is alive.

Before waiting for the vehicle, :meth:`Pilot.run` runs depth and policy on ``warmup_frames``
dummy frames (:meth:`gcs.pilot.pipeline.Pipeline.warm_up`), so a GPU's one-off start-up costs are
paid on the ground; a failure there ends the run before take-off (exit reason ``warmup_failed``).

``step`` mode: ``cw``/``ccw`` then ``go``, each waiting for completion (see
:mod:`gcs.pilot.vehicle`); the next decision uses a frame that arrived after the last move
finished. ``rc`` mode: every ``rc_period_s`` one ``rc`` with ``ttl_ms = 1.5 x period`` decided on
the next frame to arrive, so a stalled pilot hovers the vehicle by the dead-man rule. The
reflex's turn in place is a lone ``cw``/``ccw`` in step mode and a yaw-only ``rc`` in rc mode.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import zenoh

from gcs.pilot.pipeline import Actor, Decided, Depth, FrameSlot, Pipeline, encode_view_png
from gcs.pilot.reflex import Reflex
from gcs.pilot.summary import PLOT_NAME, percentiles, plot_path, write_summary
from gcs.pilot.vehicle import MoveTracker, VehicleWatch
from shared.events import Cause, EventCode, HoldReason
from shared.grid import ActionGrid, RcCalibration
from shared.keys import Keyspace
from shared.messages import (
    Command,
    Decision,
    DropCounter,
    Event,
    GoCmd,
    Heartbeat,
    LandCmd,
    RcCmd,
    Sequencer,
    StopCmd,
    TakeoffCmd,
    ViewHeader,
    encode,
    new_session_id,
)
from shared.transport import EventSender, declare_alive, declare_control_publisher

log = logging.getLogger(__name__)

Motion = Literal["step", "rc"]
#: A command older than this on arrival is dropped by the vehicle (no flying a stale burst).
MOVE_TTL_MS = 1000
#: How long a command without a ttl (``land``) may wait in the pilot's send queue (a stall).
COMMAND_LIFE_S = 3.0
#: Holds that mean the link to the vehicle is (or was) down: no frames, no vehicle liveliness.
LINK_HOLDS = frozenset({"no_frame", "vehicle_gone"})
#: What the pilot waits for on the ground: it never takes off again by itself (module doc).
TAKEOFF_HINT = "waiting for take-off (`gcs op takeoff` then `gcs op release`, or restart with --takeoff)"
#: Refusals of a take-off that may pass (the edge's preflight: video or state a moment late; the
#: Tello's ``error busy``).
RETRIED_TAKEOFF_CAUSES = frozenset({"preflight", "busy"})
#: How often a take-off refused for such a reason is asked again (s).
TAKEOFF_RETRY_S = 1.0
#: Holds that stop motion but not decoding: only a frame that goes through can clear them.
DECODING_HOLDS = frozenset({"bad_frames", "device_error"})


@dataclass
class PilotConfig:
    """How the pilot flies. Times in seconds."""

    mode: Motion = "step"
    #: Take off first (if the vehicle is not flying); otherwise wait for someone else to.
    takeoff: bool = False
    #: Flight time after take-off; None = until Ctrl-C / SIGTERM.
    duration_s: float | None = None
    #: Where the summary JSON and the path plot go; None = nowhere.
    out_dir: Path | None = None
    #: rc mode: one decision held for this long (>= 0.4 s with the default grid and calibration).
    rc_period_s: float = 0.5
    rc_calibration: RcCalibration = field(default_factory=RcCalibration)
    frame_timeout_s: float = 0.5
    heartbeat_hz: float = 10.0
    #: The heartbeat is withheld when the loop has not ticked for this long (a hung pilot).
    loop_stall_s: float = 2.0
    vehicle_wait_s: float = 30.0
    takeoff_timeout_s: float = 20.0
    move_timeout_s: float = 10.0
    land_timeout_s: float = 15.0
    #: Hold this long after the latest collision report, then resume (the policy steers away).
    collision_clear_s: float = 2.0
    #: End the flight at the first collision (evaluation-style) instead of holding and resuming.
    end_on_collision: bool = False
    status_period_s: float = 1.0
    #: Repeat a stop this often while holding in the air (the Tello lands after 15 s of silence).
    keepalive_s: float = 5.0
    #: Dummy frames through depth and policy before take-off (GPU warm-up); 0 = none.
    warmup_frames: int = 3


@dataclass
class Hold:
    reason: HoldReason
    text: str
    since: float
    cleared: float | None = None
    #: For ``not_flying`` after a landing the vehicle side began itself: its ``State.landing_cause``.
    cause: Cause | None = None


class Pilot:
    """One flight. ``run()`` returns a process exit code (0 = flew and landed as asked)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keyspace,
        depth: Depth,
        actor: Actor,
        config: PilotConfig | None = None,
        grid: ActionGrid | None = None,
        stop: threading.Event | None = None,
        reflex: Reflex | None = None,
    ) -> None:
        self.cfg = config or PilotConfig()
        self.session = session
        self.keys = keys
        self.depth = depth
        self.actor = actor
        self.grid = grid or ActionGrid()
        self.stop = stop or threading.Event()
        #: A second Ctrl-C: stop waiting for the landing too (the land command has been sent).
        self.abort = threading.Event()
        self.exit_reason = ""
        # A session per run: the vehicle counts our seq afresh, so a restart is never a replay.
        self.session_id = new_session_id()
        self.seq = Sequencer()
        self.frame_drops = DropCounter("pilot frames", log)
        self.pipeline = Pipeline(depth, actor, self.frame_drops, reflex)
        self._pub_cmd = declare_control_publisher(session, keys.cmd("pilot"))
        self._pub_event = declare_control_publisher(session, keys.event("pilot"), express=False)
        # Zenoh's default QoS (DROP, data priority) as before; the encodings let recorders and
        # viewers tell the PNG view from the JSON decision without knowing the keys.
        self._pub_depth = session.declare_publisher(keys.depth(), encoding=zenoh.Encoding.IMAGE_PNG)
        self._pub_decision = session.declare_publisher(
            keys.decision(), encoding=zenoh.Encoding.APPLICATION_JSON
        )
        self._pub_hb = declare_control_publisher(session, keys.heartbeat())
        # One thread sends commands, heartbeats and events, in order, so neither the fly loop nor
        # the heartbeat ever waits on Zenoh; a heartbeat or command that outlived its use while
        # queued (a stall) is dropped and counted, never delivered late (EventSender).
        self.sender = EventSender(self._pub_cmd, "pilot control", maxlen=64)
        self.slot = FrameSlot(session, keys.camera(), self.frame_drops)
        self.watch = VehicleWatch(session, keys)
        #: Declared once no other pilot is seen (our own token would show in our own Presence).
        self._token: zenoh.LivelinessToken | None = None
        self._tick = time.monotonic()
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self.heartbeats = 0
        self._holds: dict[HoldReason, Hold] = {}
        #: The flight phase began (take-off done, or none asked): a vehicle on the ground is a hold.
        self._in_flight = False
        #: Seen flying since the flight phase began, and a link hold while it was.
        self._seen_flying = False
        self._link_lost_flying = False
        self._hold_causes: dict[HoldReason, Cause] = {}
        #: The last moment a link hold was seen (monotonic): a state that arrived before it is
        #: the vehicle as it was before the outage, and says nothing about it now.
        self._link_down_at = -math.inf
        self.hold_log: list[Hold] = []
        self._last_keepalive = 0.0
        self._last_good = time.monotonic()
        self._after_index = 0
        self._deciding = False
        self.decisions = 0
        self.commands = 0
        self.latency: dict[str, deque[float]] = {}
        self.estimate_m = 0.0
        self.took_off = False
        self.landed = False
        self.t_start = time.monotonic()
        self.t_fly: float | None = None
        self._status_at = 0.0
        self._status_marks = (time.monotonic(), 0, 0)
        self.started_utc = datetime.now(UTC).isoformat(timespec="seconds")

    # ------------------------------------------------------------------ publishing

    def _send(self, cmd: Command) -> None:
        cmd.session = self.session_id
        # Useful for its ttl (the vehicle drops it later anyway); a command without one (land)
        # for COMMAND_LIFE_S.
        life = (cmd.ttl_ms / 1000.0) if cmd.ttl_ms is not None else COMMAND_LIFE_S
        self.sender.send(encode(self.seq.stamp(cmd)), life_s=life, label=cmd.KIND)
        self.commands += 1

    def _event(
        self, code: EventCode, text: str, hold: HoldReason | None = None, cause: Cause | None = None
    ) -> None:
        ev = Event(code=code, text=text, origin="pilot", hold=hold, cause=cause)
        self.sender.send(encode(self.seq.stamp(ev)), publisher=self._pub_event, label="event")
        log.info("event %s: %s", code, text)

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.cfg.heartbeat_hz
        withheld = False
        while not self._hb_stop.wait(period):
            if time.monotonic() - self._tick > self.cfg.loop_stall_s:
                if not withheld:
                    log.error(
                        "pilot loop stalled for %.1f s: withholding the heartbeat", self.cfg.loop_stall_s
                    )
                withheld = True
                continue
            withheld = False
            # Useful for one period: the next one supersedes it (no late burst after a stall).
            self.sender.send(
                encode(self.seq.stamp(Heartbeat())), life_s=period, publisher=self._pub_hb, label="heartbeat"
            )
            self.heartbeats += 1

    def tick(self) -> None:
        """The fly loop's liveness tick (the heartbeat needs it) and the ~1 Hz status line."""
        self._tick = time.monotonic()
        if self._tick - self._status_at >= self.cfg.status_period_s:
            self._status()

    # ------------------------------------------------------------------ holds

    def _current_holds(self, now: float) -> dict[HoldReason, str]:
        cfg = self.cfg
        out: dict[HoldReason, str] = {}
        self._hold_causes.clear()
        latest = self.slot.latest()
        age = math.inf if latest is None else now - latest.arrival_ns / 1e9
        if age > cfg.frame_timeout_s:
            out["no_frame"] = (
                "no camera frame yet"
                if latest is None
                else f"no camera frame for {age:.2f} s (limit {cfg.frame_timeout_s} s)"
            )
        elif self._deciding and now - self._last_good > cfg.frame_timeout_s:
            out["bad_frames"] = (
                f"no usable camera frame for {now - self._last_good:.2f} s "
                f"({self.frame_drops.total} dropped so far: {dict(self.frame_drops.counts)})"
            )
        if self.pipeline.device_error is not None:
            out["device_error"] = self.pipeline.device_error
        if self.watch.in_collision(now, cfg.collision_clear_s):
            out["collision"] = "the vehicle reports a collision"
        if not self.watch.vehicle_alive():
            out["vehicle_gone"] = "vehicle liveliness (sim or edge) is gone"
        if self.watch.operator_latched:
            out["operator"] = f"{self.watch.operator_reason}: the operator has control until release"
        if out.keys() & LINK_HOLDS:
            self._link_down_at = now
            if self._seen_flying:
                self._link_lost_flying = True
        rec = self.watch.latest()
        # Only a state that arrived after the link came back may clear or decide a landing: the
        # camera often returns first, and the last state before the outage still says flying.
        fresh = rec is not None and rec.arrival > self._link_down_at
        if self._in_flight and rec is not None and fresh and not out.keys() & LINK_HOLDS:
            landing = rec.state.landing_cause
            if rec.state.flying and landing is None:
                self._seen_flying = True
                self._link_lost_flying = False
            elif landing is not None:
                # Typed by the vehicle side, so a pilot that was cut off while the land event went
                # out still names it, and holds through the descent instead of flying into it.
                when = " while the link was down" if self._link_lost_flying else ""
                what = "is landing" if rec.state.flying else "landed"
                out["not_flying"] = f"vehicle {what}{when} (its own rule: {landing}): {TAKEOFF_HINT}"
                self._hold_causes["not_flying"] = landing
            elif self._link_lost_flying:
                out["not_flying"] = f"vehicle landed while the link was down: {TAKEOFF_HINT}"
            elif self._seen_flying:
                out["not_flying"] = f"the vehicle landed (not by this pilot): {TAKEOFF_HINT}"
            else:
                out["not_flying"] = f"the vehicle is on the ground: {TAKEOFF_HINT}"
        return out

    def _update_holds(self) -> set[HoldReason]:
        """Refresh hold conditions, announce changes, stop the vehicle on a new one; returns them."""
        now = time.monotonic()
        current = self._current_holds(now)
        new = [r for r in current if r not in self._holds]
        # Stop first, announce second: the vehicle hears the stop as early as possible.
        # Not for the operator (flying) nor a landing under way (not_flying while still airborne:
        # the vehicle side is descending, and a stop must not get in its way).
        quiet = ("operator", "not_flying")
        if self.watch.flying() and any(r not in quiet for r in current):
            fresh = any(r not in quiet for r in new)
            if fresh or now - self._last_keepalive > self.cfg.keepalive_s:
                self._hover()
        if new and self.pipeline.reflex is not None:
            self.pipeline.reflex.forget()  # held (or taken over): it may move unseen by the reflex
        for r in new:
            h = Hold(r, current[r], now - self.t_start, cause=self._hold_causes.get(r))
            self._holds[r] = h
            self.hold_log.append(h)
            self._event("pilot_hold", f"{r}: {current[r]}", hold=r, cause=h.cause)
            if r == "not_flying":
                log.warning("%s", current[r])
        cleared = [r for r in self._holds if r not in current]
        for r in cleared:
            self._holds.pop(r).cleared = now - self.t_start
        if cleared and not current:
            self._event("pilot_resume", f"resuming: {', '.join(cleared)} cleared")
            self._last_good = now  # frames were not decoded while holding: don't count that as bad
        if "collision" in new and self.cfg.end_on_collision:
            self._finish("collision")
        return set(current)

    def _hover(self) -> None:
        self._last_keepalive = time.monotonic()
        if self.cfg.mode == "rc":
            self._send(RcCmd(ttl_ms=500))
        self._send(StopCmd(ttl_ms=MOVE_TTL_MS))

    def _finish(self, reason: str) -> None:
        if not self.exit_reason:
            self.exit_reason = reason
        self.stop.set()

    def _time_up(self) -> bool:
        t_fly, limit = self.t_fly, self.cfg.duration_s
        if limit is not None and t_fly is not None and time.monotonic() - t_fly >= limit:
            self._finish("duration")
        return self.stop.is_set()

    # ------------------------------------------------------------------ phases

    def _wait_vehicle(self) -> bool:
        log.info("waiting up to %.0f s for the vehicle (%s)", self.cfg.vehicle_wait_s, self.keys.base)
        deadline = time.monotonic() + self.cfg.vehicle_wait_s
        while not self.stop.is_set():
            self.tick()
            if self.watch.vehicle_alive() and self.watch.latest() is not None:
                break
            if time.monotonic() > deadline:
                log.error(
                    "no vehicle after %.0f s: no sim/edge liveliness or no state on %s "
                    "(check the Zenoh endpoints)",
                    self.cfg.vehicle_wait_s,
                    self.keys.state(),
                )
                self._finish("no_vehicle")
                return False
            time.sleep(0.02)
        if self.watch.other_pilot():
            log.error("another pilot is alive on %s: refusing to fly the same vehicle", self.keys.base)
            self._finish("other_pilot")
            return False
        self._token = declare_alive(self.session, self.keys, "pilot")
        return not self.stop.is_set()

    def _wait_settled(self, timeout_s: float, pred_flying: bool, cmd: Command | None = None) -> bool:
        """Wait for ``flying == pred_flying``; for a take-off also its end: the vehicle's
        ``takeoff`` event, or (no such event) the climb seen and then two still states. False at
        once when the vehicle refuses ``cmd``."""
        t0 = time.monotonic()
        tracker: MoveTracker | None = None
        while time.monotonic() - t0 < timeout_s:
            self.tick()
            if (self.stop.is_set() and pred_flying) or self.abort.is_set():
                return False
            if pred_flying and self.watch.operator_latched:
                log.error("no take-off: %s", self.watch.operator_reason)
                self._finish("operator")
                return False
            if cmd is not None and (answer := self.watch.outcome(cmd)) is not None and not answer.ok:
                return False
            rec = self.watch.latest()
            if rec is not None and rec.state.flying == pred_flying:
                if not pred_flying or self.watch.took_off_since(t0):
                    return True
                if tracker is None:
                    tracker = MoveTracker(t0, rec.index, no_motion_s=1.5)
                if tracker.feed(self.watch.states_after(tracker.after_index), time.monotonic()):
                    return True
            if not self.watch.vehicle_alive():
                return False
            time.sleep(0.02)
        return False

    def _takeoff(self) -> bool:
        """Take off once. A take-off the vehicle refuses for a passing reason (its preflight: no
        video or state for a moment, as on a loaded machine or while the stream starts) is asked
        again every :data:`TAKEOFF_RETRY_S` within ``takeoff_timeout_s``; any other refusal
        (battery, temperature, an operator) ends the flight at once, naming it."""
        if self.watch.flying():
            log.info("the vehicle is already flying: no take-off")
            return True
        self._event("pilot_start", "take-off")
        deadline = time.monotonic() + self.cfg.takeoff_timeout_s
        told = False
        while True:
            cmd = TakeoffCmd(ttl_ms=3000)
            self._send(cmd)
            if self._wait_settled(max(0.0, deadline - time.monotonic()), True, cmd):
                self.took_off = True
                return True
            if self.stop.is_set() or self.abort.is_set():
                return False
            answer = self.watch.outcome(cmd)
            refused = answer if answer is not None and not answer.ok else None
            if refused is not None and refused.cause == "already_flying" and self.watch.flying():
                log.info("the vehicle is already flying: no take-off")
                self.took_off = True
                return True
            retry = refused is not None and refused.cause in RETRIED_TAKEOFF_CAUSES
            if refused is not None and retry and time.monotonic() + TAKEOFF_RETRY_S < deadline:
                if not told:
                    log.warning(
                        "take-off refused (%s): %s; asking again every %.0f s for up to %.0f s",
                        refused.cause, refused.text, TAKEOFF_RETRY_S, self.cfg.takeoff_timeout_s,
                    )  # fmt: skip
                    told = True
                self.stop.wait(TAKEOFF_RETRY_S)
                continue
            if refused is not None:
                log.error("take-off refused by the vehicle (%s): %s", refused.cause or "-", refused.text)
            elif not self.watch.vehicle_alive():
                log.error("take-off failed: the vehicle is gone")
            else:
                log.error("take-off did not complete within %.0f s", self.cfg.takeoff_timeout_s)
            self._finish("takeoff_failed")
            return False

    def _land(self) -> None:
        if not self.watch.flying() or not self.watch.vehicle_alive():
            return
        if self.watch.operator_latched:
            log.warning("the operator has control: landing is theirs to do")
            return
        self._send(StopCmd(ttl_ms=MOVE_TTL_MS))
        self._send(LandCmd())
        self.landed = self._wait_settled(self.cfg.land_timeout_s, False)
        if self.landed:
            log.info("landed")
        else:
            log.error("the vehicle did not report landing within %.0f s", self.cfg.land_timeout_s)

    # ------------------------------------------------------------------ deciding

    def _record(self, d: Decided) -> None:
        for k, v in d.latency_ms.items():
            self.latency.setdefault(k, deque(maxlen=100_000)).append(v)

    def _publish_decision(self, d: Decided) -> None:
        self.decisions += 1
        self._record(d)
        r = d.reflex
        msg = Decision(
            action=d.action,
            probs=[round(float(p), 5) for p in d.probs],
            latency_ms={k: round(v, 3) for k, v in d.latency_ms.items()},
            mode=self.cfg.mode,
            frame_seq=d.frame_seq,
            policy=self.actor.name,
            reflex=r.kind if r is not None else "off",
            policy_action=d.policy_action if r is not None else None,
            turn_deg=r.turn_deg if r is not None else 0,
            # Capped: a window of "no return" reads 1e6 m (gcs.pilot.reflex).
            clearance_m=round(min(r.clearance_m, 1000.0), 3) if r is not None else None,
        )
        self._pub_decision.put(encode(self.seq.stamp(msg)))
        att = encode(ViewHeader(width=d.view_u8.shape[1], height=d.view_u8.shape[0], frame_seq=d.frame_seq))
        self._pub_depth.put(encode_view_png(d.view_u8), attachment=att)

    def _next_decision(self, wait_fresh: bool) -> Decided | None:
        """Decide on the next usable frame newer than the last one used (None: hold or stop)."""
        if wait_fresh:
            latest = self.slot.latest()
            self._after_index = max(self._after_index, latest.index if latest else 0)
        self._deciding = True
        self._last_good = time.monotonic()
        try:
            return self._decide_loop()
        finally:
            self._deciding = False

    def _decide_loop(self) -> Decided | None:
        while not self._time_up():
            self.tick()
            # bad_frames and device_error hold motion but not decoding: only a usable frame clears them.
            if self._update_holds() - DECODING_HOLDS:
                # Not decoding while held: the bad-frame clock must not run, and the decision
                # after the hold must use a frame that arrived after it ended.
                self._last_good = time.monotonic()
                latest = self.slot.latest()
                self._after_index = max(self._after_index, latest.index if latest else 0)
                time.sleep(0.01)
                continue
            if not self.watch.flying():
                # On the ground, between two state updates (the not_flying hold says it in words).
                time.sleep(0.02)
                continue
            frame = self.slot.take_newer(self._after_index, 0.05)
            if frame is None:
                continue
            self._after_index = frame.index
            d = self.pipeline.decide(frame)
            if d is not None:
                self._last_good = time.monotonic()
                if self._holds.keys() - DECODING_HOLDS:
                    continue  # a hold began while this frame was decoded
                if self._holds.keys() & DECODING_HOLDS:
                    self._update_holds()  # announces the resume before the next command
                return d
        return None

    def _stamp_publish(self, d: Decided) -> None:
        now = time.monotonic_ns()
        d.latency_ms["publish"] = (now - d.frame.arrival_ns) / 1e6 - sum(d.latency_ms.values())
        d.latency_ms["total"] = (now - d.frame.arrival_ns) / 1e6

    # ------------------------------------------------------------------ the two modes

    def _wait_move(self, cmd: Command) -> bool:
        """Wait for the move's completion; False if interrupted (hold, stop) or timed out."""
        sent = time.monotonic()
        tracker = MoveTracker(sent, self.watch.state_index)
        while time.monotonic() - sent < self.cfg.move_timeout_s:
            self.tick()
            if self._time_up():
                return False
            if self._update_holds():
                return False
            outcome = self.watch.outcome(cmd)
            if outcome is not None:
                if not outcome.ok:
                    log.warning("vehicle refused %s: %s", cmd.KIND, outcome.text)
                    self._settle()
                return outcome.ok
            done = tracker.feed(self.watch.states_after(tracker.after_index), time.monotonic())
            if done and not self.watch.acknowledges:
                return True
            time.sleep(0.01)
        log.warning("move %s did not complete within %.1f s: stopping", cmd.KIND, self.cfg.move_timeout_s)
        self._hover()
        return False

    def _settle(self, timeout_s: float = 1.5) -> None:
        """After a refused move: let whatever the vehicle is still doing end (no rapid re-sending)."""
        t0 = time.monotonic()
        tracker = MoveTracker(t0, self.watch.state_index, no_motion_s=0.0)
        while time.monotonic() - t0 < timeout_s and not self._time_up():
            self.tick()
            if tracker.feed(self.watch.states_after(tracker.after_index), time.monotonic()):
                return
            time.sleep(0.02)

    def _fly_step(self) -> None:
        while not self._time_up():
            d = self._next_decision(wait_fresh=True)
            if d is None:
                break
            rec = self.watch.latest()
            height = rec.state.height_cm if rec is not None else None
            turn = d.reflex.turn_deg if d.reflex is not None else 0
            # The reflex's turn in place is a lone cw/ccw: no forward step.
            cmds = self.grid.turn_commands(turn) if turn else self.grid.step_commands(d.action, height)
            self._send(cmds[0])
            self._stamp_publish(d)
            self._publish_decision(d)
            climb_m: float | None = None
            for i, cmd in enumerate(cmds):
                if i > 0:
                    self._send(cmd)
                if not self._wait_move(cmd):
                    break
                if isinstance(cmd, GoCmd):
                    self.estimate_m += math.hypot(cmd.x, cmd.y) / 100.0
                    climb_m = cmd.z / 100.0
            else:
                if self.pipeline.reflex is not None:
                    # Every command completed: its memory may count the move, with the climb sent.
                    self.pipeline.reflex.flown(climb_m)
            # The next decision must see the world after this move: skip frames taken during it.
            self.slot.skip_all()

    def _fly_rc(self) -> None:
        period = self.cfg.rc_period_s
        while not self._time_up():
            d = self._next_decision(wait_fresh=True)
            if d is None:
                break
            turn = d.reflex.turn_deg if d.reflex is not None else 0
            if turn:
                rc = self.grid.turn_rc(turn, period, self.cfg.rc_calibration)
            else:
                rc = self.grid.rc_command(d.action, period, self.cfg.rc_calibration)
            self._send(rc)
            sent = time.monotonic()
            self._stamp_publish(d)
            self._publish_decision(d)
            if not turn:
                self.estimate_m += self.grid.decode(d.action).forward_cm / 100.0
            # Hold the command for one period, still watching for holds.
            while time.monotonic() - sent < period and not self._time_up():
                self.tick()
                if self._update_holds():
                    break
                time.sleep(0.01)

    # ------------------------------------------------------------------ status and summary

    def _status(self) -> None:
        now = time.monotonic()
        t0, _, fr0 = self._status_marks
        dt = max(now - t0, 1e-6)
        fps = (self.slot.received - fr0) / dt
        self._status_marks = (now, self.decisions, self.slot.received)
        self._status_at = now
        tot = list(self.latency.get("total", ()))[-50:]
        p = percentiles(tot)
        rec = self.watch.latest()
        st = "no state" if rec is None else ("flying" if rec.state.flying else "landed")
        holds = ",".join(self._holds) or "-"
        lat = "-" if p["p50"] is None else f"{p['p50']:.0f}/{p['p99']:.0f}ms"
        # Fits 80 columns after "status: ". Decisions are counted since take-off: in step mode one
        # decision waits for its move (1-2 s), so a per-second rate would flicker between 0 and 1.
        flown = max(now - self.t_fly, 1e-6) if self.t_fly is not None else None
        rate = "" if flown is None else f" ({self.decisions / flown:.1f}/s)"
        dist = self.watch.total_m if rec is not None and rec.state.pose_m is not None else self.estimate_m
        log.info(
            "status: t=%.0fs %.0ffps dec %d%s lat %s dist %.1fm coll %d drop %d %s hold %s",
            now - self.t_start,
            fps,
            self.decisions,
            rate,
            lat,
            dist,
            self.watch.collisions,
            self.frame_drops.total,
            st,
            holds,
        )

    def summary(self) -> dict[str, Any]:
        acc = self.watch.account
        has_pose = bool(self.watch.path)
        lat = {k: percentiles(v) for k, v in self.latency.items()}
        return {
            "v": 1,
            "vehicle": self.keys.vehicle,
            "started_utc": self.started_utc,
            "policy": self.actor.name,
            "depth": self.depth.name,
            "mode": self.cfg.mode,
            "exit_reason": self.exit_reason or "stopped",
            "duration_s": round(time.monotonic() - self.t_start, 2),
            "flight_s": None if self.t_fly is None else round(time.monotonic() - self.t_fly, 2),
            "took_off": self.took_off,
            "landed": self.landed,
            "distance_m": round(self.watch.total_m, 3) if has_pose else None,
            "safe_flight_m": round(acc.safe_flight_m, 3) if has_pose else None,
            "progress_m": round(acc.max_reach_m, 3) if has_pose else None,
            "area_m2": round(acc.area_m2, 2) if has_pose else None,
            "distance_estimate_m": round(self.estimate_m, 3),
            "distance_estimate_note": "sum of commanded forward steps that completed (no pose needed)",
            "collisions": self.watch.collisions,
            "collision_xy": [[round(x, 3), round(y, 3)] for x, y in self.watch.collision_xy],
            "decisions": self.decisions,
            "commands": self.commands,
            "heartbeats": self.heartbeats,
            # Commands and heartbeats dropped in the send queue, not sent late, after a stall.
            "send_stale": dict(self.sender.stale_by),
            "send_dropped": self.sender.dropped,
            "frames": {
                "received": self.slot.received,
                "processed": self.pipeline.processed,
                "dropped_bad": self.frame_drops.total,
                "dropped_by_kind": dict(self.frame_drops.counts),
                "skipped_stale": self.slot.overwritten,
            },
            "latency_ms": lat,
            # What the reflex did (pass/veto/turn/forced counts); None: flown without one.
            "reflex": None if self.pipeline.reflex is None else dict(self.pipeline.reflex.counts),
            "holds": [
                {
                    "reason": h.reason,
                    "text": h.text,
                    "at_s": round(h.since, 2),
                    "cleared_s": None if h.cleared is None else round(h.cleared, 2),
                    "cause": h.cause,
                }
                for h in self.hold_log
            ],
            "plot": None,
        }

    def write_outputs(self) -> dict[str, Any]:
        s = self.summary()
        if self.cfg.out_dir is not None:
            png = plot_path(
                self.watch.path,
                self.watch.collision_xy,
                self.cfg.out_dir / PLOT_NAME,
                title=f"{self.keys.vehicle}: {self.actor.name} + {self.depth.name}, {self.cfg.mode} mode",
                outline=self.watch.outline,
            )
            s["plot"] = None if png is None else str(png)
            path = write_summary(self.cfg.out_dir, s)
            log.info("summary: %s%s", path, f", plot: {png}" if png else " (no pose: no plot)")
        return s

    # ------------------------------------------------------------------ entry point

    def start_heartbeat(self) -> None:
        """The heartbeat thread (``run`` starts it; stopped by ``close``)."""
        if self._hb_thread is None:
            self.tick()
            self._hb_thread = threading.Thread(
                target=self._heartbeat_loop, name="pilot-heartbeat", daemon=True
            )
            self._hb_thread.start()

    def warm_up(self) -> bool:
        """Depth and policy on dummy frames before anything flies (see the module doc)."""
        if self.cfg.warmup_frames <= 0:
            return True
        try:
            ms = self.pipeline.warm_up(self.cfg.warmup_frames)
        except Exception as e:
            log.error("warm-up failed, not flying: %s: %s", type(e).__name__, e)
            self._finish("warmup_failed")
            return False
        log.info("warm-up: %d dummy frames through depth and policy in %.0f ms", self.cfg.warmup_frames, ms)
        return True

    def run(self) -> int:
        # Before the heartbeat starts: a long first GPU call must not read as a stalled loop.
        warm = self.warm_up()
        self.start_heartbeat()
        assert self._hb_thread is not None
        try:
            if warm and self._wait_vehicle():
                if self.cfg.takeoff:
                    self._takeoff()
                if not self.stop.is_set():
                    self.t_fly = time.monotonic()
                    self._in_flight = True
                    log.info(
                        "flying: %s policy, %s depth, %s mode",
                        self.actor.name,
                        self.depth.name,
                        self.cfg.mode,
                    )
                    if self.cfg.mode == "step":
                        self._fly_step()
                    else:
                        self._fly_rc()
        except Exception:
            log.exception("pilot failed")
            self.exit_reason = self.exit_reason or "error"
        finally:
            self._land()
            self._status()
            self._event("pilot_exit", f"pilot exiting: {self.exit_reason or 'stopped'}")
            self._hb_stop.set()
            self._hb_thread.join(2.0)
        return 0 if self.exit_reason in ("duration", "signal", "stopped", "", "collision") else 1

    def close(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(2.0)
        self.sender.close(1.0)
        self.slot.close()
        self.watch.close()
        if self._token is not None:
            self._token.undeclare()
