"""Our own Tello SDK 2.0 client over UDP: commands with correct reply matching, ``rc``, state parsing.

Why not djitellopy: it pulls opencv-python beside our opencv-python-headless (they overwrite each
other's ``cv2``), binds process-global sockets to fixed local ports, keeps replies in a FIFO so a
late reply is taken as the answer to the next command, and re-sends a timed-out move (which may
then be flown twice). This client:

- has one command in flight at a time; each command opens a reply *slot* stamped with a generation
  number, and only a reply that arrives while that slot is open (and has the expected shape: a
  value for ``?`` queries, ``ok``/``error ...`` for controls) answers it;
- after a timeout the client is *tainted*: before the next command it drains the socket and waits
  until no reply has come for ``settle_s``, so the late reply of a slow move is discarded instead of
  answering the next command; the timed-out command is never re-sent (only queries may be retried,
  by the caller);
- sends ``rc`` and ``emergency`` at once, without waiting (``rc`` gets no reply; ``emergency`` must
  never queue behind a move);
- binds only the ports it is configured with (``local_cmd_port=0``: any free port).

Units are the SDK's: cm, degrees, cm/s, percent; the state's ``vgx..vgz`` are dm/s (converted here).
"""

from __future__ import annotations

import errno
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from shared.messages import State
from shared.tello_link import TELLO_CMD_PORT, TELLO_IP, TELLO_STATE_PORT, TELLO_VIDEO_PORT

log = logging.getLogger(__name__)


class PortInUseError(OSError):
    """A UDP port the edge needs is bound by another process: said plainly, never shared."""


def bind_exclusive(s: socket.socket, ip: str, port: int, what: str) -> None:
    """Bind without SO_REUSEADDR: on Linux two UDP sockets that both set it share a port, and the
    second silently takes or interleaves the first one's datagrams (two SITL setups mixed video)."""
    try:
        s.bind((ip, port))
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            s.close()
            raise PortInUseError(
                e.errno,
                f"{what}: UDP port {port} on {ip} is already in use by another process (another edge or "
                "Tello client?); stop it or choose another port",
            ) from None
        raise


#: The SDK's video datagram size: a shorter datagram ends an access unit.
VIDEO_DATAGRAM = 1460


class TelloError(RuntimeError):
    """The drone answered ``error ...`` (the text is the drone's reason, e.g. ``No valid imu``)."""

    def __init__(self, command: str, reply: str) -> None:
        super().__init__(f"{command!r} refused by the drone: {reply}")
        self.command = command
        self.reply = reply


class TelloTimeoutError(TimeoutError):
    """No reply in time. The command may still have been carried out: it is never re-sent."""


class SupersededError(RuntimeError):
    """An urgent command (land, stop) took the reply slot of this one while it was in flight."""


@dataclass
class TelloConfig:
    """Where the drone is and where we listen. Defaults are the real Tello's."""

    #: The drone's address (the Tello's own Wi-Fi network gives it 192.168.10.1).
    ip: str = field(default=TELLO_IP, metadata={"metavar": "IP"})
    #: The drone's command port (replies come back to our sending socket).
    cmd_port: int = field(default=TELLO_CMD_PORT, metadata={"metavar": "PORT"})
    #: Our port for the drone's state datagrams.
    state_port: int = field(default=TELLO_STATE_PORT, metadata={"metavar": "PORT"})
    #: Our port for the drone's H.264 video datagrams.
    video_port: int = field(default=TELLO_VIDEO_PORT, metadata={"metavar": "PORT"})
    #: Local address of our command socket.
    local_ip: str = "0.0.0.0"
    #: Local port of our command socket (0: any free port).
    local_cmd_port: int = field(default=0, metadata={"metavar": "PORT", "aliases": ("--tello-local-port",)})
    #: Default wait for a reply (s); moves get their own longer timeouts from the caller.
    timeout_s: float = 7.0
    #: After a timeout, the socket must be quiet this long before the next command (s).
    settle_s: float = 0.5
    #: ...but never wait longer than this for quiet (a chatty link must not block a land) (s).
    settle_max_s: float = 2.0


@dataclass
class _Slot:
    gen: int
    command: str
    query: bool
    event: threading.Event = field(default_factory=threading.Event)
    reply: str | None = None
    superseded: bool = False


def _reply_fits(reply: str, query: bool) -> bool:
    """A control's reply is ``ok``/``error...``; a query's is a value (never a bare ``ok``)."""
    low = reply.strip().lower()
    if query:
        return low != "ok"
    return low == "ok" or low.startswith("error")


class TelloClient:
    """The SDK 2.0 command channel. Thread-safe; use as a context manager or ``open()``/``close()``."""

    def __init__(self, config: TelloConfig | None = None) -> None:
        self.config = config or TelloConfig()
        self._sock: socket.socket | None = None
        self._ip = self.config.ip
        self._lock = threading.Lock()  # guards the slot, generation and counters
        self._turn = threading.Lock()  # one non-urgent command in flight at a time
        self._slot: _Slot | None = None
        self._gen = 0
        self._tainted = False
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._reader: threading.Thread | None = None
        self._closing = threading.Event()
        #: Replies that answered nothing (late, unsolicited, wrong shape): discarded, counted.
        self.stray_replies = 0
        self.timeouts = 0
        self.sent = 0

    # ------------------------------------------------------------ lifecycle

    @property
    def address(self) -> tuple[str, int]:
        return (self._ip, self.config.cmd_port)

    @property
    def is_connected(self) -> bool:
        return self._sock is not None

    def open(self) -> TelloClient:
        if self._sock is not None:
            return self
        # A host name (a compose service) is resolved once: replies are matched by source address.
        self._ip = socket.gethostbyname(self.config.ip)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bind_exclusive(s, self.config.local_ip, self.config.local_cmd_port, "Tello commands (local port)")
        s.settimeout(0.2)
        self._sock = s
        self._closing.clear()
        self._reader = threading.Thread(target=self._read_loop, name="tello-replies", daemon=True)
        self._reader.start()
        log.info("Tello command channel %s:%d (local port %d)", *self.address, s.getsockname()[1])
        return self

    def close(self) -> None:
        self._closing.set()
        if self._reader is not None:
            self._reader.join(1.0)
            self._reader = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> TelloClient:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_port(self) -> int:
        if self._sock is None:
            raise RuntimeError("client is not open")
        return int(self._sock.getsockname()[1])

    @property
    def last_sent_monotonic(self) -> float:
        """When we last sent anything (for the keep-alive against the 15 s auto-land)."""
        return self._last_tx

    @property
    def busy(self) -> bool:
        """A command is waiting for its reply."""
        return self._slot is not None

    # ------------------------------------------------------------ receiving

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                if self._closing.is_set():
                    return
                continue
            if addr[0] != self._ip:
                # A datagram from anyone but the drone is not a reply (spoofing or a stray host).
                with self._lock:
                    self.stray_replies += 1
                continue
            text = data.decode("utf-8", errors="replace").strip()
            with self._lock:
                self._last_rx = time.monotonic()
                slot = self._slot
                if slot is not None and slot.reply is None and _reply_fits(text, slot.query):
                    slot.reply = text
                    slot.event.set()
                    continue
                self.stray_replies += 1
            log.debug("discarded stray reply %r (no command waiting for it)", text)

    # ------------------------------------------------------------ sending

    def _send(self, text: str) -> None:
        if self._sock is None:
            raise RuntimeError("client is not open")
        self._sock.sendto(text.encode(), self.address)
        self._last_tx = time.monotonic()
        self.sent += 1

    def _settle(self) -> None:
        """After a timeout: wait until replies stop arriving, so a late one answers nothing."""
        if not self._tainted:
            return
        start = time.monotonic()
        while time.monotonic() - start < self.config.settle_max_s:
            with self._lock:
                quiet = time.monotonic() - max(self._last_rx, start) >= self.config.settle_s
            if quiet:
                break
            time.sleep(0.01)
        self._tainted = False

    def command(self, text: str, timeout_s: float | None = None, urgent: bool = False) -> str:
        """Send one command and return the drone's reply (``ok`` or a value).

        Raises :class:`TelloError` on ``error ...``, :class:`TelloTimeoutError` when no reply came (the
        command is not re-sent: a move may have been flown), :class:`SupersededError` when an urgent
        command took over. ``urgent`` (land, stop) does not wait behind a command in flight: it
        takes the reply slot; the superseded command's late reply, if any, may then answer it,
        which is acceptable for a hover or a land whose effect is checked on the state anyway.
        """
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        query = text.rstrip().endswith("?")
        if urgent:
            return self._exchange(text, query, timeout)
        with self._turn:
            # An urgent command (a land, say) may hold the slot outside the turn: never take it over.
            deadline = time.monotonic() + timeout
            while self._slot is not None:
                if time.monotonic() >= deadline:
                    raise TelloTimeoutError(f"{text!r} not sent: an urgent command is still in flight")
                time.sleep(0.005)
            self._settle()
            return self._exchange(text, query, timeout)

    def _exchange(self, text: str, query: bool, timeout: float) -> str:
        with self._lock:
            old = self._slot
            if old is not None:
                old.superseded = True
                old.event.set()
            self._gen += 1
            slot = _Slot(self._gen, text, query)
            self._slot = slot
        try:
            self._send(text)
            got = slot.event.wait(timeout)
        finally:
            with self._lock:
                if self._slot is slot:
                    self._slot = None
        if slot.superseded and slot.reply is None:
            raise SupersededError(f"{text!r} was superseded by an urgent command")
        if not got or slot.reply is None:
            with self._lock:
                self.timeouts += 1
            self._tainted = True
            raise TelloTimeoutError(f"no reply to {text!r} in {timeout:.1f} s (not re-sent)")
        reply = slot.reply
        if reply.lower().startswith("error"):
            raise TelloError(text, reply[5:].strip() or "error")
        return reply

    def query(self, text: str, timeout_s: float = 1.0, retries: int = 1) -> str:
        """A read (``battery?``): idempotent, so it may be retried, unlike a control."""
        if not text.endswith("?"):
            raise ValueError(f"{text!r} is not a query")
        for attempt in range(retries + 1):
            try:
                return self.command(text, timeout_s)
            except TelloTimeoutError:
                if attempt == retries:
                    raise
        raise AssertionError("unreachable")

    def rc(self, lr: int, fb: int, ud: int, yaw: int) -> str:
        """``rc a b c d`` at once, no reply expected. Returns the text really sent (after range checks)."""
        vals = [int(v) for v in (lr, fb, ud, yaw)]
        if any(not -100 <= v <= 100 for v in vals):
            raise ValueError(f"rc values {vals} out of -100..100")
        text = "rc {} {} {} {}".format(*vals)
        self._send(text)
        return text

    def emergency(self) -> None:
        """Motors off at once. Not queued behind anything; the drone often does not answer it."""
        with self._lock:
            # A move in flight is over (the motors are off), and the emergency's possible "ok" must
            # answer neither that move nor the next command.
            old = self._slot
            if old is not None:
                old.superseded = True
                old.event.set()
                self._slot = None
        self._send("emergency")
        self._tainted = True


# ---------------------------------------------------------------- state datagrams


def parse_state_fields(datagram: bytes | str) -> dict[str, str]:
    """``key:value;`` pairs of an SDK state datagram (1.3 or 2.0), as strings."""
    text = datagram.decode("ascii", errors="replace") if isinstance(datagram, bytes) else datagram
    out: dict[str, str] = {}
    for part in text.strip().split(";"):
        if ":" not in part:
            continue
        k, v = part.split(":", 1)
        k = k.strip()
        if k:
            out[k] = v.strip()
    return out


#: Fields the shared State message carries directly; the rest go to State.extra.
_CORE = {"pitch", "roll", "yaw", "vgx", "vgy", "vgz", "tof", "h", "bat"}
#: SDK velocities are dm/s (checked against motion in the emulator and the SDK guide's examples).
VG_TO_CM_S = 10.0


class StateParseError(ValueError):
    pass


def _num(fields: dict[str, str], key: str) -> float:
    try:
        return float(fields[key])
    except KeyError:
        raise StateParseError(f"state datagram lacks {key!r}") from None
    except ValueError:
        raise StateParseError(f"state field {key}={fields[key]!r} is not a number") from None


def state_from_fields(fields: dict[str, str], flying: bool) -> State:
    """The shared State of one datagram. ``flying`` comes from the caller (the Tello does not say).

    Frames: Tello ``vgx`` forward, ``vgy`` right, ``vgz`` down (dm/s) -> body x forward, y left,
    z up (cm/s). Everything not in State (temperatures, barometer, accelerations in milli-g,
    motor time, mission pad) is kept in ``extra``.
    """
    bat = max(0.0, min(100.0, _num(fields, "bat")))
    vel = [
        _num(fields, "vgx") * VG_TO_CM_S,
        -_num(fields, "vgy") * VG_TO_CM_S,
        -_num(fields, "vgz") * VG_TO_CM_S,
    ]
    extra: dict[str, float] = {}
    for k, v in fields.items():
        if k in _CORE or k == "mpry":
            continue
        try:
            extra[k] = float(v)
        except ValueError:
            continue
    return State(
        flying=flying,
        battery_pct=bat,
        height_cm=_num(fields, "h"),
        yaw_deg=_num(fields, "yaw"),
        pitch_deg=_num(fields, "pitch"),
        roll_deg=_num(fields, "roll"),
        vel_cm_s=vel,
        tof_cm=_num(fields, "tof"),
        extra=extra,
    )


def parse_state(datagram: bytes | str, flying: bool) -> State:
    """Parse one state datagram; raises :class:`StateParseError`."""
    return state_from_fields(parse_state_fields(datagram), flying)


#: Called by StateReceiver with (fields, arrival time.monotonic()) on its thread.
StateCallback = Callable[[dict[str, str], float], None]


class StateReceiver:
    """Receives state datagrams on ``port`` in a thread; keeps the newest fields and arrival time."""

    def __init__(self, port: int, bind_ip: str = "0.0.0.0", drone_ip: str | None = None) -> None:
        self.port = port
        self.bind_ip = bind_ip
        self.drone_ip = drone_ip
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._fields: dict[str, str] | None = None
        self._cond = threading.Condition(self._lock)
        self.last_rx_monotonic = 0.0
        self.received = 0
        self.malformed = 0
        self.callbacks: list[StateCallback] = []

    def start(self) -> StateReceiver:
        if self.drone_ip:
            # Only the drone's datagrams count (anyone on the Wi-Fi could send a fake "bat:100").
            self.drone_ip = socket.gethostbyname(self.drone_ip)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bind_exclusive(s, self.bind_ip, self.port, "Tello state (--tello-state-port)")
        s.settimeout(0.2)
        self._sock = s
        self._thread = threading.Thread(target=self._loop, name="tello-state", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _loop(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            if self.drone_ip and addr[0] != self.drone_ip:
                continue
            fields = parse_state_fields(data)
            if "bat" not in fields or "h" not in fields:
                self.malformed += 1
                continue
            now = time.monotonic()
            with self._cond:
                self._fields = fields
                self.last_rx_monotonic = now
                self.received += 1
                self._cond.notify_all()
            for cb in list(self.callbacks):
                try:
                    cb(fields, now)
                except Exception:
                    log.exception("state callback failed")

    def newest(self) -> dict[str, str] | None:
        with self._lock:
            return dict(self._fields) if self._fields is not None else None

    def age_s(self) -> float:
        """Seconds since the last datagram (inf before the first)."""
        if self.last_rx_monotonic == 0.0:
            return float("inf")
        return time.monotonic() - self.last_rx_monotonic

    def wait(self, timeout_s: float) -> bool:
        with self._cond:
            if self._fields is not None:
                return True
            self._cond.wait(timeout_s)
            return self._fields is not None
