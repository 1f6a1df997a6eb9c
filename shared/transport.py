"""Zenoh plumbing used by all three programs: the same flags everywhere, one session per process.

Defaults are peer mode with multicast scouting, so processes on one machine find each other with
no flags; ``--listen``/``--connect`` give explicit endpoints (CI, containers, several machines)
and ``--no-multicast`` turns scouting off.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from shared.keys import DEFAULT_PREFIX, DEFAULT_VEHICLE, Keyspace, Role

log = logging.getLogger(__name__)

_log_ready = False
_log_lock = threading.Lock()


class PeerTimeout(RuntimeError):  # noqa: N818 - a timeout, named as users read it
    """No peer or router appeared before the deadline (wrong endpoint, failed auth, no process)."""


@dataclass
class ZenohOptions:
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast: bool = True
    config_file: Path | None = None
    #: Extra ``key -> json5 value`` pairs inserted last (e.g. a lease time, TLS settings).
    extra: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohOptions:
        return cls(
            mode=getattr(args, "zenoh_mode", "peer"),
            listen=list(args.listen or []),
            connect=list(args.connect or []),
            multicast=not args.no_multicast,
            config_file=Path(args.zenoh_config) if args.zenoh_config else None,
        )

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
        # Timestamps let receivers measure latency with Zenoh's HLC instead of wall clocks.
        conf.insert_json5("timestamping/enabled", "true")
        for k, v in self.extra.items():
            conf.insert_json5(k, v)
        return conf


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The common flags of every mavnav program."""
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="listen endpoint, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="connect endpoint, e.g. tcp/10.0.0.2:7447 (repeatable)",
    )
    g.add_argument(
        "--no-multicast", action="store_true", help="turn multicast scouting off (use explicit endpoints)"
    )
    g.add_argument(
        "--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file (flags are applied on top)"
    )
    g.add_argument(
        "--zenoh-mode",
        default="peer",
        choices=["peer", "client", "router"],
        help="Zenoh mode (default: peer)",
    )
    g.add_argument(
        "--vehicle",
        default=DEFAULT_VEHICLE,
        metavar="ID",
        help=f"vehicle id in the keyspace (default: {DEFAULT_VEHICLE})",
    )
    g.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"keyspace prefix (default: {DEFAULT_PREFIX})")


def keyspace_from_args(args: argparse.Namespace) -> Keyspace:
    return Keyspace(vehicle=args.vehicle, prefix=args.prefix)


def init_zenoh_log(level: str = "error") -> None:
    """Zenoh's own log, once per process: without it auth and connection errors are invisible."""
    global _log_ready
    with _log_lock:
        if not _log_ready:
            zenoh.init_log_from_env_or(level)
            _log_ready = True


def open_session(opts: ZenohOptions | None = None) -> zenoh.Session:
    """Open this process's Zenoh session (close it, or use it as a context manager)."""
    init_zenoh_log()
    opts = opts or ZenohOptions()
    return zenoh.open(opts.to_config())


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


def declare_control_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for what must not be dropped silently: commands, heartbeats, events.

    Zenoh's default congestion control drops a put when the send queue is full (fine for camera
    frames: newest wins). Control traffic blocks instead, goes out at once (express) and ahead of
    video (high priority). If the link stalls the put blocks: the heartbeat then stops and the
    edge's pilot-loss rule hovers the vehicle, and commands queued meanwhile die of their ttl.
    """
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=True,
    )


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
    att = sample.attachment
    if att is None:
        return None
    try:
        out = json.loads(att.to_bytes())
    except ValueError:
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
    ``handler(msg, sample)`` runs on a Zenoh thread for each valid one (keep it short). A handler
    that raises is logged and counted, never allowed to kill the subscription.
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
        from shared.messages import DropCounter, MessageError

        self._error_type = MessageError
        self.drops = drops if drops is not None else DropCounter(f"inbox {key}")
        # A shared counter tells its inboxes apart by prefix (e.g. "heartbeat_" + the error kind).
        self._prefix = drop_prefix
        self.accepted = 0
        self._decoder = decoder
        self._handler = handler
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            msg = self._decoder(sample.payload.to_bytes())
        except self._error_type as e:
            self.drops.drop(self._prefix + e.kind, e.reason)
            return
        self.accepted += 1
        try:
            self._handler(msg, sample)
        except Exception as e:  # a bug in one handler must not kill the subscription
            self.drops.drop(self._prefix + "handler_error", repr(e))
            log.exception("handler for %s failed", self._sub.key_expr)

    def close(self) -> None:
        self._sub.undeclare()
