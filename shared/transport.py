"""Zenoh plumbing used by all three programs: the same flags everywhere, one session per process.

Defaults are peer mode with multicast scouting, so processes on one machine find each other with
no flags; ``--listen``/``--connect`` give explicit endpoints (CI, containers, several machines)
and ``--no-multicast`` turns scouting off.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import zenoh

from shared.dataclass_cli import add_dataclass_args, dataclass_from_args
from shared.keys import ATTACHMENT_LIMIT, REASSEMBLY_LIMIT, Keyspace, Role, payload_limit
from shared.messages import DropCounter, MessageError, json_depth_over

log = logging.getLogger(__name__)

_log_ready = False
_log_lock = threading.Lock()


#: How a session retries an endpoint it lost (or never reached): every 100 ms at first, then
#: x2 up to every 500 ms. Zenoh's default (1 s, x2, up to 4 s) measured a 2.8-3.3 s reconnection
#: after a router that was down 3 s came back (the issue saw ~7 s), longer than the edge's 1 s
#: hover rule; with these, 0.0-0.5 s (bench/chaos.py, "router down 3 s"). A connection attempt to
#: a dead loopback or LAN endpoint every 0.5 s costs nothing worth saving on a control link.
#: A config file's own ``connect/retry`` wins.
CONTROL_LINK_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
#: Zenoh 1.x's default ``transport/link/rx/max_message_size`` (1 GiB), replaced by ours.
_ZENOH_MAX_MESSAGE = 1 << 30

#: Zenoh's link protocols (``<protocol>/<address>``); those of IP carry ``host:port``.
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):([0-9]{1,5})$")


def check_endpoint(text: str) -> str:
    """``text`` if it is a Zenoh endpoint (``<protocol>/<address>[?<metadata>][#<config>]``, with
    ``host:port`` for IP protocols), else a ValueError that says what one looks like.

    Checked when the flags are parsed: Zenoh's own error is a traceback at session open, and it
    takes ``tcp/foo`` (no port) or port 99999 for an endpoint and only fails to connect later."""
    proto, sep, rest = text.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    example = "e.g. tcp/10.0.0.2:7447 or tls/router.lan:7447"
    if not sep or not address:
        raise ValueError(f"not a Zenoh endpoint: {text!r} (expected <protocol>/<address>, {example})")
    if proto not in ENDPOINT_PROTOCOLS:
        raise ValueError(
            f"unknown Zenoh protocol {proto!r} in {text!r} "
            f"(one of {', '.join(ENDPOINT_PROTOCOLS)}; {example})"
        )
    if proto in _IP_PROTOCOLS:
        m = _HOST_PORT.match(address)
        if m is None or int(m.group(2)) > 65535:
            raise ValueError(f"not a Zenoh endpoint: {text!r} (expected {proto}/<host>:<port>, {example})")
    return text


def _endpoint_arg(text: str) -> str:
    try:
        return check_endpoint(text)
    except ValueError as e:  # argparse prints the words, one line, and exits 2
        raise argparse.ArgumentTypeError(str(e)) from None


class PeerTimeout(RuntimeError):  # noqa: N818 - a timeout, named as users read it
    """No peer or router appeared before the deadline (wrong endpoint, failed auth, no process)."""


@dataclass
class ZenohOptions:
    """The Zenoh session of every mavnav program; its flags are this class (``add_zenoh_args``)."""

    #: Zenoh mode.
    mode: str = field(
        default="peer", metadata={"flag": "--zenoh-mode", "choices": ("peer", "client", "router")}
    )
    #: Listen endpoint, e.g. tcp/0.0.0.0:7447 (repeatable).
    listen: list[str] = field(
        default_factory=list,
        metadata={"flag": "--listen", "type": _endpoint_arg, "metavar": "ENDPOINT", "help_default": "none"},
    )
    #: Connect endpoint, e.g. tcp/10.0.0.2:7447 (repeatable).
    connect: list[str] = field(
        default_factory=list,
        metadata={"flag": "--connect", "type": _endpoint_arg, "metavar": "ENDPOINT", "help_default": "none"},
    )
    #: Multicast scouting (--no-multicast: explicit endpoints only).
    multicast: bool = field(default=True, metadata={"flag": "--multicast"})
    #: Zenoh's shared-memory transport to processes on this host (--no-zenoh-shm: every sample
    #: crosses the link, and no local peer can make us map its memory pool).
    shared_memory: bool = field(default=True, metadata={"flag": "--zenoh-shm"})
    #: A Zenoh JSON5 config file (the flags are applied on top).
    config_file: Path | None = field(default=None, metadata={"flag": "--zenoh-config", "metavar": "FILE"})
    #: Extra ``key -> json5 value`` pairs inserted last (e.g. a lease time, TLS settings); not a flag.
    extra: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohOptions:
        """The options of a parser that :func:`add_zenoh_args` built (the defaults for the rest)."""
        return dataclass_from_args(cls, args, prefix=_ZENOH_DEST)

    def to_config(self) -> zenoh.Config:
        if self.config_file is not None:
            if not self.config_file.is_file():
                raise FileNotFoundError(f"Zenoh config file not found: {self.config_file}")
            conf = zenoh.Config.from_file(str(self.config_file))
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if not self.multicast:
            conf.insert_json5("scouting/multicast/enabled", "false")
        # On (Zenoh's default): one host's 960x720 camera frames (about 150 KB, fragmented without
        # it) reached a healthy subscriber at 27.6 fps p50 against 18.7 off (bench/chaos.py). Off,
        # each process is 17-35 MB smaller and its RSS stops counting the pages it read from each
        # local sender's 16 MB pool (a poison flood added 17 MB to the pilot that way).
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        # Timestamps let receivers measure latency with Zenoh's HLC instead of wall clocks.
        conf.insert_json5("timestamping/enabled", "true")
        if conf.get_json("connect/retry") in ("null", ""):
            conf.insert_json5("connect/retry", json.dumps(CONTROL_LINK_RETRY))
        # Bound reassembly (shared.keys.REASSEMBLY_LIMIT); a config file's own bound wins.
        if json.loads(conf.get_json("transport/link/rx/max_message_size")) == _ZENOH_MAX_MESSAGE:
            conf.insert_json5("transport/link/rx/max_message_size", str(REASSEMBLY_LIMIT))
        for k, v in self.extra.items():
            conf.insert_json5(k, v)
        return conf


#: Where the Zenoh flags land in ``argparse.Namespace`` (``args.zenoh_listen`` ...): apart from a
#: program's own fields (``gcs fly --mode`` is the command mode, not Zenoh's).
_ZENOH_DEST = "zenoh_"


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The common flags of every mavnav program: :class:`ZenohOptions` and the :class:`Keyspace`."""
    g = parser.add_argument_group("zenoh")
    # No config file layers under these flags: the parsed values are what the program runs with
    # (``args.vehicle`` is the default vehicle, not None).
    add_dataclass_args(g, ZenohOptions, skip=("extra",), prefix=_ZENOH_DEST, fill_defaults=True)
    add_dataclass_args(g, Keyspace, fill_defaults=True)


def keyspace_from_args(args: argparse.Namespace) -> Keyspace:
    return dataclass_from_args(Keyspace, args)


def init_zenoh_log(level: str = "error") -> None:
    """Zenoh's own log, once per process: without it auth and connection errors are invisible."""
    global _log_ready
    with _log_lock:
        if not _log_ready:
            zenoh.init_log_from_env_or(level)
            _log_ready = True


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port free on loopback right now (TCP by default, UDP with ``socket.SOCK_DGRAM``), for
    tests, benches and the evaluation's process rigs that start their own endpoints."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def is_loopback(host: str) -> bool:
    """True only for a loopback address or ``localhost``: a host name that resolves elsewhere, or
    any other address, is on a network."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_secured(conf: zenoh.Config) -> bool:
    """A client-mode session whose every link is mutual TLS to a router: the secure profile
    (docs/deployment.md). Anything else is unsecured: any peer on the network may command."""

    def get(key: str) -> Any:
        try:
            return json.loads(conf.get_json(key))
        except Exception:  # an absent key, or a build without it: not secured
            return None

    endpoints = get("connect/endpoints") or []
    return (
        get("mode") == "client"
        and bool(endpoints)
        and all(str(e).startswith("tls/") for e in endpoints)
        and get("transport/link/tls/enable_mtls") is True
    )


_warned_insecure = False


def open_session(opts: ZenohOptions | None = None) -> zenoh.Session:
    """Open this process's Zenoh session (close it, or use it as a context manager).

    Says once per process, plainly, when the session is not the secure profile's."""
    global _warned_insecure
    init_zenoh_log()
    opts = opts or ZenohOptions()
    conf = opts.to_config()
    if not _warned_insecure and not is_secured(conf):
        _warned_insecure = True
        log.warning(
            "unsecured Zenoh session (not a client-mode mTLS session to a router): any peer on this "
            "network can command the vehicle and read everything it sends; see docs/deployment.md, "
            "'The secure profile'"
        )
    return zenoh.open(conf)


def peer_count(session: zenoh.Session) -> int:
    info = session.info
    return len(list(info.peers_zid())) + len(list(info.routers_zid()))


def wait_for_peers(session: zenoh.Session, timeout_s: float, what: str = "a peer") -> None:
    """Raise :class:`PeerTimeout` when no peer or router is connected by the deadline.

    Zenoh opens a session even when every connection failed (bad endpoint, failed TLS): a process
    that needs others calls this to fail loudly instead of waiting forever on silence.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if peer_count(session) > 0:
            return
        time.sleep(0.02)
    raise PeerTimeout(
        f"no Zenoh peer or router after {timeout_s:.1f} s while waiting for {what}: check --connect/--listen "
        "endpoints, multicast scouting, and TLS certificates"
    )


def declare_control_publisher(
    session: zenoh.Session,
    key: str,
    encoding: zenoh.Encoding = zenoh.Encoding.APPLICATION_JSON,
    express: bool = True,
) -> zenoh.Publisher:
    """A publisher for the pilot's commands, heartbeats and events (all JSON: the default encoding).

    Control traffic goes ahead of video (high priority); commands and heartbeats go out at once
    (express: one message a tick). Events pass ``express=False``: see :func:`declare_event_sender`
    for why a burst must share batches. Under congestion
    a put is dropped, never waited on: Zenoh drops it only towards the congested subscriber, so a
    frozen recorder (a laptop asleep) cannot stall the pilot's heartbeat and make the edge hover a
    healthy flight (a blocking put waited 5 s there). Towards a congested vehicle link a lost
    heartbeat or command is safe by the vehicle's own rules: it hovers when they stop.
    """
    return session.declare_publisher(
        key,
        encoding=encoding,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=express,
    )


def declare_telemetry_publisher(
    session: zenoh.Session, key: str, encoding: zenoh.Encoding, express: bool = False
) -> zenoh.Publisher:
    """A publisher for telemetry (camera, state, depth): under congestion a sample is dropped, on
    purpose, and only towards the congested subscriber: the next one supersedes it anyway, and a
    put that waited would stall the thread that also runs the vehicle's rules.

    ``encoding`` is required: receivers and recordings (MCAP channels, Foxglove) tell a JPEG from
    JSON by it, and a publisher without one sends ``zenoh/bytes``."""
    return session.declare_publisher(
        key,
        encoding=encoding,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.DATA,
        express=express,
    )


class Putter(Protocol):
    """What :class:`EventSender` needs of a publisher (a Zenoh one, or a fake in tests)."""

    def put(self, payload: bytes) -> Any: ...


class EventSender:
    """Publishes from its own thread, so a safety path or a decision never waits on Zenoh.

    ``send`` only appends to a bounded queue and returns; when the queue is full the oldest
    message is dropped and counted (``dropped``), never the caller delayed. Measured with one
    subscriber frozen (SIGSTOP) behind a full TCP buffer: a BLOCK put waited 5.0 s (Zenoh's close
    timeout) and stalled everything behind it; the publisher of :func:`declare_event_sender`
    (DROP, interactive-high priority) returned at once and every event still reached a
    healthy subscriber: the frozen one loses its copies, nobody else does.

    A message sent with ``life_s`` (a heartbeat: one period; an ``rc``: its ttl) is dropped and
    counted in ``stale`` (by ``label``) when it is still queued that long after ``send``: after a
    stall (a put that hung, a thread starved) the sender resumes with what is current instead of
    delivering a late burst: a burst of old heartbeats would tell the vehicle's failsafe that a
    hung pilot is alive, a burst of old sticks would fly moves decided on old frames. Events have
    no life (each is a fact to report, however late). ``publisher`` sends one message through
    another publisher than the sender's own, in the same queue: one thread keeps the order of a
    pilot's commands and heartbeats.
    """

    def __init__(self, publisher: Putter, name: str = "events", maxlen: int = 256) -> None:
        self._pub = publisher
        self.name = name
        self.maxlen = maxlen
        #: (payload, publisher, expires at (monotonic) or None, label)
        self._q: deque[tuple[bytes, Putter, float | None, str]] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._busy = False
        self.dropped = 0
        self.sent = 0
        self.failed = 0
        self.stale = 0
        self.stale_by: dict[str, int] = {}
        self._thread = threading.Thread(target=self._loop, name=f"{name}-sender", daemon=True)
        self._thread.start()

    def send(
        self,
        payload: bytes,
        life_s: float | None = None,
        publisher: Putter | None = None,
        label: str = "message",
    ) -> None:
        """Queue ``payload``; never blocks (beyond a lock held only to append and pop)."""
        expires = None if life_s is None else time.monotonic() + life_s
        with self._cond:
            if self._closing:
                self.dropped += 1
                return
            if len(self._q) >= self.maxlen:
                self._q.popleft()
                self.dropped += 1
                if self.dropped == 1:
                    log.warning(
                        "%s: send queue full, dropping the oldest; further drops are counted", self.name
                    )
            self._q.append((payload, publisher or self._pub, expires, label))
            self._cond.notify()

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._q) + int(self._busy)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._q and not self._closing:
                    self._cond.wait()
                if not self._q:
                    return
                payload, pub, expires, label = self._q.popleft()
                if expires is not None and time.monotonic() > expires:
                    self.stale += 1
                    self.stale_by[label] = self.stale_by.get(label, 0) + 1
                    if self.stale == 1:
                        log.warning(
                            "%s: a %s outlived its use while queued (a stalled send): dropped, "
                            "not sent late; further stale drops are counted",
                            self.name,
                            label,
                        )
                    self._cond.notify_all()
                    continue
                self._busy = True
            try:
                pub.put(payload)
                self.sent += 1
            except Exception as e:
                self.failed += 1
                log.debug("%s: message not published: %s", self.name, e)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def flush(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the queue to drain; True when it did."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._q or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout_s: float = 1.0) -> None:
        """Send what is queued (for up to ``timeout_s``), then stop; later sends are dropped."""
        self.flush(timeout_s)
        with self._cond:
            self._closing = True
            self._q.clear()
            self._cond.notify_all()
        self._thread.join(max(0.1, timeout_s))
        undeclare = getattr(self._pub, "undeclare", None)
        if undeclare is not None and not self._thread.is_alive():
            try:
                undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)


def declare_event_sender(session: zenoh.Session, key: str, name: str = "events") -> EventSender:
    """An :class:`EventSender` on ``key``: DROP towards a congested subscriber only, ahead of video
    (interactive-high priority), batched (not express).

    Not express because events come in bursts (a fault announces several at once): an express
    message takes a whole batch, Zenoh's queue per priority holds a few batches, and a DROP put
    waits only 1 ms for room, so on a loaded machine a burst to a *healthy* subscriber lost
    messages: ``bench/event_bursts.py`` (20-event bursts, six CPU hogs on two cores) lost messages
    in 41 of 200 bursts express, 0 of 200 batched (the burst shares one batch; CI failed on it
    once). Batching added no latency to a lone event: p50 0.44 ms either way on loopback (the
    batch leaves as soon as the transmit task is free)."""
    return EventSender(declare_control_publisher(session, key, express=False), name)


def safe_callback(
    handler: Callable[[zenoh.Sample], None],
    drops: DropCounter,
    prefix: str = "",
    max_bytes: int | None = None,
    max_attachment: int = ATTACHMENT_LIMIT,
) -> Callable[[zenoh.Sample], None]:
    """A Zenoh subscriber callback that nothing can make raise into Zenoh.

    Before ``handler`` runs, the payload is checked against its key's limit (``max_bytes``, or
    ``shared.keys.payload_limit`` of the sample's key: wildcard subscriptions get each key's own)
    and the attachment against ``max_attachment``, on their lengths, before anything is copied.
    A :class:`MessageError` from ``handler`` is a drop of its kind; any other exception is
    counted as ``callback_error_<type>``, logged once per type without a traceback (poison input
    must not flood or scare the log; the traceback is at debug level for whoever hunts a bug).
    """

    def on(sample: zenoh.Sample) -> None:
        try:
            limit = max_bytes if max_bytes is not None else payload_limit(str(sample.key_expr))
            n = len(sample.payload)
            if n > limit:
                drops.drop(
                    prefix + "too_large", f"{n} bytes on {sample.key_expr}, over its {limit}-byte limit"
                )
                return
            att = sample.attachment
            if att is not None and len(att) > max_attachment:
                drops.drop(
                    prefix + "attachment_too_large",
                    f"attachment of {len(att)} bytes on {sample.key_expr}, over {max_attachment}",
                )
                return
            handler(sample)
        except MessageError as e:
            drops.drop(prefix + e.kind, e.reason)
        except Exception as e:
            kind = f"callback_error_{type(e).__name__}"
            drops.drop(prefix + kind, f"{type(e).__name__}: {e}")
            log.debug("callback for %s failed", getattr(sample, "key_expr", "?"), exc_info=True)

    return on


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until a subscriber matches ``publisher`` (early puts are lost while routes form)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        # The stubs call this a bool; the 1.x runtime returns a MatchingStatus. Accept both.
        status: Any = publisher.matching_status
        if getattr(status, "matching", status):
            return True
        time.sleep(0.01)
    return False


def wait_until(pred: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll a condition until it holds or the deadline passes (tests and start-up, no fixed sleeps)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


class Newest:
    """A subscription that keeps only the newest sample (a ring of one, never a growing queue).

    ``take()`` returns the newest sample not yet taken, or None; older ones were overwritten and
    are counted in ``overwritten`` as far as can be told from arrivals.
    """

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
        self.key = key

    def take(self) -> zenoh.Sample | None:
        return self._sub.try_recv()

    def wait(self, timeout_s: float) -> zenoh.Sample | None:
        """Block up to ``timeout_s`` for a sample."""
        deadline = time.monotonic() + timeout_s
        while True:
            s = self._sub.try_recv()
            if s is not None or time.monotonic() >= deadline:
                return s
            time.sleep(0.001)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> Newest:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def declare_alive(session: zenoh.Session, keys: Keyspace, role: Role) -> zenoh.LivelinessToken:
    """This process's liveliness token for ``role`` (drop it with ``.undeclare()``)."""
    return session.liveliness().declare_token(keys.alive(role))


class Presence:
    """Tracks which liveliness tokens under a key expression are alive (thread-safe)."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._sub = session.liveliness().declare_subscriber(key_expr, self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            self._changed.notify_all()

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def is_alive(self, key: str) -> bool:
        with self._lock:
            return key in self._alive

    def wait_for(self, pred: Callable[[set[str]], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not pred(self._alive):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def close(self) -> None:
        self._sub.undeclare()


def attachment_json(sample: zenoh.Sample) -> dict[str, Any] | None:
    """The attachment as a JSON object, or None when absent, too large, too deep or not an object."""
    att = sample.attachment
    if att is None or len(att) > ATTACHMENT_LIMIT:
        return None
    try:
        raw = att.to_bytes()
        if json_depth_over(raw):
            return None
        out = json.loads(raw)
    except (ValueError, RecursionError):
        return None
    return out if isinstance(out, dict) else None


def sample_sent_ns(sample: zenoh.Sample) -> int | None:
    """The sender's Zenoh HLC timestamp in ns since the epoch, when timestamping is on."""
    ts = sample.timestamp
    if ts is None:
        return None
    try:
        return int(ts.get_time().timestamp() * 1e9)
    except (AttributeError, ValueError, OSError):
        return None


@contextmanager
def session_scope(opts: ZenohOptions | None = None) -> Iterator[zenoh.Session]:
    s = open_session(opts)
    try:
        yield s
    finally:
        s.close()


class MessageInbox:
    """Subscribes to a key, decodes and validates every sample, counts and drops bad ones.

    ``decoder`` turns payload bytes into a message (e.g. ``decode_command`` or
    ``functools.partial(decode, type_=State)``) and raises :class:`shared.messages.MessageError`;
    ``handler(msg, sample)`` runs on a Zenoh thread for each valid one (keep it short). Payloads
    over the key's limit (``shared.keys.PAYLOAD_LIMITS``) are dropped before decoding; a decoder
    or handler that raises anything is counted (see :func:`safe_callback`), never allowed to
    kill the subscription or raise into Zenoh.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        decoder: Callable[[bytes], Any],
        handler: Callable[[Any, zenoh.Sample], None],
        drops: Any | None = None,
        drop_prefix: str = "",
    ) -> None:
        self.drops = drops if drops is not None else DropCounter(f"inbox {key}", log)
        # A shared counter tells its inboxes apart by prefix (e.g. "heartbeat_" + the error kind).
        self._prefix = drop_prefix
        self.accepted = 0
        self._decoder = decoder
        self._handler = handler
        self._sub = session.declare_subscriber(key, safe_callback(self._on, self.drops, drop_prefix))

    def _on(self, sample: zenoh.Sample) -> None:
        # Decode errors propagate to safe_callback, which counts them by kind.
        msg = self._decoder(sample.payload.to_bytes())
        self.accepted += 1
        try:
            self._handler(msg, sample)
        except Exception as e:
            self.drops.drop(self._prefix + "handler_error", f"{type(e).__name__}: {e}")
            log.debug("handler for %s failed", self._sub.key_expr, exc_info=True)

    def close(self) -> None:
        self._sub.undeclare()
