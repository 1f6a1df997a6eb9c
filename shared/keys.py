"""The Zenoh keyspace. Every key string in the project is built here and nowhere else.

Layout (see the design): ``<prefix>/<vehicle>/{camera,state,depth,decision,heartbeat}``, commands
on one key per source ``<prefix>/<vehicle>/cmd/<source>`` (``pilot``, ``operator``) and events on one
key per origin ``<prefix>/<vehicle>/event/<role>``, so a router's access control can say who may
send what (version 1 had one ``cmd`` and one ``event`` key; nothing listens there now),
liveliness ``<prefix>/<vehicle>/alive/<role>``, and the training pool
``train/<pool>/worker/<n>/{reset,step,info}`` with liveliness ``train/<pool>/alive/<n>``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal, get_args

DEFAULT_PREFIX = "mav"
DEFAULT_VEHICLE = "mav0"
TRAIN_PREFIX = "train"

Role = Literal["edge", "sim", "pilot", "gcs", "operator"]
ROLES: tuple[str, ...] = get_args(Role)
#: Command sources (``shared.messages.Source``): each has its own key ``cmd/<source>``.
SOURCES: tuple[str, ...] = ("pilot", "operator")

_KIB = 1024
_MIB = 1024 * _KIB
#: The largest payload a receiver accepts on each key (by the part after ``<prefix>/<vehicle>/``),
#: in bytes. Checked on the sample's length before it is copied or decoded, so a 5 MB message on a
#: small key costs nothing but a counted drop. Each is many times what our own senders produce.
PAYLOAD_LIMITS: dict[str, int] = {
    "camera": 4 * _MIB,  # a JPEG: 960x720 is 50-150 KB
    "state": 16 * _KIB,  # ~0.5 KB of JSON (the edge's extras included)
    "cmd": 4 * _KIB,  # ~0.2 KB
    "event": 16 * _KIB,  # a reason is one sentence
    "depth": 256 * _KIB,  # the 128x128 uint8 view as PNG: <= 20 KB
    "decision": 16 * _KIB,  # 49 probabilities and a few latencies: ~1.5 KB
    "heartbeat": 1 * _KIB,  # {v, seq, stamp_ns}
    "sim/depth": 16 * _MIB,  # raw float16/float32 metric depth: 320x240 float32 is 300 KB
    "sim/map": 1 * _MIB,
    "sim/truth": 4 * _KIB,  # the true pose and collision count: ~0.2 KB
}
#: For a key not in the table (future keys, other prefixes under a wildcard subscription).
DEFAULT_PAYLOAD_LIMIT = 256 * _KIB
#: Attachments (camera and depth headers, JSON) are at most this many bytes.
ATTACHMENT_LIMIT = 4 * _KIB
#: The largest message a session reassembles (Zenoh's ``transport/link/rx/max_message_size``,
#: set by ``shared.transport``): the largest payload limit, its attachment and room for Zenoh's
#: own header. A larger message is dropped inside Zenoh before it is reassembled, instead of
#: Zenoh's default of 1 GiB: fourteen 100 MB messages left a bare subscriber 190 MB larger
#: (the per-key limits above are checked only once a sample is whole).
REASSEMBLY_LIMIT = max(PAYLOAD_LIMITS.values()) + ATTACHMENT_LIMIT + 64 * _KIB


def payload_limit(key: str) -> int:
    """The payload limit of a concrete key such as ``mav/mav0/camera`` (see ``PAYLOAD_LIMITS``);
    ``cmd/<source>`` and ``event/<role>`` take the limit of ``cmd`` and ``event``."""
    parts = key.split("/", 2)
    leaf = parts[2] if len(parts) == 3 else ""
    if leaf in PAYLOAD_LIMITS:
        return PAYLOAD_LIMITS[leaf]
    head = leaf.split("/", 1)[0]
    if head in ("cmd", "event"):
        return PAYLOAD_LIMITS[head]
    return DEFAULT_PAYLOAD_LIMIT


# A key chunk may not hold Zenoh's wildcard or separator characters.
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _check_chunk(what: str, value: str) -> str:
    if not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} is not a valid key chunk (letters, digits, '_', '-', '.')")
    return value


@dataclass(frozen=True)
class Keyspace:
    """Keys of one vehicle (``--vehicle``, ``--prefix`` on every program: ``add_zenoh_args``)."""

    #: Vehicle id in the keyspace.
    vehicle: str = field(default=DEFAULT_VEHICLE, metadata={"metavar": "ID"})
    #: Keyspace prefix.
    prefix: str = field(default=DEFAULT_PREFIX, metadata={"metavar": "TEXT"})

    def __post_init__(self) -> None:
        _check_chunk("vehicle id", self.vehicle)
        _check_chunk("prefix", self.prefix)

    @classmethod
    def of(cls, key: str) -> Keyspace | None:
        """The vehicle keyspace a concrete key belongs to (``lab/v1/camera`` -> prefix lab, v1)."""
        parts = key.split("/")
        if len(parts) < 3:
            return None
        try:
            return cls(vehicle=parts[1], prefix=parts[0])
        except ValueError:
            return None

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.vehicle}"

    def camera(self) -> str:
        return f"{self.base}/camera"

    def state(self) -> str:
        return f"{self.base}/state"

    def cmd(self, source: str) -> str:
        """The command key of one source (``pilot``, ``operator``)."""
        if source not in SOURCES:
            raise ValueError(f"unknown command source {source!r}; expected one of {SOURCES}")
        return f"{self.base}/cmd/{source}"

    def cmd_any(self) -> str:
        """Every source's commands (what a vehicle subscribes to)."""
        return f"{self.base}/cmd/*"

    def cmd_source(self, key: str) -> str | None:
        """The source a command key names (``mav/mav0/cmd/pilot`` -> ``pilot``), or None."""
        return self._last_chunk(key, "cmd")

    def _last_chunk(self, key: str, leaf: str) -> str | None:
        """The one chunk of ``key`` after ``<base>/<leaf>/`` (None: not such a key)."""
        head = f"{self.base}/{leaf}/"
        rest = key[len(head) :]
        return rest if key.startswith(head) and rest and "/" not in rest else None

    def event(self, role: Role) -> str:
        """The event key of one origin (``edge``, ``sim``, ``pilot``, ``gcs``, ``operator``)."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
        return f"{self.base}/event/{role}"

    def event_any(self) -> str:
        return f"{self.base}/event/*"

    def event_origin(self, key: str) -> str | None:
        """The origin an event key names (``mav/mav0/event/sim`` -> ``sim``), or None."""
        return self._last_chunk(key, "event")

    def depth(self) -> str:
        return f"{self.base}/depth"

    def decision(self) -> str:
        return f"{self.base}/decision"

    def heartbeat(self) -> str:
        return f"{self.base}/heartbeat"

    def truth_depth(self) -> str:
        """Simulator only: ground-truth metric depth for the ``sim-truth`` diagnosis backend."""
        return f"{self.base}/sim/depth"

    def arena_map(self) -> str:
        """Simulator only: the arena's outline and obstacles (``ArenaOutline``) for plots and the console."""
        return f"{self.base}/sim/map"

    def truth_pose(self) -> str:
        """Simulator only: the vehicle's true pose and collision count (evaluation's ground truth)."""
        return f"{self.base}/sim/truth"

    def alive(self, role: Role) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; expected one of {ROLES}")
        return f"{self.base}/alive/{role}"

    def alive_any(self) -> str:
        return f"{self.base}/alive/*"

    def all(self) -> str:
        """Everything of this vehicle (for recording)."""
        return f"{self.base}/**"

    def role_of(self, alive_key: str) -> str:
        """The role named by a liveliness key of this vehicle."""
        head = f"{self.base}/alive/"
        if not alive_key.startswith(head):
            raise ValueError(f"{alive_key!r} is not a liveliness key under {head!r}")
        return alive_key[len(head) :]

    def leaf(self, key: str) -> str:
        """The part of a key after ``<prefix>/<vehicle>/`` (e.g. ``camera``)."""
        head = f"{self.base}/"
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not under {head!r}")
        return key[len(head) :]


@dataclass(frozen=True)
class TrainKeys:
    """Keys of one pool of remote training workers."""

    pool: str = "default"

    def __post_init__(self) -> None:
        _check_chunk("pool", self.pool)

    def worker(self, n: int) -> str:
        return f"{TRAIN_PREFIX}/{self.pool}/worker/{int(n)}"

    def reset(self, n: int) -> str:
        return f"{self.worker(n)}/reset"

    def step(self, n: int) -> str:
        return f"{self.worker(n)}/step"

    def info(self, n: int) -> str:
        return f"{self.worker(n)}/info"

    def alive(self, n: int) -> str:
        return f"{TRAIN_PREFIX}/{self.pool}/alive/{int(n)}"

    def alive_any(self) -> str:
        return f"{TRAIN_PREFIX}/{self.pool}/alive/*"

    def worker_of(self, alive_key: str) -> int:
        head = f"{TRAIN_PREFIX}/{self.pool}/alive/"
        if not alive_key.startswith(head):
            raise ValueError(f"{alive_key!r} is not a worker liveliness key of pool {self.pool!r}")
        return int(alive_key[len(head) :])
