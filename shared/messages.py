"""Typed, versioned messages and their one codec (JSON on the wire, validated at decode).

Every message carries ``v`` (schema version), ``seq`` and ``stamp_ns``. Decoding checks types,
ranges, required fields and the schema version, and raises :class:`MessageError` with a reason a
person can read; receivers count and drop such messages (see :class:`DropCounter`).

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
import threading
import time
from collections import Counter
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgspec
from msgspec import Meta, Struct

from shared.keys import PAYLOAD_LIMITS

log = logging.getLogger(__name__)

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
Source = Literal["pilot", "operator"]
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


class Message(Struct, kw_only=True, forbid_unknown_fields=False):
    """Fields every message carries."""

    v: Int64 = SCHEMA_VERSION
    seq: Seq = 0
    stamp_ns: StampNs = 0

    def __post_init__(self) -> None:
        if self.v != SCHEMA_VERSION:
            raise ValueError(f"unsupported schema version {self.v} (this build speaks {SCHEMA_VERSION})")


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


EventKind = Literal[
    "takeoff", "landed", "collision", "failsafe", "error", "rejected", "hover", "info", "preflight"
]


class Event(Message, kw_only=True):
    kind: EventKind
    reason: str
    #: The role that raised it (edge, sim, pilot, gcs, operator).
    origin: str = ""


#: An ``info`` event with this reason prefix is the vehicle's acknowledgement of an SDK command.
ACK_PREFIX = "ok "


def ack_reason(sdk_text: str) -> str:
    """The ``info`` event reason a vehicle (simulator or edge) publishes when an SDK move, turn or
    go completes (the Tello's ``ok``): ``"ok " + sdk_text``, e.g. ``ok forward 50``, where
    ``sdk_text`` is the command's :meth:`MoveCmd.sdk` / :meth:`GoCmd.sdk`."""
    return ACK_PREFIX + sdk_text


def acked_sdk(reason: str) -> str | None:
    """The SDK command text an acknowledgement reason names (``ok forward 50`` -> ``forward 50``),
    or None when ``reason`` is not an acknowledgement."""
    return reason[len(ACK_PREFIX) :] if reason.startswith(ACK_PREFIX) else None


class Decision(Message, kw_only=True):
    """One pilot decision: the action, the 49 probabilities, and where the time went (ms)."""

    action: NonNeg
    probs: list[float]
    latency_ms: dict[str, float]
    mode: Literal["step", "rc"] = "step"
    frame_seq: Seq = 0
    policy: str = ""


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


class CameraHeader(Message, kw_only=True):
    """JSON attachment of a ``camera`` sample (the payload itself is raw JPEG bytes)."""

    width: Annotated[int, Meta(gt=0, le=8192)]
    height: Annotated[int, Meta(gt=0, le=8192)]
    #: Set when the published image was resampled from another render size (e.g. the emulator).
    note: str = ""


# ---------------------------------------------------------------- commands


class Command(Message, kw_only=True, tag_field="kind"):
    source: Source = "pilot"
    #: Commands older than this on arrival are dropped; for ``rc`` it is also the dead-man time.
    ttl_ms: Annotated[int, Meta(ge=1, le=60_000)] | None = None

    KIND: ClassVar[str] = ""


class RcCmd(Command, kw_only=True, tag="rc"):
    """Tello ``rc a b c d``: left/right, forward/back, up/down, yaw; hover after ``ttl_ms``."""

    lr: Stick = 0
    fb: Stick = 0
    ud: Stick = 0
    yaw: Stick = 0
    ttl_ms: Annotated[int, Meta(ge=1, le=60_000)] | None = 500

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


class Freshness:
    """Drops stale commands: older than their ``ttl_ms`` on arrival, or a ``seq`` not newer than
    one already applied from the same source (no flying a burst queued during a Wi-Fi stall).

    Age uses the sender's ``stamp_ns`` against this host's clock, so it is only meaningful on one
    host or with synchronised (Zenoh HLC) timestamps; callers pass ``sent_ns`` from the Zenoh
    timestamp where there is one. A negative age (clock skew) is not used to drop anything.
    """

    def __init__(self) -> None:
        self._last_seq: dict[str, int] = {}

    def check(self, cmd: Command, arrival_ns: int, sent_ns: int | None = None) -> str | None:
        """The reason to drop ``cmd``, or None to accept it (and remember its seq)."""
        sent = sent_ns if sent_ns is not None else cmd.stamp_ns
        if cmd.ttl_ms is not None and sent > 0:
            age_ms = (arrival_ns - sent) / 1e6
            if age_ms > cmd.ttl_ms:
                return f"stale: {age_ms:.0f} ms old on arrival, ttl {cmd.ttl_ms} ms"
        last = self._last_seq.get(cmd.source)
        if last is not None and cmd.seq <= last:
            return f"replayed or reordered: seq {cmd.seq} <= last applied {last} from {cmd.source}"
        self._last_seq[cmd.source] = cmd.seq
        return None

    def forget(self, source: str) -> None:
        """Forget a source's seq (e.g. when its process restarts and counts from 1 again)."""
        self._last_seq.pop(source, None)
