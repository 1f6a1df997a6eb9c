"""``python -m sim``: the simulator on the shared Zenoh keys, as the edge serves the real drone.

Publishes (keys from ``shared.keys.Keyspace``):

- ``camera``: JPEG bytes (encoding image/jpeg) at ``--rate`` fps and ``--camera-size`` (default
  320x240 @ 15 fps); attachment: the JSON ``CameraHeader`` (``seq``, ``stamp_ns``, ``width``,
  ``height``).
- ``state``: the shared ``State`` as JSON at ``--state-rate`` Hz (default 20), with the
  simulator's ``pose_m`` [x, y, z] (m, world, z up) and ``collided``.
- ``event/sim``: ``Event`` JSON with a typed code (``shared.events``): ``accepted`` for every
  admitted command but ``rc``, ``completed`` when it ends (take-off, landing, move, turn, go: the
  Tello's ``ok``; stop, emergency and release at once), ``refused`` with a ``cause`` for every
  command not executed (malformed, out of range, stale, replayed, wrong source, pilot latched out,
  or refused by the vehicle: ``not_flying``, ``busy``, ``envelope``), ``interrupted``; situations
  ``took_off``, ``landed``, ``collision``, ``hover``/``land`` (failsafes, with their cause),
  ``emergency``, ``operator_latched``/``operator_released``, ``sender_session``, ``pilot_back``.
- with ``--publish-depth``, ``truth_depth()`` (``<prefix>/<vid>/sim/depth``): ground-truth metric
  z-depth of the same render as each camera frame. Payload: raw little-endian float16 (or float32
  with ``--depth-dtype float32``), row-major, ``height`` x ``width`` values in metres (encoding
  application/octet-stream); attachment JSON
  (``shared.messages.TruthDepthHeader``)
  ``{"v": 1, "seq", "stamp_ns", "width", "height", "dtype": "float16"|"float32", "unit": "m"}``
  where ``seq`` equals the camera frame's header ``seq``. Decode with
  ``np.frombuffer(payload, "<f2").reshape(height, width)``.
- ``arena_map()`` (``<prefix>/<vid>/sim/map``): the arena's outline (``ArenaOutline``: extent and
  obstacle rectangles in the flight band) once a second, for plots and the console;
- liveliness token ``alive/sim``.

The pilot-loss rule of the edge (``shared.failsafe.PilotLoss``): while flying with the pilot in
command, no ``heartbeat`` OR no pilot liveliness (``alive/pilot``) for ``--pilot-hover-s`` (1 s)
-> hover; still none at ``--pilot-land-s`` (5 s) -> land; each announced as a ``failsafe`` event;
0 switches a step off; times on this host's monotonic clock. Unlike the edge, the rule arms in a
flight only once a pilot is seen (present at take-off, or a heartbeat or token during the flight),
so a plain script flying the simulator without heartbeats is not landed under it.

Subscribes to ``cmd/*`` (the source is the key): each payload is decoded in Zenoh's callback with
``decode_command``, so garbage is counted and never queued; valid commands wait in per-source lanes
with priority (``shared.arbiter.CommandLanes``: emergency, operator, pilot); ``CommandGate``
checks the source, drops stale or replayed commands (seq per sender session) and keeps the
operator latch. Rejected input is counted (``DropCounter``) and reported as events, rate-limited
(``shared.events.RateLimit``) so a flood cannot flood back; nothing a sender does can crash the node
(payloads over the key's limit are dropped in the Zenoh callback before they are copied; see
``shared.transport.safe_callback``).

Nothing on the simulation thread waits on Zenoh: camera, state and depth are published with
DROP congestion control (a frozen subscriber loses its own samples), events go through an
``EventSender`` (its own thread, a bounded queue), and a failsafe acts on the vehicle before its
event is even queued. Commands are handed from Zenoh's callback thread to the
simulation thread through the lanes (the vehicle and pybullet are touched by one thread).

The vehicle starts landed at the arena's fixed start pose ``--start-index`` (``--airborne`` starts
it hovering at 1 m). ``--no-realtime`` runs simulated time as fast as the CPU allows.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from shared.arbiter import CommandGate, CommandLanes, lane_of
from shared.camera import STREAM_JPEG_QUALITY, encode_jpeg, jpeg_quality_problem
from shared.dataclass_cli import add_dataclass_args, dataclass_from_args
from shared.events import Note, RateLimit
from shared.failsafe import (
    OPERATOR_HOVER_S,
    OPERATOR_LAND_S,
    PILOT_HOVER_S,
    PILOT_LAND_S,
    Action,
    OperatorLoss,
    PilotLoss,
)
from shared.keys import Keyspace
from shared.lifecycle import stop_on_signals
from shared.messages import (
    AnyCommand,
    ArenaOutline,
    CameraHeader,
    Command,
    DropCounter,
    EmergencyCmd,
    Heartbeat,
    MessageError,
    RcCmd,
    ReleaseCmd,
    Sequencer,
    StopCmd,
    decode_command,
    decode_heartbeat,
    encode,
    event_of,
)
from shared.transport import (
    MessageInbox,
    Presence,
    ZenohOptions,
    add_zenoh_args,
    declare_alive,
    declare_event_sender,
    declare_telemetry_publisher,
    keyspace_from_args,
    open_session,
    safe_callback,
    sample_sent_ns,
)
from shared.truth_depth import encode_truth_depth
from sim.arenas import StartSampler, build_arena, outline_boxes
from sim.config import TruthDepthConfig, WorldConfig, check_size
from sim.vehicle import Vehicle, VehicleConfig
from sim.world import World

log = logging.getLogger(__name__)

PHYSICS_DT_S = 0.02
#: Rejection events per second at most; the rest are only counted.
MAX_REJECT_EVENTS_S = 20.0
#: The pilot-loss rule is ticked this often (wall clock), as the edge does.
PILOT_TICK_S = 0.05
#: The arena's outline goes out this often (a late subscriber has it within this long).
MAP_PERIOD_S = 1.0


@dataclass(frozen=True)
class NodeConfig:
    """``python -m sim``: the node's options (the Zenoh flags are ``shared.transport``'s)."""

    world: WorldConfig = field(default_factory=WorldConfig)
    depth: TruthDepthConfig = field(default_factory=TruthDepthConfig)
    #: Start hovering at 1 m instead of landed.
    airborne: bool = False
    #: Published frame size (each side 8..4096).
    camera_size: tuple[int, int] = (320, 240)
    #: Camera frames per second (0: only the first frame).
    rate: float = 15.0
    #: State messages per second (0: only the first).
    state_rate: float = 20.0
    #: Pace simulated time to the wall clock (--no-realtime: as fast as the CPU allows).
    realtime: bool = True
    #: JPEG quality 1..100.
    jpeg_quality: int = STREAM_JPEG_QUALITY
    #: Collision margin around the 10x10x4 cm body (m).
    margin: float = 0.05
    #: No pilot heartbeat or liveliness this long while flying: hover (s; 0: off).
    pilot_hover_s: float = PILOT_HOVER_S
    #: ... and this long: land (s, from the same moment; 0: off).
    pilot_land_s: float = PILOT_LAND_S
    #: While an operator holds control: its liveliness gone this long: hover (s; 0: off).
    operator_hover_s: float = OPERATOR_HOVER_S
    #: ... and this long: land (s, from the same moment; 0: off).
    operator_land_s: float = OPERATOR_LAND_S

    def __post_init__(self) -> None:
        check_size("--camera-size", self.camera_size)
        if problem := jpeg_quality_problem(self.jpeg_quality):
            raise ValueError(f"--jpeg-quality {problem}")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        """The node's flags: the world's, truth depth's and its own (no Zenoh flags)."""
        add_dataclass_args(parser, WorldConfig, fill_defaults=True)
        add_dataclass_args(parser, TruthDepthConfig, fill_defaults=True)
        add_dataclass_args(parser, cls, fill_defaults=True)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> NodeConfig:
        """The config of parsed flags (a ``ValueError`` line for a value the node refuses)."""
        world = dataclass_from_args(WorldConfig, args)
        base = cls(world=world, depth=dataclass_from_args(TruthDepthConfig, args))
        return dataclass_from_args(cls, args, base=base)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The node's flags and the Zenoh flags (the dispatcher in sim/__main__.py adds -v)."""
    NodeConfig.add_arguments(parser)
    add_zenoh_args(parser)


@dataclass
class _Inbox:
    cmd: AnyCommand
    source: str
    arrival_ns: int
    sent_ns: int | None


class SimNode:
    """The simulation loop and its Zenoh endpoints. ``run()`` until ``stop`` is set."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keyspace,
        cfg: NodeConfig,
        stop: threading.Event | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.cfg = cfg
        w = cfg.world
        spec = build_arena(w.arena, w.density, w.seed)
        self.world = World(spec)
        self.vehicle = Vehicle(self.world, VehicleConfig(margin_m=cfg.margin))
        pose = StartSampler(spec).fixed(w.start_index, seed=w.seed)
        self.vehicle.reset((pose.x, pose.y, pose.z), pose.yaw_deg, flying=cfg.airborne)
        self.stop = stop or threading.Event()
        self.lanes: CommandLanes[_Inbox] = CommandLanes(per_lane=64)
        self.drops = DropCounter("sim cmd", log)
        self.gate = CommandGate()
        self.seq_state = Sequencer()
        self.seq_event = Sequencer()
        self.seq_frame = Sequencer()
        self._refusals = RateLimit(MAX_REJECT_EVENTS_S)
        # Telemetry drops under congestion (DROP), so a frozen subscriber never stalls this thread.
        self.pub_camera = declare_telemetry_publisher(session, keys.camera(), zenoh.Encoding.IMAGE_JPEG)
        self.pub_state = declare_telemetry_publisher(session, keys.state(), zenoh.Encoding.APPLICATION_JSON)
        # Events (collisions, failsafes, refusals) leave from their own thread: a BLOCK put here
        # once held the whole loop, failsafe included, for Zenoh's 5 s close timeout.
        self.events = declare_event_sender(session, keys.event("sim"), "sim events")
        self.pub_depth = (
            declare_telemetry_publisher(session, keys.truth_depth(), zenoh.Encoding.APPLICATION_OCTET_STREAM)
            if cfg.depth.publish_depth
            else None
        )
        self.sub_cmd = session.declare_subscriber(keys.cmd_any(), safe_callback(self._on_cmd, self.drops))
        # The pilot's pulse, read on the simulation thread; heartbeat arrivals come from Zenoh's.
        self.pilot_loss = PilotLoss(cfg.pilot_hover_s, cfg.pilot_land_s, require_seen=True)
        self._pilot_lock = threading.Lock()
        self._pilot_key = keys.alive("pilot")
        self._pilot_tick = 0.0
        self._was_flying = False
        self.hb_inbox = MessageInbox(
            session, keys.heartbeat(), decode_heartbeat, self._on_heartbeat, self.drops, "heartbeat_"
        )
        self.pilot_presence = Presence(session, self._pilot_key)
        # The operator-loss rule (shared with the edge): a console that holds the latch and dies.
        self.operator_loss = OperatorLoss(cfg.operator_hover_s, cfg.operator_land_s)
        self._operator_key = keys.alive("operator")
        self.operator_presence = Presence(session, self._operator_key)
        self.pub_map = declare_telemetry_publisher(session, keys.arena_map(), zenoh.Encoding.APPLICATION_JSON)
        self._map = encode(
            ArenaOutline(arena=spec.name, extent=[float(v) for v in spec.extent], boxes=outline_boxes(spec))
        )
        self._map_at = -1e9
        self.token = declare_alive(session, keys, "sim")
        self.frames = 0
        self.states = 0

    # ------------------------------------------------------------ input (Zenoh thread)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        arrival = time.time_ns()
        source = self.keys.cmd_source(str(sample.key_expr))
        if source is None:
            self.drops.drop("unknown_source", f"command on {sample.key_expr}")
            return
        # Decoded here, not on the simulation thread: garbage is counted and never takes a place
        # in a queue that a valid command needs.
        try:
            cmd = decode_command(sample.payload.to_bytes())
        except MessageError as e:
            self.drops.drop(e.kind, e.reason)
            self.event("refused", f"invalid command on cmd/{source}: {e.reason}", e.kind)
            return
        item = _Inbox(cmd, source, arrival, sample_sent_ns(sample))
        if not self.lanes.put(lane_of(cmd, source), item):
            self.drops.drop("overflow", f"{source} command lane full: its oldest command dropped")

    def _on_heartbeat(self, _beat: Heartbeat, _sample: zenoh.Sample) -> None:
        with self._pilot_lock:
            self.pilot_loss.watch.heartbeat(time.monotonic())

    # ------------------------------------------------------------ output

    def event(self, code: str, text: str, cause: str | None = None, cmd: Command | None = None) -> None:
        """Announce (never blocks); refusals are rate-limited so a flood cannot flood back."""
        self.announce(Note(code, text, cause), cmd)  # type: ignore[arg-type]

    def announce(self, note: Note, cmd: Command | None = None) -> None:
        if note.code == "refused":
            if not self._refusals.allow():
                return
            log.debug("refused (%s): %s", note.cause, note.text)
        else:
            log.info("event %s: %s", note.code, note.text)
        self.events.send(encode(self.seq_event.stamp(event_of(note, "sim", cmd))))

    @property
    def operator_latched(self) -> bool:
        return self.gate.operator_latched

    def publish_state(self) -> None:
        self.pub_state.put(encode(self.seq_state.stamp(self.vehicle.state_msg())))
        self.states += 1

    def publish_frame(self) -> None:
        w, h = self.cfg.camera_size
        v = self.vehicle
        rgb, depth = self.world.render_rgbd(v.pos, v.yaw_deg, w, h)
        header = self.seq_frame.stamp(CameraHeader(width=w, height=h))
        # Depth first: a subscriber pairing each frame with the newest depth (``gcs fly --depth
        # sim-truth``) then holds this render's depth when the frame arrives, not the previous one.
        if self.pub_depth is not None:
            payload, att = encode_truth_depth(depth, header.seq, header.stamp_ns, self.cfg.depth.depth_dtype)
            self.pub_depth.put(payload, attachment=att)
        self.pub_camera.put(
            encode_jpeg(np.ascontiguousarray(rgb), self.cfg.jpeg_quality), attachment=encode(header)
        )
        self.frames += 1

    # ------------------------------------------------------------ commands (simulation thread)

    def handle(self, item: _Inbox) -> None:
        cmd = item.cmd
        adm = self.gate.admit(cmd, item.source, item.arrival_ns, item.sent_ns)
        # Answers name the command by the key's source (the field may be absent).
        cmd.source = item.source  # type: ignore[assignment]
        for note in adm.notes:
            self.announce(note)
        if not adm.ok:
            assert adm.cause is not None
            self.drops.drop(adm.cause, adm.text)
            self.event("refused", adm.text, adm.cause, cmd)
            return
        if adm.released:
            with self._pilot_lock:
                self.pilot_loss.released(time.monotonic())
        refusal = None if isinstance(cmd, ReleaseCmd) else self.vehicle.apply(cmd)
        if refusal is not None:
            self.drops.drop(refusal.cause or "refused", refusal.text)
            self.announce(refusal, cmd)
            return
        if isinstance(cmd, RcCmd):
            return  # 10-20 Hz: answered only when refused
        self.event("accepted", f"{cmd.KIND} accepted", cmd=cmd)
        if isinstance(cmd, StopCmd | EmergencyCmd | ReleaseCmd):
            self.event("completed", f"ok {cmd.KIND}", cmd=cmd)

    # ------------------------------------------------------------ pilot-loss rule (simulation thread)

    def check_pilot(self) -> None:
        """Follow take-off/landing and the pilot's liveliness, tick the rule, act on its verdict."""
        now = time.monotonic()
        flying = self.vehicle.flying
        with self._pilot_lock:
            rule = self.pilot_loss
            if flying and not self._was_flying:
                rule.takeoff(now)
            elif not flying and self._was_flying:
                rule.landed()
            self._was_flying = flying
            alive = self.pilot_presence.is_alive(self._pilot_key)
            if alive != rule.watch.alive:
                rule.watch.set_alive(alive, now)
                log.info("pilot liveliness %s", "up" if alive else "gone")
            op = self.operator_loss
            op_alive = self.operator_presence.is_alive(self._operator_key)
            if op_alive != op.watch.alive:
                op.watch.set_alive(op_alive, now)
                log.info("operator liveliness %s", "up" if op_alive else "gone")
            op.follow(now, flying, self.operator_latched)
            if now - self._pilot_tick < PILOT_TICK_S:
                return
            self._pilot_tick = now
            verdict = rule.tick(now, not self.operator_latched)
            op.tick(now, True, verdict)
        # Act first, announce after: the vehicle stops whatever happens to the event.
        if verdict.action is not None:
            if verdict.action is Action.HOVER:
                kind, why = "stop", self.vehicle.apply(StopCmd())
            else:
                kind, why = "land", self.vehicle.failsafe_land(verdict.cause_of("land") or "pilot_lost")
            if why is not None:
                # E.g. a hover while still climbing out of a take-off (it ends hovering anyway).
                log.warning("pilot-loss %s not applied: %s", kind, why.text)
        for note in verdict.events:
            self.announce(note)

    # ------------------------------------------------------------ loop

    def run(self) -> None:
        a = self.cfg
        dt = PHYSICS_DT_S
        frame_dt = 1.0 / a.rate if a.rate > 0 else float("inf")
        state_dt = 1.0 / a.state_rate if a.state_rate > 0 else float("inf")
        sim_t = 0.0
        next_frame = next_state = 0.0
        wall0 = time.monotonic()
        log.info(
            "sim up: arena %s, %dx%d @ %.1f fps, state %.0f Hz, %s, keys %s/*",
            self.world.spec.name,
            a.camera_size[0],
            a.camera_size[1],
            a.rate,
            a.state_rate,
            "realtime" if a.realtime else "as fast as possible",
            self.keys.base,
        )
        while not self.stop.is_set():
            for _ in range(64):
                item = self.lanes.pop()
                if item is None:
                    break
                try:
                    self.handle(item)
                except Exception as e:  # a command must never end the simulation (or its failsafe)
                    self.drops.drop(f"handler_error_{type(e).__name__}", f"{type(e).__name__}: {e}")
                    log.debug("command handling failed", exc_info=True)
            self.check_pilot()
            self.vehicle.step(dt)
            sim_t += dt
            for note, answered in self.vehicle.pop_events():
                # event_of answers nobody for an internal command (a failsafe's: no source).
                self.announce(note, answered)
            if sim_t >= next_state:
                self.publish_state()
                next_state += state_dt
                if time.monotonic() - self._map_at >= MAP_PERIOD_S:
                    self._map_at = time.monotonic()
                    self.pub_map.put(self._map)
            if sim_t >= next_frame:
                self.publish_frame()
                next_frame += frame_dt
                # Never try to catch up on missed frames in a burst.
                next_frame = max(next_frame, sim_t)
            if a.realtime:
                lag = wall0 + sim_t - time.monotonic()
                if lag > 0:
                    self.stop.wait(lag)
                elif lag < -0.5:
                    # Far behind (a stalled machine): resync rather than run fast to catch up.
                    wall0 = time.monotonic() - sim_t

    def close(self) -> None:
        # The last events (a landing, the shutdown) get a second to leave, never more.
        self.events.close(1.0)
        self.pilot_presence.close()
        self.operator_presence.close()
        self.hb_inbox.close()
        for ent in (
            self.sub_cmd,
            self.token,
            self.pub_camera,
            self.pub_state,
            self.pub_depth,
            self.pub_map,
        ):
            if ent is None:
                continue
            try:
                ent.undeclare()
            except Exception:  # best effort at shutdown: the session closes anyway
                log.debug("undeclare failed", exc_info=True)
        self.world.close()
        if self.drops.total:
            log.info("dropped commands: %s", dict(self.drops.counts))


def run(cfg: NodeConfig, args: argparse.Namespace) -> int:
    """The node with ``cfg`` on the Zenoh session and keys of ``args`` (``add_zenoh_args``'s flags)."""
    keys = keyspace_from_args(args)
    # Before anything is declared: a signal during start-up still ends in a clean exit.
    stop = stop_on_signals("stopping the simulator")
    session = open_session(ZenohOptions.from_args(args))
    node: SimNode | None = None
    try:
        node = SimNode(session, keys, cfg, stop)
        node.run()
        log.info("sim stopped after %d frames, %d states", node.frames, node.states)
    finally:
        if node is not None:
            node.close()
        session.close()
    return 0
