"""``python -m sim --tello``: the simulator as a Tello over UDP (SDK 2.0), software in the loop.

It serves the drone's own protocol so that ``python -m edge --tello-ip 127.0.0.1 ...`` (or any
standard Tello client pointed at this port) flies the simulator exactly as it flies the drone:

- commands on ``--tello-cmd-port``; the reply goes to the sender's address and port; ``rc`` gets
  no reply; nothing is answered before ``command`` (SDK mode), as on the drone;
- an SDK move's ``ok`` comes when the manoeuvre ends (the vehicle is no longer ``busy``); the
  vehicle's refusals are sent in the Tello's words (``error Not flying``); a new move while one
  runs is refused (``error busy ...``); ``stop``, ``land``, ``emergency`` and ``rc`` take over;
- state datagrams at 10 Hz in the SDK 2.0 format to the client's address, ``--tello-state-port``;
  the Tello reports no collision, so a collision shows as an acceleration spike, like the drone's IMU;
- after ``streamon``, real H.264 (libx264, ultrafast, zerolatency, a keyframe with SPS/PPS every
  30 frames) of the simulator's camera to ``--tello-video-port``: rendered small (320x240: 960x720
  costs about half a second per frame on a CPU) and upscaled to the Tello's 960x720, cut into
  <= 1460-byte datagrams with the last one of each frame shorter (how a receiver finds frame ends);
- the Tello's ranges (via the shared command validation), 15 s auto-land, battery drain, height
  envelope: all from :class:`sim.vehicle.Vehicle`, the same model the Zenoh node and the env use;
- a video stall on demand (``--tello-video-stall AT:FOR``, :meth:`TelloEmulator.stall_video`): the
  stream goes on being encoded but nothing is sent, for ``FOR`` seconds or until the next
  ``streamon``, as a Wi-Fi fade or a drone that stopped its stream would look to the client (the
  receiver then lacks the references and waits for the next keyframe). State is never paused.

One thread owns the vehicle and the renderer (pybullet is not thread-safe): it waits on the command
socket until the next physics, state or video deadline.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Literal, Protocol

import av
import numpy as np

from shared.dataclass_cli import add_dataclass_args, dataclass_from_args, field_docs
from shared.events import Note
from shared.lifecycle import stop_on_signals
from shared.messages import (
    AnyCommand,
    EmergencyCmd,
    LandCmd,
    MessageError,
    RcCmd,
    State,
    StopCmd,
    decode_command,
    encode,
)
from shared.tello_link import TELLO_CMD_PORT, TELLO_STATE_PORT, TELLO_VIDEO_PORT
from shared.truth_depth import encode_truth_depth
from sim.config import DepthDtype, TruthDepthConfig, WorldConfig, check_size

log = logging.getLogger(__name__)

#: The SDK's video datagram size; the last datagram of a frame is always shorter.
VIDEO_DATAGRAM = 1460
#: rc has no ttl on the drone (it holds the sticks); the edge's own ttl rule sends the hover.
RC_HOLD_MS = 60_000
#: A collision's jolt as the IMU would show it (milli-g), for one state datagram.
COLLISION_JOLT_MG = 2500.0


class EmulatedVehicle(Protocol):
    """What the emulator needs from a vehicle (:class:`sim.vehicle.Vehicle` has it)."""

    t: float
    last_cmd_s: float

    def apply(self, cmd: Any) -> Note | None: ...

    def step(self, dt: float) -> None: ...

    def state_msg(self) -> State: ...

    def pop_events(self) -> list[tuple[Note, Any]]: ...

    @property
    def busy(self) -> bool: ...

    @property
    def flying(self) -> bool: ...


#: Renders the vehicle's camera: RGB uint8 (H, W, 3) at the render size.
Renderer = Callable[[], np.ndarray]


@dataclass
class EmulatorConfig:
    """The emulator's own settings; on ``python -m sim --tello`` each is a ``--tello-*`` flag
    (``add_dataclass_args(..., prefix="tello_")``) but those in :data:`NOT_FLAGS`."""

    #: UDP port to listen for SDK commands on.
    cmd_port: int = TELLO_CMD_PORT
    #: Client's UDP port for state datagrams.
    state_port: int = TELLO_STATE_PORT
    #: Client's UDP port for H.264 video.
    video_port: int = TELLO_VIDEO_PORT
    #: Address to listen on.
    bind_ip: str = field(default="0.0.0.0", metadata={"aliases": ("--tello-bind",), "metavar": "IP"})
    #: Camera render size (the stream is upscaled from it; each side 8..4096).
    render_size: tuple[int, int] = (320, 240)
    #: The stream's size (the Tello's).
    video_size: tuple[int, int] = (960, 720)
    #: H.264 stream frame rate.
    fps: float = 30.0
    #: Render rate (the stream repeats renders).
    render_fps: float = 15.0
    #: State datagrams per second (the Tello's).
    state_hz: float = 10.0
    #: Physics steps per second.
    physics_hz: float = 50.0
    #: Fault test: AT s after the first streamon, send no video for FOR s (FOR = 'streamon': until
    #: the client sends streamon again); repeatable.
    video_stalls: tuple[tuple[float, float | None], ...] = ()

    def __post_init__(self) -> None:
        # A list from the repeatable flag (or a caller) is kept as the immutable tuple it is typed as.
        self.video_stalls = tuple(self.video_stalls)
        check_size("--tello-render-size", self.render_size)
        for flag, value in (("--tello-fps", self.fps), ("--tello-render-fps", self.render_fps)):
            if not value > 0:
                raise ValueError(f"{flag} {value:g}: must be > 0")


#: EmulatorConfig fields that are no flag: the Tello's fixed rates and sizes, and ``video_stalls``
#: (a repeatable AT:FOR flag, a form ``shared.dataclass_cli`` has not: added by hand from its field).
NOT_FLAGS = ("video_size", "state_hz", "physics_hz", "video_stalls")
#: The hand-made flag of ``EmulatorConfig.video_stalls`` (see :func:`add_arguments`).
VIDEO_STALL_FLAG = "--tello-video-stall"


@dataclass(frozen=True)
class TelloProgramConfig:
    """``python -m sim --tello``: everything it takes but ``-v`` and the Zenoh flags."""

    world: WorldConfig = field(default_factory=WorldConfig)
    depth: TruthDepthConfig = field(default_factory=TruthDepthConfig)
    emulator: EmulatorConfig = field(default_factory=EmulatorConfig)
    #: arena: the simulator's pybullet arena and camera; open: an empty floor and a test pattern.
    tello_world: Literal["arena", "open"] = "arena"
    #: Publish the vehicle's true pose and collision count on <prefix>/<vid>/sim/truth over Zenoh
    #: (evaluation's ground truth; the Tello itself has none).
    publish_truth: bool = False


def video_stall_arg(text: str) -> tuple[float, float | None]:
    """``AT:FOR``: at ``AT`` s after the first streamon, stop sending video for ``FOR`` s
    (``FOR`` = ``streamon``: until the client sends ``streamon`` again)."""
    at, sep, dur = text.partition(":")
    try:
        start = float(at)
        length = None if dur.strip() == "streamon" else float(dur)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected AT:FOR (seconds), FOR a number or 'streamon'"
        ) from None
    if not sep or start < 0 or (length is not None and length <= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected AT:FOR with AT >= 0 and FOR > 0 or 'streamon'")
    return start, length


def format_state(st: State, motor_s: float, accel_mg: tuple[float, float, float], templ: float) -> bytes:
    """An SDK 2.0 state datagram of a vehicle state.

    Tello frames: ``vgx`` forward, ``vgy`` right, ``vgz`` down, in dm/s; ``h`` and ``tof`` in cm;
    ``ag*`` in milli-g with ``agz`` about -1000 at rest; ``time`` is motor-on seconds.
    """
    vx, vy, vz = st.vel_cm_s
    baro = 100.0 + st.height_cm / 100.0  # metres, an offset altitude like the drone's
    return (
        f"mid:-1;x:0;y:0;z:0;mpry:0,0,0;pitch:{round(st.pitch_deg)};roll:{round(st.roll_deg)};"
        f"yaw:{round(st.yaw_deg)};vgx:{round(vx / 10)};vgy:{round(-vy / 10)};vgz:{round(-vz / 10)};"
        f"templ:{round(templ)};temph:{round(templ + 3)};tof:{round(st.tof_cm)};h:{round(st.height_cm)};"
        f"bat:{math.floor(st.battery_pct)};baro:{baro:.2f};time:{math.floor(motor_s)};"
        f"agx:{accel_mg[0]:.2f};agy:{accel_mg[1]:.2f};agz:{accel_mg[2]:.2f};\r\n"
    ).encode()


def split_access_unit(au: bytes, size: int = VIDEO_DATAGRAM) -> list[bytes]:
    """Datagrams of one access unit: full ``size`` ones, then a shorter one that ends the frame."""
    if len(au) % size == 0:
        # A frame of an exact multiple of the size would have no end marker: append one zero byte
        # (Annex-B allows trailing zero bytes after a NAL unit; decoders skip them).
        au += b"\x00"
    return [au[i : i + size] for i in range(0, len(au), size)]


class H264Stream:
    """libx264 encoder for the Tello-like stream (960x720 yuv420p, ultrafast, zerolatency)."""

    def __init__(self, size: tuple[int, int], fps: float) -> None:
        self.size = size
        enc = av.CodecContext.create("libx264", "w")
        enc.width, enc.height = size
        enc.pix_fmt = "yuv420p"
        rate = Fraction(round(fps * 1000), 1000)
        enc.time_base = 1 / rate
        enc.framerate = rate
        enc.options = {
            "preset": "ultrafast",
            "tune": "zerolatency",
            "x264-params": "keyint=30:min-keyint=30:repeat-headers=1:scenecut=0",
        }
        # One encoding thread: the machine is small and frame threads add latency.
        enc.thread_count = 1
        enc.open()
        self._enc = enc
        self._pts = 0

    def encode(self, rgb: np.ndarray) -> list[bytes]:
        """Annex-B access units of one frame (upscaled to the stream size by swscale)."""
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame = frame.reformat(width=self.size[0], height=self.size[1], format="yuv420p")
        frame.pts = self._pts
        self._pts += 1
        return [bytes(p) for p in self._enc.encode(frame)]


def _parse_int(tok: str) -> int:
    return int(tok)


class TelloEmulator:
    """The Tello SDK server around one vehicle and (optionally) its camera."""

    def __init__(
        self,
        vehicle: EmulatedVehicle,
        render: Renderer | None = None,
        config: EmulatorConfig | None = None,
        on_state: Callable[[EmulatedVehicle], None] | None = None,
    ) -> None:
        self.vehicle = vehicle
        #: Called on the emulator thread at the state rate (e.g. to publish the true pose); must not block.
        self.on_state = on_state
        self.render = render
        self.config = config or EmulatorConfig()
        self._sock: socket.socket | None = None
        self._video_sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.sdk_mode = False
        self.client_ip: str | None = None
        self.streaming = False
        self._stream: H264Stream | None = None
        self._pending: tuple[tuple[str, int], str] | None = None
        self._abort: str | None = None
        self._last_rgb: np.ndarray | None = None
        self._jolt = False
        self._motor_s = 0.0
        self._speed = 100
        self.commands = 0
        self.frames_sent = 0
        self.states_sent = 0
        self.encode_ms: list[float] = []
        #: Video stalled until this time.monotonic() (inf: until the next streamon; 0: not stalled).
        self._video_stall_until = 0.0
        self._first_streamon: float | None = None
        self._scheduled = sorted(self.config.video_stalls)
        #: (start, end) time.monotonic() of each stall that began (end None while it lasts).
        self.video_stalls: list[tuple[float, float | None]] = []
        #: Frames encoded but not sent during stalls.
        self.frames_withheld = 0
        self._stall_lock = threading.Lock()

    # ------------------------------------------------------------ video stalls

    def stall_video(self, for_s: float | None) -> None:
        """Stop sending video now for ``for_s`` seconds (None: until the next ``streamon``)."""
        now = time.monotonic()
        with self._stall_lock:
            self._video_stall_until = math.inf if for_s is None else now + for_s
            self.video_stalls.append((now, None))
        log.info("video stall begins (%s)", "until streamon" if for_s is None else f"{for_s:g} s")

    def _end_stall(self, now: float, why: str) -> None:
        with self._stall_lock:
            if self._video_stall_until == 0.0:
                return
            self._video_stall_until = 0.0
            if self.video_stalls and self.video_stalls[-1][1] is None:
                self.video_stalls[-1] = (self.video_stalls[-1][0], now)
        log.info("video stall ends (%s)", why)

    def _video_stalled(self, now: float) -> bool:
        if self._first_streamon is not None:
            while self._scheduled and now >= self._first_streamon + self._scheduled[0][0]:
                self.stall_video(self._scheduled.pop(0)[1])
        until = self._video_stall_until
        if until and now >= until:
            self._end_stall(now, "its time is up")
            return False
        return until > 0.0

    # ------------------------------------------------------------ lifecycle

    def start(self) -> TelloEmulator:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.config.bind_ip, self.config.cmd_port))
        s.setblocking(False)
        self._sock = s
        self._video_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._video_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
        self._thread = threading.Thread(target=self._loop, name="tello-emulator", daemon=True)
        self._thread.start()
        log.info(
            "Tello emulator: commands on %s:%d; state -> client:%d, video -> client:%d "
            "(%dx%d upscaled from a %dx%d render)",
            self.config.bind_ip,
            self.port,
            self.config.state_port,
            self.config.video_port,
            *self.config.video_size,
            *self.config.render_size,
        )
        return self

    @property
    def port(self) -> int:
        assert self._sock is not None
        return int(self._sock.getsockname()[1])

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)
        for s in (self._sock, self._video_sock):
            if s is not None:
                s.close()
        self._sock = self._video_sock = None

    def __enter__(self) -> TelloEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------ the loop

    def _loop(self) -> None:
        cfg = self.config
        dt = 1.0 / cfg.physics_hz
        now = time.monotonic()
        next_phys, next_state, next_video, next_render = now, now, now, now
        last_phys = now
        while not self._stop.is_set():
            now = time.monotonic()
            wait = max(0.0, min(next_phys, next_state, next_video if self.streaming else math.inf) - now)
            assert self._sock is not None
            ready, _, _ = select.select([self._sock], [], [], min(wait, 0.1))
            if ready:
                self._drain_commands()
            now = time.monotonic()
            if now >= next_phys:
                # Step in fixed increments of real time elapsed (capped: a stall does not teleport).
                elapsed = min(now - last_phys, 0.25)
                steps = max(1, round(elapsed / dt))
                for _ in range(steps):
                    self.vehicle.step(elapsed / steps)
                last_phys = now
                if self.vehicle.flying:
                    self._motor_s += elapsed
                self._after_step()
                next_phys = now + dt
            if now >= next_state:
                self._send_state()
                if self.on_state is not None:
                    try:
                        self.on_state(self.vehicle)
                    except Exception:
                        log.exception("state hook failed")
                next_state += 1.0 / cfg.state_hz
                if next_state < now:
                    next_state = now + 1.0 / cfg.state_hz
            if self.streaming and now >= next_video:
                if self.render is not None and (self._last_rgb is None or now >= next_render):
                    try:
                        self._last_rgb = self.render()
                    except Exception:
                        log.exception("render failed")
                    next_render = now + 1.0 / cfg.render_fps
                self._send_video()
                next_video += 1.0 / cfg.fps
                if next_video < now:
                    next_video = now + 1.0 / cfg.fps

    def _drain_commands(self) -> None:
        assert self._sock is not None
        while True:
            try:
                data, addr = self._sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                self._handle(data.decode("utf-8", errors="replace").strip(), addr)
            except Exception:
                log.exception("command %r failed", data[:64])

    def _reply(self, addr: tuple[str, int], text: str) -> None:
        assert self._sock is not None
        try:
            self._sock.sendto(text.encode(), addr)
        except OSError as e:
            log.debug("reply not sent: %s", e)

    # ------------------------------------------------------------ commands

    def _handle(self, text: str, addr: tuple[str, int]) -> None:
        self.commands += 1
        parts = text.split()
        if not parts:
            return
        verb = parts[0].lower()
        if verb == "command":
            self.sdk_mode = True
            self.client_ip = addr[0]
            self._reply(addr, "ok")
            return
        if not self.sdk_mode:
            return  # the drone ignores everything before SDK mode
        self.client_ip = addr[0]
        # Any command counts for the 15 s auto-land, queries included (as on the drone).
        self.vehicle.last_cmd_s = self.vehicle.t
        if verb.endswith("?"):
            self._reply(addr, self._query(verb))
            return
        if verb == "streamon":
            if self._stream is None:
                self._stream = H264Stream(self.config.video_size, self.config.fps)
            self.streaming = True
            now = time.monotonic()
            if self._first_streamon is None:
                self._first_streamon = now
            if self._video_stall_until == math.inf:
                self._end_stall(now, "streamon")
            self._reply(addr, "ok")
            return
        if verb == "streamoff":
            self.streaming = False
            self._stream = None
            self._reply(addr, "ok")
            return
        if verb == "speed":
            try:
                v = _parse_int(parts[1])
            except (IndexError, ValueError):
                self._reply(addr, "error")
                return
            if not 10 <= v <= 100:
                self._reply(addr, "error out of range 10..100")
                return
            self._speed = v
            self._reply(addr, "ok")
            return
        cmd, err = self._to_command(verb, parts[1:])
        if cmd is None:
            if verb != "rc":  # rc never gets a reply, not even an error
                self._reply(addr, err or f"unknown command: {verb}")
            return
        urgent = isinstance(cmd, RcCmd | StopCmd | LandCmd | EmergencyCmd)
        refusal = self.vehicle.apply(cmd)
        if isinstance(cmd, RcCmd):
            if refusal is None and self._pending is not None and not self.vehicle.busy:
                self._pending = None  # the sticks took over from the move: no ok for it
            return
        if refusal is not None:
            text = refusal.text
            self._reply(addr, text if text.startswith("error") else f"error {text}")
            return
        if urgent:
            self._pending = None  # a move interrupted by stop/land/emergency never gets its ok
        if isinstance(cmd, EmergencyCmd | StopCmd) or not self.vehicle.busy:
            self._reply(addr, "ok")
            return
        self._pending = (addr, verb)
        self._abort = None

    def _to_command(self, verb: str, args: list[str]) -> tuple[AnyCommand | None, str | None]:
        """SDK text -> a validated shared command (the shared ranges are the Tello's)."""
        body: dict[str, Any]
        try:
            if verb in ("takeoff", "land", "stop", "emergency"):
                body = {"kind": verb}
            elif verb in ("forward", "back", "left", "right", "up", "down"):
                body = {"kind": "move", "op": verb, "cm": int(args[0])}
            elif verb in ("cw", "ccw"):
                body = {"kind": "move", "op": verb, "deg": int(args[0])}
            elif verb == "go":
                x, y, z, sp = (int(a) for a in args[:4])
                # SDK go: x forward, y left, z up (cm) - the shared GoCmd's frame.
                body = {"kind": "go", "x": x, "y": y, "z": z, "speed": sp}
            elif verb == "rc":
                a, b, c, d = (int(v) for v in args[:4])
                body = {"kind": "rc", "lr": a, "fb": b, "ud": c, "yaw": d}
            elif verb in ("flip", "curve", "wifi", "mon", "moff", "mdirection", "ap"):
                return None, f"error {verb} not supported by the emulator"
            else:
                return None, None
        except (IndexError, ValueError):
            return None, f"error bad arguments for {verb}"
        try:
            cmd = decode_command(json.dumps(body))
            if isinstance(cmd, RcCmd):
                # The Tello holds sticks until the next rc: not a wire command, so not bound by
                # the wire's rc ttl limit (the edge applies its own dead-man rule upstream).
                cmd.ttl_ms = RC_HOLD_MS
            return cmd, None
        except MessageError as e:
            return None, f"error {e.reason}"

    def _query(self, verb: str) -> str:
        st = self.vehicle.state_msg()
        templ = self._templ()
        answers = {
            "battery?": f"{math.floor(st.battery_pct)}",
            "speed?": f"{float(self._speed):.1f}",
            "time?": f"{math.floor(self._motor_s)}s",
            "height?": f"{round(st.height_cm / 10)}dm",
            "temp?": f"{round(templ)}~{round(templ + 3)}C",
            "attitude?": f"pitch:{round(st.pitch_deg)};roll:{round(st.roll_deg)};yaw:{round(st.yaw_deg)};",
            "baro?": f"{100.0 + st.height_cm / 100.0:.2f}",
            "tof?": f"{round(st.tof_cm * 10)}mm",
            "wifi?": "90",
            "sdk?": "20",
            "sn?": "0TQEMULATOR0001",
        }
        return answers.get(verb, f"unknown command: {verb}")

    def _templ(self) -> float:
        # Warms up while the motors run, like the drone (which refuses to fly when too hot).
        return 40.0 + min(self._motor_s / 60.0, 20.0)

    def _after_step(self) -> None:
        for note, _cmd in self.vehicle.pop_events():
            if note.code == "collision":
                self._jolt = True
            if note.code == "interrupted" and note.cause in ("collision", "timeout"):
                self._abort = note.text
            log.debug("vehicle event %s: %s", note.code, note.text)
        if self._pending is not None and not self.vehicle.busy:
            addr, _ = self._pending
            self._pending = None
            self._reply(addr, self._abort or "ok")
            self._abort = None

    # ------------------------------------------------------------ streams

    def _send_state(self) -> None:
        if not self.sdk_mode or self.client_ip is None or self._sock is None:
            return
        st = self.vehicle.state_msg()
        # Body-frame specific force in milli-g: gravity reads -1000 on z at rest (the Tello's sign).
        ax, ay, az = (v * 1000.0 / 9.81 for v in self._accel_body())
        accel = (ax, -ay, -1000.0 - az)
        if self._jolt:
            accel = (accel[0] - COLLISION_JOLT_MG, accel[1], accel[2])
            self._jolt = False
        try:
            self._sock.sendto(
                format_state(st, self._motor_s, accel, self._templ()),
                (self.client_ip, self.config.state_port),
            )
            self.states_sent += 1
        except OSError as e:
            log.debug("state not sent: %s", e)

    def _accel_body(self) -> tuple[float, float, float]:
        acc = getattr(self.vehicle, "acc", None)
        w2b = getattr(self.vehicle, "world_to_body", None)
        if acc is None or w2b is None:
            return (0.0, 0.0, 0.0)
        b = w2b(np.asarray(acc, dtype=np.float64))
        return (float(b[0]), float(b[1]), float(b[2]))

    def _send_video(self) -> None:
        if self._stream is None or self.client_ip is None or self._video_sock is None:
            return
        rgb = self._last_rgb
        if rgb is None:
            w, h = self.config.render_size
            rgb = np.zeros((h, w, 3), np.uint8)
        t0 = time.perf_counter()
        units = self._stream.encode(rgb)
        self.encode_ms.append((time.perf_counter() - t0) * 1000)
        if len(self.encode_ms) > 1000:
            del self.encode_ms[:500]
        if self._video_stalled(time.monotonic()):
            # Encoded, not sent: the client misses these frames' references, as after a fade.
            self.frames_withheld += len(units)
            return
        dest = (self.client_ip, self.config.video_port)
        for au in units:
            for part in split_access_unit(au):
                try:
                    self._video_sock.sendto(part, dest)
                except OSError as e:
                    log.debug("video datagram not sent: %s", e)
                    return
            self.frames_sent += 1


# ---------------------------------------------------------------- the simulator behind it


class OpenSpace:
    """A world with nothing but the floor at z = 0 (protocol tests without pybullet)."""

    def set_inflation(self, x: float, y: float, z: float) -> None:
        pass

    def sweep(self, p0: Any, p1: Any, ignore_floor: bool = False) -> float | None:
        return None

    def ground_below(self, x: float, y: float, z: float) -> float:
        return 0.0


def pattern_renderer(vehicle: Any, size: tuple[int, int]) -> Renderer:
    """A cheap synthetic camera that changes with yaw and position (for protocol tests)."""
    w, h = size
    xs = np.arange(w, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]

    def render() -> np.ndarray:
        yaw = float(getattr(vehicle, "yaw_deg", 0.0))
        pos = getattr(vehicle, "pos", np.zeros(3))
        shift = yaw * 4.0 + float(pos[0]) * 50.0
        r = (np.sin((xs + shift) / 17.0) * 127 + 128) * np.ones_like(ys)
        g = (np.cos((ys + float(pos[2]) * 80.0) / 11.0) * 127 + 128) * np.ones_like(xs)
        b = ((xs + ys + shift) % 256) * np.ones((h, w), np.float32)
        return np.stack([r, g, b], axis=-1).astype(np.uint8)

    return render


def build_vehicle(arena: str, density: str, seed: int, start_index: int = 0) -> tuple[Any, Any]:
    """The simulator's own vehicle in its own world, landed at the arena's fixed start pose."""
    from sim.arenas import StartSampler, build_arena
    from sim.vehicle import Vehicle
    from sim.world import World

    spec = build_arena(arena, density=density, seed=seed)
    world = World(spec, texture_seed=seed)
    vehicle = Vehicle(world)
    pose = StartSampler(spec).fixed(start_index, seed)
    vehicle.reset((pose.x, pose.y, 0.0), pose.yaw_deg, flying=False)
    return vehicle, world


DepthSink = Callable[[np.ndarray, int], None]


def world_renderer(
    world: Any, vehicle: Any, size: tuple[int, int], depth_sink: DepthSink | None = None
) -> Renderer:
    """The world's camera at the vehicle's pose; ``depth_sink`` gets each render's metric depth."""
    w, h = size
    count = 0

    def render() -> np.ndarray:
        nonlocal count
        x, y, z = (float(v) for v in vehicle.pos)
        rgb, depth = world.render_rgbd((x, y, z), float(vehicle.yaw_deg), w, h, need_rgb=True)
        count += 1
        if depth_sink is not None:
            depth_sink(depth, count)
        return np.ascontiguousarray(rgb)

    return render


# ---------------------------------------------------------------- CLI (dispatched by sim/__main__.py)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The emulator's flags (``TelloProgramConfig`` but the world's and truth depth's, which
    ``python -m sim --tello`` adds as the node does; the Zenoh flags are ``shared.transport``'s)."""
    g = parser.add_argument_group("tello emulator (--tello)")
    add_dataclass_args(g, EmulatorConfig, skip=NOT_FLAGS, prefix="tello_", fill_defaults=True)
    # Repeatable AT:FOR pairs: not a form of shared.dataclass_cli, so the one flag made here,
    # its help the field's own comment.
    g.add_argument(
        VIDEO_STALL_FLAG,
        type=video_stall_arg,
        action="append",
        default=[],  # argparse appends to a copy: the parser's default stays empty
        metavar="AT:FOR",
        dest="tello_video_stalls",
        help=field_docs(EmulatorConfig)["video_stalls"] + " (default: none)",
    )
    add_dataclass_args(g, TelloProgramConfig, fill_defaults=True)


def config_from_args(args: argparse.Namespace) -> TelloProgramConfig:
    """The program's config of parsed flags (a ``ValueError`` line for a value it refuses)."""
    base = TelloProgramConfig(
        world=dataclass_from_args(WorldConfig, args),
        depth=dataclass_from_args(TruthDepthConfig, args),
        emulator=dataclass_from_args(EmulatorConfig, args, prefix="tello_"),
    )
    return dataclass_from_args(TelloProgramConfig, args, base=base)


def run(config: TelloProgramConfig, args: argparse.Namespace) -> int:
    """The emulator with ``config``; ``args`` holds the Zenoh flags (``add_zenoh_args``'s)."""
    cfg = config.emulator
    world: Any = None
    session: Any = None
    if config.tello_world == "open":
        from sim.vehicle import Vehicle

        vehicle: Any = Vehicle(OpenSpace())
        render = pattern_renderer(vehicle, cfg.render_size)
    else:
        w = config.world
        vehicle, world = build_vehicle(w.arena, w.density, w.seed, w.start_index)
        sink = None
        if config.depth.publish_depth or config.publish_truth:
            session = _zenoh_session(args)
        if config.depth.publish_depth:
            sink = _truth_depth_publisher(args, session, config.depth.depth_dtype)
        render = world_renderer(world, vehicle, cfg.render_size, sink)
    if config.publish_truth and session is None:
        # The open world has ground truth too (fault tests watch the vehicle with no edge there).
        session = _zenoh_session(args)
    on_state = _truth_publisher(args, session) if config.publish_truth else None
    stop = stop_on_signals("stopping the emulator")
    emu = TelloEmulator(vehicle, render, cfg, on_state)
    try:
        emu.start()
        while not stop.wait(0.5):
            pass
    finally:
        emu.stop()
        if world is not None:
            world.close()
        if session is not None:
            session.close()
    return 0


def _zenoh_session(args: argparse.Namespace) -> Any:
    from shared.transport import ZenohOptions, open_session

    return open_session(ZenohOptions.from_args(args))


def _truth_publisher(args: argparse.Namespace, session: Any) -> Callable[[EmulatedVehicle], None]:
    """The vehicle's true pose on ``sim/truth`` at the state rate, dropped (never queued) under congestion."""
    import zenoh

    from shared.messages import Sequencer, Truth, now_ns
    from shared.transport import keyspace_from_args

    keys = keyspace_from_args(args)
    pub = session.declare_publisher(
        keys.truth_pose(),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.DROP,
    )
    seq = Sequencer()

    def publish(vehicle: Any) -> None:
        x, y, z = (float(v) for v in vehicle.pos)
        msg = Truth(
            seq=seq.next(),
            stamp_ns=now_ns(),
            pose_m=[x, y, z],
            yaw_deg=float(vehicle.yaw_deg),
            flying=bool(vehicle.flying),
            collisions=int(vehicle.collisions),
            sim_time_s=float(vehicle.t),
        )
        pub.put(encode(msg))

    log.info("publishing the true pose on %s (evaluation only)", keys.truth_pose())
    return publish


def _truth_depth_publisher(args: argparse.Namespace, session: Any, dtype: DepthDtype) -> DepthSink:
    """Ground-truth depth on Zenoh beside the UDP protocol (diagnosis only: a Tello has none), so
    ``gcs fly --depth sim-truth`` can fly the emulator through the edge. Same format as the node's."""
    import zenoh

    from shared.transport import keyspace_from_args

    keys = keyspace_from_args(args)
    pub = session.declare_publisher(keys.truth_depth(), encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)

    def sink(depth: np.ndarray, seq: int) -> None:
        payload, att = encode_truth_depth(depth, seq, time.time_ns(), dtype)
        pub.put(payload, attachment=att)

    log.info("publishing ground-truth depth on %s (diagnosis only)", keys.truth_depth())
    return sink


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.tello``: the emulator alone (``python -m sim --tello`` is the usual door)."""
    from shared.logs import setup_logging
    from sim.__main__ import build_tello_parser
    from sim.config import parse_config

    config, args = parse_config(build_tello_parser(), argv, config_from_args)
    setup_logging(args.verbose)
    return run(config, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
