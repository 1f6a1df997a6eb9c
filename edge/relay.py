"""The edge relay: Zenoh ``cmd/<source>`` -> validated Tello commands; Tello state/video -> Zenoh; failsafes.

Threads (none blocks a Zenoh callback):
- Zenoh callbacks decode and validate commands, then send ``rc`` and ``emergency`` at once and hand
  everything else to one of two workers: *urgent* (land, stop, failsafe actions: they take over the
  reply slot of a move in flight) and *normal* (takeoff, moves, go: one at a time, newest pending
  wins, no backlog of stale moves);
- the state receiver parses each datagram, publishes ``state`` and runs the per-state rules;
- the video receiver decodes and publishes JPEG (see :mod:`edge.video`);
- the link keeper enters SDK mode (``command``, then ``rc 0 0 0 0``, then ``streamon``) and
  re-enters it when the link returns;
- the video watchdog rebuilds the video receiver and re-sends ``streamon`` when no video came for
  ``video_stall_s`` while state still arrives (with backoff; ``video_restart``, then ``video_back``);
- :meth:`Edge.run` ticks the periodic rules at 20 Hz (pilot presence, rc ttl, keep-alive, flight time).

All safety timing uses this host's monotonic clock (time since arrival), never a remote wall clock.
No safety path waits on Zenoh: a failsafe acts on the drone first and announces after; events
leave through an ``EventSender`` (its own thread, a bounded queue), and state and video are
published with DROP congestion control, so a frozen subscriber (a recorder on a sleeping laptop)
costs only itself. Every Zenoh callback is wrapped by ``shared.transport.safe_callback``.
Events are typed (``shared.events``) and the same as the simulator's for the same situations:
``accepted`` when a command is sent to the drone (not for ``rc``), ``completed`` when the Tello says
``ok`` (for take-off, landing and moves only when they end), ``refused`` with a cause (the Tello's
error replies mapped by ``shared.events.tello_cause``), ``interrupted``; each names the command
it answers by source, session and seq, so the pilot ends a step on its own move's answer.
Admission (source = key, freshness, seq per session, the operator latch) is
``shared.arbiter.CommandGate``, as in the simulator.

An edge started under a flying drone (the previous one was killed in flight) takes it over without
a take-off: its first ``rc 0 0 0 0`` stops sticks the dead edge left held, and a drone that reads
airborne (``h`` and ``tof``) for ``takeover_s`` before this edge ever saw it on the ground is
reported flying, hovered, and flown by the pilot's commands at once; ``takeoff`` is never sent to
a drone that flies or reads airborne (refused ``already_flying``). If no edge comes back, the
Tello's own rule lands it 15 s after the last command it received.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from edge.failsafe import Action, DistanceEstimate, FailsafeConfig, Failsafes, Verdict, bound_rc
from edge.tello import (
    StateParseError,
    StateReceiver,
    SupersededError,
    TelloClient,
    TelloConfig,
    TelloError,
    TelloTimeoutError,
    state_from_fields,
)
from edge.video import AccessUnit, VideoReceiver
from shared.arbiter import CommandGate
from shared.camera import STREAM_JPEG_QUALITY, encode_jpeg
from shared.events import Cause, EventCode, Note, RateLimit, tello_cause
from shared.keys import Keyspace
from shared.messages import (
    AnyCommand,
    CameraHeader,
    Command,
    DropCounter,
    EmergencyCmd,
    GoCmd,
    Heartbeat,
    LandCmd,
    MessageError,
    MoveCmd,
    RcCmd,
    ReleaseCmd,
    Sequencer,
    StopCmd,
    TakeoffCmd,
    decode_command,
    decode_heartbeat,
    encode,
    event_of,
)
from shared.transport import (
    EventSender,
    MessageInbox,
    declare_alive,
    declare_event_sender,
    declare_telemetry_publisher,
    safe_callback,
    sample_sent_ns,
)

log = logging.getLogger(__name__)


@dataclass
class EdgeConfig:
    tello: TelloConfig = field(default_factory=TelloConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    #: Ask the drone for video (streamon) and relay it; without it (--no-video) a takeoff needs no
    #: video either.
    video: bool = True
    #: JPEG quality of the relayed frames (1..100).
    jpeg_quality: int = STREAM_JPEG_QUALITY
    #: Address to bind the state and video sockets on.
    bind_ip: str = field(default="0.0.0.0", metadata={"metavar": "IP"})
    #: Longest wait for takeoff/land acknowledgements (s).
    takeoff_timeout_s: float = 20.0
    #: At most this many rejection events per second (a malformed flood must not flood events).
    max_reject_events_hz: float = 5.0
    #: No video datagram for this long (or no picture for 4x as long) while state arrives: rebuild
    #: the video receiver and re-send streamon (s; 0 switches the watchdog off) ...
    video_stall_s: float = 1.0
    #: ... again after 2x, 4x ... that time while video stays away, never more than this apart (s).
    video_restart_max_s: float = 4.0
    #: A new edge whose drone reads airborne this long, before it ever read it on the ground,
    #: takes it over as flying (s); afterwards (it was seen on the ground) 1 s is needed.
    takeover_s: float = 0.25


def move_timeout_s(cmd: MoveCmd | GoCmd) -> float:
    """How long a move may take before we stop waiting (it is never re-sent after that)."""
    if isinstance(cmd, GoCmd):
        dist = (cmd.x**2 + cmd.y**2 + cmd.z**2) ** 0.5
        return 5.0 + dist / cmd.speed * 1.5
    if cmd.deg is not None:
        return 5.0 + cmd.deg / 60.0
    return 5.0 + (cmd.cm or 0) / 30.0


def _climb_cm(cmd: AnyCommand) -> float:
    if isinstance(cmd, MoveCmd) and cmd.op == "up":
        return float(cmd.cm or 0)
    if isinstance(cmd, GoCmd):
        return float(cmd.z)
    if isinstance(cmd, RcCmd):
        return float(cmd.ud)
    return 0.0


def _airborne(h_cm: float, tof_cm: float) -> bool:
    """What the Tello's state says of flight: height and time-of-flight range both off the floor."""
    return h_cm > 20 and tof_cm > 30


JobHandler = Callable[[AnyCommand], None]


class _Worker:
    """One thread running one job at a time; a new job replaces a pending one (newest wins)."""

    def __init__(self, name: str, on_replaced: JobHandler | None = None) -> None:
        self._cond = threading.Condition()
        self._job: AnyCommand | None = None
        self._stop = False
        self.on_replaced = on_replaced
        self.handler: JobHandler | None = None
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, job: AnyCommand) -> None:
        with self._cond:
            old = self._job
            self._job = job
            self._cond.notify()
        if old is not None and self.on_replaced is not None:
            self.on_replaced(old)

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(2.0)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                job, self._job = self._job, None
            assert self.handler is not None and job is not None
            try:
                self.handler(job)
            except Exception:
                log.exception("command worker failed on %s", job)


class Edge:
    """The relay for one vehicle. ``start()``, then ``run(stop)`` until ``stop`` is set, then ``close()``."""

    def __init__(self, session: zenoh.Session, keys: Keyspace, config: EdgeConfig | None = None) -> None:
        self.session = session
        self.keys = keys
        self.config = config or EdgeConfig()
        self.client = TelloClient(self.config.tello)
        self.rules = Failsafes(self.config.failsafe)
        self.distance = DistanceEstimate()
        self.drops = DropCounter("edge cmd", log)
        self.gate = CommandGate()
        self._seq_state = Sequencer()
        self._seq_event = Sequencer()
        self._lock = threading.RLock()
        self._rc_deadline: float | None = None
        self._rc_nonzero = False
        self._flying = False
        #: Why this edge began the current landing by itself (State.landing_cause), until a take-off.
        self._landing_cause: Cause | None = None
        self._sdk_ready = threading.Event()
        self._stop = threading.Event()
        self._refusals = RateLimit(self.config.max_reject_events_hz)
        self._ground_since: float | None = None
        self._rc_sticks: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._air_since: float | None = None
        #: This edge has seen the drone on the ground (or flown it): airborne needs the full 1 s.
        self._ground_seen = False
        self._taking_off = False
        #: When video became expected (streamon answered); None while the link is down.
        self._video_since: float | None = None
        self.video_restarts = 0
        self._scaled_said = -1e9
        self.state_rx = StateReceiver(self.config.tello.state_port, self.config.bind_ip, self.config.tello.ip)
        self.video_rx: VideoReceiver | None = None
        self.frames_published = 0
        self._urgent = _Worker("edge-urgent")
        self._normal = _Worker("edge-normal", on_replaced=self._replaced)
        self._urgent.handler = self._do_command
        self._normal.handler = self._do_command
        self._subs: list[zenoh.Subscriber] = []
        self._hb_inbox: MessageInbox | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._events: EventSender | None = None

    # ------------------------------------------------------------ lifecycle

    def start(self) -> Edge:
        s = self.session
        self._pub_state = declare_telemetry_publisher(s, self.keys.state(), zenoh.Encoding.APPLICATION_JSON)
        # Events leave from their own thread: a BLOCK put from the state thread once delayed the
        # failsafe's rc 0 0 0 0 by up to 5 s behind a frozen subscriber.
        self._events = declare_event_sender(s, self.keys.event("edge"), "edge events")
        self._pub_camera = declare_telemetry_publisher(
            s, self.keys.camera(), zenoh.Encoding.IMAGE_JPEG, express=True
        )
        self.client.open()
        self.state_rx.callbacks.append(self._on_state)
        self.state_rx.start()
        if self.config.video:
            self.video_rx = VideoReceiver(
                self.config.tello.video_port,
                self.config.bind_ip,
                sink=self._publish_frame,
                source_ip=self.config.tello.ip,
            )
            self.video_rx.start()
        self._urgent.start()
        self._normal.start()
        self._subs.append(s.declare_subscriber(self.keys.cmd_any(), safe_callback(self._on_cmd, self.drops)))
        self._hb_inbox = MessageInbox(
            s, self.keys.heartbeat(), decode_heartbeat, self._on_heartbeat, self.drops, "heartbeat_"
        )
        self._subs.append(
            s.liveliness().declare_subscriber(
                self.keys.alive_any(), safe_callback(self._on_alive, self.drops, "alive_"), history=True
            )
        )
        self._token = declare_alive(s, self.keys, "edge")
        self._keeper = threading.Thread(target=self._keep_link, name="edge-link", daemon=True)
        self._keeper.start()
        self._video_watch: threading.Thread | None = None
        if self.video_rx is not None and self.config.video_stall_s > 0:
            self._video_watch = threading.Thread(
                target=self._watch_video, name="edge-video-watch", daemon=True
            )
            self._video_watch.start()
        log.info(
            "edge up: Tello %s:%d, state :%d, video :%s, keys %s/**",
            self.config.tello.ip,
            self.config.tello.cmd_port,
            self.config.tello.state_port,
            self.config.tello.video_port if self.config.video else "off",
            self.keys.base,
        )
        return self

    def close(self) -> None:
        self._stop.set()
        if self._flying:
            # Leaving while flying: land rather than let the drone drift until its 15 s auto-land.
            # Queued, not published here: the event never delays the land, which waits for its
            # reply below (announcing after that would tell observers 5 s late).
            self._landing_cause = "shutdown"
            self._event("land", "edge shutting down while flying -> land", "shutdown")
            try:
                self.client.command("land", 5.0, urgent=True)
            except (TelloError, TelloTimeoutError, SupersededError, OSError) as e:
                log.warning("land on shutdown: %s", e)
        if self._events is not None:
            # The last events (the landing above) get a second to leave, never more.
            self._events.close(1.0)
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._hb_inbox is not None:
            self._hb_inbox.close()
            self._hb_inbox = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._urgent.stop()
        self._normal.stop()
        if getattr(self, "_keeper", None) is not None:
            self._keeper.join(2.0)
        if getattr(self, "_video_watch", None) is not None:
            assert self._video_watch is not None
            self._video_watch.join(3.0)
        if self.video_rx is not None:
            self.video_rx.stop()
        self.state_rx.stop()
        self.client.close()

    def run(self, stop: threading.Event, period_s: float = 0.05) -> None:
        """The periodic rules until ``stop`` is set."""
        while not stop.wait(period_s):
            self.tick()

    @property
    def flying(self) -> bool:
        return self._flying

    # ------------------------------------------------------------ events

    def _event(
        self, code: EventCode, text: str, cause: Cause | None = None, cmd: Command | None = None
    ) -> None:
        self._announce(Note(code, text, cause), cmd)

    def _announce(self, note: Note, cmd: Command | None = None) -> None:
        # event_of answers nobody for an internal command (a failsafe's stop or land: no source).
        ev = self._seq_event.stamp(event_of(note, "edge", cmd))
        warn = note.code in ("hover", "land", "emergency", "error", "collision", "link_lost", "interrupted")
        log.log(logging.WARNING if warn else logging.INFO, "event %s: %s", note.code, note.text)
        if self._events is not None:
            # Never blocks: a full queue drops its oldest event (counted), not this thread's time.
            self._events.send(encode(ev))

    def _reject(self, cause: Cause, text: str, cmd: Command | None = None) -> None:
        """Count a refusal and announce it (rate-limited: a flood must not flood events back)."""
        self.drops.drop(cause, text)
        if self._refusals.allow():
            self._event("refused", text, cause, cmd)

    def _replaced(self, old: AnyCommand) -> None:
        self._reject("superseded", f"{old.KIND} dropped: a newer command arrived before it was sent", old)

    # ------------------------------------------------------------ Zenoh inputs

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            role = self.keys.role_of(key)
        except ValueError:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        now = time.monotonic()
        if role == "pilot":
            with self._lock:
                self.rules.pilot.set_alive(alive, now)
            log.info("pilot liveliness %s", "up" if alive else "gone")
        elif role == "operator":
            with self._lock:
                self.rules.operator_loss.watch.set_alive(alive, now)
            log.info("operator liveliness %s", "up" if alive else "gone")

    def _on_heartbeat(self, _beat: Heartbeat, _sample: zenoh.Sample) -> None:
        with self._lock:
            self.rules.pilot.heartbeat(time.monotonic())

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        arrival = time.time_ns()
        source = self.keys.cmd_source(str(sample.key_expr))
        if source is None:
            self.drops.drop("unknown_source", f"command on {sample.key_expr}")
            return
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except MessageError as e:
            self._reject(e.kind, f"invalid command on cmd/{source}: {e.reason}")  # type: ignore[arg-type]
            return
        self.handle(cmd, source, arrival, sample_sent_ns(sample))

    def handle(self, cmd: AnyCommand, source: str, arrival_ns: int, sent_ns: int | None = None) -> None:
        """Admit, arbitrate and dispatch one decoded command that came on ``cmd/<source>``."""
        adm = self.gate.admit(cmd, source, arrival_ns, sent_ns)
        cmd.source = source  # type: ignore[assignment]  # answers name the key's source
        for note in adm.notes:
            self._announce(note)
        if not adm.ok:
            assert adm.cause is not None
            self._reject(adm.cause, adm.text, cmd)
            return
        if adm.released:
            with self._lock:
                # The pilot takes over from now: its silence before this does not count.
                self.rules.pilot_loss.released(time.monotonic())
        if isinstance(cmd, EmergencyCmd):
            # Any source, ahead of everything: motors off now, announced after.
            self.client.emergency()
            self._set_flying(False)
            self._event("emergency", f"emergency from {source}: motors stopped")
            self._event("accepted", "emergency sent", cmd=cmd)
            self._event("completed", "ok emergency", cmd=cmd)
            return
        if isinstance(cmd, ReleaseCmd):
            self._event("accepted", "release accepted", cmd=cmd)
            self._event("completed", "ok release", cmd=cmd)
            return
        if not self._sdk_ready.is_set() and not isinstance(cmd, LandCmd):
            self._reject("link_down", f"{cmd.KIND} refused: the drone link is down", cmd)
            return
        if self.rules.above_ceiling and _climb_cm(cmd) > 0:
            why = f"{cmd.KIND} refused: above the height envelope, climbing not allowed"
            self._reject("envelope", why, cmd)
            return
        ceiling = self.config.failsafe.max_height_cm
        if ceiling > 0 and isinstance(cmd, MoveCmd | GoCmd) and _climb_cm(cmd) > 0:
            h = self._height_cm()
            if h is not None and h + _climb_cm(cmd) > ceiling:
                to = h + _climb_cm(cmd)
                why = f"{cmd.KIND} refused: would climb to {to:.0f} cm, envelope {ceiling:.0f} cm"
                self._reject("envelope", why, cmd)
                return
        if isinstance(cmd, RcCmd):
            self._send_rc(cmd)
            return
        if isinstance(cmd, TakeoffCmd):
            if self._flying or self._reads_airborne():
                # Never a takeoff to a flying drone (a restarted edge under one takes it over instead).
                self.drops.drop("already_flying", "takeoff while flying")
                self._event("refused", "takeoff refused: the drone is flying", "already_flying", cmd)
                return
            reasons = self.preflight()
            if reasons:
                # Not rate-limited: an operator must always hear why the drone will not take off.
                self.drops.drop("preflight", "; ".join(reasons))
                self._event("refused", "takeoff refused: " + "; ".join(reasons), "preflight", cmd)
                return
        elif not isinstance(cmd, LandCmd | StopCmd) and not self._flying:
            self._reject("not_flying", f"{cmd.KIND} refused: not flying", cmd)
            return
        self._event("accepted", f"{cmd.KIND} accepted", cmd=cmd)
        if isinstance(cmd, LandCmd | StopCmd):
            self._urgent.submit(cmd)
        else:
            self._normal.submit(cmd)

    @property
    def operator_latched(self) -> bool:
        return self.gate.operator_latched

    # ------------------------------------------------------------ commands to the drone

    def _send_rc(self, cmd: RcCmd) -> None:
        (lr, fb, ud, yaw), scaled = bound_rc(cmd.lr, cmd.fb, cmd.ud, cmd.yaw, self.config.failsafe.rc_max)
        if scaled:
            # Not a different manoeuvre (same direction, slower), but never silent: said every 5 s.
            now = time.monotonic()
            if now - self._scaled_said > 5.0:
                self._scaled_said = now
                lim = self.config.failsafe.rc_max
                self._event(
                    "rc_scaled", f"rc ({cmd.lr}, {cmd.fb}, {cmd.ud}, {cmd.yaw}) scaled to |stick| <={lim}"
                )
        try:
            self.client.rc(lr, fb, ud, yaw)
        except OSError as e:
            self._reject("send_failed", f"rc not sent: {e}", cmd)
            return
        with self._lock:
            self._rc_nonzero = any((lr, fb, ud, yaw))
            self._rc_deadline = time.monotonic() + (cmd.ttl_ms or 500) / 1000.0
            self._rc_sticks = (lr, fb, ud, yaw)

    def hover(self, reason: str, cause: Cause | None = None) -> None:
        """Stop commanded motion now: ``rc 0 0 0 0`` (no reply to wait for), then say so."""
        self._hover_now()
        self._event("hover", reason, cause)

    def _hover_now(self) -> None:
        with self._lock:
            self._rc_nonzero = False
            self._rc_deadline = None
            self._rc_sticks = (0, 0, 0, 0)
        try:
            self.client.rc(0, 0, 0, 0)
        except OSError as e:
            log.warning("hover not sent: %s", e)
        if self.client.busy:
            # Sticks may not interrupt an SDK move on the drone; "stop" does ("works at any time").
            self._urgent.submit(StopCmd())

    def land(self, reason: str, cause: Cause | None = None) -> None:
        """A landing this edge begins by itself (a failsafe): telemetry names ``cause`` until a take-off."""
        with self._lock:
            if cause is not None and self._landing_cause is None:
                self._landing_cause = cause
        self._urgent.submit(LandCmd())
        log.warning("landing: %s", reason)

    def _set_flying(self, flying: bool) -> None:
        now = time.monotonic()
        with self._lock:
            was = self._flying
            self._flying = flying
            if flying and not was:
                self.rules.takeoff(now)
                self._ground_since = None
                self._landing_cause = None
            elif not flying and was:
                self.rules.landed()
                self._rc_deadline = None
                self._rc_nonzero = False

    def _do_command(self, cmd: AnyCommand) -> None:
        text: str
        timeout: float
        urgent = False
        if isinstance(cmd, TakeoffCmd):
            text, timeout = "takeoff", self.config.takeoff_timeout_s
        elif isinstance(cmd, LandCmd):
            text, timeout, urgent = "land", self.config.takeoff_timeout_s, True
        elif isinstance(cmd, StopCmd):
            text, timeout, urgent = "stop", 3.0, True
            with self._lock:
                self._rc_nonzero = False
                self._rc_deadline = None
        elif isinstance(cmd, MoveCmd | GoCmd):
            text, timeout = cmd.sdk(), move_timeout_s(cmd)
        else:
            return
        t0 = time.monotonic()
        if isinstance(cmd, TakeoffCmd):
            self._taking_off = True
        try:
            self.client.command(text, timeout, urgent=urgent)
        except TelloError as e:
            self._event("refused", f"{text!r} refused by the drone: {e.reply}", tello_cause(e.reply), cmd)
            return
        except TelloTimeoutError:
            why = f"no reply to {text!r} in {timeout:.0f} s (not re-sent)"
            self._event("interrupted", why, "timeout", cmd)
            if isinstance(cmd, TakeoffCmd):
                h = self._height_cm()
                if h is not None and h > 20:
                    self._set_flying(True)
            return
        except SupersededError:
            self._event("interrupted", f"{text!r} interrupted by an urgent command", "superseded", cmd)
            return
        except OSError as e:
            self._event("refused", f"{text!r} not sent: {e}", "send_failed", cmd)
            return
        finally:
            if isinstance(cmd, TakeoffCmd):
                self._taking_off = False
        dt = time.monotonic() - t0
        if isinstance(cmd, TakeoffCmd):
            self._set_flying(True)
            self._event("took_off", f"took off ({dt:.1f} s)")
        elif isinstance(cmd, LandCmd):
            self._set_flying(False)
            self._event(
                "landed",
                f"landed; estimated distance {self.distance.integrated_m:.1f} m (integrated velocity), "
                f"{self.distance.acknowledged_m:.1f} m (acknowledged moves): estimates",
            )
        elif isinstance(cmd, MoveCmd) and cmd.op in ("forward", "back", "left", "right"):
            self.distance.on_move(float(cmd.cm or 0))
        elif isinstance(cmd, GoCmd):
            self.distance.on_move((cmd.x**2 + cmd.y**2) ** 0.5)
        # The Tello's "ok", as the simulator says it: the pilot's step mode ends a move on it.
        self._event("completed", f"ok {text}", cmd=cmd)

    def preflight(self) -> list[str]:
        fields = self.state_rx.newest()
        bat = temp = None
        if fields is not None:
            try:
                bat = float(fields.get("bat", "nan"))
                temp = float(fields["temph"]) if "temph" in fields else None
            except ValueError:
                bat = None
        video_age = self.video_rx.frame_age_s() if self.video_rx is not None else float("inf")
        if not self.config.video:
            video_age = 0.0  # no video asked for: nothing to check
        return self.rules.preflight(bat, temp, self.state_rx.age_s(), video_age)

    def _rc_live(self) -> bool:
        """A pilot's rc is being flown now (its ttl not yet run out)."""
        with self._lock:
            return self._rc_deadline is not None

    def _reads_airborne(self) -> bool:
        fields = self.state_rx.newest()
        if fields is None or self.state_rx.age_s() > 1.0:
            return False
        try:
            return _airborne(float(fields["h"]), float(fields["tof"]))
        except (KeyError, ValueError):
            return False

    def _height_cm(self) -> float | None:
        fields = self.state_rx.newest()
        if fields is None:
            return None
        try:
            return float(fields["h"])
        except (KeyError, ValueError):
            return None

    # ------------------------------------------------------------ drone inputs

    def _on_state(self, fields: dict[str, str], now: float) -> None:
        try:
            st = state_from_fields(fields, self._flying)
        except StateParseError as e:
            self.drops.drop("state", str(e))
            return
        self.distance.on_velocity(now, st.vel_cm_s[0], st.vel_cm_s[1], self._flying, st.yaw_deg)
        extra = st.extra or {}
        extra["est_distance_m"] = round(self.distance.integrated_m, 3)
        extra["est_moves_m"] = round(self.distance.acknowledged_m, 3)
        # Dead reckoning from integrated velocity: an estimate (it drifts), labelled est_ as such.
        extra["est_x_m"] = round(self.distance.x_m, 3)
        extra["est_y_m"] = round(self.distance.y_m, 3)
        if self._flying:
            extra["flight_s"] = round(now - self.rules.takeoff_at, 2)
        st.extra = extra
        st.landing_cause = self._landing_cause
        accel = None
        if all(k in extra for k in ("agx", "agy", "agz")):
            accel = (extra["agx"], extra["agy"], extra["agz"])
        # The rules (battery, envelope, collision) act before the state is published.
        with self._lock:
            verdict = self.rules.on_state(now, st.battery_pct, st.height_cm, st.pitch_deg, st.roll_deg, accel)
            self._track_ground(now, st.height_cm, st.tof_cm)
        self._apply(verdict)
        self._seq_state.stamp(st)
        try:
            self._pub_state.put(encode(st))
        except zenoh.ZError as e:
            log.debug("state not published: %s", e)

    def _track_ground(self, now: float, h: float, tof: float) -> None:
        """Keep ``flying`` true to the drone: on the floor for 2 s while we think it flies, it has
        landed by itself (auto-land, a landing whose ``ok`` we missed, a restarted drone); in the
        air for 1 s while we think it is landed (the edge restarted mid-flight), it flies, and the
        in-flight failsafes must arm at once."""
        if not self._flying:
            airborne = _airborne(h, tof) and not self._taking_off
            # A new edge's first sight of the drone in the air is a take-over, decided quickly (the
            # previous edge died in flight); one that saw it on the ground wants a full second.
            need = 1.0 if self._ground_seen else self.config.takeover_s
            if not airborne:
                self._air_since = None
                if not self._taking_off:
                    self._ground_seen = True
            elif self._air_since is None:
                self._air_since = now
            if airborne and self._air_since is not None and now - self._air_since >= need:
                self._air_since = None
                takeover = not self._ground_seen
                self._ground_seen = True
                self._set_flying(True)
                live_rc = self._rc_live()
                if not live_rc:
                    self._hover_now()  # act first: whatever sticks it holds, it hovers now
                what = "taken over by this edge: hovering" if takeover else "failsafes armed"
                if live_rc:
                    what += ", flying the pilot's rc"
                self._event("airborne", f"the drone is airborne ({h:.0f} cm) without our takeoff: {what}")
            return
        if now - self.rules.takeoff_at < 3.0:
            # Just after takeoff the height may still read 0: that is not a landing.
            self._ground_since = None
            return
        on_ground = h <= 0 and tof <= 20
        if not on_ground:
            self._ground_since = None
            return
        if self._ground_since is None:
            self._ground_since = now
        elif now - self._ground_since > 2.0:
            self._ground_since = None
            self._set_flying(False)
            self._event("landed", "the drone is on the ground (landed by itself or restarted)")

    def _apply(self, verdict: Verdict) -> None:
        # Act first, announce after: the drone hears rc 0 0 0 0 (or land) whatever the events do.
        if verdict.action is Action.HOVER:
            self._hover_now()
        elif verdict.action is Action.LAND:
            with self._lock:
                self._rc_nonzero = False
                self._rc_deadline = None
            with contextlib.suppress(OSError):
                self.client.rc(0, 0, 0, 0)
            self.land("; ".join(n.text for n in verdict.events), verdict.cause_of("land"))
        for note in verdict.events:
            self._announce(note)
        if verdict.action is Action.HOVER and not verdict.has("hover"):
            # E.g. a suspected collision: the event says what, this one what the edge did.
            first = verdict.events[0] if verdict.events else Note("hover", "")
            self._event("hover", "failsafe hover: " + first.text, first.cause)

    # ------------------------------------------------------------ periodic

    def tick(self) -> None:
        now = time.monotonic()
        with self._lock:
            deadline, nonzero = self._rc_deadline, self._rc_nonzero
            if deadline is not None and now >= deadline:
                self._rc_deadline = None
        if deadline is not None and now >= deadline and nonzero:
            self._hover_now()
            self._event("hover", "rc ttl expired: rc 0 0 0 0", "rc_ttl")
        with self._lock:
            verdict = self.rules.tick(now, not self.gate.operator_latched, self.state_rx.age_s())
        self._apply(verdict)
        if verdict.has("link_lost"):
            self._sdk_ready.clear()
        # Keep-alive: the Tello lands by itself 15 s after the last command.
        ka = self.config.failsafe.keepalive_s
        if (
            self._flying
            and ka > 0
            and self._sdk_ready.is_set()
            and not self.client.busy
            and now - self.client.last_sent_monotonic > ka
        ):
            with self._lock:
                sticks = self._rc_sticks if self._rc_deadline else (0, 0, 0, 0)
            try:
                self.client.rc(*sticks)
            except OSError as e:
                log.debug("keep-alive not sent: %s", e)

    def _keep_link(self) -> None:
        """Enter SDK mode and start video; again whenever the link went silent and came back."""
        announced = False
        while not self._stop.is_set():
            if self._sdk_ready.is_set():
                self._stop.wait(0.2)
                continue
            try:
                self.client.command("command", 1.0)
                if not self._rc_live() and not self.client.busy:
                    # The Tello holds the last sticks: a drone left flying by a dead edge (or through a
                    # link cut) hovers from now; on the ground this does nothing. It is also a command
                    # for the drone's 15 s auto-land timer, which "command" may not be.
                    self.client.rc(0, 0, 0, 0)
                if self.config.video:
                    self.client.command("streamon", 2.0)
                    self._video_since = time.monotonic()
            except (TelloError, TelloTimeoutError, SupersededError, OSError, RuntimeError) as e:
                if self._stop.is_set():
                    return
                if not announced:
                    where = f"{self.config.tello.ip}:{self.config.tello.cmd_port}"
                    self._event("error", f"drone not answering at {where} ({e}); retrying", "link_down")
                    announced = True
                self._stop.wait(1.0)
                continue
            self._sdk_ready.set()
            announced = False
            self._event("link_up", "drone link up: SDK mode" + (", video on" if self.config.video else ""))

    # ------------------------------------------------------------ video watchdog

    def _watch_video(self) -> None:
        """No video for ``video_stall_s`` while the drone's state arrives: rebuild the receiver and
        re-send ``streamon``; again with backoff while video stays away; say both, and its return.
        "No video": no datagram (the stream stopped), or datagrams but no picture for 4x as long
        (a receiver the decoder's own rebuild did not cure), or the receiving thread ended."""
        rx = self.video_rx
        assert rx is not None
        cfg = self.config
        fresh_s = cfg.failsafe.link_timeout_s if cfg.failsafe.link_timeout_s > 0 else 1.0
        backoff = cfg.video_stall_s
        next_at = 0.0
        restarted_at: float | None = None
        lost_at = 0.0
        n = 0  # restarts in this stall
        while not self._stop.wait(0.1):
            since = self._video_since
            if not self._sdk_ready.is_set() or since is None:
                continue  # the link keeper re-enters SDK mode and sends streamon itself
            now = time.monotonic()
            last = max(rx.last_frame_monotonic, since)
            if restarted_at is not None and rx.last_frame_monotonic > restarted_at:
                self._event(
                    "video_back", f"video back after {rx.last_frame_monotonic - lost_at:.1f} s ({n} restarts)"
                )
                restarted_at, n, backoff, next_at = None, 0, cfg.video_stall_s, 0.0
                continue
            if self.state_rx.age_s() > fresh_s:
                continue  # the whole link is silent: that is link_lost's business, not the video's
            age = now - last
            quiet = now - max(rx.last_datagram_monotonic, since)
            dead = not rx.receiving
            # Datagrams arriving without pictures are first the decoder's to fix (it rebuilds itself,
            # and a resumed stream decodes from its next keyframe): rebuilding everything then would
            # only throw a keyframe away. Only a long wait makes it the watchdog's.
            stalled = age >= cfg.video_stall_s and (
                quiet >= cfg.video_stall_s or age >= 4 * cfg.video_stall_s
            )
            if not (stalled or dead) or now < next_at:
                continue
            if restarted_at is None:
                lost_at = last
            note = self._restart_video(rx)
            n += 1
            self.video_restarts += 1
            restarted_at = time.monotonic()
            next_at = restarted_at + backoff
            backoff = min(backoff * 2, max(cfg.video_restart_max_s, cfg.video_stall_s))
            if dead and rx.recv_error:
                why = f"socket failed: {rx.recv_error}"
            elif quiet >= cfg.video_stall_s:
                why = f"no video datagram for {quiet:.1f} s"
            else:
                why = f"datagrams but no picture for {age:.1f} s"
            self._event(
                "video_restart", f"{why} while state arrives: video receiver rebuilt, {note} (restart {n})"
            )

    def _restart_video(self, rx: VideoReceiver) -> str:
        """Rebuild the receiver, then ask the drone for its stream again; says what happened."""
        try:
            rx.restart()
        except OSError as e:
            return f"receiver not rebuilt ({e})"
        try:
            self.client.command("streamon", 2.0)
        except (TelloError, TelloTimeoutError, SupersededError, OSError, RuntimeError) as e:
            return f"streamon not answered ({e})"
        return "streamon re-sent"

    # ------------------------------------------------------------ video out

    def _publish_frame(self, rgb: np.ndarray, au: AccessUnit) -> None:
        jpeg = encode_jpeg(rgb, self.config.jpeg_quality)
        h, w = rgb.shape[:2]
        header = CameraHeader(width=w, height=h, seq=au.index, stamp_ns=au.last_rx_wall_ns)
        self._pub_camera.put(jpeg, encoding=zenoh.Encoding.IMAGE_JPEG, attachment=encode(header))
        self.frames_published += 1
