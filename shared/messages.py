"""Typed, versioned messages and their one codec (JSON on the wire, validated at decode).

Every message carries ``v`` (its type's schema version), ``seq`` and ``stamp_ns``. Each message
type is versioned on its own (``VERSION``; table in docs/shared-api.md): bumping the event or
command contract leaves camera headers, state and heartbeats readable, so old recordings replay.
Decoding checks types, ranges, required fields and the schema version, and raises
:class:`MessageError` with a reason a person can read; receivers count and drop such messages
(see :class:`DropCounter`).

Nothing a sender writes can crash the decoder: the size is checked first (per key, see
``shared.keys.PAYLOAD_LIMITS``), then the nesting depth by a scan that does not recurse (msgspec
itself recurses, and 1000 levels raise ``RecursionError``), then msgspec validates with every
integer inside the signed 64-bit range (``seq`` and ``stamp_ns`` tighter still), and any exception
left, of any type, becomes a :class:`MessageError`.

Commands speak the Tello SDK's own terms and ranges (cm, degrees, -100..100 sticks) so the edge
stays a thin relay and the simulator obeys the same semantics.
"""

from __future__ import annotations

import logging
import re
import secrets
import threading
import time
from collections import Counter
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgspec
from msgspec import Meta, Struct

from shared.events import Cause, EventCode, HoldReason, Note
from shared.keys import PAYLOAD_LIMITS

log = logging.getLogger(__name__)

#: The version of message types that have never changed (state, camera header, decision, ...);
#: a type that changed says its own (``Event.VERSION``, ``Command.VERSION``).
SCHEMA_VERSION = 1
#: Anything bigger is refused before parsing: no JSON message of ours comes near it.
MAX_MESSAGE_BYTES = 256 * 1024
#: Deeper JSON is refused before msgspec sees it; our messages nest 2 levels (a list in an object).
MAX_JSON_DEPTH = 16
INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
#: The largest ``seq``: exact as a JSON double, and a counter started from the wall clock in
#: microseconds (the pilot's) reaches it only in the year 2255; a bigger one is no counter of ours.
MAX_SEQ = 2**53

Stick = Annotated[int, Meta(ge=-100, le=100)]
#: Who may command a vehicle; each has its own key, ``cmd/<source>`` (``shared.keys``).
Source = Literal["pilot", "operator"]
#: The longest ``ttl_ms`` an ``rc`` on the wire may carry: the dead-man time of a command that
#: nobody renews. (The Tello emulator's internal "hold until the next rc" is not a wire command.)
RC_TTL_MAX_MS = 1000
#: A sender's session: its seq space. Random per process (``new_session_id``); a restarted sender
#: or a stale high seq therefore never locks a sender out, and a replay within a session is dropped.
SessionId = Annotated[str, Meta(max_length=64, pattern=r"^[A-Za-z0-9_.\-]*$")]
CommandKind = Literal["rc", "move", "go", "takeoff", "land", "stop", "emergency", "release"]
#: msgspec accepts integers of any size (2**64 would decode): every integer field is bounded.
Int64 = Annotated[int, Meta(ge=INT64_MIN, le=INT64_MAX)]
NonNeg = Annotated[int, Meta(ge=0, le=INT64_MAX)]
Seq = Annotated[int, Meta(ge=0, le=MAX_SEQ)]
#: Nanoseconds since the epoch (0: unset); int64 holds them until 2262.
StampNs = Annotated[int, Meta(ge=0, le=INT64_MAX)]

MOVE_LINEAR_OPS = ("forward", "back", "left", "right", "up", "down")
MOVE_TURN_OPS = ("cw", "ccw")
MoveOp = Literal["forward", "back", "left", "right", "up", "down", "cw", "ccw"]


class MessageError(ValueError):
    """A payload that is not a valid message; ``kind`` is a short label used for counting."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


def now_ns() -> int:
    """Wall-clock stamp for ``stamp_ns`` (time.time_ns: comparable only on one host)."""
    return time.time_ns()


def new_session_id() -> str:
    """A fresh sender session id (64 random bits, hex)."""
    return secrets.token_hex(8)


class Message(Struct, kw_only=True, forbid_unknown_fields=False):
    """Fields every message carries. A subclass that changes its contract sets both ``v``'s
    default and ``VERSION`` to its new version."""

    v: Int64 = SCHEMA_VERSION
    seq: Seq = 0
    stamp_ns: StampNs = 0

    VERSION: ClassVar[int] = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.v != self.VERSION:
            name = type(self).__name__
            raise ValueError(
                f"unsupported schema version {self.v} of {name} (this build speaks {self.VERSION})"
            )


# ---------------------------------------------------------------- telemetry, events, pilot output


class State(Message, kw_only=True):
    """Vehicle telemetry, >= 10 Hz. Body frame velocities in cm/s (x forward, y left, z up)."""

    flying: bool
    battery_pct: Annotated[float, Meta(ge=0, le=100)]
    height_cm: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    vel_cm_s: Annotated[list[float], Meta(min_length=3, max_length=3)]
    tof_cm: float
    #: Simulator only: world pose in metres (z up) and the collision flag.
    pose_m: Annotated[list[float], Meta(min_length=3, max_length=3)] | None = None
    collided: bool | None = None
    #: Edge only: extra Tello fields (temperature, barometer, ...), free-form.
    extra: dict[str, float] | None = None
    #: Edge and simulator: why the vehicle side began a landing that no command asked for (a
    #: failsafe rule: ``pilot_lost``, ``operator_lost``, ``battery``, ``flight_time``,
    #: ``shutdown``; the vehicle's own ``auto_land``), from the moment it begins until the next
    #: take-off; ``None`` otherwise. Telemetry repeats it at 10 Hz, so a peer that was cut off
    #: when the ``land`` event went out still learns, typed, that the descent it sees is a
    #: failsafe's. (Optional with a default: older peers ignore it, older senders omit it.)
    landing_cause: Cause | None = None


class Event(Message, kw_only=True):
    """Something a process wants others to know, on ``event/<origin>`` (``shared.keys``).

    Version 2: a typed ``code`` (``shared.events``) replaced version 1's free ``kind``/``reason``;
    ``text`` is for people only. An event answering a command names it by ``cmd_*``.
    """

    v: Int64 = 2
    code: EventCode
    text: str = ""
    #: The role that raised it (edge, sim, pilot, gcs, operator); the key names it too.
    origin: str = ""
    #: For ``refused``, ``interrupted``, ``failsafe`` and ``error``: why, as a code.
    cause: Cause | None = None
    #: The command this event answers (``accepted``, ``completed``, ``refused``, ``interrupted``).
    cmd_source: Source | None = None
    cmd_session: SessionId | None = None
    cmd_seq: Seq | None = None
    cmd_kind: CommandKind | None = None
    #: For the pilot's ``pilot_hold``: why it holds, as a code (``shared.events.HoldReason``).
    hold: HoldReason | None = None

    VERSION: ClassVar[int] = 2

    def answers(self, cmd: Command, source: str) -> bool:
        """True when this event answers ``cmd`` as sent by ``source`` (same session and seq)."""
        return (
            self.cmd_seq == cmd.seq
            and self.cmd_source == source
            and self.cmd_session == cmd.session
            and self.cmd_kind == cmd.KIND
        )


class Decision(Message, kw_only=True):
    """One pilot decision: the action, the 49 probabilities, and where the time went (ms)."""

    action: NonNeg
    probs: list[float]
    latency_ms: dict[str, float]
    mode: Literal["step", "rc"] = "step"
    frame_seq: Seq = 0
    policy: str = ""
    #: The pilot's reflex (``gcs fly --reflex``): ``off`` (none), ``pass`` (the policy's move is
    #: flown), ``veto`` (its move was blocked: ``action`` is the one flown instead), ``turn`` (every
    #: move blocked: a turn in place of ``turn_deg``, positive = clockwise; ``action`` is not
    #: flown) or ``forced`` (turned a full circle: the clearest move is flown).
    reflex: Literal["off", "pass", "veto", "turn", "forced"] = "off"
    #: The policy's own move, before the reflex (None without one).
    policy_action: Annotated[int, Meta(ge=0, le=255)] | None = None
    turn_deg: Annotated[int, Meta(ge=-360, le=360)] = 0
    #: The reflex's clearance (m) of the move flown (of the best move for a turn).
    clearance_m: Annotated[float, Meta(ge=0)] | None = None


class Heartbeat(Message, kw_only=True):
    """The pilot's pulse (>= 5 Hz while it is in command)."""


class Truth(Message, kw_only=True):
    """Simulator only (``sim/truth``): where the vehicle really is, for evaluation, never for flight.

    The Tello emulator publishes it beside the UDP protocol so that an evaluation through the edge
    measures distance and collisions from the simulator, not from the edge's estimate.
    """

    #: World position (m, z up) and heading (deg, positive = clockwise seen from above).
    pose_m: Annotated[list[float], Meta(min_length=3, max_length=3)]
    yaw_deg: float
    flying: bool
    #: Collisions since the simulator started (a count, so none is missed between samples).
    collisions: NonNeg
    #: Simulated time (s).
    sim_time_s: float = 0.0


#: The pixel types of a truth-depth sample (``shared.truth_depth``).
DepthDtype = Literal["float16", "float32"]


class TruthDepthHeader(Message, kw_only=True):
    """Simulator only: the JSON attachment of a ``sim/depth`` sample (raw little-endian metric
    depth, row-major ``height`` x ``width``); ``seq`` is the camera frame's it was rendered with."""

    width: Annotated[int, Meta(gt=0, le=8192)]
    height: Annotated[int, Meta(gt=0, le=8192)]
    dtype: DepthDtype = "float16"
    unit: Literal["m"] = "m"


class ViewHeader(Message, kw_only=True):
    """The JSON attachment of the pilot's ``depth`` sample (the 128x128 view it acted on, PNG)."""

    width: Annotated[int, Meta(gt=0, le=8192)]
    height: Annotated[int, Meta(gt=0, le=8192)]
    #: The camera frame (its header's ``seq``) the view was made from.
    frame_seq: Seq = 0


class ArenaOutline(Message, kw_only=True):
    """Simulator only (``sim/map``, about once a second): the arena seen from above, for plots and
    the console. Obstacles are the boxes that reach into the flight band, as axis-aligned
    rectangles ``[x0, y0, x1, y1]`` in world metres (x east, y north)."""

    arena: Annotated[str, Meta(max_length=64)]
    #: ``[xmin, xmax, ymin, ymax]`` (m).
    extent: Annotated[list[float], Meta(min_length=4, max_length=4)]
    boxes: Annotated[list[Annotated[list[float], Meta(min_length=4, max_length=4)]], Meta(max_length=20_000)]


class CameraHeader(Message, kw_only=True):
    """JSON attachment of a ``camera`` sample (the payload itself is raw JPEG bytes)."""

    width: Annotated[int, Meta(gt=0, le=8192)]
    height: Annotated[int, Meta(gt=0, le=8192)]
    #: Set when the published image was resampled from another render size (e.g. the emulator).
    note: str = ""


# ---------------------------------------------------------------- commands


class Command(Message, kw_only=True, tag_field="kind"):
    """Version 2: the source is the key (``cmd/<source>``; a ``source`` field, where present, must
    match it), ``session`` names the sender's seq space, ``rc`` carries ``ttl_ms`` <= 1000."""

    v: Int64 = 2
    source: Source | None = None
    session: SessionId = ""
    #: Commands older than this on arrival are dropped; for ``rc`` it is also the dead-man time.
    ttl_ms: Annotated[int, Meta(ge=1, le=60_000)] | None = None

    VERSION: ClassVar[int] = 2
    KIND: ClassVar[str] = ""


class RcCmd(Command, kw_only=True, tag="rc"):
    """Tello ``rc a b c d``: left/right, forward/back, up/down, yaw; hover after ``ttl_ms``."""

    lr: Stick = 0
    fb: Stick = 0
    ud: Stick = 0
    yaw: Stick = 0
    ttl_ms: Annotated[int, Meta(ge=1, le=RC_TTL_MAX_MS)] | None = 500

    KIND: ClassVar[str] = "rc"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ttl_ms is None:
            raise ValueError("rc needs ttl_ms (the dead-man time)")

    def is_zero(self) -> bool:
        return self.lr == 0 and self.fb == 0 and self.ud == 0 and self.yaw == 0


class MoveCmd(Command, kw_only=True, tag="move"):
    """Tello ``forward|back|left|right|up|down cm`` (20..500) or ``cw|ccw deg`` (1..360)."""

    op: MoveOp
    cm: Int64 | None = None
    deg: Int64 | None = None

    KIND: ClassVar[str] = "move"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.op in MOVE_TURN_OPS:
            if self.deg is None or self.cm is not None:
                raise ValueError(f"move {self.op} takes deg (1..360) and no cm")
            if not 1 <= self.deg <= 360:
                raise ValueError(f"move {self.op} deg {self.deg} out of range 1..360")
        else:
            if self.cm is None or self.deg is not None:
                raise ValueError(f"move {self.op} takes cm (20..500) and no deg")
            if not 20 <= self.cm <= 500:
                raise ValueError(f"move {self.op} cm {self.cm} out of range 20..500")

    def sdk(self) -> str:
        return f"{self.op} {self.deg if self.op in MOVE_TURN_OPS else self.cm}"


class GoCmd(Command, kw_only=True, tag="go"):
    """Tello ``go x y z speed`` in the body frame (cm, x forward, y left, z up; speed cm/s)."""

    x: Annotated[int, Meta(ge=-500, le=500)]
    y: Annotated[int, Meta(ge=-500, le=500)]
    z: Annotated[int, Meta(ge=-500, le=500)]
    speed: Annotated[int, Meta(ge=10, le=100)] = 60

    KIND: ClassVar[str] = "go"

    def __post_init__(self) -> None:
        super().__post_init__()
        if all(-20 <= c <= 20 for c in (self.x, self.y, self.z)):
            raise ValueError(f"go ({self.x}, {self.y}, {self.z}): x, y and z may not all be inside -20..20")

    def sdk(self) -> str:
        return f"go {self.x} {self.y} {self.z} {self.speed}"


class TakeoffCmd(Command, kw_only=True, tag="takeoff"):
    KIND: ClassVar[str] = "takeoff"


class LandCmd(Command, kw_only=True, tag="land"):
    KIND: ClassVar[str] = "land"


class StopCmd(Command, kw_only=True, tag="stop"):
    """Hover in place."""

    KIND: ClassVar[str] = "stop"


class EmergencyCmd(Command, kw_only=True, tag="emergency"):
    """Motors off at once: the vehicle falls."""

    KIND: ClassVar[str] = "emergency"


class ReleaseCmd(Command, kw_only=True, tag="release"):
    """An operator hands control back to the pilot."""

    KIND: ClassVar[str] = "release"


AnyCommand = RcCmd | MoveCmd | GoCmd | TakeoffCmd | LandCmd | StopCmd | EmergencyCmd | ReleaseCmd
COMMAND_TYPES: tuple[type[Command], ...] = (
    RcCmd,
    MoveCmd,
    GoCmd,
    TakeoffCmd,
    LandCmd,
    StopCmd,
    EmergencyCmd,
    ReleaseCmd,
)


def event_of(note: Note, origin: str, cmd: Command | None = None) -> Event:
    """The event announcing ``note`` from ``origin``, answering ``cmd`` where it answers one.

    Receivers set a command's source from its key once it is admitted; a command without one is
    internal (a failsafe's stop or land, made by the vehicle side itself): nobody sent it, so the
    event answers nobody (no ``cmd_*`` fields) and no pilot mistakes it for the answer to its own
    command of the same seq. The edge and the simulator both rely on this rule being here."""
    ev = Event(code=note.code, text=note.text, origin=origin, cause=note.cause)
    if cmd is not None and cmd.source:
        ev.cmd_source = cmd.source
        ev.cmd_session = cmd.session
        ev.cmd_seq = cmd.seq
        ev.cmd_kind = cmd.KIND  # type: ignore[assignment]
    return ev


# ---------------------------------------------------------------- codec

_encoder = msgspec.json.Encoder()
T = TypeVar("T", bound=Message)
_decoders: dict[Any, msgspec.json.Decoder[Any]] = {}
_dec_lock = threading.Lock()


def _decoder(type_: Any) -> msgspec.json.Decoder[Any]:
    dec = _decoders.get(type_)
    if dec is None:
        with _dec_lock:
            dec = _decoders.setdefault(type_, msgspec.json.Decoder(type_))
    return dec


def encode(msg: Message) -> bytes:
    """JSON bytes of a message."""
    return _encoder.encode(msg)


def _classify(err: Exception) -> str:
    text = str(err)
    if "schema version" in text:
        return "version"
    if "missing required field" in text.lower():
        return "missing_field"
    if "Expected `" in text and ("<=" in text or ">=" in text or "< " in text or "> " in text):
        return "out_of_range"
    if "out of range" in text or "may not all be inside" in text or "takes " in text:
        return "out_of_range"
    if "Invalid value" in text or "Expected one of" in text:
        return "bad_value"
    if "Expected `" in text:
        return "bad_type"
    return "invalid"


def _as_bytes(data: bytes | bytearray | memoryview | str) -> bytes:
    if isinstance(data, str):
        return data.encode()
    return bytes(data)


# A JSON string (escapes included), linear: the two alternatives never match the same text.
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def json_depth_over(raw: bytes, limit: int = MAX_JSON_DEPTH) -> bool:
    """True when ``raw`` nests arrays/objects deeper than ``limit`` (brackets in strings ignored).

    A loop, not a recursion, and cheap: a message with at most ``limit`` opening brackets (all of
    ours) is passed on two ``bytes.count`` calls; only others are scanned, stopping at the first
    level past the limit. Unbalanced input is left to the JSON decoder to refuse.
    """
    if raw.count(b"[") + raw.count(b"{") <= limit:
        return False
    brackets = _JSON_STRING.sub(b"", raw).translate(None, _NOT_BRACKETS)
    depth = 0
    for c in brackets:
        if c in b"[{":
            depth += 1
            if depth > limit:
                return True
        else:
            depth -= 1
    return False


class _VersionOnly(Struct, forbid_unknown_fields=False):
    v: Int64 | None = None


def _other_version(raw: bytes, type_: Any) -> str | None:
    """Why ``raw`` is not this build's version of ``type_`` (None: same version, or unreadable)."""
    want = getattr(type_, "VERSION", Command.VERSION)  # the command union speaks Command's
    try:
        got = msgspec.json.decode(raw, type=_VersionOnly).v
    except Exception:
        return None
    if got is None or got == want:
        return None  # no version claimed: the type's default is this build's
    name = getattr(type_, "__name__", "command")
    return f"unsupported schema version {got} of {name} (this build speaks {want})"


def decode(
    data: bytes | bytearray | memoryview | str, type_: type[T], max_bytes: int = MAX_MESSAGE_BYTES
) -> T:
    """Decode and validate one message of a known type; raises :class:`MessageError` and nothing
    else, whatever the bytes (``max_bytes``: the key's limit, see ``shared.keys.PAYLOAD_LIMITS``)."""
    if isinstance(data, str):
        data = data.encode()
    n = len(data)
    if n > max_bytes:
        raise MessageError("too_large", f"{n} bytes is over the {max_bytes}-byte message limit")
    name = getattr(type_, "__name__", "command")
    try:
        raw = _as_bytes(data)
        if json_depth_over(raw):
            raise MessageError("too_deep", f"{name} nested deeper than {MAX_JSON_DEPTH} levels")
        return _decoder(type_).decode(raw)  # type: ignore[no-any-return,unused-ignore]
    except MessageError:
        raise
    except msgspec.ValidationError as e:
        wrong = _other_version(raw, type_)
        if wrong is not None:
            # An older sender (or recording) of a type that changed: say so, not "missing code".
            raise MessageError("version", wrong) from None
        raise MessageError(_classify(e), f"invalid {name}: {e}") from None
    except msgspec.DecodeError as e:
        raise MessageError("malformed", f"not valid JSON: {e}") from None
    except RecursionError:
        raise MessageError("too_deep", f"{name} nested too deep to decode") from None
    except Exception as e:
        raise MessageError("invalid", f"undecodable {name}: {type(e).__name__}: {e}") from None


def decode_command(data: bytes | bytearray | memoryview | str) -> AnyCommand:
    """Decode any command (dispatch on its ``kind``); raises :class:`MessageError`."""
    return decode(data, AnyCommand, PAYLOAD_LIMITS["cmd"])  # type: ignore[arg-type]


def decode_heartbeat(data: bytes | bytearray | memoryview | str) -> Heartbeat:
    """Decode a pilot heartbeat (for a :class:`shared.transport.MessageInbox`)."""
    return decode(data, Heartbeat, PAYLOAD_LIMITS["heartbeat"])


def to_dict(msg: Message) -> dict[str, Any]:
    return msgspec.to_builtins(msg)  # type: ignore[no-any-return,unused-ignore]


class Sequencer:
    """Stamps outgoing messages with a rising ``seq`` and ``stamp_ns`` (thread-safe)."""

    def __init__(self, start: int = 0) -> None:
        self._seq = start
        self._lock = threading.Lock()

    def next(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    def stamp(self, msg: T) -> T:
        msg.seq = self.next()
        msg.stamp_ns = now_ns()
        return msg


# ---------------------------------------------------------------- receiving side


class DropCounter:
    """Counts rejected input by kind and logs the first of each kind once (never a log flood)."""

    def __init__(self, name: str, logger: logging.Logger | None = None) -> None:
        self.name = name
        self.counts: Counter[str] = Counter()
        self._log = logger or log
        self._lock = threading.Lock()

    def drop(self, kind: str, reason: str) -> None:
        with self._lock:
            self.counts[kind] += 1
            first = self.counts[kind] == 1
        if first:
            self._log.warning(
                "%s: dropped %s (%s); further ones are counted silently", self.name, kind, reason
            )

    @property
    def total(self) -> int:
        return sum(self.counts.values())
